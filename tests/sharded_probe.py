"""Data-parallel training on K CPU devices against one device, on the probe env.

Run as a script (test_sharding.py does, in a subprocess: the device count is an XLA flag that
must be set before jax is imported, and pytest's process has imported it already):

    python tests/sharded_probe.py WORKDIR     # prints one JSON line of measurements

It measures, and test_sharding.py judges:
- a short run of `make_train` with a K-device mesh against `make_train` on one device, same
  config, from the same initial carry (the sharded `init`'s, gathered): counters, worlds and
  replay rows, metrics, Adam's moments (the gradients), parameters, replication and
  shardings, traces and compilations of the interval;
- `checkpoint.save_carry` of the sharded carry restored into a one-device carry and into a
  sharded one.
"""

from __future__ import annotations

import os
import sys

K = 4
_flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in _flags:
    os.environ["XLA_FLAGS"] = f"{_flags} --xla_force_host_platform_device_count={K}"
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import json  # noqa: E402
import pathlib  # noqa: E402
import time  # noqa: E402

T_START = time.perf_counter()

HERE = pathlib.Path(__file__).resolve().parent
sys.path[:0] = [str(HERE), str(HERE.parent)]

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import probe_envs as pe  # noqa: E402
from brax.envs.wrappers.training import VmapWrapper  # noqa: E402

from mjx_clutter import checkpoint, choosers, losses, replay, sharding, td3  # noqa: E402
from mjx_clutter.config import TD3Config  # noqa: E402

SIDE = 36
INTERVALS = 3
# 8 worlds (2 a device), minibatch 8 (2 rows a device), 32 replay rows (8 a device): 16 pushes
# an interval, so the buffer wraps around in the third interval.
CFG = TD3Config(
    num_envs=8, steps_per_interval=4, trunk_channels=(2,), hidden=8, batch_size=8,
    buffer_size=32, warmup_pushes=8, updates_per_step=1.0,
    candidates=4, candidate_pull=0.0,
)  # fmt: skip
# Critic-scored acting on (it draws its random actions for the whole batch and keeps its rows);
# the pull off (`pull_choice_diff` checks its choices apart). The paper's path, candidates 0,
# is the same code without those parts.
COUNTS = ("updates", "actor_updates", "pushes", "buffer_size", "total_pushes", "critic_steps")
COUNTS += ("episodes", "episode/pushes")
FLOATS = ("critic_loss", "q_mean", "actor_loss", "push_reward_sum", "episode/return")


class Bandit(pe.ContextBandit):
    """The probe with a zero-size leaf in its state, as an mjx.Data of the clutter scene has
    (e.g. `act` of a model without activations): such leaves must keep their sharding through
    the interval, else the second call compiles again."""

    def reset(self, rng):
        s = super().reset(rng)
        return s.replace(info={**s.info, "empty": jnp.zeros((0,), jnp.float32)})

    def step(self, state, action):
        s = super().step(state, action)
        return s.replace(info={**s.info, "empty": state.info["empty"]})


def max_diff(a, b) -> float:
    """Largest |a - b| over the leaves of two pytrees of the same structure."""
    d = [
        float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
        if np.size(x)
    ]
    return max(d, default=0.0)


def max_abs(a) -> float:
    return max((float(np.max(np.abs(np.asarray(x)))) for x in jax.tree.leaves(a)), default=0.0)


def equal(a, b) -> bool:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(
        np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb, strict=True)
    )


def _moments(ts: losses.TrainState) -> dict:
    return {
        "critic_mu": ts.critic_opt_state[0].mu,
        "critic_nu": ts.critic_opt_state[0].nu,
        "actor_mu": ts.actor_opt_state[0].mu,
        "actor_nu": ts.actor_opt_state[0].nu,
    }


def replicated(tree) -> bool:
    """Every device holds the same bits of every leaf (shard_map does not check it for us)."""
    for x in jax.tree.leaves(tree):
        shards = [np.asarray(s.data) for s in x.addressable_shards]
        if not x.sharding.is_fully_replicated or any(
            not np.array_equal(shards[0], y) for y in shards[1:]
        ):
            return False
    return True


def pull_choice_diff(mesh, ts, buf) -> float:
    """Largest difference between the actor pull's candidate choices (`choosers.best_candidate` on
    the trained critic, the replay's rows as the fixed actions) under the mesh and on one
    device, for the same parameters. The training runs are compared with the pull off: its
    argmax turns the two runs' rounding-level parameter differences into different targets."""
    from mjx_clutter.networks import make_networks

    obs = replay.decode_obs(jax.tree.map(lambda x: x[: CFG.num_envs], buf.obs))
    fixed = jnp.stack([buf.action[: CFG.num_envs], -buf.action[: CFG.num_envs]], axis=1)
    cv = {"params": ts.critic_params, "batch_stats": ts.critic_batch_stats}
    obs, fixed, cv = jax.device_get((obs, fixed, cv))  # host copies: either layout takes them
    key = jax.random.PRNGKey(11)

    def choose(axis):
        _, critic = make_networks(CFG, 4, axis)
        q_fn = lambda o, c: critic.apply(cv, o, c, train=False)  # noqa: E731
        return lambda o, f: choosers.best_candidate(o, f, key, 8, q_fn, axis_name=axis)

    one = jax.jit(choose(None))(obs, fixed)
    ax = mesh.axis_names[0]
    spec = jax.sharding.PartitionSpec(ax)
    sharded = jax.jit(sharding.shard_map(choose(ax), mesh, (spec, spec), spec))(obs, fixed)
    return max(max_diff(a, b) for a, b in zip(one, sharded, strict=True))


def training(mesh, workdir: pathlib.Path) -> dict:
    out: dict = {}
    runs, start = {}, None
    for name, m in (("sharded", mesh), ("one", None)):
        env = Bandit(side=SIDE)
        init, interval = td3.make_train(VmapWrapper(env, batch_size=CFG.num_envs), CFG, mesh=m)
        t0 = time.perf_counter()
        if start is None:
            carry = init(jax.random.PRNGKey(3))
            start = jax.device_get(carry)  # gathered before the interval donates it
        else:
            # One device starts from the same carry, on one device: its `init` is the same
            # function without output shardings, and compiling it too would cost seconds.
            carry = jax.device_put(start, jax.devices()[0])
        hist, actor = [], []
        for i in range(INTERVALS):
            carry, met = interval(carry)
            hist.append(jax.device_get(met))
            actor.append(jax.device_get(carry.train_state.actor_params))
            if i == 0:
                moments = jax.device_get(_moments(carry.train_state))
        jax.block_until_ready(carry)
        out[f"seconds_{name}"] = time.perf_counter() - t0  # compiles included
        out[f"step_traces_{name}"] = env.step_traces
        out[f"interval_compiles_{name}"] = interval._cache_size()
        runs[name] = (carry, hist, actor, moments)
    (c1, h1, a1, m1), (ck, hk, ak, mk) = runs["one"], runs["sharded"]
    # Adam's moments after the first interval are running means of the gradients and of their
    # squares: they compare the averaged gradients themselves (the parameters alone would not
    # show a wrong gradient scale, which Adam's step normalises away).
    out["moments"] = {k: {"diff": max_diff(m1[k], mk[k]), "scale": max_abs(m1[k])} for k in m1}

    out["counts"] = {k: [[int(m[k]) for m in h] for h in (h1, hk)] for k in COUNTS}
    out["floats"] = {k: [[float(m[k]) for m in h] for h in (h1, hk)] for k in FLOATS}
    out["actor_diff"] = [max_diff(x, y) for x, y in zip(a1, ak, strict=True)]
    t1, tk = c1.train_state, ck.train_state
    out["target_actor_diff"] = max_diff(t1.target_actor_params, tk.target_actor_params)
    out["counters_equal"] = all(
        int(getattr(t1, f)) == int(getattr(tk, f))
        for f in ("critic_steps", "actor_steps", "decisions", "pushes")
    ) and float(t1.update_credit) == float(tk.update_credit)
    out["rng_equal"] = equal(t1.rng, tk.rng)
    # What the worlds do and what the buffer stores is data movement: bit for bit. Actions
    # (hence rewards) come from the actor, equal up to rounding.
    out["env_state_equal"] = equal(c1.env_state, ck.env_state)
    b1, bk = c1.buffer, ck.buffer
    out["buffer_obs_equal"] = equal((b1.obs, b1.next_obs), (bk.obs, bk.next_obs))
    out["buffer_done_equal"] = equal(b1.done, bk.done)
    out["buffer_pos_size"] = [[int(b.pos), int(b.size)] for b in (b1, bk)]
    out["buffer_action_diff"] = max_diff(b1.action, bk.action)
    out["buffer_reward_diff"] = max_diff(b1.reward, bk.reward)
    out["train_state_replicated"] = replicated(tk)
    out["buffer_rows_per_device"] = sorted({s.data.shape[0] for s in bk.action.addressable_shards})
    out["world_rows_per_device"] = sorted(
        {s.data.shape[0] for s in ck.env_state.obs.addressable_shards}
    )
    out["buffer_spec"] = str(bk.action.sharding.spec)
    out["pull_choice_diff"] = pull_choice_diff(mesh, t1, c1.buffer)

    # Checkpoint of the sharded carry: restored into a one-device carry (the global arrays
    # gathered) and into a sharded one (laid out again over the devices).
    t0 = time.perf_counter()
    wd = str(workdir / "ckpt")
    checkpoint.save_carry(wd, INTERVALS, ck, CFG, None, obs_shape=(SIDE, SIDE, 1))
    r1, step = checkpoint.restore_carry(wd, c1)
    rk, _ = checkpoint.restore_carry(wd, ck)
    out["ckpt_step"] = step
    out["ckpt_into_one_equal"] = equal(r1, ck)
    out["ckpt_into_one_single_device"] = all(
        len(x.sharding.device_set) == 1 for x in jax.tree.leaves(r1)
    )
    out["ckpt_into_sharded_equal"] = equal(rk, ck)
    out["ckpt_into_sharded_spec"] = str(rk.buffer.action.sharding.spec)
    out["seconds_ckpt"] = time.perf_counter() - t0
    return out


def main(workdir: str) -> dict:
    t0 = time.perf_counter()
    mesh = sharding.make_mesh(K)
    report = {"devices": len(jax.devices()), "mesh": K, "seconds_import": t0 - T_START}
    report["train"] = training(mesh, pathlib.Path(workdir))
    report["seconds"] = time.perf_counter() - t0
    return report


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1])))
