"""Data-parallel scaling of the training loop: pushes/s and updates/s on 1, 2, 4, ... devices.

    python bench/scaling.py                                  # 1, 2, 4, ... up to every GPU
    python bench/scaling.py --devices 1,2,4,8 --worlds-per-device 1024 --batch-size 1024
    XLA_FLAGS=--xla_force_host_platform_device_count=4 python bench/scaling.py --probe  # CPU

Weak scaling: every device steps `--worlds-per-device` worlds, so d devices step d times the
worlds; the global minibatch (`--batch-size`) and the update-to-data ratio stay fixed, so the
updates per decision grow with the worlds (they run one after another). For each device count:
one warm-up interval (compile time reported apart), then the median of `--intervals` timed
intervals. Prints one JSON line per device count: pushes/s, decisions/s, updates/s, the
interval's median seconds, and efficiency = pushes/s / (d x pushes/s a device of the first
count, normally 1).
`--probe` uses the probe env of the tests (no physics: it times the learning side alone).
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))  # --probe's env lives beside the tests (probe_envs)

import jax  # noqa: E402
import numpy as np  # noqa: E402

from mjx_clutter import metrics  # noqa: E402


def run(devices: int, args) -> dict:
    from mjx_clutter import sharding, td3
    from mjx_clutter.config import EnvConfig, TD3Config

    n_env = devices * args.worlds_per_device
    if args.probe:
        import probe_envs
        from brax.envs.wrappers.training import VmapWrapper

        benv = VmapWrapper(probe_envs.ContextBandit(side=36), batch_size=n_env)
        small = {"trunk_channels": (4, 8), "hidden": 16}
    else:
        from mjx_clutter.env import BatchedEnv, ClutterEnv

        benv = BatchedEnv(ClutterEnv(EnvConfig(scenario=args.scenario)), n_env)
        small = {}
    cfg = TD3Config(
        num_envs=n_env,
        batch_size=args.batch_size,
        buffer_size=max(args.buffer_size, n_env),
        warmup_pushes=0,  # time updates from the first interval on
        steps_per_interval=args.steps_per_interval,
        **small,
    )
    if args.updates_per_step is not None:
        cfg = dataclasses.replace(cfg, updates_per_step=args.updates_per_step)
    mesh = None if devices == 1 else sharding.make_mesh(devices)
    init, interval = td3.make_train(benv, cfg, mesh=mesh)
    carry = init(jax.random.PRNGKey(0))
    t = time.perf_counter()
    carry, m = interval(carry)
    jax.block_until_ready(carry)
    first = time.perf_counter() - t
    secs, pushes, updates = [], [], []
    for _ in range(args.intervals):
        t = time.perf_counter()
        carry, m = interval(carry)
        m = jax.device_get(m)  # blocks
        secs.append(time.perf_counter() - t)
        pushes.append(float(m["pushes"]))
        updates.append(float(m["updates"]))
    med = float(np.median(secs))
    return {
        "devices": devices,
        "worlds": n_env,
        "batch_size": cfg.batch_size,
        "interval_s": med,
        "compile_s": max(first - med, 0.0),
        "pushes_per_s": float(np.sum(pushes) / np.sum(secs)),
        "decisions_per_s": n_env * cfg.steps_per_interval / med,
        "updates_per_s": float(np.sum(updates) / np.sum(secs)),
        "device": str(jax.devices()[0].device_kind),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--devices", default=None, help="comma-separated counts (default 1, 2, 4, ...)")
    p.add_argument("--worlds-per-device", type=int, default=1024)
    p.add_argument("--batch-size", type=int, default=128, help="global minibatch")
    p.add_argument("--buffer-size", type=int, default=100_000)
    p.add_argument("--updates-per-step", type=float, default=None)
    p.add_argument("--steps-per-interval", type=int, default=8)
    p.add_argument("--intervals", type=int, default=5)
    p.add_argument("--scenario", default="random")
    p.add_argument("--probe", action="store_true", help="the tests' probe env, tiny networks")
    args = p.parse_args(argv)
    if args.probe and args.worlds_per_device == 1024:
        args.worlds_per_device, args.buffer_size = 16, 4096
    n = jax.device_count()
    counts = (
        [int(c) for c in args.devices.split(",")]
        if args.devices
        else [2**i for i in range(n.bit_length()) if 2**i <= n]
    )
    base = None  # pushes/s per device of the first count
    for d in counts:
        r = run(d, args)
        base = base or r["pushes_per_s"] / d
        r["efficiency"] = r["pushes_per_s"] / (d * base)
        print(metrics.dumps(r, indent=None), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
