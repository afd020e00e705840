"""The evaluation protocol's pieces: the oracle row's keep mask, the layout seeds and episode replays (videos),
and the report's summary.json and 'not run' rows on a synthetic run directory."""
import itertools
import json
from types import SimpleNamespace

import pytest
import torch
from tensordict import TensorDict

from recipes.shoelace.config import load_config, validate

from recipes_helpers import check_summary_schema, layout_records, write_json_file, synthetic_run, tiny


def _fake_dataset(with_column: bool):
    # trajectories 0, 1 teleoperated, 2 a hindsight copy; 3 + 3 + 2 rows
    episode = torch.tensor([0, 0, 0, 1, 1, 1, 2, 2])
    data = {"episode": episode}
    if with_column:
        data["failed_attempt_label"] = torch.tensor([0, 1, 0, 0, 0, 1, 1, 0], dtype=torch.bool)
    flagged = torch.tensor([1, 0, 0, 0, 0, 0, 0, 0], dtype=torch.bool)
    meta = [SimpleNamespace(source="teleop"), SimpleNamespace(source="teleop"), SimpleNamespace(source="hindsight")]
    return SimpleNamespace(data=TensorDict(data, batch_size=[8]), metadata=meta, root="demos",
                           annotation=lambda key: {"suboptimal_distributional": flagged,
                                                   "suboptimal_regression": flagged.roll(1)}[key])


class _DS(SimpleNamespace):
    def __len__(self):
        return self.data.shape[0]


def test_the_oracle_removes_the_labelled_failed_attempt_steps_as_the_filter_removes_flagged_ones():
    from recipes.shoelace.train_policy import variant_keep

    ds = _DS(**vars(_fake_dataset(True)))
    teleop = torch.tensor([1, 1, 1, 1, 1, 1, 0, 0], dtype=torch.bool)
    assert variant_keep(ds, "all").tolist() == teleop.tolist()
    # the learned filter: teleop rows minus the flagged ones; the oracle: teleop rows minus the labelled ones
    assert variant_keep(ds, "filtered").tolist() == [0, 1, 1, 1, 1, 1, 0, 0]
    assert variant_keep(ds, "filtered_mirror").tolist() == variant_keep(ds, "filtered").tolist()
    assert variant_keep(ds, "oracle_filtered").tolist() == [1, 0, 1, 1, 1, 0, 0, 0]
    # filter.model=regression: the filtered variants use the regression model's mask, the others are unchanged
    assert variant_keep(ds, "filtered", "regression").tolist() == [1, 0, 1, 1, 1, 1, 0, 0]
    assert variant_keep(ds, "oracle_filtered", "regression").tolist() == variant_keep(ds, "oracle_filtered").tolist()


def test_the_oracle_names_the_missing_column():
    from recipes.shoelace.train_policy import variant_keep

    ds = _DS(**vars(_fake_dataset(False)))
    with pytest.raises(KeyError, match="failed_attempt_label"):
        variant_keep(ds, "oracle_filtered")
    assert variant_keep(ds, "filtered").sum() == 5  # the other variants do not need it


def _replay_check(parallel: bool):
    from functools import partial

    from bytemini import make_env
    from torchrl.envs import SerialEnv

    from recipes.shoelace.rollouts import (decode_actions, encode_actions, env_kwargs, make_batched_env,
                                           replay_episode, worker_seeds)

    cfg = validate(load_config(["task.max_steps=25"]))
    # SerialEnv seeds its workers in the same chain as ParallelEnv (which also records the seeds it sent)
    env = make_batched_env(cfg, 2, 7) if parallel else SerialEnv(2, partial(make_env, **env_kwargs(cfg)))
    try:
        env.set_seed(1234)
        if parallel:
            assert env.base_env._seeds == worker_seeds(1234, 2)  # TorchRL's own record of its workers' seeds
        torch.manual_seed(0)
        ro = env.rollout(25, break_when_any_done=False)
    finally:
        env.close()
    for i, s in enumerate(worker_seeds(1234, 2)):
        actions = decode_actions(json.loads(json.dumps(encode_actions(ro["action"][i]))))
        assert torch.equal(actions, ro["action"][i])  # exact through JSON
        frames, outcome = replay_episode(cfg, actions, env_seed=s, image_size=32, every=5)
        assert frames.dtype == torch.uint8 and frames.shape == (1 + 5, 32, 32, 3)
        assert outcome["length"] == 25 and outcome["success"] is False
        # the replay is the episode: the state after the last action equals the rollout's
        e = make_env(**env_kwargs(cfg))
        e.set_seed(s)
        td = e.reset()
        assert torch.equal(td["observation", "privileged"], ro["observation", "privileged"][i, 0])
        for t in range(25):
            td = e.step(td.set("action", actions[t]))["next"]
        assert torch.equal(td["observation", "privileged"], ro["next", "observation", "privileged"][i, -1])
        e.close()


def test_an_evaluation_episode_is_rebuilt_from_its_layout_seed_and_actions():
    _replay_check(parallel=False)


@pytest.mark.slow
def test_parallel_env_workers_get_the_seeds_the_replay_assumes():
    _replay_check(parallel=True)


def test_gif_clips_stay_under_the_size_limit(tmp_path):
    from PIL import Image

    from recipes.shoelace.rollouts import save_clip_gif

    frames = torch.randint(0, 255, (40, 48, 48, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    size = save_clip_gif(frames, tmp_path / "a.gif", max_bytes=40_000)
    assert size <= 40_000 and (tmp_path / "a.gif").stat().st_size == size
    with Image.open(tmp_path / "a.gif") as im:
        assert im.n_frames < 40 and im.size == (48, 48)


# ----------------------------------------------------------------------------- the report on a synthetic run
def _check_schema(summary):
    check_summary_schema(summary)


def test_the_report_states_its_own_figures_and_summary_json_follows_the_schema(tmp_path):
    from recipes.shoelace import report, stats

    ones, zeros = [1] * 10, [0] * 10
    half = [1, 0] * 5
    outcomes = {"all": {0: {"zero": zeros, "sample": half}, 1: {"zero": half, "sample": zeros}},
                "filtered": {0: {"zero": half, "sample": half}, 1: {"zero": ones, "sample": half}},
                "oracle_filtered": {0: {"zero": ones, "sample": ones}, 1: {"zero": ones, "sample": ones}},
                "filtered_mirror": {0: {"zero": ones, "sample": half}, 1: {"zero": ones, "sample": half}}}
    run = synthetic_run(tmp_path, optional=True, outcomes=outcomes, steered=half)
    cfg = validate(load_config(tiny(tmp_path)))
    report.run(cfg)
    summary = json.loads((run / "report" / "summary.json").read_text())
    _check_schema(summary)
    rows = summary["rows"]
    assert rows["all"] == {"success": 0.25, "ci95": rows["all"]["ci95"], "episodes": 10, "seeds": 2}
    assert rows["filtered"]["success"] == 0.75 and rows["filtered_mirror"]["success"] == 1.0
    assert rows["steered"]["seeds"] == 1 and rows["steered"]["success"] == 0.5
    lo, hi = rows["all"]["ci95"]
    assert 0.0 <= lo <= 0.25 <= hi <= 1.0
    # filtered vs all on the same layouts: per-layout means a = [.5, 0] * 5, b = [1, .5] * 5 -> d = .5 on
    # every layout: 10 non-zero equal differences, exact p = 2 / 2^10
    assert summary["paired_p"]["filtered_vs_all"] == pytest.approx(2 / 2 ** 10)
    # at the seed level: rates (0, .5) vs (.5, 1); of the C(4, 2) = 6 splits 4 are as extreme: p = 2/3
    assert summary["paired_p_seed_level"]["filtered_vs_all"] == pytest.approx(2 / 3)
    m_fm, m_st = stats.success_matrix([layout_records(ones)] * 2), stats.success_matrix([layout_records(half)])
    assert summary["paired_p"]["steered_vs_filtered_mirror"] == pytest.approx(stats.paired_test(m_fm, m_st)["p"])
    assert summary["filter"]["auroc_failed_attempt"]["distributional"] == 0.81
    assert summary["filter"]["f1_failed_attempt"]["regression"] == 0.4
    assert summary["filter"]["progress_mae_heldout"] == 0.042
    text = (run / "report" / "report.md").read_text()
    assert "45.7" in text and "83.3" in text and "sampled ε" in text
    assert "the 10 layouts are 3 distinct episode starts" in text and "Most layouts repeat" in text
    assert "0.0420" in text and "passed" in text  # the progress check
    assert "(gamma 0.998, ρ the critic's distribution read given success" in text  # and the reading it used
    assert ("20 updates on the td target) checked on 4 held-out warm-up rollouts (1 successful): cross-entropy to "
            "their own discounted return 2 before, 2.5 after (did **not** go down); mean |value - return| 0.300 -> "
            "0.350; TD loss against the moving target networks 3.5 -> 2.25") in text
    assert "| 2 | 1000 | 4 | 100.0 | 75.0 |" in text  # the online curve's rows
    assert "CALIBRATION" not in text and "0.47" not in text and "docs/calibration-2026-12.md" in text
    per_seed = next(line for line in text.splitlines() if line.startswith("| BC on all demos |"))
    assert "0.0 / 50.0" in per_seed and "50.0 / 0.0" in per_seed  # per-seed rates of both passes
    assert "no success in its evaluations" in text  # no clips were recorded in this synthetic run
    # the steered policy against the policy it started from (filtered_mirror seed 1: all ones; steered: half)
    assert "started from: `filtered_mirror`, training seed 1" in text
    assert f"difference -50.0 points, 5 of 10 layouts differ, p = {2 / 2 ** 5:.3f} (exact)" in text


def test_the_report_says_not_run_for_missing_optional_inputs(tmp_path):
    from recipes.shoelace import report

    outcomes = {v: {0: {"zero": [1, 0, 0, 1]}} for v in ("all", "filtered", "filtered_mirror")}
    run = synthetic_run(tmp_path, optional=False, outcomes=outcomes, steered=None)
    cfg = validate(load_config(tiny(tmp_path)))
    report.run(cfg)
    summary = json.loads((run / "report" / "summary.json").read_text())
    _check_schema(summary)
    for row in ("oracle_filtered", "steered"):
        assert summary["rows"][row] == {"success": None, "ci95": None, "episodes": None, "seeds": None}
    assert summary["paired_p"]["steered_vs_filtered_mirror"] is None
    assert summary["paired_p"]["filtered_vs_all"] == 1.0  # identical rows
    assert summary["paired_p_seed_level"]["filtered_vs_all"] is None  # one seed each: nothing to permute
    assert "n/a (one seed each)" in (run / "report" / "report.md").read_text()
    assert summary["filter"]["progress_mae_heldout"] is None
    assert all(v is None for v in summary["filter"]["auroc_failed_attempt"].values())
    text = (run / "report" / "report.md").read_text()
    for what in ("Steering: not run", "Progress check (`train_progress/progress_check.json`): not run",
                 "`\"models_failed_attempt\"`): not run", "`steer/online_curve.json`): not run",
                 "`warmup/realign_check.json`): not run", "| steer | | not run |"):
        assert what in text, what
    oracle = next(line for line in text.splitlines() if line.startswith("| BC on oracle-filtered"))
    assert "not run" in oracle


class NoisyMid(torch.nn.Module):
    """The middle of the action box plus a little of the chunk's noise (picklable: the pool gets it)."""

    def __init__(self, mid):
        super().__init__()
        self.register_buffer("mid", mid)

    def forward(self, noise):
        return self.mid + 0.05 * noise


def test_episodes_in_the_process_pool_are_the_episodes_run_here_on_the_same_layouts(tmp_path):
    from tensordict.nn import TensorDictModule

    from recipes.shoelace.rollouts import (_one_episode, env_facts, env_kwargs, episode_layouts, make_executor,
                                           run_episodes, worker_seeds)

    cfg = validate(load_config(["task.max_steps=15", "torch_threads=1"]))
    facts = env_facts(cfg)
    policy = TensorDictModule(NoisyMid(0.5 * (facts["low"] + facts["high"])), in_keys=["noise"],
                              out_keys=[("vla_action", "chunk")])
    executor = make_executor(cfg, policy, facts)
    # the layouts every earlier evaluation used: round r of a 2-env batch seeded with seed + 2 r
    seeds = episode_layouts(1000, 3, 2)
    assert seeds == [*worker_seeds(1000, 2), worker_seeds(1002, 2)[0]]
    actions = []
    records, _ = run_episodes(cfg, executor, episodes=3, seed=1000, workers=2, desc="pool", actions_out=actions)
    assert [r["layout"] for r in records] == [0, 1, 2] and [r["env_seed"] for r in records] == seeds
    for k, s in enumerate(seeds):  # the same episode run in this process: same record, same actions
        torch.manual_seed(100 + k)
        rec, act, _ = _one_episode(env_kwargs(cfg), executor, 15, k, s, None)
        assert rec == records[k]
        torch.testing.assert_close(act, actions[k], rtol=0, atol=0)
        # ... and this process's torch RNG is where it was (it was reset to the layout's seed after each one)
        after = torch.rand(3)
        torch.manual_seed(100 + k)
        assert torch.equal(after, torch.rand(3))
    assert not torch.equal(actions[0], actions[1])  # the layouts (and their noise) differ


def test_the_situation_key_tells_layouts_apart_as_a_state_only_policy_can():
    from bytemini import make_env

    from recipes.shoelace.rollouts import env_kwargs, situation_key

    def keys(difficulty, n=12):
        cfg = validate(load_config([f"task.difficulty={difficulty}"]))
        env = make_env(**env_kwargs(cfg))
        out = []
        for s in range(n):
            env.set_seed(s)
            env.reset()
            out.append((situation_key(env.sim.layout), env.sim.layout))
        env.close()
        return out

    flat = keys(0.0)
    # difficulty 0: the key is (size, end, eyelet, ...) and nothing continuous: layouts equal but for
    # their colour share a key, different sizes or ends do not
    shared = 0
    for (ka, la), (kb, lb) in itertools.combinations(flat, 2):
        same = all(la[f] == lb[f] for f in la if f != "colour_index")
        assert (ka == kb) == same
        shared += same
    assert shared > 0  # 12 layouts over sizes x ends x eyelets: some repeat (the case the key exists for)
    assert len({k for k, _ in flat}) <= 3 * 2 * 4
    varied = keys(0.2)
    assert len({k for k, _ in varied}) == len(varied)  # continuous jitter: every layout its own start


def finish_warmup(run):
    write_json_file(run / "warmup" / "done.json",
                    {**json.loads((run / "evaluate" / "done.json").read_text()), "stage": "warmup", "summary": {}})


def test_the_files_of_unfinished_warmup_and_steer_stages_are_not_reported(tmp_path):
    """A steer that crashed in its final evaluation (or a warm-up cut short) leaves files but no done.json:
    the report says not run instead of stating their figures."""
    from recipes.shoelace import report

    outcomes = {v: {0: {"zero": [1, 0, 0, 1]}} for v in ("all", "filtered", "filtered_mirror")}
    run = synthetic_run(tmp_path, optional=False, outcomes=outcomes, steered=None)
    write_json_file(run / "warmup" / "realign_check.json", {"heldout_loss_before": 4.24, "heldout_loss_after": 4.3})
    write_json_file(run / "steer" / "online_curve.json", {"round": [1], "env_steps": [500], "episodes": [2],
                                                          "success": [0.5], "eval_success": [None]})
    write_json_file(run / "steer" / "online.json", {"episodes": [], "evals": [], "episodes_per_round": 2})
    report.run(validate(load_config(tiny(tmp_path))))
    text = (run / "report" / "report.md").read_text()
    assert "4.24" not in text and "`warmup/realign_check.json`): not run" in text
    assert "`steer/online_curve.json`): not run" in text and not (run / "report" / "online_success.png").exists()


def test_a_realignment_record_from_before_the_return_check_is_reported_by_its_td_loss(tmp_path):
    """Runs whose warm-up predates the fixed-target check: the report states their TD loss and verdict."""
    from recipes.shoelace import report

    outcomes = {v: {0: {"zero": [1, 0, 0, 1]}} for v in ("all", "filtered", "filtered_mirror")}
    run = synthetic_run(tmp_path, optional=False, outcomes=outcomes, steered=None)
    finish_warmup(run)
    write_json_file(run / "warmup" / "realign_check.json", {"heldout_loss_before": 4.24, "heldout_loss_after": 4.3})
    report.run(validate(load_config(tiny(tmp_path))))
    text = (run / "report" / "report.md").read_text()
    assert "Critic re-alignment on held-out warm-up rollouts: loss 4.24 before, 4.3 after (did **not** go down)." in text
    assert "own discounted return" not in text


def test_a_realignment_without_held_out_rollouts_is_reported_unchecked(tmp_path):
    """warmup.heldout_every=0 (or too few episodes) records no held-out losses: the report says so."""
    from recipes.shoelace import report

    outcomes = {v: {0: {"zero": [1, 0, 0, 1]}} for v in ("all", "filtered", "filtered_mirror")}
    run = synthetic_run(tmp_path, optional=False, outcomes=outcomes, steered=None)
    finish_warmup(run)
    write_json_file(run / "warmup" / "realign_check.json", {
        "heldout_loss_before": None, "heldout_loss_after": None, "heldout_return_loss_before": None,
        "heldout_return_loss_after": None, "improved": None, "heldout_episodes": 0, "updates": 2,
        "realign_target": "td"})
    report.run(validate(load_config(tiny(tmp_path))))
    text = (run / "report" / "report.md").read_text()
    assert ("Critic re-alignment (2 updates on the td target): unchecked, no held-out warm-up rollouts "
            "(`warmup.heldout_every=0` or too few episodes).") in text


def test_the_distinct_layouts_sentence_names_what_the_policy_sees():
    from recipes.shoelace.report import situations_text

    rows = {"all": {"passes": {"zero": {"records": [[{"situation": "a"}, {"situation": "b"}, {"situation": "a"}]]}}}}
    state = situations_text(rows, 3, 0.2)
    assert state == ("Distinct layouts: the 3 layouts are 2 distinct episode starts for a state-only policy (the "
                     "layouts' fields but the shoe colour; `task.difficulty=0.2`).")
    cameras = situations_text(rows, 3, 0.2, pixels=True)
    assert cameras == ("Distinct layouts: the 3 layouts are 2 distinct episode starts apart from the shoe colour "
                       "(which the cameras also see; `task.difficulty=0.2`).")


def test_the_paired_tests_refuse_rows_evaluated_on_other_episode_starts(tmp_path):
    """A layout-paired test pairs episode starts: rows (or seeds of a row) evaluated on other starts for the same
    layout index (e.g. evaluate resumed with another evaluate.workers) are refused, naming the first that differs."""
    from recipes.shoelace import report

    half = [1, 0] * 5
    outcomes = {v: {0: {"zero": half}, 1: {"zero": half}} for v in ("all", "filtered", "filtered_mirror")}
    run = synthetic_run(tmp_path, optional=False, outcomes=outcomes, steered=half)
    cfg = validate(load_config(tiny(tmp_path, "train_policy.seeds=[0,1]")))
    rows = report.load_rows(cfg)["rows"]
    assert report.paired(rows, "filtered", "all")["layouts"] == 10  # the same starts: paired
    path = run / "evaluate" / "filtered" / "seed_1_zero.json"
    res = json.loads(path.read_text())
    for j in (3, 5):
        res["episodes"][j]["env_seed"] = 9000 + j
    path.write_text(json.dumps(res))
    rows = report.load_rows(cfg)["rows"]
    message = (r"row 'filtered' \(seed 1, .*\) was evaluated on other episode starts than row 'all' \(seed 0, .*\): "
               r"layout 3 starts from env seed 9003 there, from 103 in seed 0")
    with pytest.raises(ValueError, match=message):
        report.paired(rows, "filtered", "all")
    with pytest.raises(ValueError, match="row 'filtered' .*layout 3 starts from env seed 9003"):
        report.paired(rows, "filtered_mirror", "filtered")  # the reference row's own seeds differ
    assert report.paired(rows, "filtered_mirror", "all")["layouts"] == 10
    # another number of layouts is refused too (it was read as "not run")
    steer_final = run / "steer" / "final.json"
    final = json.loads(steer_final.read_text())
    final["episodes"] = final["episodes"][:8]
    steer_final.write_text(json.dumps(final))
    rows = report.load_rows(cfg)["rows"]
    with pytest.raises(ValueError, match="row 'steered' .*: 8 layouts against 10"):
        report.paired(rows, "steered", "filtered_mirror")


def test_the_online_curve_draws_the_start_policys_own_evaluated_rate(tmp_path, monkeypatch):
    """The dashed 'offline policy (evaluation)' line is the rate of the policy steering started from (its
    training seed), as steer states it; not the variant's rate pooled over its seeds."""
    from recipes.shoelace import report

    seen = []
    real = report.online_curve
    monkeypatch.setattr(report, "online_curve", lambda online, path, *, offline_rate, final_rate: (
        seen.append(offline_rate), real(online, path, offline_rate=offline_rate, final_rate=final_rate)))
    z, o = [0] * 10, [1] * 10
    outcomes = {v: {0: {"zero": z}, 1: {"zero": o}} for v in ("all", "filtered", "filtered_mirror")}
    run = synthetic_run(tmp_path, optional=True, outcomes=outcomes, steered=[1, 0] * 5)  # started from seed 1
    cfg = validate(load_config(tiny(tmp_path, "train_policy.seeds=[0,1]")))
    report.run(cfg)
    assert seen[-1] == 1.0  # filtered_mirror seed 1; pooled over seeds 0 and 1 it would be 0.5
    # a steer record without the seed: the variant's pooled rate, as before
    write_json_file(run / "steer" / "done.json", {**json.loads((run / "steer" / "done.json").read_text()),
                                                  "summary": {"start_from": "filtered_mirror"}})
    report.run(cfg)
    assert seen[-1] == 0.5


def test_with_one_seed_the_online_curves_start_line_is_the_pooled_rate_as_before(tmp_path, monkeypatch):
    from recipes.shoelace import report

    seen = []
    real = report.online_curve
    monkeypatch.setattr(report, "online_curve", lambda online, path, *, offline_rate, final_rate: (
        seen.append(offline_rate), real(online, path, offline_rate=offline_rate, final_rate=final_rate)))
    outcomes = {v: {0: {"zero": [1, 0, 0, 1, 1, 0, 1]}} for v in ("all", "filtered", "filtered_mirror")}
    run = synthetic_run(tmp_path, optional=True, outcomes=outcomes, steered=[1, 0, 1, 0, 1, 0, 1])
    done = json.loads((run / "steer" / "done.json").read_text())
    write_json_file(run / "steer" / "done.json", {**done, "summary": {"start_from": "filtered_mirror", "start_seed": 0}})
    report.run(validate(load_config(tiny(tmp_path))))
    rows = report.load_rows(validate(load_config(tiny(tmp_path))))["rows"]
    assert seen == [rows["filtered_mirror"]["passes"]["zero"]["rate"]]  # the same float: the same figure
