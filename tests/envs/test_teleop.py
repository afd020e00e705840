"""The scripted teleoperator: success, TED output, labels, retries, mirror replay."""
import numpy as np
import pytest
import torch

from bytemini import ShoeLacingEnv, ShoeLacingSim, STAGE_NAMES
from bytemini.symmetry import PhysicsMirror, make_symmetry
from bytemini.teleop import LABEL_CODES, OPTIMAL_CODES, TeleopNoise, collect_episode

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
    assert set(meta) >= {"success", "retry_keyframes", "instruction", "layout", "seed", "label_codes"}
    assert td["language_instruction"][0] == meta["instruction"]


def test_labels_match_retries_with_forced_misses():
    noise = TeleopNoise(miss_prob=1.0, hesitation_prob=0.0, drop_prob=0.0, fail_prob=0.0, jitter=0.0)
    td, meta = collect_episode(ShoeLacingEnv(), seed=2, noise=noise)
    reason = td["suboptimal_reason"][:, 0]
    assert torch.equal(td["suboptimal_label"][:, 0], ~torch.isin(reason, torch.tensor(OPTIMAL_CODES)))
    assert (reason == 3).any(), "a forced miss must be labelled missed_insertion"
    assert meta["retry_keyframes"], "a missed insertion must leave a retry keyframe"
    for k in meta["retry_keyframes"]:
        assert LABEL_CODES[int(reason[k])] in ("retry_backoff", "regrasp")
        assert LABEL_CODES[int(reason[k - 1])] in ("missed_insertion", "missed_grasp", "dropped", "loose_pull")  # the failed attempt
    # the miss is backed off from: the step after the keyframe retreats
    k = meta["retry_keyframes"][0]
    assert LABEL_CODES[int(reason[k])] == "retry_backoff" and LABEL_CODES[int(reason[k - 1])] == "missed_insertion"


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


@pytest.mark.parametrize(
    "difficulty,noisy,seeds",
    [(0.0, False, (1, 2, 3)), (0.5, True, (7, 8, 9))],
)
def test_operator_success_passes_every_stage(difficulty, noisy, seeds):
    from bytemini import TaskConfig

    env = ShoeLacingEnv(config=TaskConfig(difficulty=difficulty))
    # a successful episode, so that the check below is not vacuous
    td, meta = first_success(env, seeds, noise=TeleopNoise() if noisy else TeleopNoise.clean())
    _assert_success_passed_every_stage(td, meta)


@pytest.mark.slow
@pytest.mark.parametrize("difficulty", [0.0, 0.5])
@pytest.mark.parametrize("noisy", [False, True])
def test_operator_successes_pass_every_stage_many_seeds(difficulty, noisy):
    from bytemini import TaskConfig

    env = ShoeLacingEnv(config=TaskConfig(difficulty=difficulty))
    wins = 0
    for seed in range(100, 110):
        td, meta = collect_episode(env, seed=seed, noise=TeleopNoise() if noisy else TeleopNoise.clean())
        _assert_success_passed_every_stage(td, meta)
        wins += meta["success"]
    assert wins >= 5  # most of them succeed: the check is not vacuous


def test_given_up_episode_is_not_a_success():
    # every receive attempt fails (no arm may take the end): the operator gives
    # up holding the threaded lace instead of letting go (a threaded lace at
    # rest that nobody holds would end the episode as a success)
    from bytemini.teleop import ScriptedTeleoperator

    class NoTake(ScriptedTeleoperator):
        def _take(self, *args, **kwargs):
            self._wait(2)
            return False

    env = ShoeLacingEnv()
    td, meta = NoTake(noise=TeleopNoise.clean(), seed=2).run(env, seed=2)
    assert meta["stage_reached"]["threaded"] and not meta["success"]
    assert (td["suboptimal_reason"][:, 0] == 7).any()
