"""DualReplayBuffer: version-based eviction, even sampling, episode-respecting slices, teleop guard."""
from __future__ import annotations

import pytest
import torch
from tensordict import is_leaf_nontensor, NonTensorStack, TensorDict
from torchrl.envs.transforms import ActionChunkTransform

from torchrl_grrl.data.dataset import TrajectoryDataset, TrajectoryMetadata
from torchrl_grrl.data.replay import DualReplayBuffer


def episodes(lengths, *, tag=0.0):
    parts = []
    for T in lengths:
        parts.append(TensorDict({
            "observation": torch.randn(T, 3),
            "action": torch.arange(T, dtype=torch.float32).unsqueeze(-1).expand(T, 2) + tag,
            "tag": torch.full((T,), tag),
            ("next", "done"): torch.arange(T).eq(T - 1).unsqueeze(-1),
            ("next", "terminated"): torch.arange(T).eq(T - 1).unsqueeze(-1),
            ("next", "reward"): torch.zeros(T, 1),
        }, [T]))
    return torch.cat(parts)


def contents(rb):
    return rb.storage[: len(rb)]


def buffer(**kw):
    kw = {"slice_len": 4, "off_policy_capacity": 10_000, "on_policy_capacity": 200, **kw}
    return DualReplayBuffer(**kw)


def test_on_policy_keeps_two_most_recent_versions_and_moves_the_rest():
    rb = buffer()
    for v in range(5):
        rb.extend(episodes([10, 12], tag=float(v)), policy_version=v)
        assert rb.on_policy_versions == sorted({v, max(v - 1, 0)})
    on, off = contents(rb.on_policy), contents(rb.off_policy)
    assert sorted(on["policy_version"].unique().tolist()) == [3, 4]
    assert sorted(off["policy_version"].unique().tolist()) == [0, 1, 2]
    assert len(rb) == 5 * 22  # moved, not dropped
    # the moved data are intact: tags match versions and episodes stay contiguous
    assert torch.equal(off["tag"], off["policy_version"].float())
    for part in (on, off):
        ep = part["episode"]
        change = (ep[1:] != ep[:-1]).sum()
        assert change + 1 == ep.unique().numel()


def test_stale_version_goes_straight_off_policy():
    rb = buffer()
    rb.extend(episodes([8]), policy_version=5)
    rb.extend(episodes([8]), policy_version=6)
    rb.extend(episodes([8]), policy_version=2)  # a late straggler from an old policy
    assert rb.on_policy_versions == [5, 6]
    assert contents(rb.off_policy)["policy_version"].tolist() == [2] * 8


def test_overflow_moves_whole_oldest_episodes():
    rb = buffer(on_policy_capacity=30)
    rb.extend(episodes([10, 10]), policy_version=0)
    rb.extend(episodes([10, 10], tag=1.0), policy_version=1)  # 40 > 30: oldest whole episode(s) move
    on, off = contents(rb.on_policy), contents(rb.off_policy)
    assert len(on) + len(off) == 40 and len(on) <= 30
    assert off["policy_version"].tolist() == [0] * len(off) and len(off) == 10
    assert on["episode"].unique().numel() == 3
    with pytest.raises(ValueError, match="exceed the on-policy capacity"):
        rb.extend(episodes([31]), policy_version=2)


def test_even_sampling_and_episode_boundaries():
    H = 3
    rb = buffer(transform=ActionChunkTransform(H))
    rb.warm_start(episodes([9, 5, 11], tag=100.0), policy_version=0)
    rb.extend(episodes([7, 6], tag=200.0), policy_version=1)
    torch.manual_seed(0)
    for _ in range(5):
        s = rb.sample(16)
        assert s.batch_size == (16, 4)
        assert s["on_policy"][:8].logical_not().all() and s["on_policy"][8:].all()
        assert (s["tag"][:8] == 100).all() and (s["tag"][8:] == 200).all()
        valid = s.get(("collector", "mask"), torch.ones(16, 4, dtype=torch.bool)).reshape(16, 4)
        ep = s["episode"]
        assert ((ep == ep[:, :1]) | ~valid).all()  # a slice never crosses an episode
        # chunk targets stop at the episode end: padded entries repeat the last action
        chunk, pad = s["vla_action", "chunk"], s["action_is_pad"]
        step = s["action"][..., 0] - s["tag"]
        for b in range(16):
            for t in range(4):
                if not valid[b, t]:
                    continue
                for j in range(H):
                    if not pad[b, t, j]:
                        assert chunk[b, t, j, 0] - s["tag"][b, t] == step[b, t] + j


def test_one_empty_buffer_and_odd_batches():
    rb = buffer()
    with pytest.raises(RuntimeError, match="both buffers are empty"):
        rb.sample(4)
    rb.warm_start(episodes([10]), policy_version=0)
    assert rb.sample(3)["on_policy"].logical_not().all()  # all from the only non-empty buffer
    with pytest.raises(RuntimeError, match="on-policy buffer is empty"):
        rb.sample(4, require_both=True)
    rb.extend(episodes([10]), policy_version=1)
    with pytest.raises(ValueError, match="even"):
        rb.sample(3)


def test_a_late_old_version_stays_off_policy_after_overflow_moved_a_newer_one():
    """Recency counts the versions extended so far, not those overflow left on-policy."""
    rb = buffer(on_policy_capacity=20)
    rb.extend(episodes([10], tag=2.0), policy_version=2)
    rb.extend(episodes([10, 10], tag=3.0), policy_version=3)  # 30 > 20: version 2 moves off-policy
    assert rb.on_policy_versions == [3]
    rb.extend(episodes([10], tag=1.0), policy_version=1)  # older than both newest versions
    assert rb.on_policy_versions == [3] and len(contents(rb.on_policy)) == 20
    assert contents(rb.off_policy)["policy_version"].tolist() == [2] * 10 + [1] * 10
    rb.extend(episodes([4], tag=2.0), policy_version=2)  # still one of the two newest: on-policy
    assert rb.on_policy_versions == [2, 3]


def test_a_stale_batch_larger_than_the_on_policy_capacity_goes_off_policy():
    rb = buffer(on_policy_capacity=20)
    rb.extend(episodes([10]), policy_version=5)
    rb.extend(episodes([10]), policy_version=6)
    rb.extend(episodes([30]), policy_version=1)
    assert len(rb.off_policy) == 30 and rb.on_policy_versions == [5, 6]
    with pytest.raises(ValueError, match="30 transitions of policy version 7 exceed the on-policy capacity 20"):
        rb.extend(episodes([30]), policy_version=7)
    assert rb.on_policy_versions == [5, 6] and len(rb) == 50  # the refused batch changed nothing


def test_caller_episode_ids_only_delimit_episodes():
    """Two batches that each number their episodes from 0 stay two episodes in storage."""
    rb = buffer(slice_len=4)
    for tag in (1.0, 2.0):
        data = episodes([6], tag=tag).exclude(("next", "done"), ("next", "terminated"))
        data.set("episode", torch.zeros(6, dtype=torch.long))
        rb.extend(data, policy_version=1)
    stored = contents(rb.on_policy)
    assert stored["episode"].tolist() == [0] * 6 + [1] * 6
    both = episodes([3, 3], tag=3.0).exclude(("next", "done"), ("next", "terminated"))
    both.set("episode", torch.tensor([7, 7, 7, 4, 4, 4]))
    rb.extend(both, policy_version=1)
    assert contents(rb.on_policy)["episode"][12:].tolist() == [2, 2, 2, 3, 3, 3]
    s = rb.sample(400)
    valid = s.get(("collector", "mask")).reshape(s.shape)
    assert ((s["tag"] == s["tag"][:, :1]) | ~valid).all()


def test_teleop_kept_out_unless_asked(tmp_path):
    rb = buffer()
    with pytest.raises(ValueError, match="teleoperated"):
        rb.extend(episodes([5]), policy_version=0, source="teleop")
    with pytest.raises(ValueError, match="teleoperated"):
        rb.warm_start(episodes([5]), include_teleop=True)
    trajs = [episodes([6], tag=float(i)) for i in range(3)]
    meta = [TrajectoryMetadata("t", True, source="teleop"),
            TrajectoryMetadata("r", True, source="rollout", policy_version=4),
            TrajectoryMetadata("r", False, source="rollout")]
    ds = TrajectoryDataset.create(tmp_path / "d", trajs, meta)
    assert rb.warm_start(ds, policy_version=1) == 12
    off = contents(rb.off_policy)
    assert sorted(off["tag"].unique().tolist()) == [1.0, 2.0]
    assert off["policy_version"][off["tag"] == 1].unique().tolist() == [4]  # dataset's own version
    assert off["policy_version"][off["tag"] == 2].unique().tolist() == [1]
    ok = buffer(allow_teleop=True)
    ok.extend(episodes([5]), policy_version=0, source="teleop")
    assert ok.warm_start(ds, include_teleop=True) == 18


def test_a_dataset_warm_start_holds_the_entries_of_online_rollouts(tmp_path):
    """Recorded data plus the metadata's instruction per step; no annotations, labels or dataset ids."""
    trajs = [episodes([6], tag=float(i)) for i in range(2)]
    meta = [TrajectoryMetadata(f"task {i}", True, source="rollout") for i in range(2)]
    ds = TrajectoryDataset.create(tmp_path / "d", trajs, meta)
    ds.write_annotation("progress", torch.rand(len(ds)))
    rb = buffer(slice_len=3)
    assert rb.warm_start(ds) == 12
    online = episodes([6], tag=9.0)
    online.set("language_instruction", NonTensorStack.from_list(["task 9"] * 6))
    rb.extend(online, policy_version=1)
    s = rb.sample(64)
    assert "progress" not in s.keys() and "suboptimal_label" not in s.keys()
    valid = s.get(("collector", "mask")).reshape(s.shape)
    text = s.get("language_instruction").tolist()
    for b in range(64):
        for t in range(3):
            if valid[b, t]:
                assert text[b][t] == f"task {int(s['tag'][b, t])}"
    plain = buffer(slice_len=3)
    plain.warm_start(ds, instruction=False)
    plain.extend(episodes([6]), policy_version=1)
    assert "language_instruction" not in plain.sample(4).keys()


def test_collector_batches_split_rows_into_streams():
    rb = buffer()
    E, T = 3, 8
    data = TensorDict({
        "observation": torch.randn(E, T, 3), "action": torch.randn(E, T, 2),
        ("next", "done"): torch.zeros(E, T, 1, dtype=torch.bool),
    }, [E, T])
    data["next", "done"][0, 3] = True  # env 0 finishes an episode mid-batch
    rb.extend(data, policy_version=0)
    ep = contents(rb.on_policy)["episode"].reshape(E, T)
    assert ep[0, :4].unique().numel() == 1 and ep[0, 4:].unique().numel() == 1 and ep[0, 0] != ep[0, 4]
    assert len(set(ep[:, 0].tolist()) | set(ep[:, -1].tolist())) == 4  # rows never share an episode id
    with pytest.raises(KeyError, match="done"):
        rb.extend(TensorDict({"observation": torch.randn(4, 3)}, [4]), policy_version=1)


def test_memory_mapped_members(tmp_path):
    from torchrl.data import LazyMemmapStorage

    dirs = iter(["off", "on"])
    rb = buffer(storage_factory=lambda n: LazyMemmapStorage(n, scratch_dir=tmp_path / next(dirs)))
    for v in range(4):
        rb.extend(episodes([9, 7], tag=float(v)), policy_version=v)
    assert rb.on_policy_versions == [2, 3]
    assert sorted(contents(rb.off_policy)["policy_version"].unique().tolist()) == [0, 1]
    assert any((tmp_path / "on").rglob("*.memmap"))
    assert rb.sample(4).batch_size == (4, 4)


def test_every_step_is_sampled_equally_often():
    torch.manual_seed(0)
    rb = buffer(slice_len=8)
    rb.warm_start(episodes([30, 30]), policy_version=0)
    rb.extend(episodes([30, 30]), policy_version=1)
    s = rb.sample(2000)
    valid = s.get(("collector", "mask")).reshape(s.shape)
    step = s["action"][..., 0][valid].long()
    counts = torch.bincount(step, minlength=30).float()
    # span=True: the terminal step (the reward) is drawn as often as a middle step
    assert counts.min() > 0.8 * counts.mean() and counts.max() < 1.2 * counts.mean()
    assert ((s["episode"] == s["episode"][:, :1]) | ~valid).all()


@pytest.mark.parametrize("on_policy_data", [True, False])
def test_a_sample_is_exactly_what_the_member_buffers_own_sample_calls_give(on_policy_data):
    """sample() draws from the members' samplers and storages directly (no per-member buffer bookkeeping):
    the same slices, keys, shapes and dtypes as concatenating the members' own ``sample``, seed for seed."""

    def filled(seed):
        torch.manual_seed(0)  # the same episodes
        rb = buffer(transform=ActionChunkTransform(3), generator=torch.Generator().manual_seed(seed))
        rb.warm_start(episodes([9, 12, 7, 15]), policy_version=0)
        if on_policy_data:
            rb.extend(episodes([10, 8], tag=1.0), policy_version=1)
            rb.extend(episodes([11], tag=2.0), policy_version=2)
        return rb

    fast, reference = filled(5), filled(5)
    reference._draw = lambda member, n: member.sample(n)  # the members' full sample path
    reference._draw_both = lambda n: torch.cat([member.sample(n) for member in (reference.off_policy,
                                                                                reference.on_policy)])
    for _ in range(3):
        got, want = fast.sample(6), reference.sample(6)
        assert set(got.keys(True, True)) == set(want.keys(True, True))
        for key in want.keys(True, True):
            a, b = got.get(key), want.get(key)
            assert a.shape == b.shape and a.dtype == b.dtype and torch.equal(a, b), key
        assert bool(got["on_policy"][:, 0].any()) == on_policy_data


@pytest.mark.parametrize("storage", ["tensor", "memmap"])
@pytest.mark.parametrize("text", [False, True])
def test_the_one_pass_gather_of_both_members_equals_their_separate_gathers(tmp_path, storage, text):
    """Both members' slices are indexed straight into one output (memory-mapped storages and string
    leaves included): the same tensordict as gathering each member and concatenating."""
    from torchrl.data import LazyMemmapStorage

    dirs = iter(range(100))

    def filled():
        torch.manual_seed(0)
        kw = {}
        if storage == "memmap":
            kw["storage_factory"] = lambda n: LazyMemmapStorage(n, scratch_dir=tmp_path / str(next(dirs)))
        rb = buffer(generator=torch.Generator().manual_seed(2), **kw)
        data = [episodes([9, 12, 7]), episodes([10, 8], tag=1.0)]
        if text:  # one instruction per step, differing between steps (a stack of strings in the storage)
            for i, d in enumerate(data):
                d["language_instruction"] = [f"task {i} step {t}" for t in range(d.shape[0])]
        rb.warm_start(data[0], policy_version=0)
        rb.extend(data[1], policy_version=1)
        return rb

    fast, reference = filled(), filled()
    generic = reference._assemble
    fast._assemble = None  # the one-pass gather must not fall back
    reference._draw_both = lambda n: torch.cat([
        generic(m, *m.sampler.sample(m.storage, n)) for m in (reference.off_policy, reference.on_policy)])
    got, want = fast.sample(8), reference.sample(8)
    keys = set(want.keys(True, True, is_leaf=is_leaf_nontensor))
    assert set(got.keys(True, True, is_leaf=is_leaf_nontensor)) == keys
    assert ("language_instruction" in keys) == text  # a stack of strings is counted, and kept
    for key in keys:
        a, b = got.get(key), want.get(key)
        if key == "language_instruction":
            assert got.shape == (8, 4) and a.tolist() == b.tolist()
            continue
        assert type(a) is torch.Tensor and a.dtype == b.dtype and torch.equal(a, b), key


def test_members_with_different_entries_are_refused_by_name():
    rb = buffer()
    rb.warm_start(episodes([9, 12]), policy_version=0)
    on = episodes([10, 8], tag=1.0)
    on["extra"] = torch.ones(on.shape[0])
    rb.extend(on, policy_version=1)
    with pytest.raises(KeyError, match=r"only off-policy: \[\], only on-policy: \['extra'\]"):
        rb.sample(4)


def test_storages_the_slices_cannot_come_from_are_refused_when_built():
    from torchrl.data import LazyTensorStorage, ListStorage

    with pytest.raises(ValueError, match="one-dimensional TensorStorage .* got ListStorage"):
        buffer(storage_factory=lambda n: ListStorage(n))
    with pytest.raises(ValueError, match="got LazyTensorStorage with ndim=2"):
        buffer(storage_factory=lambda n: LazyTensorStorage(n, ndim=2))


def test_cached_slice_boundaries_follow_every_write():
    """The samplers keep the episode boundaries between samples; a write (extend, a storage set, empty)
    must make the next sample see the new episodes."""
    rb = buffer(slice_len=3)
    rb.warm_start(episodes([5, 5]), policy_version=0)
    rb.extend(episodes([6], tag=10.0), policy_version=1)
    before = rb.sample(400)
    assert int(before["episode"].max()) == 2
    rb.extend(episodes([4, 4], tag=20.0), policy_version=2)
    after = rb.sample(400)
    assert set(after["episode"][after["on_policy"]].unique().tolist()) == {2, 3, 4}
    # a direct storage write that splits episode 3 in two: slices must no longer cross the new boundary
    store = rb.on_policy.storage
    rows = contents(rb.on_policy)
    split = (rows["episode"] == 3).nonzero()[:2, 0]
    store.set(split, rows[split].set("episode", torch.full((2,), 7)))
    s = rb.sample(400)
    on = s[s["on_policy"][:, 0]]
    valid = on.get(("collector", "mask")).reshape(on.shape)
    assert (on["episode"] == 7).any()
    assert ((on["episode"] == on["episode"][:, :1]) | ~valid).all()
