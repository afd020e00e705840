"""The ByteMini-v2 shoe-lacing env: specs, determinism, bad input, stability."""
import functools

import numpy as np
import pytest
import torch
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from bytemini import FAILURE_CODES, STAGE_NAMES, ShoeLacingEnv, ShoeLacingSim, TaskConfig, make_dm_env, make_env
from bytemini.robot import joint_torque_limits


def _random_actions(sim, n, seed):
    rng = np.random.default_rng(seed)
    return [rng.uniform(sim.action_low, sim.action_high) for _ in range(n)]


def test_specs_state_only():
    env = ShoeLacingEnv(seed=0)
    check_env_specs(env)
    td = env.rollout(4)
    assert td["observation", "state"].shape == (4, 48)
    assert td["observation", "privileged"].shape == (4, env.sim.privileged_dim)
    assert td["stage_flags"].dtype == torch.bool and td["stage_flags"].shape == (4, len(STAGE_NAMES))
    assert td["next", "reward"].shape == (4, 1)
    assert "image" not in td["observation"].keys()
    assert td["language_instruction"][0] == env.sim.instruction


def test_specs_pixels():
    env = ShoeLacingEnv(seed=0, pixels=True, image_size=(24, 32))
    check_env_specs(env)
    td = env.rollout(2)
    for cam in ("head", "left_wrist", "right_wrist"):
        img = td["observation", "image", cam]
        assert img.dtype == torch.uint8 and img.shape == (2, 3, 24, 32)
        assert img.float().std() > 1.0  # not a blank frame


def test_reset_is_seeded_and_randomised():
    a, b = ShoeLacingSim(seed=3), ShoeLacingSim(seed=3)
    oa, ob = a.reset(), b.reset()
    assert a.layout == b.layout and np.array_equal(oa["privileged"], ob["privileged"])
    layouts = {str(a.reset() and a.layout) for _ in range(4)}
    assert len(layouts) == 4


def test_initial_lace_is_laced_through_the_lower_eyelets():
    sim = ShoeLacingSim(seed=1)
    for _ in range(3):
        sim.reset()
        info = sim.privileged_info()
        ne = sim.geom.num_eyelets
        tot = info["total_counts"]
        assert tot[0] == 1 and tot[ne] == -1  # oriented left tip -> right tip, inward ring axes
        assert not np.any(np.delete(tot, [0, ne]))
        assert sim.instruction.startswith("thread the ")


def test_same_seed_same_trajectory():
    outs = []
    for _ in range(2):
        env = ShoeLacingEnv(seed=7)
        torch.manual_seed(0)
        outs.append(env.rollout(15, break_when_any_done=False))
    assert torch.equal(outs[0]["next", "observation", "privileged"], outs[1]["next", "observation", "privileged"])
    assert torch.equal(outs[0]["action"], outs[1]["action"])


def test_bad_actions():
    env = ShoeLacingEnv(seed=0)
    td = env.reset()
    with pytest.raises(ValueError, match="shape"):
        env.step(td.set("action", torch.zeros(5)))
    td = env.reset()
    bad = env.action_spec.rand()
    bad[3] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        env.step(td.set("action", bad))
    strict = ShoeLacingEnv(seed=0, action_bounds="error")
    td = strict.reset()
    with pytest.raises(ValueError, match="outside the action spec"):
        strict.step(td.set("action", env.action_spec.high + 1.0))
    with pytest.raises(ValueError, match="action_bounds"):
        ShoeLacingEnv(action_bounds="wrap")
    with pytest.raises(ValueError, match="difficulty"):
        TaskConfig(difficulty=2.0)
    with pytest.raises(KeyError, match="unknown layout options"):
        ShoeLacingSim(seed=0).reset(options={"shoe_colour": 1})


def test_out_of_bounds_actions_are_clipped():
    a, b = ShoeLacingSim(seed=2), ShoeLacingSim(seed=2)
    a.reset(), b.reset()
    for act in _random_actions(a, 5, 0):
        big = act * 3.0
        oa = a.step(big)[0]
        ob = b.step(np.clip(big, b.action_low, b.action_high))[0]
        assert np.array_equal(oa["state"], ob["state"])


def test_random_actions_stay_finite_and_untunnelled():
    sim = ShoeLacingSim(seed=5)
    for ep in range(2):
        sim.reset()
        for act in _random_actions(sim, 40, ep):
            obs, r, term, trunc = sim.step(act)
            assert np.all(np.isfinite(obs["state"])) and np.all(np.isfinite(obs["privileged"]))
            assert sim.failure not in (3, 4), FAILURE_CODES[sim.failure]
            if term or trunc:
                break


def test_ik_tracks_a_wrist_pose():
    sim = ShoeLacingSim(seed=0)
    sim.reset()
    a = sim.hold_action()
    a[0:3] = [0.55, 0.12, 0.82]
    a[3:6] = [0.0, 0.0, np.pi / 2]
    a[7:10] = [0.58, -0.2, 0.85]
    a[10:13] = [0.3, 0.0, 0.0]
    for _ in range(40):
        obs = sim.step(a)[0]
    st = obs["state"]
    np.testing.assert_allclose(st[20:23], a[0:3], atol=5e-3)
    np.testing.assert_allclose(st[23:26], a[3:6], atol=3e-2)
    np.testing.assert_allclose(st[41:44], a[7:10], atol=5e-3)
    np.testing.assert_allclose(st[44:47], a[10:13], atol=3e-2)


def test_actuator_limits_follow_the_paper():
    sim = ShoeLacingSim(seed=0)
    m = sim.model
    assert joint_torque_limits()["elbow"] == 35.0
    for side in ("left", "right"):
        np.testing.assert_allclose(m.actuator(f"{side}_elbow").forcerange, [-35.0, 35.0])
    # physics facts of the lace the task relies on
    assert m.opt.timestep == 0.002
    assert 20 <= sim.geom.num_lace_bodies <= 28


def test_batched_envs_and_collector():
    from torchrl.collectors import Collector

    env = SerialEnv(2, functools.partial(make_env, seed=0))
    env.set_seed(0)
    td = env.rollout(3)
    assert td.batch_size == (2, 3)
    # different seeds per worker give different layouts
    assert not torch.equal(td[0, 0]["observation", "privileged"], td[1, 0]["observation", "privileged"])
    coll = Collector(functools.partial(make_env, seed=0), policy=None, frames_per_batch=4, total_frames=4)
    for batch in coll:
        assert batch.numel() == 4 and ("next", "reward") in batch.keys(True)
    coll.shutdown()


@pytest.mark.slow
def test_parallel_env():
    env = ParallelEnv(2, functools.partial(make_env, seed=0))
    env.set_seed(0)
    td = env.rollout(3)
    assert td.batch_size == (2, 3)
    env.close()


def test_gymnasium_registration():
    import gymnasium as gym

    env = gym.make("ByteMini/ShoeLacing-v0")
    obs, info = env.reset(seed=0)
    assert obs["state"].shape == (48,) and info["language_instruction"].startswith("thread")
    obs, r, term, trunc, info = env.step(env.action_space.sample())
    assert np.isfinite(obs["privileged"]).all()


def test_dm_env_matches_sim():
    env = make_dm_env(seed=4)
    ts = env.reset()
    sim = ShoeLacingSim(seed=4)
    obs = sim.reset()
    np.testing.assert_array_equal(ts.observation["privileged"], obs["privileged"])
    for act in _random_actions(sim, 3, 1):
        ts = env.step(act)
        obs = sim.step(act)[0]
    np.testing.assert_array_equal(ts.observation["state"], obs["state"])


@pytest.mark.slow
def test_stability_1000_random_episodes():
    """Acceptance 3: 1,000 random-action episodes, no NaNs, no tunnelling."""
    sim = ShoeLacingSim(seed=123)
    rng = np.random.default_rng(0)
    for _ in range(1000):
        sim.reset()
        for _ in range(50):
            obs, r, term, trunc = sim.step(rng.uniform(sim.action_low, sim.action_high))
            assert np.isfinite(obs["state"]).all() and np.isfinite(obs["privileged"]).all()
            assert sim.failure not in (3, 4), FAILURE_CODES[sim.failure]
            if term or trunc:
                break


def test_video_replay_and_strip(tmp_path):
    from bytemini.video import replay_frames, save_gif, save_strip

    env = ShoeLacingEnv(seed=1)
    td = env.rollout(4, break_when_any_done=False)
    frames = replay_frames(td["action"], seed=1, size=(32, 40), every=2)
    assert len(frames) == 3 and frames[0].shape == (32, 40, 3) and frames[0].dtype == np.uint8
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).sum() > 0  # the arms moved
    save_strip(frames, tmp_path / "s.png", captions=["a", "b", "c"], columns=2)
    save_gif(frames, tmp_path / "v.gif")
    assert (tmp_path / "s.png").stat().st_size > 0 and (tmp_path / "v.gif").stat().st_size > 0
    with pytest.raises(ValueError, match="captions"):
        save_strip(frames, tmp_path / "x.png", captions=["a"])


def test_failures_terminate_cleanly():
    # physics instability: a blown-up state ends the episode, observations stay finite
    sim = ShoeLacingSim(seed=0)
    obs0 = sim.reset()
    sim.data.qvel[sim.m.lace_dof[0]] = np.nan
    obs, r, term, trunc = sim.step(sim.hold_action())
    assert term and FAILURE_CODES[sim.failure] == "physics_instability"
    assert np.isfinite(obs["state"]).all() and np.isfinite(obs["privileged"]).all()
    with pytest.raises(RuntimeError, match="before reset"):
        sim.step(sim.hold_action())
    # the lace below the table top (set as a state: a sudden jump would be tunnelling)
    sim.reset()
    state = sim.get_state()
    state["qpos"][sim.m.lace_qadr + 2] -= 0.3
    sim.set_state(state)
    obs, r, term, trunc = sim.step(sim.hold_action())
    assert term and r == 0.0 and FAILURE_CODES[sim.failure] == "lace_off_table"


def test_transforms():
    from torchrl.envs import RewardSum, StepCounter, TransformedEnv

    env = TransformedEnv(ShoeLacingEnv(seed=0), StepCounter(max_steps=5))
    env.append_transform(RewardSum())
    check_env_specs(env)
    td = env.rollout(10)
    assert td.shape[0] == 5 and td["next", "truncated"][-1].item()
    assert td["next", "step_count"][-1].item() == 5


def test_action_state_pairs_name_the_measured_pose():
    from bytemini import ACTION_STATE_PAIRS

    sim = ShoeLacingSim(config=TaskConfig(), seed=3)
    obs = sim.reset()
    hold = sim.hold_action()
    a_idx, s_idx = map(list, zip(*ACTION_STATE_PAIRS))
    # the hold action commands the measured pinch pose: its pose entries are those state entries
    np.testing.assert_allclose(hold[a_idx], obs["state"][s_idx], atol=1e-5)
    assert len(set(a_idx)) == 12 and not set(a_idx) & {6, 13, 14, 15, 16}  # grippers and base are absolute


def test_egocentric_points_index_the_pinches_keypoints_and_eyelets():
    """``bytemini.EGOCENTRIC_POINTS``: state triplets = the pinch positions, privileged triplets = the lace
    keypoints then the eyelet centres, all in the base frame."""
    import numpy as np

    from bytemini import EGOCENTRIC_POINTS, make_env

    env = make_env()
    td = env.reset()
    sim = env.sim
    st, pr = td["observation", "state"].numpy(), td["observation", "privileged"].numpy()
    p0, Rb = sim.base_pose()
    info = sim.privileged_info()
    anchors, points = EGOCENTRIC_POINTS
    for a, idx in enumerate(anchors):
        np.testing.assert_allclose(st[list(idx)], (sim.pinch_position(a) - p0) @ Rb, atol=1e-6)
    world = np.concatenate([info["keypoints"], info["ring_centres"]])
    assert len(points) == len(world)
    for idx, w in zip(points, world):
        np.testing.assert_allclose(pr[list(idx)], (w - p0) @ Rb, atol=1e-6)
    env.close()


def test_goal_points_select_the_instructed_tip_and_eyelet():
    """``bytemini.GOAL_POINTS``: the weights are the target one-hots, so the chosen points are the instructed
    end's tip and the instructed eyelet's centre (base frame), for either end."""
    import numpy as np

    from bytemini import GOAL_POINTS, TaskConfig, make_env

    env = make_env(config=TaskConfig(target_ends=("left", "right")))
    seen = set()
    for seed in range(12):
        env.set_seed(seed)
        td = env.reset()
        sim = env.sim
        pr = td["observation", "privileged"].numpy().astype(np.float64)
        p0, Rb = sim.base_pose()
        info = sim.privileged_info()
        tip = info["keypoints"][0 if sim.target_end == 0 else -1]
        want = [(tip - p0) @ Rb, (info["ring_centres"][sim.target_ring] - p0) @ Rb]
        for (weights, candidates), w in zip(GOAL_POINTS, want):
            onehot = pr[list(weights)]
            assert sorted(onehot.tolist()) == [0.0] * (len(weights) - 1) + [1.0]
            chosen = (onehot[:, None] * pr[np.array(candidates)]).sum(0)
            np.testing.assert_allclose(chosen, w, atol=1e-5)
        seen.add(sim.target_end)
    assert seen == {0, 1}  # both ends were instructed
    env.close()
