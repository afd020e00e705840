"""recipes.shoelace.demo_sets: the study pooled over runs on independent demo sets (report records.json)."""
import json
import shutil

import numpy as np
import pytest

from recipes.shoelace import demo_sets, report, stats
from recipes.shoelace.config import load_config, validate

from recipes_helpers import synthetic_run, tiny

LAYOUTS = 10


def _outcomes(rng, rates):
    """Per variant, 2 seeds x 2 passes of Bernoulli outcomes on the layouts."""
    return {v: {s: {n: (rng.random(LAYOUTS) < r).astype(int).tolist() for n in ("zero", "sample")} for s in (0, 1)}
            for v, r in rates.items()}


def _study(root, seed, outcomes, *extra):
    run = synthetic_run(root, optional=True, outcomes=outcomes, steered=[1, 0] * (LAYOUTS // 2))
    report.run(validate(load_config(tiny(root, f"seed={seed}", *extra))))
    return run


RATES = {"all": 0.3, "filtered": 0.6, "oracle_filtered": 0.5, "filtered_mirror": 0.7}


def test_records_json_holds_every_rows_outcomes_and_two_sets_pool_with_the_set_aware_tests(tmp_path, capsys):
    rng = np.random.default_rng(0)
    outs = [_outcomes(rng, RATES), _outcomes(rng, {k: v / 2 for k, v in RATES.items()})]
    runs = [_study(tmp_path / f"set{k}", k, outs[k]) for k in range(2)]
    rec = json.loads((runs[1] / "report" / "records.json").read_text())
    assert rec["demo_seed"] == 1 and rec["layout_seed"] == 1000 and rec["env_seeds"] == list(range(100, 110))
    assert rec["rows"]["filtered"]["passes"]["sample"]["success"] == [outs[1]["filtered"][s]["sample"] for s in (0, 1)]
    assert rec["rows"]["steered"]["passes"]["zero"]["success"] == [[1, 0] * 5]
    assert rec["summary"] == json.loads((runs[1] / "report" / "summary.json").read_text())
    assert "seed" not in rec["settings"] and rec["settings"]["task.max_steps"] == 80

    out = tmp_path / "pooled"
    summary = demo_sets.main([str(runs[0]), str(runs[1] / "report"), "--out", str(out), "--n-boot", "500"])
    assert json.loads((out / "summary.json").read_text()) == json.loads(json.dumps(summary))
    assert summary["demo_sets"] == [0, 1]
    m = {v: [np.array([outs[k][v][s]["zero"] for s in (0, 1)], dtype=float) for k in range(2)] for v in RATES}
    all_row = summary["rows"]["all"]
    assert all_row["success"] == pytest.approx((m["all"][0].mean() + m["all"][1].mean()) / 2)
    assert all_row["per_set"] == pytest.approx([m["all"][0].mean(), m["all"][1].mean()])
    assert all_row["seeds"] == 4 and all_row["episodes"] == LAYOUTS
    assert all_row["ci95"] == pytest.approx(list(stats.hierarchical_bootstrap_ci(m["all"], n_boot=500)))
    pairs = list(zip(m["all"], m["filtered"]))
    assert summary["paired_p"]["filtered_vs_all"] == stats.paired_test_over_sets(pairs)["p"]
    assert summary["paired_p_seed_level"]["filtered_vs_all"] == stats.stratified_seed_permutation_test(pairs)["p"]
    diffs = [b.mean() - a.mean() for a, b in pairs]
    assert summary["paired_p_set_level"]["filtered_vs_all"] == stats.set_sign_test(diffs)["p"]
    assert summary["paired_diff"]["filtered_vs_all"]["per_set"] == pytest.approx(diffs)
    assert summary["paired_diff"]["filtered_vs_all"]["sets_needed"] == stats.sets_needed(diffs)
    assert summary["variance"]["all"] == pytest.approx(stats.variance_components(m["all"]))
    # the steered row: one policy per set; its seed-level test has 2 + 1 seeds per set
    assert summary["rows"]["steered"]["seeds"] == 2
    fa = summary["filter"]["auroc_failed_attempt"]
    assert fa["distributional"] == pytest.approx(0.81) and summary["filter"]["progress_mae_heldout"] == 0.042
    text = (out / "report.md").read_text()
    assert "the study over 2 demo sets" in text and "| BC on filtered demos vs BC on all demos |" in text
    assert "### sampled ε" in text and "45.7" in text and "sets that agree" in text
    assert "## Where the spread comes from (ε = 0)" in text and "| sets needed |" in text
    assert summary["verdict"]["filtered_vs_all"] == demo_sets.verdict(
        {"diff": float(np.mean(diffs)), "p": summary["paired_p"]["filtered_vs_all"],
         "seed_p": summary["paired_p_seed_level"]["filtered_vs_all"],
         "set_p": summary["paired_p_set_level"]["filtered_vs_all"]}).replace("**", "")
    assert summary["ordering_holds"] is demo_sets.ordering(
        {r: {"success": summary["rows"][r]["success"]} for r in summary["rows"]})[0]
    assert "The paper's ordering (all < filtered < filtered + mirror < steered) in the pooled rates:" in text
    assert "([its report](../set1/tiny/report/report.md))" in text  # linked relative to the pooled report
    assert "[demo_sets] 2 demo sets pooled" in capsys.readouterr().out


def test_sets_that_are_not_replicates_are_refused_naming_the_run(tmp_path):
    rng = np.random.default_rng(1)
    a = _study(tmp_path / "a", 0, _outcomes(rng, RATES))
    b = _study(tmp_path / "b", 0, _outcomes(rng, RATES))
    with pytest.raises(demo_sets.DemoSetsError, match="are the same demo set \\(seed 0\\)"):
        demo_sets.main([str(a), str(b), "--out", str(tmp_path / "o")])
    c = _study(tmp_path / "c", 2, _outcomes(rng, RATES), "task.difficulty=0.3")
    with pytest.raises(demo_sets.DemoSetsError, match="differs from .* in 1 setting\\(s\\) besides the seed "
                                                      "\\(task.difficulty: 0.2 vs 0.3\\)"):
        demo_sets.main([str(a), str(c), "--out", str(tmp_path / "o")])
    d = tmp_path / "d"
    shutil.copytree(a / "report", d)
    rec = json.loads((d / "records.json").read_text())
    rec["demo_seed"], rec["env_seeds"][3] = 5, 999
    (d / "records.json").write_text(json.dumps(rec))
    with pytest.raises(demo_sets.DemoSetsError, match="other layouts .* \\(1 of 10 differ\\)"):
        demo_sets.main([str(a), str(d), "--out", str(tmp_path / "o")])
    with pytest.raises(demo_sets.DemoSetsError, match="has no records.json"):
        demo_sets.main([str(a), str(tmp_path / "nothing"), "--out", str(tmp_path / "o")])
    with pytest.raises(demo_sets.DemoSetsError, match="at least 2 demo sets"):
        demo_sets.main([str(a), "--out", str(tmp_path / "o")])
    assert not (tmp_path / "o").exists()  # nothing written for a refused pooling


def test_a_zero_pooled_difference_needs_no_sets_and_summary_json_stays_strict_json():
    zero = {"rows": {}, "tests": {"filtered_vs_all": {
        "row": "filtered", "ref": "all", "diff": 0.0, "p": 1.0, "seed_p": 1.0, "set_p": 1.0, "sets_agree": 0,
        "sets_needed": stats.sets_needed([0.1, -0.1]), "per_set_diff": [0.1, -0.1], "per_set_p": [0.5, 0.5]}}}
    summary = demo_sets.build_summary({"demo_sets": [0, 1], "sources": ["a", "b"], "passes": {"zero": zero},
                                       "filter_per_set": [{}, {}]})
    assert zero["tests"]["filtered_vs_all"]["sets_needed"] == float("inf")
    assert summary["paired_diff"]["filtered_vs_all"]["sets_needed"] is None
    json.dumps(summary, allow_nan=False)  # raises on inf / nan


def test_verdicts_take_the_strictest_level_below_alpha_and_the_ordering_names_its_broken_steps():
    t = {"diff": 0.05, "p": 0.01, "seed_p": 0.2, "set_p": 0.5}
    assert demo_sets.verdict(t) == "**better**, significant over layouts only (the trained policies held fixed)"
    assert demo_sets.verdict({**t, "seed_p": 0.04}) == "**better**, significant over training seeds only"
    assert demo_sets.verdict({**t, "diff": -0.05, "set_p": 0.03}) == "**worse**, significant over demo sets"
    assert demo_sets.verdict({**t, "p": 0.3, "seed_p": None}) == "no significant difference (higher)"
    assert demo_sets.verdict({"diff": 0.0, "p": 0.001, "seed_p": 0.001, "set_p": 0.001}) == "no significant difference"
    rows = {r: {"success": v} for r, v in {"all": 0.1, "filtered": 0.2, "filtered_mirror": 0.3, "steered": 0.4}.items()}
    assert demo_sets.ordering(rows) == (True, [])
    rows["filtered"]["success"] = 0.05
    holds, broken = demo_sets.ordering(rows)
    assert holds is False and broken == ["BC on filtered demos (5.0) <= BC on all demos (10.0)"]
    assert demo_sets.ordering({"all": {"success": 0.1}}) == (None, [])
