"""The results file of `bench/run.py` (JSON, merged across calls) and the report made from it:
the Markdown block between BEGIN and END in docs/PERFORMANCE.md, and a PNG of cost per world
against the number of worlds.

This module imports no jax and measures nothing: the report is a function of the JSON alone
(`bench/run.py --report-only` regenerates it).

JSON layout (FORMAT 1):
  {"format": 1, "quick": bool,
   "runs": {run_id: {"date", "device", "platform", "jax", "mujoco", "mujoco_mjx", "warp",
                     "physics", "python", "cpu_threads", "xla_flags", "argv"}},
   "stages": {stage: {"run": run_id, ... stage figures, "compile": {fn@batch: {...}}}}}
Per-batch figures sit under a stage's "worlds" ({"1024": {...}}), each with the run it came
from: a later call that measures only some batches of a stage keeps the others
(`merge_stage`). In the physics, env and train stages, "backends" lists the physics backends
measured; jax's figures are the per-batch entry's own keys (as before there were backends),
another backend's sit under its name in the same entry ({"1024": {"median_s": ..., "warp":
{"median_s": ...}}}; `backend`), or {"error": ...} where it failed; train's entries also hold
"learner" (the update and acting timed alone, the same for every backend).
Timings are {"median_s": s, "times_s": [s, ...]} (every timed call after the
warm-up)."""

from __future__ import annotations

import json
import math
import pathlib

from mjx_clutter import metrics

FORMAT = 1
BEGIN = "<!-- bench:begin -->"
END = "<!-- bench:end -->"
FLAT_TOL = 1.1
"""Training cost per push counts as flat when the larger batch costs at most this many times the
smaller one's."""


def load(path: pathlib.Path) -> dict | None:
    """The results in `path`, or None when there is no such file."""
    return json.loads(path.read_text()) if path.exists() else None


def fresh(quick: bool) -> dict:
    return {"format": FORMAT, "quick": quick, "runs": {}, "stages": {}}


def merge_base(old: dict | None, quick: bool) -> tuple[dict, str | None]:
    """The results to update: `old` when it is of this format and the same --quick kind, else a
    fresh dict; and a note saying why `old` was not kept (None when it was or there was none)."""
    if old is None:
        return fresh(quick), None
    if old.get("format") != FORMAT:
        return fresh(quick), f"results of format {old.get('format')} replaced"
    if bool(old.get("quick")) != quick:
        kind = "--quick" if old.get("quick") else "full"
        return fresh(quick), f"{kind} results replaced (not merged with these)"
    return old, None


def merge_stage(old: dict | None, new: dict, run_id: str) -> dict:
    """A stage's entry after a call measured `new` (figures of run `run_id`): batches under
    "worlds" that this call did not measure keep their figures (tagged with their run) from
    `old`, and so do their compile records (a record is "function@batch"); everything else is
    `new`'s, so a function renamed since leaves no stale record at a batch measured again. A
    call that measured nothing for the stage (it failed at once) keeps `old`'s figures and
    records its error."""
    new = {"run": run_id, **new}
    for v in new.get("worlds", {}).values():
        v.setdefault("run", run_id)
    if not old:
        return new
    if "error" in new and not new.get("worlds") and "error" not in old:
        return {
            **old,
            "last_error": new["error"],
            "compile": {**old.get("compile", {}), **new.get("compile", {})},
        }
    measured = {str(k) for k in new.get("worlds", {})}
    if "worlds" in new:
        for k, v in old.get("worlds", {}).items():
            new["worlds"].setdefault(k, {**v, "run": v.get("run", old["run"])})
    for k, v in old.get("compile", {}).items():
        if k.rpartition("@")[2] not in measured:
            new["compile"].setdefault(k, v)
    return new


def used_runs(res: dict) -> dict[str, list[str]]:
    """Run id -> the stages with figures from it (a stage's per-batch entries may come from
    earlier calls than the stage's latest run, when a later call re-measured only some
    batches)."""
    out: dict[str, list[str]] = {}
    for name, st in res["stages"].items():
        ids = {st["run"]} | {v.get("run", st["run"]) for v in st.get("worlds", {}).values()}
        for r in sorted(ids):
            out.setdefault(r, []).append(name)
    return out


def save(res: dict, path: pathlib.Path) -> None:
    """Write the results; runs that no stage refers to any more are dropped."""
    used = used_runs(res)
    res["runs"] = {k: v for k, v in res["runs"].items() if k in used}
    path.parent.mkdir(parents=True, exist_ok=True)
    metrics.write_json(path, res, indent=1)  # atomic: a cut call never leaves half a file


# ---------------------------------------------------------------------------------------------
# Formatting


def _num(x: float) -> str:
    """A rate with 4 significant digits and thousands separators."""
    if x == 0 or not math.isfinite(x):
        return f"{x:g}"
    mag = int(math.floor(math.log10(abs(x))))
    return f"{round(x, 3 - mag):,.{max(0, 3 - mag)}f}"


def _t(s: float) -> str:
    """A duration in the unit that reads best."""
    if s < 0:
        return "-" + _t(-s)
    if s >= 1:
        return f"{s:.2f} s"
    if s >= 1e-3:
        return f"{s * 1e3:.3g} ms"
    return f"{s * 1e6:.3g} us"


def _ratio(x: float | None) -> str:
    return "" if x is None else f"{x:.1f}x" if x >= 1 else f"{x:.2f}x"


def _met(ok: bool | None) -> str:
    return "" if ok is None else "met" if ok else "missed"


def _med(t: dict) -> float:
    return float(t["median_s"])


def _by_worlds(d: dict) -> list[tuple[int, dict]]:
    return sorted(((int(k), v) for k, v in d.items()), key=lambda kv: kv[0])


BACKENDS = ("jax", "warp")
"""Physics backends (bench/run.py's PHYSICS, `--physics`), in the order they run and their
columns appear."""
_OWN_KEY = {"physics": "median_s", "env": "median_s", "train": "interval_s"}
"""The key that says a per-batch entry holds jax's own figures."""


def backend(v: dict, name: str, stage: str) -> dict | None:
    """Backend `name`'s figures in a per-batch entry `v` of `stage` (physics, env, train), or
    None where it was not measured or failed."""
    if name == "jax":
        return v if _OWN_KEY[stage] in v else None
    b = v.get(name)
    return b if isinstance(b, dict) and _OWN_KEY[stage] in b else None


def _backend_errors(st: dict) -> list[tuple[str, int, str]]:
    """(backend, worlds, error) of every backend that failed at a batch of a stage."""
    out = []
    for n, v in _by_worlds(st.get("worlds", {})):
        for name in _backends(st):
            if isinstance(v.get(name), dict) and "error" in v[name]:
                out.append((name, n, v[name]["error"]))
    return out


def _backends(st: dict) -> list[str]:
    return [b for b in BACKENDS if b in st.get("backends", ["jax"])]


WARP_TARGETS = {
    "physics": ">= 1.5M steps/s, >= 6x jax and >= 3.5x C",
    "env": ">= 5x",
    "train": ">= 4x jax (pushes/s)",
}
"""The MuJoCo Warp backend's targets (the jax rows keep the targets they were set against)."""


def _tag(name: str) -> str:
    return "" if name == "jax" else f" [{name}]"


def _each(st: dict, stage: str):
    """(worlds, per-batch entry, a backend's figures with "_name") of every measured backend
    of a stage, by worlds then backend (a failed one is skipped: `_backend_errors`)."""
    for n, v in _by_worlds(st.get("worlds", {})):
        for name in _backends(st):
            bk = backend(v, name, stage)
            if bk is not None:
                yield n, v, {**bk, "_name": name}


# ---------------------------------------------------------------------------------------------
# Rows of the main table


def rows(res: dict) -> list[dict]:
    """One dict per table row: stage, batch, ours, base, ratio (float or None), target, met
    (True / False / None), run (the call the row's own figure comes from) and other_call (its
    baseline came from another call: a later call re-measured only some batches)."""
    S = res["stages"]
    out = []

    def add(stage, batch, ours, base, ratio, target, met, run, base_run=None):
        other = base_run is not None and base_run != run
        out.append(
            {"stage": stage, "batch": batch, "ours": ours, "base": base, "ratio": ratio,
             "target": target, "met": met, "run": run, "other_call": other}
        )  # fmt: skip

    def run_of(stage: dict, v: dict) -> str:
        return v.get("run", stage["run"])

    def rows_depth():
        d = S["depth"]
        for res_px, key in ((84, "mjx_ray_84"), (288, "mjx_ray_288")):
            ray = d.get(key)
            rk = f"r{res_px}"
            for n, v in _by_worlds(d["worlds"]):
                ours = n / _med(v[rk])
                cell = f"{_num(ours)} images/s ({_t(_med(v[rk]))})"
                name = f"depth {res_px}x{res_px}"
                if ray is None:
                    add(name, n, cell, "n/a", None, ">= 10x", None, run_of(d, v))
                    continue
                rate = ray["worlds"] / _med(ray)
                if n == ray["worlds"]:
                    base = f"`vmap(mjx.ray)`: {_num(rate)} images/s ({_t(_med(ray))})"
                    add(name, n, cell, base, ours / rate, ">= 10x", ours / rate >= 10,
                        run_of(d, v), d["run"])  # fmt: skip
                elif res_px == 288 and n > ray["worlds"]:
                    base = (
                        f"`vmap(mjx.ray)` at {ray['worlds']}: {_num(rate)} images/s (not run "
                        f"at {n}: 15 GB of intermediates per 1024 worlds)"
                    )
                    add(name, n, cell, base, ours / rate, ">= 10x; fits", ours / rate >= 10,
                        run_of(d, v), d["run"])  # fmt: skip

    def rows_physics():
        p = S["physics"]
        c = p.get("c")
        for n, v, bk in _each(p, "physics"):
            ours = n * p["steps"] / _med(bk)
            cell = f"{_num(ours)} steps/s ({_t(_med(bk))})"
            name = f"physics, one push ({p['steps']} steps){_tag(bk['_name'])}"
            warp = bk["_name"] == "warp"
            target = WARP_TARGETS["physics"] if warp else ">= 1M steps/s and >= 3x"
            if c is None:
                add(name, n, cell, "n/a", None, target, None, run_of(p, v))
                continue
            ratio = ours / c["steps_per_s"]
            base = (
                f"MuJoCo C, {c['threads']} threads: {_num(c['steps_per_s'])} steps/s "
                f"(1 thread: {_num(c['one_thread_steps_per_s'])})"
            )
            met = ours >= 1e6 and ratio >= 3
            if warp:
                j = backend(v, "jax", "physics")
                jax_rate = n * p["steps"] / _med(j) if j else None
                met = ours >= 1.5e6 and ratio >= 3.5 and bool(jax_rate and ours >= 6 * jax_rate)
                if jax_rate:
                    base += f"; jax: {_num(jax_rate)} steps/s ({ours / jax_rate:.1f}x)"
            add(name, n, cell, base, ratio, target, met, run_of(p, v), p["run"])

    def rows_detect():
        d = S["detect"]
        cv = d.get("opencv")
        for n, v in _by_worlds(d["worlds"]):
            ours = n / _med(v)
            base, ratio = "n/a", None
            if cv:
                rate = cv["maps"] / cv["wall_s"]
                ratio = ours / rate
                base = (
                    f"OpenCV, {cv['procs']} processes: {_num(rate)} maps/s (1 thread: "
                    f"{_t(cv['one_thread_per_map_s'])} a map)"
                )
            add("grasp detect 288x288", n, f"{_num(ours)} maps/s ({_t(_med(v) / n)} a map)",
                base, ratio, ">= 200k maps/s", ours >= 2e5, run_of(d, v),
                d["run"] if cv else None)  # fmt: skip

    def rows_policy():
        d = S["policy"]
        n = d["batch"]
        b, s1 = _med(d["batch_t"]), _med(d["single_t"])
        add("policy inference", n, f"{_t(b)} a batch", f"one image: {_t(s1)} a call",
            s1 * n / b, "<= 1 ms a batch", b <= 1e-3, d["run"])  # fmt: skip
        # Levers on the same call's parameters and images, against the default above.
        for name, v in d.get("variants", {}).items():
            t = _med(v)
            add(f"policy inference [{name}]", n,
                f"{_t(t)} a batch (max action diff {v['max_abs_action_diff']:.0e})",
                f"default: {_t(b)}", b / t, "<= 1 ms a batch", t <= 1e-3, d["run"])  # fmt: skip

    def rows_env():
        e = S["env"]
        cpu = e.get("cpu")
        for n, v, bk in _each(e, "env"):
            ours = n / _med(bk)
            warp = bk["_name"] == "warp"
            base, ratio, met = "n/a", None, None
            if cpu:
                ratio = ours / cpu["decisions_per_s"]
                base = (
                    f"CPU pipeline, {cpu['procs']} processes, {cpu['worlds']} worlds: "
                    f"{_num(cpu['decisions_per_s'])} decisions/s"
                )
                met = ratio >= (5 if warp else 10)
            add(f"env decision (physics + render + detect){_tag(bk['_name'])}", n,
                f"{_num(ours)} decisions/s ({_t(_med(bk))})", base, ratio,
                WARP_TARGETS["env"] if warp else ">= 10x", met, run_of(e, v),
                e["run"] if cpu else None)  # fmt: skip

    def rows_train():
        t = S["train"]
        cl = S.get("cleanrl")
        for n, v, bk in _each(t, "train"):
            if bk["_name"] == "jax":
                continue
            ours = (
                f"{_num(bk['pushes_per_s'])} pushes/s, {_num(bk['decisions_per_s'])} "
                f"decisions/s, {_num(bk['updates_per_s'])} updates/s"
            )
            j = backend(v, "jax", "train")
            base = f"jax: {_num(j['pushes_per_s'])} pushes/s" if j else ""
            ratio = bk["pushes_per_s"] / j["pushes_per_s"] if j and j["pushes_per_s"] else None
            warp = bk["_name"] == "warp"
            add(f"training{_tag(bk['_name'])}", n, ours, base, ratio,
                WARP_TARGETS["train"] if warp else "", (ratio >= 4) if warp and ratio else None,
                run_of(t, v))  # fmt: skip
        # jax's rows as before there were backends: against CleanRL, cost per push and decision.
        W = [(n, v) for n, v in _by_worlds(t["worlds"]) if backend(v, "jax", "train")]
        for n, v in W:
            ours = (
                f"{_num(v['pushes_per_s'])} pushes/s, {_num(v['decisions_per_s'])} "
                f"decisions/s, {_num(v['updates_per_s'])} updates/s"
            )
            b = cl["worlds"].get(str(n)) if cl else None
            if b is None:
                add("training", n, ours, "", None, "", None, run_of(t, v))
                continue
            base = (
                f"CleanRL structure: {_num(b['pushes_per_s'])} pushes/s, "
                f"{_num(b['decisions_per_s'])} decisions/s, {_num(b['updates_per_s'])} updates/s"
            )
            ratio = v["pushes_per_s"] / b["pushes_per_s"] if b["pushes_per_s"] else None
            add("training", n, ours, base, ratio, ">= 20x (pushes/s)",
                ratio is not None and ratio >= 20, run_of(t, v), run_of(cl, b))  # fmt: skip
        # Cost per push of the two largest batches timed on one card (cards differ in speed).
        dev = lambda v: res["runs"][run_of(t, v)]["device"]  # noqa: E731
        same = [w for w in W if dev(w[1]) == dev(W[-1][1])]
        if len(same) >= 2:
            (n0, v0), (n1, v1) = same[-2], same[-1]
            c0, c1 = 1 / max(v0["pushes_per_s"], 1e-30), 1 / max(v1["pushes_per_s"], 1e-30)
            # Pushes are the decisions without a grasp on the image, so their share follows
            # the scenes the timed intervals met: cost per decision is the scene-free figure.
            s0, s1 = (v["pushes_per_s"] / max(v["decisions_per_s"], 1e-30) for v in (v0, v1))
            add("training, cost per push", f"{n0} -> {n1}",
                f"{_t(c0)} -> {_t(c1)} (pushes {100 * s0:.0f}% -> {100 * s1:.0f}% of decisions)",
                "", c1 / c0, f"flat or falling (<= {FLAT_TOL}x)", c1 / c0 <= FLAT_TOL,
                run_of(t, v1), run_of(t, v0))  # fmt: skip
            d0, d1 = (1 / max(v["decisions_per_s"], 1e-30) for v in (v0, v1))
            add("training, cost per decision", f"{n0} -> {n1}", f"{_t(d0)} -> {_t(d1)}", "",
                d1 / d0, f"flat or falling (<= {FLAT_TOL}x)", d1 / d0 <= FLAT_TOL,
                run_of(t, v1), run_of(t, v0))  # fmt: skip

    builders = {
        "depth": rows_depth,
        "physics": rows_physics,
        "detect": rows_detect,
        "policy": rows_policy,
        "env": rows_env,
        "train": rows_train,
    }
    order = ("depth", "physics", "detect", "policy", "env", "train", "cleanrl")
    for name in sorted(S, key=lambda k: order.index(k) if k in order else len(order)):
        st = S[name]
        err = st.get("error")
        if st.get("last_error"):
            err = (
                f"the last call failed ({st['last_error']}); figures above are from an earlier one"
            )
        try:
            if name in builders:
                builders[name]()
        except (KeyError, TypeError, ValueError, ZeroDivisionError) as e:
            # An incomplete stage (cut call, failed step) still leaves the others reported.
            err = err or f"incomplete results ({type(e).__name__}: {e})"
        if err:
            add(f"{name}: error", "", err, "", None, "", None, st["run"])
        for bk, n, e in _backend_errors(st) if name in _OWN_KEY else []:
            add(f"{name} [{bk}]: error", n, e, "", None, "", None, st["run"])
    return out


# ---------------------------------------------------------------------------------------------
# Derived tables


def split(res: dict) -> list[dict]:
    """A decision's time split at each env batch and backend, from the env stage's parts timed
    alone on the same worlds and decision: physics (the decision's rollout on that backend),
    rendering (288x288 + 84x84 of the new state), detection (on the new map), the rest of the
    env step (schedules, outcomes, bookkeeping: the env step minus the three); and learning from
    the train stage at the same batch and backend (a training interval per decision minus the
    env step), split where the train stage timed the learner alone into updates (the interval's
    updates per decision times one update, timed as a `lax.scan` of updates in one program),
    acting, and the rest (replay insert, sampling, the loop). "bound": the largest part. Rows:
    dicts of seconds per decision, with "worlds" and "backend"."""
    S = res["stages"]
    out = []
    tr = S.get("train", {})
    tw = tr.get("worlds", {})
    for n, v, bk in _each(S.get("env", {}), "env"):
        env = _med(bk)
        name = bk["_name"]
        row = {"worlds": n, "backend": name, "env": env}
        parts = bk.get("parts")
        if parts:
            row["physics"] = _med(parts["physics"])
            row["render"] = _med(parts["render288"]) + _med(parts["render84"])
            row["detect"] = _med(parts["detect"])
            row["other"] = env - row["physics"] - row["render"] - row["detect"]
        env_dev = res["runs"][v.get("run", S["env"]["run"])]["device"]
        tv = tw.get(str(n), {})
        t = backend(tv, name, "train")
        t_run = tv.get("run", tr.get("run"))
        if t is not None and res["runs"][t_run]["device"] == env_dev:  # one card's times only
            spi = tr["steps_per_interval"]
            row["learning"] = t["interval_s"] / spi - env
            lp = tv.get("learner")
            # Only updates timed inside one program: one jitted call an update also times its
            # dispatch (5.2 ms an update on an H100 against at most 1.1 ms inside the loop).
            if lp and "updates_per_interval" in t and "scan" in lp["update"]:
                row["update"] = t["updates_per_interval"] / spi * _med(lp["update"])
                row["act"] = _med(lp["explore"])
                row["learning_other"] = row["learning"] - row["update"] - row["act"]
        parts_of = ("physics", "render", "detect", "other", "update", "act", "learning_other")
        have = {k: row[k] for k in parts_of if k in row}
        if "update" not in row and "learning" in row:
            have["learning"] = row["learning"]
        if have:
            row["bound"] = max(have, key=have.get)
        out.append(row)
    return out


PART_NAMES = {
    "physics": "physics",
    "render": "rendering",
    "detect": "detection",
    "other": "other env work",
    "update": "TD3 updates",
    "act": "acting",
    "learning_other": "replay and loop",
    "learning": "learning",
}
"""What `split`'s parts are called in the tables."""


def tables(res: dict) -> list[tuple[str, list[str], list[list[str]]]]:
    """(title, header, rows) of the per-backend tables: physics, env and train rates with a
    column per backend and the ratios (warp/jax; warp/C and jax/C for physics; warp/CPU pipeline
    and jax/CPU pipeline for env decisions), and the profile of a decision and of a training
    interval per backend (`split`) with what bounds it. Empty where no stage has figures."""
    S = res["stages"]
    out = []
    p = S.get("physics")
    if p and p.get("worlds"):
        bks = _backends(p)
        c = (p.get("c") or {}).get("steps_per_s")
        head = ["worlds", *[f"{b} steps/s" for b in bks]]
        if "warp" in bks:
            head.append("warp graph alone")
        head.append("MuJoCo C steps/s")
        if {"jax", "warp"} <= set(bks):
            head.append("warp/jax")
        head += [f"{b}/C" for b in bks]
        rows_ = []
        for n, v in _by_worlds(p["worlds"]):
            rate = {}
            for b in bks:
                f = backend(v, b, "physics")
                rate[b] = n * p["steps"] / _med(f) if f else None
            r = [str(n), *[_cell(rate[b]) for b in bks]]
            if "warp" in bks:
                g = (backend(v, "warp", "physics") or {}).get("graph_alone") or {}
                r.append(_cell(g.get("steps_per_s")))
            r.append(_cell(c))
            if {"jax", "warp"} <= set(bks):
                r.append(_div(rate["warp"], rate["jax"]))
            r += [_div(rate[b], c) for b in bks]
            rows_.append(r)
        out.append((f"Physics, one push ({p['steps']} steps)", head, rows_))
    e = S.get("env")
    if e and e.get("worlds"):
        bks = _backends(e)
        cpu = (e.get("cpu") or {}).get("decisions_per_s")
        head = ["worlds", *[f"{b} decisions/s" for b in bks], "CPU pipeline decisions/s"]
        if {"jax", "warp"} <= set(bks):
            head.append("warp/jax")
        head += [f"{b}/CPU pipeline" for b in bks]
        rows_ = []
        for n, v in _by_worlds(e["worlds"]):
            rate = {}
            for b in bks:
                f = backend(v, b, "env")
                rate[b] = n / _med(f) if f else None
            r = [str(n), *[_cell(rate[b]) for b in bks], _cell(cpu)]
            if {"jax", "warp"} <= set(bks):
                r.append(_div(rate["warp"], rate["jax"]))
            r += [_div(rate[b], cpu) for b in bks]
            rows_.append(r)
        out.append(("Env decisions", head, rows_))
    t = S.get("train")
    if t and t.get("worlds"):
        bks = _backends(t)
        head = ["worlds", *[f"{b} pushes/s" for b in bks], *[f"{b} decisions/s" for b in bks]]
        if {"jax", "warp"} <= set(bks):
            head.append("warp/jax (pushes/s)")
        rows_ = []
        for n, v in _by_worlds(t["worlds"]):
            f = {b: backend(v, b, "train") for b in bks}
            r = [str(n), *[_cell(f[b] and f[b]["pushes_per_s"]) for b in bks]]
            r += [_cell(f[b] and f[b]["decisions_per_s"]) for b in bks]
            if {"jax", "warp"} <= set(bks):
                r.append(_div(*(f[b] and f[b]["pushes_per_s"] for b in ("warp", "jax"))))
            rows_.append(r)
        out.append((f"Training ({t['steps_per_interval']} decisions an interval)", head, rows_))
    sp = split(res)
    if sp:
        head = ["backend", "worlds", "env decision", "physics", "rendering", "detection",
                "other env work", "learning", "TD3 updates", "acting", "replay and loop",
                "bound"]  # fmt: skip
        rows_ = []
        for row in sp:
            total = row["env"] + max(row.get("learning", 0.0), 0.0)

            def cell(k, row=row, total=total):
                if k not in row:
                    return "n/a"
                return f"{_t(row[k])} ({100 * row[k] / total:.0f}%)"

            rows_.append(
                [row["backend"], str(row["worlds"]), _t(row["env"]),
                 *[cell(k) for k in ("physics", "render", "detect", "other", "learning",
                                     "update", "act", "learning_other")],
                 PART_NAMES.get(row.get("bound"), "n/a")]
            )  # fmt: skip
        out.append(("Profile of one decision and its share of a training interval", head, rows_))
    return out


def _cell(x: float | None) -> str:
    return "n/a" if x is None else _num(x)


def _div(a: float | None, b: float | None) -> str:
    return "n/a" if a is None or not b else _ratio(a / b)


def profile_text(res: dict, stage: str) -> list[str]:
    """Plain-text lines (aligned columns) of the `tables` that concern `stage` (physics, env,
    train): its rate table, and for env and train the decision / interval profile."""
    want = {
        "physics": ("Physics",),
        "env": ("Env decisions", "Profile"),
        "train": ("Training", "Profile"),
    }[stage]
    lines = []
    for title, head, rows_ in _safe(tables, res, []):
        if not title.startswith(want):
            continue
        w = [max(len(h), *(len(r[i]) for r in rows_)) if rows_ else len(h)
             for i, h in enumerate(head)]  # fmt: skip
        lines.append(f"{title}:")
        lines.append("  " + "  ".join(h.ljust(w[i]) for i, h in enumerate(head)))
        lines += ["  " + "  ".join(c.ljust(w[i]) for i, c in enumerate(r)) for r in rows_]
    return lines


def _runs_of(res: dict, stages) -> set:
    return {res["stages"][s]["run"] for s in stages if s in res["stages"]}


def compile_rows(res: dict) -> list[tuple[str, str, dict]]:
    """(stage, function@batch, info) of every compiled function, in stage order."""
    out = []
    for stage, d in res["stages"].items():
        for key, info in d.get("compile", {}).items():
            out.append((stage, key, info))
    return out


# ---------------------------------------------------------------------------------------------
# Markdown


def render(res: dict, plot_name: str | None = None) -> str:
    """The generated Markdown block (without the BEGIN / END markers)."""
    S = res["stages"]
    runs = res["runs"]
    L = []
    if not S:
        return "No results yet: run `python bench/run.py`.\n"
    devices = sorted({runs[r]["device"] for r in used_runs(res)})
    first = runs[next(iter(S.values()))["run"]]
    # The card and versions say what produced a figure; the dates stay in bench.json.
    warp = sorted({runs[r]["warp"] for r in used_runs(res) if runs[r].get("warp")})
    warp = f", warp-lang {' / '.join(warp)}" if warp and _any_warp(res) else ""

    def each(key):  # every version the used calls ran, oldest first
        return " / ".join(dict.fromkeys(runs[r][key] for r in sorted(used_runs(res))))

    L.append(
        f"## {' / '.join(devices)}, jax {each('jax')}, mujoco {each('mujoco')}, mujoco-mjx "
        f"{each('mujoco_mjx')}{warp}, {first['cpu_threads']} CPU threads"
    )
    L.append("")
    if res.get("quick"):
        L += [
            "`--quick` run: tiny sizes, it checks the suite runs; these are not measurements "
            "of the targets.",
            "",
        ]
    L.append(
        "Generated by `python bench/run.py` from its JSON results; each figure is the median "
        "of several timed calls after a warm-up call (`jax.block_until_ready`), compile apart. "
        "Every baseline ran in the same call as the figure it is compared with, except in rows "
        "marked *, where a later call re-measured only some batches."
    )
    used = used_runs(res)
    if len(used) > 1:
        calls = "; ".join(
            f"{', '.join(st)} on {runs[r]['device']} with jax {runs[r]['jax']}, mujoco "
            f"{runs[r]['mujoco']} ({r})"
            for r, st in used.items()
        )
        L += ["", f"Figures came from separate calls: {calls}."]
    card = len(devices) > 1
    L += [
        "",
        "| stage | batch | ours | baseline (same run) | ratio | target | result |"
        + (" card |" if card else ""),
    ]
    L.append("| --- | --- | --- | --- | --- | --- | --- |" + (" --- |" if card else ""))
    for r in rows(res):
        mark = " *" if r["other_call"] else ""
        L.append(
            f"| {r['stage']}{mark} | {r['batch']} | {r['ours']} | {r['base']} | "
            f"{_ratio(r['ratio'])} | {r['target']} | {_met(r['met'])} |"
            + (f" {runs[r['run']]['device']} |" if card else "")
        )
    L += _safe(_details, res, [])
    tabs = _safe(tables, res, [])
    if tabs:
        L += ["", "### Physics backends and where a decision's time goes", ""]
        L.append(
            "The physics, env and train stages under each physics backend (`--physics`; jax: "
            "MJX's JAX solver, warp: MuJoCo Warp replaying one CUDA graph per decision), on the "
            "same states and actions, with the ratios between them and to the CPU baselines. "
            "Profile: the env step's parts timed alone on the same worlds and decision "
            "(physics: the decision's rollout on that backend; rendering: the 288x288 and 84x84 "
            "maps of the new state; detection: on the new 288x288 map; other env work: the env "
            "step minus the three, i.e. schedules, outcomes and bookkeeping, negative where the "
            "fused step beats its parts); learning: a training interval per decision minus the "
            "env step, n/a where the two were timed on different cards, split into TD3 updates "
            "(the interval's updates per decision times one update timed alone, in a scan of "
            "updates), acting (timed alone) and replay and loop (the rest: insert, sampling, "
            "the update loop). Shares are of env decision + learning; bound: the largest part."
        )
        if len(_runs_of(res, ("env", "train"))) > 1:
            L.append("Learning comes from another call than the env step (see above).")
        for title, head, rows_ in tabs:
            L += ["", f"{title}:", "", "| " + " | ".join(head) + " |"]
            L.append("|" + " --- |" * len(head))
            L += ["| " + " | ".join(r) + " |" for r in rows_]
    L += _safe(_levers, res, [])
    L += _safe(_runs, res, [])
    L += _memory(res)
    L += _compiles(res)
    if plot_name:
        L += ["", f"![cost per world against worlds]({plot_name})"]
    return "\n".join(L) + "\n"


def _any_warp(res: dict) -> bool:
    """Some stage measured a backend other than jax."""
    return any(set(st.get("backends", ["jax"])) - {"jax"} for st in res["stages"].values())


def _safe(fn, res: dict, default):
    """fn(res), or `default` where incomplete results (a cut or failed call) lack a figure."""
    try:
        return fn(res)
    except (KeyError, TypeError, ValueError, ZeroDivisionError):
        return default


def _details(res: dict) -> list[str]:
    S = res["stages"]
    L = []
    e = S.get("env", {})
    cpu = e.get("cpu")
    if cpu:
        pd = cpu["per_decision_s"]
        L.append(
            f"CPU pipeline: per world, MuJoCo C physics of the same set-point schedules "
            f"(`mujoco.rollout`, one thread a process), C ray casting (`mj_multiRay`) of the "
            f"288x288 and 84x84 maps, OpenCV detection on the 288x288 map; per decision on one "
            f"thread: physics {_t(pd['physics'])}, rays {_t(pd['rays'])}, detection "
            f"{_t(pd['detect'])}. A grasp was found after {100 * cpu['found_fraction']:.0f}% of "
            f"its decisions, {100 * cpu['ours_found_fraction']:.0f}% of ours on the same worlds "
            "(float64 against float32 physics)."
        )
    for n, v in _by_worlds(e.get("worlds", {})):
        if "push_fraction" in v:
            L.append(
                f"Env decisions at {n} worlds: {100 * v['push_fraction']:.0f}% pushes, "
                f"{100 * v['grasp_fraction']:.0f}% grasps."
            )
    cl = S.get("cleanrl")
    if cl:
        L.append(
            "CleanRL structure: the same jitted batched env step and jitted actor and TD3 "
            "update (`choosers.make_act` / `make_update`), a Python loop per decision, actions and "
            "transitions copied to the host, a numpy replay buffer (float32), minibatches "
            "sampled in numpy and sent to the device for every update; the same update-to-data "
            "ratio as `td3.make_train`."
        )
    d = S.get("detect", {})
    if "jax_found_fraction" in d and d.get("opencv"):
        L.append(
            f"Grasp found on {100 * d['jax_found_fraction']:.0f}% of the maps by `detect`, "
            f"{100 * d['opencv']['found_fraction']:.0f}% by OpenCV."
        )
    p = S.get("physics", {})
    if p.get("c"):
        c = p["c"]
        agree = ""
        if "block_diff_m" in c:
            agree = (
                f" Final block positions: C's within {c['block_diff_m']['median'] * 1e3:.2g} mm "
                f"of MJX's (median over worlds of the worst block; 90th percentile "
                f"{c['block_diff_m']['p90'] * 1e3:.2g} mm); the push moved the farthest block "
                f"{c['block_moved_m']['median'] * 1e3:.2g} mm (median)."
            )
        L.append(
            "Physics: 8 blocks dropped and settled for one decision, then one push of a uniform "
            f"random action per world; MuJoCo C ran {c['worlds']} of the same states and "
            f"per-step set-points (float64, `mujoco.rollout`).{agree}"
        )
    return ["", *L] if L else []


def _levers(res: dict) -> list[str]:
    """The levers stage's table: each physics variant's speed and outcome beside the default."""
    st = res["stages"].get("levers")
    if not st or not st.get("variants"):
        return []
    v = st["variants"]
    base = v["default"]["median_s"]
    out = [
        "",
        f"### Physics levers ({st['batch']} worlds, {res['runs'][st['run']]['device']})",
        "",
        "One push decision (0.8 s of physics) on the same 8-block scenes, each settled under the "
        "variant's own physics; block end: how far the farthest block of a world ends from where "
        "the default settings leave it (median / p90 over worlds), beside the float32 noise "
        "floor (`noise`: the defaults, the settled blocks moved by 1e-6 m).",
        "",
        "| variant | decision | steps/s | speed vs default | deepest contact | block end "
        "vs default (mm) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, r in v.items():
        d = r.get("block_diff_mm")
        if not r.get("finite", True):
            end = "diverged: positions not finite"
        else:
            end = "-" if d is None else f"{d['median']:.2f} / {d['p90']:.2f}"
        # Strict JSON holds a diverged run's NaN depth as null.
        deep = "-" if r.get("deepest_m") is None else f"{-r['deepest_m'] * 1e3:.2f} mm"
        out.append(
            f"| {name} | {_t(r['median_s'])} | {_num(r['steps_per_s'])} | "
            f"{base / r['median_s']:.2f}x | {deep} | {end} |"
        )
    return out


def _runs(res: dict) -> list[str]:
    """The runs stage's table: R runs' updates and acting, vmapped, mapped and one at a time."""
    st = res["stages"].get("runs")
    if not st or "update_vmap" not in st:
        return []
    r, device = st["runs"], res["runs"][st["run"]]["device"]
    out = [
        "",
        f"### Several training runs in one program ({r} runs, {device})",
        "",
        f"One TD3 update of each run on a minibatch of {st['batch']} 84x84 images, and acting "
        f"on {st['images']} images a run: vmapped over the runs (`td3.make_train_runs`), "
        "`lax.map` over them, and one run's time times R; largest difference between the "
        "vmapped and mapped results (critics' parameters, actions).",
        "",
        "| what | vmap over runs | lax.map over runs | one run x R | largest difference |",
        "| --- | --- | --- | --- | --- |",
    ]
    for what in ("update", "act"):
        out.append(
            f"| {what} | {_t(_med(st[f'{what}_vmap']))} | {_t(_med(st[f'{what}_map']))} | "
            f"{_t(_med(st[f'{what}_one']) * r)} | {st[f'{what}_max_diff']:.1e} |"
        )
    return out


def _memory(res: dict) -> list[str]:
    L, seen = [], set()
    for _stage, key, info in compile_rows(res):
        b = info.get("bytes")
        n = info.get("worlds")
        name = key.split("@")[0].split("[")[0]
        if not b or not n or key in seen or name not in ("physics", "env_step", "train_interval"):
            continue
        seen.add(key)
        L.append(f"| {key} | {_mb(b['total'] / n)} | {_mb(b['temp'] / n)} |")
    peaks = [
        (s, d["peak_bytes_in_use"], d.get("peak_worlds"))
        for s, d in res["stages"].items()
        if d.get("peak_bytes_in_use")
    ]
    if not L and not peaks:
        return []
    out = ["", "### Accelerator memory per world", ""]
    if L:
        out += [
            "Compiled footprint of one call (arguments + outputs + temporaries, aliased "
            "buffers once), per world:",
            "",
            "| function@worlds | per world | of which temporaries |",
            "| --- | --- | --- |",
            *L,
        ]
    if peaks:
        parts = [
            f"{s} {_mb(p)}" + (f" ({_mb(p / w)} per world at {w})" if w else "")
            for s, p, w in peaks
        ]
        out += [
            "",
            "Process peak (`memory_stats()['peak_bytes_in_use']`; cumulative over a call, so "
            "it includes the stages before it in the same call) after: " + "; ".join(parts) + ".",
        ]
    else:
        out += ["", "Process peak: n/a (no `memory_stats` on this device)."]
    return out


def _mb(b: float) -> str:
    return f"{b / 2**20:.2f} MB" if b < 2**30 else f"{b / 2**30:.2f} GB"


def _compiles(res: dict) -> list[str]:
    cr = compile_rows(res)
    if not cr:
        return []
    out = [
        "",
        "### Compile time",
        "",
        "| stage | function@batch | lower | compile | note |",
        "| --- | --- | --- | --- | --- |",
    ]
    for stage, key, info in cr:
        note = "persistent cache hit" if info.get("cache_hit") else ""
        out.append(
            f"| {stage} | {key} | {info['lower_s']:.1f} s | {info['compile_s']:.1f} s | {note} |"
        )
    per: dict[str, float] = {}
    for stage, _, i in cr:
        per[stage] = per.get(stage, 0.0) + i["compile_s"] + i["lower_s"]
    out += [
        "",
        "Lowering + compiling per stage: "
        + ", ".join(f"{k} {v:.0f} s" for k, v in per.items())
        + f"; total {sum(per.values()):.0f} s (a function compiled in an earlier stage of the "
        "same call is not compiled again).",
    ]
    return out


def write_markdown(path: pathlib.Path, block: str) -> None:
    """Put `block` between the BEGIN / END markers of `path`, keeping everything outside them;
    a file without markers gets them appended, a missing file is created."""
    text = path.read_text() if path.exists() else "# Performance\n"
    body = f"{BEGIN}\n{block.rstrip()}\n{END}"
    if BEGIN in text and END in text and text.index(BEGIN) < text.index(END):
        head, rest = text.split(BEGIN, 1)
        tail = rest.split(END, 1)[1]
        text = head + body + tail
    else:
        text = text.rstrip() + "\n\n" + body + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


# ---------------------------------------------------------------------------------------------
# Plot


BASELINE_CURVES = ("MuJoCo C physics, all threads", "CPU pipeline decision, all cores")
"""Curves of CPU baselines: measured at one size and throughput-bound, drawn flat."""


def series(res: dict) -> dict[str, list[tuple[float, float]]]:
    """Cost per world and decision (s) against worlds, per curve (points sorted by worlds).
    The CPU baselines (BASELINE_CURVES), rates of all cores, are flat over the plotted range."""
    S = res["stages"]
    out: dict[str, list[tuple[float, float]]] = {}

    def curve(name, pts):
        if pts:
            out[name] = sorted(pts)

    def per_world(stage, cost):
        return [(n, cost(v) / n) for n, v in _by_worlds(S.get(stage, {}).get("worlds", {}))]

    t = S.get("train", {})
    p = S.get("physics", {})

    def by_backend(stage, name, cost):
        each = _each(S.get(stage, {}), stage)
        return [(n, cost(bk) / n) for n, _, bk in each if bk["_name"] == name]

    spi = t.get("steps_per_interval", 1)
    for name, engine in (("jax", "MJX"), ("warp", "MuJoCo Warp")):
        curve(f"env decision ({engine})", by_backend("env", name, _med))
        curve(f"physics, one push ({engine})", by_backend("physics", name, _med))
    curve("render 288 + 84", per_world("depth", lambda v: _med(v["r288"]) + _med(v["r84"])))
    curve("grasp detect", per_world("detect", _med))
    for name in BACKENDS:
        pts = by_backend("train", name, lambda bk: bk["interval_s"] / spi)
        curve("training, per decision" + ("" if name == "jax" else " (MuJoCo Warp)"), pts)
    curve(
        "CleanRL structure, per decision", per_world("cleanrl", lambda v: v["wall_s"] / v["steps"])
    )
    xs = sorted({n for pts in out.values() for n, _ in pts})
    if xs:
        span = (xs[0] / 1.3, xs[-1] * 1.3)
        if p.get("c"):
            c = p["steps"] / p["c"]["steps_per_s"]
            out[BASELINE_CURVES[0]] = [(span[0], c), (span[1], c)]
        cpu = S.get("env", {}).get("cpu")
        if cpu:
            c = 1 / cpu["decisions_per_s"]
            out[BASELINE_CURVES[1]] = [(span[0], c), (span[1], c)]
    return out


def plot(res: dict, path: pathlib.Path) -> bool:
    """Write the cost-per-world plot to `path` (PNG); False when there is nothing to plot."""
    data = series(res)
    if not data:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.8), dpi=110)
    for name, pts in data.items():
        xs, ys = zip(*pts, strict=True)
        style = "--" if name in BASELINE_CURVES else "-o"
        ax.plot(xs, [y * 1e6 for y in ys], style, label=name, lw=1.5, ms=4)
    devices = sorted({res["runs"][r]["device"] for r in used_runs(res)})
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("worlds (batch)")
    ax.set_ylabel("cost per world and decision (us)")
    quick = " (--quick)" if res.get("quick") else ""
    ax.set_title(f"mjx_clutter bench/run.py, {' / '.join(devices)}{quick}")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return True
