"""Every way a push is chosen from a trained (or training) policy.

- `make_act`: the actor's action plus Gaussian noise (the paper's acting, training and
  evaluation alike);
- `make_select`: the best by the twin critics' min(Q1, Q2) of the actor's action (or its
  actions on the table's turned images, turned back) and uniform random ones, then the noise;
- `make_turned_select`: the actor's pushes on the turned images, each scored in its own frame;
- `make_explore`: training's acting, `make_act` or with `TD3Config.candidates` `make_select`.

Noise never touches a3 (index `A3`, the sign that picks the push's side) in evaluation. Every
function is pure and jittable; with `axis_name` (inside `shard_map`) its random draws are this
device's rows of the draw one device would make (`sharding.draw`).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from mjx_clutter import sharding, symmetry
from mjx_clutter.config import TD3Config
from mjx_clutter.networks import make_networks

A3 = 2
"""Index of a3, the push-side sign: no target-policy noise and no evaluation noise on it."""


def a3_mask(action_dim: int) -> jnp.ndarray:
    """f32[A]: 1 on every action component except a3 (0)."""
    return jnp.ones((action_dim,), jnp.float32).at[A3].set(0.0)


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
    critics' minimum, min(Q1, Q2) of a twin critic (ties go to the first, so to fixed[:, 0]).

    Args:
      obs: [B, H, W, C] observations.
      fixed: f32[B, F, A] actions to score in any case (fixed[:, 0]: the actor's).
      rng: key of the random actions (uniform in [-1, 1]^A).
      n_random: static count of random actions (>= 0).
      q_fn: (obs, actions f32[B, K, A]) -> f32[C, B, K], the values of C critics (2: a twin).
      axis_name: inside `shard_map`, obs is this device's block and the draws its rows of the
        global draw (`sharding.draw`).

    Returns:
      best f32[B, A]; its score f32[B]; the score of fixed[:, 0] f32[B].
    """
    b, _, a_dim = fixed.shape
    shape = (b, n_random, a_dim)
    rand = sharding.draw(jax.random.uniform, rng, shape, axis_name, minval=-1.0, maxval=1.0)
    cands = jnp.concatenate([fixed, rand], axis=1)
    q = jnp.min(jnp.stack(q_fn(obs, cands)), axis=0)
    k = jnp.argmax(q, axis=1)
    best = jnp.take_along_axis(cands, k[:, None, None], axis=1)[:, 0]
    return best, jnp.max(q, axis=1), q[:, 0]


def _add_noise(a, rng, noise_std, noise_a3: bool, axis_name) -> jnp.ndarray:
    """clip(a + noise, -1, 1) for actions f32[B, A]: Gaussian noise of std `noise_std` (key
    rng) on every component, a3 only when `noise_a3`."""
    eps = noise_std * sharding.draw(jax.random.normal, rng, a.shape, axis_name)
    if not noise_a3:
        eps = eps * a3_mask(a.shape[-1])
    return jnp.clip(a + eps, -1.0, 1.0)


def make_act(cfg: TD3Config, action_dim: int = 4, axis_name: str | None = None) -> Callable:
    """The acting function of the actor that `cfg` describes.

    Returns `act(actor_params, obs, rng, noise_std, noise_a3=False) -> f32[B, A]`:
    clip(pi(obs) + noise, -1, 1), Gaussian noise of std `noise_std` on every component, a3 only
    when `noise_a3` (training: `expl_noise`, a3 included; evaluation: `eval_noise`, a3 exact).
    obs is f32[B, H, W, C].
    """
    actor, _ = make_networks(cfg, action_dim)

    def act(actor_params, obs, rng, noise_std, noise_a3: bool = False):
        a = actor.apply({"params": actor_params}, obs)
        return _add_noise(a, rng, noise_std, noise_a3, axis_name)

    return act


def make_select(
    cfg: TD3Config,
    action_dim: int = 4,
    axis_name: str | None = None,
    group: str = "none",
) -> Callable:
    """The critic-scored policy: training's acting with `cfg.candidates` (`make_explore`) and
    evaluation's with `ChooserConfig.select` (and `ChooserConfig.symmetries`).

    Returns `select(actor_params, critic_vars, obs, rng, n, noise_std, noise_a3=False) ->
    f32[B, A]`: the best by min(Q1, Q2) (`best_candidate` with the key fold_in(rng, 1);
    critic_vars {"params", "batch_stats"} in inference mode) of the actor's noise-free action
    and `n` (static) uniform random ones, plus Gaussian noise of std `noise_std` (key rng) on
    every component, a3 only when `noise_a3`, clipped to [-1, 1]. obs is f32[B, H, W, C].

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
        k = jax.random.fold_in(rng, 1)
        best, _, _ = best_candidate(obs, fixed, k, n, q_fn, axis_name=axis_name)
        return _add_noise(best, rng, noise_std, noise_a3, axis_name)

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
    best turned back into the table's frame (`ChooserConfig.symmetries` without `select`).

    The table is unchanged by these symmetries, so each g gives the actor's own proposal for
    the same clutter and the critics' value of it, both on inputs like those they trained on.
    An actor whose pushes all go to one side (its a3 never crosses 0) then pushes to any side.

    Returns `select(actor_params, critic_vars, obs, rng, noise_std) -> f32[B, A]`: that action
    plus Gaussian noise of std `noise_std` on every component but a3, clipped to [-1, 1]; obs is
    f32[B, H, W, C], critic_vars {"params", "batch_stats"} (inference mode).
    """
    symmetry.check_group(group, "make_turned_select")
    actor, critic = make_networks(cfg, action_dim)

    def select(actor_params, critic_vars, obs, rng, noise_std):
        flat, a, back = _turned_pushes(actor, actor_params, obs, group, action_dim)
        q1, q2 = critic.apply(critic_vars, flat, a, train=False)
        q = jnp.minimum(q1, q2).reshape(back.shape[:2])
        best = jnp.take_along_axis(back, jnp.argmax(q, axis=0)[None, :, None], axis=0)[0]
        return _add_noise(best, rng, noise_std, False, None)

    return select


def make_explore(cfg: TD3Config, action_dim: int = 4, axis_name: str | None = None) -> Callable:
    """Training's acting: `explore(ts, obs, rng) -> f32[B, A]` for a `losses.TrainState` ts and
    obs f32[B, H, W, C].

    With `cfg.candidates` 0, `make_act`'s action with `expl_noise` on every component (the
    paper). Otherwise the best-scored (`best_candidate`, the online critics' running averages)
    of the actor's action and `cfg.candidates` uniform random ones, plus the same noise, clipped
    to [-1, 1].
    """
    act = make_act(cfg, action_dim, axis_name)
    if cfg.candidates == 0:
        return lambda ts, obs, rng: act(ts.actor_params, obs, rng, cfg.expl_noise, noise_a3=True)
    select = make_select(cfg, action_dim, axis_name)

    def explore(ts, obs, rng):
        cv = {"params": ts.critic_params, "batch_stats": ts.critic_batch_stats}
        return select(ts.actor_params, cv, obs, rng, cfg.candidates, cfg.expl_noise, noise_a3=True)

    return explore
