"""Progress scoring, the δ-drop filter, the filtered sampler, baselines and filter-quality metrics."""
from __future__ import annotations

import itertools

import pytest
import torch
from scipy.stats import mannwhitneyu
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs.transforms import ActionChunkTransform

from torchrl_grrl.data.dataset import TrajectoryDataset, TrajectoryMetadata
from torchrl_grrl.data.filter_quality import auroc, binary_metrics, dilate_labels, filter_report, plot_progress
from torchrl_grrl.data.hindsight import terminal_success_reward
from torchrl_grrl.data.progress import (
    FilteredChunkSampler,
    ProgressScorer,
    filter_dataset,
    progress_from_logits,
    suboptimal_mask,
    window_max_drop,
)
from torchrl_grrl.data.progress_baselines import (
    chunk_transitions,
    fit_regression_progress,
    make_scalar_td3bc_loss,
)
from torchrl_grrl.data.synthetic import waypoint_demonstrations
from torchrl_grrl.modules.mlp_chunk import RegressionProgressModel, ScalarChunkCritic
from torchrl_grrl.objectives import load_trained_qvalue
from torchrl_grrl.value import CategoricalSupport

STATE = ("observation", "state")
H = 4


def make_dataset(root, lengths=(7, 3, 9, 5), seed=0):
    g = torch.Generator().manual_seed(seed)
    trajs, meta = [], []
    for i, T in enumerate(lengths):
        td = TensorDict({
            STATE: torch.randn(T, 3, generator=g),
            "action": torch.randn(T, 2, generator=g),
            ("next", STATE): torch.randn(T, 3, generator=g),
            "suboptimal_label": torch.rand(T, generator=g) < 0.3,
        }, [T])
        trajs.append(terminal_success_reward(td, i % 2 == 0))
        meta.append(TrajectoryMetadata("t", i % 2 == 0))
    return TrajectoryDataset.create(root, trajs, meta)


class LinearCritic(nn.Module):
    """Deterministic logits from the state and the chunk (so scores depend on both)."""

    def __init__(self, atoms=11):
        super().__init__()
        g = torch.Generator().manual_seed(0)
        self.ws = nn.Parameter(torch.randn(3, atoms, generator=g))
        self.wa = nn.Parameter(torch.randn(2, atoms, generator=g))

    def forward(self, state, chunk, pad):
        per_head = (chunk * (~pad).unsqueeze(-1)).cumsum(-2) @ self.wa  # [N, H, atoms]
        return (state @ self.ws).unsqueeze(-2) + per_head


def critic_module(atoms=11):
    return TensorDictModule(LinearCritic(atoms), in_keys=[STATE, ("vla_action", "chunk"), "action_is_pad"],
                            out_keys=["state_action_value_logits"])


def test_progress_from_logits_is_softmax_mean_of_last_head():
    support = CategoricalSupport(num_atoms=7)
    logits = torch.randn(5, H, 7)
    expected = (logits[:, -1].softmax(-1) * torch.linspace(0, 1, 7)).sum(-1)
    torch.testing.assert_close(progress_from_logits(logits, support), expected)
    with pytest.raises(ValueError, match="num_atoms=7"):
        progress_from_logits(torch.randn(5, H, 6), support)
    # near an episode end the full chunk is its valid prefix: the last valid head
    pad = torch.tensor([[False] * H, [False, False, True, True], [False] + [True] * (H - 1),
                        [False] * H, [False, True, True, True]])
    heads = torch.tensor([H - 1, 1, 0, H - 1, 0])
    per_head = (logits.softmax(-1) * torch.linspace(0, 1, 7)).sum(-1)
    torch.testing.assert_close(progress_from_logits(logits, support, pad), per_head[torch.arange(5), heads])


def test_given_success_reading_is_the_mean_above_the_lowest_atom():
    support = CategoricalSupport(num_atoms=7)
    atoms = torch.linspace(0, 1, 7)
    logits = torch.randn(5, H, 7)
    p = logits[:, -1].softmax(-1)
    # independent reference: drop the failure atom's probability, renormalise, take the mean
    expected = (p[:, 1:] * atoms[1:]).sum(-1) / p[:, 1:].sum(-1)
    torch.testing.assert_close(progress_from_logits(logits, support, reading="given_success"), expected)
    torch.testing.assert_close(support.mean_above_min(logits[:, -1]), expected)
    # the same chance of success with less time to go reads higher; the plain mean mixes both
    fail = torch.tensor(0.4)
    sooner = torch.tensor([fail, 0, 0, 0, 0, 0, 1 - fail]).log()
    later = torch.tensor([fail, 0, 0, 1 - fail, 0, 0, 0]).log()
    riskier = torch.tensor([0.8, 0, 0, 0, 0, 0, 0.2]).log()
    read = lambda x, r: progress_from_logits(x, support, reading=r).item()  # noqa: E731
    assert read(sooner, "given_success") == pytest.approx(1.0) and read(later, "given_success") == pytest.approx(0.5)
    assert read(riskier, "given_success") == pytest.approx(1.0)  # failing more often is no drop of this reading
    assert read(riskier, "mean") == pytest.approx(0.2) and read(sooner, "mean") == pytest.approx(0.6)
    with pytest.raises(ValueError, match="reading must be one of"):
        progress_from_logits(logits, support, reading="median")


def test_scorer_reads_the_distribution_as_asked(tmp_path):
    ds = make_dataset(tmp_path / "d")
    support = CategoricalSupport(num_atoms=11)
    module = critic_module()
    rows = ds.data.clone()
    given = ProgressScorer(module, chunk_size=H, support=support, reading="given_success").score(rows.clone())
    # reference: the logits of each step's own chunk, read above the lowest atom on the last valid head
    chunked = ActionChunkTransform(H)(rows.clone().unsqueeze(0))[0]
    logits = module.module(rows[STATE], chunked["vla_action", "chunk"], chunked["action_is_pad"]).detach()
    torch.testing.assert_close(given, progress_from_logits(logits, support, chunked["action_is_pad"],
                                                           reading="given_success"))
    assert not torch.allclose(given, ProgressScorer(module, chunk_size=H, support=support).score(rows.clone()))
    with pytest.raises(ValueError, match="reading must be one of"):
        ProgressScorer(module, chunk_size=H, support=support, reading="mode")
    with pytest.raises(ValueError, match="pass support="):
        ProgressScorer(module, chunk_size=H, reading="given_success")


def test_scorer_uses_each_trajectorys_own_chunks(tmp_path):
    ds = make_dataset(tmp_path / "d")
    support = CategoricalSupport(num_atoms=11)
    module = critic_module()
    scorer = ProgressScorer(module, chunk_size=H, support=support, block_size=4)  # blocks cut trajectories
    rho = scorer(ds)
    assert torch.equal(TrajectoryDataset(tmp_path / "d").annotation("progress"), rho)
    # reference: each trajectory chunked on its own with ActionChunkTransform
    chunker = ActionChunkTransform(H)
    for i in range(ds.num_trajectories):
        traj = ds.trajectory(i, annotations=False).clone()
        c = chunker(traj.unsqueeze(0))[0]
        logits = module.module(traj[STATE], c["vla_action", "chunk"], c["action_is_pad"])
        start = int(ds.traj_start[i])
        torch.testing.assert_close(rho[start:start + traj.shape[0]],
                                   progress_from_logits(logits, support, c["action_is_pad"]).detach())
    # a critic whose head j puts all mass on atom j: "last" reads H-1 even where it is padded,
    # "last_valid" reads the head at the episode end
    by_head = TensorDictModule(lambda s, c: torch.eye(11)[:H].expand(*s.shape[:-1], H, 11) * 1e4,
                               in_keys=[STATE, ("vla_action", "chunk")], out_keys=["state_action_value_logits"])
    rows = ds.data.clone()
    last = ProgressScorer(by_head, chunk_size=H, support=support, head="last").score(rows)
    valid = ProgressScorer(by_head, chunk_size=H, support=support).score(rows)
    assert torch.allclose(last, torch.full_like(last, (H - 1) / 10))
    steps_left = (ds.traj_start + ds.traj_length)[rows["episode"]] - torch.arange(len(ds))
    torch.testing.assert_close(valid, (steps_left.clamp(max=H) - 1).float() / 10)
    with pytest.raises(ValueError, match="last_valid"):
        ProgressScorer(module, chunk_size=H, head="first")
    # one big block gives the same numbers
    torch.testing.assert_close(ProgressScorer(module, chunk_size=H, support=support, block_size=10_000)
                               .score(ds.data.clone()), rho.clone())


def test_scorer_asks_for_the_full_chunk_head_and_rescores_only_the_cut_chunks(tmp_path):
    from torchrl_grrl.modules import MLPChunkCritic, only_full_chunk_head_requested

    ds = make_dataset(tmp_path / "d")
    support = CategoricalSupport(num_atoms=11)
    torch.manual_seed(0)
    net = MLPChunkCritic(3, 2, H, num_atoms=11, hidden=(16,))
    calls = []

    def recorded(state, chunk):
        calls.append((only_full_chunk_head_requested(), state.shape[0]))
        return net(state, chunk)

    module = TensorDictModule(recorded, in_keys=[STATE, ("vla_action", "chunk")], out_keys=["state_action_value_logits"])
    rows = ds.data.clone()
    rho = ProgressScorer(module, chunk_size=H, support=support).score(rows.clone())
    # reference: every head of each step's own chunk, read at the last valid head
    chunked = ActionChunkTransform(H)(rows.clone().unsqueeze(0))[0]
    pad = chunked["action_is_pad"]
    with torch.no_grad():
        logits = net(rows[STATE], chunked["vla_action", "chunk"])
    torch.testing.assert_close(rho, progress_from_logits(logits, support, pad))
    # one pass for the full-chunk head of every row, then every head for the chunks an episode end cuts
    cut = int(pad.any(-1).sum())
    assert 0 < cut < len(ds) and calls == [(True, len(ds)), (False, cut)]
    calls.clear()
    last = ProgressScorer(module, chunk_size=H, support=support, head="last").score(rows.clone())
    assert calls == [(True, len(ds))]  # head H - 1 everywhere: no second pass
    torch.testing.assert_close(last, progress_from_logits(logits, support))


def test_scorer_scalar_outputs_and_errors(tmp_path):
    ds = make_dataset(tmp_path / "d")
    reg = TensorDictModule(RegressionProgressModel(3, hidden=(8,)), in_keys=[STATE], out_keys=["progress_regression"])
    rho = ProgressScorer(reg, chunk_size=H).set_keys(value="progress_regression")(ds, key="progress_regression")
    torch.testing.assert_close(rho.clone(), reg.module(ds.data[STATE].clone()).flatten().detach())
    critic = TensorDictModule(ScalarChunkCritic(3, 2, H, hidden=(8,)), in_keys=[STATE, ("vla_action", "chunk")],
                              out_keys=["state_action_value"])
    assert ProgressScorer(critic, chunk_size=H).set_keys(value="state_action_value").score(ds.data.clone()).shape == (24,)
    with pytest.raises(ValueError, match="one value per step"):
        ProgressScorer(critic_module(), chunk_size=H).score(ds.data.clone())
    with pytest.raises(KeyError, match="did not write"):
        ProgressScorer(reg, chunk_size=H).score(ds.data.clone())
    with pytest.raises(ValueError, match="unknown key"):
        ProgressScorer(reg, chunk_size=H).set_keys(nope="x")


def brute_force_drop(rho, episode, horizon):
    out = torch.zeros_like(rho)
    n = rho.shape[0]
    for t in range(n):
        window = [k for k in range(t, min(n, t + horizon))]
        window = [k for k in itertools.takewhile(lambda k: episode[k] == episode[t], window)]
        out[t] = max((rho[i] - rho[j]).item() for i in window for j in window if i <= j)
    return out


@pytest.mark.parametrize("horizon", [1, 3, 6])
def test_window_max_drop_matches_brute_force(horizon):
    g = torch.Generator().manual_seed(horizon)
    rho = torch.rand(60, generator=g)
    episode = torch.repeat_interleave(torch.arange(6), torch.tensor([5, 1, 20, 9, 15, 10]))
    torch.testing.assert_close(window_max_drop(rho, episode, horizon), brute_force_drop(rho, episode, horizon))
    mask = suboptimal_mask(rho, episode, horizon, 0.25)
    assert torch.equal(mask, brute_force_drop(rho, episode, horizon) > 0.25)


def test_drop_is_from_running_max_not_endpoints():
    ep = torch.zeros(6, dtype=torch.long)
    rise_dip_recover = torch.tensor([0.1, 0.6, 0.2, 0.7, 0.8, 0.9])
    assert window_max_drop(rise_dip_recover, ep, 4)[0] == pytest.approx(0.4)  # 0.6 -> 0.2, though end > start
    assert window_max_drop(torch.linspace(0, 1, 6), ep, 6).abs().max() == 0  # monotone progress never drops


def test_filter_dataset_streams_and_sampler_honours_mask(tmp_path):
    ds = make_dataset(tmp_path / "d", lengths=(30, 12, 25, 40))
    g = torch.Generator().manual_seed(1)
    ds.write_annotation("progress", torch.rand(len(ds), generator=g))
    mask = filter_dataset(ds, horizon=H, delta=0.5, block_size=7).clone()
    ep = ds.data["episode"].clone()
    assert torch.equal(mask, suboptimal_mask(ds.annotation("progress").clone(), ep, H, 0.5))
    assert torch.equal(ds.annotation("progress_drop").clone(), window_max_drop(ds.annotation("progress").clone(), ep, H))
    assert 0 < int(mask.sum()) < len(ds)
    ds = TrajectoryDataset(tmp_path / "d")
    storage = ds.storage()
    # 4096 uniform draws over ~100 kept steps miss one with probability ~1e-15 (512 missed one now and then)
    torch.manual_seed(0)
    rb = TensorDictReplayBuffer(storage=storage, sampler=FilteredChunkSampler(chunk_size=H), batch_size=4096)
    s = rb.sample()
    idx = s["index"]
    assert not mask[idx].any() and s["suboptimal"].logical_not().all()
    assert set(idx.tolist()) == set((~mask).nonzero().flatten().tolist())  # every kept step is reachable
    # chunks equal ActionChunkTransform's on the trajectory
    chunker = ActionChunkTransform(H)
    ref = torch.cat([chunker(ds.trajectory(i, annotations=False).clone().unsqueeze(0))[0]
                     .select(("vla_action", "chunk"), "action_is_pad") for i in range(ds.num_trajectories)])
    assert torch.equal(s["vla_action", "chunk"], ref["vla_action", "chunk"][idx])
    assert torch.equal(s["action_is_pad"], ref["action_is_pad"][idx])
    # the storage is the memory map itself: no copy of the dataset
    assert storage._storage[("observation", "state")].untyped_storage().data_ptr() == \
        ds.data[("observation", "state")].untyped_storage().data_ptr()
    with pytest.raises(KeyError, match="filter_dataset"):
        TensorDictReplayBuffer(storage=ds.storage(), sampler=FilteredChunkSampler(chunk_size=H, mask_key="nope"),
                               batch_size=4).sample()
    everything = torch.ones(len(ds), dtype=torch.bool)
    with pytest.raises(RuntimeError, match="masked out"):
        TensorDictReplayBuffer(storage=ds.storage(), sampler=FilteredChunkSampler(chunk_size=H, mask=everything),
                               batch_size=4).sample()


def test_sampler_can_cut_chunks_before_excluded_steps(tmp_path):
    """``cut_at_excluded``: a kept step's chunk ends before the next excluded step of its episode (padded by
    repeating its last kept action, masked), checked against a loop over the rows; without it the chunk runs
    on through excluded steps."""
    ds = make_dataset(tmp_path / "d", lengths=(30, 12, 25))
    n = len(ds)
    excluded = torch.zeros(n, dtype=torch.bool)
    excluded[[5, 6, 7, 20, 29, 31, 50]] = True  # runs inside episodes, an episode's last row, one at a start
    ep, actions = ds.data["episode"].clone(), ds.data["action"].clone()
    torch.manual_seed(0)
    rb = TensorDictReplayBuffer(storage=ds.storage(), batch_size=4096,
                                sampler=FilteredChunkSampler(chunk_size=H, mask=excluded, cut_at_excluded=True))
    s = rb.sample()
    idx = s["index"]
    assert not excluded[idx].any() and set(idx.tolist()) == set((~excluded).nonzero().flatten().tolist())
    for row, t in enumerate(idx.tolist()[:400]):
        stop = t
        while stop + 1 < n and ep[stop + 1] == ep[t] and not excluded[stop + 1] and stop + 1 < t + H:
            stop += 1
        want = torch.stack([actions[min(t + j, stop)] for j in range(H)])
        assert torch.equal(s["vla_action", "chunk"][row], want), t
        assert s["action_is_pad"][row].tolist() == [t + j > stop for j in range(H)], t
    cut = s["action_is_pad"][idx == 4]  # the step before the run 5-7: only its own action is a target
    assert cut.numel() and cut[0].tolist() == [False] + [True] * (H - 1)
    plain = TensorDictReplayBuffer(storage=ds.storage(), batch_size=4096,
                                   sampler=FilteredChunkSampler(chunk_size=H, mask=excluded)).sample()
    runs_on = plain["action_is_pad"][plain["index"] == 4]
    assert runs_on.numel() and not runs_on.any()  # runs on through the excluded steps


def test_sampler_follows_overwrites_of_a_full_ring_storage():
    """Overwriting a full storage keeps its length; the sampler must still see the new mask and episodes."""
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    def rows(excluded, first_episode):
        return TensorDict({"action": torch.arange(6.0).unsqueeze(-1),
                           "episode": torch.tensor([0, 0, 0, 1, 1, 1]) + first_episode,
                           "suboptimal": torch.tensor(excluded).bool()}, [6])

    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(6), sampler=FilteredChunkSampler(chunk_size=2),
                                batch_size=64)
    rb.extend(rows([1, 1, 0, 1, 1, 1], 0))
    assert set(rb.sample()["index"].tolist()) == {2}
    rb.extend(rows([0, 1, 1, 1, 1, 1], 10))  # every row overwritten: only row 0 is kept now
    s = rb.sample()
    assert set(s["index"].tolist()) == {0}
    assert s["vla_action", "chunk"][0].flatten().tolist() == [0.0, 1.0]


def test_sampler_keeps_an_episode_written_across_a_ring_storages_wrap_point_whole():
    """A full ring storage that wrapped holds an episode's first steps at its end and the rest at its
    start: its chunks run on across the wrap point (checked against ActionChunkTransform on the episodes
    in write order), as TorchRL's SliceSampler reads such a storage."""
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    def episode(actions, ep):
        t = len(actions)
        return TensorDict({"action": torch.tensor(actions, dtype=torch.float32).unsqueeze(-1),
                           "episode": torch.full((t,), ep), "suboptimal": torch.zeros(t, dtype=torch.bool),
                           ("next", "done"): torch.arange(t).eq(t - 1).unsqueeze(-1)}, [t])

    first, second = episode([0, 1, 2, 3], 0), episode([10, 11, 12, 13], 1)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(6), sampler=FilteredChunkSampler(chunk_size=3),
                                batch_size=4096)
    rb.extend(first)
    rb.extend(second)  # rows 4, 5, 0, 1: storage actions [12, 13, 2, 3, 10, 11]
    assert rb.storage[:6]["action"].flatten().tolist() == [12, 13, 2, 3, 10, 11]
    torch.manual_seed(0)
    s = rb.sample()
    idx = s["index"]
    assert set(idx.tolist()) == set(range(6))
    # the reference: ActionChunkTransform over what is left of each episode, in write order
    chunker = ActionChunkTransform(3)
    left = {2: first[2:], 4: second}  # storage row of each episode's first remaining step
    want = {}
    for row0, ep in left.items():
        ref = chunker(ep.unsqueeze(0))[0]
        for j in range(ep.shape[0]):
            want[(row0 + j) % 6] = (ref["vla_action", "chunk"][j], ref["action_is_pad"][j])
    for k, t in enumerate(idx.tolist()):
        assert torch.equal(s["vla_action", "chunk"][k], want[t][0]), t
        assert torch.equal(s["action_is_pad"][k], want[t][1]), t
    from_10 = s["vla_action", "chunk"][idx == 4]
    assert from_10.numel() and from_10[0].flatten().tolist() == [10.0, 11.0, 12.0]  # across the wrap point


def test_metrics_against_references():
    g = torch.Generator().manual_seed(0)
    label = torch.rand(300, generator=g) < 0.3
    score = torch.randn(300, generator=g) + label.float()
    score[::7] = score[3]  # ties
    u = mannwhitneyu(score[label].numpy(), score[~label].numpy()).statistic
    assert auroc(score, label) == pytest.approx(u / (label.sum().item() * (~label).sum().item()))
    assert auroc(label.float(), label) == 1.0 and auroc(-label.float(), label) == 0.0
    assert auroc(score, torch.zeros(300, dtype=torch.bool)) != auroc(score, torch.zeros(300, dtype=torch.bool))  # nan
    pred = score > 0.5
    tp = (pred & label).sum().item()
    m = binary_metrics(pred, label)
    assert m["precision"] == pytest.approx(tp / pred.sum().item())
    assert m["recall"] == pytest.approx(tp / label.sum().item())
    assert m["f1"] == pytest.approx(2 * m["precision"] * m["recall"] / (m["precision"] + m["recall"]))
    ep = torch.tensor([0, 0, 0, 0, 1, 1])
    lab = torch.tensor([0, 0, 1, 0, 0, 1]).bool()
    assert dilate_labels(lab, ep, 2).tolist() == [False, True, True, False, True, True]


def test_filter_report_and_plot(tmp_path):
    trajs, meta = waypoint_demonstrations(6, seed=2)
    ds = TrajectoryDataset.create(tmp_path / "d", trajs, meta)
    label = ds.data["suboptimal_label"].clone()
    ds.write_annotation("progress_drop", label.float())  # an oracle score
    ds.write_annotation("suboptimal", label)
    r = filter_report(ds)
    assert (r["precision"], r["recall"], r["f1"], r["auroc"]) == (1.0, 1.0, 1.0, 1.0)
    assert r["steps"] == len(ds) and r["positives"] == int(label.sum())
    path = plot_progress(tmp_path / "p.png", torch.rand(ds.trajectory(0).shape[0]), retry_keyframes=meta[0].retry_keyframes,
                         labels=ds.trajectory(0)["suboptimal_label"], flagged=ds.trajectory(0)["suboptimal"],
                         others={"other": torch.rand(ds.trajectory(0).shape[0])})
    assert open(path, "rb").read(8) == b"\x89PNG\r\n\x1a\n"


def test_chunk_transitions_reference(tmp_path):
    ds = make_dataset(tmp_path / "d", lengths=(6, 3))
    rows = ds.data.clone()
    gamma = 0.5
    tr = chunk_transitions(rows, chunk_size=H, gamma=gamma, obs_keys=[STATE])
    # trajectory 0 (success, T=6): R_t = gamma^(5-t) if the chunk reaches step 5
    R = tr["next", "reward"].flatten()
    assert R[:6].tolist() == pytest.approx([0, 0, gamma ** 3, gamma ** 2, gamma, 1.0])
    assert tr["next", "terminated"].flatten()[:6].tolist() == [False, False, True, True, True, True]
    torch.testing.assert_close(tr["next", STATE][0], rows["next", STATE][3])  # s_{t+H} = next of t+H-1
    torch.testing.assert_close(tr["next", STATE][4], rows["next", STATE][5])  # cut at the episode end
    assert R[6:].tolist() == [0, 0, 0]  # trajectory 1 failed
    torch.testing.assert_close(tr["next", STATE][6], rows["next", STATE][8])


def test_scalar_td3bc_and_regression_baselines_learn(tmp_path):
    torch.manual_seed(0)
    trajs, meta = waypoint_demonstrations(12, seed=0)
    ds = TrajectoryDataset.create(tmp_path / "d", trajs, meta)
    # regression: fits (t+1)/T on successful trajectories
    reg = TensorDictModule(RegressionProgressModel(5, hidden=(64, 64)), in_keys=[STATE], out_keys=["p"])
    losses = fit_regression_progress(reg, ds, steps=300, batch_size=128, lr=3e-3)
    assert sum(losses[-20:]) / 20 < 0.5 * sum(losses[:20]) / 20
    # scalar TD3+BC: TorchRL's loss on chunk transitions, gradients reach the critic
    from torchrl_grrl.modules.mlp_chunk import MLPChunkActor
    actor = TensorDictModule(MLPChunkActor(5, 2, H, hidden=(32,)), in_keys=[STATE], out_keys=[("vla_action", "chunk")])
    critic = TensorDictModule(ScalarChunkCritic(5, 2, H, hidden=(32,)), in_keys=[STATE, ("vla_action", "chunk")],
                              out_keys=["state_action_value"])
    loss = make_scalar_td3bc_loss(actor, critic, chunk_size=H, gamma=0.9)
    assert loss.value_estimator.gamma == pytest.approx(0.9 ** H)
    tr = chunk_transitions(ds.data.clone(), chunk_size=H, gamma=0.9, obs_keys=[STATE])
    out = loss(tr[:64])
    out["loss_qvalue"].backward()
    assert all(p.grad is not None for p in loss.qvalue_network_params.values(True, True))
    # the trained (functional, stacked) parameters are what the scorer must use
    with torch.no_grad():
        for p in loss.qvalue_network_params.values(True, True):
            p.add_(0.1)
    batch = tr[:8].clone()
    with loss.qvalue_network_params[1].to_module(critic):
        expected = critic(batch.clone())["state_action_value"]
    load_trained_qvalue(loss, critic, member=1)
    torch.testing.assert_close(critic(batch)["state_action_value"], expected)
    with pytest.raises(IndexError, match="member 2"):
        load_trained_qvalue(loss, critic, member=2)
