"""Hindsight failures and the sparse terminal reward reproduce the paper's chunk targets."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_grrl.data.dataset import TrajectoryDataset, TrajectoryMetadata
from torchrl_grrl.data.hindsight import (
    add_hindsight_failures,
    discounted_return,
    hindsight_failures,
    terminal_success_reward,
)


def traj(T, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({
        ("observation", "state"): torch.randn(T, 3, generator=g),
        "action": torch.randn(T, 2, generator=g),
        ("next", "observation", "state"): torch.randn(T, 3, generator=g),
        "suboptimal_label": torch.rand(T, generator=g) < 0.5,
    }, [T])


def chunk_target(reward, terminated, value_next, gamma, t, k):
    """k-step chunk target at 0-based t, bootstrapping from V(s_{t+k}) (the reference backup)."""
    T = reward.shape[0]
    out = 0.0
    for j in range(k):
        if t + j >= T:
            return out
        out += gamma ** j * float(reward[t + j])
        if terminated[t + j]:
            return out
    return out + gamma ** k * float(value_next[t + k - 1])


@pytest.mark.parametrize("success", [True, False])
@pytest.mark.parametrize("k", [1, 4, 7])
def test_chunk_targets_reproduce_gamma_power(success, k):
    T, gamma = 12, 0.9
    td = terminal_success_reward(traj(T), success)
    r = td["next", "reward"].flatten()
    term = td["next", "terminated"].flatten()
    assert td["next", "done"].flatten().tolist() == [False] * (T - 1) + [True]
    G = discounted_return(r, term, gamma)
    # V(s_{t+1}) of the policy that produced the data is its return-to-go from t+1
    v_next = torch.cat([G[1:], torch.zeros(1)])
    for t in range(T):
        expected = gamma ** (T - 1 - t) * float(success)  # the paper's gamma^(T-t) I(tau), 1-based t
        assert chunk_target(r, term, v_next, gamma, t, k) == pytest.approx(expected, abs=1e-6)
        assert float(G[t]) == pytest.approx(expected, abs=1e-6)


def test_hindsight_failures_are_terminated_prefixes():
    T = 10
    src = terminal_success_reward(traj(T), True)
    fails = hindsight_failures(src, [3, 7])
    assert [f.shape[0] for f in fails] == [3, 7]
    for m, f in zip([3, 7], fails):
        assert torch.equal(f["action"], src["action"][:m])
        assert torch.equal(f["next", "observation", "state"], src["next", "observation", "state"][:m])
        assert torch.equal(f["suboptimal_label"], src["suboptimal_label"][:m])
        assert f["next", "reward"].sum() == 0
        assert f["next", "terminated"].flatten().tolist() == [False] * (m - 1) + [True]
        assert not f["next", "truncated"].any()
    assert src["next", "reward"].sum() == 1  # the source is untouched
    with pytest.raises(ValueError, match="strictly increasing"):
        hindsight_failures(src, [5, 2])
    with pytest.raises(ValueError, match="1..9"):
        hindsight_failures(src, [10])


def test_hindsight_prefixes_carry_every_per_step_column(tmp_path):
    """A per-step column the library knows nothing of (here a second bool label) is stored,
    read back and copied into the hindsight prefixes like the data it sits next to."""
    trajs = []
    for seed, T in ((0, 8), (1, 9)):
        t = terminal_success_reward(traj(T, seed), True)
        t.set("other_label", torch.arange(T) % 3 == 1)
        trajs.append(t)
    meta = [TrajectoryMetadata("a", True, retry_keyframes=(3, 6)), TrajectoryMetadata("b", True, retry_keyframes=(4,))]
    ds = TrajectoryDataset.create(tmp_path / "d", trajs, meta)
    assert ds.data["other_label"].dtype == torch.bool and ds.data["other_label"].shape == (17,)
    added = add_hindsight_failures(ds)
    assert ds.traj_length[list(added)].tolist() == [3, 6, 4]
    for i in added:
        parent, k = ds.metadata[i].parent, ds.metadata[i].extra["retry_keyframe"]
        assert torch.equal(ds.trajectory(i)["other_label"], trajs[parent]["other_label"][:k])
        assert torch.equal(ds.trajectory(i)["suboptimal_label"], trajs[parent]["suboptimal_label"][:k])
    # the dataset refuses an append without the column, naming it
    bare = terminal_success_reward(traj(5, 3), True)
    with pytest.raises(Exception, match="other_label"):
        ds.append([bare], [TrajectoryMetadata("c", True)])


def test_add_hindsight_failures_to_dataset(tmp_path):
    trajs = [terminal_success_reward(traj(8, 0), True), terminal_success_reward(traj(6, 1), False),
             terminal_success_reward(traj(9, 2), True)]
    meta = [TrajectoryMetadata("a", True, retry_keyframes=(2, 5, 8)), TrajectoryMetadata("b", False, retry_keyframes=(3,)),
            TrajectoryMetadata("c", True)]
    ds = TrajectoryDataset.create(tmp_path / "d", trajs, meta)
    added = add_hindsight_failures(ds)
    # keyframe 8 == T gives no proper prefix; failures are not expanded; no keyframes, nothing
    assert list(added) == [3, 4]
    assert [ds.metadata[i].parent for i in added] == [0, 0]
    assert [ds.metadata[i].extra["retry_keyframe"] for i in added] == [2, 5]
    assert all(not ds.metadata[i].success and ds.metadata[i].source == "hindsight" for i in added)
    assert ds.traj_length[3:].tolist() == [2, 5]
    assert ds.trajectory(4)["next", "reward"].sum() == 0 and bool(ds.trajectory(4)["next", "terminated"][-1])
    assert list(add_hindsight_failures(ds)) == []  # idempotent


def flagged(T, done_shape=(1,), with_flags=True):
    td = TensorDict({"action": torch.arange(2.0 * T).view(T, 2), ("next", "reward"): torch.zeros(T, 1),
                     ("next", "done"): torch.arange(T).eq(T - 1).reshape(T, *done_shape)}, [T])
    if with_flags:
        td["next", "terminated"] = td["next", "done"].clone()
        td["next", "truncated"] = torch.zeros_like(td["next", "done"])
    return td


@pytest.mark.parametrize("done_shape,with_flags", [((1,), False), ((), True), ((), False)],
                         ids=["done_only", "flags_of_shape_T", "done_of_shape_T_only"])
def test_failures_keep_the_schema_of_the_dataset(tmp_path, done_shape, with_flags):
    """Data with done alone, or flags of shape [T], took [T, 1] flags with terminated / truncated added."""
    ds = TrajectoryDataset.create(tmp_path / "d", [flagged(6, done_shape, with_flags)],
                                  [TrajectoryMetadata("x", True, retry_keyframes=(3,))])
    assert add_hindsight_failures(ds) == range(1, 2)
    fail = ds.trajectory(1)
    assert fail["next", "done"].shape == (3, *done_shape) and fail["next", "done"].flatten().tolist() == [0, 0, 1]
    assert (("next", "terminated") in fail.keys(True)) == with_flags
    if with_flags:
        assert fail["next", "terminated"].flatten().tolist() == [0, 0, 1] and not fail["next", "truncated"].any()
    # a time-out on data with done alone needs the two flags to say so
    out = terminal_success_reward(flagged(4, done_shape, False), False, terminated=False)
    assert out["next", "terminated"].shape == (4, 1) and not out["next", "terminated"].any()
    assert out["next", "truncated"].flatten().tolist() == [0, 0, 0, 1]


@pytest.mark.parametrize("order", ["hindsight_first", "mirror_first"])
def test_hindsight_and_mirroring_in_any_order_make_each_trajectory_once(tmp_path, order):
    from torchrl_grrl.data.mirror import append_mirrored, MirrorTransform
    from torchrl_grrl.data.symmetry import SignedPermutation, Symmetry

    mirror = MirrorTransform(Symmetry({"action": SignedPermutation((1, 0), (1.0, 1.0))},
                                      word_pairs=(("left", "right"),)))
    ds = TrajectoryDataset.create(tmp_path / "d", [flagged(6)], [TrajectoryMetadata("go left", True, retry_keyframes=(2, 4))])
    steps = [add_hindsight_failures, lambda d: append_mirrored(d, mirror)]
    if order == "mirror_first":
        steps.reverse()
    for step in steps * 3:
        step(ds)
    ds = TrajectoryDataset(tmp_path / "d")
    # the trajectory, its 2 failures, and the mirror images of all three: 6, each exactly once
    seen = {(ds.metadata[i].instruction, tuple(ds.trajectory(i)["action"].flatten().tolist()))
            for i in range(ds.num_trajectories)}
    assert ds.num_trajectories == 6 and len(seen) == 6
    assert sorted(len(t) // 2 for _, t in seen) == [2, 2, 4, 4, 6, 6]
