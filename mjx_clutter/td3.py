"""TD3 for pushes: train state, losses, updates, and the jitted training loop.

TD3 (Fujimoto et al. 2018) as the paper uses it: one actor, twin critics and target copies of
all three; clipped double-Q targets with target-policy smoothing noise (std `target_noise`,
clipped at `target_noise_clip`) on every action component except a3 (index 2, the sign that
picks the push's side); actor and Polyak target updates (rate `tau`) once every `policy_delay`
critic updates; Adam. Critics carry BatchNorm (see `networks`): training mode when fitting the
critics, running averages for targets, the actor loss and acting.

Beyond the paper, off by default: `TD3Config.candidates` (`make_explore`, `best_candidate`:
critic-scored random actions in training's acting and a pull of the actor toward the best of
them) and `TD3Config.action_octaves` (Fourier features of the action in the critics).

`make_train(env, cfg)` returns `init(rng) -> Carry` and a jitted `train_interval(carry) ->
(carry, metrics)` (purejaxrl style): `cfg.steps_per_interval` decisions of all `cfg.num_envs`
worlds under `lax.scan`, each one act -> env.step -> masked replay insert of the pushes ->
gradient updates, with no host transfer inside.

`make_train(env, cfg, mesh=...)` runs the same loop data-parallel over the devices of a mesh
(`shard_map`; worlds, replay rows and minibatch rows split, gradients averaged), the one-device
run up to float rounding: see its docstring.

Env contract (a brax `Env` already batched over `num_envs`, e.g. `VmapWrapper(env, num_envs)`):
- `reset(key)` (or `reset(keys[num_envs])` when the wrapper has no `batch_size`) and
  `step(state, action f32[num_envs, A])` return a `brax.envs.base.State` with
  `obs` f32[num_envs, H, W, C] (layout `networks.OBS_LAYOUT`), `reward` f32[num_envs],
  `done` bool/f32[num_envs];
- `state.info["is_push"]` bool[num_envs]: the decision that produced this state was a push (only
  these transitions are stored; the action is ignored by the env for grasp decisions);
- the env resets a world itself on the step after `done` (that step is not a push); the stored
  transition is (obs before, action, reward, obs after, done after);
- optional `state.info["episode_done"]` (or `"episode_end"`, as `ClutterEnv` names it)
  bool[num_envs] and `state.info["episode"]`, a dict of [num_envs] per-episode figures valid
  where the episode ended; their sums over finished episodes are reported per interval.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from mjx_clutter import replay, sharding, symmetry
from mjx_clutter.config import TD3Config
from mjx_clutter.networks import make_networks, use_patch_conv

EPISODE_DONE_KEYS = ("episode_done", "episode_end")
"""info keys (first found) flagging worlds whose episode ended on this step."""

A3 = 2
"""Index of a3, the push-side sign: no target-policy noise and no evaluation noise on it."""


@struct.dataclass
class TrainState:
    """Everything TD3 learns or counts; one pytree (checkpointed whole).

    Parameters are flax variable dicts; the critic's hold the twins "q1" and "q2". `rng` is a
    raw uint32[2] key.
    """

    actor_params: Any
    critic_params: Any
    target_actor_params: Any
    target_critic_params: Any
    critic_batch_stats: Any
    target_critic_batch_stats: Any
    actor_opt_state: Any
    critic_opt_state: Any
    critic_steps: jnp.ndarray
    """i32[]: critic updates done."""
    actor_steps: jnp.ndarray
    """i32[]: actor (and target) updates done."""
    decisions: jnp.ndarray
    """i32[]: env decisions summed over worlds."""
    pushes: jnp.ndarray
    """i32[]: push transitions stored, summed over worlds (drives warm-up)."""
    update_credit: jnp.ndarray
    """f32[]: gradient updates owed (updates_per_step per stored push), spent in whole units."""
    rng: jnp.ndarray
    gamma: jnp.ndarray
    """f32[]: discount of the targets (cfg.gamma at creation). Data, not a compile-time
    constant, so that runs of different discounts share one program (`make_train_runs`)."""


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


def _optimizers(cfg: TD3Config):
    return optax.adam(cfg.actor_lr), optax.adam(cfg.critic_lr)


def create_train_state(
    cfg: TD3Config, rng: jax.Array, obs_shape: tuple[int, ...], action_dim: int = 4
) -> TrainState:
    """Fresh networks (targets equal to them), optimiser states and zero counters.

    Args:
      cfg: the TD3 configuration (networks, learning rates).
      rng: a PRNG key.
      obs_shape: (H, W, C) of one observation.
      action_dim: A.
    """
    actor, critic = make_networks(cfg, action_dim)
    k_a, k_c, k_state = jax.random.split(rng, 3)
    obs = jnp.zeros((1, *obs_shape), jnp.float32)
    act = jnp.zeros((1, action_dim), jnp.float32)
    actor_params = actor.init(k_a, obs)["params"]
    cvars = critic.init(k_c, obs, act)
    return train_state_from(cfg, actor_params, cvars, k_state)


def train_state_from(
    cfg: TD3Config, actor_params: Any, critic_vars: Any, rng: jax.Array
) -> TrainState:
    """A fresh TrainState around given networks: targets equal to them, fresh optimiser states,
    zero counters, gamma from cfg.

    Args:
      cfg: the TD3 configuration (learning rates, gamma).
      actor_params: the actor's flax "params".
      critic_vars: the critics' flax variables ("params" and "batch_stats").
      rng: the state's PRNG key (typed, or raw uint32[2]).
    """
    actor_opt, critic_opt = _optimizers(cfg)
    return TrainState(
        actor_params=actor_params,
        critic_params=critic_vars["params"],
        target_actor_params=actor_params,
        target_critic_params=critic_vars["params"],
        critic_batch_stats=critic_vars["batch_stats"],
        target_critic_batch_stats=critic_vars["batch_stats"],
        actor_opt_state=actor_opt.init(actor_params),
        critic_opt_state=critic_opt.init(critic_vars["params"]),
        critic_steps=jnp.zeros((), jnp.int32),
        actor_steps=jnp.zeros((), jnp.int32),
        decisions=jnp.zeros((), jnp.int32),
        pushes=jnp.zeros((), jnp.int32),
        update_credit=jnp.zeros((), jnp.float32),
        rng=jax.random.key_data(rng) if _is_typed(rng) else rng,
        gamma=jnp.asarray(cfg.gamma, jnp.float32),
    )


def _is_typed(key) -> bool:
    return jnp.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key)


def a3_mask(action_dim: int) -> jnp.ndarray:
    """f32[A]: 1 on every action component except a3 (0)."""
    return jnp.ones((action_dim,), jnp.float32).at[A3].set(0.0)


def _noise(sampler, rng: jax.Array, shape, axis_name: str | None, **kw) -> jnp.ndarray:
    """`sampler(rng, shape, f32, **kw)` (a jax.random sampler) for this device's rows.

    With `axis_name` (k devices, `shape[0]` rows each), the draw is made for all k * shape[0]
    rows of the global batch and this device's block kept: k devices draw, row for row, what one
    device draws. The redundant draw costs k x rows x A random numbers, nothing beside a step.
    """
    if axis_name is None:
        return sampler(rng, shape, jnp.float32, **kw)
    k = sharding.axis_size(axis_name)
    full = sampler(rng, (shape[0] * k, *shape[1:]), jnp.float32, **kw)
    return sharding.local_rows(full, axis_name)


def target_policy_action(
    action: jnp.ndarray,
    rng: jax.Array,
    noise_std: float,
    noise_clip: float,
    *,
    axis_name: str | None = None,
) -> jnp.ndarray:
    """Target-policy smoothing: clip(a + clip(eps, -c, c) * m, -1, 1), eps ~ N(0, std^2), m zero
    at a3.

    Args:
      action: f32[B, A] target actor output pi'(s').
      rng: key of the noise (`noise_std * jax.random.normal(rng, action.shape)`).
      axis_name: inside `shard_map`, `action` is this device's block of a global batch and eps
        its rows of the global draw (see `_noise`).
    """
    eps = noise_std * _noise(jax.random.normal, rng, action.shape, axis_name)
    eps = jnp.clip(eps, -noise_clip, noise_clip) * a3_mask(action.shape[-1])
    return jnp.clip(action + eps, -1.0, 1.0)


def td3_target(
    reward: jnp.ndarray,
    done: jnp.ndarray,
    next_obs: jnp.ndarray,
    rng: jax.Array,
    policy_fn: Callable[[jnp.ndarray], jnp.ndarray],
    q_fn: Callable[[jnp.ndarray, jnp.ndarray], jnp.ndarray],
    *,
    gamma: float,
    noise_std: float,
    noise_clip: float,
    axis_name: str | None = None,
) -> jnp.ndarray:
    """Clipped double-Q target y = r + gamma (1 - done) min(Q1', Q2')(s', a~'), a pure function.

    a~' = `target_policy_action(policy_fn(next_obs), rng, noise_std, noise_clip, axis_name=...)`
    (no noise on a3).

    Args:
      reward: f32[B]; done: bool/f32[B] (1 = no bootstrap); next_obs: [B, ...].
      policy_fn: next_obs -> f32[B, A], the target actor.
      q_fn: (next_obs, action) -> f32[2, B], the target twin critic.

    Returns:
      f32[B], gradient-stopped.
    """
    a = target_policy_action(policy_fn(next_obs), rng, noise_std, noise_clip, axis_name=axis_name)
    q = q_fn(next_obs, a)
    y = reward + gamma * (1.0 - done.astype(jnp.float32)) * jnp.minimum(q[0], q[1])
    return jax.lax.stop_gradient(y)


PULL_CLIP = 0.95
"""Candidates are clipped to [-PULL_CLIP, PULL_CLIP] as the actor's pull targets: a tanh output
pulled toward +-1 would saturate, and a saturated unit's gradient vanishes."""


def best_candidate(
    obs: jnp.ndarray,
    fixed: jnp.ndarray,
    rng: jax.Array,
    n_random: int,
    q_fn: Callable[[jnp.ndarray, jnp.ndarray], jnp.ndarray],
    *,
    axis_name: str | None = None,
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """The best of F given and `n_random` uniform random actions per observation, scored by the
    critics' minimum: the twin critic's min(Q1, Q2), or over every critic of an ensemble (ties
    go to the first, so to fixed[:, 0]).

    Args:
      obs: [B, H, W, C] observations.
      fixed: f32[B, F, A] actions to score in any case (fixed[:, 0]: the actor's).
      rng: key of the random actions (uniform in [-1, 1]^A).
      n_random: static count of random actions (>= 0).
      q_fn: (obs, actions f32[B, K, A]) -> f32[C, B, K], the values of C critics (2: a twin).
      axis_name: inside `shard_map`, obs is this device's block and the draws its rows of the
        global draw (see `_noise`).

    Returns:
      best f32[B, A]; its score f32[B]; the score of fixed[:, 0] f32[B].
    """
    b, _, a_dim = fixed.shape
    rand = _noise(jax.random.uniform, rng, (b, n_random, a_dim), axis_name, minval=-1.0, maxval=1.0)
    cands = jnp.concatenate([fixed, rand], axis=1)
    q = jnp.min(jnp.stack(q_fn(obs, cands)), axis=0)
    k = jnp.argmax(q, axis=1)
    best = jnp.take_along_axis(cands, k[:, None, None], axis=1)[:, 0]
    return best, jnp.max(q, axis=1), q[:, 0]


def make_act(cfg: TD3Config, action_dim: int = 4, axis_name: str | None = None) -> Callable:
    """The acting function of the actor that `cfg` describes.

    Returns `act(actor_params, obs, rng, noise_std, noise_a3=False) -> f32[B, A]`:
    clip(pi(obs) + noise, -1, 1), Gaussian noise of std `noise_std` on every component, a3 only
    when `noise_a3` (training: `expl_noise`, a3 included; evaluation: `eval_noise`, a3 exact).
    obs is f32[B, H, W, C]. Pure; jit it or call it inside a jitted function. With `axis_name`
    (inside `shard_map`), obs is this device's block of the worlds and the noise its rows of the
    draw one device would make for all of them.
    """
    actor, _ = make_networks(cfg, action_dim)

    def act(actor_params, obs, rng, noise_std, noise_a3: bool = False):
        a = actor.apply({"params": actor_params}, obs)
        eps = noise_std * _noise(jax.random.normal, rng, a.shape, axis_name)
        if not noise_a3:
            eps = eps * a3_mask(action_dim)
        return jnp.clip(a + eps, -1.0, 1.0)

    return act


def make_select(
    cfg: TD3Config,
    action_dim: int = 4,
    axis_name: str | None = None,
    group: str = "none",
) -> Callable:
    """The critic-scored policy: training's acting with `cfg.candidates` (`make_explore`) and
    evaluation's with `eval.py --select` (and `--select --symmetries`).

    Returns `select(actor_params, critic_vars, obs, rng, n, noise_std, noise_a3=False) ->
    f32[B, A]`: the best by min(Q1, Q2) (`best_candidate` with the key fold_in(rng, 1);
    critic_vars {"params", "batch_stats"} in inference mode) of the actor's noise-free action
    and `n` (static) uniform random ones, plus Gaussian noise of std `noise_std` (key rng) on
    every component, a3 only when `noise_a3`, clipped to [-1, 1]. obs is f32[B, H, W, C]. Pure;
    jit it or call it inside a jitted function. With `axis_name` (inside `shard_map`), obs is
    this device's block and the draws its rows of the global draw (see `_noise`).

    `group` (`symmetry.GROUPS`, static): the actor's action on the image turned by each of its
    elements, turned back (as `make_turned_select` proposes them), in place of the actor's one
    action; all candidates are scored on the image itself, the random ones' frame. "none":
    the actor's action alone.
    """
    symmetry.check_group(group, "make_select")
    actor, critic = make_networks(cfg, action_dim, axis_name)

    def select(actor_params, critic_vars, obs, rng, n: int, noise_std, noise_a3: bool = False):
        fixed = _proposals(actor, actor_params, obs, group, action_dim)
        q_fn = lambda o, c: critic.apply(critic_vars, o, c, train=False)  # noqa: E731
        return _choose(obs, fixed, q_fn, rng, n, noise_std, noise_a3, action_dim, axis_name)

    return select


def _choose(obs, fixed, q_fn, rng, n: int, noise_std, noise_a3: bool, action_dim: int, axis_name):
    """`make_select`'s rule: the best by `q_fn` (`best_candidate`, key fold_in(rng, 1)) of the
    actions `fixed` f32[B, F, A] and `n` random ones, plus Gaussian noise of std `noise_std`
    (key rng; on a3 only when `noise_a3`), clipped to [-1, 1]."""
    k = jax.random.fold_in(rng, 1)
    best, _, _ = best_candidate(obs, fixed, k, n, q_fn, axis_name=axis_name)
    eps = noise_std * _noise(jax.random.normal, rng, best.shape, axis_name)
    if not noise_a3:
        eps = eps * a3_mask(action_dim)
    return jnp.clip(best + eps, -1.0, 1.0)


def make_ensemble_select(cfgs: Sequence[TD3Config], action_dim: int = 4, group: str = "none"):
    """`make_select` over an ensemble of M trained runs (evaluation's `eval.py --ensemble`).

    Every run's actor proposes its push (with `group`, its pushes on the turned images, turned
    back), `n` uniform random pushes join them, and each candidate scores the minimum over all
    2M critics: a candidate wins only where every critic values it, so one critic's error no
    longer wins the argmax on its own.

    Returns `select(actor_params, critic_vars, obs, rng, n, noise_std) -> f32[B, A]`, where
    actor_params and critic_vars are sequences of the M runs' (in the order of `cfgs`), obs is
    f32[B, H, W, C], `n` static; the best candidate plus Gaussian noise of std `noise_std` on
    every component but a3, clipped to [-1, 1]. Pure; jit it.
    """
    symmetry.check_group(group, "make_ensemble_select")
    nets = [make_networks(c, action_dim) for c in cfgs]

    def select(actor_params, critic_vars, obs, rng, n: int, noise_std):
        members = list(zip(nets, actor_params, critic_vars, strict=True))
        fixed = jnp.concatenate(
            [_proposals(a, p, obs, group, action_dim) for (a, _), p, _ in members], axis=1
        )

        def q_fn(o, c):
            qs = [cr.apply(v, o, c, train=False) for (_, cr), _, v in members]
            return jnp.concatenate([jnp.stack(q) for q in qs], axis=0)  # [2M, B, K]

        return _choose(obs, fixed, q_fn, rng, n, noise_std, False, action_dim, None)

    return select


def _proposals(actor, actor_params, obs: jnp.ndarray, group: str, action_dim: int):
    """f32[B, G, A]: the actor's pushes on obs f32[B, H, W, C] (with `group`, on each turned
    image, turned back), the untouched image's first."""
    if group == "none":  # static: the actor's one push, as training acts
        return actor.apply({"params": actor_params}, obs)[:, None]
    _, _, back = _turned_pushes(actor, actor_params, obs, group, action_dim)
    return jnp.swapaxes(back, 0, 1)


def _turned_pushes(actor, actor_params, obs: jnp.ndarray, group: str, action_dim: int):
    """The actor's pushes on obs f32[B, H, W, C] turned by each of the G elements of `group`:
    (the turned images f32[G * B, H, W, C], the pushes on them f32[G * B, A] in their frames,
    those pushes turned back into the table's frame f32[G, B, A])."""
    turned = symmetry.turned_images(obs, group)  # [G, B, H, W, C]
    g, b = turned.shape[:2]
    flat = turned.reshape(g * b, *turned.shape[2:])
    a = actor.apply({"params": actor_params}, flat)
    return flat, a, symmetry.untransform_actions(a.reshape(g, b, action_dim), group)


def make_turned_select(cfg: TD3Config, group: str, action_dim: int = 4) -> Callable:
    """The policy that picks the orientation: the actor's push on the image turned by each
    element g of `group` (`symmetry.GROUPS`), scored by min(Q1, Q2) in that turned frame, the
    best turned back into the table's frame (`eval.py --symmetries`).

    The table is unchanged by these symmetries, so each g gives the actor's own proposal for
    the same clutter and the critics' value of it, both on inputs like those they trained on.
    An actor whose pushes all go to one side (its a3 never crosses 0) then pushes to any side.

    Returns `select(actor_params, critic_vars, obs, rng, noise_std) -> f32[B, A]`: that action
    plus Gaussian noise of std `noise_std` on every component but a3, clipped to [-1, 1]; obs is
    f32[B, H, W, C], critic_vars {"params", "batch_stats"} (inference mode). Pure; jit it.
    """
    symmetry.check_group(group, "make_turned_select")
    actor, critic = make_networks(cfg, action_dim)

    def select(actor_params, critic_vars, obs, rng, noise_std):
        flat, a, back = _turned_pushes(actor, actor_params, obs, group, action_dim)
        q1, q2 = critic.apply(critic_vars, flat, a, train=False)
        q = jnp.minimum(q1, q2).reshape(back.shape[:2])
        best = jnp.take_along_axis(back, jnp.argmax(q, axis=0)[None, :, None], axis=0)[0]
        eps = noise_std * jax.random.normal(rng, best.shape) * a3_mask(action_dim)
        return jnp.clip(best + eps, -1.0, 1.0)

    return select


def make_explore(cfg: TD3Config, action_dim: int = 4, axis_name: str | None = None) -> Callable:
    """Training's acting: `explore(ts, obs, rng) -> f32[B, A]`.

    With `cfg.candidates` 0, `make_act`'s action with `expl_noise` on every component (the
    paper). Otherwise the best-scored (`best_candidate`, the online critics' running averages)
    of the actor's action and `cfg.candidates` uniform random ones, plus the same noise, clipped
    to [-1, 1]. Pure; call it inside a jitted function.
    """
    act = make_act(cfg, action_dim, axis_name)
    if cfg.candidates == 0:
        return lambda ts, obs, rng: act(ts.actor_params, obs, rng, cfg.expl_noise, noise_a3=True)
    select = make_select(cfg, action_dim, axis_name)

    def explore(ts: TrainState, obs, rng):
        cv = {"params": ts.critic_params, "batch_stats": ts.critic_batch_stats}
        return select(ts.actor_params, cv, obs, rng, cfg.candidates, cfg.expl_noise, noise_a3=True)

    return explore


def _polyak(target, online, tau):
    return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


def make_update(cfg: TD3Config, action_dim: int = 4, axis_name: str | None = None) -> Callable:
    """One TD3 gradient step on a minibatch: `update(ts, batch) -> (ts, metrics)`.

    batch is a `replay.Transition` of B = cfg.batch_size rows. Always a critic update; when the
    new critic step count is a multiple of `policy_delay`, also an actor update and Polyak
    updates of all targets (target batch stats included). metrics: `critic_loss` (sum of both
    critics' MSE), `q_mean` (mean of Q1, Q2 on the batch), `actor_loss` (-mean Q1(s, pi(s)),
    0 when no actor step), `actor_update` (0/1), all f32[].

    With `axis_name` (inside `shard_map` over k devices), batch is this device's block of B / k
    rows of the global minibatch and `ts` is replicated. Each device takes the mean loss over
    its rows; the gradients are averaged over devices (`pmean`), which is the gradient of the
    mean over all B rows; the critics' BatchNorm statistics span all B rows (`networks`); the
    target noise is the global draw's rows. Every device then applies the same Adam step to the
    same averaged gradient, so parameters stay replicated, and equal the one-device ones up to
    float rounding (sums in another order). Metrics are global means.
    """
    # On a CPU, XLA's convolution gradients inside the training loop's update loop run far
    # slower than alone (networks.PatchConv); the update convolves by patches there.
    actor, critic = make_networks(cfg, action_dim, axis_name, patch_conv=use_patch_conv())
    actor_opt, critic_opt = _optimizers(cfg)

    def mean(x):  # over all devices' rows (equal row counts: the mean of the per-device means)
        return x if axis_name is None else jax.lax.pmean(x, axis_name)

    def update(ts: TrainState, batch: replay.Transition):
        rng, k_noise = jax.random.split(ts.rng)

        def policy_t(o):
            return actor.apply({"params": ts.target_actor_params}, o)

        def q_t(o, a):
            tv = {"params": ts.target_critic_params, "batch_stats": ts.target_critic_batch_stats}
            return critic.apply(tv, o, a, train=False)

        y = td3_target(
            batch.reward, batch.done, batch.next_obs, k_noise, policy_t, q_t,
            gamma=ts.gamma, noise_std=cfg.target_noise, noise_clip=cfg.target_noise_clip,
            axis_name=axis_name,
        )  # fmt: skip

        def critic_loss(cp):
            q, new_vars = critic.apply(
                {"params": cp, "batch_stats": ts.critic_batch_stats},
                batch.obs,
                batch.action,
                train=True,
                mutable=["batch_stats"],
            )
            loss = jnp.mean(jnp.sum((q - y[None]) ** 2, axis=0))
            return loss, (new_vars["batch_stats"], jnp.mean(q))

        (closs, (bstats, q_mean)), g = jax.value_and_grad(critic_loss, has_aux=True)(
            ts.critic_params
        )
        # Each device's gradient covers its own uses of the parameters (the transpose of the
        # BatchNorm pmean brings every device's loss into them); their mean over devices is the
        # gradient of the mean loss over all rows.
        closs, q_mean, g = mean(closs), mean(q_mean), mean(g)
        upd, copt = critic_opt.update(g, ts.critic_opt_state, ts.critic_params)
        ts = ts.replace(
            critic_params=optax.apply_updates(ts.critic_params, upd),
            critic_opt_state=copt,
            critic_batch_stats=bstats,
            critic_steps=ts.critic_steps + 1,
            rng=rng,
        )

        def actor_step(ts: TrainState):
            def actor_loss(ap):
                a = actor.apply({"params": ap}, batch.obs)
                cv = {"params": ts.critic_params, "batch_stats": ts.critic_batch_stats}
                loss = -jnp.mean(critic.apply(cv, batch.obs, a, train=False)[0])
                if cfg.candidates > 0:
                    # Gradient ascent on Q1 finds only the nearest peak: also pull the actor
                    # toward a better-scored action found by sampling (the replay's own action
                    # among them), where there is one.
                    fixed = jnp.stack([jax.lax.stop_gradient(a), batch.action], axis=1)
                    q_fn = lambda o, c: critic.apply(cv, o, c, train=False)  # noqa: E731
                    k = jax.random.fold_in(k_noise, 1)
                    best, q_best, q_pi = best_candidate(
                        batch.obs, fixed, k, cfg.candidates, q_fn, axis_name=axis_name
                    )
                    target = jax.lax.stop_gradient(jnp.clip(best, -PULL_CLIP, PULL_CLIP))
                    pull = jnp.where(q_best > q_pi, jnp.sum((a - target) ** 2, axis=-1), 0.0)
                    loss = loss + cfg.candidate_pull * jnp.mean(pull)
                return loss

            aloss, ga = jax.value_and_grad(actor_loss)(ts.actor_params)
            aloss, ga = mean(aloss), mean(ga)
            upd, aopt = actor_opt.update(ga, ts.actor_opt_state, ts.actor_params)
            ap = optax.apply_updates(ts.actor_params, upd)
            ts = ts.replace(
                actor_params=ap,
                actor_opt_state=aopt,
                actor_steps=ts.actor_steps + 1,
                target_actor_params=_polyak(ts.target_actor_params, ap, cfg.tau),
                target_critic_params=_polyak(ts.target_critic_params, ts.critic_params, cfg.tau),
                target_critic_batch_stats=_polyak(
                    ts.target_critic_batch_stats, ts.critic_batch_stats, cfg.tau
                ),
            )
            return ts, aloss, jnp.ones((), jnp.float32)

        def no_actor_step(ts: TrainState):
            return ts, jnp.zeros((), jnp.float32), jnp.zeros((), jnp.float32)

        do_actor = ts.critic_steps % cfg.policy_delay == 0
        ts, aloss, did = jax.lax.cond(do_actor, actor_step, no_actor_step, ts)
        metrics = {"critic_loss": closs, "q_mean": q_mean, "actor_loss": aloss, "actor_update": did}
        return ts, metrics

    return update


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
        if "is_push" not in env_state.info:
            raise ValueError("make_train: env state.info must hold 'is_push' bool[num_envs]")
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
        env.step; insert of the rows with `info["is_push"]`; then gradient updates in a
        `lax.while_loop` while the update credit (`updates_per_step` per stored push, accrued
        once the buffer holds `batch_size` rows) is >= 1, at most `updates_per_decision(cfg)`.
        metrics (dict of f32[]/i32[] arrays): critic_loss, q_mean (means over the interval's
        critic updates), actor_loss (mean over actor updates), updates, actor_updates,
        pushes (stored this interval), push_reward_sum, push_reward_mean, warmup_fraction,
        buffer_size, total_pushes, critic_steps; with `info["episode_done"]` (or
        `"episode_end"`): episodes and `episode/<key>`, sums over finished episodes of
        `info["episode"][key]`, and policy_episodes and `policy_episode/<key>`, the same over
        the finished episodes that began once the warm-up was over (`Carry.policy_episode`).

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
    # Half the push zone's side in policy pixels (`symmetry.shift`): only a clutter env has one.
    if cfg.augment_shift > 0:
        zone_px = env.cfg.push_zone_half / env.cfg.render.table_size * env.cfg.render.policy_res
    else:
        zone_px = 0.0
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
        a_rand = _noise(jax.random.uniform, k_rand, a_pol.shape, axis, minval=-1.0, maxval=1.0)
        warm = ts.pushes < cfg.warmup_pushes
        action = jnp.where(warm, a_rand, a_pol)

        nstate = env.step(env_state, action)
        is_push = nstate.info["is_push"].astype(bool)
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
            batch = symmetry.shift(batch, jax.random.fold_in(k_s, 2), cfg.augment_shift, zone_px)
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
        info = nstate.info
        done_key = next((k for k in EPISODE_DONE_KEYS if k in info), None)
        policy_ep = carry.policy_episode
        if done_key is not None:
            ended = info[done_key].astype(bool)
            ep_done = ended.astype(jnp.float32)
            by_policy = ep_done * policy_ep
            m["episodes"] = total(ep_done.sum())
            m["policy_episodes"] = total(by_policy.sum())
            for k, v in info.get("episode", {}).items():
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
