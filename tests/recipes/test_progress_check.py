"""The progress critic's held-out check: its config, the held-out split, and the filter refusing a failed check."""
import json
from types import SimpleNamespace

import pytest
import torch

from recipes.shoelace import filter as filter_stage
from recipes.shoelace.config import BOOTSTRAPS, ConfigError, load_config, PROGRESS_READINGS, TARGET_ENSEMBLES, validate
from recipes.shoelace.rundir import PROGRESS_CHECK, run_dir
from recipes.shoelace.train_progress import heldout_demos, training_rows
from torchrl_grrl.io import write_json_atomic


def test_the_loss_options_are_the_librarys():
    from torchrl_grrl.objectives import CategoricalTD3BCLoss
    from torchrl_grrl.objectives._utils import ENSEMBLE_REDUCTIONS

    from torchrl_grrl.data import PROGRESS_READINGS as LIBRARY_READINGS

    assert BOOTSTRAPS == CategoricalTD3BCLoss.BOOTSTRAPS and TARGET_ENSEMBLES == ENSEMBLE_REDUCTIONS
    assert PROGRESS_READINGS == LIBRARY_READINGS
    cfg = validate(load_config(["train_progress.bootstrap=actor", "train_progress.target_ensemble=min",
                                "train_progress.reading=mean"]))
    assert (cfg.train_progress.bootstrap, cfg.train_progress.target_ensemble) == ("actor", "min")
    assert cfg.train_progress.reading == "mean" and validate(load_config([])).train_progress.reading == "given_success"


@pytest.mark.parametrize("override, field", [
    ("train_progress.bootstrap=sarsa", "train_progress.bootstrap"),
    ("train_progress.target_ensemble=max", "train_progress.target_ensemble"),
    ("train_progress.reading=median", "train_progress.reading"),
    ("train_progress.mae_threshold=0", "train_progress.mae_threshold"),
    ("train_progress.heldout_demos=-1", "train_progress.heldout_demos"),
    ("train_progress.baseline_steps=-5", "train_progress.baseline_steps"),
    ("filter.require_progress_check=perhaps", "filter.require_progress_check"),
])
def test_bad_progress_options_name_the_field(override, field):
    with pytest.raises(ConfigError, match=f"'{field}'"):
        validate(load_config([override]))


def _fake_dataset(sources_success_parent, lengths):
    meta = [SimpleNamespace(source=s, success=ok, parent=parent) for s, ok, parent in sources_success_parent]
    episode = torch.cat([torch.full((n,), i) for i, n in enumerate(lengths)])
    return SimpleNamespace(metadata=meta, data={"episode": episode})


def test_the_heldout_demos_are_deterministic_successes_and_leave_their_hindsight_copies_out():
    # 8 teleop demos (6 successful), then hindsight failures of demos 0, 3 and 7
    spec = [("teleop", True, None), ("teleop", False, None), ("teleop", True, None), ("teleop", True, None),
            ("teleop", True, None), ("teleop", False, None), ("teleop", True, None), ("teleop", True, None),
            ("hindsight", False, 0), ("hindsight", False, 3), ("hindsight", False, 7)]
    ds = _fake_dataset(spec, [3] * len(spec))
    held = heldout_demos(ds, 2)
    assert held == heldout_demos(ds, 2) and len(held) == 2
    assert all(ds.metadata[i].source == "teleop" and ds.metadata[i].success for i in held)
    assert held == [2, 6]  # evenly spaced over the successes [0, 2, 3, 4, 6, 7]
    assert len(heldout_demos(ds, 100)) == 3  # never more than half of the successful demos
    assert heldout_demos(ds, 0) == []
    held = heldout_demos(ds, 3)
    assert held == [2, 4, 7]
    rows = training_rows(ds, held)  # demo 7's hindsight failure (trajectory 10) goes with it
    kept = sorted(set(ds.data["episode"][rows].tolist()))
    assert kept == [0, 1, 3, 5, 6, 8, 9]
    assert training_rows(ds, []).all()


def _cfg(tmp_path, *extra):
    # the check enforced (the study's setting; the quick preset waives it), unless a test says otherwise
    extra = extra or ("filter.require_progress_check=true",)
    return validate(load_config([f"run.root={tmp_path}", "run.name=check", *extra]))


def _write_check(cfg, **check):
    out = run_dir(cfg) / "train_progress"
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "done.json", {"stage": "train_progress", "line": "", "config": {}})
    write_json_atomic(out / PROGRESS_CHECK, check)


FAILED = {"mae_heldout": 0.1234, "threshold": 0.05, "passed": False, "episodes": 10, "gamma": 0.998}


def test_a_failed_check_stops_the_filter_naming_the_error_and_the_threshold(tmp_path):
    cfg = _cfg(tmp_path)
    _write_check(cfg, **FAILED)
    # filter.run stops before it reads any data (there is no dataset in this run directory)
    with pytest.raises(filter_stage.ProgressCheckFailed, match=r"0\.123.*threshold 0\.05") as err:
        filter_stage.run(cfg)
    assert "10 held-out successful demos" in str(err.value)
    assert "filter.require_progress_check=false" in str(err.value)
    assert not (tmp_path / "check" / "filter").exists()


def test_the_check_can_be_waived_and_a_passed_check_goes_on(tmp_path):
    cfg = _cfg(tmp_path, "filter.require_progress_check=false")
    _write_check(cfg, **FAILED)
    assert filter_stage.require_progress_check(cfg)["mae_heldout"] == FAILED["mae_heldout"]
    cfg = _cfg(tmp_path)
    _write_check(cfg, **{**FAILED, "mae_heldout": 0.03, "passed": True})
    assert filter_stage.require_progress_check(cfg)["passed"] is True
    # past the check, a dataset without the failed-attempt labels is refused by name
    with pytest.raises(FileNotFoundError):  # no dataset at all in this run directory
        filter_stage.run(cfg)


def test_a_missing_or_uncheckable_check_is_refused(tmp_path):
    cfg = _cfg(tmp_path)
    (tmp_path / "check" / "train_progress").mkdir(parents=True)
    write_json_atomic(tmp_path / "check" / "train_progress" / "done.json", {"stage": "train_progress"})
    with pytest.raises(filter_stage.ProgressCheckFailed, match="missing.*force=\\[train_progress\\]"):
        filter_stage.require_progress_check(cfg)
    _write_check(cfg, **{**FAILED, "mae_heldout": None, "episodes": 0})
    with pytest.raises(filter_stage.ProgressCheckFailed, match="no held-out successful demo"):
        filter_stage.require_progress_check(cfg)


def test_the_filter_names_a_missing_failed_attempt_column(tmp_path):
    from torchrl_grrl.data import TrajectoryDataset, TrajectoryMetadata, terminal_success_reward
    from tensordict import TensorDict

    cfg = _cfg(tmp_path)
    _write_check(cfg, **{**FAILED, "mae_heldout": 0.03, "passed": True})
    from recipes.shoelace.demos import dataset_path

    td = TensorDict({"action": torch.zeros(4, 2), "suboptimal_label": torch.zeros(4, dtype=torch.bool)}, [4])
    TrajectoryDataset.create(dataset_path(cfg), [terminal_success_reward(td, True)], [TrajectoryMetadata("t", True)])
    with pytest.raises(KeyError, match="no 'failed_attempt_label' column"):
        filter_stage.run(cfg)
