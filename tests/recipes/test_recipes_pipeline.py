"""The shoelace pipeline for real, on tiny settings: stage outputs, resume/skip, the report."""
import json

import pytest
import torch

from recipes.shoelace import collect_demos, demos, filter as filter_stage, pipeline, train_progress
from recipes.shoelace.config import load_config, STAGES, validate
from recipes.shoelace.rundir import run_stage

from recipes_helpers import tiny


def test_first_stages_produce_their_outputs_and_resume(tmp_path):
    cfg = validate(load_config(tiny(tmp_path, "collect_demos.num_demos=2", "collect_demos.workers=1",
                                    "collect_demos.checkpoint_every=1", "task.max_steps=60")))
    run_stage(cfg, "collect_demos", collect_demos.run, skip_done=True)
    from torchrl_grrl.data import TrajectoryDataset

    ds = TrajectoryDataset(demos.dataset_path(cfg))
    teleop = [m for m in ds.metadata if m.source == "teleop"]
    assert len(teleop) == 2 and all(m.labels_known for m in teleop)
    assert ds.data["next", "done"][ds.traj_start + ds.traj_length - 1].all()  # every trajectory ends done
    assert ds.data["next", "reward"].sum() == sum(m.success for m in ds.metadata)  # sparse terminal reward
    # the critic trains, checkpoints, and a rerun of a finished checkpoint does no more steps
    run_stage(cfg, "train_progress", train_progress.run, skip_done=True)
    out = tmp_path / "tiny" / "train_progress"
    assert (out / "critic_model.pt").is_file() and (out / "done.json").is_file()
    ck = torch.load(out / "checkpoint.pt", weights_only=False)
    assert ck["step"] == cfg.train_progress.steps
    run_stage(cfg, "filter", filter_stage.run, skip_done=True)
    ds = TrajectoryDataset(demos.dataset_path(cfg))
    rho = ds.annotation("progress_distributional")
    assert rho.shape == (len(ds),) and bool(((rho >= 0) & (rho <= 1)).all())
    table = json.loads((tmp_path / "tiny" / "filter" / "filter_quality.json").read_text())["models"]
    assert {"distributional", "scalar"} <= set(table)
    assert all(0.0 <= table[m]["auroc"] <= 1.0 for m in table)
    assert list((tmp_path / "tiny" / "filter").glob("progress_*.png"))


def test_the_whole_pipeline_end_to_end(tmp_path):
    """The CI smoke test of the README's main job: every stage on tiny settings (about a minute)."""
    cfg = validate(load_config(tiny(tmp_path)))
    result = pipeline.run_pipeline(cfg)
    run = tmp_path / "tiny"
    for stage in STAGES:
        assert (run / stage / "done.json").is_file(), stage
    for v in cfg.train_policy.variants:
        assert (run / "train_policy" / v / "policy_model.pt").is_file()
        res = json.loads((run / "evaluate" / f"{v}.json").read_text())
        assert len(res["episodes"]) == cfg.evaluate.episodes
        s = res["summary"]
        # stage flags are latched in order: a later stage never exceeds an earlier one
        rates = [s[k]["rate"] for k in ("picked", "threaded", "pulled_tight")]
        assert rates == sorted(rates, reverse=True)
        assert s["success"]["ci95"][0] <= s["success"]["rate"] <= s["success"]["ci95"][1]
    online = json.loads((run / "steer" / "online.json").read_text())
    assert len(online["episodes"]) >= cfg.steer.rounds * cfg.steer.episodes_per_round
    assert len(online["evals"]) == cfg.steer.rounds  # eval_every=1
    assert sorted(run.glob("warmup/rollouts/batch_*.pt")) and (run / "warmup" / "agent.pt").is_file()
    # the re-alignment check on held-out warm-up episodes, and the online curve per round
    check = json.loads((run / "warmup" / "realign_check.json").read_text())
    assert check["heldout_episodes"] >= 1 and check["heldout_loss_before"] > 0 and check["heldout_loss_after"] > 0
    assert check["improved"] == (check["heldout_loss_after"] < check["heldout_loss_before"])
    curve = json.loads((run / "steer" / "online_curve.json").read_text())
    assert curve["start_from"] == "filtered_mirror" and 1 <= len(curve["round"]) <= cfg.steer.rounds + 1
    assert all(len(curve[k]) == len(curve["round"]) for k in ("env_steps", "episodes", "success", "eval_success"))
    assert curve["env_steps"] == sorted(curve["env_steps"]) and curve["episodes"][-1] == len(online["episodes"])
    assert (run / "steer" / "online_curve.png").is_file()
    # the report parses: its sections, one success-table row per policy, every image it links exists
    text = (run / "report" / "report.md").read_text()
    for heading in ("## Success of every stage", "## Online steering", "## Progress model and filter quality",
                    "## Rollouts", "## Calibration", "## Stages"):
        assert heading in text
    rows = [line for line in text.splitlines() if line.startswith("| BC") or line.startswith("| + online")]
    assert len(rows) == 4 and all(line.count("|") == 8 for line in rows)
    assert "45.7" in text and "83.3" in text and "state-only" in text
    # the "Produced by" line names the stack every stage ran with
    from importlib.metadata import version

    produced = next(line for line in text.splitlines() if line.startswith("Produced by:"))
    for name in ("torch", "torchrl", "tensordict", "mujoco", "dm-control", "numpy"):
        assert f"{name} {version(name)}" in produced, (name, produced)
    import re

    from matplotlib.image import imread

    images = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert "stage_success.png" in images and "online_success.png" in images
    for name in images:
        assert imread(run / "report" / name).ndim == 3
    # mirrored BC batches: the chunk target is mirrored with the state and action (its first step is the action)
    from torchrl_grrl.data import TrajectoryDataset

    from recipes.shoelace.train_policy import make_bc_sampler

    mirror_p, cfg.train_policy.mirror_p = cfg.train_policy.mirror_p, 1.0
    sample, _ = make_bc_sampler(cfg, TrajectoryDataset(demos.dataset_path(cfg)), "filtered_mirror")
    batch = sample()
    torch.testing.assert_close(batch["vla_action", "chunk"][:, 0], batch["action"])
    cfg.train_policy.mirror_p = mirror_p
    # everything is done: a second pipeline run skips every stage
    again = pipeline.run_pipeline(cfg)
    assert all(info.get("skipped") for info in again["stages"].values())


FULL_TINY = [
    "preset=full", "collect_demos.num_demos=2", "collect_demos.workers=1", "collect_demos.checkpoint_every=1",
    "task.max_steps=40", "env.cameras=[head]", "env.image_size=32", "model.d_model=32", "model.num_heads=2",
    "model.backbone_layers=2", "model.mlp_ratio=2", "train_progress.steps=4", "train_progress.batch_slices=2",
    "train_progress.baseline_steps=0", "train_policy.steps=4", "train_policy.batch_size=4", "evaluate.episodes=1",
    "evaluate.workers=1", "torch_threads=1", "warmup.episodes=1", "warmup.workers=1", "warmup.realign_updates=2",
    "steer.rounds=1", "steer.episodes_per_round=1", "steer.updates_per_round=2", "steer.workers=1",
    "steer.batch_slices=2", "steer.steps_per_batch=20", "steer.eval_every=0",
]


@pytest.mark.slow
def test_the_full_preset_code_path_runs_with_a_tiny_transformer_and_cameras(tmp_path):
    """preset=full (GRRLModel, camera images, instructions) shrunk to run on a CPU in about a minute."""
    cfg = validate(load_config([f"run.root={tmp_path}", "run.name=full_tiny", *FULL_TINY]))
    assert cfg.model.kind == "grrl" and cfg.env.pixels
    pipeline.run_pipeline(cfg)
    run = tmp_path / "full_tiny"
    for stage in STAGES:
        assert (run / stage / "done.json").is_file(), stage
    text = (run / "report" / "report.md").read_text()
    assert "frames_steered.png" in text and "state-only" not in text
    from matplotlib.image import imread

    for v in (*cfg.train_policy.variants, "steered"):
        assert imread(run / "report" / f"frames_{v}.png").ndim == 3
