"""The study over several demo sets: one report that pools study runs made on independent demonstrations.

    python -m recipes.shoelace.demo_sets DIR DIR [DIR ...] --out FOLDER [--n-boot 10000]

Each ``DIR`` is one run of the study protocol (``preset=study``) with its own demo set (``seed=k``:
the operator's episodes, the training seeds' initialisations, the warm-up and steering draws), every
run evaluated on the same fixed layouts (``evaluate.seed``): a run directory whose ``report`` stage
ran, or a report folder (e.g. a committed ``docs/reports/study/...``) -- what is read is its
``records.json`` (:func:`recipes.shoelace.report.build_records`).

Why: on one demo set a BC row's rate carries the variance of *which* demos were collected, which its
training seeds do not see (four demo sets of the study's protocol gave BC 1.7 to 12.0%,
``docs/calibration-2026-12.md``, session 17), so a comparison between rows on one set says what holds
for that set. Pooled over K sets, per row: the success (the mean over sets of each set's mean) with a
95% hierarchical bootstrap interval (:func:`~recipes.shoelace.stats.hierarchical_bootstrap_ci`: sets,
then seeds, then layouts); per comparison: the layout-paired test pooled over sets
(:func:`~recipes.shoelace.stats.paired_test_over_sets`), the seed-level test with the labels permuted
within each set (:func:`~recipes.shoelace.stats.stratified_seed_permutation_test`) and the set-level
sign test (:func:`~recipes.shoelace.stats.set_sign_test`: how many sets agree; with 2 sets its
smallest p is 0.5). Writes, atomically, ``FOLDER/report.md`` and ``FOLDER/summary.json`` (the
study's schema, pooled, plus ``"demo_sets"``, per-set figures and the set-level tests)::

    {"demo_sets": [seed, ...], "sources": [dir, ...],
     "rows": {row: {"success", "ci95", "episodes" (layouts), "seeds" (training runs over all sets),
                    "per_set": [rate per set]}},
     "paired_p": {key: p}, "paired_p_seed_level": {key: p}, "paired_p_set_level": {key: p},
     "paired_diff": {key: {"pooled": d, "per_set": [d, ...], "per_set_p": [p, ...], "sets_agree": k,
                           "sets_needed": n (stats.sets_needed; null for a pooled difference of 0)}},
     "variance": {row: stats.variance_components of its per-set matrices},
     "verdict": {key: verdict text (:func:`verdict`)}, "ordering_holds": the paper's ordering in the pooled rates,
     "filter": {"auroc_failed_attempt": {model: mean over sets}, "f1_failed_attempt": {...},
                "progress_mae_heldout": mean over sets, "per_set": [each set's summary "filter"]}}

Refused, naming the set: a missing ``records.json``, two runs of the same demo seed, runs on other
layouts, runs whose settings differ in anything but the seed (another task, operator, model or
protocol would not be a replicate).
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np

from recipes.shoelace import stats
from recipes.shoelace.report import NOISE_NAMES, ORACLE_PAIRED, PAIRED, PAPER, ROW_NAMES, ROWS
from torchrl_grrl.io import write_json_atomic, write_text_atomic

#: the stage flags of records.json, in task order (the last is the task's success)
FLAGS = ("picked", "threaded", "handed_over", "pulled_tight", "success")
FILTER_MODELS = ("distributional", "scalar", "regression")


class DemoSetsError(ValueError):
    """The runs cannot be pooled; the message names the run."""


def records_path(folder: Path) -> Path:
    """``records.json`` of a run directory (``<dir>/report/records.json``) or of a report folder."""
    folder = Path(folder)
    for p in (folder / "records.json", folder / "report" / "records.json"):
        if p.is_file():
            return p
    raise DemoSetsError(f"demo_sets: {folder} has no records.json (neither {folder / 'records.json'} nor "
                        f"{folder / 'report' / 'records.json'}); run the report stage of that run first.")


def load_sets(folders) -> list[dict]:
    """Every run's records, checked to be replicates of one protocol on the same layouts."""
    sets = []
    for folder in folders:
        path = records_path(folder)
        rec = json.loads(path.read_text())
        if rec.get("format") != 1:
            raise DemoSetsError(f"demo_sets: {path} has records format {rec.get('format')!r}, expected 1.")
        rec["source"] = str(folder)
        sets.append(rec)
    if len(sets) < 2:
        raise DemoSetsError(f"demo_sets: pooling needs at least 2 demo sets, got {len(sets)}.")
    ref = sets[0]
    seen = {}
    for rec in sets:
        seed = rec["demo_seed"]
        if seed in seen:
            raise DemoSetsError(f"demo_sets: {rec['source']} and {seen[seed]} are the same demo set (seed {seed}); "
                                f"a replicate needs its own seed.")
        seen[seed] = rec["source"]
        if rec["env_seeds"] != ref["env_seeds"]:
            differ = sum(a != b for a, b in zip(rec["env_seeds"], ref["env_seeds"])) + abs(
                len(rec["env_seeds"]) - len(ref["env_seeds"]))
            raise DemoSetsError(f"demo_sets: {rec['source']} was evaluated on other layouts than {ref['source']} "
                                f"({differ} of {len(ref['env_seeds'])} differ); use the same evaluate.seed, "
                                f"evaluate.episodes and task.")
        keys = set(rec["settings"]) | set(ref["settings"])
        diff = sorted(k for k in keys if rec["settings"].get(k) != ref["settings"].get(k))
        if diff:
            shown = ", ".join(f"{k}: {ref['settings'].get(k)!r} vs {rec['settings'].get(k)!r}" for k in diff[:4])
            raise DemoSetsError(f"demo_sets: {rec['source']} differs from {ref['source']} in {len(diff)} setting(s) "
                                f"besides the seed ({shown}); only the demo set may differ between replicates.")
    return sets


def _matrix(rec: dict, row: str, noise: str, flag: str = "success") -> np.ndarray | None:
    ps = rec["rows"].get(row, {}).get("passes", {}).get(noise)
    return None if ps is None else np.asarray(ps[flag], dtype=float)


def pool(sets: list[dict], *, n_boot: int = 10_000) -> dict:
    """The pooled figures (``summary.json`` above, plus per-pass detail under ``"passes"``)."""
    noises = [n for n in NOISE_NAMES if all(any(n in r["passes"] for r in s["rows"].values()) for s in sets)]
    out = {"demo_sets": [s["demo_seed"] for s in sets], "sources": [s["source"] for s in sets],
           "layouts": len(sets[0]["env_seeds"]), "layout_seed": sets[0]["layout_seed"], "passes": {}}
    for noise in noises:
        rows = {}
        for row in ROWS:
            ms = [_matrix(s, row, noise) for s in sets]
            if any(m is None for m in ms):
                continue
            per_set = [float(m.mean()) for m in ms]
            rows[row] = {"success": float(np.mean(per_set)), "ci95": list(stats.hierarchical_bootstrap_ci(ms, n_boot=n_boot)),
                         "episodes": int(ms[0].shape[1]), "seeds": int(sum(m.shape[0] for m in ms)),
                         "per_set": per_set, "per_set_ci95": [list(stats.bootstrap_ci(m, n_boot=n_boot)) for m in ms],
                         "per_set_seeds": [stats.per_seed_rates(m) for m in ms],
                         "stages": {f: [float(_matrix(s, row, noise, f).mean()) for s in sets] for f in FLAGS},
                         "variance": stats.variance_components(ms)}
        tests = {}
        for key, row, ref in (*PAIRED, *ORACLE_PAIRED):
            if row not in rows or ref not in rows:
                continue
            pairs = [(_matrix(s, ref, noise), _matrix(s, row, noise)) for s in sets]
            pooled_t = stats.paired_test_over_sets(pairs)
            per_set = [stats.paired_test(a, b) for a, b in pairs]
            seed_t = (stats.stratified_seed_permutation_test(pairs)
                      if all(a.shape[0] + b.shape[0] >= 3 for a, b in pairs) else None)
            set_t = stats.set_sign_test([t["diff"] for t in per_set])
            tests[key] = {"row": row, "ref": ref, "diff": pooled_t["diff"], "p": pooled_t["p"],
                          "method": pooled_t["method"], "nonzero": pooled_t["nonzero"],
                          "seed_p": None if seed_t is None else seed_t["p"],
                          "seed_min_p": None if seed_t is None else seed_t["min_p"],
                          "set_p": set_t["p"], "set_min_p": set_t["min_p"], "sets_agree": set_t["agree"],
                          "sets_needed": stats.sets_needed([t["diff"] for t in per_set]),
                          "per_set_diff": [t["diff"] for t in per_set], "per_set_p": [t["p"] for t in per_set]}
        out["passes"][noise] = {"rows": rows, "tests": tests}
    out["filter_per_set"] = [s["summary"].get("filter", {}) for s in sets]
    out["steer_start"] = [s.get("steer_start") for s in sets]
    out["demos"] = [s.get("demos", {}) for s in sets]
    out["wall_s"] = [sum(s.get("wall_s", {}).values()) for s in sets]
    out["commands"] = [s.get("commands", []) for s in sets]
    return out


#: significance level of the verdicts
ALPHA = 0.05


def verdict(test: dict, alpha: float = ALPHA) -> str:
    """One comparison's verdict, at the strictest level whose test is below ``alpha``: over demo sets (the
    set-level sign test), over training seeds (within sets), over layouts only (the trained policies held
    fixed), or none."""
    d = test["diff"]
    side = "better" if d > 0 else "worse" if d < 0 else None
    for key, where in (("set_p", "over demo sets"), ("seed_p", "over training seeds only"),
                       ("p", "over layouts only (the trained policies held fixed)")):
        p = test.get(key)
        if side is not None and p is not None and p < alpha:
            return f"**{side}**, significant {where}"
    return "no significant difference" + (f" ({'higher' if d > 0 else 'lower'})" if side else "")


def ordering(rows: dict) -> tuple[bool | None, list[str]]:
    """Whether the pooled rates rise along the paper's chain (all < filtered < filtered + mirror < steered),
    and the steps where they do not (``None`` if a row is missing)."""
    chain = ("all", "filtered", "filtered_mirror", "steered")
    if any(r not in rows for r in chain):
        return None, []
    broken = [f"{ROW_NAMES[b]} ({_pct(rows[b]['success'])}) <= {ROW_NAMES[a]} ({_pct(rows[a]['success'])})"
              for a, b in zip(chain[:-1], chain[1:]) if not rows[b]["success"] > rows[a]["success"]]
    return not broken, broken


def _finite(x):
    return x if x is None or np.isfinite(x) else None


def _mean_defined(xs):
    xs = [x for x in xs if x is not None and x == x]
    return float(np.mean(xs)) if xs else None


def build_summary(pooled: dict) -> dict:
    """``summary.json``: the study's schema at ε = 0, pooled over the demo sets."""
    zero = pooled["passes"].get("zero", {"rows": {}, "tests": {}})
    rows = {}
    for row in ROWS:
        r = zero["rows"].get(row)
        rows[row] = ({k: r[k] for k in ("success", "ci95", "episodes", "seeds", "per_set")} if r else
                     {"success": None, "ci95": None, "episodes": None, "seeds": None, "per_set": None})
    keys = [k for k, _, _ in PAIRED]
    get = lambda k, f: zero["tests"][k][f] if k in zero["tests"] else None  # noqa: E731
    fps = pooled["filter_per_set"]
    filt = {name: {m: _mean_defined([(f.get(name) or {}).get(m) for f in fps]) for m in FILTER_MODELS}
            for name in ("auroc_failed_attempt", "f1_failed_attempt")}
    filt["progress_mae_heldout"] = _mean_defined([f.get("progress_mae_heldout") for f in fps])
    filt["per_set"] = fps
    return {"demo_sets": pooled["demo_sets"], "sources": pooled["sources"], "rows": rows,
            "paired_p": {k: get(k, "p") for k in keys}, "paired_p_seed_level": {k: get(k, "seed_p") for k in keys},
            "paired_p_set_level": {k: get(k, "set_p") for k in keys},
            "paired_diff": {k: {"pooled": get(k, "diff"), "per_set": get(k, "per_set_diff"),
                                "per_set_p": get(k, "per_set_p"), "sets_agree": get(k, "sets_agree"),
                                # JSON has no infinity: null where the pooled difference is 0 (nothing to see)
                                "sets_needed": _finite(get(k, "sets_needed"))} for k in keys},
            "variance": {row: zero["rows"][row]["variance"] for row in ROWS if row in zero["rows"]},
            "verdict": {k: verdict(zero["tests"][k]).replace("**", "") if k in zero["tests"] else None for k in keys},
            "ordering_holds": ordering(zero["rows"])[0],
            "filter": filt}


def _pct(x):
    return "n/a" if x is None else f"{100 * x:.1f}"


def _p(x):
    return "n/a" if x is None else (f"{x:.3f}" if x >= 0.001 else f"{x:.1e}")


def markdown(pooled: dict, out: Path | str = "FOLDER") -> str:
    K, seeds = len(pooled["demo_sets"]), pooled["demo_sets"]
    L = [f"# GR-RL on ByteMini-v2 shoe lacing: the study over {K} demo sets\n"]
    L.append(f"Pooled by `python -m recipes.shoelace.demo_sets {' '.join(pooled['sources'])} --out {out}` from {K} runs "
             f"of the study protocol, each with its own demo set (`seed` = {', '.join(map(str, seeds))}: the "
             f"operator's episodes, the training seeds' initialisations, the online draws), every run evaluated on "
             f"the same {pooled['layouts']} fixed layouts (`evaluate.seed={pooled['layout_seed']}`). Per-set reports: "
             "each run's own `report.md`.\n")
    for i, (src, cmds) in enumerate(zip(pooled["sources"], pooled["commands"])):
        wall = pooled["wall_s"][i]
        own = records_path(Path(src)).parent / "report.md"
        link = f" ([its report]({os.path.relpath(own, out)}))" if own.is_file() else ""
        L.append(f"- demo set {seeds[i]} (`{src}`{link}, stage wall time {wall / 60:.1f} min): "
                 + "; then ".join(f"`{c}`" for c in cmds))
    L.append("")
    L.append("## Results\n")
    L.append(f"Success in % of a row's episodes, pooled: the mean over the {K} sets of each set's mean over its "
             "training seeds x layouts; 95% interval: hierarchical percentile bootstrap (resample the sets, then "
             f"the seeds within each, then the layouts; 10,000 draws; with {K} sets the set draw is coarse, so read "
             "the per-set columns too). Per set: its rate and its own bootstrap interval over seeds and layouts.\n")
    for noise, body in pooled["passes"].items():
        L.append(f"### {NOISE_NAMES[noise]}\n")
        L.append("| policy | pooled success [95% CI] | " + " | ".join(f"set {s} [95% CI] (per seed)" for s in seeds)
                 + " | paper |")
        L.append("|---|---|" + "---|" * K + "---|")
        for row in ROWS:
            r = body["rows"].get(row)
            if r is None:
                continue
            cells = [f"{_pct(x)} [{_pct(ci[0])}, {_pct(ci[1])}] ({' / '.join(_pct(v) for v in ps)})"
                     for x, ci, ps in zip(r["per_set"], r["per_set_ci95"], r["per_set_seeds"])]
            L.append(f"| {ROW_NAMES[row]} | {_pct(r['success'])} [{_pct(r['ci95'][0])}, {_pct(r['ci95'][1])}] | "
                     + " | ".join(cells) + f" | {PAPER.get(row, '')} |")
        L.append("")
        L.append("| comparison | pooled difference (points) | layout-paired p | seed-level p (within sets) | "
                 + " | ".join(f"set {s}: difference, p" for s in seeds) + " | sets that agree | set-level p | verdict |")
        L.append("|---|---|---|---|" + "---|" * K + "---|---|---|")
        for key, t in body["tests"].items():
            seed_p = "n/a" if t["seed_p"] is None else f"{_p(t['seed_p'])} (min {_p(t['seed_min_p'])})"
            per = [f"{100 * d:+.1f}, {_p(p)}" for d, p in zip(t["per_set_diff"], t["per_set_p"])]
            L.append(f"| {ROW_NAMES[t['row']]} vs {ROW_NAMES[t['ref']]} | {100 * t['diff']:+.1f} | {_p(t['p'])} "
                     f"({t['nonzero']} layouts differ) | {seed_p} | " + " | ".join(per)
                     + f" | {t['sets_agree']} of {K} | {_p(t['set_p'])} (min {_p(t['set_min_p'])}) | {verdict(t)} |")
        L.append("")
        holds, broken = ordering(body["rows"])
        chain_keys = {key for key, _, _ in PAIRED}
        if holds is not None:
            L.append(f"The paper's ordering (all < filtered < filtered + mirror < steered) in the pooled rates: "
                     + ("holds." if holds else "does not hold: " + "; ".join(broken) + ".")
                     + f" Steps significant at {ALPHA:g} over demo sets: "
                     + (", ".join(ROW_NAMES[t["row"]] + " vs " + ROW_NAMES[t["ref"]] for key, t in body["tests"].items()
                                  if key in chain_keys and t["set_p"] < ALPHA) or "none")
                     + f" (with {K} sets the smallest set-level p is {_p(2 / 2 ** K)}).\n")
    L.append("Tests: the layout-paired p pools the per-layout differences over the sets (each row's seeds "
             "averaged, then the sets) and holds every trained policy and demo set fixed; the seed-level p permutes "
             "the rows' per-seed rates within each set (the set a block); the set-level p is the exact sign test "
             f"of the {K} per-set differences (its smallest value {_p(2 / 2 ** K)}): only it counts the demo "
             "set's own variance, and a claim about the method needs the sets to agree. Verdict: the strictest of "
             f"the three levels whose p is below {ALPHA:g}.\n")

    zero = pooled["passes"].get("zero")
    if zero:
        L.append("## Stage-wise (ε = 0), per demo set\n")
        L.append("| policy | " + " | ".join(FLAGS) + " |")
        L.append("|---|" + "---|" * len(FLAGS))
        for row in ROWS:
            r = zero["rows"].get(row)
            if r is not None:
                L.append(f"| {ROW_NAMES[row]} | " + " | ".join(" / ".join(_pct(v) for v in r["stages"][f])
                                                            for f in FLAGS) + " |")
        L.append(f"\nEach cell: the sets' rates in set order ({', '.join(map(str, seeds))}).\n")
        L.extend(_spread_section(zero, K))

    L.append("## Demonstrations, progress model and filter, per demo set\n")
    L.append("| demo set | demos | successful (%) | steps | retries | progress MAE (held out) | "
             "AUROC failed attempts (distr. / scalar / regr.) | F1 failed attempts (distr. / scalar / regr.) | "
             "steered from |")
    L.append("|---|---|---|---|---|---|---|---|---|")
    for s, d, f, st in zip(seeds, pooled["demos"], pooled["filter_per_set"], pooled["steer_start"]):
        au = " / ".join(_p3(((f.get("auroc_failed_attempt") or {}).get(m))) for m in FILTER_MODELS)
        f1 = " / ".join(_p3(((f.get("f1_failed_attempt") or {}).get(m))) for m in FILTER_MODELS)
        start = "n/a" if not st or not st.get("variant") else f"{st['variant']} seed {st.get('seed')}"
        L.append(f"| {s} | {d.get('demos', 'n/a')} | {_pct(d.get('demo_success'))} | {d.get('demo_steps', 'n/a')} | "
                 f"{d.get('retry_keyframes', 'n/a')} | {_p3(f.get('progress_mae_heldout'))} | {au} | {f1} | {start} |")
    L.append("")
    return "\n".join(L) + "\n"


def _spread_section(zero: dict, K: int) -> list[str]:
    """Where a row's spread comes from, and how many sets a set-level claim would need (ε = 0)."""
    L = ["## Where the spread comes from (ε = 0)\n",
         "Standard deviations in points: of one trained policy's rate over the layouts (sampling), of the "
         "training seeds' rates within a set (pooled over the sets), of the sets' means, and of the sets' means "
         "beyond what their seeds explain (`recipes.shoelace.stats.variance_components`).\n",
         "| policy | layouts (one policy) | training seeds (within a set) | demo sets | demo sets beyond their seeds |",
         "|---|---|---|---|---|"]
    for row in ROWS:
        v = zero["rows"].get(row, {}).get("variance")
        if v is not None:
            L.append(f"| {ROW_NAMES[row]} | {_pct(v['layout_sd'])} | {_pct(v['seed_sd'])} | {_pct(v['set_sd'])} | "
                     f"{_pct(v['set_sd_beyond_seeds'])} |")
    L.append("")
    L.append(f"Demo sets a set-level test would need (α = 0.05, power 0.8) to see each comparison's pooled "
             f"difference at the spread its {K} per-set differences showed; a normal approximation, never fewer "
             "than the 6 the sign test needs to go below 0.05 at all (`recipes.shoelace.stats.sets_needed`; a "
             "planning figure from this pooling, not a test):\n")
    L.append("| comparison | pooled difference (points) | per-set differences | sets needed |")
    L.append("|---|---|---|---|")
    for t in zero["tests"].values():
        need = t.get("sets_needed")
        need = "n/a" if need is None else ("no difference to see" if need == float("inf") else f"{need:.0f}")
        L.append(f"| {ROW_NAMES[t['row']]} vs {ROW_NAMES[t['ref']]} | {100 * t['diff']:+.1f} | "
                 + " / ".join(f"{100 * d:+.1f}" for d in t["per_set_diff"]) + f" | {need} |")
    L.append("")
    return L


def _p3(x):
    return "n/a" if x is None or x != x else f"{x:.3f}"


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("dirs", nargs="+", type=Path, help="study run directories (or report folders), one per demo set")
    p.add_argument("--out", type=Path, required=True, help="folder for report.md and summary.json")
    p.add_argument("--n-boot", type=int, default=10_000, help="bootstrap draws of each interval")
    args = p.parse_args(argv)
    pooled = pool(load_sets(args.dirs), n_boot=args.n_boot)
    summary = build_summary(pooled)
    args.out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.out / "summary.json", summary)
    write_text_atomic(args.out / "report.md", markdown(pooled, args.out))
    print(f"[demo_sets] {len(pooled['demo_sets'])} demo sets pooled: {args.out / 'report.md'}")
    return summary


if __name__ == "__main__":
    main()
