"""A shoe the base cannot face: out of its reach, or turned across the table.

Drawn only at ``difficulty > 0`` (from a stream of their own); the operator
grasps the shoe's heel tab (a weld on pinch, like the lace grasps), pulls it
near and straightens it, labelled ``move_shoe`` (an optimal step).
"""
import numpy as np
import pytest
import torch

from bytemini import ShoeLacingEnv, ShoeLacingSim, TaskConfig
from bytemini.symmetry import PhysicsMirror, make_symmetry
from bytemini.teleop import LABEL_CODES, TeleopNoise, collect_episode

from teleop_episodes import first_success

MOVE = next(k for k, v in LABEL_CODES.items() if v == "move_shoe")


def _layouts(dif, n, seed=0):
    sim = ShoeLacingSim(seed=seed, config=TaskConfig(difficulty=dif))
    return [sim.sample_layout() for _ in range(n)]


def test_out_of_reach_layouts_are_drawn_only_above_difficulty_0():
    sim = ShoeLacingSim(seed=7, config=TaskConfig(difficulty=0.0))
    state = sim._shoe_rng.bit_generator.state
    assert not any(ShoeLacingSim.shoe_out_of_reach(sim.sample_layout()) for _ in range(50))
    assert sim._shoe_rng.bit_generator.state == state  # the stream is not even drawn from
    lays = _layouts(1.0, 400)
    far = [la for la in lays if la["shoe_pose"][0] > ShoeLacingSim.far_shoe_x]
    turned = [la for la in lays if abs(la["shoe_pose"][2]) > ShoeLacingSim.turned_shoe_yaw]
    assert 5 < len(far) < 40 and 5 < len(turned) < 40
    assert all(la["crossed_ends"] is None for la in far + turned)
    # the crossed-ends stream is drawn as before, whatever the new draws do
    a = ShoeLacingSim(seed=3, config=TaskConfig(difficulty=1.0))
    b = ShoeLacingSim(seed=3, config=TaskConfig(difficulty=1.0))
    b._shoe_rng = np.random.default_rng(99)
    for _ in range(20):
        a.sample_layout(), b.sample_layout()
        assert a._extra_rng.bit_generator.state == b._extra_rng.bit_generator.state


def test_table_edge_stops_the_base():
    sim = ShoeLacingSim(seed=0, config=TaskConfig(difficulty=0.0))
    sim.reset()
    for _ in range(120):
        a = sim.hold_action()
        a[14] = 0.2  # full speed ahead
        sim.step(a)
    x = sim.data.qpos[sim.m.ctrl.base_q[0]]
    assert abs(x - sim.geom.table_x[0]) < 0.01  # the torso against the table's near edge


def test_out_of_reach_episode_gets_more_steps():
    cfg = TaskConfig(difficulty=0.5)
    sim = ShoeLacingSim(seed=0, config=cfg)
    sim.reset(options={"shoe_pose": (0.86, 0.0, 0.0), "crossed_ends": None})
    m, tab = sim.model, sim.m.tab_geom
    assert sim.max_steps == cfg.max_steps + cfg.shoe_move_steps
    # the heel tab is part of such an episode: it collides with the grippers and shows
    assert m.geom_conaffinity[tab] == 8 and m.body_conaffinity[m.geom_bodyid[tab]] == 8 and m.geom_group[tab] == 1
    sim.reset(options={"shoe_pose": (0.55, 0.0, 0.2), "size_index": sim.layout["size_index"]})
    assert sim.max_steps == cfg.max_steps
    # elsewhere (always at difficulty 0) it is inert and hidden: the physics and images of the old scene
    assert m.geom_conaffinity[tab] == 0 and m.body_conaffinity[m.geom_bodyid[tab]] == 0 and m.geom_group[tab] > 2


def _assert_moved_and_succeeded(td, meta, kind):
    _assert_moved(td, meta, kind)
    assert meta["success"], (meta["stage_reached"], meta["failure"])


def _assert_moved(td, meta, kind):
    assert meta["shoe_moved"][kind], meta["shoe_moved"]
    reason = td["suboptimal_reason"][:, 0]
    moving = reason == MOVE
    assert moving.sum() > 50
    assert not td["suboptimal_label"][:, 0][moving].any()  # move_shoe is optimal
    # the moves come first, then the lace work
    picked = torch.nonzero(td["next", "stage_flags"][:, 0])
    assert len(picked), "the lace was never picked after the move"
    assert int(torch.nonzero(moving)[-1]) < int(picked[0])


def _shoe_base(td, t):
    """Shoe position and yaw in the base frame after step ``t`` (privileged observation)."""
    nk = 3 * 22 + 30
    p = td["next", "observation", "privileged"][t, nk : nk + 6].numpy()
    return p[:3], p[5]


#: clean-operator episodes with a far shoe; the lace work after the pull is
#: chaotic (which seeds succeed moves with the MuJoCo release: 5 of 5 on 4.0.1,
#: 3 of 5 on 4.1.0), so success is asserted as a rate: the operator's own is
#: about 75% (clean, seeds 0-7: 6 of 8 on 4.1.0, 8 of 8 on 4.0.1)
FAR_SEEDS, FAR_MIN_SUCCESSES = range(5), 2


def test_operator_pulls_a_far_shoe_near():
    env = ShoeLacingEnv(config=TaskConfig(difficulty=0.5))
    successes = 0
    for seed in FAR_SEEDS:
        td, meta = collect_episode(env, seed=seed, noise=TeleopNoise.clean(), options={"shoe_pose": (0.86, 0.0, 0.05), "crossed_ends": None})
        _assert_moved(td, meta, "pull")
        successes += bool(meta["success"])
        reason = td["suboptimal_reason"][:, 0]
        last_move = int(torch.nonzero(reason == MOVE)[-1])
        # the base came up to the table edge; the shoe was put down straight on its midline,
        # closer than where the operator works
        p, yaw = _shoe_base(td, last_move)
        base_x = float(td["next", "observation", "state"][last_move, 0])
        assert 0.25 < base_x < env.sim.geom.table_x[0]  # from 0 at the start
        assert abs(p[0] - 0.36) < 0.03 and abs(p[1]) < 0.03 and abs(yaw) < 0.1
        assert 0.86 - (base_x + p[0]) > 0.15  # the shoe came toward the robot (world x)
        first_pick = int(torch.nonzero(td["next", "stage_flags"][:, 0])[0])
        assert float(td["next", "observation", "state"][first_pick, 0]) < env.sim.geom.table_x[0]
    assert successes >= FAR_MIN_SUCCESSES, f"{successes} of {len(FAR_SEEDS)} far-shoe episodes succeeded"


@pytest.mark.parametrize("yaw", [1.3])
def test_operator_straightens_a_turned_shoe(yaw):
    env = ShoeLacingEnv(config=TaskConfig(difficulty=0.5))
    td, meta = first_success(env, (2, 3, 4), noise=TeleopNoise.clean(), options={"shoe_pose": (0.65, 0.0, yaw), "crossed_ends": None})
    _assert_moved_and_succeeded(td, meta, "turn")
    last_move = int(torch.nonzero(td["suboptimal_reason"][:, 0] == MOVE)[-1])
    _, shoe_yaw = _shoe_base(td, last_move)
    assert abs(shoe_yaw) < 0.1  # straightened: it faces the base


def test_heel_tab_grasp_is_mirrored():
    """Mirrored initial state + mirrored actions reproduce a shoe pull, weld included."""
    cfg = TaskConfig(difficulty=0.5)
    env = ShoeLacingEnv(config=cfg)
    options = {"shoe_pose": (0.86, 0.01, 0.05), "crossed_ends": None}
    td, meta = collect_episode(env, seed=2, noise=TeleopNoise.clean(), options=options)
    moving = torch.nonzero(td["suboptimal_reason"][:, 0] == MOVE)[:, 0]
    T = int(moving[-1]) + 1
    a = ShoeLacingSim(seed=2, config=cfg)
    a.reset(options=options)
    b = ShoeLacingSim(seed=3, config=cfg)
    b.reset()
    b.set_state(PhysicsMirror(a)(a.get_state()))
    sym = make_symmetry()
    perm_a, perm_p = sym.vectors["action"], sym.vectors[("observation", "privileged")]
    held_a, held_b, err = [], [], []
    for k in range(T):
        ob, *_ = b.step(perm_a(td["action"][k].double()).numpy())
        oa, *_ = a.step(td["action"][k].double().numpy())
        held_a.append(list(a.grasps.held_shoe))
        held_b.append(list(b.grasps.held_shoe))
        ref = perm_p(torch.as_tensor(oa["privileged"]).double()).numpy()
        err.append(np.abs(ob["privileged"][: 3 * 22 + 36] - ref[: 3 * 22 + 36]).max())
    assert any(h[0] or h[1] for h in held_a)  # the tab was held ...
    assert held_b == [h[::-1] for h in held_a]  # ... by the mirrored arm in the mirror
    assert max(err) < 1e-3  # lace, eyelets and shoe pose mirrored
