"""benchmarks/bench_trajopt.py: both regimes run, --profile lists the operators, one JSON line."""
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import bench_trajopt  # noqa: E402


def test_the_json_line_holds_both_regimes_headlines_and_profile_lists_operators(capsys):
    out = bench_trajopt.main(["--repeats", "1", "--batches", "8", "--profile"])  # conftest gives the thread count back
    lines = capsys.readouterr().out.strip().splitlines()
    assert json.loads(lines[-1]) == out
    assert "torch" in out["cpu"] and lines[0] == out["cpu"]  # the machine, first and in the JSON
    head = out["by_batch"][str(bench_trajopt.HEADLINE_BATCH)]  # the headline batch is always measured
    assert out["active_solve_over_policy_call"] == pytest.approx(head["active_solve_over_policy_call"], abs=1e-4)
    assert out["solve_over_policy_call"] == pytest.approx(head["inactive_solve_over_policy_call"], abs=1e-4)
    assert 0.1 < out["active_constrained_fraction"] < 0.6 and head["inactive_constrained_fraction"] == 0
    assert sum("operator calls" in line for line in lines) == 2  # one profile per regime
    # the per-part breakdown: the host solve of the constrained problems (only the active regime has any)
    host = [float(line.split()[-3]) for line in lines if "host box-QP solve (total)" in line]
    assert len(host) == 2 and host[0] == 0 and host[1] > 0
    # the in-run baseline (PDAS alone) on the same problems, and how many the closed-form step solved
    assert out["active_pdas_solve_over_policy_call"] == pytest.approx(head["active_pdas_solve_over_policy_call"],
                                                                      abs=1e-4)
    assert 0 < out["active_closed_form_fraction"] <= 1 and head["active_pdas_active_set_iterations"] > 0
