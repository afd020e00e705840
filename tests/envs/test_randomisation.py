"""Layout randomisations beyond the shoe pose: crossed ends and rotated shoes.

Crossed ends (the two free ends laid crossing in front of the toe) are drawn
only at ``difficulty > 0``, from a stream of their own, so that every layout
field drawn before them, and every difficulty-0 layout, is unchanged.
"""
import numpy as np
import pytest

from bytemini import ShoeLacingEnv, ShoeLacingSim, TaskConfig
from bytemini.symmetry import PhysicsMirror
from bytemini.teleop import TeleopNoise, collect_episode

from teleop_episodes import first_success


def _crossed(sim, n):
    return [sim.sample_layout()["crossed_ends"] for _ in range(n)]


def test_crossed_ends_are_seeded_and_grow_with_difficulty():
    assert _crossed(ShoeLacingSim(seed=4, config=TaskConfig(difficulty=1.0)), 50) == _crossed(
        ShoeLacingSim(seed=4, config=TaskConfig(difficulty=1.0)), 50
    )
    frac = {
        d: np.mean([c is not None for c in _crossed(ShoeLacingSim(seed=0, config=TaskConfig(difficulty=d)), 400)])
        for d in (0.0, 0.5, 1.0)
    }
    assert frac[0.0] == 0.0 and 0.0 < frac[0.5] < frac[1.0]
    both = set(_crossed(ShoeLacingSim(seed=1, config=TaskConfig(difficulty=1.0)), 200))
    assert both == {None, "left", "right"}  # either end may lie on top


def test_crossed_ends_leave_the_other_fields_untouched():
    # the other layout fields come from the same draws whatever the difficulty
    # stream of crossed ends does (here: difficulty 0 never draws it)
    sim = ShoeLacingSim(seed=7, config=TaskConfig(difficulty=0.0))
    state = sim._extra_rng.bit_generator.state
    for _ in range(20):
        assert sim.sample_layout()["crossed_ends"] is None
    assert sim._extra_rng.bit_generator.state == state
    a = ShoeLacingSim(seed=3, config=TaskConfig(difficulty=1.0))
    b = ShoeLacingSim(seed=3, config=TaskConfig(difficulty=1.0))
    b._extra_rng = np.random.default_rng(123)  # another crossed-ends stream
    for _ in range(10):
        la, lb = a.sample_layout(), b.sample_layout()
        la.pop("crossed_ends"), lb.pop("crossed_ends")
        assert la == lb


@pytest.mark.parametrize("top", ["left", "right"])
def test_crossed_layout_lies_crossed_and_laced(top):
    sim = ShoeLacingSim(seed=0, config=TaskConfig(difficulty=0.5))
    sim.reset(options={"crossed_ends": top, "shoe_pose": (0.55, 0.0, 0.0)})
    info = sim.privileged_info()
    ne = sim.geom.num_eyelets
    tot = info["total_counts"]
    assert tot[0] == 1 and tot[ne] == -1 and not np.any(np.delete(tot, [0, ne]))
    kp = info["keypoints"]
    shoe = sim.data.xpos[sim.m.shoe_body]
    # each tip lies beyond the shoe's midline, in front of the toe, on the table
    assert kp[0, 1] < shoe[1] < kp[-1, 1]
    assert min(kp[0, 0], kp[-1, 0]) > shoe[0] + 0.15
    assert kp[:, 2].min() > sim.geom.table_top
    with pytest.raises(ValueError, match="crossed_ends"):
        sim.reset(options={"crossed_ends": "both"})


def test_mirror_swaps_the_end_on_top():
    sim = ShoeLacingSim(seed=0, config=TaskConfig(difficulty=0.5))
    sim.reset(options={"crossed_ends": "left"})
    assert PhysicsMirror(sim)(sim.get_state())["layout"]["crossed_ends"] == "right"


def test_teleop_handles_crossed_ends():
    # 4 seeded episodes, either end on top; the clean operator succeeds in 10 of 10
    # (seeds 0-4, both sides) on MuJoCo 4.0.1 and 9 of 10 on 4.1.0: a rate, not one chaotic trajectory
    env = ShoeLacingEnv(config=TaskConfig(difficulty=0.5))
    successes = 0
    for seed, top in ((0, "left"), (0, "right"), (1, "left"), (1, "right")):
        td, meta = collect_episode(env, seed=seed, noise=TeleopNoise.clean(), options={"crossed_ends": top})
        assert meta["layout"]["crossed_ends"] == top
        assert meta["stage_reached"]["picked"], (seed, top)
        successes += bool(meta["success"])
    assert successes >= 3, f"{successes} of 4 crossed-ends episodes succeeded"


@pytest.mark.parametrize("yaw", [-0.75, 0.75])
def test_teleop_turns_to_face_a_rotated_shoe(yaw):
    env = ShoeLacingEnv(config=TaskConfig(difficulty=1.0))
    td, meta = first_success(env, (1, 2, 3), noise=TeleopNoise.clean(), options={"shoe_pose": (0.56, 0.0, yaw), "crossed_ends": None})
    base_yaw = td["next", "observation", "state"][:, 2]
    assert abs(float(base_yaw[-1]) - yaw) < 0.15  # it turned the base to face the shoe


@pytest.mark.parametrize("kwargs, match", [
    ({"eyelet_radius": 0.004}, "no room for the lace"),
    ({"eyelet_radius": 0.014}, "overlap"),  # at the default 30 mm pitch
    ({"eyelet_radius": 0.011, "eyelet_pitch": 0.026}, "overlap"),
])
def test_scene_geometry_rejects_rings_that_do_not_fit(kwargs, match):
    from bytemini.scene import SceneGeometry

    with pytest.raises(ValueError, match=match):
        SceneGeometry(**kwargs)
    SceneGeometry(eyelet_radius=0.014, eyelet_pitch=0.036)  # wider rings, spaced out: fine


def test_a_lace_laid_into_the_shoe_is_refused(monkeypatch):
    # the settling run must never have to push a laid lace out of the shoe (how hard
    # the solver pushes is its own choice: MuJoCo 4.1 threw the shoe): reset says so
    from bytemini.scene import SceneGeometry

    sim = ShoeLacingSim(seed=0, config=TaskConfig(difficulty=0.5))
    opts = {"crossed_ends": "left", "shoe_pose": (0.55, 0.0, 0.0), "size_index": 2}
    sim.reset(options=opts)  # the layouts as laid are clear of it
    # crossed ends that turn across right after the eyelet (as they were first laid): into the sole
    monkeypatch.setattr(SceneGeometry, "shoe_front", -1.0)
    with pytest.raises(RuntimeError, match="cannot be laid: the lace reaches .* mm into the shoe"):
        sim.reset(options=opts)
