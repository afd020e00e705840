"""Component benchmarks on dm-control suite tasks (issue #18).

    python -m benchmarks.dmc --budget small|full [--tasks a,b] [--seeds k] [--rows filter,bc,mirror]
                             [--results DIR | --docs]

Runs, per task and seed, the rows asked for (see :mod:`benchmarks.dmc.rows`), writes one result
file per (task, row, seed) atomically (a rerun skips those already there, so an interrupted run
resumes and a run can go task by task), then the summary (mean and 95% CI over seeds) as
``results.md`` and ``results.json`` next to them, and ends with one JSON line. With ``--docs``, a
budget's whole benchmark (its default tasks, every row, all its seeds) also writes
``docs/benchmarks/dmc/<budget>.json`` (e.g. ``full.json``), the file the README quotes. Rows not run
(steering) are ``null`` in the JSON and "not run" in the markdown.

Results go to ``~/.cache/torchrl-grrl/benchmarks-dmc/<budget>`` unless ``--results`` names a
directory; ``--docs`` writes them under ``docs/benchmarks/dmc/<budget>`` of this checkout. The
generated datasets always stay in the cache directory (they are a function of the task and seed).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.dmc.tasks import TASKS

ROWS = ("filter", "bc", "mirror", "steer", "dropin", "qchunk")
BUDGET_NAMES = ("small", "full", "tiny")  # tiny: a seconds-long smoke of the schema (tests)
#: the tasks a budget runs when ``--tasks`` is not given (default: all of them). The full budget's
#: four fit its 3 h on two cores (a unit is ~15-17 min on one core); point_mass-hard, the one task
#: without a mirror map, runs there on request (``--tasks point_mass-hard``).
DEFAULT_TASKS = {"full": ("point_mass-easy", "reacher-easy", "cartpole-swingup_sparse", "reacher-hard")}


def available_cpus() -> int:
    """The CPUs this process may run on (its affinity mask where the OS has one)."""
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


class InputError(ValueError):
    """Bad command-line input, reported as one line before any work."""


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m benchmarks.dmc", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--budget", required=True, help="small (3 seeds, smoke-level, <= 30 min) | full (5 seeds) | tiny (tests)")
    p.add_argument("--tasks", default=None, help=f"comma-separated subset of: {', '.join(TASKS)} (default: all; "
                   f"--budget full: {', '.join(DEFAULT_TASKS['full'])})")
    p.add_argument("--seeds", type=int, default=None, help="seeds per task (default: the budget's)")
    p.add_argument("--rows", default=None, help=f"comma-separated subset of: {', '.join(ROWS)} (default: all; "
                   "'mirror' skips the tasks without a mirror map unless they are named in --tasks)")
    p.add_argument("--results", default=None, help="directory of the per-seed results and the summary")
    p.add_argument("--docs", action="store_true", help="write the results under docs/benchmarks/dmc/<budget>")
    p.add_argument("--cache", default=None, help="where the generated datasets go (default: ~/.cache/torchrl-grrl/benchmarks-dmc)")
    p.add_argument("--critic", default="paper", help="row 1's distributional-critic setting: paper (TD3 target "
                   "actor, min of the ensemble) | sarsa_mean (the data's next chunk, the members' mixture) | "
                   "sarsa_mean_mc (the same after a Monte-Carlo warm start) | mc (Monte-Carlo regression only, demos only) | "
                   "mc_hindsight (the same with the hindsight failures); rows 2 and 3 read its filter")
    p.add_argument("--jobs", type=int, default=None, help="(task, seed) units run in parallel processes, one torch "
                   f"thread each (default: the CPUs this process may use, here {available_cpus()})")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p.parse_args(argv)


def validate(args) -> tuple[list[str], list[str], int]:
    """``(tasks, rows, seeds)``, or :class:`InputError` naming the first problem."""
    if args.budget not in BUDGET_NAMES:
        raise InputError(f"unknown budget {args.budget!r}; choose one of: small, full")
    if args.tasks is None:
        tasks = [t for t in TASKS if t in DEFAULT_TASKS.get(args.budget, TASKS)]
    else:
        tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    if not tasks:
        raise InputError("--tasks is empty")
    unknown = [t for t in tasks if t not in TASKS]
    if unknown:
        raise InputError(f"unknown task {unknown[0]!r}; known tasks: {', '.join(TASKS)}")
    explicit_rows = args.rows is not None
    rows = list(ROWS) if not explicit_rows else [r.strip() for r in args.rows.split(",") if r.strip()]
    bad = [r for r in rows if r not in ROWS]
    if bad or not rows:
        raise InputError(f"unknown row {bad[0] if bad else args.rows!r}; rows: {', '.join(ROWS)}")
    # asked of a named task without a mirror map: an error; over the default task list the row skips them
    if explicit_rows and args.tasks is not None and "mirror" in rows:
        no_mirror = [t for t in tasks if not TASKS[t].has_mirror]
        if no_mirror:
            raise InputError(f"the mirror row needs a mirror map, which task {no_mirror[0]!r} does not publish")
    if "bc" in rows or "mirror" in rows:
        rows = ["filter", *[r for r in rows if r != "filter"]]  # both read row 1's filter
    from benchmarks.dmc.rows import BUDGETS

    seeds = BUDGETS[args.budget].seeds if args.seeds is None else args.seeds
    if seeds < 1:
        raise InputError(f"--seeds must be at least 1, got {seeds}")
    from benchmarks.dmc.rows import CRITIC_CONFIGS

    if args.critic not in CRITIC_CONFIGS:
        raise InputError(f"unknown critic setting {args.critic!r}; choose one of: {', '.join(CRITIC_CONFIGS)}")
    if args.jobs is None:
        args.jobs = available_cpus()
    if args.jobs < 1:
        raise InputError(f"--jobs must be at least 1, got {args.jobs}")
    return tasks, [r for r in ROWS if r in rows], seeds


def complete_run(args, tasks, rows, seeds: int) -> bool:
    """Whether an invocation is its budget's whole benchmark: every default task, every row, at least
    the budget's seeds, the paper's critic setting."""
    from benchmarks.dmc.rows import BUDGETS

    wanted = [t for t in TASKS if t in DEFAULT_TASKS.get(args.budget, TASKS)]
    return (set(wanted) <= set(tasks) and list(rows) == list(ROWS) and seeds >= BUDGETS[args.budget].seeds
            and args.critic == "paper")


def ci95(values) -> dict | None:
    """Mean and the half-width of Student's 95% interval over seeds (0 for a single seed)."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return None
    if v.size == 1:
        return {"mean": float(v[0]), "ci95": None, "n": 1}
    from scipy.stats import t

    half = float(t.ppf(0.975, v.size - 1) * v.std(ddof=1) / np.sqrt(v.size))
    return {"mean": float(v.mean()), "ci95": half, "n": int(v.size)}


def _fmt(stat, pct=False) -> str:
    if stat is None:
        return "not run"
    k = 100.0 if pct else 1.0
    m = f"{k * stat['mean']:.0f}" if pct else f"{stat['mean']:.3f}"
    if stat["ci95"] is None:
        return m + " (1 seed)"
    return m + (f" ± {k * stat['ci95']:.0f}" if pct else f" ± {stat['ci95']:.3f}")


def summarise(results: dict, tasks, seeds: int, budget: str, wall_s: float,
              compute_s: float | None = None) -> tuple[dict, dict, str]:
    """``(headline JSON, full summary, markdown)`` from ``results[task][row][seed]``."""
    from benchmarks.dmc.rows import MIRROR_FRACTIONS, PROGRESS_MODELS
    from benchmarks.dmc.steer import STEER_AGENTS

    def per_seed(task, row, fn):
        vals = [fn(r) for r in results.get(task, {}).get(row, {}).values()]
        return ci95(vals) if vals else None

    summary = {}
    for task in tasks:
        s = summary[task] = {}
        for metric in ("auroc", "f1", "spearman"):
            s[metric] = {m: per_seed(task, "filter", lambda r, m=m, k=metric: r[k][m]) for m in PROGRESS_MODELS}
        s["overestimation"] = {m: per_seed(task, "filter", lambda r, m=m: r["overestimation"][m])
                               for m in ("distributional", "scalar")}
        s["demo_success"] = per_seed(task, "filter", lambda r: r["demo_success"])
        for k in ("bc_success", "filtered_success", "filtered_minus_bc"):
            s[k] = per_seed(task, "bc", lambda r, k=k: r[k])
        for f in MIRROR_FRACTIONS:
            pct = int(round(100 * f))
            for k in (f"plain_{pct}pct", f"mirror_{pct}pct", f"gain_{pct}pct"):
                s[k] = per_seed(task, "mirror", lambda r, k=k: r[k])
        for k in ("torchrl_td3bc_success", "categorical_h1_success", "categorical_minus_torchrl",
                  "torchrl_td3bc_ms_per_update", "categorical_h1_ms_per_update"):
            s[k] = per_seed(task, "dropin", lambda r, k=k: r[k])
        for k in ("h1_success", "chunked_success", "chunked_minus_h1"):
            s[k] = per_seed(task, "qchunk", lambda r, k=k: r[k])
        s["steer_start"] = per_seed(task, "steer", lambda r: r["bc_success"])
        s["steer_final"] = {a: per_seed(task, "steer", lambda r, a=a: r["final"][a]) for a in STEER_AGENTS}
        s["steer_curve"] = _mean_curves(results.get(task, {}).get("steer", {}))

    def mean(stat):
        return None if stat is None else round(stat["mean"], 4)

    headline = {
        "tasks": list(tasks),
        "filter_auroc": {t: ({m: mean(summary[t]["auroc"][m]) for m in PROGRESS_MODELS}
                             if summary[t]["auroc"]["distributional"] is not None else None) for t in tasks},
        "filtered_minus_bc": {t: mean(summary[t]["filtered_minus_bc"]) for t in tasks},
        "mirror_gain_25pct": {t: mean(summary[t]["gain_25pct"]) for t in tasks},
        "steer_success": {t: ({a: mean(summary[t]["steer_final"][a]) for a in STEER_AGENTS}
                              if summary[t]["steer_start"] is not None else None) for t in tasks},
        "bc_success": {t: mean(summary[t]["bc_success"]) for t in tasks},
        "seeds": seeds,
        "budget": budget,
    }
    lines = [f"# dm-control component benchmarks (`--budget {budget}`, {seeds} seed(s))", "",
             f"Mean ± 95% CI (Student t over seeds). Wall time of this invocation: {wall_s / 60:.1f} min"
             + ("" if compute_s is None else f"; sum of the per-(task, row, seed) wall times of the results "
                f"(resumed ones included): {compute_s / 60:.1f} min") + ".", "",
             "## 1. Progress / filter quality (δ-drop filter vs failed-attempt labels)", "",
             "| task | demo success | AUROC dist. | AUROC scalar | AUROC regr. | F1 dist. | F1 scalar | F1 regr. "
             "| ρ Spearman dist. | scalar | regr. | over-est. dist. | over-est. scalar |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for t in tasks:
        s = summary[t]
        cells = [_fmt(s["demo_success"], pct=True)]
        cells += [_fmt(s["auroc"][m]) for m in PROGRESS_MODELS] + [_fmt(s["f1"][m]) for m in PROGRESS_MODELS]
        cells += [_fmt(s["spearman"][m]) for m in PROGRESS_MODELS]
        cells += [_fmt(s["overestimation"][m]) for m in ("distributional", "scalar")]
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    lines += ["", "## 2. Filtered BC vs BC (flow-matching chunk policy; success %)", "",
              "| task | BC | filtered BC | filtered − BC |", "|---|---|---|---|"]
    for t in tasks:
        s = summary[t]
        lines.append(f"| {t} | {_fmt(s['bc_success'], True)} | {_fmt(s['filtered_success'], True)} | "
                     f"{_fmt(s['filtered_minus_bc'], True)} |")
    lines += ["", "## 3. Mirror augmentation (filtered BC on a fraction of the demos; success %)", "",
              "| task | 25% | 25% + mirror | 50% | 50% + mirror | 100% | 100% + mirror | gain at 25% |",
              "|---|---|---|---|---|---|---|---|"]
    for t in tasks:
        s = summary[t]
        lines.append(f"| {t} | " + " | ".join(_fmt(s[k], True) for k in (
            "plain_25pct", "mirror_25pct", "plain_50pct", "mirror_50pct", "plain_100pct", "mirror_100pct",
            "gain_25pct")) + " |")
    lines += ["", "## 4. Steering from the BC policy (success % at the end of equal env-step budgets)", "",
              "| task | env steps | BC (start) | GR-RL steering | DSRL-style (N(0, I) only) | TD3 (actions) | SAC (actions) |",
              "|---|---|---|---|---|---|---|"]
    for t in tasks:
        s = summary[t]
        frames = s["steer_curve"]["grrl"][-1][0] if s["steer_curve"] else "-"
        lines.append(f"| {t} | {frames} | {_fmt(s['steer_start'], True)} | "
                     + " | ".join(_fmt(s["steer_final"][a], True) for a in STEER_AGENTS) + " |")
    lines += ["", "## 5. Drop-in use from TorchRL (H = 1, stock TorchRL offline TD3+BC loop; success %, ms/update)", "",
              "| task | TorchRL TD3BCLoss | CategoricalTD3BCLoss H=1 | difference | ms/update TD3BCLoss | ms/update categorical |",
              "|---|---|---|---|---|---|"]
    for t in tasks:
        s = summary[t]
        lines.append(f"| {t} | {_fmt(s['torchrl_td3bc_success'], True)} | {_fmt(s['categorical_h1_success'], True)} | "
                     f"{_fmt(s['categorical_minus_torchrl'], True)} | {_fmt(s['torchrl_td3bc_ms_per_update'])} | "
                     f"{_fmt(s['categorical_h1_ms_per_update'])} |")
    lines += ["", "Offline Q-chunking (CategoricalTD3BCLoss, TD3+BC actor) with H > 1 vs H = 1 (success %):", "",
              "| task | H = 1 | H > 1 | difference |", "|---|---|---|---|"]
    for t in tasks:
        s = summary[t]
        lines.append(f"| {t} | {_fmt(s['h1_success'], True)} | {_fmt(s['chunked_success'], True)} | "
                     f"{_fmt(s['chunked_minus_h1'], True)} |")
    lines.append("")
    return headline, summary, "\n".join(lines)


def _mean_curves(per_seed: dict) -> dict | None:
    """``{agent: [[frames, mean success], ...]}`` over the seeds of row 4 (the checkpoints are the same)."""
    from benchmarks.dmc.steer import STEER_AGENTS

    if not per_seed:
        return None
    records = list(per_seed.values())
    return {a: [[pts[0][0], float(np.mean([p[1] for p in pts]))] for pts in zip(*(r["curves"][a] for r in records))]
            for a in STEER_AGENTS}


def plot_steer(summary: dict, tasks, path: Path) -> Path | None:
    """Row 4: success vs environment steps per task (mean over seeds), one line per agent."""
    tasks = [t for t in tasks if summary[t]["steer_curve"]]
    if not tasks:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchrl_grrl.io import savefig_atomic
    from benchmarks.dmc.steer import STEER_AGENTS

    fig, axes = plt.subplots(1, len(tasks), figsize=(3.6 * len(tasks), 3.2), squeeze=False)
    for ax, t in zip(axes[0], tasks):
        for a in STEER_AGENTS:
            pts = np.asarray(summary[t]["steer_curve"][a])
            ax.plot(pts[:, 0], pts[:, 1], marker="o", label=a)
        ax.set_title(t, fontsize=9)
        ax.set_xlabel("environment steps")
        ax.set_ylim(-0.02, 1.02)
    axes[0][0].set_ylabel("success")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=110)
    plt.close(fig)
    return path


def plot(summary: dict, tasks, path: Path) -> Path | None:
    """Bar chart of row 1 (AUROC per task and progress model, 95% CI) and row 2 (success of BC / filtered BC)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchrl_grrl.io import savefig_atomic
    from benchmarks.dmc.rows import PROGRESS_MODELS

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 3.8))
    x = np.arange(len(tasks))
    for j, (ax, series) in enumerate(((ax1, [(m, lambda s, m=m: s["auroc"][m]) for m in PROGRESS_MODELS]),
                                      (ax2, [("BC", lambda s: s["bc_success"]),
                                             ("filtered BC", lambda s: s["filtered_success"])]))):
        width = 0.8 / len(series)
        for i, (label, get) in enumerate(series):
            stats = [get(summary[t]) for t in tasks]
            mean = [np.nan if st is None else st["mean"] for st in stats]
            err = [0.0 if st is None or st["ci95"] is None else st["ci95"] for st in stats]
            ax.bar(x + (i - (len(series) - 1) / 2) * width, mean, width, yerr=err, capsize=3, label=label)
        ax.set_xticks(x, tasks, rotation=20, ha="right", fontsize=8)
        ax.set_ylim(0, 1)
        ax.legend(fontsize=8)
    ax1.set_title("row 1: filter AUROC vs failed-attempt labels")
    ax2.set_title("row 2: success")
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    args = parse(argv)
    try:
        tasks, rows, seeds = validate(args)
    except InputError as err:
        print(f"benchmarks.dmc: error: {err}", file=sys.stderr)
        return 2
    from torchrl_grrl.io import write_json_atomic, write_text_atomic
    from benchmarks.dmc import rows as R

    budget = R.BUDGETS[args.budget]
    if args.docs:
        out = Path(__file__).resolve().parents[2] / "docs" / "benchmarks" / "dmc" / args.budget
    elif args.results:
        out = Path(args.results)
    else:
        out = Path.home() / ".cache" / "torchrl-grrl" / "benchmarks-dmc" / args.budget
    if args.critic != "paper" and not args.results:  # another critic: its own results (rows 2, 3 read its filter)
        out = out.with_name(f"{out.name}-{args.critic}")
    cache = Path(args.cache) if args.cache else Path.home() / ".cache" / "torchrl-grrl" / "benchmarks-dmc" / "data"
    # row 1 writes its filter into the dataset, which rows 2 and 3 read: each critic setting its own copy
    cache = cache / (args.budget if args.critic == "paper" else f"{args.budget}-{args.critic}")
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(t, r, s) for t in tasks for s in range(seeds) for r in rows
            if not (r == "mirror" and not R.has_mirror(t))]
    for task, row, seed in jobs:  # a result of another budget configuration stops the run before any work
        path = out / task / row / f"seed{seed}.json"
        old = json.loads(path.read_text()) if path.is_file() else None
        if old is not None and (old.get("budget_config") != R.budget_json(budget)
                                or old.get("critic", "paper") != args.critic):
            print(f"benchmarks.dmc: error: {path} was made with another budget configuration or critic setting; "
                  "delete it or use another --results directory", file=sys.stderr)
            return 2
    units = {}
    for task, row, seed in jobs:  # one unit = the rows of one (task, seed), in order (row 1 feeds 2 and 3)
        units.setdefault((task, seed), []).append(row)
    from tqdm.auto import tqdm

    t0 = time.time()
    results: dict = {}
    total = sum(R.row_steps(r, budget) for _, r, _ in jobs)
    with tqdm(total=total, desc="dmc benchmark", unit="step", disable=args.no_progress, dynamic_ncols=True) as bar:
        workers = min(args.jobs, len(units))  # no idle processes; one unit runs here, with a per-step bar
        if workers <= 1:
            done = (((task, seed), R.run_unit(task, seed, unit_rows, args.budget, out, cache, bar, args.critic))
                    for (task, seed), unit_rows in units.items())
        else:
            import multiprocessing
            from concurrent.futures import as_completed, ProcessPoolExecutor

            pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))
            futures = {pool.submit(R.run_unit, task, seed, unit_rows, args.budget, out, cache, None, args.critic): (task, seed)
                       for (task, seed), unit_rows in units.items()}

            def finished():
                for fut in as_completed(futures):
                    task, seed = futures[fut]
                    bar.update(sum(R.row_steps(r, budget) for r in units[(task, seed)]))
                    bar.set_postfix_str(f"{task} seed {seed} done")
                    yield (task, seed), fut.result()
                pool.shutdown()

            done = finished()
        compute_s = 0.0
        for (task, seed), records in done:
            for row, record in records.items():
                results.setdefault(task, {}).setdefault(row, {})[seed] = record["result"]
                compute_s += record["wall_s"]
    wall = time.time() - t0
    headline, summary, md = summarise(results, tasks, seeds, args.budget, wall, compute_s)
    plot(summary, tasks, out / "rows_1_2.png")
    md += "\n![rows 1 and 2](rows_1_2.png)\n"
    if plot_steer(summary, tasks, out / "row_4_steering.png") is not None:
        md += "\n![row 4](row_4_steering.png)\n"
    write_text_atomic(out / "results.md", md + "\n")
    record = {"headline": headline, "summary": summary, "wall_s": wall, "compute_s": compute_s}
    write_json_atomic(out / "results.json", record)
    if args.docs and complete_run(args, tasks, rows, seeds):
        # the complete benchmark of a budget (not one task of it) is also its headline file, e.g. full.json
        write_json_atomic(out.parent / f"{args.budget}.json", {**record, "tasks": tasks, "seeds": seeds})
    print(md)
    print(json.dumps(headline))
    return 0


if __name__ == "__main__":
    sys.exit(main())
