"""Train the TD3 push policy in parallel MJX clutter worlds.

    python train.py                                   # CPU default: 4 worlds, 400 pushes
    python train.py --num-envs 2048 --pushes 200000 --workdir runs/gpu   # on a GPU
    python train.py --workdir runs/cpu --resume --pushes 800              # continue a run
    python train.py --num-envs 8192 --pushes 2000000 --devices 8 --workdir runs/gpu8  # 8 GPUs

Writes into --workdir: orbax checkpoints (train state, replay buffer and world states, so a
resumed run continues exactly), config.json and env_config.json beside them, metrics.csv and
TensorBoard scalars (tb/). Bad input prints one line on stderr, exits with code 2, and
overwrites nothing. Compiled programs are kept in JAX's persistent compilation cache
(--compile-cache), so a resumed or repeated run skips their compile.

Several devices (--devices N, default all visible): the worlds, the replay buffer and every
minibatch are split over N devices and gradients are averaged over them: the training is that
of one device up to float rounding (td3.make_train's "Several devices"; the physics of fewer
worlds a device rounds differently, so the trajectories are equivalent, not equal).
--num-envs, --buffer-size and --batch-size must divide by N. Several hosts: start one process per
host with JAX_COORDINATOR_ADDRESS (host:port of process 0), JAX_NUM_PROCESSES and JAX_PROCESS_ID
set (or under srun / mpirun); jax.distributed is then initialised and --devices counts every
host's devices. Process 0 writes the logs; every process takes part in the checkpoints.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import pathlib
import sys
import time
from collections import deque

# Pure Python (no jax yet), so imported here.
from mjx_clutter import COMPILE_CACHE_HELP, use_compile_cache  # noqa: E402
from mjx_clutter.config import (  # noqa: E402
    EnvConfig,
    TD3Config,
    dumps,
    expand_preset,
    field_docs,
    from_dict,
)

INT_FIELDS = ("interval", "pushes", "decisions")
CSV_FIELDS = [
    "interval",
    "pushes",
    "decisions",
    "episodes",
    "cleared",
    "completion",
    "grasp_rate",
    "reward_per_push",
    "critic_loss",
    "actor_loss",
    "q_mean",
    "pushes_per_s",
    "decisions_per_s",
    "invalid_resets",
    "seconds",
]


@dataclasses.dataclass
class Args:
    """Command-line arguments of train.py."""

    num_envs: int = 4
    """Parallel worlds (thousands on a GPU)."""
    pushes: int = 400
    """Training length: stored push transitions, summed over worlds."""
    seed: int = 0
    """Seed of networks, noise and arrangements."""
    gamma: float = 0.5
    """Discount (the paper: 0.5 best)."""
    input: str = "depth"
    """Policy input: depth, rgb or rgbd."""
    scenario: str = "random"
    """Training arrangements: random, test1, test2 or an arrangement JSON file."""
    drop_region_min: float = 0.24
    """Smallest side (m) of the random drop squares: each drop spreads its blocks over a square
    of side uniform in [this, 0.24 m]; smaller trains on tighter clutter too."""
    pack_fraction: float = 0.0
    """Fraction of training resets that place random tight packs of touching blocks instead of a
    random drop (the kind of clutter of Test 1 and Test 2); 0 is the paper's protocol."""
    lost_push_reward: float = EnvConfig.lost_push_reward
    """Reward of a push that knocks a block off the table: 0 by default, the reward of a push
    that moves nothing; below 0 it is worse, as a lost block fails the episode."""
    strand_push_reward: float = EnvConfig.strand_push_reward
    """Reward of a push that freed no grasp and left more blocks beyond the push zone (where no
    push start lies behind them) than it found there, in place of the 0.5 of a push that
    changed the image: 0.5 by default (the paper's rule); lower teaches that it strands them."""
    decision_steps: int = EnvConfig.decision_steps
    """Physics steps of one decision, a push or a grasp (5 ms each); the primitives keep their
    waypoints at the same fractions of it. Fewer is faster; a fresh drop still needs
    about 160 steps to settle (see --settle-decisions)."""
    settle_decisions: int = EnvConfig.settle_decisions
    """Decisions' worth of physics a fresh drop settles for before its first image (the reset
    step and settle steps after it, no decision of the episode): 2 with --decision-steps 80
    settles as long as 1 with 160 (blocks end within 6 um of it)."""
    push_edge_guard: bool = False
    """Cut a push's stroke where the objects it can move (on its path or touching one, each
    moving at most the finger's travel after first contact) could leave the table. Off: the
    paper's full 10 cm stroke."""
    push_edge_margin: float = EnvConfig.push_edge_margin
    """With --push-edge-guard, how far (m) inside the table's edge the guard stops a moved
    block's far side: room for what slides on after the finger stops. 0: at the edge."""
    push_zone: float = EnvConfig.push_zone
    """Side of the square that push starts cover, as a fraction of the table's side, in (0, 1]:
    0.6 by default (the paper's, which keeps pushes from knocking blocks off the table); with
    --push-edge-guard keeping them on it, a wider zone reaches blocks near the edges."""
    workdir: str = "runs/default"
    """Directory for checkpoints, configs and logs."""
    checkpoint_every: int = 200
    """Save a checkpoint every this many stored pushes (and at the end)."""
    resume: bool = False
    """Continue the run in --workdir from its latest checkpoint (its saved configs are used)."""
    devices: int = 0
    """Devices for data-parallel training; 0 = every visible device, 1 = one device."""
    compile_cache: str = "auto"
    """JAX's persistent compilation cache: a directory, 'auto' or 'off' (COMPILE_CACHE_HELP)."""


# TD3 hyperparameters come straight from TD3Config (its defaults and field docs), as flags.
TD3_FLAGS = (
    "actor_lr",
    "critic_lr",
    "batch_size",
    "tau",
    "expl_noise",
    "target_noise",
    "target_noise_clip",
    "policy_delay",
    "buffer_size",
    "warmup_pushes",
    "updates_per_step",
    "steps_per_interval",
    "trunk_channels",
    "hidden",
    "action_octaves",
    "candidates",
    "candidate_pull",
    "augment",
    "augment_shift",
    "direction_head",
    "critic_patch",
    "critic_zone_channel",
)
CPU_DEFAULTS = {"buffer_size": 20_000}  # 20k depth transitions: about 0.56 GB


def parse(argv=None) -> tuple[Args, dict]:
    """(run arguments, TD3 hyperparameters given as flags) from the command line."""
    p = argparse.ArgumentParser(
        description=__doc__.split("\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n", 2)[2],
    )
    argv = expand_preset(p, argv)
    td3 = TD3Config(**CPU_DEFAULTS)
    # The cache's help is shared with eval.py and bench/reproduce.py.
    arg_docs = {**field_docs(Args), "compile_cache": COMPILE_CACHE_HELP}
    fields = [(f, getattr(Args(), f.name), arg_docs) for f in dataclasses.fields(Args)]
    fields += [
        (f, getattr(td3, f.name), field_docs(TD3Config))
        for f in dataclasses.fields(TD3Config)
        if f.name in TD3_FLAGS
    ]
    for f, default, docs in fields:
        flag = "--" + f.name.replace("_", "-")
        if f.type == "bool":
            p.add_argument(flag, action="store_true", help=docs[f.name])
            continue
        kind = {"int": int, "float": float, "str": str, "tuple[int, ...]": _int_tuple}[f.type]
        if f.type == "tuple[int, ...]":
            default = ",".join(str(v) for v in default)
        p.add_argument(flag, type=kind, default=default, help=f"{docs[f.name]} (default {default})")
    ns = vars(p.parse_args(argv))
    hyper = {k: ns.pop(k) for k in TD3_FLAGS}
    return Args(**ns), hyper


def _int_tuple(text: str) -> tuple[int, ...]:
    """ "32,64,64" -> (32, 64, 64), for tuple flags."""
    try:
        return tuple(int(v) for v in text.split(","))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from e


def fail(msg: str) -> int:
    print(f"error: {msg}", file=sys.stderr)
    return 2


def configs(args: Args, hyper: dict):
    """EnvConfig and TD3Config for fresh arguments (ValueError on bad values)."""
    env_cfg = EnvConfig(
        scenario=args.scenario,
        input=args.input,
        drop_region_min=args.drop_region_min,
        pack_fraction=args.pack_fraction,
        lost_push_reward=args.lost_push_reward,
        strand_push_reward=args.strand_push_reward,
        decision_steps=args.decision_steps,
        settle_decisions=args.settle_decisions,
        push_edge_guard=args.push_edge_guard,
        push_edge_margin=args.push_edge_margin,
        push_zone=args.push_zone,
    )
    td3_cfg = TD3Config(
        num_envs=args.num_envs, total_pushes=args.pushes, seed=args.seed, gamma=args.gamma,
        critic_patch_zone=env_cfg.push_zone, **hyper,
    )  # fmt: skip
    return env_cfg, td3_cfg


def main(argv=None) -> int:
    args, hyper = parse(argv)
    if args.num_envs < 1:
        return fail("--num-envs must be >= 1")
    if args.pushes < 1:
        return fail("--pushes must be >= 1")
    if args.checkpoint_every < 1:
        return fail("--checkpoint-every must be >= 1")
    if args.input not in ("depth", "rgb", "rgbd"):
        return fail(f"--input must be depth, rgb or rgbd, got {args.input!r}")
    if args.devices < 0:
        return fail("--devices must be >= 0 (0: every visible device)")
    workdir = pathlib.Path(args.workdir)

    from mjx_clutter import sharding

    # Before anything asks JAX for devices: join a multi-host job when the environment names one.
    sharding.maybe_initialize_distributed()

    from mjx_clutter import checkpoint as ckpt

    # Configs: fresh from flags, or the run's own when resuming. Nothing is written until every
    # check has passed.
    try:
        if args.resume:
            step0 = ckpt.latest_step(str(workdir))
            if step0 is None:
                return fail(f"--resume: no checkpoint in {workdir}")
            td3_cfg = from_dict(TD3Config, json.loads((workdir / ckpt.CONFIG_FILE).read_text()))
            env_cfg = from_dict(EnvConfig, json.loads((workdir / ckpt.ENV_CONFIG_FILE).read_text()))
            td3_cfg = dataclasses.replace(
                td3_cfg, total_pushes=max(args.pushes, td3_cfg.total_pushes)
            )
        else:
            if ckpt.latest_step(str(workdir)) is not None:
                return fail(f"{workdir} already holds a run: pass --resume or another --workdir")
            env_cfg, td3_cfg = configs(args, hyper)
    except (OSError, ValueError, TypeError, KeyError, json.JSONDecodeError) as e:
        return fail(f"{workdir}: {e}")

    import jax

    use_compile_cache(args.compile_cache)
    n_dev = args.devices or jax.device_count()
    for flag in ("num_envs", "buffer_size", "batch_size"):
        if getattr(td3_cfg, flag) % n_dev:
            return fail(
                f"--{flag.replace('_', '-')} {getattr(td3_cfg, flag)} does not divide by "
                f"--devices {n_dev}"
            )
    if n_dev > jax.device_count():
        return fail(f"--devices {n_dev}: only {jax.device_count()} devices visible")
    mesh = None if n_dev == 1 else sharding.make_mesh(n_dev)
    main_process = jax.process_index() == 0  # writes the logs (every process checkpoints)

    import numpy as np
    from tqdm import tqdm

    from mjx_clutter import td3
    from mjx_clutter.env import BatchedEnv, ClutterEnv

    try:
        env = ClutterEnv(env_cfg)
    except ValueError as e:
        return fail(str(e))
    benv = BatchedEnv(env, td3_cfg.num_envs)
    init, train_interval = td3.make_train(benv, td3_cfg, mesh=mesh)
    carry = init(jax.random.PRNGKey(td3_cfg.seed))
    interval = 0
    if args.resume:
        try:
            carry, interval = ckpt.restore_carry(str(workdir), carry)
        except (FileNotFoundError, ValueError) as e:
            return fail(f"--resume: {e}")

    rows = _csv_rows(workdir / "metrics.csv", interval)
    tb = None
    if main_process:
        workdir.mkdir(parents=True, exist_ok=True)
        (workdir / ckpt.CONFIG_FILE).write_text(dumps(td3_cfg))
        (workdir / ckpt.ENV_CONFIG_FILE).write_text(dumps(env_cfg))
        from tensorboardX import SummaryWriter

        tb = SummaryWriter(str(workdir / "tb"), purge_step=interval + 1 if args.resume else None)

    total = td3_cfg.total_pushes
    pushes = int(carry.train_state.pushes)
    bar = tqdm(
        total=total,
        initial=min(pushes, total),
        unit="push",
        dynamic_ncols=True,
        desc="train",
        disable=not main_process,
    )
    recent = deque(maxlen=50)  # (cleared) of the last 50 episodes, for the running completion
    for r in rows:  # a resumed run picks the window up where it was
        recent.extend([1.0] * round(r["cleared"]) + [0.0] * round(r["episodes"] - r["cleared"]))
    last_ckpt = pushes
    t_start = time.perf_counter()
    decisions_per_interval = td3_cfg.num_envs * td3_cfg.steps_per_interval
    while pushes < total:
        t0 = time.perf_counter()
        carry, m = train_interval(carry)
        m = jax.device_get(m)
        dt = time.perf_counter() - t0
        interval += 1
        pushes = int(m["total_pushes"])
        n_ep = float(m.get("episodes", 0.0))
        cleared = float(m.get("episode/cleared", 0.0))
        recent.extend([1.0] * int(round(cleared)) + [0.0] * int(round(n_ep - cleared)))
        att = float(m.get("episode/grasp_attempts", 0.0))
        row = {
            "interval": interval,
            "pushes": pushes,
            "decisions": interval * decisions_per_interval,
            "episodes": n_ep,
            "cleared": cleared,
            "completion": float(np.mean(recent)) if recent else float("nan"),
            "grasp_rate": float(m.get("episode/grasp_successes", 0.0)) / att
            if att
            else float("nan"),
            "reward_per_push": float(m["push_reward_mean"]),
            "critic_loss": float(m["critic_loss"]),
            "actor_loss": float(m["actor_loss"]),
            "q_mean": float(m["q_mean"]),
            "pushes_per_s": float(m["pushes"]) / dt,
            "decisions_per_s": decisions_per_interval / dt,
            "invalid_resets": float(m.get("episode/invalid_resets", 0.0)),
            "seconds": time.perf_counter() - t_start,
        }
        rows.append(row)
        for k, v in row.items():
            if tb is not None and k != "interval" and np.isfinite(v):
                tb.add_scalar(k, v, interval)
        bar.update(min(pushes, total) - bar.n)
        bar.set_postfix(
            push_s=f"{row['pushes_per_s']:.1f}",
            ep=int(sum(r["episodes"] for r in rows)),
            completion=f"{row['completion']:.2f}",
        )
        if pushes - last_ckpt >= args.checkpoint_every or pushes >= total:
            ckpt.save_carry(
                str(workdir), interval, carry, td3_cfg, env_cfg, obs_shape=env.observation_size
            )
            if main_process:
                _write_csv(workdir / "metrics.csv", rows)
            last_ckpt = pushes
    bar.close()
    if main_process:
        tb.close()
        _write_csv(workdir / "metrics.csv", rows)
        print(f"trained {pushes} pushes in {interval} intervals; checkpoint in {workdir}")
    return 0


def _csv_rows(path: pathlib.Path, upto: int) -> list[dict]:
    """Rows of an existing metrics.csv up to interval `upto` (a resumed run drops the rest)."""
    if upto == 0 or not path.exists():
        return []
    with path.open() as f:
        return [
            {k: int(float(v)) if k in INT_FIELDS else float(v) for k, v in r.items()}
            for r in csv.DictReader(f)
            if int(float(r["interval"])) <= upto
        ]


def _write_csv(path: pathlib.Path, rows: list[dict]) -> None:
    tmp = path.with_suffix(".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)


if __name__ == "__main__":
    sys.exit(main())
