"""The jitted TD3 training loop (purejaxrl style), on one device or data-parallel over several.

`make_train(env, cfg)` returns `init(rng) -> Carry` and a jitted `train_interval(carry) ->
(carry, metrics)`: `cfg.steps_per_interval` decisions of all `cfg.num_envs` worlds under
`lax.scan`, each one act (`choosers.make_explore`) -> env.step -> masked replay insert of the
pushes -> gradient updates (`losses.make_update`), with no host transfer inside.
`make_train(env, cfg, mesh=...)` runs the same loop data-parallel over the devices of a mesh
(`shard_map`; worlds, replay rows and minibatch rows split, gradients averaged), the one-device
run up to float rounding: see its docstring. `make_train_runs` vmaps independent runs.

Env contract (a brax `Env` already batched over `num_envs`, e.g. `VmapWrapper(env, num_envs)`):
- `reset(key)` (or `reset(keys[num_envs])` when the wrapper has no `batch_size`) and
  `step(state, action f32[num_envs, A])` return a `brax.envs.base.State` with
  `obs` f32[num_envs, H, W, C] (layout `networks.OBS_LAYOUT`), `reward` f32[num_envs],
  `done` bool/f32[num_envs];
- `state.info[env.INFO_KEY]` a pytree (`env.WorldInfo` for the clutter env) whose `is_push`
  bool[num_envs] says that the decision that produced this state was a push (only these
  transitions are stored; the action is ignored by the env for grasp decisions);
- the env resets a world itself on the step after `done` (that step is not a push); the stored
  transition is (obs before, action, reward, obs after, done after);
- optionally that pytree's `episode_end` bool[num_envs], the worlds whose episode ended on
  this step, and `episode`, a dataclass or dict of [num_envs] per-episode figures valid where
  the episode ended; their sums over finished episodes are reported per interval.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from mjx_clutter import replay, sharding, symmetry
from mjx_clutter.choosers import make_explore
from mjx_clutter.config import TD3Config
from mjx_clutter.env import INFO_KEY
from mjx_clutter.losses import TrainState, create_train_state, make_update


@struct.dataclass
class Carry:
    """State of the training loop between intervals."""

    train_state: TrainState
    env_state: Any
    buffer: replay.ReplayBuffer
    policy_episode: jax.Array | None = None
    """bool[num_envs]: the world's episode began once the warm-up was over, so the policy chose
    every push of it (the `policy_episodes` metrics). Not checkpointed: a restored carry starts
    with init's (False while warm-up pushes are owed), which only leaves its running episodes
    out of those metrics."""


def _strong(tree):
    """Drop weak types, so that a carry leaving a jitted call matches the one that entered it
    (an env returning e.g. `jnp.where(done, 2.0, 0.0)` would otherwise retrace every call)."""
    return jax.tree.map(lambda x: jax.lax.convert_element_type(x, jnp.asarray(x).dtype), tree)


def updates_per_decision(cfg: TD3Config) -> int:
    """Static most gradient updates per decision: ceil(updates_per_step * num_envs)."""
    return int(math.ceil(cfg.updates_per_step * cfg.num_envs - 1e-9))


def init_compiler_options(platform: str) -> dict[str, int] | None:
    """XLA compiler options for the learner's part of a training `init` (`make_train`'s,
    `make_train_runs`'s: fresh networks, optimiser states, empty buffer) on devices of
    `platform` (a `jax.Device.platform`: "cpu", "gpu", ...).

    On a CPU: LLVM optimisation level 1 in place of XLA's default. That part is mostly the
    threefry bits of every parameter tensor's draw, run once; at level 1 it compiles about 4x
    faster (2-core CPU: the probe networks' `create_train_state` 15.3 s -> 3.9 s) and gave the
    same parameters bit for bit in every case measured (tests/test_td3.py checks the probe's).
    The worlds' reset keeps XLA's defaults, as every program that runs physics: level 1 was
    seen to round MJX physics differently. None elsewhere (XLA's defaults): a GPU compile with
    it has not been measured.
    """
    return {"xla_backend_optimization_level": 1} if platform == "cpu" else None


def _init_parts(env, cfg: TD3Config, axis: str | None):
    """`make_train`'s init in two pure functions, jitted apart:

    - `init_worlds(rng) -> ((env_state, policy_episode bool[num_envs]), k_learner)`: the worlds'
      reset (physics: compiled with XLA's defaults, as every program that steps the env);
    - `init_learner(k_learner, obs f32[num_envs, H, W, C]) -> (TrainState, ReplayBuffer)`:
      fresh networks, optimiser states and an empty buffer for observations of obs's shape
      (obs only gives the shape); compiled with `init_compiler_options`.
    """
    n_env = cfg.num_envs
    action_dim = int(env.action_size)

    def reset(rng):
        if getattr(env, "batch_size", None) is None:
            return env.reset(jax.random.split(rng, n_env))
        return env.reset(rng)

    def init_worlds(rng: jax.Array):
        k_env, k_ts = jax.random.split(rng)
        env_state = reset(k_env)
        obs_shape = env_state.obs.shape
        if obs_shape[0] != n_env:
            raise ValueError(
                f"make_train: env observations have leading size {obs_shape[0]}, expected "
                f"num_envs={n_env} (wrap the env with VmapWrapper(env, batch_size=num_envs))"
            )
        if not hasattr(env_state.info.get(INFO_KEY), "is_push"):
            raise ValueError(
                f"make_train: env state.info[{INFO_KEY!r}] must hold is_push bool[num_envs]"
            )
        if axis is not None:
            bad = [x.shape for x in jax.tree.leaves(env_state) if x.shape[:1] != (n_env,)]
            if bad:
                raise ValueError(
                    f"make_train: with a mesh every env state leaf needs the leading world axis "
                    f"{n_env} (split over devices); got leaves of shapes {bad[:3]}"
                )
        policy_ep = jnp.full((n_env,), cfg.warmup_pushes <= 0)
        return _strong((env_state, policy_ep)), k_ts

    def init_learner(k_ts: jax.Array, obs: jax.Array):
        obs_shape = tuple(obs.shape[1:])
        ts = create_train_state(cfg, k_ts, obs_shape, action_dim)
        return _strong((ts, replay.init(cfg.buffer_size, obs_shape, action_dim)))

    return init_worlds, init_learner


def make_train(env, cfg: TD3Config, *, donate: bool = True, mesh: Mesh | None = None):
    """The training loop over a batched brax env (see the module docstring's env contract).

    Args:
      env: the batched env (`num_envs` worlds).
      cfg: the TD3 configuration.
      donate: donate the input carry's buffers to `train_interval`.
      mesh: None for one device, or a 1-D `jax.sharding.Mesh` of k devices (e.g.
        `sharding.make_mesh(k)`) for data-parallel training; see "Several devices" below.

    Returns:
      init: `init(rng) -> Carry`: resets the worlds, fresh `TrainState`, empty buffer. Two
        jitted programs, `init.worlds(rng) -> ((env_state, policy_episode), k)` with XLA's
        defaults and `init.learner(k, env_state.obs) -> (train_state, buffer)` with
        `init_compiler_options` (a compiler option can only be given to a top-level jit, so
        `init` is not jitted as a whole and cannot be called inside another jit).
      train_interval: `train_interval(carry) -> (carry, metrics)`, jitted (with `donate`, the
        input carry's buffers are donated: do not reuse it). Runs `cfg.steps_per_interval`
        decisions of every world. Each decision: actions uniform in [-1, 1] while fewer than
        `warmup_pushes` pushes are stored, else `make_explore`'s action (the actor's, or with
        `cfg.candidates` the critic's pick among it and random ones, `expl_noise` added);
        env.step; insert of the rows with `is_push`; then gradient updates in a
        `lax.while_loop` while the update credit (`updates_per_step` per stored push, accrued
        once the buffer holds `batch_size` rows) is >= 1, at most `updates_per_decision(cfg)`.
        metrics (dict of f32[]/i32[] arrays): critic_loss, q_mean (means over the interval's
        critic updates), actor_loss (mean over actor updates), updates, actor_updates,
        pushes (stored this interval), push_reward_sum, push_reward_mean, warmup_fraction,
        buffer_size, total_pushes, critic_steps; where the env reports `episode_end`:
        episodes and `episode/<key>`, sums over finished episodes of each figure of `episode`,
        and policy_episodes and `policy_episode/<key>`, the same over the finished episodes
        that began once the warm-up was over (`Carry.policy_episode`).

    Several devices (`mesh` of k devices along one axis): the same loop, under `shard_map`, is
    the one-device run split over devices, so the same config and seed give the same run up
    to float rounding (a test checks it at k = 4). `num_envs`, `buffer_size` and `batch_size`
    must divide by k. The `Carry` holds global arrays, sharded:
      - worlds: device d steps worlds [d W, (d + 1) W), W = num_envs / k (`env.step` must not
        depend on the batch size, as `VmapWrapper` and `env.BatchedEnv` do not); every leaf of
        the env state has the leading world axis;
      - replay buffer: device d holds rows [d N, (d + 1) N), N = buffer_size / k, of the one
        global FIFO; the pushes of a decision are gathered to every device (encoded) and each
        writes those whose global slot it holds (`replay.insert`), so the global buffer is the
        one-device buffer row for row; its pos and size, like the train state, are replicated;
      - minibatch: the global row indices are drawn from the one-device key; device d ends with
        rows [d b, (d + 1) b), b = batch_size / k, of the one-device minibatch
        (`replay.sample`: a gather and a psum_scatter of b x k rows);
      - gradients: the mean over devices of the per-device mean-loss gradients (the gradient of
        the global mean loss); the critics' BatchNorm uses the global minibatch's statistics
        (flax's synchronised BatchNorm), not the per-device ones: per-device statistics, the
        usual cheaper approximation, would make the normalisation, hence the run, depend on k,
        and the exact form costs one all-reduce of 2 x hidden floats per BatchNorm layer;
      - noise (exploration, warm-up actions, target smoothing): drawn for the whole batch from
        the one-device key on every device, each keeping its rows;
      - counters (pushes, update credit, decisions) and metrics: sums over devices, so updates
        happen when and as often as on one device, and every device makes the same number of
        trips of the update loop and takes the same branch of every `lax.cond`.
      `init` builds the carry with these shardings (the buffer is allocated block by block,
      never whole on one device); a carry is a plain pytree of global arrays, so
      `checkpoint.save_carry` / `restore_carry` work on it as on a one-device carry and a
      checkpoint restores under either. What differs from one device: sums and means are
      formed in another order (float rounding, which Adam's normalisation can amplify over
      many steps), and the networks and `env.step` run on smaller batches. With `candidates`,
      every choice among candidates is an argmax: the same choices for the same parameters,
      but a near-tie can go the other way once rounding has made the parameters differ. The
      worlds are the same only for an env whose per-world floats do not depend on the batch
      size (the test's probe env); XLA rounds MJX physics in a batch of W worlds differently
      from one of k W (about 1e-5 in qpos after one decision, on CPU) and contacts amplify
      that, so a clutter run on k devices is a statistically equivalent run, not the same
      trajectory.
    """
    n_env = cfg.num_envs
    action_dim = int(env.action_size)
    axis = None if mesh is None else _mesh_axis(mesh)
    if mesh is not None:
        k = mesh.devices.size
        for name in ("num_envs", "buffer_size", "batch_size"):
            if getattr(cfg, name) % k:
                raise ValueError(
                    f"make_train: {name} {getattr(cfg, name)} does not divide by {k} devices"
                )
    explore = make_explore(cfg, action_dim, axis)
    update = make_update(cfg, action_dim, axis)
    k_max = updates_per_decision(cfg)
    env_zone = getattr(getattr(env, "cfg", None), "push_zone", None)
    if cfg.critic_patch > 0 and env_zone is not None and env_zone != cfg.critic_patch_zone:
        raise ValueError(
            f"make_train: critic_patch_zone {cfg.critic_patch_zone} is not the env's push_zone"
            f" {env_zone}"
        )
    if cfg.buffer_size < n_env:
        raise ValueError(f"make_train: buffer_size {cfg.buffer_size} < num_envs {n_env}")

    def total(x):  # over every device's worlds
        return x if axis is None else jax.lax.psum(x, axis)

    init_worlds, init_learner = _init_parts(env, cfg, axis)

    def init(rng: jax.Array) -> Carry:
        (env_state, policy_ep), k_ts = worlds(rng)
        ts, buf = learner(k_ts, env_state.obs)
        return Carry(train_state=ts, env_state=env_state, buffer=buf, policy_episode=policy_ep)

    def decision(carry: Carry, _):
        ts, env_state, buf = carry.train_state, carry.env_state, carry.buffer
        rng, k_act, k_rand = jax.random.split(ts.rng, 3)
        obs = env_state.obs
        a_pol = explore(ts, obs, k_act)
        a_rand = sharding.draw(
            jax.random.uniform, k_rand, a_pol.shape, axis, minval=-1.0, maxval=1.0
        )
        warm = ts.pushes < cfg.warmup_pushes
        action = jnp.where(warm, a_rand, a_pol)

        nstate = env.step(env_state, action)
        world = nstate.info[INFO_KEY]
        is_push = world.is_push.astype(bool)
        trans = replay.Transition(
            obs=obs,
            action=action,
            reward=nstate.reward.astype(jnp.float32),
            next_obs=nstate.obs,
            done=nstate.done.astype(bool),
        )
        buf = replay.insert(buf, trans, is_push, axis_name=axis)
        n_push = total(is_push.sum().astype(jnp.int32))
        can_train = buf.size >= cfg.batch_size
        credit = ts.update_credit + jnp.where(can_train, cfg.updates_per_step * n_push, 0.0)
        ts = ts.replace(
            rng=rng,
            pushes=ts.pushes + n_push,
            decisions=ts.decisions + n_env,
            update_credit=credit.astype(jnp.float32),
        )

        zero = jnp.zeros((), jnp.float32)
        zm = {"critic_loss": zero, "q_mean": zero, "actor_loss": zero, "actor_update": zero}

        # The updates owed, at most k_max: a loop of as many trips as there are updates (a
        # fixed-length scan would sample a minibatch for every skipped slot too, and most
        # decisions owe far fewer than k_max updates, as most are grasps).
        def owed(loop):
            i, ts, _ = loop
            return (ts.update_credit >= 1.0) & (i < k_max)

        def one_update(loop):
            i, ts, msum = loop
            k_s, k_next = jax.random.split(ts.rng)
            batch = replay.sample(buf, k_s, cfg.batch_size, axis_name=axis)
            batch = symmetry.augment(batch, jax.random.fold_in(k_s, 1), cfg.augment)
            ts, m = update(ts.replace(rng=k_next), batch)
            ts = ts.replace(update_credit=ts.update_credit - 1.0)
            return i + 1, ts, jax.tree.map(jnp.add, msum, m)

        if k_max > 0:
            n_upd, ts, um = jax.lax.while_loop(owed, one_update, (jnp.zeros((), jnp.int32), ts, zm))
            n_upd = n_upd.astype(jnp.float32)
        else:
            um, n_upd = zm, zero

        m = {
            "critic_loss_sum": um["critic_loss"],
            "q_mean_sum": um["q_mean"],
            "actor_loss_sum": um["actor_loss"],
            "actor_updates": um["actor_update"],
            "updates": n_upd,
            "pushes": n_push,
            "push_reward_sum": total(jnp.sum(jnp.where(is_push, trans.reward, 0.0))),
            "warmup": warm.astype(jnp.float32),
        }
        policy_ep = carry.policy_episode
        if getattr(world, "episode_end", None) is not None:
            ended = world.episode_end.astype(bool)
            ep_done = ended.astype(jnp.float32)
            by_policy = ep_done * policy_ep
            m["episodes"] = total(ep_done.sum())
            m["policy_episodes"] = total(by_policy.sum())
            for k, v in _figures(getattr(world, "episode", None)).items():
                m[f"episode/{k}"] = total(jnp.sum(v.astype(jnp.float32) * ep_done))
                m[f"policy_episode/{k}"] = total(jnp.sum(v.astype(jnp.float32) * by_policy))
            # The next episode's decisions come after this one's pushes: the policy's for good
            # once the warm-up is over (pushes only grow).
            policy_ep = jnp.where(ended, ts.pushes >= cfg.warmup_pushes, policy_ep)
        return Carry(train_state=ts, env_state=nstate, buffer=buf, policy_episode=policy_ep), m

    def train_interval(carry: Carry):
        carry, ms = jax.lax.scan(decision, carry, None, length=cfg.steps_per_interval)
        s = {k: v.sum() for k, v in ms.items()}
        n_upd = s.pop("updates")
        n_act = s.pop("actor_updates")
        pushes = s["pushes"]
        out = {
            "critic_loss": s.pop("critic_loss_sum") / jnp.maximum(n_upd, 1.0),
            "q_mean": s.pop("q_mean_sum") / jnp.maximum(n_upd, 1.0),
            "actor_loss": s.pop("actor_loss_sum") / jnp.maximum(n_act, 1.0),
            "updates": n_upd,
            "actor_updates": n_act,
            "push_reward_mean": s["push_reward_sum"] / jnp.maximum(pushes, 1),
            "warmup_fraction": s.pop("warmup") / cfg.steps_per_interval,
            "buffer_size": carry.buffer.size,
            "total_pushes": carry.train_state.pushes,
            "critic_steps": carry.train_state.critic_steps,
        }
        out.update(s)
        return _strong(carry), out

    donate_argnums = (0,) if donate else ()
    devices = jax.devices() if mesh is None else list(mesh.devices.flat)
    learner_options = init_compiler_options(devices[0].platform)
    if mesh is None:
        # Init's carry committed to the device, as a restored one is (orbax): jit compiles a
        # committed, an uncommitted and a partly committed carry as programs of their own, and a
        # resumed run would compile the interval twice and miss the fresh run's in the cache.
        one = jax.sharding.SingleDeviceSharding(devices[0])
        worlds = jax.jit(init_worlds, out_shardings=one)
        learner = jax.jit(init_learner, out_shardings=one, compiler_options=learner_options)
        init.worlds, init.learner = worlds, learner  # for ahead-of-time compiles (bench/run.py)
        return init, jax.jit(train_interval, donate_argnums=donate_argnums)
    specs = carry_specs(axis)
    interval = sharding.shard_map(train_interval, mesh, in_specs=(specs,), out_specs=(specs, P()))
    shardings = sharding.named(mesh, specs)
    rep = sharding.named(mesh, P())
    worlds = jax.jit(
        init_worlds, out_shardings=((shardings.env_state, shardings.policy_episode), rep)
    )
    learner = jax.jit(
        init_learner,
        out_shardings=(shardings.train_state, shardings.buffer),
        compiler_options=learner_options,
    )
    init.worlds, init.learner = worlds, learner
    # The interval's output shardings are pinned to init's: shard_map leaves zero-size leaves
    # (an mjx.Data has several) replicated, and a carry that comes back with other shardings
    # than it went in with would compile the interval a second time.
    return (
        init,
        jax.jit(
            interval,
            donate_argnums=donate_argnums,
            out_shardings=(shardings, sharding.named(mesh, P())),
        ),
    )


def _figures(episode) -> dict[str, jax.Array]:
    """An env's per-episode figures (a dataclass, a dict, or None) as a dict by name."""
    if episode is None:
        return {}
    if isinstance(episode, Mapping):
        return dict(episode)
    return {f.name: getattr(episode, f.name) for f in dataclasses.fields(episode)}


def _mesh_axis(mesh: Mesh) -> str:
    if len(mesh.axis_names) != 1:
        raise ValueError(f"make_train: the mesh needs one axis, got {mesh.axis_names}")
    return mesh.axis_names[0]


def carry_specs(axis: str) -> Carry:
    """`PartitionSpec`s of a sharded `Carry` (a pytree prefix): worlds and replay rows split
    along `axis`, the train state and the buffer's pos and size replicated."""
    rows, rep = P(axis), P()
    buf = replay.ReplayBuffer(
        obs=rows, next_obs=rows, action=rows, reward=rows, done=rows, pos=rep, size=rep
    )
    return Carry(train_state=rep, env_state=rows, buffer=buf, policy_episode=rows)


def make_train_runs(env, cfg: TD3Config, runs: int, *, donate: bool = True):
    """`runs` independent training runs in one program (rejax-style vmapped seeds and settings).

    Every run has its own networks, optimiser states, replay buffer and `cfg.num_envs` worlds;
    they differ in their PRNG keys and, optionally, in their discount (`TrainState.gamma` is
    data). One compile serves them all, and the GPU works on all runs' worlds at once.

    Returns:
      init: `init(rngs[R], gammas f32[R] | None = None) -> Carry` with a leading axis R on every
        leaf (gammas default to cfg.gamma for every run).
      train_interval: `train_interval(carry) -> (carry, metrics)`, metrics as `make_train`'s
        with a leading axis R. Under vmap the update loop makes as many trips as the run that
        owes the most updates (the others' states are held by a select), and the actor's
        `lax.cond` becomes a select (the actor step is computed for every run at every
        update; the delay still decides which count).
    """
    if runs < 1:
        raise ValueError(f"make_train_runs: runs must be >= 1, got {runs}")
    _, interval1 = make_train(env, cfg, donate=False)
    init_worlds, init_learner = _init_parts(env, cfg, None)
    worlds = jax.jit(jax.vmap(init_worlds))
    options = init_compiler_options(jax.devices()[0].platform)

    @functools.partial(jax.jit, compiler_options=options)
    def learner(keys: jax.Array, obs: jax.Array, gammas: jax.Array | None):
        ts, buf = jax.vmap(init_learner)(keys, obs)
        if gammas is not None:
            ts = ts.replace(gamma=jnp.asarray(gammas, jnp.float32))
        return ts, buf

    def init(rngs: jax.Array, gammas: jax.Array | None = None) -> Carry:
        if rngs.shape[0] != runs:
            raise ValueError(f"make_train_runs: {rngs.shape[0]} keys for {runs} runs")
        (env_state, policy_ep), keys = worlds(rngs)
        ts, buf = learner(keys, env_state.obs, gammas)
        return Carry(train_state=ts, env_state=env_state, buffer=buf, policy_episode=policy_ep)

    interval = jax.jit(jax.vmap(interval1), donate_argnums=(0,) if donate else ())
    return init, interval
