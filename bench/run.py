"""Benchmarks of every stage against the alternative a user would otherwise pick, in one run.

    python bench/run.py                            # GPU machine: every stage, results in docs/
    python bench/run.py --stages train,cleanrl     # some stages, merged into the same JSON
    python bench/run.py --report-only              # Markdown + plot from the JSON alone
    python bench/run.py --quick                    # tiny sizes, any machine (runs/bench-quick/)
    python bench/run.py --stages levers,runs       # the two stages a plain call leaves out
    python bench/run.py --physics jax              # MJX's physics alone (no MuJoCo Warp)

Stages, run in this order whatever order --stages lists them (baselines in the same call).
The physics, env and train stages run every --physics backend at each world count: "jax" (MJX's
JAX solver) and "warp" (MuJoCo Warp replaying one captured CUDA graph per decision,
`warp_physics.WarpRollout`, built once per world count), on the same states and actions:
  physics  one push decision (160 steps; 8 blocks dropped and settled, gripper) at each
           --worlds: MJX `primitives.rollout` and `warp_physics.batched_rollout` (plus the warp
           graph replayed alone, bench/physics_backends.py's `graph_only`), against MuJoCo C
           (`mujoco.rollout`, all CPU threads) on the same states and per-step set-points.
  env      the batched env step (decision physics + 288/84 rendering + grasp detection) at each
           --worlds under each backend (`ClutterEnv.with_worlds(n)` for warp), from the same
           states, with the profile of one decision: its parts timed alone (physics of the
           same schedules on the step's backend, both renders, detection); against a CPU
           pipeline doing the same work per world on all cores: MuJoCo C physics of the same
           set-point schedules, C ray casting (`mj_multiRay`) of both maps, OpenCV detection.
  detect   `grasp.detect` on 288x288 maps at each --worlds, against OpenCV on all cores.
  policy   actor inference on max(--worlds) images in one call, against one image a call.
  depth    the renderer at 84x84 and 288x288 at each --worlds, against `vmap(mjx.ray)` (84 at
           the largest batch, 288 at the smallest: it does not fit at 4096).
  cleanrl  the training loop in CleanRL's structure at --cleanrl-worlds (a Python loop per
           decision around the jitted env step, actor and TD3 update; host numpy replay).
  train    `td3.make_train` intervals at each --train-worlds under each backend, with the
           learner's parts timed alone for the profile of an interval: one TD3 update
           (`losses.make_update`, from a `lax.scan` of 16 in one program, so without the
           dispatch a call an update adds) and
           acting on the worlds' images (`choosers.make_explore`); the env step comes from the
           env stage, the rest (replay insert, sampling, the loop) is the remainder.
  levers   (only when named) one push decision of the physics stage under variants of the
           solver and contact settings (`LEVERS`), each on scenes settled under its own
           physics, against the default settings: speed, deepest contact, and how far the
           blocks end from where the defaults leave them beside the float32 noise floor (the
           defaults again with the settled blocks moved by 1e-6 m).
  runs     (only when named) --runs training runs' TD3 updates and acting in one program:
           vmapped over the runs (`td3.make_train_runs`, bench/reproduce.py's sweeps) against
           `lax.map` over them and one run's cost times R, at min(--train-worlds) images a run.

Every distinct (function, batch) is one XLA compile, done ahead of time (`lower().compile()`) so
that its time and memory footprint are measured apart; compiled functions are shared between
stages (the settled scenes, the env step of the env and cleanrl stages). The persistent
compilation cache (.jax_cache) lets a later call reuse what an earlier one compiled; the report
marks such cache hits. Each figure is the median of several timed calls after a warm-up call
(`jax.block_until_ready`). After every stage the results are merged into the JSON (--json) and
the report is rewritten between the markers of --out (plus a PNG, --plot), so a call cut at its
time limit keeps what it finished; one progress line per step goes to stderr, and the env and
train stages end with a short table of where a decision / an interval goes and what bounds it.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import os
import pathlib
import platform
import sys
import time
import traceback

ROOT = pathlib.Path(__file__).resolve().parent.parent
# bench/ is no package: its sibling modules are found this way also when this file is loaded
# by path (the tests) rather than run as a script.
if str(ROOT / "bench") not in sys.path:
    sys.path.insert(0, str(ROOT / "bench"))

import bench_cpu  # noqa: E402
import bench_report  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import mjx_clutter  # noqa: E402, F401  (before jax starts: sets XLA's CPU scheduler flag)

STAGES = ("physics", "env", "detect", "policy", "depth", "cleanrl", "train", "levers", "runs")
"""All stages, in the order they run: the env stage right after physics so that the process's
peak memory after it is the env step's (mjx.ray in depth needs far more)."""
DEFAULT_STAGES = STAGES[:7]
"""What a call without --stages runs: levers and runs compile a program per variant or way of
running and answer questions about settings, not about a target of the report."""

PHYSICS = bench_report.BACKENDS
"""Physics backends of the physics, env and train stages (`EnvConfig.physics`), in the order
they run. jax's figures sit where they always did in the JSON; another backend's under its name
in the same per-batch entry (bench_report.backend)."""

LEVERS = {
    # ls_iterations was 8 until the 2026-12-16 levers run measured 4 (now the default).
    "ls_iterations 8": {"ls_iterations": 8},
    "iterations 6": {"iterations": 6},
    "contacts 48 + pairs 8": {"max_contact_points": 48, "max_geom_pairs": 8},
    "elliptic cone": {"cone": "elliptic"},
    "CG solver": {"solver": "CG"},
    # The same 0.8 s decision in half the steps.
    "timestep 10 ms": {"timestep": 0.01, "decision_steps": 80},
}
"""Physics variants of the levers stage: name -> SceneConfig fields (and EnvConfig's
`decision_steps`) that differ from the defaults. The stage also runs "default" and "noise"."""
LEVER_ENV_FIELDS = ("decision_steps",)
"""Variant fields that are EnvConfig's; every other one is SceneConfig's."""

CACHE_DIR = ROOT / ".jax_cache"
"""Persistent compilation cache (git-ignored; shared with the tests)."""

_T0 = time.perf_counter()
_CACHE_HITS = [0]


def log(msg: str) -> None:
    """One progress line on stderr, with seconds since the start."""
    print(f"[bench {time.perf_counter() - _T0:7.1f} s] {msg}", file=sys.stderr, flush=True)


def _on_event(event: str, **_kw) -> None:
    if event == "/jax/compilation_cache/cache_hits":
        _CACHE_HITS[0] += 1


# ---------------------------------------------------------------------------------------------
# Command line


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        # One line, exit status 2 (argparse's own convention), before anything is written.
        self.exit(2, f"{self.prog}: error: {message}\n")


def _ints(name: str, text: str) -> list[int]:
    try:
        vals = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"{name}: expected comma-separated integers, got {text!r}") from None
    if not vals:
        raise ValueError(f"{name}: empty")
    if min(vals) <= 0:
        raise ValueError(f"{name}: world counts must be positive, got {text!r}")
    return sorted(set(vals))


def _physics_list(p: _Parser, text: str | None) -> list[str]:
    """The --physics backends in PHYSICS order; unknown names and an unimportable warp end the
    program through p.error."""
    from mjx_clutter import warp_physics

    if text is None:
        return ["jax", "warp"] if warp_physics.available() else ["jax"]
    names = [v.strip() for v in text.split(",") if v.strip()]
    bad = [v for v in names if v not in PHYSICS]
    if bad or not names:
        what = f"unknown backend {bad[0]!r}" if bad else "no backend given"
        p.error(f"--physics: {what} (choose from {', '.join(PHYSICS)})")
    if "warp" in names and not warp_physics.importable():
        p.error("--physics: warp does not import here (pip install warp-lang==1.20.0)")
    return [v for v in PHYSICS if v in names]


def parse_args(argv=None) -> argparse.Namespace:
    """Flags, checked; a bad value ends the program with one line on stderr and exit status 2."""
    p = _Parser(
        prog="bench/run.py",
        description="mjx_clutter benchmarks against in-run baselines (see the module docstring).",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="tiny sizes (4 worlds, 2 timed calls) that check the suite runs on any machine; "
        "results go to runs/bench-quick/ unless --json/--out say otherwise",
    )
    p.add_argument(
        "--stages",
        default=",".join(DEFAULT_STAGES),
        help=f"comma-separated stages to run, from {', '.join(STAGES)} (default: all but "
        "levers and runs); they run in that order and replace only their own entries in the JSON",
    )
    p.add_argument(
        "--levers",
        default=",".join(LEVERS),
        help="comma-separated variants of the levers stage (default: all): " + "; ".join(LEVERS),
    )
    p.add_argument(
        "--runs",
        type=int,
        default=None,
        help="training runs R in one program of the runs stage (default 9, as the gamma sweep of "
        "bench/reproduce.py; --quick 2)",
    )
    p.add_argument(
        "--physics",
        default=None,
        help="comma-separated physics backends of the physics, env and train stages, from "
        f"{', '.join(PHYSICS)} (default: jax,warp where warp imports and sees a CUDA device, "
        "else jax)",
    )
    p.add_argument(
        "--worlds",
        default=None,
        help="comma-separated world counts of the physics, env, detect and depth stages "
        "(default 1024,4096; --quick 4); policy uses the largest",
    )
    p.add_argument(
        "--train-worlds",
        default=None,
        help="comma-separated world counts of the train stage (default 256,1024,4096; --quick 4)",
    )
    p.add_argument(
        "--cleanrl-worlds",
        default=None,
        help="comma-separated world counts of the cleanrl stage (default 1024; --quick 4); "
        "compare with the same count in --train-worlds",
    )
    p.add_argument(
        "--cpu-worlds",
        type=int,
        default=None,
        help="worlds the CPU decision pipeline runs (default 256; --quick 4), taken from the "
        "env state at the smallest --worlds; reported per decision",
    )
    p.add_argument(
        "--c-worlds",
        type=int,
        default=1024,
        help="worlds of the MuJoCo C physics baseline (at most the largest --worlds; default "
        "1024); its rate is per physics step, the same at any count above the thread count",
    )
    p.add_argument(
        "--threads",
        type=int,
        default=os.cpu_count() or 1,
        help="CPU threads / processes of the CPU baselines (default: all, %(default)s here)",
    )
    p.add_argument(
        "--reps",
        type=int,
        default=None,
        help="timed calls after the warm-up, median reported (default 5; --quick 2)",
    )
    p.add_argument(
        "--train-reps",
        type=int,
        default=None,
        help="timed training intervals (and cleanrl decisions / 4) after the warm-up (default "
        "3; --quick 2): an interval at 4096 worlds takes seconds",
    )
    p.add_argument(
        "--json",
        default=None,
        help="results file, loaded if present and updated stage by stage (default "
        "docs/bench.json; --quick runs/bench-quick/bench.json)",
    )
    p.add_argument(
        "--out",
        default=None,
        help="Markdown report; only the part between <!-- bench:begin --> and "
        "<!-- bench:end --> is replaced (default docs/PERFORMANCE.md; --quick "
        "runs/bench-quick/PERFORMANCE.md)",
    )
    p.add_argument(
        "--plot",
        default=None,
        help="PNG of cost per world against worlds (default bench_scaling.png beside --out)",
    )
    p.add_argument(
        "--report-only",
        action="store_true",
        help="measure nothing: regenerate the Markdown and the plot from --json",
    )
    p.add_argument(
        "--no-cache",
        action="store_true",
        help="do not use the persistent compilation cache (.jax_cache): every compile is fresh",
    )
    a = p.parse_args(argv)
    names = [s.strip() for s in a.stages.split(",") if s.strip()]
    bad = [s for s in names if s not in STAGES]
    if bad or not names:
        what = f"unknown stage {bad[0]!r}" if bad else "no stage given"
        p.error(f"--stages: {what} (choose from {', '.join(STAGES)})")
    a.stage_list = [s for s in STAGES if s in names]
    a.lever_list = [v.strip() for v in a.levers.split(",") if v.strip()]
    bad = [v for v in a.lever_list if v not in LEVERS]
    if bad:
        p.error(f"--levers: unknown variant {bad[0]!r} (choose from {'; '.join(LEVERS)})")
    # --report-only measures nothing: the default backends need no warp start-up there.
    quiet = a.report_only and a.physics is None
    a.physics_list = ["jax"] if quiet else _physics_list(p, a.physics)
    q = a.quick
    try:
        a.worlds = _ints("--worlds", a.worlds or ("4" if q else "1024,4096"))
        a.train_worlds = _ints("--train-worlds", a.train_worlds or ("4" if q else "256,1024,4096"))
        a.cleanrl_worlds = _ints("--cleanrl-worlds", a.cleanrl_worlds or ("4" if q else "1024"))
    except ValueError as e:
        p.error(str(e))
    a.cpu_worlds = a.cpu_worlds if a.cpu_worlds is not None else (4 if q else 256)
    a.reps = a.reps if a.reps is not None else (2 if q else 5)
    a.train_reps = a.train_reps if a.train_reps is not None else (2 if q else 3)
    a.runs = a.runs if a.runs is not None else (2 if q else 9)
    for flag in ("cpu_worlds", "c_worlds", "threads", "reps", "train_reps", "runs"):
        if getattr(a, flag) <= 0:
            p.error(f"--{flag.replace('_', '-')}: must be positive, got {getattr(a, flag)}")
    base = ROOT / "runs" / "bench-quick" if q else ROOT / "docs"
    a.json = pathlib.Path(a.json) if a.json else base / "bench.json"
    a.out = pathlib.Path(a.out) if a.out else base / "PERFORMANCE.md"
    a.plot = pathlib.Path(a.plot) if a.plot else a.out.parent / "bench_scaling.png"
    if a.report_only and not a.json.exists():
        p.error(f"--report-only: no results file {a.json}")
    return a


# ---------------------------------------------------------------------------------------------
# Compiling and timing


def _relative(arg: str) -> str:
    """A command-line argument, with a path inside the checkout written relative to it."""
    p = pathlib.Path(arg)
    return str(p.relative_to(ROOT)) if p.is_absolute() and p.is_relative_to(ROOT) else arg


def _footprint(compiled) -> dict | None:
    """Bytes of one call of a compiled function (arguments, outputs, temporaries; aliased
    (donated) buffers counted once), or None where the backend does not say."""
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 - not every backend implements it
        return None
    if m is None:
        return None
    arg, out = int(m.argument_size_in_bytes), int(m.output_size_in_bytes)
    tmp, alias = int(m.temp_size_in_bytes), int(m.alias_size_in_bytes)
    return {
        "arguments": arg,
        "outputs": out,
        "temp": tmp,
        "alias": alias,
        "total": arg + out + tmp - alias,
    }


def timed(f, *args, reps: int, warm: int = 1) -> dict:
    """Median of `reps` calls of f(*args) after `warm` untimed calls, each waited for with
    `jax.block_until_ready`. Returns {"median_s": s, "times_s": [s, ...]}."""
    from mjx_clutter.evaluate import call_seconds

    ts = call_seconds(f, *args, repeats=reps, warm=warm)
    return {"median_s": float(np.median(ts)), "times_s": ts}


def _head(tree, n: int):
    """The first n worlds of a batched pytree."""
    return jax.tree.map(lambda x: x[:n], tree)


def decision_schedule(env, state, action):
    """The set-points and parked blocks of the decision `ClutterEnv.step` makes for one world
    (`ClutterEnv.decision_schedule`). Returns (primitives.Schedule, parked bool[n_blocks])."""
    from mjx_clutter.env import world_info

    w = world_info(state)
    sched, *_ = env.decision_schedule(w, action)
    return sched, ~w.active


class Bench:
    """What the stages share: the env, compiled functions by (name, batch), the settled scenes,
    and the results being written."""

    def __init__(self, args, res: dict, run_id: str, env=None):
        """`env`: the ClutterEnv to measure (default: the default config's, jax physics; the
        warp backend's env is the same config with physics "warp", `env_for`)."""
        from mjx_clutter.config import EnvConfig
        from mjx_clutter.env import ClutterEnv

        self.args = args
        self.res = res
        self.run_id = run_id
        self.env = ClutterEnv(EnvConfig(physics="jax")) if env is None else env
        self._envs = {self.env.cfg.physics: self.env}
        self._warp: dict = {}
        self.fns: dict = {}
        self.compiles: dict = {}
        self._scenes = None
        self.stage = None
        self.old: dict | None = None
        self.partial: dict = {}

    # -- results --------------------------------------------------------------------------------
    def flush(self, plot: bool = False) -> None:
        """Save the results with the running stage's figures so far and rewrite the Markdown
        report (and the plot, at the end of a stage: it takes a second)."""
        if self.stage is not None:
            new = {**self.partial, "compile": dict(self.compiles)}
            self.res["stages"][self.stage] = bench_report.merge_stage(self.old, new, self.run_id)
        bench_report.save(self.res, self.args.json)
        write_report(self.res, self.args, plot=plot)

    # -- compiling ------------------------------------------------------------------------------
    def compile(self, name: str, n: int, fn, *args, donate=()):
        """`fn` (a jitted function, or one to jit with `donate` argnums) compiled ahead of time
        for `args` (batch n); compiled once per (name, n) for the whole call, its lowering and
        compile seconds, cache hit and footprint recorded under the running stage."""
        key = f"{name}@{n}"
        if key in self.fns:
            return self.fns[key]
        jf = fn if hasattr(fn, "lower") else jax.jit(fn, donate_argnums=donate)
        hits = _CACHE_HITS[0]
        t0 = time.perf_counter()
        lowered = jf.lower(*args)
        t1 = time.perf_counter()
        compiled = lowered.compile()
        t2 = time.perf_counter()
        info = {
            "worlds": n,
            "lower_s": t1 - t0,
            "compile_s": t2 - t1,
            "cache_hit": _CACHE_HITS[0] > hits,
            "bytes": _footprint(compiled),
        }
        self.compiles[key] = info
        self.fns[key] = compiled
        note = " (persistent cache)" if info["cache_hit"] else ""
        log(f"  compiled {key}: lower {t1 - t0:.1f} s, compile {t2 - t1:.1f} s{note}")
        return compiled

    def render_fn(self, res_px: int, n: int, data):
        rend = self.env.renderer
        f = jax.vmap(lambda d: rend.height_map(d, res_px))
        return self.compile(f"render{res_px}", n, f, data)

    def detect_fn(self, n: int, h288):
        from mjx_clutter import grasp as grasp_lib

        cfg = self.env.cfg.grasp
        return self.compile("detect", n, jax.vmap(lambda h: grasp_lib.detect(h, cfg)), h288)

    def physics_fn(self, n: int, data, sched, parked):
        from mjx_clutter import primitives as prim

        env = self.env
        steps = env.cfg.decision_steps

        def run(d, s, p):
            return prim.rollout(env.mjx_model, d, s, p, env.layout, steps)

        return self.compile("physics", n, jax.vmap(run), data, sched, parked)

    def env_step_fn(self, n: int, state, action, backend: str = "jax"):
        """The compiled batched env step of n worlds under `backend`'s physics."""
        name = "env_step" if backend == "jax" else f"env_step[{backend}]"
        return self.compile(name, n, self.batched_env(backend, n).step, state, action)

    # -- backends -------------------------------------------------------------------------------
    def env_for(self, backend: str):
        """The measured env's config under `backend`'s physics (one ClutterEnv per backend)."""
        import dataclasses

        from mjx_clutter.env import ClutterEnv

        if backend not in self._envs:
            cfg = dataclasses.replace(self.env.cfg, physics=backend)
            self._envs[backend] = ClutterEnv(cfg)
        return self._envs[backend]

    def batched_env(self, backend: str, n: int):
        """`BatchedEnv` of n worlds of `env_for(backend)`; under warp its first build for n
        (`ClutterEnv.with_worlds`: MuJoCo Warp's rollout for n worlds) is recorded."""
        from mjx_clutter.env import BatchedEnv

        key = f"env_rollout[{backend}]@{n}"
        t = time.perf_counter()
        benv = BatchedEnv(self.env_for(backend), n)
        if backend != "jax" and key not in self.fns:
            self._record_build(key, n, time.perf_counter() - t)
            self.fns[key] = benv
        return benv

    def _record_build(self, key: str, n: int, seconds: float) -> None:
        """A MuJoCo Warp rollout's build (its kernels' compile, first time in the process or
        from warp's kernel cache, and the graph capture) in the compile records."""
        self.compiles[key] = {
            "worlds": n,
            "lower_s": 0.0,
            "compile_s": seconds,
            "cache_hit": False,
            "bytes": None,
            "what": "MuJoCo Warp build: kernels and CUDA graph capture",
        }
        log(f"  built {key}: {seconds:.1f} s (MuJoCo Warp kernels and capture)")

    def warp_rollout(self, n: int):
        """The physics stage's `warp_physics.WarpRollout` of n worlds, one decision's steps
        (built once per count for the whole call)."""
        if n not in self._warp:
            from mjx_clutter import warp_physics

            env = self.env
            t = time.perf_counter()
            self._warp[n] = warp_physics.WarpRollout(
                env.mj_model, n, env.cfg.decision_steps, env.layout
            )
            self._record_build(f"warp_rollout@{n}", n, time.perf_counter() - t)
        return self._warp[n]

    def backend_physics_fn(self, backend: str, n: int, data, sched, parked):
        """One decision's physics of n worlds under `backend`, compiled: (data, sched, parked)
        -> (mjx.Data, f32[n] deepest contact (jax) | bool[n] overflow (warp))."""
        if backend == "jax":
            return self.physics_fn(n, data, sched, parked)
        from mjx_clutter import warp_physics

        env, wr = self.env, self.warp_rollout(n)
        steps = env.cfg.decision_steps

        def run(d, s, p):
            return warp_physics.batched_rollout(wr, env.mjx_model, d, s, p, env.layout, steps)

        return self.compile(f"physics[{backend}]", n, run, data, sched, parked)

    def env_reset(self, n: int, key):
        """State of n worlds whose next step is their reset step (env.init_state, batched)."""
        from mjx_clutter.env import BatchedEnv

        return self.compile("env_reset", n, BatchedEnv(self.env, n).reset, key)(key)

    # -- scenes ---------------------------------------------------------------------------------
    def scenes(self) -> dict:
        """Settled 8-block scenes at the largest --worlds (smaller batches take the first
        worlds): mjx.Data `data`, `parked` bool[n, 8] (none), 288x288 maps `h288`, uniform random
        push actions `action` f32[n, 4] and their push schedules `sched`."""
        if self._scenes is not None:
            return self._scenes
        import dataclasses

        from mjx_clutter import primitives as prim
        from mjx_clutter import scene

        env, n = self.env, max(self.args.worlds)
        cfg8 = dataclasses.replace(env.cfg, min_blocks=8, max_blocks=8)
        lay = env.layout
        data0 = env.init_state(jax.random.PRNGKey(0)).pipeline_state
        qadr = jnp.asarray(lay.block_qadr)[:, None] + jnp.arange(scene.BLOCK_NQ)

        def drop(key):
            q, active = scene.random_drop(key, lay, cfg8)
            return data0.replace(qpos=data0.qpos.at[qadr].set(q)), ~active

        keys = jax.random.split(jax.random.PRNGKey(1), n)
        data, parked = self.compile("drop", n, jax.vmap(drop), keys)(keys)
        park = jax.vmap(lambda _: prim.park_schedule())(jnp.arange(n))
        t = time.perf_counter()
        settle = self.physics_fn(n, data, park, parked)
        data, _ = jax.block_until_ready(settle(data, park, parked))
        log(f"  settled {n} scenes of 8 blocks ({time.perf_counter() - t:.1f} s with compile)")
        h288 = self.render_fn(288, n, data)(data)
        action = jax.random.uniform(jax.random.PRNGKey(2), (n, 4), minval=-1.0, maxval=1.0)
        push = jax.vmap(lambda a, h: prim.push_schedule(a, h, env.cfg))
        sched = self.compile("push_schedule", n, push, action, h288)(action, h288)
        self._scenes = {
            "data": data,
            "parked": parked,
            "h288": h288,
            "action": action,
            "sched": sched,
        }
        return self._scenes

    def peak(self, worlds: int | None) -> None:
        """Record the device's peak bytes in use so far (cumulative), where it reports it."""
        try:
            stats = jax.devices()[0].memory_stats() or {}
        except Exception:  # noqa: BLE001 - CPU devices have none
            stats = {}
        if stats.get("peak_bytes_in_use"):
            self.partial["peak_bytes_in_use"] = int(stats["peak_bytes_in_use"])
            self.partial["peak_worlds"] = worlds


def _train_cfg(n: int, quick: bool):
    from mjx_clutter.config import TD3Config

    # warmup_pushes=0: every stored push earns updates from the first interval, so the timed
    # intervals do the steady-state amount of learning. --quick: minibatches of 2, so that the
    # few pushes of 4 worlds reach the first update.
    return TD3Config(
        num_envs=n,
        steps_per_interval=4,
        buffer_size=max(2048, 16 * n),
        warmup_pushes=0,
        batch_size=2 if quick else 128,
        updates_per_step=0.25,
    )


# ---------------------------------------------------------------------------------------------
# Stages. Each fills b.partial (saved with b.flush() as it goes).


def _median_p90(x) -> dict:
    """{"median", "p90"} of the values x (an array over worlds), as floats."""
    return {"median": float(np.median(x)), "p90": float(np.quantile(x, 0.9))}


def _try_backend(backend: str, fn, row: dict):
    """fn()'s value under `backend`: jax's failures end the stage as before; another backend's
    are recorded as row[backend] = {"error": ...} (value None) so that jax's figures of the
    batch stay."""
    if backend == "jax":
        return fn()
    try:
        return fn()
    except Exception as e:  # noqa: BLE001 - keep the other backends' figures
        traceback.print_exc()
        row[backend] = {"error": f"{type(e).__name__}: {e}"[:400]}
        log(f"  {backend} FAILED: {row[backend]['error']}")
        return None


def _put(row: dict, backend: str, figures: dict) -> None:
    """jax's figures at the top of a per-batch entry (where they always were), another
    backend's under its name."""
    if backend == "jax":
        row.update(figures)
    else:
        row[backend] = figures


def stage_physics(b: Bench) -> None:
    import physics_backends

    from mjx_clutter.scene import GRIPPER_NQ

    assert GRIPPER_NQ == bench_cpu.GRIPPER_NQ
    env, a = b.env, b.args
    sc = b.scenes()
    steps = env.cfg.decision_steps
    out = b.partial
    out.update(steps=steps, backends=list(a.physics_list), worlds={})
    for n in sorted(a.worlds, reverse=True):
        args = (_head(sc["data"], n), _head(sc["sched"], n), sc["parked"][:n])
        row = out["worlds"][str(n)] = {}

        def one(backend, n=n, args=args, row=row):
            f = b.backend_physics_fn(backend, n, *args)
            t = timed(f, *args, reps=a.reps)
            if backend != "jax":
                t["overflow_worlds"] = int(np.sum(np.asarray(f(*args)[1])))
                t["graph_alone"] = physics_backends.graph_only(b.warp_rollout(n), n, steps)
            _put(row, backend, t)
            log(f"  physics [{backend}] {n} worlds: {n * steps / t['median_s']:,.0f} steps/s")

        for backend in a.physics_list:
            _try_backend(backend, functools.partial(one, backend), row)
        b.peak(n)
        b.flush()
    # MuJoCo C on the same states and set-points (the first c_worlds worlds).
    nc = min(a.c_worlds, max(a.worlds))
    sched = jax.device_get(_head(sc["sched"], nc))
    ctrl = bench_cpu.schedule_ctrl(sched.times, sched.values, steps)
    d = jax.device_get(_head(sc["data"], nc))
    m = env.mj_model
    states = bench_cpu.initial_states(m, d.qpos, d.qvel, sched.values[:, 0])
    reps = min(a.reps, 3)
    c, final = bench_cpu.c_rollout_rate(m, states, ctrl, a.threads, reps)
    n1 = max(1, nc // a.threads)
    one, _ = bench_cpu.c_rollout_rate(m, states[:n1], ctrl[:n1], 1, reps)
    c.update(one_thread_steps_per_s=one["steps_per_s"], one_thread_worlds=n1)
    # Same work: the blocks end where each backend's do (float64 against float32, a chaotic
    # system). jax's figures keep their keys; every backend's are under "by_backend".
    big = (sc["data"], sc["sched"], sc["parked"])
    pos = env.layout.block_qadr[:, None] + np.arange(3)
    c_pos = final[:, 1 : 1 + m.nq][:, pos]  # FULLPHYSICS state: time, qpos, ...
    c["by_backend"] = {}
    for backend in a.physics_list:
        if "error" in out["worlds"][str(max(a.worlds))].get(backend, {}):
            continue
        f = b.backend_physics_fn(backend, max(a.worlds), *big)
        end_q = np.asarray(f(*big)[0].qpos[:nc])
        diff = np.linalg.norm(c_pos - end_q[:, pos], axis=-1).max(-1)
        moved = np.linalg.norm((end_q - d.qpos)[:, pos], axis=-1).max(-1)
        agree = {"block_diff_m": _median_p90(diff), "block_moved_m": _median_p90(moved)}
        c["by_backend"][backend] = agree
        if backend == "jax":
            c.update(agree)
        log(
            f"  final block positions [{backend}]: C's within "
            f"{agree['block_diff_m']['median'] * 1e3:.2f} mm (median over worlds; blocks moved "
            f"{agree['block_moved_m']['median'] * 1e3:.1f} mm)"
        )
    out["c"] = c
    log(f"  MuJoCo C, {a.threads} threads, {nc} worlds: {c['steps_per_s']:,.0f} steps/s")
    b.flush()
    for line in bench_report.profile_text(b.res, "physics"):
        log(line)


def _env_decision(b: Bench, backend: str, step, state, act, sched, parked, row: dict):
    """The env stage at one batch under one backend: the compiled `step` timed on (state, act),
    its parts timed alone (physics of the decision's schedules `sched`, `parked` on `backend`,
    both renders of the new state, detection on its map), into row; returns the new state's
    grasp found bool[n]."""
    a, rc = b.args, b.env.cfg.render
    n = act.shape[0]
    t = timed(step, state, act, reps=a.reps)
    nxt = step(state, act)
    from mjx_clutter.env import world_info

    w = world_info(nxt)
    push, grasp = jax.device_get((w.is_push, w.is_grasp))
    t["push_fraction"] = float(np.mean(push))
    t["grasp_fraction"] = float(np.mean(grasp))
    log(f"  env step [{backend}] {n} worlds: {n / t['median_s']:,.0f} decisions/s")
    d0, d1, h = state.pipeline_state, nxt.pipeline_state, w.height
    phys = b.backend_physics_fn(backend, n, d0, sched, parked)
    t["parts"] = {
        "physics": timed(phys, d0, sched, parked, reps=a.reps),
        "render288": timed(b.render_fn(rc.grasp_res, n, d1), d1, reps=a.reps),
        "render84": timed(b.render_fn(rc.policy_res, n, d1), d1, reps=a.reps),
        "detect": timed(b.detect_fn(n, h), h, reps=a.reps),
    }
    log(
        f"  parts [{backend}]: "
        + ", ".join(f"{k} {v['median_s'] * 1e3:.2f} ms" for k, v in t["parts"].items())
    )
    _put(row, backend, t)
    return w.grasp.found


def stage_env(b: Bench) -> None:
    """The env step at each --worlds under each --physics backend, all from the same states
    and actions; at each, its parts timed alone on the same worlds and decision (physics of the
    same schedules on the step's backend, both renders of the new state, detection on the new
    288x288 map: functions the physics, depth and detect stages reuse); then the CPU pipeline on
    the first --cpu-worlds worlds of the smallest batch."""
    from mjx_clutter import scene

    env, a = b.env, b.args
    rc = env.cfg.render
    out = b.partial
    out.update(backends=list(a.physics_list), worlds={})
    src = None
    for n in sorted(a.worlds):
        key = jax.random.PRNGKey(3)
        s0 = b.env_reset(n, key)
        zeros = jnp.zeros((n, 4))
        row = out["worlds"][str(n)] = {}
        steps = {}
        for backend in a.physics_list:  # every step compiled while s0 is alive
            step = _try_backend(
                backend, functools.partial(b.env_step_fn, n, s0, zeros, backend), row
            )
            if step is not None:
                steps[backend] = step
        if not steps:
            continue
        # Every world's reset step (settled drops), under the first backend: the same states
        # for every backend's timed decision.
        state = jax.block_until_ready(next(iter(steps.values()))(s0, zeros))
        del s0
        act = jax.random.uniform(jax.random.PRNGKey(4), (n, 4), minval=-1.0, maxval=1.0)
        f = jax.vmap(functools.partial(decision_schedule, env))
        sched, parked = b.compile("decision_schedule", n, f, state, act)(state, act)
        d0 = state.pipeline_state
        for backend, step in steps.items():
            one = functools.partial(_env_decision, b, backend, step, state, act, sched, parked, row)
            found = _try_backend(backend, one, row)
            if src is None and found is not None:
                k = min(a.cpu_worlds, n)
                src = (
                    n,
                    jax.device_get((_head(d0, k), _head(sched, k), parked[:k])),
                    np.asarray(found[:k]),
                )
        del state, d0
        b.peak(n)
        b.flush()

    # The CPU pipeline on the first worlds of the smallest batch: same states, same schedules.
    n0, (data, sched, parked), found = src
    k = found.shape[0]
    ctrl = bench_cpu.schedule_ctrl(sched.times, sched.values, env.cfg.decision_steps)
    states = bench_cpu.initial_states(env.mj_model, data.qpos, data.qvel, sched.values[:, 0])
    m = env.mj_model
    init = (
        scene.build_xml(env.cfg.scene),
        [scene_body(m, i) for i in range(env.layout.n_blocks)],
        env.layout.block_geom,
        np.array(env.renderer.geomgroup, np.uint8),
        cv_rule_args(env.cfg.grasp),
        (rc.grasp_res, rc.policy_res),
        rc.table_size,
    )
    jobs = [(states[w], ctrl[w], np.asarray(parked[w])) for w in range(k)]
    cpu = bench_cpu.cpu_pipeline(init, jobs, a.threads)
    cpu["ours_found_fraction"] = float(np.mean(found))
    cpu["source_worlds"] = n0
    out["cpu"] = cpu
    log(
        f"  CPU pipeline, {a.threads} processes, {k} worlds: "
        f"{cpu['decisions_per_s']:,.1f} decisions/s"
    )
    b.flush()
    for line in bench_report.profile_text(b.res, "env"):
        log(line)


def cv_rule_args(g) -> tuple:
    """`bench_cpu.cv_detect`'s arguments after the height map, from a GraspConfig: threshold
    (m), tau (m), delta, finger clearance, thickness and width (px)."""
    return (
        g.height_threshold,
        g.tau,
        g.delta_px,
        g.finger_clearance_px,
        g.finger_thickness_px,
        g.finger_width_px,
    )


def scene_body(m, i: int) -> int:
    """Body id of block i."""
    import mujoco

    return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"block{i}")


def stage_detect(b: Bench) -> None:
    env, a = b.env, b.args
    sc = b.scenes()
    out = b.partial
    out["worlds"] = {}
    for n in sorted(a.worlds, reverse=True):
        h = sc["h288"][:n]
        f = b.detect_fn(n, h)
        t = timed(f, h, reps=a.reps)
        out["worlds"][str(n)] = t
        if n == max(a.worlds):
            out["jax_found_fraction"] = float(np.mean(np.asarray(f(h).found)))
        log(f"  detect {n} maps: {n / t['median_s']:,.0f} maps/s")
        b.flush()
    ncv = min(1024, max(a.worlds))
    maps = np.asarray(sc["h288"][:ncv])
    args = cv_rule_args(env.cfg.grasp)
    cv = bench_cpu.opencv_all_cores(maps, args, a.threads)
    k = min(64, ncv)
    t = time.perf_counter()
    for m in maps[:k]:
        bench_cpu.cv_detect((m, *args))
    cv["one_thread_per_map_s"] = (time.perf_counter() - t) / k
    out["opencv"] = cv
    log(
        f"  OpenCV, {a.threads} processes: {ncv / cv['wall_s']:,.0f} maps/s "
        f"({cv['one_thread_per_map_s'] * 1e3:.2f} ms a map on one thread)"
    )


def stage_policy(b: Bench) -> None:
    from mjx_clutter import networks
    from mjx_clutter.config import TD3Config

    a = b.args
    sc = b.scenes()
    n = max(a.worlds)
    obs = b.render_fn(b.env.cfg.render.policy_res, n, sc["data"])(sc["data"])[..., None]
    # The baseline is XLA's convolution throughout, whatever the backend's default.
    actor, _ = networks.make_networks(TD3Config(), space_to_depth=False)
    params = jax.jit(actor.init)(jax.random.PRNGKey(0), obs[:1])
    big = b.compile("actor", n, actor.apply, params, obs)
    one = b.compile("actor", 1, actor.apply, params, obs[:1])
    b.partial.update(
        batch=n,
        batch_t=timed(big, params, obs, reps=a.reps),
        single_t=timed(one, params, obs[:1], reps=a.reps),
    )
    log(
        f"  policy: {b.partial['batch_t']['median_s'] * 1e3:.3f} ms for {n} images, "
        f"{b.partial['single_t']['median_s'] * 1e3:.3f} ms for one"
    )
    # Levers on the same parameters and images: the first layer regrouped (space to depth, the
    # same function) and one-pass bf16 products; each with its largest action difference.
    ref = np.asarray(big(params, obs))
    s2d = actor.clone(space_to_depth=True)
    variants = {}
    for name, net, prec in (
        ("space_to_depth", s2d, None),
        ("bf16", actor, "bfloat16"),
        ("space_to_depth+bf16", s2d, "bfloat16"),
    ):
        with jax.default_matmul_precision(prec):
            f = b.compile(f"actor[{name}]", n, net.apply, params, obs)
        t = timed(f, params, obs, reps=a.reps)
        t["max_abs_action_diff"] = float(np.max(np.abs(np.asarray(f(params, obs)) - ref)))
        variants[name] = t
        log(
            f"  policy [{name}]: {t['median_s'] * 1e3:.3f} ms for {n} images, "
            f"max |action - f32 default| {t['max_abs_action_diff']:.1e}"
        )
    b.partial["variants"] = variants


def stage_depth(b: Bench) -> None:
    env, a = b.env, b.args
    sc = b.scenes()
    rend = env.renderer
    out = b.partial
    out["worlds"] = {}
    rc = env.cfg.render
    for n in sorted(a.worlds, reverse=True):
        d = _head(sc["data"], n)
        out["worlds"][str(n)] = {
            f"r{r}": timed(b.render_fn(r, n, d), d, reps=a.reps)
            for r in (rc.policy_res, rc.grasp_res)
        }
        log(
            f"  render {n} worlds: "
            + ", ".join(
                f"{k} {v['median_s'] * 1e3:.2f} ms" for k, v in out["worlds"][str(n)].items()
            )
        )
        b.flush()
    big, mid = max(a.worlds), min(a.worlds)
    for r, n in ((rc.policy_res, big), (rc.grasp_res, mid)):
        d = _head(sc["data"], n)
        f = jax.vmap(lambda x, r=r: rend.render_mjx_ray(env.mjx_model, x, r).height)
        t = timed(b.compile(f"mjx_ray{r}", n, f, d), d, reps=a.reps)
        out[f"mjx_ray_{r}"] = {"worlds": n, **t}
        log(f"  vmap(mjx.ray) {r}x{r}, {n} worlds: {t['median_s'] * 1e3:.2f} ms")
        b.flush()


class HostReplay:
    """A replay buffer in host numpy, as CleanRL (SB3's ReplayBuffer) keeps one: float32
    observations f32[capacity, H, W, C], FIFO with wraparound, uniform sampling with replacement
    from the filled part."""

    def __init__(self, capacity: int, obs_shape: tuple, action_dim: int, seed: int = 0):
        self.cap = capacity
        self.data = {
            "obs": np.zeros((capacity, *obs_shape), np.float32),
            "action": np.zeros((capacity, action_dim), np.float32),
            "reward": np.zeros(capacity, np.float32),
            "next_obs": np.zeros((capacity, *obs_shape), np.float32),
            "done": np.zeros(capacity, bool),
        }
        self.pos = self.size = 0
        self.rng = np.random.default_rng(seed)

    def add(self, mask: np.ndarray, **rows) -> int:
        """Store the rows of a batch (arrays named as `replay.Transition`'s fields) where mask
        (bool[n]) holds; returns how many."""
        sel = np.nonzero(mask)[0]
        idx = (self.pos + np.arange(sel.size)) % self.cap
        for k, v in rows.items():
            self.data[k][idx] = np.asarray(v)[sel]
        self.pos = (self.pos + sel.size) % self.cap
        self.size = min(self.cap, self.size + sel.size)
        return int(sel.size)

    def sample(self, batch: int) -> dict:
        """batch rows drawn uniformly (with replacement) from the filled part, as numpy arrays."""
        j = self.rng.integers(0, self.size, batch)
        return {k: v[j] for k, v in self.data.items()}


def stage_cleanrl(b: Bench) -> None:
    """The training loop as CleanRL's td3_continuous_action_jax.py structures it, around the
    same jitted pieces: per decision the actor's actions come to the host and go back to the
    jitted env step, the transition comes to the host into a numpy replay buffer, and every owed
    update samples a minibatch in numpy and sends it to the jitted TD3 update. Update-to-data
    ratio and credit as in `td3.make_train`."""
    from mjx_clutter import choosers, losses, replay
    from mjx_clutter.env import world_info

    a = b.args
    out = b.partial
    out["worlds"] = {}
    for n in a.cleanrl_worlds:
        cfg = _train_cfg(n, a.quick)
        key = jax.random.PRNGKey(5)
        s0 = b.env_reset(n, key)
        zeros = jnp.zeros((n, 4))
        step = b.env_step_fn(n, s0, zeros)
        obs_shape = tuple(s0.obs.shape[1:])
        ts, example = update_inputs(cfg, obs_shape, key)
        update = b.compile("td3_update", cfg.batch_size, losses.make_update(cfg), ts, example)
        act_fn = functools.partial(choosers.make_act(cfg), noise_std=cfg.expl_noise, noise_a3=True)
        act = b.compile("act", n, act_fn, ts.actor_params, s0.obs, key)
        bs = cfg.batch_size
        buf = HostReplay(cfg.buffer_size, obs_shape, 4)
        state = step(s0, zeros)  # every world's reset step
        obs = np.asarray(state.obs)
        credit, pushes, updates = 0.0, 0, 0
        n_dec = cfg.steps_per_interval * a.train_reps
        t = None
        for i in range(n_dec + 1):
            if i == 1:  # decision 0 was the warm-up (first transfers and updates)
                jax.block_until_ready(ts)
                t, pushes, updates = time.perf_counter(), 0, 0
            key, k = jax.random.split(key)
            action = np.asarray(act(ts.actor_params, jnp.asarray(obs), k))
            state = step(state, jnp.asarray(action))
            next_obs, reward, done, push = jax.device_get(
                (state.obs, state.reward, state.done, world_info(state).is_push)
            )
            stored = buf.add(
                push, obs=obs, action=action, reward=reward, next_obs=next_obs, done=done
            )
            pushes += stored
            if buf.size >= bs:
                credit += cfg.updates_per_step * stored
            while credit >= 1.0:
                batch = replay.Transition(
                    **{k_: jnp.asarray(v) for k_, v in buf.sample(bs).items()}
                )
                ts, _ = update(ts, batch)
                credit -= 1.0
                updates += 1
            obs = next_obs
        jax.block_until_ready(ts)
        wall = time.perf_counter() - t
        out["worlds"][str(n)] = {
            "steps": n_dec,
            "wall_s": wall,
            "decisions_per_s": n * n_dec / wall,
            "pushes_per_s": pushes / wall,
            "updates_per_s": updates / wall,
        }
        log(
            f"  CleanRL structure, {n} worlds: {n * n_dec / wall:,.0f} decisions/s, "
            f"{pushes / wall:,.0f} pushes/s, {updates / wall:,.1f} updates/s"
        )
        del s0, state, ts, buf
        b.peak(n)
        b.flush()


def update_inputs(cfg, obs_shape: tuple, key: jax.Array):
    """(a fresh train state, a zero minibatch of cfg.batch_size): what a timed TD3 update takes,
    shared by the cleanrl stage and `learner_parts`."""
    from mjx_clutter import losses, replay

    ts = jax.jit(functools.partial(losses.create_train_state, cfg, obs_shape=obs_shape))(key)
    bs = cfg.batch_size
    example = replay.Transition(
        obs=jnp.zeros((bs, *obs_shape)),
        action=jnp.zeros((bs, 4)),
        reward=jnp.zeros(bs),
        next_obs=jnp.zeros((bs, *obs_shape)),
        done=jnp.zeros(bs, bool),
    )
    return ts, example


SCAN_UPDATES = 16
"""TD3 updates in the program `learner_parts` times: as in the interval's update loop, no
dispatch between them (even, so critic-only and critic + actor steps alternate evenly)."""


def learner_parts(b: Bench, cfg, n: int, obs) -> dict:
    """The learner's parts of a training decision timed alone: one TD3 update on a minibatch
    (`losses.make_update`; "median_s" a `lax.scan` of SCAN_UPDATES updates over their count,
    since one jitted call an update also times its dispatch) and acting on the n worlds' images
    obs f32[n, H, W, C] (`choosers.make_explore`)."""
    from mjx_clutter import choosers, losses

    a = b.args
    key = jax.random.PRNGKey(7)
    ts, example = update_inputs(cfg, tuple(obs.shape[1:]), key)
    update = losses.make_update(cfg)

    def updates(ts, batch):
        return jax.lax.scan(lambda t, _: (update(t, batch)[0], None), ts, None, SCAN_UPDATES)[0]

    many = b.compile("td3_updates", cfg.batch_size, updates, ts, example)
    t = timed(many, ts, example, reps=a.reps)
    explore = b.compile("explore", n, choosers.make_explore(cfg), ts, obs, key)
    return {
        "update": {"median_s": t["median_s"] / SCAN_UPDATES, "scan": SCAN_UPDATES},
        "explore": timed(explore, ts, obs, key, reps=a.reps),
    }


def stage_train(b: Bench) -> None:
    """`td3.make_train` intervals at each --train-worlds under each --physics backend, and the
    learner's parts timed alone (`learner_parts`) for the profile of an interval."""
    from mjx_clutter import td3

    a = b.args
    out = b.partial
    out.update(backends=list(a.physics_list), worlds={})
    for n in a.train_worlds:
        cfg = _train_cfg(n, a.quick)
        out["steps_per_interval"] = cfg.steps_per_interval
        row = out["worlds"][str(n)] = {}

        def one(backend, n=n, cfg=cfg, row=row):
            tag = "" if backend == "jax" else f"[{backend}]"
            benv = b.batched_env(backend, n)
            init, interval = td3.make_train(benv, cfg, donate=True)
            key = jax.random.PRNGKey(6)
            # init's two programs (td3.make_train), each compiled ahead of time for the table
            (env_state, policy_ep), k = b.compile(f"train_init_worlds{tag}", n, init.worlds, key)(
                key
            )
            learner = b.compile(f"train_init_learner{tag}", n, init.learner, k, env_state.obs)
            ts, buf = learner(k, env_state.obs)
            carry = td3.Carry(
                train_state=ts, env_state=env_state, buffer=buf, policy_episode=policy_ep
            )
            f = b.compile(f"train_interval{tag}", n, interval, carry)
            carry, m = f(carry)  # warm-up: includes every world's reset step
            jax.block_until_ready(m)
            ts, pushes, upd = [], [], []
            for _ in range(a.train_reps):
                t = time.perf_counter()
                carry, m = f(carry)
                m = jax.device_get(m)
                ts.append(time.perf_counter() - t)
                pushes.append(float(m["pushes"]))
                upd.append(float(m["updates"]))
            med = float(np.median(ts))
            _put(
                row,
                backend,
                {
                    "interval_s": med,
                    "times_s": ts,
                    "decisions_per_s": n * cfg.steps_per_interval / med,
                    "pushes_per_s": float(np.median(pushes)) / med,
                    "updates_per_s": float(np.median(upd)) / med,
                    "updates_per_interval": float(np.median(upd)),
                },
            )
            if "learner" not in row:
                row["learner"] = learner_parts(b, cfg, n, carry.env_state.obs)
            del carry
            v = row if backend == "jax" else row[backend]
            log(
                f"  train [{backend}] {n} worlds: {v['pushes_per_s']:,.0f} pushes/s, "
                f"{v['updates_per_s']:,.1f} updates/s"
            )

        for backend in a.physics_list:
            _try_backend(backend, functools.partial(one, backend), row)
        b.peak(n)
        b.flush()
    for line in bench_report.profile_text(b.res, "train"):
        log(line)


def lever_configs(overrides: dict):
    """A levers variant's (SceneConfig, EnvConfig): the defaults with `overrides` set."""
    import dataclasses

    from mjx_clutter.config import EnvConfig

    base = EnvConfig(physics="jax")  # the variants time MJX's physics
    scene = dataclasses.replace(
        base.scene, **{k: v for k, v in overrides.items() if k not in LEVER_ENV_FIELDS}
    )
    env = {k: v for k, v in overrides.items() if k in LEVER_ENV_FIELDS}
    return scene, dataclasses.replace(base, scene=scene, **env)


def stage_levers(b: Bench) -> None:
    """One push decision at the largest --worlds under each --levers variant, on the scenes of
    `Bench.scenes` dropped from the same keys and settled under the variant's own physics, with
    the same random actions. "default" is the physics stage's program on its scenes; "noise" the
    same with the settled blocks moved by 1e-6 m along x: float32 physics of stacked blocks is
    chaotic, so that is the floor of how far a variant's blocks end from the default's."""
    from mjx_clutter.env import ClutterEnv

    a = b.args
    n = max(a.worlds)
    out = b.partial
    out.update(batch=n, variants={})
    ref = None
    for name in ("default", "noise", *a.lever_list):
        ov = LEVERS.get(name, {})
        vb = b if not ov else Bench(a, {}, b.run_id, env=ClutterEnv(lever_configs(ov)[1]))
        sc = vb.scenes()
        physics = vb.physics_fn(n, sc["data"], sc["sched"], sc["parked"])
        data = sc["data"]
        if name == "noise":
            qx = jnp.asarray(b.env.layout.block_qadr)  # each block's x coordinate in qpos
            data = data.replace(qpos=data.qpos.at[:, qx].add(1e-6))
        t = timed(physics, data, sc["sched"], sc["parked"], reps=a.reps)
        end, deepest = physics(data, sc["sched"], sc["parked"])
        pos = np.asarray(end.qpos)[:, vb.env.layout.block_qadr[:, None] + np.arange(3)]
        steps = vb.env.cfg.decision_steps
        row = {
            "overrides": ov,
            **t,
            "steps": steps,
            "steps_per_s": n * steps / t["median_s"],
            "deepest_m": float(np.min(np.asarray(deepest))),
            "finite": bool(np.isfinite(pos).all()),
        }
        if ref is None:
            ref = pos
        else:
            diff = np.linalg.norm(pos - ref, axis=-1).max(-1) * 1e3
            row["block_diff_mm"] = _median_p90(diff)
        if vb is not b:
            for key, info in vb.compiles.items():
                fn, _, batch = key.rpartition("@")
                b.compiles[f"{fn}[{name}]@{batch}"] = info
        out["variants"][name] = row
        log(f"  levers [{name}]: {row['steps_per_s']:,.0f} steps/s")
        del vb, sc, data, end
        b.flush()


def stage_runs(b: Bench) -> None:
    """--runs runs' TD3 updates (one `losses.make_update` on a random minibatch of 84x84 depth
    images each) and acting (`choosers.make_act` on min(--train-worlds) images a run): vmapped over
    the runs, as `td3.make_train_runs` does (each run's networks are data, so every convolution
    is a grouped one over the runs), against `lax.map` over them and one run's time times R;
    with the largest difference between the vmapped and mapped results."""
    from mjx_clutter import choosers, losses, replay
    from mjx_clutter.config import TD3Config

    a = b.args
    r, w = a.runs, min(a.train_worlds)
    cfg = TD3Config(batch_size=2 if a.quick else TD3Config.batch_size)
    upd, act = losses.make_update(cfg), choosers.make_act(cfg)
    keys = jax.random.split(jax.random.PRNGKey(0), r)
    ts = jax.jit(jax.vmap(lambda k: losses.create_train_state(cfg, k, (84, 84, 1))))(keys)
    k = jax.random.split(jax.random.PRNGKey(1), 5)
    bs = cfg.batch_size
    # Heights of 0-8 cm, like the env's depth observations.
    batch = replay.Transition(
        obs=jax.random.uniform(k[0], (r, bs, 84, 84, 1)) * 0.08,
        action=jax.random.uniform(k[1], (r, bs, 4), minval=-1, maxval=1),
        reward=jax.random.uniform(k[2], (r, bs)),
        next_obs=jax.random.uniform(k[3], (r, bs, 84, 84, 1)) * 0.08,
        done=jnp.zeros((r, bs), bool),
    )
    obs = jax.random.uniform(k[4], (r, w, 84, 84, 1)) * 0.08
    rngs = jax.random.split(jax.random.PRNGKey(2), r)

    def act_one(p, o, key):
        return act(p, o, key, cfg.expl_noise)

    def mapped(f):
        return lambda *xs: jax.lax.map(lambda y: f(*y), xs)

    first = jax.tree.map(lambda x: x[0], (ts, batch))
    out = b.partial
    out.update(runs=r, images=w, batch=bs)
    results = {}
    for what, f, args, n in (
        ("update_vmap", jax.vmap(upd), (ts, batch), r),
        ("update_map", mapped(upd), (ts, batch), r),
        ("update_one", upd, first, 1),
        ("act_vmap", jax.vmap(act_one), (ts.actor_params, obs, rngs), r),
        ("act_map", mapped(act_one), (ts.actor_params, obs, rngs), r),
        ("act_one", act_one, (first[0].actor_params, obs[0], rngs[0]), 1),
    ):
        c = b.compile(what, n, f, *args)
        out[what] = timed(c, *args, reps=a.reps)
        results[what] = c(*args)
        log(f"  runs [{what}]: {out[what]['median_s'] * 1e3:.2f} ms")
        b.flush()
    tv, tm = results["update_vmap"][0], results["update_map"][0]
    pairs = zip(jax.tree.leaves(tv.critic_params), jax.tree.leaves(tm.critic_params), strict=True)
    out["update_max_diff"] = max(float(jnp.max(jnp.abs(x - y))) for x, y in pairs)
    out["act_max_diff"] = float(jnp.max(jnp.abs(results["act_vmap"] - results["act_map"])))


STAGE_FNS = {
    "physics": stage_physics,
    "env": stage_env,
    "detect": stage_detect,
    "policy": stage_policy,
    "depth": stage_depth,
    "cleanrl": stage_cleanrl,
    "train": stage_train,
    "levers": stage_levers,
    "runs": stage_runs,
}


# ---------------------------------------------------------------------------------------------


def write_report(res: dict, args, plot: bool = True) -> None:
    """The Markdown block (between the markers of --out) and, with `plot`, the PNG, from the
    results."""
    if plot:
        bench_report.plot(res, args.plot)
    rel = os.path.relpath(args.plot, args.out.parent) if args.plot.exists() else None
    bench_report.write_markdown(args.out, bench_report.render(res, rel))


def _meta(args, argv) -> dict:
    import mujoco

    from mjx_clutter import metrics

    v = metrics.versions()
    dev = jax.devices()[0]
    return {
        "date": datetime.date.today().isoformat(),
        "device": str(dev.device_kind),
        "platform": dev.platform,
        "jax": jax.__version__,
        "mujoco": mujoco.__version__,
        "mujoco_mjx": v["mujoco-mjx"] or "n/a",
        "warp": v["warp-lang"],
        "physics": list(args.physics_list),
        "python": platform.python_version(),
        "cpu_threads": os.cpu_count(),
        "baseline_threads": args.threads,
        "xla_flags": os.environ.get("XLA_FLAGS", "").strip(),
        # Relative to the checkout: the results file is committed, the machine's paths are not.
        "compilation_cache": None if args.no_cache else str(CACHE_DIR.relative_to(ROOT)),
        "argv": [_relative(a) for a in (sys.argv[1:] if argv is None else argv)],
    }


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.report_only:
        res = bench_report.load(args.json)
        write_report(res, args)
        log(f"report from {args.json} written to {args.out} and {args.plot}")
        return 0
    if not args.no_cache:
        jax.config.update("jax_compilation_cache_dir", str(CACHE_DIR))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    try:
        jax.monitoring.register_event_listener(_on_event)
    except AttributeError:  # an older jax: cache hits then go unmarked
        log("jax.monitoring has no event listeners: cache hits are not marked")
    res, note = bench_report.merge_base(bench_report.load(args.json), args.quick)
    if note:
        log(f"{args.json}: {note}")
    run_id = datetime.datetime.now().isoformat(timespec="seconds")
    res["runs"][run_id] = _meta(args, argv)
    log(
        f"device {res['runs'][run_id]['device']}; stages {', '.join(args.stage_list)}; "
        f"physics {', '.join(args.physics_list)}; "
        f"worlds {args.worlds}, train {args.train_worlds}, cleanrl {args.cleanrl_worlds}"
    )
    b = Bench(args, res, run_id)
    failed = []
    for stage in args.stage_list:
        t = time.perf_counter()
        log(f"{stage}: start")
        b.stage, b.partial, b.compiles = stage, {}, {}
        b.old = res["stages"].get(stage)
        try:
            STAGE_FNS[stage](b)
        except Exception as e:  # noqa: BLE001 - keep what the other stages can still measure
            traceback.print_exc()
            b.partial["error"] = f"{type(e).__name__}: {e}"[:400]
            failed.append(stage)
            log(f"{stage}: FAILED after {time.perf_counter() - t:.1f} s: {b.partial['error']}")
        else:
            log(f"{stage}: done in {time.perf_counter() - t:.1f} s")
        b.flush(plot=True)
        b.stage = None
    log(f"all done: {args.json}, {args.out}, {args.plot}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
