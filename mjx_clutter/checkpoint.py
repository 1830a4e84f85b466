"""Orbax checkpoints of TD3 training, with the config beside the weights.

Layout of a workdir:

    WORKDIR/config.json        TD3Config (`config.dumps`), written atomically at every save
    WORKDIR/env_config.json    EnvConfig, when `save(..., env_cfg=...)` got one
    WORKDIR/chooser.json       ChooserConfig: how the policy picks its pushes in evaluation
    WORKDIR/<step>/state       the whole `losses.TrainState` (orbax StandardSave)
    WORKDIR/<step>/meta        JSON: obs_shape, action_dim, the td3, env and chooser configs,
                               and the training rows logged up to this step (`extra`)
    WORKDIR/<step>/sha256.json the SHA-256 of every other file of the step, checked on load
    WORKDIR/<step>/buffer      the replay buffer, only with `save(..., buffer=...)`
    WORKDIR/<step>/actor       the actor's parameters alone, in a policy checkpoint
                               (`save_policy`: what is shipped and evaluated)
    WORKDIR/<step>/critic      optionally beside it, the twin critics' variables (params and
                               batch_stats): `Policy.select` scores candidate actions with them
    WORKDIR/best/              train.py's best policy by validation so far (`save_best`): a
                               policy checkpoint of one step, its validation row in `extra`

The replay buffer is optional because of its size: `replay.bytes_per_transition` times
`buffer_size` (2.8 GB for the default 100k depth transitions; tens of GB for a full-card
buffer). Save it to resume training exactly; leave it out for evaluation checkpoints.
`step` is any increasing integer (e.g. the stored pushes or the interval count).

`restore_policy(workdir)` needs nothing but the directory (and takes a run's best policy where it
kept one): the networks are rebuilt from the saved config and observation shape. A step whose files
do not match its manifest is refused with one line naming the file; `intact_steps` lists the steps
that pass, newest first, so a resume skips a corrupt newest step for the one before it.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import shutil
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp

from mjx_clutter import config as config_lib
from mjx_clutter import metrics, replay
from mjx_clutter.choosers import make_act, make_select, make_turned_select
from mjx_clutter.config import TD3Config
from mjx_clutter.losses import TrainState, create_train_state
from mjx_clutter.networks import make_networks

CONFIG_FILE = "config.json"
ENV_CONFIG_FILE = "env_config.json"
CHOOSER_FILE = "chooser.json"
MANIFEST_FILE = "sha256.json"
BEST_DIR = "best"
_TMP = ".orbax-checkpoint-tmp"


def _warn(msg: str) -> None:
    print(f"warning: {msg}", file=sys.stderr)


def _step_dir(workdir: str, step: int) -> str:
    return os.path.join(os.path.abspath(workdir), str(int(step)))


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def _files(step_dir: str) -> list[str]:
    """Every file of a step folder but its manifest, as sorted relative paths."""
    out = []
    for root, _, names in os.walk(step_dir):
        out += [os.path.relpath(os.path.join(root, n), step_dir) for n in names]
    return sorted(f for f in out if f != MANIFEST_FILE)


def write_manifest(step_dir: str) -> None:
    """Write `MANIFEST_FILE` into a finished step folder: {relative path: SHA-256}."""
    sums = {f: _sha256(os.path.join(step_dir, f)) for f in _files(step_dir)}
    metrics.write_json(os.path.join(step_dir, MANIFEST_FILE), sums)


def verify(step_dir: str) -> None:
    """Check a step folder against its manifest. ValueError naming the first file that is
    missing, extra or changed; a step without a manifest (written before manifests) passes."""
    path = os.path.join(step_dir, MANIFEST_FILE)
    if not os.path.exists(path):
        try:  # a step of this format without its manifest is a save that a kill cut short
            with open(os.path.join(step_dir, "meta", "metadata")) as f:
                fmt = json.load(f).get("format", 1)
        except (OSError, json.JSONDecodeError, AttributeError):
            fmt = 1
        if fmt >= 2:
            raise ValueError(f"{step_dir}: incomplete save (no {MANIFEST_FILE})")
        return
    try:
        with open(path) as f:
            sums = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: unreadable manifest ({e})") from None
    have = _files(step_dir)
    for f in sorted(set(sums) | set(have)):
        full = os.path.join(step_dir, f)
        if f not in have:
            raise ValueError(f"{full}: missing (listed in {MANIFEST_FILE})")
        if f not in sums:
            raise ValueError(f"{full}: not in {MANIFEST_FILE}")
        if _sha256(full) != sums[f]:
            raise ValueError(f"{full}: checksum mismatch (the file changed since it was saved)")


def clean_partial(workdir: str) -> list[str]:
    """Delete the temporary folders of saves that a kill interrupted; returns their names."""
    if not os.path.isdir(workdir):
        return []
    gone = [n for n in os.listdir(workdir) if _TMP in n]
    for n in gone:
        shutil.rmtree(os.path.join(workdir, n), ignore_errors=True)
    return gone


def discard_after(workdir: str, step: int) -> list[int]:
    """Delete the steps newer than `step` (skipped as corrupt or incomplete: a run resumed
    from `step` writes them again); returns them."""
    with _manager(workdir, create=False) as mngr:
        newer = sorted(s for s in mngr.all_steps() if s > step)
    for s in newer:
        shutil.rmtree(_step_dir(workdir, s), ignore_errors=True)
    return newer


def _prune(workdir: str, keep: int | None) -> None:
    """Keep the newest `keep` steps (orbax's own limit forgets steps a resumed run found)."""
    if keep is None:
        return
    with _manager(workdir, create=False) as mngr:
        steps = sorted(mngr.all_steps())
    for s in steps[:-keep] if keep > 0 else steps:
        shutil.rmtree(_step_dir(workdir, s), ignore_errors=True)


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
    chooser: config_lib.ChooserConfig | None = None,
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
    return _save(workdir, step, items, cfg, env_cfg, obs_shape, action_dim, max_to_keep, chooser)


def write_configs(workdir: str, cfg: TD3Config, env_cfg: Any = None, chooser: Any = None) -> None:
    """The configs beside a run's checkpoints (`CONFIG_FILE`, `ENV_CONFIG_FILE`, `CHOOSER_FILE`,
    the last two where given), each written atomically."""
    for name, c in ((CONFIG_FILE, cfg), (ENV_CONFIG_FILE, env_cfg), (CHOOSER_FILE, chooser)):
        if c is not None:
            metrics.write_text(os.path.join(workdir, name), config_lib.dumps(c))


def _save(
    workdir, step, items, cfg, env_cfg, obs_shape, action_dim, max_to_keep, chooser, extra=None
) -> str:
    """Write `items` plus the metadata as `step`, its manifest, then the configs beside it
    (each atomically), and drop steps beyond `max_to_keep`."""
    os.makedirs(workdir, exist_ok=True)
    meta = {
        "format": 2,  # steps of this format carry a manifest (`verify`)
        "obs_shape": [int(s) for s in obs_shape],
        "action_dim": int(action_dim),
        "td3": config_lib.to_dict(cfg),
        "env": None if env_cfg is None else config_lib.to_dict(env_cfg),
        "chooser": None if chooser is None else config_lib.to_dict(chooser),
        "extra": metrics.finite(extra or {}),
    }
    items = {**items, "meta": ocp.args.JsonSave(meta)}
    with _manager(workdir, create=True) as mngr:
        mngr.save(int(step), args=ocp.args.Composite(**items), force=True)
        mngr.wait_until_finished()
    write_manifest(_step_dir(workdir, step))
    write_configs(workdir, cfg, env_cfg, chooser)
    _prune(workdir, max_to_keep)
    return _step_dir(workdir, step)


def _restore(workdir: str, step: int, items: dict, what: str, verified: bool = False) -> dict:
    """Restore `items` of `step` after checking its manifest (unless the caller `verified` it);
    every orbax failure becomes one ValueError."""
    if not verified:
        verify(_step_dir(workdir, step))
    try:
        with _manager(workdir, create=False) as mngr:
            return mngr.restore(step, args=ocp.args.Composite(**items))
    except Exception as e:  # orbax raises assorted types for truncated or mismatched files
        raise ValueError(
            f"checkpoint {workdir} step {step}: cannot restore {what} ({type(e).__name__}); "
            "the files are corrupt or were written with another configuration"
        ) from None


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


def intact_steps(workdir: str, warn: Callable[[str], None] | None = _warn) -> list[int]:
    """The steps of `workdir` whose files match their manifest and whose metadata reads,
    newest first; each step skipped is named in one line to `warn`."""
    if not os.path.isdir(workdir):
        return []
    with _manager(workdir, create=False) as mngr:
        steps = sorted(mngr.all_steps(), reverse=True)
    good = []
    for s in steps:
        try:
            verify(_step_dir(workdir, s))
            step_meta(workdir, s)
        except ValueError as e:
            if warn:
                warn(f"skipping checkpoint step {s}: {e}")
            continue
        good.append(s)
    return good


def step_meta(workdir: str, step: int) -> dict:
    """A step's own metadata: cfg (TD3Config), env_cfg (EnvConfig or None), chooser
    (ChooserConfig or None), obs_shape, action_dim, env (its dict), extra (e.g. train.py's rows).
    ValueError naming the file when it is missing or corrupt."""
    path = os.path.join(_step_dir(workdir, step), "meta", "metadata")
    try:
        with _manager(workdir, create=False) as mngr:
            meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        cfg = config_lib.from_dict(TD3Config, meta["td3"])
        env = meta.get("env")
        env_cfg = None if env is None else config_lib.from_dict(config_lib.EnvConfig, env)
        chooser = meta.get("chooser")
        chooser = (
            None if chooser is None else config_lib.from_dict(config_lib.ChooserConfig, chooser)
        )
        obs_shape = tuple(int(s) for s in meta["obs_shape"])
        action_dim = int(meta["action_dim"])
    except (FileNotFoundError, ValueError, KeyError, TypeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: metadata (config) missing or corrupt: {e}") from None
    return {
        "cfg": cfg,
        "obs_shape": obs_shape,
        "action_dim": action_dim,
        "env": env,
        "env_cfg": env_cfg,
        "chooser": chooser,
        "extra": meta.get("extra") or {},
    }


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
    meta = step_meta(workdir, step)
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
    group's symmetries, turned back) and n uniform random ones (`choosers.best_candidate`), then the
    same evaluation noise; and `turned(obs, rng, group, noise_std)` the policy that picks the
    orientation: the actor's push on the image turned by each symmetry of `group`, the best by
    the critics (`choosers.make_turned_select`). Otherwise both are None.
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
    chooser: config_lib.ChooserConfig = config_lib.ChooserConfig()
    """How the policy picks pushes as trained (`restore_chooser`)."""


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
    chooser: config_lib.ChooserConfig | None = None,
    extra: dict | None = None,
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
    return _save(workdir, step, items, cfg, env_cfg, obs_shape, action_dim, 1, chooser, extra)


def save_best(
    workdir: str,
    step: int,
    train_state: TrainState,
    cfg: TD3Config,
    env_cfg: Any,
    *,
    obs_shape: tuple[int, ...],
    chooser: config_lib.ChooserConfig,
    row: dict,
) -> str:
    """Make `train_state`'s actor and online critics the run's best policy (`BEST_DIR`, one
    step: the one before is dropped once this one is whole), with its validation `row` in the
    metadata. What a kill left of an earlier save goes first, so it cannot outlive this one."""
    path = os.path.join(workdir, BEST_DIR)
    clean_partial(path)
    good = set(intact_steps(path, warn=None))
    with _manager(path, create=True) as mngr:
        for s in mngr.all_steps():
            if s not in good:
                shutil.rmtree(_step_dir(path, s), ignore_errors=True)
    critic = {"params": train_state.critic_params, "batch_stats": train_state.critic_batch_stats}
    return save_policy(
        path,
        step,
        train_state.actor_params,
        cfg,
        obs_shape=obs_shape,
        env_cfg=env_cfg,
        critic_vars=critic,
        chooser=chooser,
        extra={"validation": row},
    )


def best_row(workdir: str) -> dict | None:
    """The validation row of a run's best policy (`save_best`), or None without one."""
    path = os.path.join(workdir, BEST_DIR)
    good = intact_steps(path, warn=None)
    return step_meta(path, good[0])["extra"].get("validation") if good else None


def export_policy(workdir: str, out: str, step: int | None = None) -> str:
    """Write the actor of a checkpoint in `workdir` (the newest step unless `step`) as a
    policy-only checkpoint in `out` (`save_policy`), with the same configs. Returns its step
    directory. Without `step`, a run's best policy by validation where it kept one (`best_dir`).
    Raises FileNotFoundError / ValueError as `restore` does."""
    workdir, step = _policy_step(workdir, step)
    meta = step_meta(workdir, step)
    actor, critic = _policy_vars(workdir, step, meta)
    return save_policy(
        out,
        step,
        actor,
        meta["cfg"],
        obs_shape=meta["obs_shape"],
        action_dim=meta["action_dim"],
        env_cfg=meta["env_cfg"],
        critic_vars=critic,
        chooser=restore_chooser(workdir, step),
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
    return config_lib.from_dict(config_lib.EnvConfig, _read_json(path))


def _read_json(path: str) -> dict:
    """A JSON object from `path`; ValueError naming the file when it is not one."""
    try:
        with open(path) as f:
            data = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a JSON file ({e})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object")
    return data


def restore_chooser(workdir: str, step: int | None = None) -> config_lib.ChooserConfig:
    """The push chooser a policy was trained for: `CHOOSER_FILE`, else the step's metadata,
    else (policies saved before choosers were) the critic-scored chooser with the training's
    `candidates` where the checkpoint holds critics and trained with them, else the actor."""
    path = os.path.join(workdir, CHOOSER_FILE)
    if os.path.exists(path):
        try:
            return config_lib.from_dict(config_lib.ChooserConfig, _read_json(path))
        except (TypeError, ValueError) as e:
            raise ValueError(f"{path}: {e}") from None
    step = _existing_step(workdir, step)
    meta = step_meta(workdir, step)
    if meta["chooser"] is not None:
        return meta["chooser"]
    has_critics = _has_item(workdir, step, "critic") or not _has_item(workdir, step, "actor")
    if meta["cfg"].candidates and has_critics:
        return config_lib.ChooserConfig(select=meta["cfg"].candidates)
    return config_lib.ChooserConfig()


@functools.cache
def _program(cfg: TD3Config, action_dim: int, kind: str, group: str = "none") -> Callable:
    """The jitted act / select / turned function of a policy of `cfg`, shared by every policy
    of that config (params are arguments), so a run's validations trace it once."""
    if kind == "act":
        raw = make_act(cfg, action_dim)
        return jax.jit(lambda p, obs, rng, std: raw(p, obs, rng, std, noise_a3=False))
    if kind == "select":
        return jax.jit(make_select(cfg, action_dim, group=group), static_argnums=4)
    return jax.jit(make_turned_select(cfg, group, action_dim))


def make_policy(
    params: Any,
    cfg: TD3Config,
    *,
    obs_shape: tuple[int, ...],
    action_dim: int = 4,
    step: int = 0,
    critic_vars: Any = None,
    chooser: config_lib.ChooserConfig | None = None,
) -> Policy:
    """A `Policy` of actor `params` (and the online critics' `critic_vars`, for `select` and
    `turned`) in memory: what `restore_policy` returns for a saved one."""

    def act(obs: jnp.ndarray, rng: jax.Array, noise_std: float | None = None) -> jnp.ndarray:
        std = cfg.eval_noise if noise_std is None else noise_std
        return _program(cfg, action_dim, "act")(params, obs, rng, jnp.float32(std))

    select = turned = None
    if critic_vars is not None:

        def select(
            obs: jnp.ndarray,
            rng: jax.Array,
            n: int,
            noise_std: float | None = None,
            group: str = "none",
        ) -> jnp.ndarray:
            std = cfg.eval_noise if noise_std is None else noise_std
            f = _program(cfg, action_dim, "select", group)
            return f(params, critic_vars, obs, rng, int(n), jnp.float32(std))

        def turned(
            obs: jnp.ndarray, rng: jax.Array, group: str, noise_std: float | None = None
        ) -> jnp.ndarray:
            std = cfg.eval_noise if noise_std is None else noise_std
            f = _program(cfg, action_dim, "turned", group)
            return f(params, critic_vars, obs, rng, jnp.float32(std))

    return Policy(
        params=params,
        act=act,
        cfg=cfg,
        obs_shape=tuple(obs_shape),
        action_dim=action_dim,
        step=step,
        select=select,
        critic_vars=critic_vars,
        turned=turned,
        chooser=chooser or config_lib.ChooserConfig(),
    )


def best_dir(workdir: str) -> str | None:
    """The folder of a run's best policy by validation (`BEST_DIR` in `workdir`, saved by
    train.py), or None when the run kept none whole."""
    path = os.path.join(workdir, BEST_DIR)
    return path if intact_steps(path, warn=None) else None


def _policy_step(workdir: str, step: int | None) -> tuple[str, int]:
    """(folder, step) of a run's policy: its best's newest whole step without `step`, where it
    kept a best; else `step` (or the newest) of `workdir` itself."""
    if step is None:
        best = os.path.join(workdir, BEST_DIR)
        good = intact_steps(best, warn=None)
        if good:
            return best, good[0]
    return workdir, _existing_step(workdir, step)


def restore_policy(workdir: str, step: int | None = None, push_zone: float | None = None) -> Policy:
    """Rebuild the actor (and the critics, where saved) from a checkpoint's config alone and
    return its params, `act` and `select`: a run's best policy by validation where it kept one
    (`best_dir`) and no `step` is asked for, else its newest (or `step`) checkpoint.

    `push_zone` (a fraction of the table side, in (0, 1]): patch critics locate a push's start
    on the map in a push zone of this side rather than the one they trained with
    (`TD3Config.critic_patch_zone`); their parameters do not depend on it, since a patch
    critic sees a push only through the map around it. None: the trained zone.
    Works on full training checkpoints and on policy-only ones (`save_policy`).
    Raises FileNotFoundError / ValueError as `restore` does.
    """
    workdir, step = _policy_step(workdir, step)
    meta = step_meta(workdir, step)
    cfg, a_dim = meta["cfg"], meta["action_dim"]
    if push_zone is not None and cfg.critic_patch > 0:
        cfg = dataclasses.replace(cfg, critic_patch_zone=float(push_zone))
    params, critic_vars = _policy_vars(workdir, step, meta)
    return make_policy(
        params,
        cfg,
        obs_shape=meta["obs_shape"],
        action_dim=a_dim,
        step=step,
        critic_vars=critic_vars,
        chooser=restore_chooser(workdir, step),
    )


def push_policy(pol: Policy, chooser: config_lib.ChooserConfig | None = None) -> Callable:
    """The push policy `policy(obs f32[B, H, W, C], rng) -> f32[B, A]` that `chooser` (the
    policy's own, `pol.chooser`, when None) describes: the critic-scored `pol.select` with its
    `select` random candidates (and the `symmetries` group's turned pushes); `pol.turned` for
    `symmetries` alone; else the actor.

    Raises ValueError (one line naming the flag) when the chooser asks for critics that `pol`
    does not hold, before anything is traced."""
    c = pol.chooser if chooser is None else chooser
    if c.critic_scored and pol.critic_vars is None:
        flag = "--select" if c.select else "--symmetries"
        raise ValueError(f"{flag}: the checkpoint holds no critics")
    if c.select:
        return lambda obs, r: pol.select(obs, r, c.select, group=c.symmetries)
    if c.symmetries != "none":
        return lambda obs, r: pol.turned(obs, r, c.symmetries)
    return lambda obs, r: pol.act(obs, r)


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
    chooser: config_lib.ChooserConfig | None = None,
    extra: dict | None = None,
) -> str:
    """Save a `td3.Carry` (train state, replay buffer and the worlds' states) as step `interval`,
    with `extra` (JSON-able: train.py's logged rows up to this step) in its metadata.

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
    return _save(
        workdir, interval, items, cfg, env_cfg, obs_shape, action_dim, max_to_keep, chooser, extra
    )


def restore_carry(
    workdir: str, like: Any, step: int | None = None, verified: bool = False
) -> tuple[Any, int]:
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
    # A resume checked its steps already (`intact_steps`): a GPU run's step holds gigabytes.
    out = _restore(workdir, step, items, "the training state", verified)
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
