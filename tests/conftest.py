"""Test setup shared by every module.

The XLA flag must be set before jax is imported: on small CPUs a jitted vmap of a `lax.scan` over
`mjx.step` was seen to hang at 0% CPU with the concurrency-optimised scheduler.
"""

import os

os.environ.setdefault("XLA_FLAGS", "")
if "xla_cpu_enable_concurrency_optimized_scheduler" not in os.environ["XLA_FLAGS"]:
    os.environ["XLA_FLAGS"] += " --xla_cpu_enable_concurrency_optimized_scheduler=false"
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import pathlib  # noqa: E402

import jax  # noqa: E402

_CACHE = pathlib.Path(__file__).resolve().parent.parent / ".jax_cache"
# The same cache for subprocesses (train.py / eval.py runs), through JAX's environment options.
os.environ["JAX_COMPILATION_CACHE_DIR"] = str(_CACHE)
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "1"
os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

# Subprocesses (train.py / eval.py runs) see no warp-lang: mujoco.mjx would import MuJoCo Warp
# in each (6.5 s on two cores) for the jax physics they run. Tests of warp run in this process,
# or pass `with_warp(env)` to their child.
NO_WARP = str(pathlib.Path(__file__).resolve().parent / "no_warp")
os.environ["PYTHONPATH"] = os.pathsep.join(
    [NO_WARP, *[p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]]
)


def with_warp(env: dict) -> dict:
    """`env` (a copy of os.environ) with warp-lang visible again on PYTHONPATH."""
    paths = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p and p != NO_WARP]
    return {**env, "PYTHONPATH": os.pathsep.join(paths)}


import importlib.util  # noqa: E402
import sys  # noqa: E402

import pytest  # noqa: E402

_BENCH = pathlib.Path(__file__).resolve().parent.parent / "bench"
# The costly modules on a cold compilation cache (as CI starts) first, the rest after them in
# their own order: pytest-xdist's loadfile hands whole modules to the workers in collection order,
# and a long module handed out last keeps one worker busy after the other has finished.
# test_scene is early so that test_primitives, late, loads their shared rollout from the cache.
_SLOW_FIRST = ("test_train", "test_eval", "test_scene", "test_td3", "test_env", "test_sharding")


def pytest_configure(config):
    # Else xdist orders the modules by their number of tests, which says nothing of their cost.
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(items):
    rank = {name: k for k, name in enumerate(_SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.stem, len(rank)))  # stable: tests keep order


@pytest.fixture(scope="session")
def bench_script():
    """`load(name)`: the bench/ script `name`.py as a module (bench/ is no package), loaded once
    per session under the module name "bench_<name>"."""
    loaded = {}

    def load(name: str):
        if name not in loaded:
            spec = importlib.util.spec_from_file_location(f"bench_{name}", _BENCH / f"{name}.py")
            mod = importlib.util.module_from_spec(spec)
            sys.modules[spec.name] = mod  # a dataclass looks its module up while being built
            spec.loader.exec_module(mod)
            loaded[name] = mod
        return loaded[name]

    return load


@pytest.fixture(scope="session")
def rollout4():
    """One compiled batched rollout (4 worlds, one decision's physics) of the default scene,
    shared by the primitive and stability tests: MJX compiles cost most of the suite's time.

    Returns a dict: model (mujoco.MjModel), layout, put (blocks qpos f32[n, 7] -> mjx.Data with
    the gripper parked), run(data[4], schedule[4], parked bool[4, n]) -> (data, deepest[4]).
    """
    import jax.numpy as jnp
    import mujoco
    from mujoco import mjx

    from mjx_clutter import primitives as prim
    from mjx_clutter import scene
    from mjx_clutter.config import EnvConfig

    cfg = EnvConfig()
    m = scene.build_model(cfg.scene)
    mm = mjx.put_model(m)
    lay = scene.layout(m, cfg.scene)

    def put(block_qpos):
        d = mujoco.MjData(m)
        d.qpos[: scene.GRIPPER_NQ] = scene.GRIPPER_PARK
        d.ctrl[:] = scene.GRIPPER_PARK[:5]
        for i in range(lay.n_blocks):
            d.qpos[lay.block_qadr[i] : lay.block_qadr[i] + scene.BLOCK_NQ] = block_qpos[i]
        return mjx.put_data(m, d)

    run = jax.jit(jax.vmap(lambda d, s, p: prim.rollout(mm, d, s, p, lay, cfg.decision_steps)))
    return {
        "model": m,
        "layout": lay,
        "put": put,
        "run": run,
        "stack": lambda xs: jax.tree.map(lambda *x: jnp.stack(x), *xs),
    }
