"""CPU baselines of `bench/run.py`: MuJoCo C physics, C ray casting, OpenCV grasp detection and
the CPU decision pipeline that chains the three.

Only numpy, mujoco and cv2 are imported here (no jax): worker processes start quickly and never
touch the accelerator. What the JAX side computes is passed in as numpy arrays.
"""

from __future__ import annotations

import multiprocessing as mp
import time

import numpy as np

GRIPPER_NQ = 6
"""Gripper joints at the front of qpos (mjx_clutter.scene.GRIPPER_NQ; a test checks they agree)."""

RAY_SOURCE_Z = 1000.0
"""Height (m) of the point the C rays leave from. `mj_multiRay` casts rays from one point; from
1 km the rays to the pixel centres on the table are parallel to within 0.3 mrad, so the height maps
equal the orthographic renderer's (to about 1e-13 m on a test layout)."""

HIDDEN_XPOS = np.array([1e3, 1e3, -1e3])
"""Where parked blocks' geoms are moved before ray casting: the JAX renderer's rays start below
them (ray_origin_z), rays from RAY_SOURCE_Z would otherwise meet them."""


def schedule_ctrl(times: np.ndarray, values: np.ndarray, n_steps: int) -> np.ndarray:
    """Actuator set-points at every physics step of schedules, as `primitives.rollout` applies
    them: step k (0-based) uses the piecewise-linear set-point at decision fraction
    (k + 1) / n_steps, held at the end values outside [times[0], times[-1]] (`jnp.interp`).

    Args:
      times: f[..., K] waypoint times (fractions of the decision, increasing).
      values: f[..., K, C] set-points at those times (C = 5: gx, gy, gz m, gyaw rad, finger m).
      n_steps: physics steps of the decision.
    Returns:
      f64[..., n_steps, C].
    """
    times = np.asarray(times, np.float64)
    values = np.asarray(values, np.float64)
    frac = (np.arange(n_steps) + 1.0) / n_steps
    lead = times.shape[:-1]
    out = np.empty((*lead, n_steps, values.shape[-1]))
    for idx in np.ndindex(*lead):
        for c in range(values.shape[-1]):
            out[(*idx, slice(None), c)] = np.interp(
                frac, times[idx], values[(*idx, slice(None), c)]
            )
    return out


def initial_states(model, qpos: np.ndarray, qvel: np.ndarray, first: np.ndarray) -> np.ndarray:
    """MuJoCo FULLPHYSICS states f64[n, nstate] of n worlds at the start of a decision.

    qpos f[n, nq] and qvel f[n, nv] are the worlds' state; the gripper is put at rest at its first
    set-point first f[n, 5] (both fingers at first[:, 4]), as `primitives.place_gripper` does.
    """
    import mujoco

    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    d = mujoco.MjData(model)
    out = np.zeros((qpos.shape[0], mujoco.mj_stateSize(model, spec)))
    for w in range(qpos.shape[0]):
        d.time = 0.0
        d.qpos[:] = qpos[w]
        d.qvel[:] = qvel[w]
        d.qpos[: GRIPPER_NQ - 1] = first[w, : GRIPPER_NQ - 1]
        d.qpos[GRIPPER_NQ - 1] = first[w, GRIPPER_NQ - 2]
        d.qvel[:GRIPPER_NQ] = 0.0
        mujoco.mj_getState(model, d, out[w], spec)
    return out


def c_rollout_rate(
    model, states: np.ndarray, ctrl: np.ndarray, threads: int, repeats: int = 3
) -> tuple[dict, np.ndarray]:
    """MuJoCo C physics steps/s of `mujoco.rollout` on `threads` threads.

    Args:
      model: mujoco.MjModel.
      states: f64[n, nstate] FULLPHYSICS initial states.
      ctrl: f64[n, n_steps, nu] controls of every step.
      threads: MjData instances (one thread each).
      repeats: timed calls after one warm-up call; the median is used.
    Returns:
      dict: steps_per_s (median), times_s (every timed call, s), worlds, threads; and the final
      states f64[n, nstate].
    """
    import mujoco
    from mujoco import rollout

    datas = [mujoco.MjData(model) for _ in range(threads)]
    n, n_steps = ctrl.shape[:2]
    nstate = states.shape[1]
    out = np.zeros((n, n_steps, nstate))  # allocated once, outside the timed calls
    k = min(n, threads)
    rollout.rollout(model, datas, states[:k], ctrl[:k], state=out[:k])  # warm-up
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        rollout.rollout(model, datas, states, ctrl, state=out)
        ts.append(time.perf_counter() - t)
    rate = {
        "steps_per_s": n * n_steps / float(np.median(ts)),
        "times_s": ts,
        "worlds": n,
        "threads": threads,
    }
    return rate, out[:, -1]


def ray_directions(res: int, table_size: float) -> np.ndarray:
    """f64[res * res * 3] directions from (0, 0, RAY_SOURCE_Z) to every pixel centre on the table
    (the renderer's pixel centres, row-major)."""
    c = -table_size / 2 + (np.arange(res) + 0.5) * table_size / res
    x, y = np.meshgrid(c, -c)  # rows run along -y
    return np.stack([x, y, np.full_like(x, -RAY_SOURCE_Z)], -1).reshape(-1)


def c_height_map(model, data, vec: np.ndarray, res: int, geomgroup: np.ndarray) -> np.ndarray:
    """f64[res, res] heights (m) by `mj_multiRay` (C) along `ray_directions(res, ...)`; data's
    kinematics must be current. A height is the hit point's z: source z + dist * vec z."""
    import mujoco

    n = res * res
    gid = np.zeros(n, np.int32)
    dist = np.zeros(n)
    pnt = np.array([0.0, 0.0, RAY_SOURCE_Z])
    mujoco.mj_multiRay(model, data, pnt, vec, geomgroup, 1, -1, gid, dist, None, n, mujoco.mjMAXVAL)
    h = RAY_SOURCE_Z - dist * RAY_SOURCE_Z
    return np.where(dist >= 0, h, 0.0).reshape(res, res)


def cv_detect(args) -> float | None:
    """The OpenCV pipeline on one height map: threshold, connected components (8-connected),
    convex hulls, minimum-area rectangles, the fingertip validity rule; the shortest valid width
    below delta (pixels), or None.

    args: (height f[H, W] m, threshold m, tau m, delta px, finger clearance px, finger thickness
    px, finger width px), as `GraspConfig` names them.
    """
    import cv2

    height, thr, tau, delta, clear, thick, fwidth = args
    res = height.shape[0]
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
        i, j = int(np.clip(round(cy), 1, res - 2)), int(np.clip(round(cx), 1, res - 2))
        top = height[i - 1 : i + 2, j - 1 : j + 2].max()  # a seam is no hole, as in detect
        ok = True
        for s in (-1, 1):
            fc = np.array([cx, cy]) + s * d * u
            g = np.linspace(-0.5, 0.5, 5)
            p = fc + (g[:, None, None] * thick) * u + (g[None, :, None] * fwidth) * nrm
            p = np.round(p.reshape(-1, 2)).astype(int)
            inside = (p >= 0).all(1) & (p < res).all(1)
            q = np.clip(p, 0, res - 1)
            hp = np.where(inside, height[q[:, 1], q[:, 0]], 0)
            ok &= top - hp.max() > tau
        if ok and width < delta and (best is None or width < best):
            best = width
    return best


_MAPS: dict = {}


def _maps_init(name: str, shape: tuple, args: tuple) -> None:
    from multiprocessing import shared_memory

    shm = shared_memory.SharedMemory(name=name)
    _MAPS.update(shm=shm, maps=np.ndarray(shape, np.float32, buffer=shm.buf), args=args)


def _maps_detect(i: int) -> bool:
    return cv_detect((_MAPS["maps"][i], *_MAPS["args"])) is not None


def opencv_all_cores(maps: np.ndarray, args: tuple, procs: int) -> dict:
    """Maps/s of `cv_detect` over maps f32[n, H, W] on `procs` spawned processes.

    The maps sit in shared memory, so the timed part is detection, not pickling 330 KB maps
    through pipes; one warm-up round of `procs` maps first (imports, first calls).
    args: `cv_detect`'s arguments after the height map. Returns a dict: maps, procs, wall_s,
    found_fraction.
    """
    from multiprocessing import shared_memory

    maps = np.ascontiguousarray(maps, np.float32)
    shm = shared_memory.SharedMemory(create=True, size=maps.nbytes)
    try:
        np.ndarray(maps.shape, np.float32, buffer=shm.buf)[:] = maps
        init = (shm.name, maps.shape, tuple(args))
        n = maps.shape[0]
        with mp.get_context("spawn").Pool(procs, _maps_init, init) as pool:
            pool.map(_maps_detect, range(min(procs, n)))
            t = time.perf_counter()
            found = pool.map(_maps_detect, range(n), chunksize=max(1, n // (4 * procs)))
            wall = time.perf_counter() - t
    finally:
        shm.close()
        shm.unlink()
    return {"maps": n, "procs": procs, "wall_s": wall, "found_fraction": float(np.mean(found))}


# ---------------------------------------------------------------------------------------------
# The CPU decision pipeline: per world, MuJoCo C physics of the decision's set-points, C ray
# casting of the 288x288 and 84x84 height maps, OpenCV detection on the 288x288 map.

_W: dict = {}


def _pipeline_init(xml: str, block_bodies, block_geoms, geomgroup, grasp_args, res, table_size):
    import mujoco

    m = mujoco.MjModel.from_xml_string(xml)
    _W.update(
        model=m,
        data=mujoco.MjData(m),
        bodies=np.asarray(block_bodies),
        geoms=np.asarray(block_geoms),
        group=np.asarray(geomgroup, np.uint8),
        grasp=tuple(grasp_args),
        vec={r: ray_directions(r, table_size) for r in res},
    )


def _pipeline_decide(job):
    """One decision of one world: job = (state f64[nstate], ctrl f64[n_steps, nu], parked
    bool[n_blocks]). Returns (grasp found on the new image, physics s, rays s, detection s)."""
    import mujoco
    from mujoco import rollout

    state, ctrl, parked = job
    m, d = _W["model"], _W["data"]
    # Parked blocks float (gravity compensated) where `primitives.rollout` holds them each step.
    m.body_gravcomp[_W["bodies"]] = parked.astype(np.float64)
    t0 = time.perf_counter()
    out, _ = rollout.rollout(m, d, state[None], ctrl[None])
    t1 = time.perf_counter()
    mujoco.mj_setState(m, d, out[0, -1], mujoco.mjtState.mjSTATE_FULLPHYSICS)
    mujoco.mj_kinematics(m, d)
    d.geom_xpos[_W["geoms"][parked]] = HIDDEN_XPOS
    maps = {r: c_height_map(m, d, v, r, _W["group"]) for r, v in _W["vec"].items()}
    t2 = time.perf_counter()
    g = cv_detect((maps[max(maps)], *_W["grasp"]))
    t3 = time.perf_counter()
    return g is not None, t1 - t0, t2 - t1, t3 - t2


def cpu_pipeline(init_args: tuple, jobs: list, procs: int) -> dict:
    """Decisions/s of the CPU pipeline over `jobs` (see `_pipeline_decide`) on `procs` processes.

    init_args: (MJCF xml, block body ids, block geom ids, geomgroup uint8[6], grasp args of
    `cv_detect` after the height map, resolutions (grasp first), table side m).
    Returns a dict: worlds, procs, wall_s, decisions_per_s, per_decision_s (mean seconds of one
    thread per decision: physics, rays, detect), found_fraction.
    """
    with mp.get_context("spawn").Pool(procs, _pipeline_init, init_args) as pool:
        pool.map(_pipeline_decide, jobs[:procs])
        t = time.perf_counter()
        out = pool.map(_pipeline_decide, jobs, chunksize=max(1, len(jobs) // (4 * procs)))
        wall = time.perf_counter() - t
    arr = np.array([o[1:] for o in out])
    return {
        "worlds": len(jobs),
        "procs": procs,
        "wall_s": wall,
        "decisions_per_s": len(jobs) / wall,
        "per_decision_s": dict(
            zip(("physics", "rays", "detect"), arr.mean(0).tolist(), strict=True)
        ),
        "found_fraction": float(np.mean([o[0] for o in out])),
    }
