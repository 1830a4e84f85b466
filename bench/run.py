"""Benchmarks of every stage against the alternative a user would otherwise pick, in one run.

    python bench/run.py                 # on the GPU machine; writes docs/PERFORMANCE.md
    python bench/run.py --quick         # tiny sizes, any machine (a CPU test runs this)

Each figure is the median of several timed calls after a warm-up call, with
`jax.block_until_ready`; compile time is reported apart. Results also go to a JSON file.
"""

from __future__ import annotations

import argparse
import datetime
import json
import multiprocessing as mp
import os
import pathlib
import platform
import sys
import time

os.environ.setdefault("XLA_FLAGS", "")
if "xla_cpu_enable_concurrency_optimized_scheduler" not in os.environ["XLA_FLAGS"]:
    os.environ["XLA_FLAGS"] += " --xla_cpu_enable_concurrency_optimized_scheduler=false"

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402


def timed(f, *args, repeats: int = 5) -> dict:
    """Compile time (first call) and median of `repeats` further calls, in seconds."""
    t = time.perf_counter()
    jax.block_until_ready(f(*args))
    first = time.perf_counter() - t
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t)
    med = float(np.median(ts))
    return {"median_s": med, "compile_s": max(first - med, 0.0), "repeats": repeats}


# ---------------------------------------------------------------------------------------------
# CPU baselines


def _cv_detect(args):
    """The OpenCV pipeline on one 288x288 map: components, hulls, min-area rects, the rule."""
    import cv2

    height, thr, tau, delta, clear, thick, fwidth = args
    binary = (height > thr).astype(np.uint8)
    n, lab = cv2.connectedComponents(binary, connectivity=8)
    best = None
    for r in range(1, n):
        ys, xs = np.nonzero(lab == r)
        pts = np.stack([xs, ys], 1).astype(np.float32)
        hull = cv2.convexHull(pts)
        (cx, cy), (w, h), ang = cv2.minAreaRect(hull)
        a = np.radians(ang) if w <= h else np.radians(ang + 90)
        width = min(w, h) + 1
        u = np.array([np.cos(a), np.sin(a)])
        nrm = np.array([-u[1], u[0]])
        d = width / 2 + clear + thick / 2
        ci = int(np.clip(round(cy), 0, 287)), int(np.clip(round(cx), 0, 287))
        top = height[ci]
        ok = True
        for s in (-1, 1):
            fc = np.array([cx, cy]) + s * d * u
            g = np.linspace(-0.5, 0.5, 5)
            p = fc + (g[:, None, None] * thick) * u + (g[None, :, None] * fwidth) * nrm
            p = np.round(p.reshape(-1, 2)).astype(int)
            inside = (p >= 0).all(1) & (p < 288).all(1)
            hp = np.where(inside, height[np.clip(p[:, 1], 0, 287), np.clip(p[:, 0], 0, 287)], 0)
            ok &= top - hp.max() > tau
        if ok and width < delta and (best is None or width < best):
            best = width
    return best


def _c_rollout_rate(model, states, nstep: int, threads: int) -> float:
    """MuJoCo C physics steps/s with `mujoco.rollout` on `threads` threads (gripper parked)."""
    import mujoco
    from mujoco import rollout

    from mjx_clutter.scene import GRIPPER_PARK

    datas = [mujoco.MjData(model) for _ in range(threads)]
    ctrl = np.tile(np.asarray(GRIPPER_PARK[:5]), (states.shape[0], nstep, 1))
    rollout.rollout(model, datas, states[:threads], ctrl[:threads, :4], nstep=4)  # warm-up
    t = time.perf_counter()
    rollout.rollout(model, datas, states, ctrl, nstep=nstep)
    dt = time.perf_counter() - t
    return states.shape[0] * nstep / dt


# ---------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="mjx_clutter benchmarks (see module docstring)")
    p.add_argument("--quick", action="store_true", help="tiny sizes: checks the script runs")
    p.add_argument(
        "--out", default=str(ROOT / "docs" / "PERFORMANCE.md"), help="Markdown report to write"
    )
    p.add_argument("--json", default=None, help="also write the raw results here")
    p.add_argument(
        "--stages",
        default="depth,detect,policy,env,physics_c,train",
        help="comma-separated stages to run",
    )
    p.add_argument(
        "--train-worlds",
        default="256,1024",
        help="comma-separated world counts of the training stage",
    )
    args = p.parse_args(argv)
    stages = set(args.stages.split(","))

    import mujoco

    from mjx_clutter import grasp as grasp_lib
    from mjx_clutter import networks, td3
    from mjx_clutter.config import EnvConfig, TD3Config
    from mjx_clutter.env import BatchedEnv, ClutterEnv

    big = 8 if args.quick else 4096
    mid = 4 if args.quick else 1024
    reps = 2 if args.quick else 5
    res: dict = {
        "date": datetime.date.today().isoformat(),
        "device": str(jax.devices()[0].device_kind),
        "platform": jax.devices()[0].platform,
        "jax": jax.__version__,
        "mujoco": mujoco.__version__,
        "python": platform.python_version(),
        "cpu_threads": os.cpu_count(),
        "quick": args.quick,
        "stages": {},
    }
    out_json = pathlib.Path(args.json) if args.json else None

    def save():
        if out_json:
            out_json.write_text(json.dumps(res, indent=2))

    env = ClutterEnv(EnvConfig())
    benv = BatchedEnv(env, big)
    step = jax.jit(benv.step)
    # Settled 8-block-or-fewer scenes: one reset step of every world.
    t = time.perf_counter()
    state = step(benv.reset(jax.random.PRNGKey(0)), jnp.zeros((big, 4)))
    jax.block_until_ready(state)
    res["env_first_step_with_compile_s"] = time.perf_counter() - t
    data = state.pipeline_state
    rend = env.renderer
    S = res["stages"]

    if "depth" in stages:
        d = {}
        f84 = jax.jit(jax.vmap(lambda x: rend.height_map(x, 84)))
        ray84 = jax.jit(jax.vmap(lambda x: rend.render_mjx_ray(env.mjx_model, x, 84).height))
        d["fast_84_big"] = timed(f84, data, repeats=reps)
        d["mjx_ray_84_big"] = timed(ray84, data, repeats=reps)
        dm = jax.tree.map(lambda x: x[:mid], data)
        f288 = jax.jit(jax.vmap(lambda x: rend.height_map(x, 288)))
        ray288 = jax.jit(jax.vmap(lambda x: rend.render_mjx_ray(env.mjx_model, x, 288).height))
        d["fast_288_mid"] = timed(f288, dm, repeats=reps)
        d["mjx_ray_288_mid"] = timed(ray288, dm, repeats=reps)
        d["fast_288_big"] = timed(f288, data, repeats=reps)
        S["depth"] = d
        save()

    h288 = state.info["height"]
    if "detect" in stages:
        det = jax.jit(jax.vmap(lambda h: grasp_lib.detect(h, env.cfg.grasp)))
        d = {
            "jax_big": timed(det, h288, repeats=reps),
            "jax_mid": timed(det, h288[:mid], repeats=reps),
        }
        g = env.cfg.grasp
        maps = np.asarray(h288[:mid])
        jobs = [
            (
                m,
                g.height_threshold,
                g.tau,
                g.delta_px,
                g.finger_clearance_px,
                g.finger_thickness_px,
                g.finger_width_px,
            )
            for m in maps
        ]
        ncpu = os.cpu_count() or 1
        with mp.get_context("spawn").Pool(ncpu) as pool:
            pool.map(_cv_detect, jobs[:ncpu])
            t = time.perf_counter()
            pool.map(_cv_detect, jobs, chunksize=max(1, len(jobs) // (4 * ncpu)))
            d["opencv_mid_all_cores_s"] = time.perf_counter() - t
        t = time.perf_counter()
        for j in jobs[: min(64, len(jobs))]:
            _cv_detect(j)
        d["opencv_one_thread_per_map_s"] = (time.perf_counter() - t) / min(64, len(jobs))
        S["detect"] = d
        save()

    if "policy" in stages:
        tc = TD3Config()
        actor, _ = networks.make_networks(tc)
        obs = state.obs
        params = actor.init(jax.random.PRNGKey(0), obs[:1])
        fwd = jax.jit(actor.apply)
        S["policy"] = {
            "batch_big": timed(fwd, params, obs, repeats=reps),
            "single": timed(fwd, params, obs[:1], repeats=reps),
        }
        save()

    if "env" in stages:
        a = jax.random.uniform(jax.random.PRNGKey(1), (big, 4), minval=-1, maxval=1)
        # A decision from settled scenes: mostly grasps and pushes, as in training.
        S["env"] = {"step_big": timed(step, state, a, repeats=reps)}
        save()

    if "physics_c" in stages:
        m = env.mj_model
        nstate = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        dd = mujoco.MjData(m)
        qpos = np.asarray(data.qpos)
        n_c = min(big, 1024)
        states = np.zeros((n_c, nstate))
        for w in range(n_c):
            dd.qpos[:] = qpos[w]
            dd.qvel[:] = 0
            mujoco.mj_getState(m, dd, states[w], mujoco.mjtState.mjSTATE_FULLPHYSICS)
        nstep = 8 if args.quick else 160
        S["physics_c"] = {
            "steps_per_s_all_threads": _c_rollout_rate(m, states, nstep, os.cpu_count() or 1),
            "steps_per_s_one_thread": _c_rollout_rate(m, states[: max(1, n_c // 16)], nstep, 1),
            "worlds": n_c,
            "nstep": nstep,
        }
        save()

    if "train" in stages:
        tr = {}
        for n in [4] if args.quick else [int(v) for v in args.train_worlds.split(",")]:
            cfg = TD3Config(
                num_envs=n,
                steps_per_interval=2 if args.quick else 4,
                buffer_size=max(2048, 16 * n),
                warmup_pushes=0,
                batch_size=128,
                updates_per_step=0.25,
            )
            tenv = BatchedEnv(env, n)
            init, interval = td3.make_train(tenv, cfg, donate=True)
            carry = init(jax.random.PRNGKey(0))
            t = time.perf_counter()
            carry, m = interval(carry)
            jax.block_until_ready(m)
            first = time.perf_counter() - t
            ts, pushes, upd = [], [], []
            for _ in range(reps):
                t = time.perf_counter()
                carry, m = interval(carry)
                m = jax.device_get(m)
                ts.append(time.perf_counter() - t)
                pushes.append(float(m["pushes"]))
                upd.append(float(m["updates"]))
            med = float(np.median(ts))
            tr[str(n)] = {
                "interval_s": med,
                "compile_s": max(first - med, 0),
                "decisions_per_s": n * cfg.steps_per_interval / med,
                "pushes_per_s": float(np.median(pushes)) / med,
                "updates_per_s": float(np.median(upd)) / med,
            }
            S["train"] = tr
            save()

    save()
    report = render_report(res, big, mid)
    pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(args.out).write_text(report)
    print(report)
    return 0


def render_report(res: dict, big: int, mid: int) -> str:
    """docs/PERFORMANCE.md from the results."""
    S = res["stages"]
    L = [
        "# Performance",
        "",
        f"Measured {res['date']} on {res['device']} ({res['platform']}), jax {res['jax']}, "
        f"mujoco {res['mujoco']}, {res['cpu_threads']} CPU threads; median of "
        "several calls after a warm-up, compile apart. `python bench/run.py` regenerates it.",
        "",
        "| stage | batch | ours | baseline (same run) | ratio |",
        "| --- | --- | --- | --- | --- |",
    ]

    def row(name, batch, ours, base, unit_per_s):
        r = f"{ours / base:.1f}x" if base else "n/a"
        L.append(
            f"| {name} | {batch} | {ours:,.0f} {unit_per_s} | {base:,.0f} {unit_per_s} | {r} |"
            if base
            else f"| {name} | {batch} | {ours:,.0f} {unit_per_s} | n/a | n/a |"
        )

    if "depth" in S:
        d = S["depth"]
        row(
            "depth 84x84",
            big,
            big / d["fast_84_big"]["median_s"],
            big / d["mjx_ray_84_big"]["median_s"],
            "images/s",
        )
        row(
            "depth 288x288",
            mid,
            mid / d["fast_288_mid"]["median_s"],
            mid / d["mjx_ray_288_mid"]["median_s"],
            "images/s",
        )
        row("depth 288x288", big, big / d["fast_288_big"]["median_s"], 0, "images/s")
    if "detect" in S:
        d = S["detect"]
        row(
            "grasp detect 288x288",
            mid,
            mid / d["jax_mid"]["median_s"],
            mid / d["opencv_mid_all_cores_s"],
            "maps/s",
        )
        row("grasp detect 288x288", big, big / d["jax_big"]["median_s"], 0, "maps/s")
    if "policy" in S:
        d = S["policy"]
        L.append(
            f"| policy inference | {big} | {d['batch_big']['median_s'] * 1e3:.3f} ms a batch "
            f"| {d['single']['median_s'] * 1e3:.3f} ms for one image | "
            f"{d['single']['median_s'] * big / d['batch_big']['median_s']:.0f}x per image |"
        )
    if "env" in S:
        e = S["env"]["step_big"]["median_s"]
        steps = 160 * big / e
        L.append(
            f"| env decision (physics + render + detect) | {big} | {big / e:,.0f} "
            f"decisions/s ({steps:,.0f} physics steps/s) | n/a | n/a |"
        )
    if "physics_c" in S:
        c = S["physics_c"]
        L.append(
            f"| MuJoCo C rollout, all threads | {c['worlds']} | "
            f"{c['steps_per_s_all_threads']:,.0f} physics steps/s | one thread: "
            f"{c['steps_per_s_one_thread']:,.0f} | |"
        )
        if "env" in S:
            ratio = (160 * big / S["env"]["step_big"]["median_s"]) / c["steps_per_s_all_threads"]
            L.append(
                f"| MJX decision physics vs MuJoCo C | {big} | | | {ratio:.1f}x "
                "(MJX figure includes render and detect) |"
            )
    if "train" in S:
        for n, t in S["train"].items():
            L.append(
                f"| training, {n} worlds | {n} | {t['pushes_per_s']:,.0f} pushes/s, "
                f"{t['decisions_per_s']:,.0f} decisions/s, {t['updates_per_s']:,.1f} "
                f"updates/s | n/a | n/a |"
            )
    L += [
        "",
        "Compile times (s): "
        + ", ".join(
            f"{k}.{kk} {vv['compile_s']:.1f}"
            for k, v in S.items()
            if isinstance(v, dict)
            for kk, vv in v.items()
            if isinstance(vv, dict) and "compile_s" in vv
        ),
        "",
    ]
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    sys.exit(main())
