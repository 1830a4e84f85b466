"""Several training runs in one program: their TD3 updates and acting vmapped over the runs
(what `td3.make_train_runs` does) against `lax.map` over them and one run's cost times R.

    python bench/runs_update.py                                  # GPU machine: 9 runs, 256 worlds
    python bench/runs_update.py --runs 2 --worlds 8 --reps 2     # any machine

Under `vmap` every run's networks are data, so each convolution has a batched kernel: XLA
lowers it as a grouped convolution over the runs (the runs' channels side by side). Whether
that beats running the runs one after another is the question this answers for the sweeps of
`bench/reproduce.py` (gamma, input), where the updates are most of a training interval. Each
figure is the median of --reps calls after a warm-up, compile apart; one update is one
`td3.make_update` step on a random minibatch of `TD3Config.batch_size` 84x84 depth images, one
act is `td3.make_act` on --worlds images a run. The vmapped and mapped results are compared
(largest difference of the critics' parameters, of the actions).

Writes --json (the figures and the card) and prints a Markdown table. Nothing is trained.
"""

from __future__ import annotations

import argparse
import datetime
import json
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import mjx_clutter  # noqa: E402, F401  (before jax starts: sets XLA's CPU scheduler flag)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--runs", type=int, default=9, help="runs R in one program (default 9)")
    p.add_argument("--worlds", type=int, default=256, help="images a run acts on (default 256)")
    p.add_argument("--reps", type=int, default=20, help="timed calls after a warm-up (default 20)")
    p.add_argument(
        "--json", default="runs/runs_update.json", help="results file (default runs/...)"
    )
    args = p.parse_args(argv)
    if min(args.runs, args.worlds, args.reps) < 1:
        p.exit(2, "error: --runs, --worlds and --reps must be >= 1\n")
    return args


def timed(f, *args, reps: int) -> tuple:
    """(output, median seconds of `reps` calls after a warm-up, compile seconds) of jit(f)."""
    import jax
    import numpy as np

    from mjx_clutter.evaluate import call_seconds

    t = time.perf_counter()
    c = jax.jit(f).lower(*args).compile()
    compile_s = time.perf_counter() - t
    out = jax.block_until_ready(c(*args))  # also the warm-up call
    return out, float(np.median(call_seconds(c, *args, repeats=reps, warm=0))), compile_s


def main(argv=None) -> int:
    args = parse_args(argv)
    import jax
    import jax.numpy as jnp

    from mjx_clutter import replay, td3
    from mjx_clutter.config import TD3Config

    r, w, cfg = args.runs, args.worlds, TD3Config()
    upd, act = td3.make_update(cfg), td3.make_act(cfg)
    keys = jax.random.split(jax.random.PRNGKey(0), r)
    ts = jax.vmap(lambda k: td3.create_train_state(cfg, k, (84, 84, 1)))(keys)
    k = jax.random.split(jax.random.PRNGKey(1), 5)
    b = cfg.batch_size
    # Heights of 0-8 cm, like the env's depth observations.
    batch = replay.Transition(
        obs=jax.random.uniform(k[0], (r, b, 84, 84, 1)) * 0.08,
        action=jax.random.uniform(k[1], (r, b, 4), minval=-1, maxval=1),
        reward=jax.random.uniform(k[2], (r, b)),
        next_obs=jax.random.uniform(k[3], (r, b, 84, 84, 1)) * 0.08,
        done=jnp.zeros((r, b), bool),
    )
    obs = jax.random.uniform(k[4], (r, w, 84, 84, 1)) * 0.08
    rngs = jax.random.split(jax.random.PRNGKey(2), r)
    noise = 0.2

    def act_one(p, o, key):
        return act(p, o, key, noise)

    first = jax.tree.map(lambda a: a[0], (ts, batch))
    res = {}
    (tv, _), res["update_vmap_s"], res["update_vmap_compile_s"] = timed(
        jax.vmap(upd), ts, batch, reps=args.reps
    )
    (tm, _), res["update_map_s"], res["update_map_compile_s"] = timed(
        lambda t, x: jax.lax.map(lambda y: upd(*y), (t, x)), ts, batch, reps=args.reps
    )
    _, one_s, _ = timed(upd, *first, reps=args.reps)
    res["update_one_times_r_s"] = one_s * r
    pairs = zip(jax.tree.leaves(tv.critic_params), jax.tree.leaves(tm.critic_params), strict=True)
    res["update_max_diff"] = max(float(jnp.max(jnp.abs(x - y))) for x, y in pairs)
    av, res["act_vmap_s"], _ = timed(jax.vmap(act_one), ts.actor_params, obs, rngs, reps=args.reps)
    am, res["act_map_s"], _ = timed(
        lambda p, o, q: jax.lax.map(lambda y: act_one(*y), (p, o, q)),
        ts.actor_params,
        obs,
        rngs,
        reps=args.reps,
    )
    p0 = jax.tree.map(lambda a: a[0], ts.actor_params)
    _, one_s, _ = timed(act_one, p0, obs[0], rngs[0], reps=args.reps)
    res["act_one_times_r_s"] = one_s * r
    res["act_max_diff"] = float(jnp.max(jnp.abs(av - am)))

    meta = {
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "device": jax.devices()[0].device_kind,
        "jax": jax.__version__,
        "runs": r,
        "worlds": w,
        "batch": b,
        "reps": args.reps,
    }
    out = pathlib.Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"meta": meta, "results": res}, indent=2) + "\n")
    print(f"{meta['device']}, {r} runs, minibatch {b}, acting on {w} images a run")
    print("| what | vmap over runs | lax.map over runs | one run x R | largest difference |")
    print("| --- | --- | --- | --- | --- |")
    for name in ("update", "act"):
        print(
            f"| {name} | {res[f'{name}_vmap_s'] * 1e3:.2f} ms | {res[f'{name}_map_s'] * 1e3:.2f} ms"
            f" | {res[f'{name}_one_times_r_s'] * 1e3:.2f} ms | {res[f'{name}_max_diff']:.1e} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
