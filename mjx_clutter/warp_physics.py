"""A decision's physics for the whole batch on MuJoCo Warp, one CUDA graph called from JAX.

`WarpRollout` holds MuJoCo Warp's model and data for `n_worlds` worlds, a control sequence
[n_steps, n_worlds, nu] and a parked-block mask, all persistent, and (on a CUDA device) one CUDA
graph captured over them at construction: `n_steps` times (copy the step's controls, `mjw.step`,
put parked blocks back). Its JAX entry `WarpRollout.rollout` is a `warp.jax_callable` with graph
mode NONE: on each call it copies the inputs into the persistent buffers, replays the graph with
one `wp.capture_launch` and copies the results out, all on the stream XLA hands the call, so the
rollout sits inside a jitted program (and `lax.scan`) with no host round trip. Graph mode NONE
because the graph is ours: under mode JAX, XLA would capture the call into its own graph, and a
CUDA graph cannot be launched on a stream that is being captured; mode WARP replays a graph only
for the buffer addresses it was captured with, which change from call to call inside a loop.

`batched_rollout` is `primitives.rollout` for a batch of worlds on this engine (set-points and
the gripper's placing and parking in JAX, the steps in MuJoCo Warp); `world_rollout` is the same
as a one-world function whose `jax.vmap` runs the batch as one call, so that the environment
keeps its one-world step, vmapped at one edge.

Wiring it into the environment (`EnvConfig.physics = "warp"`): the batch is known to
`BatchedEnv`, so it builds `WarpRollout(env.mj_model, batch_size, cfg.decision_steps,
env.layout)` and hands the env `world_rollout(wr, env.mjx_model, env.layout,
cfg.decision_steps)`; `ClutterEnv.step` calls that where it calls `primitives.rollout` (whose
one-world result it matches, overflow in place of the deepest penetration, which step does not
use) and adds the overflow to its `invalid` test. `ClutterEnv.step` stays a one-world function
and `BatchedEnv`'s `jax.vmap` stays the one place where worlds are batched: the custom_vmap rule
receives that vmap's whole batch and makes it one call. The rollout is built for one world
count on one device: a vmap over another count raises, a nested vmap raises in the FFI call
(`vmap_method=None`), a call outside any vmap flags its world; an evaluation over another
number of worlds needs its own WarpRollout, and sharding over devices is not supported.

Warp is imported when a WarpRollout is built, never at `import mjx_clutter` (mujoco.mjx 4.2
imports warp itself wherever it is installed).

What the rollout carries across a decision as MJX does: qpos, qvel and the solver's warm start
(`qacc_warmstart`: the last step's qacc; MJX's Newton solver starts from it where it costs
less than the unconstrained qacc, MuJoCo Warp's wherever the world has constraint rows).
Everything else MuJoCo Warp's step needs (contacts, constraint rows, the kinematics) it
recomputes from those and the controls; the scene has no actuator state, mocap bodies or
applied forces.

Capacity overflow is never silent: MuJoCo Warp flags each world's constraint rows past `njmax`
and, for every world at once, contacts past the batch's shared `naconmax` (`mjw.Data.overflow`,
an `OverflowType` bitmask, cleared at the start of each rollout here); `rollout` returns it as
bool[n_worlds] with non-finite accelerations, so the environment can count those worlds invalid.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from mjx_clutter import primitives as prim
from mjx_clutter.scene import BLOCK_NQ, BLOCK_NV, GRIPPER_PARK, Layout

# mjw.OverflowType bits (types.py of the vendored MuJoCo Warp), copied so that reading them needs
# no warp import; `_overflow_mask` checks them against warp's own enum when a rollout is built.
_NEFC, _NJMAX_NNZ, _BROADPHASE, _NARROWPHASE, _CCD, _HFIELD = 1, 2, 4, 8, 16, 32
_EPA_HORIZON, _BADQACC = 1 << 8, 1 << 12
OVERFLOW_MASK = (
    _NEFC | _NJMAX_NNZ | _BROADPHASE | _NARROWPHASE | _CCD | _HFIELD | _EPA_HORIZON | _BADQACC
)
"""The `mjw.OverflowType` bits that make a world's rollout untrustworthy: a capacity ran out
(constraint rows, their Jacobian's non-zeros, contacts in the broad or narrow phase or CCD,
height-field or EPA buffers: what did not fit was dropped), or qacc went non-finite or huge.
Not counted: the solver's iteration limits, which MJX reaches silently as well."""


def _import_warp():
    """warp and the MuJoCo Warp vendored in mujoco-mjx (ImportError if either is missing)."""
    import mujoco.mjx.third_party.mujoco_warp as mjw
    import warp as wp

    return wp, mjw


@functools.cache
def available() -> bool:
    """bool: warp and MuJoCo Warp import and warp sees a CUDA device."""
    try:
        wp, _ = _import_warp()
        wp.init()
        return bool(wp.is_cuda_available())
    except Exception:  # noqa: BLE001 (any failure to start warp means: not available)
        return False


def importable() -> bool:
    """bool: warp and MuJoCo Warp import (they may still run on the CPU device only)."""
    try:
        _import_warp()
        return True
    except Exception:  # noqa: BLE001
        return False


def constraint_rows(mj_model: mujoco.MjModel, max_contacts: int) -> int:
    """Most constraint rows one world of `mj_model` can have with `max_contacts` contacts.

    A contact of condim c makes 2 (c - 1) rows under the pyramidal cone (one for c = 1) and c
    under the elliptic; every limited slide or hinge joint and limited tendon at most 2 (both
    ends, when its range is within the margin), a ball joint 1; an equality 1 (joint, tendon),
    3 (connect) or 6 (weld); a DOF or tendon with friction loss 1. The scene (condim 3,
    pyramidal, two limited finger slides, one joint equality): 4 * max_contacts + 5.
    """
    m = mj_model
    condim = int(max(m.geom_condim.max(initial=1), m.pair_dim.max(initial=1)))
    if int(m.opt.cone) == int(mujoco.mjtCone.mjCONE_PYRAMIDAL):
        per_contact = 1 if condim == 1 else 2 * (condim - 1)
    else:
        per_contact = condim
    rows = per_contact * max_contacts
    for j in range(m.njnt):
        if m.jnt_limited[j]:
            rows += 1 if int(m.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_BALL) else 2
    rows += 2 * int(np.sum(m.tendon_limited)) if m.ntendon else 0
    eq = mujoco.mjtEq
    eq_rows = {int(eq.mjEQ_CONNECT): 3, int(eq.mjEQ_WELD): 6, int(eq.mjEQ_JOINT): 1}
    eq_rows[int(eq.mjEQ_TENDON)] = 1
    for e in range(m.neq):
        kind = int(m.eq_type[e])
        if kind not in eq_rows:
            raise ValueError(f"constraint_rows: equality {e} of type {kind} not counted")
        rows += eq_rows[kind]
    rows += int(np.sum(m.dof_frictionloss > 0))
    rows += int(np.sum(m.tendon_frictionloss > 0)) if m.ntendon else 0
    return rows


def scene_max_contacts(mj_model: mujoco.MjModel, default: int = 64) -> int:
    """The scene's per-world contact cap (its custom numeric `max_contact_points`, as MJX
    reads it; `SceneConfig.max_contact_points`), else `default`."""
    i = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_NUMERIC, "max_contact_points")
    if i < 0:
        return default
    return int(mj_model.numeric_data[mj_model.numeric_adr[i]])


class WarpResult(NamedTuple):
    """A batched rollout's end state.

    Attributes:
      qpos: f32[N, nq]; qvel: f32[N, nv] (m, rad; m/s, rad/s).
      overflow: bool[N] a capacity ran out or qacc went bad during the rollout (OVERFLOW_MASK).
      qacc_warmstart: f32[N, nv] the last step's qacc, the next step's solver warm start.
    """

    qpos: jax.Array
    qvel: jax.Array
    overflow: jax.Array
    qacc_warmstart: jax.Array


class WarpRollout:
    """`n_steps` physics steps of `n_worlds` worlds on MuJoCo Warp, built once, called from JAX.

    Attributes:
      mj_model: the scene's mujoco.MjModel.
      n_worlds, n_steps: the batch and the steps per rollout (static).
      naconmax: contacts the whole batch can hold (n_worlds * the per-world cap).
      njmax: constraint rows one world can hold (`constraint_rows` of the per-world cap).
      device: the warp device it runs on.
      model, data: MuJoCo Warp's Model and Data (persistent).
      graph: the captured CUDA graph of one rollout, None on the CPU device (steps run directly).
    """

    def __init__(
        self,
        mj_model: mujoco.MjModel,
        n_worlds: int,
        n_steps: int,
        layout: Layout,
        naconmax: int | None = None,
        njmax: int | None = None,
        device: str | None = None,
    ):
        """Build the persistent buffers, compile every kernel on a warm-up step and capture.

        naconmax default: n_worlds * `scene_max_contacts(mj_model)` (64: the scene's cap, which
        MJX applies per world; MuJoCo Warp shares the pool across worlds). njmax default:
        `constraint_rows(mj_model, that cap)` (261 for the scene). device: a warp device name;
        default the device of JAX's default backend (its first GPU, else "cpu").
        """
        wp, mjw = _import_warp()
        wp.init()
        self.mj_model = m = mj_model
        self.n_worlds = n = int(n_worlds)
        self.n_steps = int(n_steps)
        if n < 1 or self.n_steps < 1:
            raise ValueError(f"WarpRollout: n_worlds ({n}) and n_steps ({n_steps}) must be >= 1")
        cap = scene_max_contacts(m)
        self.naconmax = int(naconmax if naconmax is not None else n * cap)
        self.njmax = int(njmax if njmax is not None else constraint_rows(m, cap))
        if device is None:
            jd = jax.devices()[0]
            device = "cpu" if jd.platform == "cpu" else wp.device_from_jax(jd)
        self.device = wp.get_device(device)
        self.n_blocks = layout.n_blocks
        _check_overflow_bits(mjw)

        with wp.ScopedDevice(self.device):
            self.model = mjw.put_model(m)
            # Overflow is read from data.overflow; the kernels' printf per world and step is off.
            self.model.opt.warn_overflow = 0
            self.data = mjw.make_data(m, nworld=n, naconmax=self.naconmax, njmax=self.njmax)
            self._ctrl_seq = wp.zeros((self.n_steps, n, m.nu), dtype=wp.float32)
            self._parked = wp.zeros((n, layout.n_blocks), dtype=wp.float32)
            self._qadr = wp.array(np.asarray(layout.block_qadr, np.int32), dtype=wp.int32)
            self._vadr = wp.array(np.asarray(layout.block_vadr, np.int32), dtype=wp.int32)
            self._park_qpos = wp.array(np.asarray(layout.park_qpos, np.float32), dtype=wp.float32)
            self._hold = _hold_kernel()
            # Warm-up: one step and one hold compile and load every kernel the rollout launches
            # (a CUDA graph capture cannot load modules).
            self._step(0)
            wp.synchronize_device(self.device)
            self.graph = None
            if self.device.is_cuda:
                with wp.ScopedCapture(device=self.device) as capture:
                    self._steps()
                self.graph = capture.graph
                wp.synchronize_device(self.device)
        self._ffi = self._make_callable(wp)

    # -- warp side ------------------------------------------------------------------------------
    def _hold_parked(self) -> None:
        """Put parked blocks back at their parked pose with zero velocity."""
        wp, _ = _import_warp()
        wp.launch(
            self._hold,
            dim=(self.n_worlds, self.n_blocks),
            inputs=[self._parked, self._qadr, self._vadr, self._park_qpos],
            outputs=[self.data.qpos, self.data.qvel],
        )

    def _step(self, k: int) -> None:
        """Step k: its controls into data.ctrl, one MuJoCo Warp step, parked blocks put back."""
        wp, mjw = _import_warp()
        wp.copy(self.data.ctrl, self._ctrl_seq[k])
        mjw.step(self.model, self.data)
        self._hold_parked()

    def _steps(self) -> None:
        """One rollout over the persistent buffers (what the graph holds)."""
        # The flags are sticky in MuJoCo Warp: cleared here, they tell of this rollout alone.
        self.data.overflow.zero_()
        self._hold_parked()
        for k in range(self.n_steps):
            self._step(k)

    def _make_callable(self, wp):
        """The jax_callable of one rollout: inputs in, the graph replayed, outputs out."""
        d = self.data
        n, nq, nv = self.n_worlds, self.mj_model.nq, self.mj_model.nv

        def body(
            qpos_in, qvel_in, warm_in, ctrl_in, parked_in, qpos_out, qvel_out, warm_out, flags_out
        ):
            # Runs under the stream XLA gave the call (jax_callable's ScopedStream): every copy
            # and the graph launch below are ordered on it, after the producers of the inputs.
            wp.copy(d.qpos, qpos_in)
            wp.copy(d.qvel, qvel_in)
            wp.copy(d.qacc_warmstart, warm_in)
            wp.copy(self._ctrl_seq, ctrl_in)
            wp.copy(self._parked, parked_in)
            if self.graph is not None:
                wp.capture_launch(self.graph)
            else:
                self._steps()
            wp.copy(qpos_out, d.qpos)
            wp.copy(qvel_out, d.qvel)
            wp.copy(warm_out, d.qacc_warmstart)
            wp.copy(flags_out, d.overflow)

        f32_2d = wp.array2d(dtype=wp.float32)
        body.__annotations__ = {
            "qpos_in": f32_2d,
            "qvel_in": f32_2d,
            "warm_in": f32_2d,
            "ctrl_in": wp.array3d(dtype=wp.float32),
            "parked_in": f32_2d,
            "qpos_out": f32_2d,
            "qvel_out": f32_2d,
            "warm_out": f32_2d,
            "flags_out": wp.array(dtype=wp.int32),
            "return": None,
        }
        jax_callable, graph_mode = _jax_callable_api(wp)
        return jax_callable(
            body,
            num_outputs=4,
            graph_mode=graph_mode.NONE,
            # The call takes the whole batch; a vmap over it is an error, never a silent loop
            # (`world_rollout` is the vmappable one-world form).
            vmap_method=None,
            output_dims={
                "qpos_out": (n, nq),
                "qvel_out": (n, nv),
                "warm_out": (n, nv),
                "flags_out": (n,),
            },
        )

    # -- JAX side -------------------------------------------------------------------------------
    def rollout(
        self,
        qpos: jax.Array,
        qvel: jax.Array,
        ctrl_seq: jax.Array,
        parked: jax.Array,
        qacc_warmstart: jax.Array | None = None,
    ) -> WarpResult:
        """Run the rollout from qpos f32[N, nq], qvel f32[N, nv] with controls
        ctrl_seq f32[n_steps, N, nu] (step k's set-points), the blocks parked[w, b] (bool or f32
        [N, n_blocks]) held at their parked pose at rest before the first step and after every
        step, and the solver's warm start qacc_warmstart f32[N, nv] (default zeros). Jittable;
        one call at a time per instance."""
        n, m = self.n_worlds, self.mj_model
        want = {
            "qpos": (qpos, (n, m.nq)),
            "qvel": (qvel, (n, m.nv)),
            "ctrl_seq": (ctrl_seq, (self.n_steps, n, m.nu)),
            "parked": (parked, (n, self.n_blocks)),
        }
        if qacc_warmstart is None:
            qacc_warmstart = jnp.zeros((n, m.nv), jnp.float32)
        want["qacc_warmstart"] = (qacc_warmstart, (n, m.nv))
        for name, (x, shape) in want.items():
            if tuple(x.shape) != shape:
                raise ValueError(
                    f"WarpRollout.rollout: {name} has shape {tuple(x.shape)}, this rollout (built "
                    f"for {n} worlds, {self.n_steps} steps) takes {shape}"
                )
        f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        q, v, w, flags = self._ffi(
            f32(qpos), f32(qvel), f32(qacc_warmstart), f32(ctrl_seq), f32(parked)
        )
        return WarpResult(q, v, (flags & OVERFLOW_MASK) != 0, w)


def _jax_callable_api(wp):
    """(jax_callable, its graph-mode enum) of this warp: top level since 1.10's FFI, else
    warp.jax_experimental.ffi."""
    if hasattr(wp, "jax_callable") and hasattr(wp, "JaxCallableGraphMode"):
        return wp.jax_callable, wp.JaxCallableGraphMode
    from warp.jax_experimental import ffi

    return ffi.jax_callable, ffi.GraphMode


def _check_overflow_bits(mjw) -> None:
    """Raise if this MuJoCo Warp numbers its overflow flags unlike OVERFLOW_MASK assumes."""
    t = mjw.OverflowType
    theirs = (
        t.NEFC | t.NJMAX_NNZ | t.BROADPHASE | t.NARROWPHASE | t.CCD | t.HFIELD | t.EPA_HORIZON
    ) | t.BADQACC
    if int(theirs) != OVERFLOW_MASK:
        raise RuntimeError(f"MuJoCo Warp's OverflowType bits {int(theirs)} != {OVERFLOW_MASK}")


@functools.cache
def _hold_kernel():
    """The warp kernel that puts parked blocks back at their parked pose with zero velocity."""
    import warp as wp

    @wp.kernel(enable_backward=False)
    def hold_parked(
        parked: wp.array2d(dtype=wp.float32),
        qadr: wp.array(dtype=wp.int32),
        vadr: wp.array(dtype=wp.int32),
        park_qpos: wp.array2d(dtype=wp.float32),
        qpos: wp.array2d(dtype=wp.float32),
        qvel: wp.array2d(dtype=wp.float32),
    ):
        w, b = wp.tid()
        if parked[w, b] > 0.5:
            for j in range(BLOCK_NQ):
                qpos[w, qadr[b] + j] = park_qpos[b, j]
            for j in range(BLOCK_NV):
                qvel[w, vadr[b] + j] = 0.0

    return hold_parked


def setpoints(sched: prim.Schedule, n_steps: int) -> jax.Array:
    """Controls f32[n_steps, N, 5] of schedules with leading axis N: step k's set-points at
    decision fraction (k + 1) / n_steps, as `primitives.rollout` computes them."""
    fracs = (jnp.arange(n_steps, dtype=jnp.float32) + 1.0) / n_steps
    per_world = jax.vmap(prim.setpoint, in_axes=(0, None))
    return jax.vmap(lambda f: per_world(sched, f))(fracs)


def batched_rollout(
    wr: WarpRollout,
    mjx_model: mjx.Model,
    data: mjx.Data,
    sched: prim.Schedule,
    parked: jax.Array,
    lay: Layout,
    n_steps: int,
) -> tuple[mjx.Data, jax.Array]:
    """`primitives.rollout` for a batch of N = wr.n_worlds worlds, the steps on MuJoCo Warp.

    data: an mjx.Data with leading axis N; sched: Schedules with leading axis N; parked:
    bool[N, n_blocks]. The gripper is placed at each schedule's first waypoint and parked
    blocks are held, the n_steps steps follow each schedule's set-points, then the gripper is
    parked and the kinematics recomputed, as `primitives.rollout` does. qpos, qvel, qacc and
    qacc_warmstart come back from the rollout; contact and constraint fields keep their input
    values (MuJoCo Warp's stay on its side).

    Returns:
      the final mjx.Data (leading axis N, kinematics up to date) and bool[N]: the world's
      rollout overflowed a capacity or went bad (`OVERFLOW_MASK`); count it invalid.
    """
    if n_steps != wr.n_steps:
        raise ValueError(f"batched_rollout: n_steps {n_steps} != the rollout's {wr.n_steps}")
    n = data.qpos.shape[0]
    if n != wr.n_worlds:
        raise ValueError(f"batched_rollout: {n} worlds, the rollout was built for {wr.n_worlds}")
    data = jax.vmap(prim.place_gripper)(data, sched.values[:, 0])
    data = jax.vmap(lambda d, p: prim.hold_parked(d, p, lay))(data, parked)
    ctrl = setpoints(sched, n_steps)
    out = wr.rollout(data.qpos, data.qvel, ctrl, parked, data.qacc_warmstart)
    dt = float(wr.mj_model.opt.timestep)
    data = data.replace(
        qpos=out.qpos,
        qvel=out.qvel,
        qacc=out.qacc_warmstart,
        qacc_warmstart=out.qacc_warmstart,
        time=data.time + n_steps * dt,
    )
    park = jnp.array(GRIPPER_PARK[:5], jnp.float32)
    # Kinematics again, so geom poses (what the camera sees) match the final qpos.
    data = jax.vmap(
        lambda d: mjx.kinematics(mjx_model, prim.place_gripper(d, park).replace(ctrl=park))
    )(data)
    return data, out.overflow


def world_rollout(wr: WarpRollout, mjx_model: mjx.Model, lay: Layout, n_steps: int):
    """`f(data, sched, parked) -> (data, overflow bool[])`: one world's decision as
    `primitives.rollout` takes it, whose `jax.vmap` over wr.n_worlds worlds is one
    `batched_rollout` call (`jax.custom_batching.custom_vmap`). Called outside a vmap with a
    rollout built for more than one world it steps nothing and flags the world overflowed."""

    @jax.custom_batching.custom_vmap
    def f(data, sched, parked):
        # custom_vmap traces this one-world form for its output types even under a vmap, so it
        # cannot raise; a world it cannot step comes back flagged, never as if stepped.
        if wr.n_worlds != 1:
            return data, jnp.ones((), bool)
        add = lambda x: x[None]  # noqa: E731
        one = (jax.tree.map(add, data), jax.tree.map(add, sched), parked[None])
        d, over = batched_rollout(wr, mjx_model, *one, lay, n_steps)
        return jax.tree.map(lambda x: x[0], d), over[0]

    @f.def_vmap
    def f_vmap(axis_size, in_batched, data, sched, parked):
        if axis_size != wr.n_worlds:
            raise ValueError(
                f"world_rollout: vmapped over {axis_size} worlds, the rollout was built for "
                f"{wr.n_worlds}"
            )

        def full(x, batched):  # an argument the vmap left unbatched, given to every world
            return x if batched else jnp.broadcast_to(x, (axis_size, *jnp.shape(x)))

        args = jax.tree.map(full, (data, sched, parked), tuple(in_batched))
        d, over = batched_rollout(wr, mjx_model, *args, lay, n_steps)
        return (d, over), (jax.tree.map(lambda _: True, d), True)

    return f
