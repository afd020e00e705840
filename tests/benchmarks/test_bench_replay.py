"""benchmarks/bench_replay.py on a tiny dataset: the JSON line's ratios and the --profile tables."""
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import bench_replay  # noqa: E402


def test_the_json_line_holds_the_ratios_and_profile_shows_both_sampling_paths(capsys):
    out = bench_replay.main(["--steps", "400", "--traj-len", "50", "--replay-steps", "800", "--slices", "8",
                             "--reps", "3", "--block", "256", "--hidden", "16", "--profile"])
    lines = capsys.readouterr().out.strip().splitlines()
    assert json.loads(lines[-1]) == out
    assert "torch" in out["cpu"] and out["cpu"] in lines  # the machine, printed and in the JSON
    assert out["dual_over_single_sample"] == pytest.approx(out["dual_sample_ms"] / out["single_sample_ms"], rel=1e-2)
    assert out["dataset_transitions"] == 400 and out["progress_transitions_per_s"] > 0
    profiles = [line for line in lines if line.startswith("profile, ")]
    assert len(profiles) == 2 and "DualReplayBuffer.sample" in profiles[1]
    assert any("replay.py" in line for line in lines)  # the dual buffer's own frame is listed
