"""The shoelace pipeline for real, on tiny settings: stage outputs, resume/skip, the report."""
import json

import pytest
import torch

from recipes.shoelace import collect_demos, demos, filter as filter_stage, pipeline, train_progress
from recipes.shoelace.config import load_config, STAGES, validate
from recipes.shoelace.rundir import run_stage

from recipes_helpers import check_summary_schema, tiny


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
    # both ground-truth columns, the failed attempts a part of all labels
    failed, label = ds.data["failed_attempt_label"], ds.data["suboptimal_label"]
    assert failed.dtype == torch.bool and failed.shape == label.shape == (len(ds),)
    assert not (failed & ~label).any()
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
    # another progress model and drop window (the ablation keys): its drops over 5 steps, its mask filters
    from torchrl_grrl.data.progress import window_max_drop

    c = validate(load_config(tiny(tmp_path, "collect_demos.num_demos=2", "collect_demos.workers=1",
                                  "collect_demos.checkpoint_every=1", "task.max_steps=60",
                                  "filter.model=scalar", "filter.window=5", "filter.delta=0.0")))
    summary = run_stage(c, "filter", filter_stage.run, force=True)["summary"]
    q = json.loads((tmp_path / "tiny" / "filter" / "filter_quality.json").read_text())
    assert q["model"] == "scalar" and q["window"] == 5 and summary["model"] == "scalar"
    ds = TrajectoryDataset(demos.dataset_path(c))
    episode = ds.data["episode"].clone()
    expected = window_max_drop(ds.annotation("progress_scalar").clone(), episode, 5)
    torch.testing.assert_close(ds.annotation("drop_scalar").clone(), expected)
    keep = demos.keep_mask(ds, "scalar")
    assert torch.equal(keep, demos.teleop_rows(ds) & ~(expected > 0.0))
    assert summary["kept_fraction"] == pytest.approx(float(keep.sum()) / float(demos.teleop_rows(ds).sum()))
    # a train_progress without baselines (train_progress.baseline_steps=0 saves none): a clear error, no scoring
    torch.save({}, tmp_path / "tiny" / "train_progress" / "baselines.pt")
    d = validate(load_config(tiny(tmp_path, "collect_demos.num_demos=2", "collect_demos.workers=1",
                                  "collect_demos.checkpoint_every=1", "task.max_steps=60", "filter.model=regression")))
    with pytest.raises(ValueError, match="filter.model=regression.*no regression progress model"):
        filter_stage.run(d)
    # BC trainings in worker processes give the weights the sequential stage gives (on the filter as it was
    # last made: a stage is not run on upstream stages made with another config)
    from recipes.shoelace import train_policy

    def policies(workers):
        c = validate(load_config(tiny(tmp_path, "collect_demos.num_demos=2", "collect_demos.workers=1",
                                      "collect_demos.checkpoint_every=1", "task.max_steps=60",
                                      "filter.model=scalar", "filter.window=5", "filter.delta=0.0",
                                      "train_policy.variants=[all,oracle_filtered]", "train_policy.seeds=[0,1]",
                                      "steer.start_from=best", f"train_policy.workers={workers}")))
        run_stage(c, "train_policy", train_policy.run, force=True)
        root = tmp_path / "tiny" / "train_policy"
        return {p.relative_to(root): torch.load(p, weights_only=False) for p in sorted(root.glob("*/seed_*/policy_model.pt"))}

    sequential, parallel = policies(1), policies(2)
    assert len(sequential) == 4 and sequential.keys() == parallel.keys()
    for k in sequential:
        a, b = sequential[k]["state_dict"], parallel[k]["state_dict"]
        assert a.keys() == b.keys() and all(torch.equal(a[n], b[n]) for n in a), k


#: the evaluation protocol on tiny sizes: two training seeds, both noise passes (one worker: no spawn per pass)
PROTOCOL = ["train_policy.seeds=[0,1]", "evaluate.noise=[zero,sample]", "evaluate.workers=1"]


def test_demo_records_and_their_hindsight_prefixes_carry_the_failed_attempts(tmp_path):
    """A quick-config demo that succeeds after a retry: the dataset stores its failed-attempt
    steps as the operator labelled them, and the hindsight prefix (up to the retry keyframe)
    keeps them, ending inside the failed attempt."""
    from bytemini import make_env
    from bytemini.teleop import FAILED_ATTEMPT_KEY, collect_episode

    from recipes.shoelace.rollouts import env_kwargs, last_action_transform, teleop_noise
    from torchrl.envs import TransformedEnv
    from torchrl_grrl.data import TrajectoryDataset, add_hindsight_failures

    cfg = validate(load_config([f"run.root={tmp_path}"]))  # the quick config's task and operator
    env = make_env(**env_kwargs(cfg))
    for seed in (0, 17, 19):  # noisy quick-config demos that retry and succeed (the first that does)
        td, meta = collect_episode(env, seed=seed, noise=teleop_noise(cfg))
        if meta["success"] and meta["retry_keyframes"]:
            break
    else:
        pytest.fail("no successful demo with a retry among the seeds tried")
    traj, info = collect_demos.to_dataset_record(td, meta)
    spec = TransformedEnv(make_env(**env_kwargs(cfg)), last_action_transform()).observation_spec
    ds = TrajectoryDataset.create(tmp_path / "demos", [traj], [info], env_spec=spec)
    add_hindsight_failures(ds)
    col = ds.trajectory(0)["failed_attempt_label"]
    assert col.shape == (td.shape[0],) and torch.equal(col, td[FAILED_ATTEMPT_KEY][:, 0])
    assert col.any() and not (col & ~ds.trajectory(0)["suboptimal_label"]).any()
    k = meta["retry_keyframes"][0]
    prefix = ds.trajectory(1)
    assert ds.metadata[1].source == "hindsight" and prefix.shape == (k,)
    assert torch.equal(prefix["failed_attempt_label"], col[:k]) and prefix["failed_attempt_label"][-1]


def test_the_whole_pipeline_end_to_end(tmp_path):
    """The CI smoke test of the README's main job: every stage on tiny settings (a minute or two)."""
    cfg = validate(load_config(tiny(tmp_path, *PROTOCOL)))
    result = pipeline.run_pipeline(cfg)
    run = tmp_path / "tiny"
    for stage in STAGES:
        assert (run / stage / "done.json").is_file(), stage
    results = json.loads((run / "evaluate" / "results.json").read_text())
    assert results["seeds"] == [0, 1] and results["noise"] == ["zero", "sample"]
    assert results["best"] in cfg.train_policy.variants
    for v in cfg.train_policy.variants:
        # one policy per training seed; the variant's own path is its first seed's (the online stages read it)
        for seed in (0, 1):
            assert (run / "train_policy" / v / f"seed_{seed}" / "policy_model.pt").is_file()
        assert (run / "train_policy" / v / "policy_model.pt").read_bytes() == \
            (run / "train_policy" / v / "seed_0" / "policy_model.pt").read_bytes()
        pol = results["policies"][v]
        assert pol["policy"] == f"train_policy/{v}/policy_model.pt" and pol["steer_seed"] == 0
        for seed in (0, 1):
            entry = pol["seeds"][str(seed)]
            assert (run / entry["policy"]).is_file()
            for noise in ("zero", "sample"):
                res = json.loads((run / entry["noise"][noise]["file"]).read_text())
                # one record per fixed layout, the same layouts for every policy and pass
                assert [r["layout"] for r in res["episodes"]] == list(range(cfg.evaluate.episodes))
                assert [r["env_seed"] for r in res["episodes"]] == \
                    [r["env_seed"] for r in json.loads((run / pol["seeds"]["0"]["noise"]["zero"]["file"])
                                                       .read_text())["episodes"]]
                s = res["summary"]
                # stage flags are latched in order: a later stage never exceeds an earlier one
                rates = [s[k]["rate"] for k in ("picked", "threaded", "pulled_tight")]
                assert rates == sorted(rates, reverse=True)
                assert s["success"]["ci95"][0] <= s["success"]["rate"] <= s["success"]["ci95"][1]
                assert set(res["clips"]) == {"success", "failure"}
        assert pol["summary"]["episodes"] == 2 * cfg.evaluate.episodes  # pooled over the two seeds
    online = json.loads((run / "steer" / "online.json").read_text())
    assert len(online["episodes"]) >= cfg.steer.rounds * cfg.steer.episodes_per_round
    assert len(online["evals"]) == cfg.steer.rounds  # eval_every=1
    assert sorted(run.glob("warmup/rollouts/batch_*.pt")) and (run / "warmup" / "agent.pt").is_file()
    # the re-alignment check on held-out warm-up episodes, and the online curve per round
    check = json.loads((run / "warmup" / "realign_check.json").read_text())
    assert check["heldout_episodes"] >= 1 and check["heldout_loss_before"] > 0 and check["heldout_loss_after"] > 0
    assert check["heldout_return_loss_before"] >= 0 and 0 <= check["heldout_value_mae_after"] <= 1
    assert check["improved"] == (check["heldout_return_loss_after"] < check["heldout_return_loss_before"])
    curve = json.loads((run / "steer" / "online_curve.json").read_text())
    assert curve["start_from"] == "filtered_mirror" and 1 <= len(curve["round"]) <= cfg.steer.rounds + 1
    assert all(len(curve[k]) == len(curve["round"]) for k in ("env_steps", "episodes", "success", "eval_success"))
    assert curve["env_steps"] == sorted(curve["env_steps"]) and curve["episodes"][-1] == len(online["episodes"])
    assert (run / "steer" / "online_curve.png").is_file()
    # summary.json: exactly the schema; the rows this run made are filled in, the others null
    summary = json.loads((run / "report" / "summary.json").read_text())
    check_summary_schema(summary)
    for name in (*cfg.train_policy.variants, "steered"):
        row = summary["rows"][name]
        assert row["episodes"] == cfg.evaluate.episodes and row["seeds"] == (1 if name == "steered" else 2)
    assert summary["rows"]["oracle_filtered"]["success"] is not None
    assert summary["paired_p"]["filtered_vs_all"] is not None
    assert summary["paired_p"]["steered_vs_filtered_mirror"] is not None
    # records.json: the same outcomes as the rows' rates, on the run's layouts (what demo_sets pools)
    records = json.loads((run / "report" / "records.json").read_text())
    assert records["summary"] == summary and len(records["env_seeds"]) == cfg.evaluate.episodes
    for name in (*cfg.train_policy.variants, "steered"):
        m = records["rows"][name]["passes"]["zero"]["success"]
        assert sum(map(sum, m)) / sum(map(len, m)) == pytest.approx(summary["rows"][name]["success"])
    # the report parses: its sections, one results-table row per row of the issue, every image it links exists
    text = (run / "report" / "report.md").read_text()
    for heading in ("## Results", "### Paired tests between consecutive rows", "## Online steering",
                    "## Progress model and filter quality", "## Videos", "## Task settings and demonstrations",
                    "## Stages"):
        assert heading in text
    lines = text.splitlines()
    table = lines[lines.index(next(line for line in lines if line.startswith("| policy | success, ε = 0"))) + 2:]
    table = table[: table.index("")]
    assert len(table) == 5 and all(line.count("|") == 7 for line in table)
    assert "45.7" in text and "83.3" in text and "CALIBRATION" not in text
    # the "Produced by" line names the stack every stage ran with
    from importlib.metadata import version

    produced = next(line for line in text.splitlines() if line.startswith("Produced by:"))
    for name in ("torch", "torchrl", "tensordict", "mujoco", "dm-control", "numpy"):
        assert f"{name} {version(name)}" in produced, (name, produced)
    import re

    from matplotlib.image import imread
    from PIL import Image

    images = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert "stage_success.png" in images and "online_success.png" in images
    for name in [i for i in images if i.endswith(".png")]:
        assert imread(run / "report" / name).ndim == 3
    # videos: every row has a head-camera GIF of a success and/or a failure, each small, replaying its episode
    gifs = [i for i in images if i.endswith(".gif")]
    for name in (*cfg.train_policy.variants, "steered"):
        assert any(g.startswith(f"videos/{name}_") for g in gifs), name
    for g in gifs:
        path = run / "report" / g
        assert path.stat().st_size < 1_000_000
        with Image.open(path) as im:
            assert im.n_frames >= 2 and im.size == (128, 128)
    assert "the replay's outcome differs" not in text
    # mirrored BC batches: the chunk target is mirrored with the state and action (its first step is the action)
    from torchrl_grrl.data import TrajectoryDataset

    from recipes.shoelace.train_policy import make_bc_sampler

    mirror_p, cfg.train_policy.mirror_p = cfg.train_policy.mirror_p, 1.0
    sample, _ = make_bc_sampler(cfg, TrajectoryDataset(demos.dataset_path(cfg)), "filtered_mirror")
    batch = sample()
    torch.testing.assert_close(batch["vla_action", "chunk"][:, 0], batch["action"])
    cfg.train_policy.mirror_p = mirror_p
    # train_policy.cut_chunks reaches the sampler: with steps 10-14 of the first demo removed, the chunk of
    # step 8 stops after two steps and that of step 9 after its own
    from recipes.shoelace import train_policy as train_module

    ds = TrajectoryDataset(demos.dataset_path(cfg))
    keep = train_module.variant_keep(ds, "all").clone()
    assert keep[:15].all() and (ds.data["episode"][:15] == ds.data["episode"][0]).all()
    keep[10:15] = False
    variant_keep, train_module.variant_keep = train_module.variant_keep, lambda *a, **k: keep
    batch_size, cfg.train_policy.batch_size = cfg.train_policy.batch_size, 50 * len(ds)  # every kept row drawn
    try:
        for cut in (True, False):
            cfg.train_policy.cut_chunks = cut
            batch = make_bc_sampler(cfg, ds, "all")[0]()
            for t, valid in ((8, 2), (9, 1)):
                pad = batch["action_is_pad"][batch["index"] == t]
                assert pad.numel() and (pad.sum(-1) == (cfg.chunk_len - valid if cut else 0)).all(), (cut, t)
    finally:
        train_module.variant_keep = variant_keep
        cfg.train_policy.cut_chunks, cfg.train_policy.batch_size = False, batch_size
    # everything is done: a second pipeline run skips every stage
    again = pipeline.run_pipeline(cfg)
    assert all(info.get("skipped") for info in again["stages"].values())
    # resumable per (variant, seed): an interrupted train_policy retrains only the policy it had not finished,
    # an interrupted evaluate evaluates only the (policy, pass) files it had not written
    from recipes.shoelace import evaluate as evaluate_stage, train_policy as train_stage

    for stage in ("train_policy", "evaluate"):
        (run / stage / "done.json").unlink()
    (run / "train_policy" / "all" / "seed_1" / "policy_model.pt").unlink()
    (run / "train_policy" / "all" / "seed_1" / "checkpoint.pt").unlink()
    kept = (run / "evaluate" / "filtered" / "seed_0_zero.json").stat().st_mtime_ns
    (run / "evaluate" / "filtered" / "seed_1_sample.json").unlink()
    info = run_stage(cfg, "train_policy", train_stage.run)
    resumed = {(v, s): r.get("resumed", False) for v, vr in info["summary"]["variants"].items()
               for s, r in vr["seeds"].items()}
    assert [k for k, done in resumed.items() if not done] == [("all", "1")]
    run_stage(cfg, "evaluate", evaluate_stage.run)
    assert (run / "evaluate" / "filtered" / "seed_1_sample.json").is_file()
    assert (run / "evaluate" / "filtered" / "seed_0_zero.json").stat().st_mtime_ns == kept  # not evaluated again
    # the warm-up from every offline checkpoint: each (variant, seed) rolled out, its batches tagged with it
    import shutil

    from recipes.shoelace import warmup as warmup_stage

    shutil.rmtree(run / "warmup")
    offline = validate(load_config(tiny(tmp_path, *PROTOCOL, "warmup.source=offline", "warmup.episodes=8")))
    done = run_stage(offline, "warmup", warmup_stage.run)
    info = done["summary"]
    names = {f"{v} seed {s}" for v in offline.train_policy.variants for s in (0, 1)}
    assert set(info["per_source"]) == names and all(c["episodes"] >= 1 for c in info["per_source"].values())
    batches = [torch.load(p, weights_only=False) for p in sorted((run / "warmup" / "rollouts").glob("batch_*.pt"))]
    assert batches[0]["source"] == ["filtered_mirror", 0]  # the steered policy first
    assert info["episodes"] >= 8 and "8 offline policies" in done["line"]


def test_evaluate_pauses_at_its_time_limit_and_the_same_command_continues(tmp_path, monkeypatch):
    """A study part: ``evaluate.time_limit_min`` stops the stage resumably (no done.json, later stages wait)."""
    from recipes.shoelace import evaluate as evaluate_stage, rundir

    calls = []

    def fake_evaluate(cfg, policy, facts, *, name, episodes, seed, frames_path=None):
        from recipes.shoelace.rollouts import summarize_records

        calls.append(name)
        recs = [{"layout": j, "env_seed": j, "picked": False, "threaded": False, "handed_over": False,
                 "pulled_tight": False, "success": False, "length": 1, "finished": True, "failure": "none"}
                for j in range(episodes)]
        return {"summary": summarize_records(recs), "episodes": recs, "clips": {"success": None, "failure": None}}

    monkeypatch.setattr(evaluate_stage, "evaluate_policy", fake_evaluate)
    monkeypatch.setattr(evaluate_stage, "load_model", lambda path: torch.nn.Identity())
    monkeypatch.setattr(evaluate_stage, "env_facts", lambda cfg: {})
    monkeypatch.setattr("torchrl_grrl.modules.flow_policy", lambda model, noise: None)
    base = tiny(tmp_path, "train_policy.seeds=[0,1]", "evaluate.noise=[zero,sample]")
    def dummy(stage):
        return lambda cfg: rundir.stage_dir(cfg, stage) and {"line": "ok"}

    fns = {s: dummy(s) for s in STAGES}
    fns["evaluate"] = evaluate_stage.run
    monkeypatch.setattr(pipeline, "stage_functions", lambda: fns)
    cfg = validate(load_config(base + ["evaluate.time_limit_min=0.000001"]))
    out = pipeline.run_pipeline(cfg)
    assert out["paused"] == "evaluate" and "1 of 16" in out["reason"]
    assert rundir.read_done(cfg, "evaluate") is None and rundir.read_done(cfg, "warmup") is None
    # the next part continues where it stopped (the limit is not part of the stage's fingerprint)
    out = pipeline.run_pipeline(validate(load_config(base)))
    assert "paused" not in out and len(calls) == 16 and len(set(calls)) == 16
    assert calls[:8] == [c for c in calls if c.endswith("ε=zero")]  # every ε = 0 pass before any sampled one
    assert rundir.read_done(cfg, "report") is not None
    # the stage's record counts both invocations: the paused one and the one that finished it
    done = rundir.read_done(cfg, "evaluate")
    inv = done["invocations"]
    assert len(inv) == 2 and inv[0].get("paused") and not inv[1].get("paused")
    assert done["wall_s"] == pytest.approx(sum(i["wall_s"] for i in inv), abs=0.2) and done["command"] == inv[1]["command"]
    assert len(rundir.read_done(cfg, "warmup")["invocations"]) == 1


FULL_TINY = [
    "preset=full", "collect_demos.num_demos=2", "collect_demos.workers=1", "collect_demos.checkpoint_every=1",
    "task.max_steps=40", "collect_demos.max_steps=null", "env.cameras=[head]", "env.image_size=32", "model.d_model=32", "model.num_heads=2",
    "model.backbone_layers=2", "model.mlp_ratio=2", "train_progress.steps=4", "train_progress.batch_slices=2",
    "train_progress.baseline_steps=0", "filter.require_progress_check=false", "train_policy.steps=4", "train_policy.batch_size=4", "evaluate.episodes=1",
    "evaluate.workers=1", "torch_threads=1", "warmup.episodes=1", "warmup.workers=1", "warmup.realign_updates=2",
    "steer.rounds=1", "steer.episodes_per_round=1", "steer.updates_per_round=2", "steer.workers=1",
    "steer.batch_slices=2", "steer.steps_per_batch=20", "steer.eval_every=0",
]


def test_the_full_preset_code_path_runs_with_a_tiny_transformer_and_cameras(tmp_path):
    """preset=full (GRRLModel, camera images, instructions) shrunk to run on a CPU in under a minute.

    In the default suite (about 42 s on the 2-core CPU): as a slow test it broke unnoticed for two
    sessions (a dropped instruction in dual sampling, the report's realignment and camera sentences).
    """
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
        assert f"videos/{v}_failure.gif" in text or f"videos/{v}_success.gif" in text


def test_the_operator_records_under_its_own_time_budget_and_the_policies_keep_the_tasks(tmp_path):
    from recipes.shoelace.rollouts import env_kwargs

    cfg = validate(load_config(tiny(tmp_path, "task.max_steps=60", "collect_demos.max_steps=70")))
    assert collect_demos.demo_env_kwargs(cfg)["config"].max_steps == 70
    assert env_kwargs(cfg)["config"].max_steps == 60  # evaluation, warm-up and steering keep the task's limit
    cfg = validate(load_config(tiny(tmp_path, "task.max_steps=60")))  # null: the task's limit
    assert collect_demos.demo_env_kwargs(cfg)["config"].max_steps == 60
