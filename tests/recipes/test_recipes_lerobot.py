"""``data.source=lerobot:<path>``: collect_demos imports a LeRobot v3 dataset instead of teleoperating."""
import pytest
import torch

from recipes.shoelace import collect_demos
from recipes.shoelace.config import ConfigError, load_config, validate
from recipes.shoelace.demos import dataset_path
from recipes.shoelace.rollouts import add_last_action
from recipes.shoelace.rundir import fingerprint
from torchrl_grrl.data import (
    add_hindsight_failures,
    DatasetSpecError,
    export_lerobot,
    TrajectoryDataset,
    TrajectoryMetadata,
)

from recipes_helpers import tiny


def fake_demos(cfg, root, lengths=(12, 9), state_dim=None, failure="gave_up"):
    """Trajectories with this env's observation keys and shapes (random values), as a TED dataset."""
    spec, action_spec = collect_demos._env_spec(cfg)
    trajs = []
    for i, T in enumerate(lengths):
        torch.manual_seed(i)
        obs = spec.rand((T + 1,)).exclude(("observation", "last_action"), "language_instruction")
        if state_dim is not None:
            obs["observation", "state"] = torch.randn(T + 1, state_dim)
        td = obs[:-1].clone()
        td.update(action_spec.rand((T,)))
        td["next"] = obs[1:].clone()
        last = torch.arange(T).eq(T - 1).unsqueeze(-1)
        td["next", "reward"], td["next", "done"] = last.float(), last.clone()
        td["next", "terminated"], td["next", "truncated"] = last.clone(), torch.zeros_like(last)
        td["suboptimal_label"] = torch.rand(T) < 0.3
        td["failed_attempt_label"] = torch.rand(T) < 0.2
        trajs.append(add_last_action(td))
    meta = [TrajectoryMetadata("lace the shoe", True, retry_keyframes=(4,), extra={"num_steps": lengths[0]}),
            TrajectoryMetadata("lace the shoe", False, extra={"num_steps": lengths[1],
                                                              **({"failure": failure} if failure else {})})]
    ds = TrajectoryDataset.create(root, trajs, meta)
    add_hindsight_failures(ds)
    return TrajectoryDataset(root)


def test_collect_demos_imports_a_lerobot_dataset(tmp_path):
    base = validate(load_config(tiny(tmp_path)))
    ted = fake_demos(base, tmp_path / "ted")
    lerobot = export_lerobot(ted, tmp_path / "lerobot", fps=25)
    cfg = validate(load_config(tiny(tmp_path, f"data.source=lerobot:{lerobot}")))
    summary = collect_demos.run(cfg)
    ds = TrajectoryDataset(dataset_path(cfg))
    assert ds.metadata == ted.metadata  # hindsight failures came along, none added twice
    a, b = ted.data, ds.data
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for k in a.keys(True, True):
        torch.testing.assert_close(a[k].as_subclass(torch.Tensor), b[k].as_subclass(torch.Tensor), rtol=0, atol=0,
                                   equal_nan=True)
    assert summary["demos"] == 2 and summary["hindsight_failures"] == 1 and summary["demo_steps"] == 21
    assert summary["demo_success"] == 0.5 and summary["demo_stage_rates"]["picked"] is None
    # the source is part of collect_demos' fingerprint; the default is left out (runs made before the field resume)
    assert fingerprint(cfg, "collect_demos")["data.source"] == f"lerobot:{lerobot}"
    assert "data.source" not in fingerprint(base, "collect_demos")


def test_a_dataset_for_another_robot_is_refused_before_anything_is_written(tmp_path):
    base = validate(load_config(tiny(tmp_path)))
    lerobot = export_lerobot(fake_demos(base, tmp_path / "ted", state_dim=7), tmp_path / "lerobot", fps=25)
    cfg = validate(load_config(tiny(tmp_path, f"data.source=lerobot:{lerobot}")))
    with pytest.raises(DatasetSpecError, match=r"'observation/state' is \{'shape': \[7\]"):
        collect_demos.run(cfg)
    assert not dataset_path(cfg).exists() and not list(dataset_path(cfg).parent.glob("demos*"))


@pytest.mark.parametrize("source", ["lerobot:/nonexistent/dataset", "hub:lerobot/pusht"])
def test_bad_sources_fail_validation_naming_the_field(source):
    with pytest.raises(ConfigError, match="'data.source'"):
        validate(load_config([f"data.source={source}"]))


def test_the_progress_critic_trains_and_filters_an_imported_dataset(tmp_path):
    """The issue's acceptance: data.source=lerobot:<path>, then train_progress and filter as on recorded demos."""
    from recipes.shoelace import filter as filter_stage, train_progress
    from recipes.shoelace.rundir import run_stage

    base = validate(load_config(tiny(tmp_path)))
    # no operator's failure name on the failed demo (as in another robot's data)
    lerobot = export_lerobot(fake_demos(base, tmp_path / "ted", lengths=(40, 30), failure=None), tmp_path / "lerobot",
                             fps=25)
    cfg = validate(load_config(tiny(tmp_path, f"data.source=lerobot:{lerobot}", "train_progress.heldout_demos=0",
                                    "train_progress.baseline_steps=0")))
    for stage, fn in (("collect_demos", collect_demos.run), ("train_progress", train_progress.run),
                      ("filter", filter_stage.run)):
        run_stage(cfg, stage, fn, skip_done=True)
    ds = TrajectoryDataset(dataset_path(cfg))
    rho = ds.annotation("progress_distributional")
    assert rho.shape == (len(ds),) and bool(((rho >= 0) & (rho <= 1)).all())
    assert ds.annotation("suboptimal_distributional").dtype == torch.bool
    assert ds.metadata[1].extra["failure"] == "imported"
    assert list((tmp_path / "tiny" / "filter").glob("progress_*.png"))
