"""Collate a sweep: one table of its finished jobs' evaluations, per job and over the jobs.

    python -m recipes.shoelace.collate runs/sweeps/quick [--out DIR] [--n-boot 10000]

A sweep folder holds one run directory per job (a Hydra multirun of the pipeline: docs/sweeps.md); a
job is *finished* when its ``evaluate`` stage is done. For each finished job this reads
``evaluate/results.json`` and the per-(variant, seed, noise) evaluation files it names, the job's
overrides (``.hydra/overrides.yaml``; for a run made without Hydra, the command its
``evaluate/done.json`` records) and its config (the fingerprint in the ``done.json`` of its last
finished stage: every config section that stage depends on); where the job steered, also
``steer/final.json`` (the steered policy's evaluation: a ``steered`` column at ε = 0). It writes ``collate.md`` and ``collate.json`` (atomically) into
the sweep folder, or ``--out``:

* per job: its overrides (the swept ones as table columns) and, per variant and evaluation pass, the
  success and threaded rates over its training seeds and layouts;
* per variant and pass, over the jobs: the mean of the jobs' rates and a 95% bootstrap interval
  (:func:`recipes.shoelace.stats.bootstrap_ci`: resample the jobs, then the layouts, when every job
  was evaluated on the same layouts; resample the jobs' rates otherwise).

``collate.json``::

    {"sweep": dir, "swept": [key, ...], "common_overrides": [...], "noise": [...], "variants": [...],
     "jobs": [{"job": name, "dir": path, "overrides": [...], "swept": {key: value}, "seeds": [...],
               "episodes": n, "rates": {noise: {variant: {"success": r, "threaded": r}}}}],
     "aggregate": {noise: {variant: {"jobs": k, "ci_over": "jobs and layouts" | "jobs",
                                     "success": {"mean": m, "ci95": [lo, hi]}, "threaded": {...}}}},
     "unfinished": [{"job": name, "dir": path, "done": [stage, ...]}]}

Refused, naming the folder or the job: a sweep with no finished job; jobs whose configs differ in a
key that no swept override explains (a job made by another command, or before a config change;
compared on every key of the config sections of the stages both jobs finished, a key a job's
fingerprint leaves out read as the value it leaves out, ``rundir._ADDED_AT_DEFAULT``: the value runs made
before the key was added had). A swept key ``k`` explains the fingerprint keys ``k`` and ``k.*``; a swept config group (``preset``,
``model``, ...) may set any key, so it explains all of them.
"""
from __future__ import annotations

import argparse
import json
import shlex
from pathlib import Path

import numpy as np

from recipes.shoelace import stats
from recipes.shoelace.config import CONF_DIR, STAGES
from recipes.shoelace.rundir import flat_keys, recorded_value, stage_sections
from torchrl_grrl.io import write_json_atomic, write_text_atomic

#: the per-episode flags tabulated: the task's success and its first hard step
METRICS = ("success", "threaded")
#: overrides that name a job's folder, not what it computes
_IDENTITY = {"run.root", "run.name"}
NOISE_NAMES = {"zero": "ε = 0", "sample": "sampled ε"}
#: the column of the steered policy (``steer/final.json``, ε = 0: its predicted noise), where a job ran steer
STEERED = "steered"


class CollateError(ValueError):
    """The sweep folder cannot be collated; the message names the folder or the job."""


# ----------------------------------------------------------------------------- reading the jobs
def _job_dirs(sweep: Path) -> list[Path]:
    """Every run directory under ``sweep``: a Hydra job folder, or a folder with a finished stage."""
    found = {p.parent.parent for p in sweep.rglob("overrides.yaml") if p.parent.name == ".hydra"}
    found |= {p.parent.parent for p in sweep.rglob("done.json") if p.parent.name in STAGES}

    def key(p: Path):  # numeric job folders in numeric order
        return [(0, int(s), "") if s.isdigit() else (1, 0, s) for s in p.relative_to(sweep).parts]

    return sorted(found, key=key)


def _overrides(job: Path) -> list[str]:
    hydra = job / ".hydra" / "overrides.yaml"
    if hydra.is_file():
        import yaml

        return [str(o) for o in (yaml.safe_load(hydra.read_text()) or [])]
    command = json.loads((job / "evaluate" / "done.json").read_text()).get("command", "")
    return shlex.split(command)[3:]  # after "python -m recipes.shoelace.<module>"


def _override_items(overrides: list[str]) -> dict:
    """``{key: value}`` of ``key=value`` overrides (``+key``, ``++key``: the key; ``~key``: deleted)."""
    out = {}
    for o in overrides:
        key, _, value = o.partition("=")
        key = key.lstrip("+")
        if key.startswith("~"):
            key, value = key[1:], None
        out[key.split("@")[0]] = value
    return {k: v for k, v in out.items() if k not in _IDENTITY}


def _records(job: Path, results: dict, variant: str, noise: str) -> list[list[dict]]:
    """Per training seed, the episode records of ``variant``'s ``noise`` pass."""
    seeds = results["policies"][variant]["seeds"]
    out = []
    for s in results["seeds"]:
        entry = seeds[str(s)]["noise"].get(noise)
        if entry is None:
            raise CollateError(f"collate: job {job} has no {noise!r} evaluation of {variant} seed {s} in "
                               f"evaluate/results.json.")
        path = job / entry["file"]
        if not path.is_file():
            raise CollateError(f"collate: job {job}: {path} (named by evaluate/results.json) is missing.")
        out.append(json.loads(path.read_text())["episodes"])
    return out


def _outcomes(recs: list[list[dict]]) -> dict:
    """``[seeds, layouts]`` arrays of every metric, and the layouts (their env seeds, in layout order)."""
    layouts = tuple(r.get("env_seed", r.get("layout")) for r in sorted(recs[0], key=lambda r: int(r.get("layout", 0))))
    return {"layouts": layouts, **{m: stats.success_matrix(recs, key=m) for m in METRICS}}


def read_job(job: Path, sweep: Path) -> dict:
    """One finished job: its overrides, config fingerprint and per-(noise, variant) outcome arrays."""
    results = json.loads((job / "evaluate" / "results.json").read_text())
    last = [s for s in STAGES if (job / s / "done.json").is_file()][-1]  # its fingerprint holds the earlier ones
    done = json.loads((job / last / "done.json").read_text())
    overrides = _overrides(job)
    passes = {}
    for noise in results["noise"]:
        for variant in results["policies"]:
            recs = _records(job, results, variant, noise)
            passes.setdefault(noise, {})[variant] = _outcomes(recs)
    final = job / "steer" / "final.json"
    if (job / "steer" / "done.json").is_file() and final.is_file():  # the steered policy's own evaluation (ε = 0)
        passes.setdefault("zero", {})[STEERED] = _outcomes([json.loads(final.read_text())["episodes"]])
    return {"job": str(job.relative_to(sweep)) or ".", "dir": str(job), "overrides": overrides,
            "items": _override_items(overrides), "config": flat_keys(done.get("config", {})), "last_stage": last,
            "seeds": list(results["seeds"]), "episodes": int(results["episodes"]), "noise": list(results["noise"]),
            "variants": list(results["policies"]) + ([STEERED] if STEERED in passes.get("zero", {}) else []),
            "passes": passes}


# ----------------------------------------------------------------------------- checking and pooling
def _groups() -> set[str]:
    return {p.name for p in Path(CONF_DIR).iterdir() if p.is_dir()}


def swept_keys(jobs: list[dict]) -> list[str]:
    """The override keys whose values differ between the jobs (a key some job lacks counts as differing)."""
    keys = sorted({k for j in jobs for k in j["items"]})
    return [k for k in keys if len({repr(j["items"].get(k, "<unset>")) for j in jobs}) > 1]


#: a key a job's fingerprint lacks, with no recorded old default (shown as such)
_MISSING = "<not recorded>"


def _recorded(config: dict, key: str):
    """``key``'s value in a job's flat fingerprint; a key it leaves out, the value it leaves out (a field added
    later, at the value the runs made before had: ``rundir._ADDED_AT_DEFAULT``)."""
    return recorded_value(config, key, _MISSING)


def _compared_keys(a: dict, b: dict) -> list[str]:
    """The fingerprint keys of jobs ``a`` and ``b`` to compare: every key either holds in the config sections of
    the stages both finished (a stage one job did not run has nothing to compare)."""
    last = min(STAGES.index(a["last_stage"]), STAGES.index(b["last_stage"]))
    sections = stage_sections(STAGES[last])
    return sorted(k for k in set(a["config"]) | set(b["config"]) if any(k == s or k.startswith(s + ".") for s in sections))


def check_configs(jobs: list[dict], swept: list[str], sweep: Path) -> None:
    """Refuse jobs whose configs differ in a key that no swept override explains.

    Every pair is compared (on the stages both finished): against the first job alone, two later jobs
    that ran a stage the first did not would never have been compared on its keys."""
    if any(k in _groups() for k in swept):
        return  # a config group may set any key
    for i, ref in enumerate(jobs):
        for job in jobs[i + 1:]:
            _check_pair(ref, job, swept, sweep)


def _check_pair(ref: dict, job: dict, swept: list[str], sweep: Path) -> None:
    """Refuse ``job`` where its config and ``ref``'s differ in an unswept key of the stages both finished."""
    old, new = ref["config"], job["config"]
    bad = [k for k in _compared_keys(ref, job) if _recorded(old, k) != _recorded(new, k)
           and not any(k == s or k.startswith(s + ".") for s in swept)]
    if bad:
        diff = "; ".join(f"{k}: {_recorded(old, k)!r} in job {ref['job']}, {_recorded(new, k)!r} in job "
                         f"{job['job']}" for k in bad[:6])
        raise CollateError(
            f"collate: the jobs of {sweep} differ in config keys that no swept override explains ({diff}); "
            f"swept: {swept or 'nothing'}. Job {job['job']} ({job['dir']}) was made by another command or "
            f"config: collate it apart, or move it out of the sweep folder.")


def aggregate(jobs: list[dict], noise: str, variant: str, *, n_boot: int, seed: int) -> dict | None:
    """Mean over the jobs of ``variant``'s ``noise`` rates and a 95% bootstrap interval."""
    have = [j["passes"][noise][variant] for j in jobs if variant in j["passes"].get(noise, {})]
    if not have:
        return None
    same = len({p["layouts"] for p in have}) == 1
    out = {"jobs": len(have), "ci_over": "jobs and layouts" if same else "jobs"}
    for m in METRICS:
        # a job's row: per layout, the success averaged over its training seeds (its rate, where layouts differ)
        rows = np.stack([p[m].mean(axis=0) for p in have]) if same else np.array([[p[m].mean()] for p in have])
        lo, hi = stats.bootstrap_ci(rows, n_boot=n_boot, seed=seed)
        out[m] = {"mean": float(rows.mean()), "ci95": [lo, hi]}
    return out


def collate(sweep, *, n_boot: int = 10_000, seed: int = 0) -> dict:
    """The collation of ``sweep`` (see the module doc); writes nothing."""
    sweep = Path(sweep)
    if not sweep.is_dir():
        raise CollateError(f"collate: {sweep} is not a folder.")
    dirs = _job_dirs(sweep)
    finished = [d for d in dirs if (d / "evaluate" / "done.json").is_file() and (d / "evaluate" / "results.json").is_file()]
    unfinished = [{"job": str(d.relative_to(sweep)) or ".", "dir": str(d),
                   "done": [s for s in STAGES if (d / s / "done.json").is_file()]} for d in dirs if d not in finished]
    if not finished:
        what = f"{len(unfinished)} unfinished job(s)" if unfinished else "no run directories"
        raise CollateError(f"collate: no finished job in {sweep} (no <job>/evaluate/done.json; found {what}).")
    jobs = [read_job(d, sweep) for d in finished]
    swept = swept_keys(jobs)
    check_configs(jobs, swept, sweep)
    noise = [n for n in dict.fromkeys(x for j in jobs for x in j["noise"])]
    variants = [v for v in dict.fromkeys(x for j in jobs for x in j["variants"])]
    common = [o for o in jobs[0]["overrides"] if all(o in j["overrides"] for j in jobs)
              and o.partition("=")[0] not in _IDENTITY]
    out_jobs = [{"job": j["job"], "dir": j["dir"], "overrides": j["overrides"],
                 "swept": {k: j["items"].get(k) for k in swept}, "seeds": j["seeds"], "episodes": j["episodes"],
                 "rates": {n: {v: {m: float(p[m].mean()) for m in METRICS} for v, p in j["passes"][n].items()}
                           for n in j["noise"]}} for j in jobs]
    agg = {n: {v: a for v in variants if (a := aggregate(jobs, n, v, n_boot=n_boot, seed=seed)) is not None}
           for n in noise}
    return {"sweep": str(sweep), "swept": swept, "common_overrides": common, "noise": noise, "variants": variants,
            "jobs": out_jobs, "aggregate": agg, "unfinished": unfinished}


# ----------------------------------------------------------------------------- the table
def _pct(x) -> str:
    return f"{100 * x:.0f}"


def markdown(c: dict) -> str:
    L = [f"# Sweep `{c['sweep']}`: {len(c['jobs'])} finished job(s)\n"]
    L.append(f"Swept: {', '.join(f'`{k}`' for k in c['swept']) or 'nothing (the jobs differ in no override)'}. "
             f"Common overrides: `{' '.join(c['common_overrides']) or 'none'}`.  ")
    episodes = sorted({j["episodes"] for j in c["jobs"]})
    L.append(f"Each cell: success / threaded (%) over the job's training seeds and its {', '.join(map(str, episodes))} "
             f"evaluation layouts; over the jobs, the mean of their rates and a 95% bootstrap interval "
             f"(resampling the jobs, then the layouts where every job had the same ones).\n")
    for n in c["noise"]:
        L.append(f"## {NOISE_NAMES.get(n, n)} (`{n}`)\n")
        L.append("| job | " + "".join(f"{k} | " for k in c["swept"]) + " | ".join(c["variants"]) + " |")
        L.append("|---|" + "---|" * (len(c["swept"]) + len(c["variants"])))
        for j in c["jobs"]:
            cells = []
            for v in c["variants"]:
                r = j["rates"].get(n, {}).get(v)
                cells.append(f"{_pct(r['success'])} / {_pct(r['threaded'])}" if r else "—")
            swept = "".join("(default) | " if j["swept"][k] is None else f"`{j['swept'][k]}` | " for k in c["swept"])
            L.append(f"| {j['job']} | " + swept + " | ".join(cells) + " |")
        pad = " | " * len(c["swept"])
        aggs = [c["aggregate"][n].get(v) for v in c["variants"]]
        k = max((a["jobs"] for a in aggs if a), default=0)
        L.append(f"| **mean over {k} jobs**{pad} | " + " | ".join(
            f"**{_pct(a['success']['mean'])} / {_pct(a['threaded']['mean'])}**" if a else "—" for a in aggs) + " |")
        L.append(f"| 95% CI{pad} | " + " | ".join(
            "{}-{} / {}-{}".format(*map(_pct, a["success"]["ci95"] + a["threaded"]["ci95"])) if a else "—"
            for a in aggs) + " |")
        L.append("")
    if c["unfinished"]:
        L.append("Not finished, left out: " + "; ".join(
            f"`{u['job']}` (done: {', '.join(u['done']) or 'nothing'})" for u in c["unfinished"]) + ".\n")
    return "\n".join(L)


def write(c: dict, out: Path) -> tuple[Path, Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return write_text_atomic(out / "collate.md", markdown(c)), write_json_atomic(out / "collate.json", c)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m recipes.shoelace.collate", description=__doc__.split("\n")[0])
    ap.add_argument("sweep", help="the sweep folder (a multirun's hydra.sweep.dir, e.g. runs/sweeps/quick)")
    ap.add_argument("--out", default=None, help="folder for collate.md / collate.json (default: the sweep folder)")
    ap.add_argument("--n-boot", type=int, default=10_000, help="bootstrap resamples")
    args = ap.parse_args(argv)
    try:
        c = collate(args.sweep, n_boot=args.n_boot)
    except CollateError as err:
        raise SystemExit(str(err)) from None
    md, js = write(c, args.out or args.sweep)
    print(f"[collate] {len(c['jobs'])} job(s), swept {c['swept'] or 'nothing'} -> {md}, {js}", flush=True)
    return c


if __name__ == "__main__":
    main()
