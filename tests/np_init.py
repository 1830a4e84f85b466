"""Random inputs and network parameters drawn by NumPy, for tests whose values do not matter
beyond being random: a `jax.random` draw outside a jit compiles once per shape, and a flax
module's init one draw per parameter (on a small CPU, seconds each, the PRNG's bits most of
it); NumPy draws compile nothing. Tests of the initialisation itself keep flax's."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mjx_clutter import losses, networks


def uniform(seed: int, shape, lo: float = 0.0, hi: float = 1.0) -> jnp.ndarray:
    """f32[shape] uniform in [lo, hi) from NumPy's generator `seed`."""
    return jnp.asarray(np.random.default_rng(seed).uniform(lo, hi, shape), jnp.float32)


def variables(module, seed: int, *args, **kwargs):
    """Variables of `module.init(key, *args, **kwargs)`'s structure (shapes by abstract
    evaluation): kernels N(0, 1 / fan_in), other parameters N(0, 0.1^2), but BatchNorm scales
    1 and its running means 0 and variances 1, as flax starts them."""
    shapes = jax.eval_shape(module.init, jax.random.PRNGKey(0), *args, **kwargs)
    rng = np.random.default_rng(seed)

    def draw(path, s):
        name, collection = path[-1].key, path[0].key
        if collection == "batch_stats" or name == "scale":
            return jnp.full(s.shape, 1.0 if name in ("var", "scale") else 0.0, s.dtype)
        std = 1 / np.sqrt(np.prod(s.shape[:-1])) if name == "kernel" else 0.1
        return jnp.asarray(rng.normal(0.0, std, s.shape), s.dtype)

    return jax.tree_util.tree_map_with_path(draw, shapes)


def train_state(
    cfg, seed: int, obs_shape: tuple[int, ...], action_dim: int = 4
) -> losses.TrainState:
    """A fresh TrainState (`losses.train_state_from`, as `losses.create_train_state` makes it)
    around `variables`' networks."""
    actor, critic = networks.make_networks(cfg, action_dim)
    obs = jnp.zeros((1, *obs_shape), jnp.float32)
    ap = variables(actor, seed, obs)["params"]
    cv = variables(critic, seed + 1, obs, jnp.zeros((1, action_dim), jnp.float32))
    return losses.train_state_from(cfg, ap, cv, jnp.asarray([0, seed], jnp.uint32))
