"""mjx_clutter: clutter clearing with TD3 pushes and rule-based grasps in JAX and MuJoCo MJX.

The modules in layers; each imports from its own layer or those before it (tests/test_layout.py
checks it, and that no import cycle and no import of the top-level scripts or bench/ exists):

- simulation: scene (the MJCF model, arrangements), render (height maps and colour images),
  primitives (push and grasp set-point schedules, the rollout), env (`ClutterEnv`, one decision
  a step). env and primitives also call perception: the env detects grasps on the images it
  renders, and the push's edge guard labels the map's regions as the detector does;
- perception: grasp (the morphology grasp detector, on render's pixel frame);
- learning: networks (actor, critics), replay (the buffer), losses (the TD3 learner's state
  and update), choosers (how a push is chosen from a policy), td3 (the jitted training loop),
  symmetry (the table's symmetries), sharding (data parallelism), brax_wrappers (the env in
  the observation forms brax's own agents take);
- run-time: config, cli and metrics, which every layer may import, and checkpoint (orbax
  checkpoints of the learner);
- analysis: evaluate (the paper's metrics over episodes, episode strips), failures (why
  episodes failed), viz (pictures).
"""

import contextlib as _contextlib
import importlib.machinery as _machinery
import io as _io
import os as _os
import sys as _sys

__version__ = "0.1.0"

# On small CPUs a jitted vmap of a scanned mjx.step was seen to hang at 0% CPU under XLA's
# concurrency-optimised CPU scheduler. XLA reads its flags when jax starts its first backend, not
# at `import jax`, so importing this package before any jax computation is enough (a no-op on
# GPUs). An explicit setting of the flag in XLA_FLAGS is left alone.
_FLAG = "xla_cpu_enable_concurrency_optimized_scheduler"
if _FLAG not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = f"{_os.environ.get('XLA_FLAGS', '')} --{_FLAG}=false".strip()

# mujoco.mjx.warp prints (on stdout, not through logging) two lines when the optional warp-lang
# package is absent, which MJX on CPU and CUDA does not need: they came before the one-line error
# a script promises. Only those two exact lines are dropped, and only from that module's import,
# so a warp that is installed but broken is still reported, as is any other output. The filter is
# a finder on sys.meta_path (pure Python: nothing of mujoco is imported here), so it acts when
# mujoco.mjx is imported after this package, as every import of an mjx_clutter module does.
WARP_ABSENT_LINES = frozenset(
    f"Failed to import {name}: No module named 'warp'" for name in ("warp", "mujoco_warp")
)


def drop_warp_absent_lines(text: str) -> str:
    """`text` without the lines of WARP_ABSENT_LINES (the rest, line ends included, as it was)."""
    keep = [ln for ln in text.splitlines(True) if ln.rstrip("\r\n") not in WARP_ABSENT_LINES]
    return "".join(keep)


class _QuietWarpLoader:
    """The loader of mujoco.mjx.warp, run with its printed output filtered."""

    def __init__(self, loader):
        self._loader = loader

    def __getattr__(self, name):
        return getattr(self._loader, name)

    def create_module(self, spec):
        return self._loader.create_module(spec)

    def exec_module(self, module):
        buf = _io.StringIO()
        try:
            with _contextlib.redirect_stdout(buf):
                self._loader.exec_module(module)
        finally:
            _sys.stdout.write(drop_warp_absent_lines(buf.getvalue()))


class _QuietWarpFinder:
    """Finds mujoco.mjx.warp as the path finder does, with a `_QuietWarpLoader`."""

    NAME = "mujoco.mjx.warp"

    @classmethod
    def find_spec(cls, fullname, path=None, target=None):
        if fullname != cls.NAME:
            return None
        spec = _machinery.PathFinder.find_spec(fullname, path, target)
        if spec is not None and spec.loader is not None:
            spec.loader = _QuietWarpLoader(spec.loader)
        return spec


if not any(isinstance(f, type) and f.__name__ == "_QuietWarpFinder" for f in _sys.meta_path):
    _sys.meta_path.insert(0, _QuietWarpFinder)

COMPILE_CACHE_HELP = (
    "Directory of JAX's persistent compilation cache: a later run of the same program loads "
    "what this one compiled instead of compiling it again. 'auto': $JAX_COMPILATION_CACHE_DIR "
    "if set, else $XDG_CACHE_HOME/mjx_clutter/xla (~/.cache when unset); 'off': no cache."
)


def use_compile_cache(directory: str = "auto") -> str | None:
    """Turns on JAX's persistent compilation cache in `directory` (see COMPILE_CACHE_HELP).

    Programs that take a second or more to compile (JAX's default threshold) are written there
    and loaded by later processes that compile the same program on the same backend. Call it
    before the first jitted computation. Returns the directory used, or None for 'off'.
    """
    if directory == "off":
        return None
    if directory == "auto":
        directory = _os.environ.get("JAX_COMPILATION_CACHE_DIR") or _os.path.join(
            _os.environ.get("XDG_CACHE_HOME") or _os.path.expanduser("~/.cache"),
            "mjx_clutter",
            "xla",
        )
    import jax

    jax.config.update("jax_compilation_cache_dir", directory)
    return directory
