"""What the numbers mean: the paper's reference figures, the running training completion, and
strict JSON for every file a run writes (pure Python: no jax)."""

from __future__ import annotations

import json
import math
import os
import pathlib
import time
from collections import deque
from typing import Any

PAPER = {
    "random": {"completion": 0.94, "reward_per_step": 0.57, "episodes": 50},
    "test1": {"completion": 0.85, "grasp_rate": 0.742, "reward_per_step": 0.58, "episodes": 20},
    "test2": {"completion": 0.90, "grasp_rate": 0.728, "reward_per_step": 0.62, "episodes": 20},
}
"""The paper's Table II figures (its depth policy) per evaluation scenario."""

PAPER_TABLE1 = {
    ("single", "original"): 0.96,
    ("clutter", "original"): 0.54,
    ("clutter", "optimized"): 0.84,
}
"""The paper's Table I grasp rates by (scene, detector mode); it gives the single-object rate
(96%) in its "original" column only."""


class RunningCompletion:
    """Completion (cleared / ended episodes) over the most recent whole intervals that hold at
    least `episodes` ended episodes, in time order: each interval enters as one (ended, cleared)
    pair, so the order of episodes inside an interval cannot bias it."""

    def __init__(self, episodes: int = 50):
        self.episodes = episodes
        self._window: deque[tuple[float, float]] = deque()

    def add(self, ended: float, cleared: float) -> None:
        """Add one interval's ended and cleared episode counts."""
        self._window.append((float(ended), float(cleared)))
        while len(self._window) > 1 and sum(e for e, _ in list(self._window)[1:]) >= self.episodes:
            self._window.popleft()

    @property
    def value(self) -> float:
        """The window's completion, NaN before any episode ended."""
        ended = sum(e for e, _ in self._window)
        return sum(c for _, c in self._window) / ended if ended else math.nan


def interval_completion(ended: float, cleared: float) -> float:
    """One interval's completion: cleared / ended, NaN when none ended."""
    return cleared / ended if ended else math.nan


VALIDATION_SETS = ("test1", "test2", "random", "packs")
"""Validation's sets, in order: the hand-placed layouts, the protocol's random drops and the
held-out packs (`evaluate.validation_set`); train.py logs each as a `val_<set>` column."""
TARGETS = {"test1": 0.95, "test2": 0.95, "random": 0.99}
"""Completion a policy must reach on each of these sets together: the time-to-target definition."""


def first_reached(rows: list[dict]) -> dict | None:
    """The first of train.py's rows whose validation meets every one of `TARGETS`, or None."""
    return next((r for r in rows if all(r[f"val_{k}"] >= v for k, v in TARGETS.items())), None)


def best_validation(rows: list[dict]) -> dict | None:
    """The first of train.py's rows with the highest `val_score` (NaN rows: no validation), or
    None when none validated: the row of the policy train.py keeps."""
    val = [r for r in rows if not math.isnan(r["val_score"])]
    return max(val, key=lambda r: r["val_score"]) if val else None


def versions() -> dict:
    """The device and the versions of what produced a result."""
    import importlib.metadata as md

    import jax

    out = {"device": jax.devices()[0].device_kind, "platform": jax.devices()[0].platform}
    for name in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "warp-lang", "flax", "mjx_clutter"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            out[name] = None
    return out


def versions_line(v: dict) -> str:
    """One line naming the card and versions of a `versions()` record, for reports."""
    names = ("jax", "mujoco", "mujoco-mjx", "warp-lang")
    return f"{v.get('device', '?')}; " + ", ".join(f"{k} {v.get(k)}" for k in names)


def wilson(successes: float, n: float, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval (95% for the default z) of a binomial rate successes / n, as
    (low, high); (NaN, NaN) for n = 0."""
    if n <= 0:
        return math.nan, math.nan
    p = successes / n
    mid = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    # Exact at the ends, where rounding would leave p itself outside.
    lo = 0.0 if successes <= 0 else max(0.0, mid - half)
    return lo, 1.0 if successes >= n else min(1.0, mid + half)


def finite(x: Any) -> Any:
    """`x` with every non-finite float (NaN, inf), at any depth, replaced by None."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [finite(v) for v in x]
    return x


def dumps(x: Any, indent: int | None = 2) -> str:
    """Strict JSON text (NaN and inf written as null, `allow_nan=False`)."""
    return json.dumps(finite(x), indent=indent, allow_nan=False, default=str)


def write_json(path: str | os.PathLike, x: Any, indent: int | None = 2) -> None:
    """Write `x` as strict JSON atomically: a temporary file beside `path`, then a rename."""
    write_text(path, dumps(x, indent))


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write `text` atomically (a temporary file in the same folder, flushed, then renamed), so
    that a reader or a kill sees the old file or the new one, never a part."""
    path = pathlib.Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class Scalars:
    """TensorBoard scalars written in the caller's thread, so `flush` returns with every event
    on disk (tensorboardX's SummaryWriter queues them to a thread its flush does not wait for)."""

    def __init__(self, logdir: str | os.PathLike, purge_step: int | None = None):
        from tensorboardX.event_file_writer import EventsWriter
        from tensorboardX.proto import event_pb2, summary_pb2

        self._pb, self._summary = event_pb2, summary_pb2
        os.makedirs(logdir, exist_ok=True)
        # The file is named by the second it opened; the count keeps a writer of the same
        # second from truncating an earlier one's file.
        n = len([f for f in os.listdir(logdir) if f.startswith("events.")])
        self._w = EventsWriter(os.path.join(str(logdir), "events"), filename_suffix=f".{n}")
        if purge_step is not None:  # TensorBoard hides earlier files' events from this step on
            start = event_pb2.SessionLog(status=event_pb2.SessionLog.START)
            self._w.write_event(event_pb2.Event(step=purge_step, session_log=start))

    def add(self, tag: str, value: float, step: int) -> None:
        """Append one scalar (not yet flushed)."""
        v = self._summary.Summary.Value(tag=tag, simple_value=float(value))
        ev = self._pb.Event(
            step=step, wall_time=time.time(), summary=self._summary.Summary(value=[v])
        )
        self._w.write_event(ev)

    def flush(self) -> None:
        """Every added scalar on disk (flushed and fsynced)."""
        self._w.flush()

    def close(self) -> None:
        """Flush and close the file."""
        self._w.flush()
        self._w.close()
