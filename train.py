"""Train the TD3 push policy in parallel MJX clutter worlds.

    python train.py --workdir runs/cpu                        # the recommended recipe, CPU-small
    python train.py --preset paper --workdir runs/paper       # the paper's method
    python train.py --num-envs 1024 --total-pushes 22000 --workdir runs/gpu     # on a GPU
    python train.py --workdir runs/cpu --resume --total-pushes 800   # continue a run, longer

Every config field is a flag (`--help` lists them by dataclass): its dotted path in the config
tree (`--td3.hidden 64`, `--env.scene.timestep 0.005`) or its bare name where that is unique
(`--hidden 64`). A preset (default: recommended) sets its fields first; flags override it.

Writes into --workdir: orbax checkpoints (train state, replay buffer and world states, so a
resumed run continues exactly; each step with a SHA-256 manifest and the metrics rows up to it),
config.json, env_config.json and chooser.json beside them (written atomically), metrics.csv and
TensorBoard scalars (tb/, flushed at every checkpoint). A kill at any point loses at most the
intervals since the last checkpoint, which a resumed run computes again: rows, scalars and the
running completion come back from the checkpoint itself. Bad input prints one line on stderr,
exits with code 2 and writes nothing.

Several devices (--devices N, default all visible): the worlds, the replay buffer and every
minibatch are split over N devices and gradients are averaged over them (td3.make_train's
"Several devices"). --num-envs, --buffer-size and --batch-size must divide by N. Several hosts:
one process per host with JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES and JAX_PROCESS_ID set.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import os
import pathlib
import shutil
import sys
import time

# Pure Python (no jax yet), so imported here.
from mjx_clutter import COMPILE_CACHE_HELP, cli, metrics, use_compile_cache
from mjx_clutter.config import PRESETS, Config
from mjx_clutter.metrics import VALIDATION_SETS

CSV_FIELDS = [
    "interval",
    "pushes",
    "decisions",
    "episodes",
    "cleared",
    "completion",
    "completion_running",
    "grasp_rate",
    "reward_per_push",
    "critic_loss",
    "actor_loss",
    "q_mean",
    "pushes_per_s",
    "decisions_per_s",
    "invalid_resets",
    "seconds",
    "wall_s",
    *(f"val_{k}" for k in VALIDATION_SETS),
    "val_score",
]
INT_FIELDS = ("interval", "pushes", "decisions")
RUN_FILES = ("config.json", "env_config.json", "chooser.json", "metrics.csv", "tb")
RESUMABLE = ("td3.total_pushes", "env.physics")  # a resumed run's length, and its engine
RUNNING_EPISODES = 50
CHECKPOINT_SECONDS = 60.0  # --checkpoint-every 0


@dataclasses.dataclass(frozen=True)
class Args:
    """Run arguments of train.py (the config tree's flags follow them in --help)."""

    workdir: str = "runs/default"
    """Folder for checkpoints, configs and logs; one that holds another run is refused (see
    --resume and --overwrite)."""
    resume: bool = False
    """Continue the run in --workdir from its newest intact checkpoint, with its saved config;
    only --total-pushes (a longer or shorter run) and --physics may be given beside it."""
    overwrite: bool = False
    """Delete what --workdir holds (another run's checkpoints, configs and logs) and start anew."""
    checkpoint_every: int = 0
    """Save a checkpoint every this many stored pushes (and at the end); 0: every 60 s of
    training. A GPU run's checkpoint holds its replay buffer (5.6 GB at 200,000 depth pushes),
    so saving after every interval bounded its wall clock."""
    devices: int = 0
    """Devices for data-parallel training; 0: every visible device."""
    compile_cache: str = "auto"
    """JAX's persistent compilation cache: a folder, 'auto' or 'off'."""


def command_line() -> cli.CommandLine:
    """train.py's parser: Args, then the whole config tree."""
    return cli.CommandLine(
        Args,
        Config,
        doc=f"{__doc__}\n--compile-cache: {COMPILE_CACHE_HELP}",
        presets=PRESETS,
        preset_default="recommended",
    )


def build_config(cl: cli.CommandLine, over: dict, preset: str) -> Config:
    """The run's config: preset, then flags; the patch critics' push zone follows the env's."""
    cfg = cl.build(Config(), over, preset)
    return dataclasses.replace(
        cfg, td3=dataclasses.replace(cfg.td3, critic_patch_zone=cfg.env.push_zone)
    )


def _flag(cl: cli.CommandLine, path: str) -> str:
    return cl.flag_of.get(path, "--" + path.replace("_", "-"))


def check_run_folder(workdir: pathlib.Path, args: Args) -> str | None:
    """Why `workdir` cannot take this run (None when it can)."""
    if workdir.exists() and not workdir.is_dir():
        return f"--workdir {workdir}: exists and is not a folder"
    if args.resume and args.overwrite:
        return "--resume and --overwrite exclude each other"
    if args.resume or args.overwrite or not workdir.is_dir():
        return None
    held = sorted(n for n in os.listdir(workdir) if n in RUN_FILES or n.isdigit())
    if held:
        return (
            f"--workdir {workdir} holds another run ({', '.join(held)}): pass --resume to "
            "continue it, --overwrite to replace it, or another --workdir"
        )
    return None


def _free_bytes(device) -> tuple[int | None, str]:
    """(free bytes, where) of `device`: its allocator's limit less what is in use, or the
    host's available memory for a CPU."""
    stats = device.memory_stats() if device.platform != "cpu" else None
    if stats and "bytes_limit" in stats:
        return stats["bytes_limit"] - stats.get("bytes_in_use", 0), f"{device.device_kind} memory"
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024, "the host's available memory"
    except OSError:
        pass
    return None, "memory"


def main(argv=None) -> int:
    t_main = time.perf_counter()  # the launch: "time to target" counts from here
    cl = command_line()
    args, over, preset = cl.parse(argv)
    given = sys.argv[1:] if argv is None else argv
    if args.checkpoint_every < 0:
        return cli.fail("--checkpoint-every must be >= 0 (0: every 60 s)")
    if args.devices < 0:
        return cli.fail("--devices must be >= 0 (0: every visible device)")
    workdir = pathlib.Path(args.workdir)
    why = check_run_folder(workdir, args)
    if why:
        return cli.fail(why)

    from mjx_clutter import sharding

    # Before anything asks JAX for devices: join a multi-host job when the environment names one.
    sharding.maybe_initialize_distributed()

    from mjx_clutter import checkpoint as ckpt

    # The config: the run's own when resuming (its newest intact step's), else preset + flags.
    # Nothing is written until every check has passed.
    steps: list[int] = []
    try:
        if args.resume:
            # The flags first: checking the steps reads every byte of them.
            if any(a == "--preset" or a.startswith("--preset=") for a in given):
                return cli.fail("--resume continues the saved run: --preset cannot be given")
            refused = [p for p in over if p not in RESUMABLE]
            if refused:
                return cli.fail(
                    f"--resume continues the saved run: {_flag(cl, refused[0])} cannot change "
                    "(only --total-pushes and --physics can); start a new --workdir to change it"
                )
            steps = ckpt.intact_steps(str(workdir))
            if not steps:
                return cli.fail(f"--resume: no intact checkpoint in {workdir}")
            meta = ckpt.step_meta(str(workdir), steps[0])
            cfg = Config(
                env=meta["env_cfg"] or Config().env,
                td3=meta["cfg"],
                chooser=meta["chooser"] or ckpt.restore_chooser(str(workdir), steps[0]),
            )
            cfg = cl.build(cfg, over)
        else:
            cfg = build_config(cl, over, preset)
    except ValueError as e:
        return cli.fail(str(e))
    td3_cfg, env_cfg = cfg.td3, cfg.env
    if td3_cfg.buffer_size < td3_cfg.num_envs:
        return cli.fail(
            f"{_flag(cl, 'td3.buffer_size')} {td3_cfg.buffer_size} must be >= "
            f"{_flag(cl, 'td3.num_envs')} {td3_cfg.num_envs} (one push of every world fits)"
        )

    import jax

    use_compile_cache(args.compile_cache)
    n_dev = args.devices or jax.device_count()
    for path in ("td3.num_envs", "td3.buffer_size", "td3.batch_size"):
        value = getattr(td3_cfg, path.split(".")[1])
        if value % n_dev:
            return cli.fail(f"{_flag(cl, path)} {value} does not divide by --devices {n_dev}")
    if n_dev > jax.device_count():
        return cli.fail(f"--devices {n_dev}: only {jax.device_count()} devices visible")
    mesh = None if n_dev == 1 else sharding.make_mesh(n_dev)
    main_process = jax.process_index() == 0  # writes the logs (every process checkpoints)

    import numpy as np
    from tqdm import tqdm

    from mjx_clutter import evaluate, td3
    from mjx_clutter.env import BatchedEnv, ClutterEnv

    try:
        env = ClutterEnv(env_cfg)
        vset = None
        if td3_cfg.validate_every and main_process:
            vset = evaluate.validation_set(env.cfg, td3_cfg.validation_episodes)
    except ValueError as e:
        return cli.fail(str(e))
    env_cfg = env.cfg  # "auto" physics resolved: what the run saves is the engine that ran
    benv = BatchedEnv(env, td3_cfg.num_envs)
    try:
        init, train_interval = td3.make_train(benv, td3_cfg, mesh=mesh)
    except ValueError as e:
        return cli.fail(str(e))

    # What the run holds on the device, before anything is allocated.
    (worlds, _), k = init.worlds.eval_shape(jax.random.PRNGKey(0))
    learner = init.learner.eval_shape(k, worlds.obs)
    need = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves((worlds, learner)))
    free, where = _free_bytes(jax.local_devices()[0])
    if free is not None and need * 1.2 / n_dev > free:
        return cli.fail(
            f"the replay buffer and {td3_cfg.num_envs} worlds need about {need / 2**30:.1f} GiB "
            f"({need / n_dev / 2**30:.1f} GiB a device) and {where} has {free / 2**30:.1f} GiB "
            f"free: lower {_flag(cl, 'td3.buffer_size')} or {_flag(cl, 'td3.num_envs')}"
        )

    # Every check has passed: from here the folder is this run's.
    if main_process:
        if args.overwrite and workdir.is_dir():
            shutil.rmtree(workdir)
        workdir.mkdir(parents=True, exist_ok=True)
        gone = ckpt.clean_partial(str(workdir))
        if gone:
            print(f"note: removed an interrupted save ({', '.join(gone)})", file=sys.stderr)

    t_launch = time.perf_counter()
    print(
        f"compiling the training program ({jax.devices()[0].platform}, {td3_cfg.num_envs} worlds):"
        " the first run of these settings takes about 1-4 minutes; later runs load it from the "
        "compile cache",
        file=sys.stderr,
        flush=True,
    )
    carry = init(jax.random.PRNGKey(td3_cfg.seed))
    interval, rows = 0, []
    for i, step in enumerate(steps):
        try:
            carry, interval = ckpt.restore_carry(str(workdir), carry, step, verified=True)
        except (FileNotFoundError, ValueError) as e:
            if i + 1 == len(steps):
                return cli.fail(f"--resume: {e}")
            print(f"warning: skipping checkpoint step {step}: {e}", file=sys.stderr)
            continue
        rows = [_typed(r) for r in ckpt.step_meta(str(workdir), step)["extra"].get("rows", [])]
        if main_process:
            ckpt.discard_after(str(workdir), step)
        break
    compiled = train_interval.lower(carry).compile()
    print(f"compiled in {time.perf_counter() - t_launch:.0f} s", file=sys.stderr, flush=True)

    tb = None
    if main_process:
        ckpt.write_configs(str(workdir), td3_cfg, env_cfg, cfg.chooser)
        _write_csv(workdir / "metrics.csv", rows)
        # Events after the restored step belong to intervals this run computes again.
        tb = metrics.Scalars(workdir / "tb", purge_step=interval + 1 if args.resume else None)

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
    running = metrics.RunningCompletion(RUNNING_EPISODES)
    for r in rows:  # a resumed run picks the window up where its checkpoint left it
        running.add(r["episodes"], r["cleared"])
    last_ckpt, last_ckpt_t = pushes, time.perf_counter()
    seconds0 = rows[-1]["seconds"] if rows else 0.0
    wall0 = rows[-1]["wall_s"] if rows and np.isfinite(rows[-1]["wall_s"]) else 0.0
    validated = [r for r in rows if np.isfinite(r["val_score"])]
    last_val = validated[-1]["pushes"] if validated else 0
    # The best kept so far: the rows' (a kill may have left a best/ newer than the checkpoint).
    kept = ckpt.best_row(str(workdir)) if main_process else None
    best = max([r["val_score"] for r in validated] + [kept["val_score"] if kept else -1.0])
    t_start = time.perf_counter()
    decisions_per_interval = td3_cfg.num_envs * td3_cfg.steps_per_interval
    while pushes < total:
        t0 = time.perf_counter()
        carry, m = compiled(carry)
        m = jax.device_get(m)
        dt = time.perf_counter() - t0
        interval += 1
        pushes = int(m["total_pushes"])
        ended = float(m.get("episodes", 0.0))
        cleared = float(m.get("episode/cleared", 0.0))
        running.add(ended, cleared)
        att = float(m.get("episode/grasp_attempts", 0.0))
        row = {
            "interval": interval,
            "pushes": pushes,
            "decisions": interval * decisions_per_interval,
            "episodes": ended,
            "cleared": cleared,
            "completion": metrics.interval_completion(ended, cleared),
            "completion_running": running.value,
            "grasp_rate": float(m.get("episode/grasp_successes", 0.0)) / att if att else np.nan,
            "reward_per_push": float(m["push_reward_mean"]),
            "critic_loss": float(m["critic_loss"]),
            "actor_loss": float(m["actor_loss"]),
            "q_mean": float(m["q_mean"]),
            "pushes_per_s": float(m["pushes"]) / dt,
            "decisions_per_s": decisions_per_interval / dt,
            "invalid_resets": float(m.get("episode/invalid_resets", 0.0)),
            "seconds": seconds0 + time.perf_counter() - t_start,
        }
        row.update({f"val_{k}": np.nan for k in (*VALIDATION_SETS, "score")})
        if vset is not None and (
            pushes // td3_cfg.validate_every > last_val // td3_cfg.validate_every or pushes >= total
        ):
            t_val = time.perf_counter()
            bar.write(f"validating at {pushes} pushes ({vset.worlds} episodes) ...", sys.stderr)
            rates = validate(vset, carry.train_state, td3_cfg, env, cfg.chooser)
            bar.write(
                "validation: "
                + ", ".join(f"{k} {v:.2f}" for k, v in rates.items())
                + f" ({time.perf_counter() - t_val:.0f} s)",
                sys.stderr,
            )
            row.update({f"val_{k}": v for k, v in rates.items()})
            row["val_score"] = float(np.mean(list(rates.values())))
            last_val = pushes
            if row["val_score"] > best:  # saved before the checkpoint that holds the row
                best = row["val_score"]
                ckpt.save_best(
                    str(workdir),
                    interval,
                    carry.train_state,
                    td3_cfg,
                    env_cfg,
                    obs_shape=env.observation_size,
                    chooser=cfg.chooser,
                    row=metrics.finite(row),
                )
        row["wall_s"] = wall0 + time.perf_counter() - t_main
        rows.append(row)
        if tb is not None:
            for k, v in row.items():
                if k != "interval" and np.isfinite(v):
                    tb.add(k, v, interval)
        bar.update(min(pushes, total) - bar.n)
        bar.set_postfix(
            push_s=f"{row['pushes_per_s']:.1f}",
            ep=int(sum(r["episodes"] for r in rows)),
            completion=f"{row['completion_running']:.2f}",
            **({"val": f"{best:.2f}"} if best >= 0 else {}),
        )
        due = (
            pushes - last_ckpt >= args.checkpoint_every
            if args.checkpoint_every
            else time.perf_counter() - last_ckpt_t >= CHECKPOINT_SECONDS
        )
        if due or pushes >= total:
            # Scalars first, then the checkpoint that holds the rows, then the CSV: a kill
            # between any two loses nothing that the resumed run does not write again.
            if tb is not None:
                tb.flush()
            ckpt.save_carry(
                str(workdir),
                interval,
                carry,
                td3_cfg,
                env_cfg,
                obs_shape=env.observation_size,
                chooser=cfg.chooser,
                extra={"rows": rows},
            )
            if main_process:
                _write_csv(workdir / "metrics.csv", rows)
            last_ckpt, last_ckpt_t = pushes, time.perf_counter()
    bar.close()
    if main_process:
        tb.close()
        _write_csv(workdir / "metrics.csv", rows)
        print(f"trained {pushes} pushes in {interval} intervals; checkpoint in {workdir}")
        if vset is not None:
            print(validation_summary(rows, workdir))
    return 0


def validate(vset, train_state, td3_cfg, env, chooser) -> dict[str, float]:
    """Validation completion {set: rate} of the train state's policy with `chooser`."""
    import jax

    from mjx_clutter import checkpoint as ckpt
    from mjx_clutter import evaluate

    # One device's copy, whatever the training's layout, placed once for every step's policy.
    ts = jax.device_put(jax.device_get(train_state), jax.devices()[0])
    pol = ckpt.make_policy(
        ts.actor_params,
        td3_cfg,
        obs_shape=env.observation_size,
        critic_vars={"params": ts.critic_params, "batch_stats": ts.critic_batch_stats},
        chooser=chooser,
    )
    return evaluate.validate(vset, ckpt.push_policy(pol))[0]


def validation_summary(rows: list[dict], workdir: pathlib.Path) -> str:
    """Two lines: the best validation (kept in WORKDIR/best) and when the targets were first
    reached together, in seconds from launch."""
    b = metrics.best_validation(rows)
    if b is None:
        return "no validation ran"
    rates = " / ".join(f"{k} {b[f'val_{k}']:.2f}" for k in VALIDATION_SETS)
    hit = metrics.first_reached(rows)
    goal = ", ".join(f"{k} >= {v}" for k, v in metrics.TARGETS.items())
    when = (
        f"first reached after {hit['pushes']} pushes, {hit['wall_s']:.0f} s from launch"
        if hit
        else "not reached"
    )
    return (
        f"best validation: interval {b['interval']} ({b['pushes']} pushes), {rates}; "
        f"policy in {workdir / 'best'}\nvalidation targets ({goal}): {when}"
    )


def _typed(r: dict) -> dict:
    """A row from a checkpoint's JSON (None for NaN) as train.py logs it; fields that rows of
    older runs lack are NaN."""
    return {
        k: (int(v) if k in INT_FIELDS else float("nan") if v is None else float(v))
        for k, v in ({f: None for f in CSV_FIELDS} | r).items()
        if k in CSV_FIELDS
    }


def _write_csv(path: pathlib.Path, rows: list[dict]) -> None:
    """metrics.csv, written atomically (`metrics.write_text`)."""
    text = io.StringIO(newline="")
    w = csv.DictWriter(text, fieldnames=CSV_FIELDS)
    w.writeheader()
    w.writerows(rows)
    metrics.write_text(path, text.getvalue())


if __name__ == "__main__":
    sys.exit(main())
