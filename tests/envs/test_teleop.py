"""The scripted teleoperator: success, TED output, labels, retries, failed attempts, mirror replay."""
import numpy as np
import pytest
import torch

from bytemini import ShoeLacingEnv, ShoeLacingSim, STAGE_NAMES, TaskConfig
from bytemini.symmetry import PhysicsMirror, make_symmetry
from bytemini.teleop import (
    FAILED_ATTEMPT_CODES,
    FAILED_ATTEMPT_KEY,
    LABEL_CODES,
    OPTIMAL_CODES,
    Label,
    ScriptedTeleoperator,
    TeleopNoise,
    collect_episode,
)

from teleop_episodes import first_success


@pytest.fixture(scope="module")
def clean_episode():
    return first_success(ShoeLacingEnv(), (2, 3, 4), noise=TeleopNoise.clean())


def test_clean_episode_succeeds_with_all_stages(clean_episode):
    td, meta = clean_episode
    assert meta["failure"] == "none"
    T = td.shape[0]
    assert td["next", "reward"][-1].item() == 1.0 and td["next", "terminated"][-1].item()
    assert td["next", "reward"][:-1].sum() == 0  # sparse
    # stage flags latch in order over the episode
    flags = td["next", "stage_flags"]
    assert flags[-1].all()
    first = [int(torch.nonzero(flags[:, i])[0]) for i in range(len(STAGE_NAMES))]
    assert first[0] <= first[1] <= first[2] and first[1] <= first[3] <= first[4] == T - 1
    # TED layout with the canonical keys
    assert td["observation", "state"].shape == (T, 48) and td["action"].shape == (T, 17)
    assert torch.equal(td["observation", "privileged"][1:], td["next", "observation", "privileged"][:-1])
    assert td["suboptimal_label"].shape == (T, 1) and td["suboptimal_reason"].dtype == torch.int64
    assert set(meta) >= {"success", "retry_keyframes", "failed_attempts", "instruction", "layout", "seed", "label_codes"}
    assert td["language_instruction"][0] == meta["instruction"]
    assert td[FAILED_ATTEMPT_KEY].shape == (T, 1) and td[FAILED_ATTEMPT_KEY].dtype == torch.bool
    _assert_failed_attempts_end_at_keyframes(td, meta)


#: the codes of the steps after a retry keyframe: the back-off, then the retry
BACKOFF_CODES = (int(Label.RETRY_BACKOFF), int(Label.REGRASP))


def _assert_failed_attempts_end_at_keyframes(td, meta):
    """The failed-attempt column is the union of the attempts' spans, each ending at its retry keyframe.

    Every span ``[start, keyframe)`` carries one failed-attempt code and nothing
    outside the spans does; the spans are the retry keyframes one to one (but for
    an aimed-off push or a drop the episode's end cut short: its span ends at
    ``T``); the step at a keyframe is the back-off (or, after a pull that did not
    tighten, which has no back-off, the retry).
    """
    T = td.shape[0]
    reason = td["suboptimal_reason"][:, 0]
    failed = td[FAILED_ATTEMPT_KEY][:, 0]
    assert torch.equal(failed, torch.isin(reason, torch.tensor(FAILED_ATTEMPT_CODES)))
    # the all-labels column keeps its meaning: every non-optimal code, failed attempts among them
    assert torch.equal(td["suboptimal_label"][:, 0], ~torch.isin(reason, torch.tensor(OPTIMAL_CODES)))
    assert not (failed & ~td["suboptimal_label"][:, 0]).any()
    spans = meta["failed_attempts"]
    union = torch.zeros(T, dtype=torch.bool)
    for start, end, code in spans:
        assert 0 <= start < end <= T and code in FAILED_ATTEMPT_CODES
        assert (reason[start:end] == code).all(), (start, end, code, reason[start:end].tolist())
        union[start:end] = True
        if end < T and end not in {s for s, _, _ in spans}:
            after = int(reason[end])
            # a pull that did not tighten has no back-off: the other arm's take (maybe after a pause) follows
            retry = (int(Label.RETRY_ATTEMPT), int(Label.HESITATION))
            assert after in BACKOFF_CODES or (code == Label.LOOSE_PULL and after in retry), (end, LABEL_CODES[after])
    assert torch.equal(failed, union)
    assert [e for _, e, _ in spans if e < T] == meta["retry_keyframes"]
    cut = [(s, e, c) for s, e, c in spans if e == T]
    assert len(cut) <= 1 and all(c in (Label.MISSED_INSERTION, Label.DROPPED) for _, _, c in cut), cut
    if not spans:
        assert not failed.any()


def test_labels_match_retries_with_forced_misses():
    """Forced misses: each failed attempt starts with the aim-off move and ends at its retry
    keyframe; the back-off and the next attempt have codes of their own."""
    noise = TeleopNoise(miss_prob=1.0, hesitation_prob=0.0, drop_prob=0.0, fail_prob=0.0, jitter=0.0,
                        speed_range=(1.0, 1.0))
    env = ShoeLacingEnv()
    op = ScriptedTeleoperator(noise=noise, seed=2)
    td, meta = op.run(env, seed=2)
    reason = td["suboptimal_reason"][:, 0]
    assert torch.equal(td["suboptimal_label"][:, 0], ~torch.isin(reason, torch.tensor(OPTIMAL_CODES)))
    assert (reason == Label.MISSED_INSERTION).any(), "a forced miss must be labelled missed_insertion"
    assert meta["retry_keyframes"], "a missed insertion must leave a retry keyframe"
    _assert_failed_attempts_end_at_keyframes(td, meta)
    spans = meta["failed_attempts"]
    assert len(spans) == op.max_attempts and all(c == Label.MISSED_INSERTION for _, _, c in spans)
    for k in meta["retry_keyframes"]:
        # the failed attempt up to the keyframe, the back-off along the axis from it
        assert reason[k - 1] == Label.MISSED_INSERTION and reason[k] == Label.RETRY_BACKOFF
    sim = env.sim
    arm = sim.target_end  # plain ends at difficulty 0.5 (seed 2): the inserter is the end's side
    assert sim.layout["crossed_ends"] is None
    pos = td["action"][:, 7 * arm : 7 * arm + 3]
    aim_steps = round(op.tempo * 0.3 / 0.04)  # the aim-off move (0.3 s at speed 1)
    for i, (start, end, _) in enumerate(spans):
        # the span starts exactly with the aim-off: the hand moves miss_offset off the
        # aligned pose, above or beside-and-above the ring, before the push
        off = pos[start + aim_steps - 1] - pos[start - 1]
        assert float(off.norm()) == pytest.approx(noise.miss_offset, rel=0.05)
        assert off[2] > 0.5 * noise.miss_offset
        # ... the step before is the alignment (optimal, then the retry of the previous miss)
        assert int(reason[start - 1]) == (Label.OPTIMAL if i == 0 else Label.RETRY_ATTEMPT)
        # the back-off (along the axis) follows the keyframe, then the retry
        backoff = reason[end:]
        n_back = int(torch.nonzero(backoff != Label.RETRY_BACKOFF)[0])
        assert n_back > 0
        if i + 1 < len(spans):
            # the retry (a re-grasp of the end first, if it slipped in the back-off)
            between = reason[end + n_back : spans[i + 1][0]]
            assert torch.isin(between, torch.tensor([int(Label.RETRY_ATTEMPT), int(Label.REGRASP)])).all()
            assert between[-1] == Label.RETRY_ATTEMPT
    # the same episode cut short by the step limit in the middle of the first aimed-off push:
    # still a failed attempt, its span ends with the episode, no retry keyframe
    start = spans[0][0]
    short = ShoeLacingEnv(config=TaskConfig(max_steps=start + 10))
    td2, meta2 = ScriptedTeleoperator(noise=noise, seed=2).run(short, seed=2)
    assert td2.shape[0] == start + 10 and meta2["retry_keyframes"] == []
    assert meta2["failed_attempts"] == [(start, start + 10, int(Label.MISSED_INSERTION))]
    _assert_failed_attempts_end_at_keyframes(td2, meta2)


def test_an_aimed_off_push_that_goes_through_is_no_failed_attempt():
    """A miss aimed so little off that the end goes through anyway: its steps get the attempt's own label
    and no failed-attempt span is left open (it ran to the end of a successful episode, 173..346)."""
    import dataclasses

    noise = dataclasses.replace(TeleopNoise.clean(), miss_prob=1.0, miss_offset=0.001)
    td, meta = collect_episode(ShoeLacingEnv(config=TaskConfig(difficulty=0.0)), seed=0, noise=noise)
    assert meta["success"] and meta["retry_keyframes"] == []
    assert meta["failed_attempts"] == [] and not td[FAILED_ATTEMPT_KEY].any()
    _assert_failed_attempts_end_at_keyframes(td, meta)


def test_a_systematic_first_miss_is_aimed_straight_above_the_ring_and_then_retried():
    """miss_first_attempt: an otherwise clean operator misses the first insertion of the episode, always
    straight above the ring by miss_offset, backs off, and threads on the retry."""
    noise = TeleopNoise(hesitation_prob=0.0, speed_range=(1.0, 1.0), jitter=0.0, miss_prob=0.0, drop_prob=0.0,
                        fail_prob=0.0, miss_first_attempt=True)
    env = ShoeLacingEnv()
    op = ScriptedTeleoperator(noise=noise, seed=2)
    td, meta = op.run(env, seed=2)
    spans = meta["failed_attempts"]
    assert [c for _, _, c in spans] == [int(Label.MISSED_INSERTION)]
    assert meta["success"] and len(meta["retry_keyframes"]) == 1
    arm = env.sim.target_end
    pos = td["action"][:, 7 * arm : 7 * arm + 3]
    start = spans[0][0]
    off = pos[start + round(op.tempo * 0.3 / 0.04) - 1] - pos[start - 1]
    assert float(off[2]) == pytest.approx(noise.miss_offset, rel=0.05)  # straight up ...
    assert float(off[:2].norm()) < 0.1 * noise.miss_offset  # ... not sideways
    assert int(td["suboptimal_reason"][start - 1, 0]) == Label.OPTIMAL  # the first attempt, after the line-up


@pytest.mark.parametrize("seed", [6, pytest.param(7, marks=pytest.mark.slow)])
def test_failed_attempts_of_noisy_episodes(seed):
    """Human-like episodes with many misses and drops: grasps, drops and pushes that fail are
    spans from the attempt's start to its keyframe."""
    noise = TeleopNoise(hesitation_prob=0.0, miss_prob=0.5, drop_prob=0.5, fail_prob=0.0)
    td, meta = collect_episode(ShoeLacingEnv(), seed=seed, noise=noise)
    _assert_failed_attempts_end_at_keyframes(td, meta)
    assert meta["failed_attempts"], "no failed attempt: the checks above would be vacuous"
    grip = td["action"][:, [6, 13]]
    op = ScriptedTeleoperator()
    for start, end, code in meta["failed_attempts"]:
        if code == Label.MISSED_GRASP:
            # the approach starts the attempt: an open hand narrows its jaws for the grasp
            opened = (grip[start - 1] == 1.0) & torch.isclose(grip[start], torch.tensor([op.approach_open, op.take_open]).unsqueeze(-1)).any(0)
            assert opened.any(), (start, grip[start - 1 : start + 1])
        elif code == Label.DROPPED:
            # the drop starts the attempt: the holding hand opens
            assert ((grip[start - 1] == 0.0) & (grip[start] > 0.0)).any(), (start, grip[start - 1 : start + 1])


def test_noise_is_seeded():
    a, ma = collect_episode(ShoeLacingEnv(), seed=5, noise=TeleopNoise())
    b, mb = collect_episode(ShoeLacingEnv(), seed=5, noise=TeleopNoise())
    assert torch.equal(a["action"], b["action"]) and ma["retry_keyframes"] == mb["retry_keyframes"]


def test_mirrored_teleop_episode_is_reproduced(clean_episode):
    """Acceptance 2: mirrored initial state + mirrored actions -> mirrored trajectory."""
    td, meta = clean_episode
    a = ShoeLacingSim(seed=meta["seed"])
    a.reset()
    b = ShoeLacingSim(seed=meta["seed"] + 1)
    b.reset()
    b.set_state(PhysicsMirror(a)(a.get_state()))
    sym = make_symmetry()
    perm_a, perm_p = sym.vectors["action"], sym.vectors[("observation", "privileged")]
    nk = 3 * a.num_keypoints
    errs = []
    for k in range(td.shape[0]):
        ob, rb, term, trunc = b.step(perm_a(td["action"][k].double()).numpy())
        ref = perm_p(td["next", "observation", "privileged"][k].double()).numpy()
        errs.append(np.abs(ob["privileged"][:nk] - ref[:nk]).max())  # lace keypoints (m)
        if term or trunc:
            break
    errs = np.array(errs)
    assert errs[:200].max() < 1e-4  # exact but for rounding while the lace is quiet
    assert errs.max() < 0.015  # contact chaos while pulling tight stays at the mm level
    assert rb == 1.0 and b.stages.all()  # same outcome, mirrored


def _assert_success_passed_every_stage(td, meta):
    """A successful episode set every stage flag, each before (put_down: at) the success step."""
    reward = td["next", "reward"][:, 0]
    flags = td["next", "stage_flags"]
    if not meta["success"]:
        # an operator who gave up (unrecoverable) never ends with a success
        return
    t = int(torch.nonzero(reward > 0)[0])
    assert t == td.shape[0] - 1  # success terminates
    for i, name in enumerate(STAGE_NAMES):
        assert flags[: t + 1, i].any(), f"seed {meta['seed']}: success without {name!r}"
        first = int(torch.nonzero(flags[:, i])[0])
        assert first < t or name == "put_down", (name, first, t)
    assert not (td["suboptimal_reason"][:, 0] == 7).any(), "a given-up episode must not succeed"
    # the env's success is the last stage: threaded and pulled tight at the success step
    assert bool(td["next", "stage_flags"][t, STAGE_NAMES.index("pulled_tight")])


@pytest.mark.parametrize(
    "difficulty,noisy,seeds",
    [(0.0, False, (1, 2, 3)), (0.5, True, (7, 8, 9))],
)
def test_operator_success_passes_every_stage(difficulty, noisy, seeds):
    env = ShoeLacingEnv(config=TaskConfig(difficulty=difficulty))
    # a successful episode, so that the check below is not vacuous
    td, meta = first_success(env, seeds, noise=TeleopNoise() if noisy else TeleopNoise.clean())
    _assert_success_passed_every_stage(td, meta)
    _assert_failed_attempts_end_at_keyframes(td, meta)
    if not noisy and difficulty == 0.0:
        # the clean operator on the repeatable layout never fails an attempt
        assert not td[FAILED_ATTEMPT_KEY].any() and not meta["retry_keyframes"]


@pytest.mark.slow
@pytest.mark.parametrize("difficulty", [0.0, 0.5])
@pytest.mark.parametrize("noisy", [False, True])
def test_operator_successes_pass_every_stage_many_seeds(difficulty, noisy):
    env = ShoeLacingEnv(config=TaskConfig(difficulty=difficulty))
    wins = 0
    for seed in range(100, 110):
        td, meta = collect_episode(env, seed=seed, noise=TeleopNoise() if noisy else TeleopNoise.clean())
        _assert_success_passed_every_stage(td, meta)
        _assert_failed_attempts_end_at_keyframes(td, meta)
        wins += meta["success"]
    assert wins >= 5  # most of them succeed: the check is not vacuous


def test_threaded_end_let_go_without_the_pull_is_no_success():
    """The let-go loophole: an operator who lets go of the end right after threading it
    leaves a threaded lace at rest that nobody holds. That is no success (the paper's task
    ends with the lace pulled tight): the episode goes on, reward 0."""

    class LetGoAfterThreading(ScriptedTeleoperator):
        def _receive(self, rec, ins, e, T):
            h = self.hands[ins]
            self._move({ins: (h.pos, h.yaw, 1.0)}, 0.3, hesitate=False)
            self._move({ins: (h.pos + np.array([0.0, 0.0, 0.08]), h.yaw, 1.0)}, 0.8, hesitate=False)

        def _pull_and_put_down(self, *args):
            self._wait(40)

    env = ShoeLacingEnv(config=TaskConfig(difficulty=0.0))
    td, meta = LetGoAfterThreading(noise=TeleopNoise.clean(), seed=2).run(env, seed=2)
    sim = env.sim
    info = sim.privileged_info()
    # what the old rule accepted: threaded, nobody holds it, the lace at rest on the table
    assert info["end_counts"][sim.target_end, sim.target_ring] == 1 and (info["held"] < 0).all()
    kp = td["next", "observation", "privileged"][-3:, : 3 * sim.num_keypoints].reshape(3, -1, 3)
    assert float((kp[-1] - kp[-2]).norm(dim=-1).max()) / 0.04 < 0.05
    assert meta["stage_reached"]["threaded"] and not meta["stage_reached"]["pulled_tight"]
    assert not meta["success"] and td["next", "reward"].sum() == 0 and not td["next", "terminated"].any()
    assert not meta["stage_reached"]["put_down"]


def test_given_up_episode_is_not_a_success():
    # every receive attempt fails (no arm may take the end): the operator gives
    # up holding the threaded lace instead of letting go
    class NoTake(ScriptedTeleoperator):
        def _take(self, *args, **kwargs):
            self._wait(2)
            return False

    env = ShoeLacingEnv()
    td, meta = NoTake(noise=TeleopNoise.clean(), seed=2).run(env, seed=2)
    assert meta["stage_reached"]["threaded"] and not meta["success"]
    assert (td["suboptimal_reason"][:, 0] == 7).any()


def test_dart_perturbs_what_is_executed_not_what_is_recorded():
    """DART: the recorded action is the operator's command; the executed one carries the offset on the
    pinch positions only, and none while an arm does precise work."""
    import dataclasses

    class SentActions(ShoeLacingEnv):
        def step(self, td):
            self.sent.append(td["action"].clone())
            return super().step(td)

    pos = torch.tensor([7 * k + i for k in range(2) for i in range(3)])
    other = torch.tensor([i for i in range(17) if i not in pos.tolist()])
    for std in (0.0, 0.004):
        env = SentActions()
        env.sent = []
        td, _ = collect_episode(env, seed=3, noise=dataclasses.replace(TeleopNoise.clean(), dart_std=std))
        sent = torch.stack(env.sent)
        assert sent.shape == td["action"].shape
        diff = sent - td["action"]
        assert torch.equal(diff[:, other], torch.zeros_like(diff[:, other]))  # rotations, jaws, base: as recorded
        if std == 0:
            assert torch.equal(sent, td["action"])
        else:
            per_arm = diff[:, pos].reshape(-1, 2, 3).norm(dim=-1)  # [T, 2]
            assert per_arm.max() > std  # perturbed by about the std (AR(1), stationary std per axis)
            assert per_arm.max() < 8 * std
            # precise work: within any stretch where an arm grasps, its offset has faded to ~0
            assert (per_arm < 1e-4).any(0).all()
            # still TED: each step's next observation is the following step's observation
            torch.testing.assert_close(td["next", "observation", "state"][:-1], td["observation", "state"][1:])


def test_a_coarse_line_up_is_recorded_and_corrected_before_the_push():
    """``lineup_error``: the operator's first line-up outside the eyelet is off (in the recorded commands, by
    about the std), its closed-loop corrections take the offset out, and the episode still succeeds; before
    the line-up both episodes are the same step for step (the error draws from its own stream)."""
    import dataclasses

    runs = {}
    for err in (0.0, 0.01):
        td, meta = collect_episode(ShoeLacingEnv(), seed=3, noise=dataclasses.replace(TeleopNoise.clean(),
                                                                                      lineup_error=err))
        assert meta["success"], err
        runs[err] = td["action"]
    a, b = runs[0.0], runs[0.01]
    n = min(len(a), len(b))
    pos = [7 * k + i for k in range(2) for i in range(3)]
    gap = (a[:n, pos] - b[:n, pos]).reshape(n, 2, 3).norm(dim=-1).max(-1).values  # [n] metres, worse arm
    first = int(torch.nonzero(gap > 1e-6)[0])
    assert first > 50 and torch.equal(a[:first], b[:first])  # the same operator up to the line-up
    assert gap.max() > 0.004  # the coarse line-up is centimetre-sized
    # the corrections cancel it: within 60 steps of the first difference the two commands agree again to ~1 mm
    assert gap[first + 40 : first + 60].min() < 0.0015


def test_a_servoing_operator_moves_every_step_of_the_line_up_and_cancels_the_offset():
    """``lineup_servo``: from the same coarse line-up, the operator servos on the observed tip instead of
    waiting to look: no recorded command of the inserting arm stands still between the line-up and the
    push, the offset is cancelled as well (the episode succeeds) and sooner than with the waits."""
    import dataclasses

    runs = {}
    for servo in (False, True):
        td, meta = collect_episode(ShoeLacingEnv(), seed=3, noise=dataclasses.replace(
            TeleopNoise.clean(), lineup_error=0.01, lineup_servo=servo))
        assert meta["success"], servo
        runs[servo] = td["action"]
    a, b = runs[False], runs[True]
    n = min(len(a), len(b))
    pos = [7 * k + i for k in range(2) for i in range(3)]
    first = int(torch.nonzero((a[:n, pos] - b[:n, pos]).abs().amax(-1) > 1e-6)[0])
    assert first > 50 and torch.equal(a[:first], b[:first])  # the same operator up to the first servo step

    def still_steps(act, start, steps=12):
        """Steps in [start, start + steps) where no position command moved by 0.2 mm (a wait: the base-frame
        commands of a standing arm drift by up to ~0.15 mm as the base settles)."""
        d = (act[start + 1 : start + steps + 1, pos] - act[start : start + steps, pos]).abs().amax(-1)
        return int((d < 2e-4).sum())

    assert still_steps(a, first) >= 6  # the first 5-step wait to look, and the one after the first correction
    assert still_steps(b, first) == 0  # the servo moves the command every step
    assert len(b) < len(a)  # no waits: the servoing operator is done sooner


@pytest.mark.parametrize("kw", [dict(dart_std=-0.001), dict(dart_corr=1.0), dict(dart_corr=-0.1),
                                dict(lineup_error=-0.001), dict(servo_gain=0.0), dict(servo_gain=1.5),
                                dict(servo_tol=0.0)])
def test_dart_knobs_are_checked(kw):
    with pytest.raises(ValueError, match=next(iter(kw))):
        TeleopNoise(**kw)
