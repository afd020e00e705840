"""benchmarks/bench_losses.py: every case runs, --profile breaks each update into parts, one JSON line."""
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import bench_losses  # noqa: E402


def test_the_json_line_holds_the_headline_ratios_and_profile_lists_the_parts(capsys):
    out = bench_losses.main(["--rounds", "1", "--iters", "1", "--profile"])  # conftest gives the thread count back
    lines = capsys.readouterr().out.strip().splitlines()
    assert json.loads(lines[-1]) == out
    assert "torch" in out["cpu"] and lines[0] == out["cpu"]  # the machine, first and in the JSON
    assert out["h8_over_h1"] == pytest.approx(out["update_ms_h8"] / out["update_ms_h1"], rel=1e-2)
    assert out["categorical_td3bc_over_torchrl_td3bc"] == pytest.approx(
        out["update_ms_h1"] / out["torchrl_td3bc_update_ms"], rel=1e-2)
    text = "\n".join(lines)
    for part in ("bootstrap target", "critic term forward", "actor term forward", "backward", "Adam step", "SoftUpdate"):
        assert text.count(part) == 5, part  # once per categorical case
    assert out["update_ms_h8_masked"] > 0 and out["h8_over_h1_masked"] > 0
    # one round: the round's ratio is both quartiles, and it is the headline ratio
    assert out["h8_over_h1_spread"] == [out["h8_over_h1"]] * 2
    assert out["h8_over_h1_masked_spread"] == [out["h8_over_h1_masked"]] * 2


def test_paired_quartiles_are_those_of_the_per_round_ratios():
    # ratios 1, 2, 3, 4, 5 (unsorted rounds): inclusive quartiles 2 and 4
    assert bench_losses.paired_quartiles([3.0, 10.0, 4.0, 8.0, 1.0], [1.0, 2.0, 2.0, 2.0, 1.0]) == [2.0, 4.0]
    with pytest.raises(ValueError):
        bench_losses.paired_quartiles([1.0, 2.0], [1.0])  # rounds must pair up
