"""recipes.shoelace.compare: rows of different runs on the same layouts, with the study's statistics."""
import json

import numpy as np
import pytest

from recipes.shoelace import compare, stats

LAYOUTS = 12


def _write_row(run, variant, per_seed_success, *, env_seed0=1000, noise="zero"):
    """One evaluation file per seed: episodes with stage flags (threaded whenever successful)."""
    folder = run / "evaluate" / variant
    folder.mkdir(parents=True, exist_ok=True)
    for s, success in enumerate(per_seed_success):
        episodes = [{"picked": True, "threaded": bool(ok) or j % 2 == 0, "handed_over": bool(ok),
                     "pulled_tight": bool(ok), "success": bool(ok), "layout": j, "env_seed": env_seed0 + j}
                    for j, ok in enumerate(success)]
        (folder / f"seed_{s}_{noise}.json").write_text(json.dumps({"summary": {}, "episodes": episodes}))


def test_rows_of_two_runs_get_the_study_statistics_and_a_paired_test_against_the_first(tmp_path, capsys):
    rng = np.random.default_rng(0)
    a = rng.random((3, LAYOUTS)) < 0.2
    b = rng.random((2, LAYOUTS)) < 0.7
    _write_row(tmp_path / "runA", "all", a.tolist())
    _write_row(tmp_path / "runB", "oracle_filtered", b.tolist())
    out_file = tmp_path / "cmp.json"
    result = compare.main([f"base={tmp_path / 'runA'}", f"other={tmp_path / 'runB'}:oracle_filtered",
                           "--n-boot", "500", "--out", str(out_file)])
    assert json.loads(out_file.read_text()) == json.loads(json.dumps(result))
    base, other = result["rows"]["base"], result["rows"]["other"]
    assert base["seeds"] == [0, 1, 2] and other["seeds"] == [0, 1] and other["variant"] == "oracle_filtered"
    assert base["success"] == pytest.approx(a.mean()) and other["per_seed"] == pytest.approx(b.mean(1).tolist())
    assert base["ci95"] == pytest.approx(list(stats.bootstrap_ci(a.astype(float), n_boot=500)))
    threaded = (a | (np.arange(LAYOUTS) % 2 == 0)).mean()
    assert base["stages"]["threaded"] == pytest.approx(threaded) and base["stages"]["picked"] == 1.0
    ref = stats.paired_test(a.astype(float), b.astype(float))
    assert result["paired"]["other"]["p"] == pytest.approx(ref["p"])
    assert result["paired"]["other"]["diff"] == pytest.approx(b.mean(0).mean() - a.mean(0).mean())
    assert "base" not in result["paired"]
    table = capsys.readouterr().out
    assert "| other |" in table and "seed-level p" in table


def test_other_layouts_a_missing_row_and_bad_specs_are_errors_naming_the_row(tmp_path):
    _write_row(tmp_path / "runA", "all", [[True] * LAYOUTS])
    _write_row(tmp_path / "runC", "all", [[False] * LAYOUTS], env_seed0=5000)  # another evaluate.seed
    with pytest.raises(compare.CompareError, match="row 'c' was evaluated on other layouts than row 'a'"):
        compare.main([f"a={tmp_path / 'runA'}", f"c={tmp_path / 'runC'}"])
    with pytest.raises(compare.CompareError, match="row 'm' has no evaluation at noise 'zero'"):
        compare.main([f"a={tmp_path / 'runA'}", f"m={tmp_path / 'runA'}:filtered"])
    with pytest.raises(compare.CompareError, match="NAME=RUN_DIR"):
        compare.main([str(tmp_path / "runA")])
    with pytest.raises(compare.CompareError, match="row names must differ"):
        compare.main([f"a={tmp_path / 'runA'}", f"a={tmp_path / 'runA'}"])
