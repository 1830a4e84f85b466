"""Physics backends on the clutter scene: MJX (JAX), MuJoCo Warp through warp_physics, MuJoCo C.

    python bench/physics_backends.py --worlds 1024,4096 --steps 160     # GPU machine
    python bench/physics_backends.py --worlds 2 --steps 8 --pushes 4    # any machine (CPU)

Parts (--parts, each in its own try, so that one failure keeps the others' figures):

speed: for each world count, the same 64 settled start states tiled (8 blocks on a 4 x 4 grid of
  9.5 cm cells, random yaw, settled 160 steps in MuJoCo C with the closed gripper waiting at
  x = -0.18 m, 1.5 cm up, at a random y) swept by the gripper: its x set-point moves 0.36 m
  at an even pace over --steps steps, through the blocks. Physics steps/s of (a) MJX (JAX),
  `lax.scan` of vmapped `mjx.step`, jitted; (b) `WarpRollout.rollout` inside a jitted function
  (one CUDA graph of the whole rollout); (c) MuJoCo C `mujoco.rollout` on every CPU thread. Each
  is the median of 3 timed calls after a warm-up call (`jax.block_until_ready`); compile times
  apart ((b): building the WarpRollout, its kernels' compile and the capture, then the jit).
  Also (b) the graph replayed by warp alone, without JAX (the engine's own speed), and the block
  positions' gap of (a) and (b) against C: each world's largest coordinate gap, their median.
drift: a settled scene's block drift over one decision (gripper parked) under (a), (b) and (c):
  the largest block displacement of any world; passes at <= 2 mm.
push: --pushes random pushes on random clutter (scene.reset_arrangement: random drops and, with
  --pack-fraction, random packs), each settled for one decision in MJX with the gripper parked,
  then one push of a uniform random action (primitives.push_schedule over the world's height
  map) from that same state under (a) vmapped `primitives.rollout`, (b)
  `warp_physics.batched_rollout`, (c) MuJoCo C stepped as primitives.rollout steps (parked
  blocks held after every step). Per backend: mean and 90th percentile of the displacement of
  the blocks in play, and whether (b) agrees with (a) and with (c) within 10% on both; the
  per-world block gaps between backends, beside MJX against itself with the settled blocks moved
  by 1e-6 m (float32 contact physics is chaotic: that gap is the noise floor); timings.

Prints one short table; writes --json (device, versions of jax, mujoco, warp; every figure),
rewritten after each part.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import pathlib
import sys
import time
import traceback

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import mjx  # noqa: E402

import mjx_clutter  # noqa: E402  (before jax starts: sets XLA's CPU scheduler flag)
from mjx_clutter import config, render, scene  # noqa: E402
from mjx_clutter import primitives as prim  # noqa: E402
from mjx_clutter import warp_physics as wpx  # noqa: E402
from mjx_clutter.config import EnvConfig  # noqa: E402

N_BASE = 64  # distinct start states, tiled over the worlds
SWEEP = 0.36  # m of gripper travel along x in the speed sweep
DRIFT_LIMIT = 2e-3  # m: a settled scene may move this much over one decision
AGREE = 0.10  # relative agreement asked of the push outcomes


def log(*a) -> None:
    """Progress line, flushed at once."""
    print(*a, flush=True)


def timed(fn, *args, reps: int = 3):
    """(first call's seconds, median seconds of `reps` later calls, the last output)."""
    t = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t)
    return first, float(np.median(ts)), out


def try_part(name: str, fn, res: dict) -> None:
    """Run fn() into res[name]; an error is one printed line and res[name]["error"]."""
    try:
        res[name] = fn()
    except Exception as e:  # noqa: BLE001 (each part reports its own failure and the run goes on)
        msg = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"[:400]
        log(f"[{name}] failed: {msg}")
        res[name] = {"error": msg, "traceback": traceback.format_exc()[-4000:]}


# ---------------------------------------------------------------------------------------------
# Start states and controls


def grid_states(m, lay, n_steps: int, seed: int = 0):
    """N_BASE settled start states (qpos f64[64, nq], qvel, ctrl f64[64, nu]): 8 blocks on a
    4 x 4 grid of 9.5 cm cells with random yaw, the closed gripper at x = -0.18 m, 1.5 cm up,
    at a random y, settled n_steps steps in MuJoCo C."""
    rng = np.random.default_rng(seed)
    d = mujoco.MjData(m)
    qs, vs, cs = [], [], []
    for _ in range(N_BASE):
        mujoco.mj_resetData(m, d)
        cells = rng.permutation(16)[: lay.n_blocks]
        for i, c in enumerate(cells):
            a = lay.block_qadr[i]
            x = (c % 4 - 1.5) * 0.095 + rng.uniform(-0.005, 0.005)
            y = (c // 4 - 1.5) * 0.095 + rng.uniform(-0.005, 0.005)
            d.qpos[a : a + 3] = (x, y, lay.block_half[i, 2] + 5e-4)
            d.qpos[a + 3 : a + 7] = scene.yaw_quat(np.float64(rng.uniform(0, math.pi)))
        y0 = rng.uniform(-0.12, 0.12)
        d.qpos[:4] = (-0.18, y0, 0.015, 0.0)
        d.ctrl[:] = (-0.18, y0, 0.015, 0.0, 0.0)
        for _ in range(n_steps):
            mujoco.mj_step(m, d)
        qs.append(d.qpos.copy())
        vs.append(d.qvel.copy())
        cs.append(d.ctrl.copy())
    return np.stack(qs), np.stack(vs), np.stack(cs)


def tile(x: np.ndarray, n: int) -> np.ndarray:
    """x[i % len(x)] for i < n."""
    return x[np.arange(n) % len(x)]


def sweep(ctrl: np.ndarray, n_steps: int) -> np.ndarray:
    """Controls f32[n_steps, N, nu]: the gripper's x set-point moves SWEEP m at an even pace."""
    seq = np.repeat(ctrl[None], n_steps, axis=0).astype(np.float32)
    seq[:, :, 0] += np.linspace(0.0, SWEEP, n_steps, dtype=np.float32)[:, None]
    return seq


def parked_pose(qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(qpos with the gripper parked, the parked ctrl) of qpos f[N, nq]."""
    q = qpos.copy()
    q[:, : scene.GRIPPER_NQ] = scene.GRIPPER_PARK
    return q, np.tile(np.array(scene.GRIPPER_PARK[:5], np.float32), (len(q), 1))


def block_xyz(qpos: np.ndarray, lay) -> np.ndarray:
    """Block centres f[..., n_blocks, 3] (m) of qpos f[..., nq]."""
    return np.asarray(qpos)[..., np.asarray(lay.block_qadr)[:, None] + np.arange(3)]


def world_gap(qa: np.ndarray, qb: np.ndarray, lay, mask: np.ndarray | None = None) -> np.ndarray:
    """f[N]: each world's largest block-coordinate gap (m) between qpos qa and qb f[N, nq]
    (over the blocks in mask bool[N, n_blocks], all by default)."""
    g = np.abs(block_xyz(qa, lay) - block_xyz(qb, lay)).max(-1)
    if mask is not None:
        g = np.where(mask, g, 0.0)
    return g.max(-1)


def gap_stats(g: np.ndarray) -> dict:
    """Median, 90th percentile and max (mm) of per-world gaps g f[N] (m)."""
    g = g[np.isfinite(g)] if np.any(np.isfinite(g)) else np.array([np.nan])
    return {
        "median_mm": float(np.median(g) * 1e3),
        "p90_mm": float(np.percentile(g, 90) * 1e3),
        "max_mm": float(g.max() * 1e3),
        "within_1mm": float(np.mean(g < 1e-3)),
    }


# ---------------------------------------------------------------------------------------------
# The three backends on plain state (no parking): speed and drift


def mjx_scan(m):
    """jitted (qpos f32[N, nq], qvel, ctrl f32[N, nu], seq f32[T, N, nu]) -> qpos f32[N, nq]:
    MJX (JAX) `lax.scan` of vmapped `mjx.step` from fresh data."""
    mx = mjx.put_model(m)
    step = jax.vmap(mjx.step, in_axes=(None, 0))

    @jax.jit
    def roll(qpos, qvel, ctrl, seq):
        d = jax.vmap(lambda q, v, c: mjx.make_data(m).replace(qpos=q, qvel=v, ctrl=c))(
            qpos, qvel, ctrl
        )
        d = jax.lax.scan(lambda d, c: (step(mx, d.replace(ctrl=c)), None), d, seq)[0]
        return d.qpos

    return roll


def c_state(m, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """f64[N, nstate] mjSTATE_FULLPHYSICS states of qpos, qvel f[N, ...] at time 0."""
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.zeros((len(qpos), mujoco.mj_stateSize(m, spec)))
    d = mujoco.MjData(m)
    for i in range(len(qpos)):
        d.qpos[:] = qpos[i]
        d.qvel[:] = qvel[i]
        d.time = 0.0
        mujoco.mj_getState(m, d, state[i], spec)
    return state


def state_offsets(m) -> tuple[int, int]:
    """(qpos, qvel) offsets in an mjSTATE_FULLPHYSICS state vector."""
    s = mujoco.mjtState
    q0 = mujoco.mj_stateSize(m, s.mjSTATE_TIME)
    v0 = mujoco.mj_stateSize(m, s.mjSTATE_TIME | s.mjSTATE_QPOS)
    return q0, v0


def c_rollout(m, qpos, qvel, seq, nthread: int):
    """MuJoCo C `mujoco.rollout` of controls seq f32[T, N, nu] on nthread threads from qpos,
    qvel: (seconds, final qpos f64[N, nq])."""
    from mujoco import rollout

    state = c_state(m, qpos, qvel)
    ctl = np.ascontiguousarray(np.transpose(seq, (1, 0, 2)), dtype=np.float64)
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    q0, _ = state_offsets(m)
    with rollout.Rollout(nthread=nthread) as r:
        t = time.perf_counter()
        st, _ = r.rollout(m, datas, state, ctl, nstep=seq.shape[0])
        dt = time.perf_counter() - t
    return dt, st[:, -1, q0 : q0 + m.nq]


def part_speed(m, lay, worlds: list[int], n_steps: int, nthread: int, res: dict) -> dict:
    """Steps/s, compile times and gaps against C of (a), (b), (c) for each world count; the
    drift part's figures too (the same compiled functions, the gripper parked)."""
    base_q, base_v, base_c = grid_states(m, lay, 160)
    out, drift = {}, {}
    roll_a = mjx_scan(m)
    for n in worlds:
        log(f"[speed {n}] start states tiled; MuJoCo C ...")
        qpos, qvel, ctrl = tile(base_q, n), tile(base_v, n), tile(base_c, n)
        seq = sweep(ctrl, n_steps)
        row = {"worlds": n, "steps": n_steps}
        out[str(n)] = row
        finals = {}
        try:
            dt, finals["c"] = c_rollout(m, qpos, qvel, seq, nthread)
            row["c"] = {"steps_per_s": n * n_steps / dt, "seconds": dt, "threads": nthread}
            log(f"[speed {n}] (c) C: {n * n_steps / dt:,.0f} steps/s on {nthread} threads")
        except Exception as e:  # noqa: BLE001
            row["c"] = {"error": f"{type(e).__name__}: {e}"[:400]}
            log(f"[speed {n}] (c) failed: {row['c']['error']}")
        args = [jnp.asarray(x, jnp.float32) for x in (qpos, qvel, ctrl, seq)]
        try:
            log(f"[speed {n}] (a) MJX (JAX) compile ...")
            first, med, q = timed(roll_a, *args)
            finals["a"] = np.asarray(q)
            row["a"] = {
                "steps_per_s": n * n_steps / med,
                "median_s": med,
                "compile_s": first - med,
                "finite": bool(np.all(np.isfinite(finals["a"]))),
            }
            log(f"[speed {n}] (a) MJX: {n * n_steps / med:,.0f} steps/s, compile {first:.1f} s")
        except Exception as e:  # noqa: BLE001
            row["a"] = {"error": f"{type(e).__name__}: {e}"[:400]}
            log(f"[speed {n}] (a) failed: {row['a']['error']}")
        wr = None
        try:
            log(f"[speed {n}] (b) WarpRollout build (kernels, capture) ...")
            t = time.perf_counter()
            wr = wpx.WarpRollout(m, n, n_steps, lay)
            build = time.perf_counter() - t
            zero = jnp.zeros((n, lay.n_blocks))
            roll_b = jax.jit(lambda q, v, s, p, wr=wr: wr.rollout(q, v, s, p))
            first, med, r = timed(roll_b, args[0], args[1], args[3], zero)
            finals["b"] = np.asarray(r.qpos)
            row["b"] = {
                "steps_per_s": n * n_steps / med,
                "median_s": med,
                "build_s": build,
                "compile_s": first - med,
                "naconmax": wr.naconmax,
                "njmax": wr.njmax,
                "overflow_worlds": int(np.sum(np.asarray(r.overflow))),
                "finite": bool(np.all(np.isfinite(finals["b"]))),
            }
            log(
                f"[speed {n}] (b) warp: {n * n_steps / med:,.0f} steps/s, build {build:.1f} s, "
                f"jit {first - med:.1f} s, overflow worlds {row['b']['overflow_worlds']}"
            )
        except Exception as e:  # noqa: BLE001
            row["b"] = {"error": f"{type(e).__name__}: {e}"[:400]}
            log(f"[speed {n}] (b) failed: {row['b']['error']}")
        if wr is not None:
            try:
                row["b_graph_only"] = graph_only(wr, n, n_steps)
                sps = row["b_graph_only"]["steps_per_s"]
                log(f"[speed {n}] (b) the graph alone, no JAX: {sps:,.0f} steps/s")
            except Exception as e:  # noqa: BLE001
                row["b_graph_only"] = {"error": f"{type(e).__name__}: {e}"[:400]}
        for k in ("a", "b"):
            if k in finals and "c" in finals:
                row[k]["gap_vs_c"] = gap_stats(world_gap(finals[k], finals["c"], lay))
        for k in ("a", "c"):
            if "steps_per_s" in row.get("b", {}) and "steps_per_s" in row.get(k, {}):
                row[f"b_over_{k}"] = row["b"]["steps_per_s"] / row[k]["steps_per_s"]
        if n == worlds[-1]:
            drift = part_drift(m, lay, n, n_steps, nthread, roll_a, wr, qpos)
            res["drift"] = drift
    return out


def graph_only(wr, n: int, n_steps: int) -> dict:
    """Steps/s of the WarpRollout's CUDA graph replayed by warp alone (median of 3)."""
    import warp as wp

    if wr.graph is None:
        return {"steps_per_s": float("nan"), "note": "no graph on a CPU device"}
    ts = []
    for _ in range(4):
        wp.synchronize_device(wr.device)
        t = time.perf_counter()
        wp.capture_launch(wr.graph)
        wp.synchronize_device(wr.device)
        ts.append(time.perf_counter() - t)
    med = float(np.median(ts[1:]))
    return {"steps_per_s": n * n_steps / med, "median_s": med}


def part_drift(m, lay, n, n_steps, nthread, roll_a, wr, qpos) -> dict:
    """Largest block displacement (m) of a settled scene over one decision, gripper parked."""
    log(f"[drift] {n} worlds, gripper parked")
    q, c = parked_pose(qpos)
    v = np.zeros((n, m.nv))
    seq = np.repeat(c[None], n_steps, axis=0)
    out = {}
    runs = {
        "c": lambda: c_rollout(m, q, v, seq, nthread)[1],
        "a": lambda: np.asarray(roll_a(*[jnp.asarray(x, jnp.float32) for x in (q, v, c, seq)])),
    }
    if wr is not None:
        zero = jnp.zeros((n, lay.n_blocks))
        f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        runs["b"] = lambda: np.asarray(wr.rollout(f32(q), f32(v), f32(seq), zero).qpos)
    for k, fn in runs.items():
        try:
            end = fn()
            moved = np.linalg.norm(block_xyz(end, lay) - block_xyz(q, lay), axis=-1).max(-1)
            out[k] = {
                "max_mm": float(np.nanmax(moved) * 1e3),
                "median_mm": float(np.nanmedian(moved) * 1e3),
                "finite": bool(np.all(np.isfinite(end))),
                "pass": bool(np.nanmax(moved) <= DRIFT_LIMIT),
            }
            log(f"[drift] ({k}) max {out[k]['max_mm']:.3f} mm, pass {out[k]['pass']}")
        except Exception as e:  # noqa: BLE001
            out[k] = {"error": f"{type(e).__name__}: {e}"[:400]}
            log(f"[drift] ({k}) failed: {out[k]['error']}")
    return out


# ---------------------------------------------------------------------------------------------
# Pushes on random clutter


def data0(m, lay):
    """The env's empty state: gripper and every block parked, kinematics done (mjx.Data)."""
    d = mujoco.MjData(m)
    d.qpos[: scene.GRIPPER_NQ] = scene.GRIPPER_PARK
    for i in range(lay.n_blocks):
        d.qpos[lay.block_qadr[i] : lay.block_qadr[i] + scene.BLOCK_NQ] = lay.park_qpos[i]
    d.ctrl[:] = scene.GRIPPER_PARK[:5]
    mujoco.mj_forward(m, d)
    return mjx.put_data(m, d)


def c_parked_rollout(m, lay, qpos, qvel, ctrl, parked, nthread):
    """MuJoCo C stepped as primitives.rollout steps (parked blocks held after every step), one
    `mujoco.rollout` call per step on nthread threads: (seconds, final qpos f64[N, nq])."""
    from mujoco import rollout

    state = c_state(m, qpos, qvel)
    q0, v0 = state_offsets(m)
    qa = q0 + np.asarray(lay.block_qadr)[:, None] + np.arange(scene.BLOCK_NQ)
    va = v0 + np.asarray(lay.block_vadr)[:, None] + np.arange(scene.BLOCK_NV)
    park = np.broadcast_to(np.asarray(lay.park_qpos, np.float64), (len(qpos), *qa.shape))

    def hold(st):
        st[:, qa] = np.where(parked[:, :, None], park, st[:, qa])
        st[:, va] = np.where(parked[:, :, None], 0.0, st[:, va])
        return st

    state = hold(state)
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    with rollout.Rollout(nthread=nthread) as r:
        t = time.perf_counter()
        for k in range(ctrl.shape[0]):
            # The step's state is the next step's start: the solver's warm start is not carried.
            st, _ = r.rollout(m, datas, state, np.asarray(ctrl[k], np.float64)[:, None], nstep=1)
            state = hold(np.array(st[:, -1]))
        dt = time.perf_counter() - t
    return dt, state[:, q0 : q0 + m.nq]


def with_retired(cfg: EnvConfig):
    """cfg, or where it lacks fields that config.RETIRED lists for EnvConfig (code that still
    reads one gets the value the field had when it was retired), cfg with those."""
    retired = getattr(config, "RETIRED", {}).get("EnvConfig", {})
    missing = {k: v for k, v in retired.items() if not hasattr(cfg, k)}
    if not missing:
        return cfg

    class WithRetired:
        def __getattr__(self, name):
            return missing[name] if name in missing else getattr(cfg, name)

    return WithRetired()


def part_push(m, lay, n: int, n_steps: int, nthread: int, pack_fraction: float, seed: int):
    """Block displacements of n random pushes under (a), (b), (c), their agreement and gaps."""
    cfg = with_retired(EnvConfig(pack_fraction=pack_fraction, decision_steps=n_steps))
    mx = mjx.put_model(m)
    packs = scene.pack_bank(lay, cfg) if pack_fraction > 0 else None
    keys = jax.random.split(jax.random.PRNGKey(seed), n + 1)
    d0 = data0(m, lay)
    qadr = jnp.asarray(lay.block_qadr)[:, None] + jnp.arange(scene.BLOCK_NQ)

    @jax.jit
    def arrange(keys):
        def one(k):
            q, active, _ = scene.reset_arrangement(k, lay, cfg, packs)
            return d0.replace(qpos=d0.qpos.at[qadr].set(q)), active

        return jax.vmap(one)(keys)

    roll_a = jax.jit(jax.vmap(lambda d, s, p: prim.rollout(mx, d, s, p, lay, n_steps)[0]))
    park = jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *x.shape)), prim.park_schedule())
    log(f"[push] {n} arrangements; settling one decision in MJX (compile) ...")
    data, active = arrange(keys[:n])
    data = roll_a(data, park, ~active)
    pos = prim.block_positions
    half = cfg.scene.table_size / 2
    renderer = render.Renderer.from_model(m, cfg.render)

    @jax.jit
    def after_settle(data, active, key):
        p = jax.vmap(pos, in_axes=(0, None))(data, lay)
        on = (jnp.abs(p[..., 0]) <= half) & (jnp.abs(p[..., 1]) <= half) & (p[..., 2] > -0.05)
        active = active & on
        data = jax.vmap(lambda d, a: mjx.kinematics(mx, prim.hold_parked(d, ~a, lay)))(data, active)
        h = jax.vmap(lambda d: renderer.height_map(d, cfg.render.grasp_res))(data)
        actions = jax.random.uniform(key, (n, 4), minval=-1.0, maxval=1.0)
        sched = jax.vmap(lambda a, hh: prim.push_schedule(a, hh, cfg))(actions, h)
        return data, active, sched

    log("[push] height maps and push schedules (compile) ...")
    data, active, sched = after_settle(data, active, keys[n])
    parked = ~active
    start = np.asarray(jax.vmap(pos, in_axes=(0, None))(data, lay))
    act = np.asarray(active)
    out = {"pushes": n, "blocks_in_play": int(act.sum()), "pack_fraction": pack_fraction}
    ends, times = {}, {}

    log("[push] (a) MJX ...")
    first, med, d_a = timed(roll_a, data, sched, parked)
    ends["a"] = np.asarray(d_a.qpos)
    times["a"] = {"median_s": med, "decisions_per_s": n / med}
    # The noise floor: MJX again with the settled blocks in play moved 1e-6 m along x.
    nudge = (
        jnp.zeros_like(data.qpos)
        .at[:, np.asarray(lay.block_qadr)]
        .set(jnp.where(active, 1e-6, 0.0))
    )
    ends["a_noise"] = np.asarray(roll_a(data.replace(qpos=data.qpos + nudge), sched, parked).qpos)
    try:
        log("[push] (b) warp: build and compile ...")
        t = time.perf_counter()
        wr = wpx.WarpRollout(m, n, n_steps, lay)
        build = time.perf_counter() - t
        roll_b = jax.jit(lambda d, s, p: wpx.batched_rollout(wr, mx, d, s, p, lay, n_steps))
        first, med, (d_b, over) = timed(roll_b, data, sched, parked)
        ends["b"] = np.asarray(d_b.qpos)
        times["b"] = {"median_s": med, "decisions_per_s": n / med, "build_s": build}
        out["b_overflow_worlds"] = int(np.sum(np.asarray(over)))
    except Exception as e:  # noqa: BLE001
        out["b_error"] = f"{type(e).__name__}: {e}"[:400]
        log(f"[push] (b) failed: {out['b_error']}")
    try:
        log("[push] (c) MuJoCo C ...")
        placed = jax.vmap(prim.place_gripper)(data, sched.values[:, 0])
        placed = jax.vmap(lambda d, p: prim.hold_parked(d, p, lay))(placed, parked)
        ctrl = np.asarray(wpx.setpoints(sched, n_steps))
        q, v, pk = (np.asarray(x) for x in (placed.qpos, placed.qvel, parked))
        dt, ends["c"] = c_parked_rollout(m, lay, q, v, ctrl, pk, nthread)
        times["c"] = {"seconds": dt, "decisions_per_s": n / dt, "threads": nthread}
    except Exception as e:  # noqa: BLE001
        out["c_error"] = f"{type(e).__name__}: {e}"[:400]
        log(f"[push] (c) failed: {out['c_error']}")
    out["timing"] = times

    disp = {}
    for k, q in ends.items():
        moved = np.linalg.norm(block_xyz(q, lay) - start, axis=-1)  # [n, n_blocks]
        ok = act & np.isfinite(moved)
        per_push = np.where(ok, moved, 0.0).max(-1)
        disp[k] = {
            "mean_mm": float(moved[ok].mean() * 1e3),
            "p90_mm": float(np.percentile(moved[ok], 90) * 1e3),
            "push_max_mean_mm": float(per_push.mean() * 1e3),
            "push_max_p90_mm": float(np.percentile(per_push, 90) * 1e3),
            "moved_5mm": float(np.mean(moved[ok] > 5e-3)),
            "nonfinite_worlds": int(np.sum(~np.all(np.isfinite(q), axis=-1))),
        }
    out["displacement"] = disp
    for ref in ("a", "c"):
        if "b" in disp and ref in disp:
            rel = {
                s: abs(disp["b"][s] - disp[ref][s]) / max(disp[ref][s], 1e-9)
                for s in ("mean_mm", "p90_mm")
            }
            out[f"b_vs_{ref}"] = {**rel, "agree": bool(max(rel.values()) <= AGREE)}
    if "a" in disp and "c" in disp:
        rel = {
            s: abs(disp["a"][s] - disp["c"][s]) / max(disp["c"][s], 1e-9)
            for s in ("mean_mm", "p90_mm")
        }
        out["a_vs_c"] = {**rel, "agree": bool(max(rel.values()) <= AGREE)}
    gaps = {}
    for x, y in (("b", "a"), ("b", "c"), ("a", "c"), ("a_noise", "a")):
        if x in ends and y in ends:
            gaps[f"{x}_vs_{y}"] = gap_stats(world_gap(ends[x], ends[y], lay, act))
    out["world_gap"] = gaps
    for k, v in disp.items():
        log(f"[push] ({k}) displacement mean {v['mean_mm']:.2f} mm, p90 {v['p90_mm']:.2f} mm")
    return out


# ---------------------------------------------------------------------------------------------


def meta() -> dict:
    """Device and versions."""
    info = {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "device": jax.devices()[0].device_kind,
        "platform": jax.devices()[0].platform,
        "jax": jax.__version__,
        "mujoco": mujoco.__version__,
        "cpu_threads": os.cpu_count(),
    }
    try:
        import warp as wp

        info["warp"] = wp.__version__
    except Exception as e:  # noqa: BLE001
        info["warp"] = f"not importable: {type(e).__name__}: {e}"[:200]
    return info


def table(res: dict) -> str:
    """The short table of the run's figures."""
    head = "| part | figure | (a) MJX | (b) warp | (c) C | b/a | b/c |"
    lines = [head, "|---|---|---|---|---|---|---|"]

    def f(x, fmt="{:,.0f}"):
        return "-" if x is None else fmt.format(x)

    def add(part, fig, a, b, c, ba="", bc=""):
        lines.append(f"| {part} | {fig} | {a} | {b} | {c} | {ba} | {bc} |")

    for n, row in (res.get("speed") or {}).items():
        if not isinstance(row, dict) or "worlds" not in row:
            continue

        def g(k, s, row=row):
            return (row.get(k) or {}).get(s)

        sps = [f(g(k, "steps_per_s")) for k in "abc"]
        ratios = [f(row.get(f"b_over_{k}"), "{:.2f}") for k in "ac"]
        add(f"speed {n}", "steps/s", *sps, *ratios)
        build = (g("b", "build_s") or 0) + (g("b", "compile_s") or 0) if g("b", "build_s") else None
        add(f"speed {n}", "compile s", f(g("a", "compile_s"), "{:.1f}"), f(build, "{:.1f}"), "-")
        gaps = [f((g(k, "gap_vs_c") or {}).get("median_mm"), "{:.3f}") for k in "ab"]
        add(f"speed {n}", "gap vs C, world median mm", *gaps, "0")
        add(f"speed {n}", "warp graph alone steps/s", "", f(g("b_graph_only", "steps_per_s")), "")
    dr = res.get("drift") or {}
    if dr and "error" not in dr:
        add(
            "drift", "max mm (<= 2)", *[f((dr.get(k) or {}).get("max_mm"), "{:.3f}") for k in "abc"]
        )
    pu = res.get("push") or {}
    if "displacement" in pu:
        dd = pu["displacement"]
        for s in ("mean_mm", "p90_mm"):
            vals = [f((dd.get(k) or {}).get(s), "{:.2f}") for k in "abc"]
            rel = [f((pu.get(f"b_vs_{k}") or {}).get(s), "{:.1%}") for k in "ac"]
            add("push", f"block displacement {s[:-3]} mm", *vals, *rel)
        t = pu.get("timing", {})
        add(
            "push",
            "decisions/s",
            *[f((t.get(k) or {}).get("decisions_per_s"), "{:,.1f}") for k in "abc"],
        )
        agree = [str((pu.get(f"b_vs_{k}") or {}).get("agree")) for k in "ac"]
        add("push", "b agrees within 10%", "", "", "", *agree)
        gap = pu.get("world_gap", {})
        vals = [
            f((gap.get(k) or {}).get("median_mm"), "{:.2f}") for k in ("b_vs_a", "b_vs_c", "a_vs_c")
        ]
        add("push", "world gap median mm: b~a, b~c, a~c", *vals)
        add(
            "push",
            "MJX noise floor median mm",
            f((gap.get("a_noise_vs_a") or {}).get("median_mm"), "{:.2f}"),
            "",
            "",
        )
    return "\n".join(lines)


def run(
    worlds: list[int],
    n_steps: int,
    parts: list[str],
    pushes: int,
    pack_fraction: float,
    json_path: pathlib.Path | None,
    seed: int = 0,
) -> dict:
    """Run the parts and return (and write to json_path after each part) every figure."""
    res = {"meta": meta(), "args": {"worlds": worlds, "steps": n_steps, "parts": parts}}
    log("meta:", json.dumps(res["meta"]))
    cfg = EnvConfig()
    m = scene.build_model(cfg.scene)
    lay = scene.layout(m, cfg.scene)
    nthread = os.cpu_count() or 1

    def write():
        if json_path is not None:
            json_path.parent.mkdir(parents=True, exist_ok=True)
            tmp = json_path.with_suffix(".tmp")
            tmp.write_text(json.dumps(res, indent=1, default=float))
            tmp.replace(json_path)

    if "speed" in parts:  # drift runs inside it, on its last world count's compiled functions
        try_part("speed", lambda: part_speed(m, lay, worlds, n_steps, nthread, res), res)
        write()
    if "push" in parts:
        try_part(
            "push", lambda: part_push(m, lay, pushes, n_steps, nthread, pack_fraction, seed), res
        )
        write()
    log(table(res))
    if json_path is not None:
        log(f"wrote {json_path}")
    return res


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--worlds", default="1024,4096", help="comma-separated world counts")
    p.add_argument("--steps", type=int, default=160, help="physics steps per rollout")
    p.add_argument("--parts", default="speed,push", help="any of speed (with drift), push")
    p.add_argument("--pushes", type=int, default=1000, help="random pushes in the push part")
    p.add_argument("--pack-fraction", type=float, default=0.5, help="packs among the pushes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default="runs/physics_backends.json", help="'' for none")
    p.add_argument("--compile-cache", default="auto", help=mjx_clutter.COMPILE_CACHE_HELP)
    a = p.parse_args(argv)
    mjx_clutter.use_compile_cache(a.compile_cache)
    run(
        [int(x) for x in a.worlds.split(",") if x],
        a.steps,
        [x.strip() for x in a.parts.split(",") if x.strip()],
        a.pushes,
        a.pack_fraction,
        pathlib.Path(a.json) if a.json else None,
        a.seed,
    )


if __name__ == "__main__":
    main()
