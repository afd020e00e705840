"""Config composition and validation, the run-directory contract (skip, force, refuse stale), resume."""
import json

import numpy as np

import pytest
import torch

from recipes.shoelace import pipeline, rundir
from recipes.shoelace.config import ConfigError, load_config, STAGES, validate
from recipes.shoelace.rollouts import wilson
from recipes.shoelace.rundir import run_stage
from recipes.shoelace.training import train_loop

from recipes_helpers import tiny


def test_quick_is_the_default_and_validates():
    cfg = validate(load_config([]))
    assert cfg.preset_name == "quick" and cfg.run.name == "quick"
    assert cfg.model.kind == "mlp" and cfg.env.pixels is False
    assert list(cfg.stages) == list(STAGES)


def test_full_preset_composes_validates_and_builds_the_grrl_model():
    cfg = validate(load_config(["preset=full"]))
    assert cfg.model.kind == "grrl" and cfg.env.pixels and cfg.run.name == "full"
    assert cfg.chunk_len == 16 and cfg.collect_demos.num_demos == 400
    from recipes.shoelace.models import build_model
    from torchrl_grrl.modules import GRRLModel

    model = build_model(cfg, state_dim=48, privileged_dim=163, action_dim=17, cameras=tuple(cfg.env.cameras),
                        image_size=(64, 64), instructions=["thread the left end of the lace through the second "
                                                           "eyelet on the right"])
    assert isinstance(model, GRRLModel)
    assert model.config.cameras == ("head", "left_wrist", "right_wrist") and model.config.d_model == 256


@pytest.mark.parametrize("override, field", [
    ("collect_demos.num_demos=0", "collect_demos.num_demos"),
    ("task.difficulty=1.5", "task.difficulty"),
    ("filter.model=oracle", "filter.model"),
    ("filter.window=0", "filter.window"),
    ("task.target_eyelets=[0]", "task.target_eyelets"),
    ("task.target_ends=[up]", "task.target_ends"),
    ("teleop.miss_prob=-0.1", "teleop.miss_prob"),
    ("teleop.hesitation_steps=[5,2]", "teleop.hesitation_steps"),
    ("logger=stdout", "logger"),
    ("force=[colect_demos]", "force"),
    ("stages=[filter,collect_demos]", "stages"),
    ("steer.batch_slices=3", "steer.batch_slices"),
    ("executor.execute_steps=11", "executor.execute_steps"),
    ("executor.kind=ensemble", "executor.kind"),
    ("task.eyelet_radius=0.004", "task.eyelet_radius"),
    ("task.eyelet_radius=0.016", "task.eyelet_radius"),  # overlaps its neighbours at the default pitch
    ("task.grasp_capture=0.05", "task.grasp_capture"),
    ("executor.ensemble_decay=fast", "executor.ensemble_decay"),
    ("train_policy.variants=[filtered,all]", "train_policy.variants"),
    ("train_policy.variants=[mirror]", "train_policy.variants"),
    ("train_policy.variants=[filtered_mirror,oracle_filtered]", "train_policy.variants"),
    ("train_policy.seeds=[0,0]", "train_policy.seeds"),
    ("train_policy.seeds=[-1]", "train_policy.seeds"),
    ("train_policy.seeds=[]", "train_policy.seeds"),
    ("evaluate.noise=[sample,zero]", "evaluate.noise"),
    ("evaluate.noise=[zero,zero]", "evaluate.noise"),
    ("evaluate.time_limit_min=0", "evaluate.time_limit_min"),
    ("train_policy.ema_decay=1.0", "train_policy.ema_decay"),
    ("train_policy.lr_schedule=linear", "train_policy.lr_schedule"),
    ("model.command_features=maybe", "model.command_features"),
    ("evaluate.noise=gaussian", "evaluate.noise"),
    ("gamma=1.5", "gamma"),
    ("collect_demos.max_steps=0", "collect_demos.max_steps"),
    ("model.egocentric_readers=critic", "model.egocentric_readers"),
    ("model.hidden=[0]", "model.hidden"),
    ("env=pixels", "model.kind"),  # the MLP model cannot read cameras
    ("train_progress.lr=abc", "train_progress.lr"),
    ("device=nonsense", "device"),
    ("collector.backend=dask", "collector.backend"),
    ("collector.ray_address=headnode", "collector.ray_address"),  # no port
    ("collector.ray_address=10.0.0.1:99999", "collector.ray_address"),
    ("collector.ray_address=http://10.0.0.1:6379", "collector.ray_address"),
    ("collector.ray_address=ray://10.0.0.1:10001", "collector.ray_address"),  # Ray Client: not supported
    ("collector.ray_num_cpus_per_worker=0", "collector.ray_num_cpus_per_worker"),
    ("collector.ray_connect_timeout_s=-1", "collector.ray_connect_timeout_s"),
])
def test_bad_values_fail_before_any_work_naming_the_field(override, field):
    with pytest.raises(ConfigError, match=f"'{field}'"):
        validate(load_config([override]))


@pytest.mark.parametrize("overrides, message", [
    # 1 == True and 0 == False: validation passed them, then forced_stages raised TypeError mid-pipeline
    (["force=1"], r"'force' must be true, false, a stage or a list of stages .*, got 1\."),
    (["force=0"], r"'force' must be true, false, a stage or a list of stages .*, got 0\."),
    (["force=1.0"], r"'force' must be .*, got 1\.0\."),
    (["force=[1]"], r"'force' lists unknown stages \[1\]"),
    # a forced stage that does not run was ignored silently (and the stages after it skipped as done)
    (["stages=[evaluate,report]", "force=[train_policy]"],
     r"'force' names \['train_policy'\], not in stages=\['evaluate', 'report'\].*, got \['train_policy'\]\."),
    (["stages=[report]", "force=filter"], r"'force' names \['filter'\], not in stages=\['report'\].*, got 'filter'\."),
    # the run dir would be run.root itself, or its parent (next to other runs and sweeps/)
    (["run.name=."], r"'run.name' must be a non-empty folder name .*, got '\.'\."),
    (["run.name=.."], r"'run.name' must be a non-empty folder name .*, got '\.\.'\."),
    (["run.name=a/b"], r"'run.name' must be a non-empty folder name .*, got 'a/b'\."),
    # every warm-up episode held out: none to re-align on, and the stage died late ('both buffers are empty')
    (["warmup.heldout_every=1"], r"'warmup.heldout_every' must be 0 \(no held-out check\) or >= 2 .*, got 1\."),
])
def test_values_that_failed_late_or_were_ignored_are_refused_naming_key_and_value(overrides, message):
    with pytest.raises(ConfigError, match=message):
        validate(load_config(overrides))


def test_the_force_and_name_forms_that_mean_something_still_validate():
    from recipes.shoelace.config import forced_stages

    for overrides, forced in ((["force=true"], set(STAGES)), (["force=false"], set()), (["force=all"], set(STAGES)),
                              (["force=null"], set()), (["force=report"], {"report"}),
                              (["stages=[evaluate,report]", "force=[evaluate]"], {"evaluate"}),
                              (["stages=[filter]", "force=true"], set(STAGES))):
        assert forced_stages(validate(load_config(overrides))) == forced, overrides
    for overrides in (["run.name=a.b"], ["run.name=..x"], ["warmup.heldout_every=0"], ["warmup.heldout_every=2"]):
        validate(load_config(overrides))


def test_the_study_preset_has_the_protocols_power_and_quick_stays_small():
    study = validate(load_config(["preset=study"]))
    assert study.run.name == "study" and study.model.kind == "mlp" and study.env.pixels is False
    assert study.evaluate.episodes >= 100 and len(study.train_policy.seeds) >= 3
    assert list(study.evaluate.noise) == ["zero", "sample"]
    assert list(study.train_policy.variants) == ["all", "filtered", "oracle_filtered", "filtered_mirror"]
    quick = validate(load_config([]))
    assert list(quick.train_policy.seeds) == [0] and quick.evaluate.episodes <= 20
    assert list(quick.evaluate.noise) == ["zero"]
    # both presets gate their filter on the held-out progress check, as the default does (it passed on both
    # committed runs, read given success)
    assert study.filter.require_progress_check is True and quick.filter.require_progress_check is True
    assert validate(load_config(["preset=full"])).filter.require_progress_check is True
    # a study part's time limit is not part of what evaluate produces: changing it never invalidates a run
    from recipes.shoelace.rundir import fingerprint

    limited = validate(load_config(["preset=study", "evaluate.time_limit_min=80"]))
    assert fingerprint(limited, "evaluate") == fingerprint(study, "evaluate")


def test_bad_grrl_sizes_name_the_field():
    with pytest.raises(ConfigError, match="'model.num_heads'"):
        validate(load_config(["preset=full", "model.num_heads=7"]))


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-CUDA message")
def test_cuda_device_without_cuda():
    with pytest.raises(ConfigError, match="'device'"):
        validate(load_config(["device=cuda"]))


def test_wilson_interval_matches_the_closed_form():
    # k = 0: upper bound z^2 / (n + z^2); k = n: lower bound n / (n + z^2)
    z = 1.96
    assert wilson(0, 10) == pytest.approx((0.0, z * z / (10 + z * z)))
    assert wilson(10, 10)[0] == pytest.approx(10 / (10 + z * z))
    lo, hi = wilson(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)


def _dummy_stages(calls):
    def make(stage):
        def fn(cfg):
            calls.append(stage)
            (rundir.stage_dir(cfg, stage) / "out.txt").write_text(stage)
            return {"line": f"{stage} ran"}
        return fn
    return {s: make(s) for s in STAGES}


def test_pipeline_skips_done_stages_and_redoes_forced_ones_and_their_successors(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(pipeline, "stage_functions", lambda: _dummy_stages(calls))
    cfg = validate(load_config(tiny(tmp_path)))
    pipeline.run_pipeline(cfg)
    assert calls == list(STAGES)
    for s in STAGES:
        info = json.loads((tmp_path / "tiny" / s / "done.json").read_text())
        assert info["line"] == f"{s} ran"
    calls.clear()
    again = pipeline.run_pipeline(cfg)  # the same config object: the first run must not have changed it
    assert calls == [] and all(i["skipped"] for i in again["stages"].values())  # all done: nothing reruns
    pipeline.run_pipeline(validate(load_config(tiny(tmp_path, "force=[filter]"))))
    assert calls == list(STAGES[STAGES.index("filter"):])
    calls.clear()
    pipeline.run_pipeline(validate(load_config(tiny(tmp_path, "force=true"))))
    assert calls == list(STAGES)


def test_a_done_stage_with_a_changed_config_is_refused(tmp_path):
    calls = []
    fns = _dummy_stages(calls)
    run_stage(validate(load_config(tiny(tmp_path))), "collect_demos", fns["collect_demos"], skip_done=True)
    cfg = validate(load_config(tiny(tmp_path, "task.difficulty=0.4")))
    with pytest.raises(ConfigError, match="task.difficulty"):
        run_stage(cfg, "collect_demos", fns["collect_demos"], skip_done=True)
    # settings that do not change results are not part of the fingerprint
    run_stage(validate(load_config(tiny(tmp_path, "collect_demos.workers=1"))), "collect_demos",
              fns["collect_demos"], skip_done=True)
    assert calls == ["collect_demos"]
    # a downstream stage's section does not invalidate an upstream stage
    run_stage(validate(load_config(tiny(tmp_path, "steer.rounds=9"))), "collect_demos", fns["collect_demos"],
              skip_done=True)
    assert calls == ["collect_demos"]


def test_a_changed_worker_count_is_refused_where_it_sets_the_stages_episodes(tmp_path):
    """``evaluate.workers`` sets the evaluation layouts' env seeds, ``warmup.workers`` / ``steer.workers`` the envs
    of each rollout batch: a finished stage is not reused, nor an upstream one built on, with another count."""
    from recipes.shoelace.rollouts import episode_layouts

    assert episode_layouts(1000, 4, 2) != episode_layouts(1000, 4, 3)  # what makes the count matter
    calls = []
    fns = _dummy_stages(calls)
    cfg = validate(load_config(tiny(tmp_path)))
    for s in STAGES[: STAGES.index("steer") + 1]:
        run_stage(cfg, s, fns[s], skip_done=True)
    for key, stage in (("evaluate.workers", "evaluate"), ("warmup.workers", "warmup"), ("steer.workers", "steer")):
        with pytest.raises(ConfigError, match=rf"stage '{stage}'.*{key}: 2 -> 3"):
            run_stage(validate(load_config(tiny(tmp_path, f"{key}=3"))), stage, fns[stage], skip_done=True)
    # steer's own evaluation runs on evaluate's layouts: its record holds evaluate.workers too
    with pytest.raises(ConfigError, match=r"stage 'steer'.*evaluate\.workers: 2 -> 3"):
        run_stage(validate(load_config(tiny(tmp_path, "evaluate.workers=3"))), "steer", fns["steer"], skip_done=True)
    # the worker counts of stages whose outputs do not depend on them stay neutral, and the fingerprint
    # (records.json's settings, what collate compares) holds no worker count
    for extra in ("collect_demos.workers=1", "train_policy.workers=3"):
        assert run_stage(validate(load_config(tiny(tmp_path, extra))), "steer", fns["steer"], skip_done=True)["skipped"]
    assert not any(k.endswith(".workers") for k in rundir.flat_keys(rundir.fingerprint(cfg, "report")))
    # a record made before the counts were recorded has none to compare: it is still reused
    done = rundir.done_path(cfg, "evaluate")
    info = json.loads(done.read_text())
    info.pop("workers", None)
    done.write_text(json.dumps(info))
    assert run_stage(validate(load_config(tiny(tmp_path, "evaluate.workers=3"))), "evaluate", fns["evaluate"],
                     skip_done=True)["skipped"]
    assert calls == list(STAGES[: STAGES.index("steer") + 1])


def _pausing(calls, units=3, stage="evaluate"):
    """A stage that does one unit of work (a file) per invocation and pauses until ``units`` are done."""
    from recipes.shoelace.rundir import StagePaused

    def fn(cfg):
        d = rundir.stage_dir(cfg, stage)
        done = len(list(d.glob("unit_*.txt")))
        (d / f"unit_{done}.txt").write_text(str(cfg.executor.execute_steps))
        calls.append(stage)
        if done + 1 < units:
            raise StagePaused(f"{done + 1} of {units} units done")
        return {"line": f"{stage} ran", "units": done + 1}
    return fn


def test_an_unfinished_stage_is_not_resumed_under_a_changed_config(tmp_path, monkeypatch):
    calls = []
    fns = _dummy_stages(calls)
    fns["evaluate"] = _pausing(calls)
    monkeypatch.setattr(pipeline, "stage_functions", lambda: fns)
    base = tiny(tmp_path, "stages=[collect_demos,train_progress,filter,train_policy,evaluate]")
    out = pipeline.run_pipeline(validate(load_config(base)))
    assert out["paused"] == "evaluate"
    # a later part with another executor, episode count or worker count would mix results: refused, nothing lost
    for extra, key in (("executor.execute_steps=5", "executor.execute_steps: 10 -> 5"),
                       ("evaluate.workers=1", "evaluate.workers: 2 -> 1")):
        with pytest.raises(ConfigError, match=rf"stage 'evaluate'.*not finished.*{key}.*force=\[evaluate\]"):
            pipeline.run_pipeline(validate(load_config(base + [extra])))
    assert sorted(p.name for p in (tmp_path / "tiny" / "evaluate").glob("unit_*")) == ["unit_0.txt"]
    started = json.loads((tmp_path / "tiny" / "evaluate" / "started.json").read_text())
    assert started["config"] == rundir.fingerprint(validate(load_config(base)), "evaluate")
    # the same config continues it
    out = pipeline.run_pipeline(validate(load_config(base)))
    assert out["paused"] == "evaluate" and len(list((tmp_path / "tiny" / "evaluate").glob("unit_*"))) == 2
    # forced, it starts over under the new config (which its record then holds)
    changed = validate(load_config(base + ["executor.execute_steps=5", "force=[evaluate]"]))
    assert pipeline.run_pipeline(changed)["paused"] == "evaluate"
    assert [p.read_text() for p in (tmp_path / "tiny" / "evaluate").glob("unit_*")] == ["5"]
    assert json.loads((tmp_path / "tiny" / "evaluate" / "started.json").read_text())["config"] == \
        rundir.fingerprint(changed, "evaluate")
    # a stage that stopped before it wrote anything (an upstream stage missing) has nothing to protect
    def fails(cfg):
        rundir.stage_dir(cfg, "warmup")
        raise FileNotFoundError("evaluate has not finished")
    with pytest.raises(FileNotFoundError):
        run_stage(validate(load_config(tiny(tmp_path))), "warmup", fails)
    run_stage(validate(load_config(tiny(tmp_path, "warmup.episodes=3"))), "warmup", fns["warmup"])


def test_a_forced_stage_that_paused_is_continued_by_the_same_command(tmp_path, monkeypatch):
    """``force=[stage]`` with a time limit: the same command continues the forced work (it does not start over
    at every invocation), as the pause says; once finished, the command redoes it again."""
    import sys

    calls = []
    fns = _dummy_stages(calls)
    fns["evaluate"] = _pausing(calls)
    monkeypatch.setattr(pipeline, "stage_functions", lambda: fns)
    base = tiny(tmp_path, "stages=[collect_demos,train_progress,filter,train_policy,evaluate,warmup]")
    pipeline.run_pipeline(validate(load_config(base)))  # paused in evaluate, unforced
    pipeline.run_pipeline(validate(load_config(base)))
    assert pipeline.run_pipeline(validate(load_config(base)))["stages"]["warmup"]["line"] == "warmup ran"
    ev = tmp_path / "tiny" / "evaluate"

    def command(*extra):
        monkeypatch.setattr(sys, "argv", ["pipeline.py", *base, *extra])
        return validate(load_config(base + list(extra)))

    calls.clear()
    forced = command("force=[evaluate]")
    outs = [pipeline.run_pipeline(forced) for _ in range(3)]
    assert [o.get("paused") for o in outs] == ["evaluate", "evaluate", None]
    assert calls == ["evaluate", "evaluate", "evaluate", "warmup"]
    done = rundir.read_done(forced, "evaluate")
    assert done["summary"]["units"] == 3 and [i.get("paused", False) for i in done["invocations"]] == [True, True, False]
    # finished: the same command redoes it (force), and another command does not continue its pause
    calls.clear()
    assert pipeline.run_pipeline(forced)["paused"] == "evaluate" and len(list(ev.glob("unit_*"))) == 1
    other = command("force=[evaluate]", "evaluate.time_limit_min=30")
    assert pipeline.run_pipeline(other)["paused"] == "evaluate" and len(list(ev.glob("unit_*"))) == 1
    # a forced upstream stage the same command redid before it paused downstream is not redone again
    calls.clear()
    upstream = command("force=[filter]")
    outs = [pipeline.run_pipeline(upstream) for _ in range(3)]
    assert [o.get("paused") for o in outs] == ["evaluate", "evaluate", None]
    assert calls == ["filter", "train_policy", "evaluate", "evaluate", "evaluate", "warmup"]
    calls.clear()
    pipeline.run_pipeline(upstream)  # all finished: force=[filter] redoes filter and what follows again
    assert calls == ["filter", "train_policy", "evaluate"]


def test_finished_upstream_stages_are_checked_against_the_config_before_a_stage_runs(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(pipeline, "stage_functions", lambda: _dummy_stages(calls))
    pipeline.run_pipeline(validate(load_config(tiny(tmp_path, "stages=[collect_demos,train_progress,filter]"))))
    cfg = validate(load_config(tiny(tmp_path, "seed=1", "task.difficulty=0.5", "stages=[train_policy,evaluate]")))
    with pytest.raises(ConfigError, match=r"'train_policy' needs stage 'collect_demos'.*"
                                          r"seed: 0 -> 1; task\.difficulty: 0\.2 -> 0\.5.*force=\[collect_demos\]"):
        pipeline.run_pipeline(cfg)
    # one stage on its own (python -m recipes.shoelace.train_policy ...) is refused the same way
    with pytest.raises(ConfigError, match=r"'train_policy' needs stage 'collect_demos'.*seed: 0 -> 1"):
        run_stage(cfg, "train_policy", _dummy_stages(calls)["train_policy"])
    assert calls == ["collect_demos", "train_progress", "filter"] and rundir.read_done(cfg, "train_policy") is None
    # an upstream stage redone with another config after its successors finished: they are not built on
    pipeline.run_pipeline(validate(load_config(tiny(tmp_path, "stages=[train_policy,evaluate]"))))
    run_stage(validate(load_config(tiny(tmp_path, "filter.delta=0.2"))), "filter", _dummy_stages(calls)["filter"],
              force=True)
    with pytest.raises(ConfigError, match=r"'warmup' needs stage 'filter'.*filter\.delta: 0\.2 -> 0\.05"):
        pipeline.run_pipeline(validate(load_config(tiny(tmp_path, "stages=[warmup]"))))
    with pytest.raises(ConfigError, match=r"'warmup' needs stage 'train_policy'.*filter\.delta: 0\.05 -> 0\.2"):
        pipeline.run_pipeline(validate(load_config(tiny(tmp_path, "stages=[warmup]", "filter.delta=0.2"))))
    assert rundir.read_done(cfg, "warmup") is None


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs a GPU: the batches' noise is drawn from the CUDA RNG"))])
def test_train_loop_resumes_after_an_interruption_exactly(tmp_path, device):
    def make():
        torch.manual_seed(0)
        net = torch.nn.Linear(3, 1).to(device)
        return net, torch.optim.Adam(net.parameters(), lr=0.1)

    class Logger:
        def log_scalar(self, *a, **k):
            pass

    def step_fn(net, opt, calls, stop_at=None):
        def step(i):
            if stop_at is not None and i == stop_at:
                raise KeyboardInterrupt
            calls.append(i)
            x = torch.randn(8, 3, device=device)
            loss = (net(x) - x.sum(-1, keepdim=True)).pow(2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            return {"loss": loss.detach()}
        return step

    ref, ref_opt = make()
    train_loop(desc="ref", steps=10, step_fn=step_fn(ref, ref_opt, []), state={"m": ref, "o": ref_opt},
                      ckpt_path=tmp_path / "ref.pt", checkpoint_every=3, logger=Logger())
    net, opt = make()
    calls = []
    with pytest.raises(KeyboardInterrupt):
        train_loop(desc="run", steps=10, step_fn=step_fn(net, opt, calls, stop_at=7),
                          state={"m": net, "o": opt}, ckpt_path=tmp_path / "run.pt", checkpoint_every=3,
                          logger=Logger())
    assert calls == list(range(7))
    net, opt = make()  # a fresh process: nothing but the checkpoint survives
    calls = []
    train_loop(desc="run", steps=10, step_fn=step_fn(net, opt, calls), state={"m": net, "o": opt},
                      ckpt_path=tmp_path / "run.pt", checkpoint_every=3, logger=Logger())
    assert calls == [6, 7, 8, 9]  # resumed from the step-6 checkpoint: lost only steps 6 and 7's progress
    for a, b in zip(ref.parameters(), net.parameters()):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("name", ["tensorboard", "wandb"])
def test_an_uninstalled_logger_is_refused_up_front(name):
    import importlib.util

    if importlib.util.find_spec(name) is not None:
        pytest.skip(f"{name} is installed")
    with pytest.raises(ConfigError, match="'logger'.*not installed"):
        validate(load_config([f"logger={name}"]))


def test_the_best_offline_policy_is_ranked_by_success_then_by_the_stages_it_reaches():
    from recipes.shoelace.evaluate import best_key

    def summary(**rates):
        base = dict(success=0.0, pulled_tight=0.0, handed_over=0.0, threaded=0.0, picked=0.0)
        return {k: {"rate": v} for k, v in {**base, **rates}.items()}

    order = ["all", "filtered", "oracle_filtered", "filtered_mirror"]
    res = {"all": summary(picked=0.2), "filtered": summary(), "oracle_filtered": summary(),
           "filtered_mirror": summary()}
    assert max(order, key=lambda v: best_key(res[v], order.index(v))) == "all"
    res["filtered"] = summary(success=0.05)
    assert max(order, key=lambda v: best_key(res[v], order.index(v))) == "filtered"
    res = {v: summary(picked=0.5) for v in order}  # a full tie: the later (more processed) variant
    assert max(order, key=lambda v: best_key(res[v], order.index(v))) == "filtered_mirror"


def test_make_executor_builds_the_configured_kind_and_steering_forces_receding():
    import torch
    from tensordict.nn import TensorDictModule

    from recipes.shoelace.rollouts import make_executor
    from torchrl_grrl.deploy import RecedingHorizonExecutor, TemporalEnsembleExecutor

    policy = TensorDictModule(lambda o, n: o[..., None, :3].expand(-1, 10, 3) + 0 * n,
                              in_keys=["observation", "noise"], out_keys=[("vla_action", "chunk")])
    facts = {"action_dim": 3, "low": -torch.ones(3), "high": torch.ones(3)}
    cfg = load_config(["executor.kind=temporal_ensemble", "executor.ensemble_decay=0.5"])
    ex = make_executor(cfg, policy, facts)
    assert isinstance(ex, TemporalEnsembleExecutor) and ex.decay == 0.5
    ex = make_executor(cfg, policy, facts, kind="receding")
    assert isinstance(ex, RecedingHorizonExecutor) and ex.execute_steps == cfg.executor.execute_steps


class MidChunk(torch.nn.Module):
    """The middle of the action box for every chunk step, whatever the noise."""

    def __init__(self, mid):
        super().__init__()
        self.register_buffer("mid", mid)

    def forward(self, noise):
        return self.mid.expand(noise.shape) + 0 * noise


def test_run_episodes_gives_the_process_its_configured_threads_back(tmp_path, monkeypatch):
    """TorchRL's ParallelEnv raises the main process's threads when it closes; training after an
    evaluation must still run with ``torch_threads``."""
    import torchrl
    from tensordict.nn import TensorDictModule

    from recipes.shoelace.rollouts import env_facts, make_executor, run_episodes

    monkeypatch.setattr(torchrl, "_THREAD_POOL_INIT", 4)  # as on a machine with 4 cores
    cfg = validate(load_config(tiny(tmp_path, "task.max_steps=3", "torch_threads=1")))
    facts = env_facts(cfg)
    policy = TensorDictModule(MidChunk(0.5 * (facts["low"] + facts["high"])), in_keys=["noise"],
                              out_keys=[("vla_action", "chunk")])  # a module: the executor is pickled to the processes
    torch.set_num_threads(1)
    try:
        records, _ = run_episodes(cfg, make_executor(cfg, policy, facts), episodes=2, seed=0, workers=2, desc="t")
        assert len(records) == 2
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(1)


def test_eyelet_clearance_reaches_the_simulated_scene():
    from bytemini import make_env

    from recipes.shoelace.rollouts import task_config

    cfg = validate(load_config(["task.eyelet_radius=0.014", "task.eyelet_pitch=0.036", "task.grasp_capture=0.02"]))
    config = task_config(cfg)
    assert (config.geometry.eyelet_radius, config.geometry.eyelet_pitch) == (0.014, 0.036)
    assert config.grasp_capture == 0.02
    env = make_env(config=config)
    env.set_seed(0)
    env.reset()
    centres = env.sim.privileged_info()["ring_centres"]
    # neighbouring eyelets of one row are one (size-scaled) pitch apart
    pitch = float(np.linalg.norm(centres[1] - centres[0]))
    assert 0.8 * 0.036 < pitch < 1.2 * 0.036
    env.close()


def test_the_filter_model_and_window_enter_the_fingerprint_only_off_their_defaults(tmp_path):
    from recipes.shoelace.rundir import fingerprint

    base = validate(load_config(tiny(tmp_path)))
    assert base.filter.model == "distributional" and base.filter.window is None
    # runs made before the keys existed had these values: their done stages still match
    fp = fingerprint(base, "train_policy")["filter"]
    assert "model" not in fp and "window" not in fp and fp["delta"] == base.filter.delta
    other = validate(load_config(tiny(tmp_path, "filter.model=regression", "filter.window=40")))
    fp = fingerprint(other, "train_policy")
    assert fp["filter"]["model"] == "regression" and fp["filter"]["window"] == 40


def test_every_teleop_setting_reaches_the_operator(tmp_path):
    """Each field of the config's ``teleop`` section is a :class:`TeleopNoise` field and arrives there with its
    configured value (set here away from every default)."""
    import dataclasses

    from bytemini.teleop import TeleopNoise
    from recipes.shoelace.config import TeleopSchema
    from recipes.shoelace.rollouts import teleop_noise

    over = dict(hesitation_prob=0.11, hesitation_steps=[3, 9], speed_range=[0.9, 1.1], jitter=0.0005,
                miss_prob=0.2, miss_offset=0.01, drop_prob=0.03, fail_prob=0.04, dart_std=0.002, dart_corr=0.9,
                lineup_error=0.005, lineup_servo=True, servo_gain=0.3, servo_tol=0.002, miss_first_attempt=True)
    assert set(over) == {f.name for f in dataclasses.fields(TeleopSchema)}  # a new field: add it here
    args = [f"run.root={tmp_path}"] + [f"teleop.{k}={v}".replace(" ", "") for k, v in over.items()]
    noise = teleop_noise(validate(load_config(args)))
    for k, v in over.items():
        got = getattr(noise, k)
        assert (list(got) if isinstance(got, tuple) else got) == v, k
