"""Compare evaluated rows of different runs on the same layouts: rates, intervals, paired tests.

    python -m recipes.shoelace.compare NAME=RUN_DIR[:VARIANT] NAME=RUN_DIR[:VARIANT] ... [--noise zero] [--out FILE]

A *row* is one variant's evaluation in one run directory (the folder holding ``evaluate/``, e.g.
``runs/study``): its ``evaluate/<variant>/seed_<s>_<noise>.json`` files, one per training seed
(``VARIANT`` defaults to ``all``). Rows of different runs -- another demonstrator, another number of
demos, another critic -- can be compared with the study's own statistics when they were evaluated
on the same layouts (the same ``evaluate.seed``, ``evaluate.episodes`` and task): per row the
success over seeds x layouts with its 95% bootstrap interval (:func:`recipes.shoelace.stats.bootstrap_ci`),
the per-seed rates and the stage rates; every row after the first against the first, paired over
layouts (:func:`~recipes.shoelace.stats.paired_test`) and at the seed level
(:func:`~recipes.shoelace.stats.seed_permutation_test`). Prints a markdown table; ``--out`` also
writes the figures as JSON (atomically)::

    {"noise": noise, "reference": name,
     "rows": {name: {"dir": path, "variant": v, "seeds": [s, ...], "episodes": n, "success": p,
                     "ci95": [lo, hi], "per_seed": [...], "stages": {stage: rate}}},
     "paired": {name: {"diff": d, "p": p, "nonzero": k, "method": m, "seed_p": p, "seed_min_p": p}}}

Refused, naming the row: a missing evaluation, a row evaluated on other layouts than the first
(another episode start for some layout index).
"""
from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from recipes.shoelace import stats
from torchrl_grrl.io import write_json_atomic

#: the per-episode stage flags, in task order (the last is the task's success)
STAGES = ("picked", "threaded", "handed_over", "pulled_tight", "success")
_SEED_FILE = re.compile(r"seed_(\d+)_(\w+)\.json$")


class CompareError(ValueError):
    """A row cannot be read or compared; the message names it."""


def parse_row(spec: str) -> tuple[str, Path, str]:
    """``NAME=RUN_DIR[:VARIANT]`` -> ``(name, run_dir, variant)``."""
    name, sep, rest = spec.partition("=")
    if not sep or not name or not rest:
        raise CompareError(f"compare: a row is NAME=RUN_DIR[:VARIANT], got {spec!r}.")
    run, _, variant = rest.partition(":")
    return name, Path(run), variant or "all"


def load_row(name: str, run: Path, variant: str, noise: str) -> tuple[list[int], list[list[dict]]]:
    """The row's training seeds and each seed's per-episode records."""
    folder = run / "evaluate" / variant
    files = {}
    for f in folder.glob(f"seed_*_{noise}.json") if folder.is_dir() else ():
        m = _SEED_FILE.search(f.name)
        if m and m.group(2) == noise:
            files[int(m.group(1))] = f
    if not files:
        raise CompareError(f"compare: row {name!r} has no evaluation at noise {noise!r} in {folder} "
                           f"(expected seed_<s>_{noise}.json files from the evaluate stage).")
    seeds = sorted(files)
    records = []
    for s in seeds:
        with open(files[s]) as fh:
            records.append(json.load(fh)["episodes"])
    return seeds, records


def _starts(records: list[list[dict]]) -> dict[int, object]:
    """layout index -> its episode start (``env_seed``), from the first seed's records."""
    return {int(r.get("layout", j)): r.get("env_seed") for j, r in enumerate(records[0])}


def compare(rows: list[tuple[str, Path, str]], *, noise: str = "zero", n_boot: int = 10_000) -> dict:
    if len(rows) < 1:
        raise CompareError("compare: name at least one row.")
    names = [r[0] for r in rows]
    if len(set(names)) != len(names):
        raise CompareError(f"compare: row names must differ, got {names}.")
    out = {"noise": noise, "reference": names[0], "rows": {}, "paired": {}}
    matrices, reference_starts = {}, None
    for name, run, variant in rows:
        seeds, records = load_row(name, run, variant, noise)
        starts = _starts(records)
        if reference_starts is None:
            reference_starts = starts
        elif starts != reference_starts:
            differ = sorted(k for k in set(starts) | set(reference_starts) if starts.get(k) != reference_starts.get(k))
            raise CompareError(
                f"compare: row {name!r} was evaluated on other layouts than row {names[0]!r} "
                f"({len(differ)} layout(s) differ, e.g. {differ[:3]}); evaluate both with the same "
                f"evaluate.seed, evaluate.episodes and task.")
        m = stats.success_matrix(records)
        matrices[name] = m
        out["rows"][name] = {
            "dir": str(run), "variant": variant, "seeds": seeds, "episodes": int(m.size),
            "success": float(m.mean()), "ci95": list(stats.bootstrap_ci(m, n_boot=n_boot)),
            "per_seed": stats.per_seed_rates(m),
            "stages": {k: float(stats.success_matrix(records, k).mean()) for k in STAGES},
        }
    ref = matrices[names[0]]
    for name in names[1:]:
        test, seed_test = stats.paired_test(ref, matrices[name]), stats.seed_permutation_test(ref, matrices[name])
        out["paired"][name] = {"diff": test["diff"], "p": test["p"], "nonzero": test["nonzero"],
                               "method": test["method"], "seed_p": seed_test["p"], "seed_min_p": seed_test["min_p"]}
    return out


def markdown(result: dict) -> str:
    pct = lambda x: f"{100 * x:.1f}"  # noqa: E731
    lines = [f"Rows at noise `{result['noise']}`; paired tests against `{result['reference']}`.", "",
             "| row | run : variant | seeds | success % [95% CI] | per seed | "
             + " | ".join(STAGES[:-1]) + " | vs reference (points, p, seed-level p) |",
             "|---|---|---|---|---|" + "---|" * (len(STAGES) - 1) + "---|"]
    for name, row in result["rows"].items():
        pair = result["paired"].get(name)
        vs = "reference" if pair is None else (
            f"{100 * pair['diff']:+.1f}, p {pair['p']:.2g} ({pair['nonzero']} layouts differ), "
            f"seed-level p {pair['seed_p']:.2g} (min {pair['seed_min_p']:.2g})")
        lines.append(
            f"| {name} | `{row['dir']}` : {row['variant']} | {len(row['seeds'])} | {pct(row['success'])} "
            f"[{pct(row['ci95'][0])}, {pct(row['ci95'][1])}] | {' / '.join(pct(r) for r in row['per_seed'])} | "
            + " | ".join(pct(row["stages"][k]) for k in STAGES[:-1]) + f" | {vs} |")
    return "\n".join(lines)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("rows", nargs="+", help="NAME=RUN_DIR[:VARIANT]; the first is the reference")
    p.add_argument("--noise", default="zero", help="evaluation pass: zero (ε = 0) or sample")
    p.add_argument("--n-boot", type=int, default=10_000, help="bootstrap draws of each interval")
    p.add_argument("--out", type=Path, default=None, help="also write the figures to this JSON file")
    args = p.parse_args(argv)
    result = compare([parse_row(r) for r in args.rows], noise=args.noise, n_boot=args.n_boot)
    print(markdown(result))
    if args.out is not None:
        write_json_atomic(args.out, result)
    return result


if __name__ == "__main__":
    main()
