"""The TD3 learner: its state, the clipped double-Q target and one gradient step.

TD3 (Fujimoto et al. 2018) as the paper uses it: one actor, twin critics and target copies of
all three; clipped double-Q targets with target-policy smoothing noise (std `target_noise`,
clipped at `target_noise_clip`) on every action component except a3 (`choosers.A3`, the sign
that picks the push's side); actor and Polyak target updates (rate `tau`) once every
`policy_delay` critic updates; Adam. Critics carry BatchNorm (see `networks`): training mode
when fitting the critics, running averages for targets, the actor loss and acting. With
`TD3Config.candidates` the actor is also pulled toward the best-scored of random actions
(`choosers.best_candidate`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from mjx_clutter import replay, sharding
from mjx_clutter.choosers import a3_mask, best_candidate
from mjx_clutter.config import TD3Config
from mjx_clutter.networks import make_networks, use_patch_conv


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
        its rows of the global draw (`sharding.draw`).
    """
    eps = noise_std * sharding.draw(jax.random.normal, rng, action.shape, axis_name)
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
