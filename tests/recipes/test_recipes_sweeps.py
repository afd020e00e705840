"""Seeds and ablations as sweeps: Hydra multiruns of the pipeline, run.upstream, the collation of the jobs."""
import json
import shlex
import sys
from pathlib import Path

import numpy as np
import pytest

from recipes.shoelace import collate, pipeline, stats
from recipes.shoelace.config import ConfigError, load_config, validate
from recipes.shoelace.rundir import adopt_upstream, fingerprint, run_dir

from recipes_helpers import tiny

#: keep Hydra's logging setup out of the test process (the jobs of these tests run in it)
QUIET = ["hydra/job_logging=disabled", "hydra/hydra_logging=disabled"]


# ----------------------------------------------------------------------------- the Hydra entry point
def test_a_plain_command_line_composes_as_before_without_hydra(tmp_path, monkeypatch):
    seen = []
    monkeypatch.setattr(pipeline, "hydra_main", lambda argv: pytest.fail("a plain command went through Hydra"))
    monkeypatch.setattr(pipeline, "run_pipeline", lambda cfg: seen.append(cfg) or {})
    pipeline.main(tiny(tmp_path, "seed=3"))
    (cfg,) = seen
    assert (cfg.run.root, cfg.run.name, cfg.seed) == (str(tmp_path), "tiny", 3)
    assert not (tmp_path / "sweeps").exists() and not list(tmp_path.rglob(".hydra"))


def test_a_multirun_gives_every_job_its_own_run_directory_and_records_its_command(tmp_path, monkeypatch):
    seen = []

    def fake(cfg):  # the job's config and the command its stages would record
        seen.append((cfg.run.root, cfg.run.name, list(cfg.train_policy.seeds), cfg.seed, list(sys.argv[1:])))
        return {}

    monkeypatch.setattr(pipeline, "run_pipeline", fake)
    argv_before = list(sys.argv)
    # Hydra's basic launcher (in this process): the same job function the joblib launcher runs
    pipeline.main(["--multirun", *QUIET, *tiny(tmp_path), "stages=[train_policy,evaluate]",
                   "train_policy.seeds=[0],[1]", "seed=4"])
    assert sys.argv == argv_before
    sweep = tmp_path / "sweeps" / "tiny"
    assert [s[:4] for s in seen] == [(str(sweep), "0", [0], 4), (str(sweep), "1", [1], 4)]
    for k, (*_, argv) in enumerate(seen):
        # the single-run command that redoes this job alone: its overrides, then its run directory
        assert argv[-2:] == [f"run.root={sweep}", f"run.name={k}"] and f"train_policy.seeds=[{k}]" in argv
        assert (sweep / str(k) / ".hydra" / "overrides.yaml").is_file()
        cfg = validate(load_config(argv))
        assert (run_dir(cfg), list(cfg.train_policy.seeds)) == (sweep / str(k), [k])


def test_a_multirun_job_with_a_bad_config_fails_the_sweep_naming_the_field(tmp_path, monkeypatch):
    ran = []
    monkeypatch.setattr(pipeline, "run_pipeline", lambda cfg: ran.append(list(cfg.train_policy.seeds)) or {})
    monkeypatch.setenv("HYDRA_FULL_ERROR", "1")  # Hydra re-raises instead of exiting
    # every job validates its own config before it works; the sweep fails with the bad job's error
    with pytest.raises(ConfigError, match="train_policy.seeds"):
        pipeline.main(["--multirun", *QUIET, *tiny(tmp_path), "train_policy.seeds=[-1],[0]"])
    assert ran == [[0]]


# ----------------------------------------------------------------------------- run.upstream
def _fake_upstream(cfg, stages=("collect_demos", "train_progress", "filter")):
    """Finished stages with ``cfg``'s fingerprints and one output file each (no real work); the run directory."""
    run = Path(cfg.run.root) / cfg.run.name
    for stage in stages:
        (run / stage).mkdir(parents=True)
        (run / stage / "output.txt").write_text(stage)
        (run / stage / "done.json").write_text(json.dumps({"stage": stage, "config": fingerprint(cfg, stage)}))
    return run


def test_upstream_stages_are_copied_once_and_checked_against_the_config(tmp_path):
    up = _fake_upstream(validate(load_config(tiny(tmp_path, "run.name=base"))))
    job = [*tiny(tmp_path, "run.name=job0"), f"run.upstream={up}", "stages=[train_policy,evaluate]"]
    cfg = validate(load_config(job + ["train_policy.seeds=[1]"]))  # a later stage's key may differ
    assert adopt_upstream(cfg, "train_policy") == ["collect_demos", "train_progress", "filter"]
    for stage in ("collect_demos", "train_progress", "filter"):
        d = tmp_path / "job0" / stage
        assert not d.is_symlink() and (d / "output.txt").read_text() == stage and (d / "done.json").is_file()
    assert not (tmp_path / "job0" / "train_policy").exists()
    assert adopt_upstream(cfg, "train_policy") == []  # done here now: a resumed job copies nothing
    assert adopt_upstream(validate(load_config(tiny(tmp_path, "run.name=plain"))), "train_policy") == []

    # the demos depend on `seed`: a job that changes it cannot reuse them
    bad = validate(load_config([*tiny(tmp_path, "run.name=job1"), f"run.upstream={up}", "seed=1",
                                "stages=[train_policy]"]))
    with pytest.raises(ConfigError, match=r"stage 'collect_demos'.*seed: 0 -> 1"):
        adopt_upstream(bad, "train_policy")
    assert not (tmp_path / "job1" / "collect_demos").exists()
    # a stage the first one needs has not finished upstream
    with pytest.raises(FileNotFoundError, match=r"stage 'train_policy' has not finished"):
        adopt_upstream(validate(load_config([*tiny(tmp_path, "run.name=job2"), f"run.upstream={up}",
                                             "stages=[evaluate]"])), "evaluate")


def test_upstream_must_be_another_existing_run_directory(tmp_path):
    with pytest.raises(ConfigError, match="run.upstream.*names no run directory"):
        validate(load_config(tiny(tmp_path, f"run.upstream={tmp_path / 'nowhere'}")))
    (tmp_path / "tiny").mkdir()
    with pytest.raises(ConfigError, match="run.upstream.*this run's own directory"):
        validate(load_config(tiny(tmp_path, f"run.upstream={tmp_path / 'tiny'}")))


def test_upstream_with_every_stage_run_here_is_an_error_not_ignored(tmp_path):
    up = _fake_upstream(validate(load_config(tiny(tmp_path, "run.name=base"))))
    # the default stages start at collect_demos: there is nothing before it to copy
    with pytest.raises(ConfigError, match=r"run.upstream.*nothing to supply.*'collect_demos'"):
        validate(load_config(tiny(tmp_path, "run.name=job", f"run.upstream={up}")))
    with pytest.raises(ConfigError, match=r"run.upstream.*nothing to supply"):
        validate(load_config(tiny(tmp_path, "run.name=job", f"run.upstream={up}", "stages=[collect_demos,filter]")))
    cfg = validate(load_config(tiny(tmp_path, "run.name=job", f"run.upstream={up}", "stages=[train_progress]")))
    assert adopt_upstream(cfg, "train_progress") == ["collect_demos"]


# ----------------------------------------------------------------------------- collation on fake jobs
def _episodes(flags, env_seed0=1000):
    return [{"layout": j, "env_seed": env_seed0 + j, "success": bool(s), "threaded": bool(t), "picked": True}
            for j, (s, t) in enumerate(flags)]


def _fake_job(folder, overrides, outcomes, *, config=None, hydra=True, env_seed0=1000):
    """A finished job: ``outcomes[variant][seed] = [(success, threaded), ...]`` per layout (ε = 0 pass)."""
    ev = folder / "evaluate"
    ev.mkdir(parents=True)
    seeds = sorted({s for per in outcomes.values() for s in per})
    policies = {}
    for v, per in outcomes.items():
        (ev / v).mkdir()
        for s, flags in per.items():
            (ev / v / f"seed_{s}_zero.json").write_text(json.dumps({"episodes": _episodes(flags, env_seed0)}))
        policies[v] = {"seeds": {str(s): {"noise": {"zero": {"file": f"evaluate/{v}/seed_{s}_zero.json"}}}
                                 for s in per}}
    episodes = len(next(iter(next(iter(outcomes.values())).values())))
    (ev / "results.json").write_text(json.dumps({"noise": ["zero"], "seeds": seeds, "episodes": episodes,
                                                 "policies": policies}))
    config = config or {"filter": {"delta": 0.05}, "train_policy": {"seeds": seeds, "steps": 20}}
    command = "python -m recipes.shoelace.pipeline " + " ".join(overrides + [f"run.name={folder.name}"])
    (ev / "done.json").write_text(json.dumps({"stage": "evaluate", "config": config, "command": command}))
    if hydra:
        (folder / ".hydra").mkdir()
        (folder / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in overrides))


def _sweep(tmp_path):
    sweep = tmp_path / "sweep"
    flags = {  # variant -> per job: (success, threaded) on 4 layouts
        "all": [[(0, 1), (0, 0), (0, 1), (0, 0)], [(1, 1), (0, 1), (0, 0), (0, 0)], [(0, 0), (0, 0), (0, 1), (0, 1)]],
        "filtered": [[(1, 1), (1, 1), (0, 1), (0, 0)], [(1, 1), (0, 1), (1, 1), (0, 1)], [(1, 1), (0, 0), (0, 0), (0, 1)]],
    }
    for k in range(3):
        _fake_job(sweep / str(k), ["stages=[train_policy,evaluate]", f"train_policy.seeds=[{k}]"],
                  {v: {k: flags[v][k]} for v in flags},
                  config={"filter": {"delta": 0.05}, "train_policy": {"seeds": [k], "steps": 20}})
    return sweep, flags


def test_collation_tabulates_every_job_and_pools_them_with_a_bootstrap_interval(tmp_path):
    sweep, flags = _sweep(tmp_path)
    (sweep / "3" / ".hydra").mkdir(parents=True)  # a job that has not finished (launched, no evaluation)
    (sweep / "3" / ".hydra" / "overrides.yaml").write_text("- train_policy.seeds=[3]\n")
    collate.main([str(sweep), "--n-boot", "2000"])
    c = json.loads((sweep / "collate.json").read_text())
    assert c["swept"] == ["train_policy.seeds"] and c["common_overrides"] == ["stages=[train_policy,evaluate]"]
    assert [j["job"] for j in c["jobs"]] == ["0", "1", "2"] and c["unfinished"][0]["job"] == "3"
    assert [j["swept"] for j in c["jobs"]] == [{"train_policy.seeds": f"[{k}]"} for k in range(3)]
    for v in ("all", "filtered"):
        m = {name: np.array([[f[i] for f in flags[v][k]] for k in range(3)], dtype=float)
             for i, name in enumerate(("success", "threaded"))}
        for k, job in enumerate(c["jobs"]):
            assert job["rates"]["zero"][v] == {"success": m["success"][k].mean(), "threaded": m["threaded"][k].mean()}
        agg = c["aggregate"]["zero"][v]
        assert agg["jobs"] == 3 and agg["ci_over"] == "jobs and layouts"
        for name in ("success", "threaded"):
            assert agg[name]["mean"] == pytest.approx(m[name].mean())
            assert agg[name]["ci95"] == list(stats.bootstrap_ci(m[name], n_boot=2000, seed=0))
            lo, hi = agg[name]["ci95"]
            assert lo <= agg[name]["mean"] <= hi
    md = (sweep / "collate.md").read_text()
    assert "| job | train_policy.seeds | all | filtered |" in md
    assert "| 1 | `[1]` | 25 / 50 | 50 / 100 |" in md  # job 1: all 1/4 succeed, 2/4 threaded; filtered 2/4, 4/4
    assert "**mean over 3 jobs**" in md and "Not finished, left out: `3`" in md


def test_collation_adds_the_steered_policy_where_a_job_steered_and_checks_its_settings(tmp_path):
    sweep, flags = _sweep(tmp_path)
    for k, sigma in ((0, 0.5), (2, 0.25)):
        steer = sweep / str(k) / "steer"
        steer.mkdir()
        (steer / "final.json").write_text(json.dumps({"episodes": _episodes([(1, 1), (k == 0, 1), (0, 1), (0, 0)])}))
        config = {"filter": {"delta": 0.05}, "train_policy": {"seeds": [k], "steps": 20}, "steer": {"sigma_init": sigma}}
        (steer / "done.json").write_text(json.dumps({"stage": "steer", "config": config}))
    with pytest.raises(collate.CollateError, match=r"steer\.sigma_init: 0\.5 in job 0, 0\.25 in job 2"):
        collate.collate(sweep, n_boot=200)
    ov = sweep / "2" / ".hydra" / "overrides.yaml"
    ov.write_text(ov.read_text() + "- steer.sigma_init=0.25\n")  # job 2 changed σ on purpose
    c = collate.collate(sweep, n_boot=200)
    assert c["variants"] == ["all", "filtered", "steered"] and c["swept"] == ["steer.sigma_init", "train_policy.seeds"]
    assert [j["rates"]["zero"].get("steered", {}).get("success") for j in c["jobs"]] == [0.5, None, 0.25]
    assert c["aggregate"]["zero"]["steered"]["jobs"] == 2
    assert c["aggregate"]["zero"]["steered"]["success"]["mean"] == pytest.approx(0.375)
    assert "| 1 | (default) | `[1]` | 25 / 50 | 50 / 100 | — |" in collate.markdown(c)


def test_collation_compares_two_later_jobs_on_a_stage_the_first_did_not_run(tmp_path):
    """Jobs 1 and 2 steered with other σ, job 0 did not steer: compared only against job 0, the difference
    went unseen and their steered rows were pooled as one setting."""
    sweep, _ = _sweep(tmp_path)
    for k, sigma in ((1, 0.5), (2, 0.25)):
        steer = sweep / str(k) / "steer"
        steer.mkdir()
        (steer / "final.json").write_text(json.dumps({"episodes": _episodes([(1, 1), (0, 1), (0, 1), (0, 0)])}))
        config = {"filter": {"delta": 0.05}, "train_policy": {"seeds": [k], "steps": 20}, "steer": {"sigma_init": sigma}}
        (steer / "done.json").write_text(json.dumps({"stage": "steer", "config": config}))
    with pytest.raises(collate.CollateError, match=r"steer\.sigma_init: 0\.5 in job 1, 0\.25 in job 2"):
        collate.collate(sweep, n_boot=200)


def test_collation_of_runs_made_without_hydra_reads_their_commands_and_other_layouts(tmp_path):
    sweep = tmp_path / "runs"
    for k, seed0 in ((0, 1000), (1, 2000)):  # evaluate.seed swept: other layouts per job
        _fake_job(sweep / f"r{k}", [f"evaluate.seed={seed0}"], {"all": {0: [(k, 1), (0, 0)]}}, hydra=False,
                  env_seed0=seed0, config={"evaluate": {"seed": seed0}})
    c = collate.collate(sweep, n_boot=500)
    assert c["swept"] == ["evaluate.seed"]  # run.name, the folder, is no swept key
    agg = c["aggregate"]["zero"]["all"]
    assert agg["ci_over"] == "jobs" and agg["success"]["mean"] == pytest.approx(0.25)


def test_collation_refuses_an_empty_sweep_and_jobs_that_differ_beyond_the_swept_keys(tmp_path):
    with pytest.raises(collate.CollateError, match="is not a folder"):
        collate.collate(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(collate.CollateError, match=r"no finished job in .*empty.*no run directories"):
        collate.collate(tmp_path / "empty")
    (tmp_path / "empty" / "0" / "train_policy").mkdir(parents=True)
    (tmp_path / "empty" / "0" / "train_policy" / "done.json").write_text("{}")
    with pytest.raises(SystemExit, match=r"no finished job in .*empty.*1 unfinished"):
        collate.main([str(tmp_path / "empty")])

    sweep, _ = _sweep(tmp_path)
    done = sweep / "2" / "evaluate" / "done.json"
    info = json.loads(done.read_text())
    info["config"]["filter"]["delta"] = 0.1  # job 2 was made with another δ, which the sweep does not vary
    done.write_text(json.dumps(info))
    with pytest.raises(collate.CollateError, match=r"filter\.delta: 0\.05 in job 0, 0\.1 in job 2.*Job 2"):
        collate.collate(sweep)
    assert not (sweep / "collate.json").exists()
    # the same difference, swept, is what the table is for
    for k in range(3):
        ov = sweep / str(k) / ".hydra" / "overrides.yaml"
        ov.write_text(ov.read_text() + f"- filter.delta={0.1 if k == 2 else 0.05}\n")
    assert collate.collate(sweep)["swept"] == ["filter.delta", "train_policy.seeds"]


# ----------------------------------------------------------------------------- the real thing
@pytest.mark.slow
def test_a_two_seed_sweep_of_bc_and_evaluate_through_the_joblib_launcher(tmp_path):
    """Upstream stages once, then train_policy + evaluate per training seed as joblib jobs, collated
    (~70 s on the loaded 2-core machine: two loky workers import torch and spawn their own trainers)."""
    from recipes.shoelace import collect_demos, filter as filter_stage, train_progress
    from recipes.shoelace.rundir import run_stage

    base = tiny(tmp_path, "collect_demos.num_demos=2", "collect_demos.workers=1", "collect_demos.checkpoint_every=1",
                "task.max_steps=60", "train_policy.variants=[all,filtered]", "steer.start_from=best",
                "evaluate.workers=1")
    cfg = validate(load_config(base))
    for stage, mod in (("collect_demos", collect_demos), ("train_progress", train_progress), ("filter", filter_stage)):
        run_stage(cfg, stage, mod.run, skip_done=True)
    # train_policy.workers=2 (the default): each job spawns trainer processes from inside its loky worker
    pipeline.main(["--multirun", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", *base,
                   f"run.upstream={tmp_path / 'tiny'}", "stages=[train_policy,evaluate]", "train_policy.seeds=[0],[1]"])
    sweep = tmp_path / "sweeps" / "tiny"
    for k in (0, 1):
        job = sweep / str(k)
        assert (job / "filter" / "done.json").is_file() and not (job / "filter").is_symlink()
        assert sorted(p.name for p in (job / "train_policy" / "all").glob("seed_*")) == [f"seed_{k}"]
        assert json.loads((job / "evaluate" / "results.json").read_text())["seeds"] == [k]
    c = collate.collate(sweep, n_boot=500)
    assert c["swept"] == ["train_policy.seeds"] and [j["job"] for j in c["jobs"]] == ["0", "1"]
    for j in c["jobs"]:
        res = json.loads((sweep / j["job"] / "evaluate" / "results.json").read_text())
        for v in ("all", "filtered"):
            assert j["rates"]["zero"][v]["success"] == res["policies"][v]["summary"]["success"]["rate"]
    assert set(c["aggregate"]["zero"]) == {"all", "filtered"}
    # the command a job's stages record redoes that job alone: same run directory, same config, all done
    command = json.loads((sweep / "1" / "evaluate" / "done.json").read_text())["command"]
    out = pipeline.main(shlex.split(command)[3:])
    assert all(info.get("skipped") for info in out["stages"].values()) and list(out["stages"]) == [
        "train_policy", "evaluate"]


def test_upstream_stages_done_here_already_are_checked_against_the_config_too(tmp_path):
    up = _fake_upstream(validate(load_config(tiny(tmp_path, "run.name=base"))))
    job = [*tiny(tmp_path, "run.name=job0"), f"run.upstream={up}", "stages=[train_policy,evaluate]"]
    assert adopt_upstream(validate(load_config(job)), "train_policy") == ["collect_demos", "train_progress", "filter"]
    # a resumed job with another value of a section the copied stages depend on: refused, not built on
    with pytest.raises(ConfigError, match=r"stage 'filter' in .*job0.*filter\.delta: 0\.05 -> 0\.2"):
        adopt_upstream(validate(load_config(job + ["filter.delta=0.2"])), "train_policy")
    assert adopt_upstream(validate(load_config(job + ["train_policy.steps=5"])), "train_policy") == []


def test_collation_reads_a_key_an_older_job_lacks_as_the_default_it_was_made_with(tmp_path):
    """A fingerprint leaves out a later-added key at the value older runs had (rundir._ADDED_AT_DEFAULT): an
    old job lacks ``train_progress.reading`` (made under ``mean``), a current one records ``given_success``."""
    now = fingerprint(load_config([]), "evaluate")
    assert now["train_progress"]["reading"] == "given_success" and now["model"]["goal_features"] is True
    old = json.loads(json.dumps(now))
    del old["train_progress"]["reading"], old["model"]["goal_features"]  # what an older run's done.json holds
    flags = [(1, 1), (0, 1), (0, 0), (1, 1)]
    sweep = tmp_path / "sweep"
    _fake_job(sweep / "0", ["stages=[train_policy,evaluate]"], {"all": {0: flags}}, config=old)
    _fake_job(sweep / "1", ["stages=[train_policy,evaluate]"], {"all": {0: flags[::-1]}}, config=now)
    with pytest.raises(collate.CollateError, match=r"model\.goal_features: False in job 0, True in job 1; "
                                                   r"train_progress\.reading: 'mean' in job 0, 'given_success' in job 1"):
        collate.collate(sweep, n_boot=200)
    # an old job made at what is the default now (data.source=teleop, left out in both) is the same config
    same = json.loads(json.dumps(now))
    same.pop("data.source", None)
    (sweep / "0").rename(tmp_path / "old_job")
    _fake_job(sweep / "0", ["stages=[train_policy,evaluate]"], {"all": {0: flags}}, config=same)
    assert [j["job"] for j in collate.collate(sweep, n_boot=200)["jobs"]] == ["0", "1"]
    # a job that ran further (steer) holds sections the other has none of: they are not compared
    steer = sweep / "1" / "steer"
    steer.mkdir()
    (steer / "done.json").write_text(json.dumps({"stage": "steer", "config": fingerprint(load_config([]), "steer")}))
    assert [j["job"] for j in collate.collate(sweep, n_boot=200)["jobs"]] == ["0", "1"]
    # a recorded data source against an old job's missing one (teleop, its default)
    lerobot = json.loads(json.dumps(now))
    lerobot["data.source"] = "lerobot:/somewhere"
    _fake_job(sweep / "2", ["stages=[train_policy,evaluate]"], {"all": {0: flags}}, config=lerobot)
    with pytest.raises(collate.CollateError, match=r"data\.source: 'teleop' in job 0, 'lerobot:/somewhere' in job 2"):
        collate.collate(sweep, n_boot=200)
