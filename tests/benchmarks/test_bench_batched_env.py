"""benchmarks/bench_batched_env.py: the three ways of stepping two envs, same actions, one JSON line."""
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import bench_batched_env  # noqa: E402


def test_bad_counts_stop_with_one_line():
    with pytest.raises(SystemExit, match="--steps must be >= 1"):
        bench_batched_env.main(["--steps", "0"])


def test_every_mode_runs_and_the_json_line_holds_its_ratios(capsys):
    out = bench_batched_env.main(["--steps", "3", "--repeats", "1"])
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert line == json.loads(json.dumps(out))
    assert set(line["steps_per_s"]) == {"serial", "spin", "block"} and all(v > 0 for v in line["steps_per_s"].values())
    s = line["steps_per_s"]
    assert line["block_over_spin"] == pytest.approx(s["block"] / s["spin"])
    assert line["block_over_serial"] == pytest.approx(s["block"] / s["serial"])
