"""Compile-time probe on the GPU: where compile time goes, with and without XLA autotuning.

    python bench/probe_compile.py detect        # detector stages at 4096 maps
    python bench/probe_compile.py train 1024 60 # train-interval compile, then 60 s of training

Prints one JSON line per measurement. Set XLA_FLAGS before calling to compare flags.
"""

from __future__ import annotations

import json
import os
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402


def synthetic_maps(n: int, res: int = 288, seed: int = 0) -> np.ndarray:
    """n height maps of up to 8 rotated 4x4 / 4x8 cm blocks (m), some stacked."""
    import cv2

    rng = np.random.default_rng(seed)
    px = res / 0.4
    out = np.zeros((n, res, res), np.float32)
    for i in range(n):
        for _ in range(rng.integers(1, 9)):
            w, h = 0.04 * px, (0.08 if rng.random() < 0.5 else 0.04) * px
            c = rng.uniform(0.15, 0.85, 2) * res
            box = cv2.boxPoints(((c[0], c[1]), (w, h), rng.uniform(0, 180))).astype(np.int32)
            layer = np.zeros((res, res), np.uint8)
            cv2.fillPoly(layer, [box], 1)
            top = out[i][layer > 0].max(initial=0.0) + 0.04
            out[i][layer > 0] = top
    return out


def log(**kw):
    kw["xla_flags"] = os.environ.get("XLA_FLAGS", "")
    print(json.dumps(kw), flush=True)


def compile_time(f, *args):
    t = time.perf_counter()
    c = jax.jit(f).lower(*args).compile()
    dt = time.perf_counter() - t
    from mjx_clutter.evaluate import call_seconds

    return dt, float(np.median(call_seconds(c, *args, repeats=3)))


def probe_detect(n: int):
    from mjx_clutter import grasp
    from mjx_clutter.config import GraspConfig

    cfg = GraspConfig()
    h = jnp.asarray(synthetic_maps(n))
    stages = {
        "label": lambda x: grasp._region_ids(x > cfg.height_threshold, 8, cfg.label_iters)[0],
        "find_regions": lambda x: grasp.find_regions(x, cfg),
        "detect": lambda x: grasp.detect(x, cfg),
    }
    for name, f in stages.items():
        c, r = compile_time(jax.vmap(f), h)
        log(stage=name, maps=n, compile_s=round(c, 2), run_ms=round(r * 1e3, 3))


def probe_train(n: int, seconds: float):
    from mjx_clutter import td3
    from mjx_clutter.config import EnvConfig, TD3Config
    from mjx_clutter.env import BatchedEnv, ClutterEnv

    env = ClutterEnv(EnvConfig())
    cfg = TD3Config(num_envs=n, buffer_size=100_000, steps_per_interval=4, warmup_pushes=2 * n)
    init, interval = td3.make_train(BatchedEnv(env, n), cfg)
    t0 = time.perf_counter()
    carry = init(jax.random.PRNGKey(0))
    jax.block_until_ready(carry)
    log(phase="init", compile_and_run_s=round(time.perf_counter() - t0, 2))
    t = time.perf_counter()
    carry, m = interval(carry)
    m = jax.device_get(m)
    log(phase="first_interval", compile_and_run_s=round(time.perf_counter() - t, 2))
    start = time.perf_counter()
    tot = {"pushes": 0.0, "episodes": 0.0, "cleared": 0.0}
    while time.perf_counter() - start < seconds:
        t = time.perf_counter()
        carry, m = interval(carry)
        m = jax.device_get(m)
        dt = time.perf_counter() - t
        eps = float(m.get("episodes", 0))
        tot["pushes"] += float(m["pushes"])
        tot["episodes"] += eps
        tot["cleared"] += float(m.get("episode/cleared", 0))
        log(
            phase="interval",
            s=round(dt, 3),
            decisions_per_s=round(n * cfg.steps_per_interval / dt),
            pushes=int(m["pushes"]),
            updates=int(m["updates"]),
            episodes=int(eps),
            completion=round(float(m.get("episode/cleared", 0)) / max(eps, 1), 3),
            reward_per_push=round(float(m["push_reward_mean"]), 3),
            critic_loss=round(float(m["critic_loss"]), 4),
            q=round(float(m["q_mean"]), 3),
            since_start_s=round(time.perf_counter() - t0, 1),
        )
    log(phase="total", **tot)


if __name__ == "__main__":
    what = sys.argv[1]
    if what == "detect":
        probe_detect(int(sys.argv[2]) if len(sys.argv) > 2 else 4096)
    else:
        probe_train(int(sys.argv[2]), float(sys.argv[3]))
