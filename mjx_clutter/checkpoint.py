"""Orbax checkpoints of TD3 training, with the config beside the weights.

Layout of a workdir:

    WORKDIR/config.json        TD3Config (`config.dumps`), written at every save
    WORKDIR/env_config.json    EnvConfig, when `save(..., env_cfg=...)` got one
    WORKDIR/<step>/state       the whole `td3.TrainState` (orbax StandardSave)
    WORKDIR/<step>/meta        JSON: obs_shape, action_dim, td3 config dict, env config dict
    WORKDIR/<step>/buffer      the replay buffer, only with `save(..., buffer=...)`
    WORKDIR/<step>/actor       the actor's parameters alone, in a policy checkpoint
                               (`save_policy`: what is shipped and evaluated)
    WORKDIR/<step>/critic      optionally beside it, the twin critics' variables (params and
                               batch_stats): `Policy.select` scores candidate actions with them

The replay buffer is optional because of its size: `replay.bytes_per_transition` times
`buffer_size` (2.8 GB for the default 100k depth transitions; tens of GB for a full-card
buffer). Save it to resume training exactly; leave it out for evaluation checkpoints.
`step` is any increasing integer (e.g. the stored pushes or the interval count).

`restore_policy(workdir)` needs nothing but the directory: the networks are rebuilt from the
saved config and observation shape.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp

from mjx_clutter import config as config_lib
from mjx_clutter import replay
from mjx_clutter.config import TD3Config
from mjx_clutter.networks import make_networks
from mjx_clutter.td3 import (
    TrainState,
    create_train_state,
    make_act,
    make_ensemble_select,
    make_select,
    make_turned_select,
)

CONFIG_FILE = "config.json"
ENV_CONFIG_FILE = "env_config.json"


def _manager(workdir: str, create: bool, max_to_keep: int | None = None) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(
        max_to_keep=max_to_keep, create=create, enable_async_checkpointing=False
    )
    return ocp.CheckpointManager(os.path.abspath(workdir), options=options)


def save(
    workdir: str,
    step: int,
    train_state: TrainState,
    cfg: TD3Config,
    *,
    obs_shape: tuple[int, ...],
    action_dim: int = 4,
    buffer: replay.ReplayBuffer | None = None,
    env_cfg: Any = None,
    max_to_keep: int | None = 3,
) -> str:
    """Save `train_state` (and optionally `buffer`) as checkpoint `step` of `workdir`.

    Args:
      obs_shape: (H, W, C) of one observation (needed to rebuild the networks).
      env_cfg: optional `EnvConfig`, stored as JSON beside the TD3 config.
      max_to_keep: older steps beyond this many are deleted (None keeps all).

    Returns:
      The step's directory. Synchronous: the files are complete when it returns.
    """
    items = {"state": ocp.args.StandardSave(train_state)}
    if buffer is not None:
        items["buffer"] = ocp.args.StandardSave(buffer)
    return _save(workdir, step, items, cfg, env_cfg, obs_shape, action_dim, max_to_keep)


def _save(workdir, step, items, cfg, env_cfg, obs_shape, action_dim, max_to_keep) -> str:
    """Write the configs beside the checkpoint, then `items` plus the metadata as `step`."""
    os.makedirs(workdir, exist_ok=True)
    with open(os.path.join(workdir, CONFIG_FILE), "w") as f:
        f.write(config_lib.dumps(cfg))
    if env_cfg is not None:
        with open(os.path.join(workdir, ENV_CONFIG_FILE), "w") as f:
            f.write(config_lib.dumps(env_cfg))
    meta = {
        "obs_shape": [int(s) for s in obs_shape],
        "action_dim": int(action_dim),
        "td3": config_lib.to_dict(cfg),
        "env": None if env_cfg is None else config_lib.to_dict(env_cfg),
    }
    items = {**items, "meta": ocp.args.JsonSave(meta)}
    with _manager(workdir, create=True, max_to_keep=max_to_keep) as mngr:
        mngr.save(int(step), args=ocp.args.Composite(**items), force=True)
        mngr.wait_until_finished()
    return os.path.join(os.path.abspath(workdir), str(int(step)))


def _restore(workdir: str, step: int, items: dict, what: str) -> dict:
    """Restore `items` of `step`; every orbax failure becomes one ValueError."""
    try:
        with _manager(workdir, create=False) as mngr:
            return mngr.restore(step, args=ocp.args.Composite(**items))
    except Exception as e:  # orbax raises assorted types for truncated or mismatched files
        raise ValueError(
            f"checkpoint {workdir!r} step {step}: cannot restore {what} ({e!r}); the files are "
            "corrupt or were written with another configuration"
        ) from e


def _here(abstract: Any) -> Any:
    """`abstract` (ShapeDtypeStructs) placed on this process's first device: without a target
    sharding orbax restores onto the devices that saved, so a GPU checkpoint would not load on
    a CPU."""
    dev = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=dev), abstract)


def _existing_step(workdir: str, step: int | None) -> int:
    if not os.path.isdir(workdir):
        raise FileNotFoundError(f"checkpoint directory {workdir!r} does not exist")
    with _manager(workdir, create=False) as mngr:
        steps = mngr.all_steps()
    if not steps:
        raise FileNotFoundError(f"no checkpoint steps in {workdir!r}")
    if step is None:
        return max(steps)
    if int(step) not in steps:
        raise FileNotFoundError(f"step {step} not in {workdir!r} (have {sorted(steps)})")
    return int(step)


def latest_step(workdir: str) -> int | None:
    """The newest step saved in `workdir`, or None when there is none."""
    try:
        return _existing_step(workdir, None)
    except FileNotFoundError:
        return None


def _read_meta(workdir: str, step: int) -> dict:
    try:
        with _manager(workdir, create=False) as mngr:
            meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        cfg = config_lib.from_dict(TD3Config, meta["td3"])
        obs_shape = tuple(int(s) for s in meta["obs_shape"])
        action_dim = int(meta["action_dim"])
    except (FileNotFoundError, ValueError, KeyError, TypeError, json.JSONDecodeError) as e:
        raise ValueError(
            f"checkpoint {workdir!r} step {step}: metadata (config) missing or corrupt: {e!r}"
        ) from e
    return {"cfg": cfg, "obs_shape": obs_shape, "action_dim": action_dim, "env": meta.get("env")}


def restore(
    workdir: str, step: int | None = None, *, with_buffer: bool = False
) -> tuple[TrainState, TD3Config, dict, replay.ReplayBuffer | None]:
    """Restore a `TrainState` from `workdir` (the newest step unless `step` is given).

    Returns:
      (train_state, cfg, meta, buffer): meta holds obs_shape, action_dim and the env config
      dict (or None); buffer is None unless `with_buffer`.

    Raises:
      FileNotFoundError: no such directory, no steps, or no such step (or no saved buffer).
      ValueError: the checkpoint's metadata or arrays are corrupt or do not match the config.
    """
    step = _existing_step(workdir, step)
    meta = _read_meta(workdir, step)
    cfg, obs_shape, action_dim = meta["cfg"], meta["obs_shape"], meta["action_dim"]
    abstract = _here(
        jax.eval_shape(
            lambda: create_train_state(cfg, jax.random.PRNGKey(0), obs_shape, action_dim)
        )
    )
    items = {"state": ocp.args.StandardRestore(abstract)}
    if with_buffer:
        if not os.path.isdir(os.path.join(os.path.abspath(workdir), str(step), "buffer")):
            raise FileNotFoundError(f"checkpoint {workdir!r} step {step} has no saved buffer")
        items["buffer"] = ocp.args.StandardRestore(
            _here(jax.eval_shape(lambda: replay.init(cfg.buffer_size, obs_shape, action_dim)))
        )
    out = _restore(workdir, step, items, "the train state")
    return out["state"], cfg, meta, out["buffer"] if with_buffer else None


@dataclass(frozen=True)
class Policy:
    """A restored actor. `act(obs f32[B, H, W, C], rng, noise_std=cfg.eval_noise) -> f32[B, A]`
    is jitted, with the evaluation rule (Gaussian noise on every component but a3).

    Where the checkpoint holds the critics (`save_policy(..., critic_vars=...)`), `select(obs,
    rng, n, noise_std, group="none")` is the critic-scored policy: the best by min(Q1, Q2) of
    the actor's noise-free action (with `group`, its actions on the image turned by each of the
    group's symmetries, turned back) and n uniform random ones (`td3.best_candidate`), then the
    same evaluation noise; and `turned(obs, rng, group, noise_std)` the policy that picks the
    orientation: the actor's push on the image turned by each symmetry of `group`, the best by
    the critics (`td3.make_turned_select`). Otherwise both are None.
    """

    params: Any
    act: Callable
    cfg: TD3Config
    obs_shape: tuple[int, ...]
    action_dim: int
    step: int
    select: Callable | None = None
    critic_vars: Any = None
    """The online critics' {"params", "batch_stats"} where the checkpoint holds them."""
    turned: Callable | None = None


def save_policy(
    workdir: str,
    step: int,
    actor_params: Any,
    cfg: TD3Config,
    *,
    obs_shape: tuple[int, ...],
    action_dim: int = 4,
    env_cfg: Any = None,
    critic_vars: Any = None,
) -> str:
    """Save only the actor's parameters (a policy to ship or evaluate: a few MB, where a full
    train state with critics, targets and optimiser moments is about 12 times larger), and
    optionally the online critics' variables ({"params", "batch_stats"}, about twice the
    actor) for `Policy.select`.

    `restore_policy` reads it like any checkpoint; `restore` and `restore_carry` do not.
    """
    items = {"actor": ocp.args.StandardSave(actor_params)}
    if critic_vars is not None:
        items["critic"] = ocp.args.StandardSave(critic_vars)
    return _save(workdir, step, items, cfg, env_cfg, obs_shape, action_dim, max_to_keep=1)


def export_policy(workdir: str, out: str, step: int | None = None) -> str:
    """Write the actor of a checkpoint in `workdir` (the newest step unless `step`) as a
    policy-only checkpoint in `out` (`save_policy`), with the same configs. Returns its step
    directory. Raises FileNotFoundError / ValueError as `restore` does."""
    step = _existing_step(workdir, step)
    meta = _read_meta(workdir, step)
    env = meta["env"]
    return save_policy(
        out,
        step,
        _policy_vars(workdir, step, meta, critics=False)[0],
        meta["cfg"],
        obs_shape=meta["obs_shape"],
        action_dim=meta["action_dim"],
        env_cfg=None if env is None else config_lib.from_dict(config_lib.EnvConfig, env),
    )


def _has_item(workdir: str, step: int, item: str) -> bool:
    return os.path.isdir(os.path.join(os.path.abspath(workdir), str(step), item))


def _policy_vars(workdir: str, step: int, meta: dict, critics: bool = True) -> tuple[Any, Any]:
    """(actor params, online critics' {"params", "batch_stats"} or None) of `step`.

    From a policy checkpoint: its `actor` item, and its `critic` item where it has one (and
    `critics` asks for it). From a full checkpoint: both from the one train-state restore.
    """
    if not _has_item(workdir, step, "actor"):
        ts = restore(workdir, step)[0]
        return ts.actor_params, {"params": ts.critic_params, "batch_stats": ts.critic_batch_stats}
    cfg, obs_shape, a_dim = meta["cfg"], meta["obs_shape"], meta["action_dim"]
    actor, critic = make_networks(cfg, a_dim)
    obs, act = jnp.zeros((1, *obs_shape)), jnp.zeros((1, a_dim))
    items = {"actor": lambda: actor.init(jax.random.PRNGKey(0), obs)["params"]}
    if critics and _has_item(workdir, step, "critic"):
        items["critic"] = lambda: dict(critic.init(jax.random.PRNGKey(0), obs, act))
    args = {k: ocp.args.StandardRestore(_here(jax.eval_shape(f))) for k, f in items.items()}
    got = _restore(workdir, step, args, "the policy")
    return got["actor"], got.get("critic")


def restore_env_config(workdir: str) -> config_lib.EnvConfig:
    """The EnvConfig a checkpoint was trained with (`ENV_CONFIG_FILE`), or the default
    EnvConfig when the workdir has none (checkpoints saved without `env_cfg`).
    Raises ValueError / TypeError / KeyError on a file that does not describe an EnvConfig."""
    path = os.path.join(workdir, ENV_CONFIG_FILE)
    if not os.path.exists(path):
        return config_lib.EnvConfig()
    with open(path) as f:
        return config_lib.from_dict(config_lib.EnvConfig, json.load(f))


def restore_policy(workdir: str, step: int | None = None, push_zone: float | None = None) -> Policy:
    """Rebuild the actor (and the critics, where saved) from a checkpoint's config alone and
    return its params, `act` and `select`.

    `push_zone` (a fraction of the table side, in (0, 1]): patch critics locate a push's start
    on the map in a push zone of this side rather than the one they trained with
    (`TD3Config.critic_patch_zone`); their parameters do not depend on it, since a patch
    critic sees a push only through the map around it. None: the trained zone.
    Works on full training checkpoints and on policy-only ones (`save_policy`).
    Raises FileNotFoundError / ValueError as `restore` does.
    """
    step = _existing_step(workdir, step)
    meta = _read_meta(workdir, step)
    cfg, a_dim = meta["cfg"], meta["action_dim"]
    if push_zone is not None and cfg.critic_patch > 0:
        cfg = dataclasses.replace(cfg, critic_patch_zone=float(push_zone))
    raw_act = make_act(cfg, a_dim)
    params, critic_vars = _policy_vars(workdir, step, meta)

    @jax.jit
    def _act(params, obs, rng, noise_std):
        return raw_act(params, obs, rng, noise_std, noise_a3=False)

    def act(obs: jnp.ndarray, rng: jax.Array, noise_std: float | None = None) -> jnp.ndarray:
        std = cfg.eval_noise if noise_std is None else noise_std
        return _act(params, obs, rng, jnp.float32(std))

    select = turned = None
    if critic_vars is not None:
        select_fns = {}

        def select(
            obs: jnp.ndarray,
            rng: jax.Array,
            n: int,
            noise_std: float | None = None,
            group: str = "none",
        ) -> jnp.ndarray:
            if group not in select_fns:
                select_fns[group] = jax.jit(make_select(cfg, a_dim, group=group), static_argnums=4)
            std = cfg.eval_noise if noise_std is None else noise_std
            return select_fns[group](params, critic_vars, obs, rng, int(n), jnp.float32(std))

        turned_fns = {}

        def turned(
            obs: jnp.ndarray, rng: jax.Array, group: str, noise_std: float | None = None
        ) -> jnp.ndarray:
            if group not in turned_fns:
                turned_fns[group] = jax.jit(make_turned_select(cfg, group, a_dim))
            std = cfg.eval_noise if noise_std is None else noise_std
            return turned_fns[group](params, critic_vars, obs, rng, jnp.float32(std))

    return Policy(
        params=params,
        act=act,
        cfg=cfg,
        obs_shape=meta["obs_shape"],
        action_dim=a_dim,
        step=step,
        select=select,
        critic_vars=critic_vars,
        turned=turned,
    )


def ensemble_select(policies: list[Policy], group: str = "none") -> Callable:
    """The critic-scored policy of an ensemble of restored policies (`td3.make_ensemble_select`):
    every actor proposes, every critic scores, the minimum over all of them ranks.

    Returns `select(obs f32[B, H, W, C], rng, n, noise_std=None) -> f32[B, A]`, jitted per n;
    the noise defaults to the first policy's `eval_noise`.
    Raises ValueError where a policy holds no critics or their observations or actions differ.
    """
    if not policies:
        raise ValueError("ensemble_select: no policies")
    first = policies[0]
    for p in policies:
        if p.critic_vars is None:
            raise ValueError("ensemble_select: every policy needs its critics")
        if tuple(p.obs_shape) != tuple(first.obs_shape) or p.action_dim != first.action_dim:
            raise ValueError(
                f"ensemble_select: observations {tuple(p.obs_shape)} / actions {p.action_dim} "
                f"differ from {tuple(first.obs_shape)} / {first.action_dim}"
            )
    fn = jax.jit(
        make_ensemble_select([p.cfg for p in policies], first.action_dim, group),
        static_argnums=4,
    )
    actors = [p.params for p in policies]
    critics = [p.critic_vars for p in policies]

    def select(obs: jnp.ndarray, rng: jax.Array, n: int, noise_std: float | None = None):
        std = first.cfg.eval_noise if noise_std is None else noise_std
        return fn(actors, critics, obs, rng, int(n), jnp.float32(std))

    return select


def push_policy(
    pol: Policy, select: int = 0, symmetries: str | None = None, ensemble: Callable | None = None
) -> Callable:
    """The push policy `policy(obs f32[B, H, W, C], rng) -> f32[B, A]` that eval.py runs for a
    restored policy: `ensemble` (an `ensemble_select`) with `select` random candidates where
    given; else the critic-scored `pol.select` with `select` candidates (and the `symmetries`
    group's turned pushes); else `pol.turned` for `symmetries` alone; else the actor.

    Raises ValueError (one line naming the flag) when `select` or `symmetries` asks for
    critics that `pol` does not hold, before anything is traced."""
    if ensemble is None and (select or symmetries) and pol.critic_vars is None:
        flag = "--select" if select else "--symmetries"
        raise ValueError(f"{flag}: the checkpoint holds no critics")
    if ensemble is not None:
        return lambda obs, r: ensemble(obs, r, select)
    if select:
        return lambda obs, r: pol.select(obs, r, select, group=symmetries or "none")
    if symmetries:
        return lambda obs, r: pol.turned(obs, r, symmetries)
    return lambda obs, r: pol.act(obs, r)


def chooser_hint(
    pol: Policy, select: int = 0, symmetries: str | None = None, ensemble: Callable | None = None
) -> str | None:
    """A one-line note for eval.py when a policy trained with critic-scored candidates is about
    to act by its actor alone (`push_policy`'s last case, for the same arguments): such actors
    learned to propose and their critics to choose, so the actor alone clears far less
    (docs/RESULTS.md: 0.05 / 0.00 of Test 1 / Test 2 against 0.95 / 1.00 scored). None
    otherwise."""
    critic_scored = ensemble is not None or select or symmetries
    if critic_scored or pol.critic_vars is None or not pol.cfg.candidates:
        return None
    return (
        f"note: this policy trained with {pol.cfg.candidates} critic-scored candidates and "
        f"acts here by its actor alone; --select {pol.cfg.candidates} scores pushes by its "
        "critics as in training"
    )


# ---------------------------------------------------------------------------------------------
# Whole training loop state, for an exact resume.


def save_carry(
    workdir: str,
    interval: int,
    carry: Any,
    cfg: TD3Config,
    env_cfg: Any,
    *,
    obs_shape: tuple[int, ...],
    action_dim: int = 4,
    max_to_keep: int | None = 2,
) -> str:
    """Save a `td3.Carry` (train state, replay buffer and the worlds' states) as step `interval`.

    With all three a resumed run continues exactly as an uninterrupted one would (on the same
    machine and software); `restore_policy` reads the same checkpoint for evaluation. A sharded
    carry (`td3.make_train(..., mesh=...)`) is saved as its global arrays (orbax writes each
    device's block; with several processes every process must call this) and `restore_carry`
    lays them out as its `like` is, one device or any mesh: a run resumes on another device
    count.
    """
    items = {
        "state": ocp.args.StandardSave(carry.train_state),
        "buffer": ocp.args.StandardSave(carry.buffer),
        "env": ocp.args.StandardSave(_sized_leaves(carry.env_state)),
    }
    return _save(workdir, interval, items, cfg, env_cfg, obs_shape, action_dim, max_to_keep)


def restore_carry(workdir: str, like: Any, step: int | None = None) -> tuple[Any, int]:
    """Restore the newest (or `step`) saved carry into the structure of `like` (a fresh
    `td3.Carry` of the same configuration). Returns (carry, interval).

    Raises FileNotFoundError (no checkpoint) or ValueError (corrupt, or a checkpoint without
    the replay buffer and world states, e.g. one written by `save`).
    """
    step = _existing_step(workdir, step)
    for item in ("buffer", "env"):
        if not os.path.isdir(os.path.join(os.path.abspath(workdir), str(step), item)):
            raise ValueError(f"checkpoint {workdir!r} step {step} has no saved {item}")
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
    items = {
        "state": ocp.args.StandardRestore(abstract.train_state),
        "buffer": ocp.args.StandardRestore(abstract.buffer),
        "env": ocp.args.StandardRestore(_sized_leaves(abstract.env_state)),
    }
    out = _restore(workdir, step, items, "the training state")
    leaves, treedef = jax.tree.flatten(like.env_state)
    it = iter(out["env"])
    env_state = jax.tree.unflatten(treedef, [next(it) if x.size else x for x in leaves])
    carry = like.replace(train_state=out["state"], buffer=out["buffer"], env_state=env_state)
    return carry, step


def _sized_leaves(tree) -> list:
    """The leaves of `tree` that hold data, as a list: orbax refuses zero-size arrays (an
    mjx.Data has several, e.g. `act` of a model without activations)."""
    return [x for x in jax.tree.leaves(tree) if x.size]


def main(argv: list[str] | None = None) -> int:
    """`python -m mjx_clutter.checkpoint export RUN OUT`: a policy-only copy of a run."""
    import argparse
    import sys

    p = argparse.ArgumentParser(
        prog="python -m mjx_clutter.checkpoint",
        description="Export the actor of a training checkpoint as a small policy checkpoint "
        "(what eval.py --checkpoint reads; a few MB instead of the full train state).",
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export", help="write RUN's actor (and configs) to OUT")
    e.add_argument("run", help="training workdir (train.py --workdir)")
    e.add_argument("out", help="new directory for the policy checkpoint")
    e.add_argument("--step", type=int, default=None, help="checkpoint step (default: newest)")
    a = p.parse_args(argv)
    if os.path.exists(a.out):
        print(f"error: {a.out} exists; choose a new directory", file=sys.stderr)
        return 2
    try:
        path = export_policy(a.run, a.out, a.step)
    except (FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
