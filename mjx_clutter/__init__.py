"""mjx_clutter: clutter clearing with TD3 pushes and rule-based grasps in JAX and MuJoCo MJX."""

import os as _os

__version__ = "0.1.0"

# On small CPUs a jitted vmap of a scanned mjx.step was seen to hang at 0% CPU under XLA's
# concurrency-optimised CPU scheduler. XLA reads its flags when jax starts its first backend, not
# at `import jax`, so importing this package before any jax computation is enough (a no-op on
# GPUs). An explicit setting of the flag in XLA_FLAGS is left alone.
_FLAG = "xla_cpu_enable_concurrency_optimized_scheduler"
if _FLAG not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = f"{_os.environ.get('XLA_FLAGS', '')} --{_FLAG}=false".strip()
