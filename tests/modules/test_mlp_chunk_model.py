"""MLPChunkModel (the quick preset's model family): relative pose targets, chunk statistics, raw chunks
in and out, the tagged checkpoint."""
import pytest
import torch
from tensordict import TensorDict

from torchrl_grrl.data.actions import episode_chunks
from torchrl_grrl.modules import ChunkModelFamily, CheckpointError, GRRLModel, load_checkpoint, MLPChunkModel
from torchrl_grrl.modules.mlp_model import CHUNK, NORM_CHUNK

LAST = ("observation", "last_action")


def add_last_action(td):
    """The previous action as an observation (NaN at t=0), as the recipes' env transform writes it."""
    action = td.get("action")
    prev = torch.cat([torch.full_like(action[:1], float("nan")), action[:-1]])
    return td.set(LAST, prev).set(("next", *LAST), action.clone())


def _model(pairs, relative_to="command"):
    torch.manual_seed(0)
    return MLPChunkModel(state_dim=5, privileged_dim=2, action_dim=3, chunk_len=4, hidden=(16,), relative_pairs=pairs,
                         relative_to=relative_to)


def _data(n=40, privileged_dim=2):
    """Episodes of 10 steps where action entry 0 commands the pose that state entry 2 measures, with a
    tracking error of 0.3 (the measured pose lags the command)."""
    g = torch.Generator().manual_seed(1)
    state = torch.randn(n, 5, generator=g) * 3 + 10
    command = 0.05 * torch.randn(n, generator=g).cumsum(0) + 3.0 * (torch.arange(n) // 10)
    action = torch.randn(n, 3, generator=g)
    action[:, 0] = command
    state[:, 2] = command - 0.3
    episode = torch.arange(n) // 10
    parts = []
    for e in range(n // 10):
        sl = slice(10 * e, 10 * e + 10)
        td = TensorDict({"observation": {"state": state[sl], "privileged": torch.randn(10, privileged_dim, generator=g)},
                         "action": action[sl], "episode": episode[sl]}, [10])
        parts.append(add_last_action(td))
    return torch.cat(parts)


def test_episode_chunks_cut_at_episode_ends_and_repeat_the_last_action():
    a = torch.arange(7.0).unsqueeze(-1)
    chunks, pad = episode_chunks(a, torch.tensor([0, 0, 0, 1, 1, 1, 1]), 3)
    assert chunks[1].flatten().tolist() == [1, 2, 2] and pad[1].tolist() == [False, False, True]
    assert chunks[3].flatten().tolist() == [3, 4, 5] and not pad[3].any()
    assert chunks[6].flatten().tolist() == [6, 6, 6] and pad[6].tolist() == [False, True, True]


@pytest.mark.parametrize("relative_to", ["command", "measured", "none"])
def test_relative_entries_are_normalised_around_their_reference(relative_to):
    data = _data()
    model = _model([(0, 2)], relative_to)
    model.fit_normalizers_to_rows(data)
    chunks, pad = episode_chunks(data["action"], data["episode"], 4)
    measured = data["observation", "state"][:, 2:3]
    last = data[LAST][:, 0:1]
    ref = {"command": torch.where(torch.isnan(last), measured, last), "measured": measured,
           "none": torch.zeros_like(measured)}[relative_to]
    rel = chunks[..., 0] - ref
    torch.testing.assert_close(model.action_normalizer.mean[0], rel[~pad].mean())
    # the absolute entries keep their own statistics
    torch.testing.assert_close(model.action_normalizer.mean[1], chunks[..., 1][~pad].mean())
    # the pose lags its command by 0.3: relative to the command the targets centre on ~0, relative to
    # the measured pose on the tracking error
    if relative_to == "command":
        assert abs(float(model.action_normalizer.mean[0])) < 0.1
    elif relative_to == "measured":
        assert abs(float(model.action_normalizer.mean[0]) - 0.3) < 0.1


def test_policy_writes_raw_chunks_that_the_chunk_normaliser_inverts():
    data = _data(10)
    model = _model([(0, 2), (1, 4)])
    model.fit_normalizers_to_rows(_data())
    td = data.select("observation").set("noise", torch.randn(10, 4, 3))
    out = model.policy()(td.clone())
    obs = (td["observation", "state"], td["observation", "privileged"], td[LAST])
    flat = model.flow.flow(model.flow.obs(*obs), td["noise"])
    back = model.chunk_normalizer_module()(out)[NORM_CHUNK]
    torch.testing.assert_close(back, flat, atol=1e-4, rtol=1e-4)
    # the pose entries are offset by the last command (the measured pose after the reset, where it is NaN)
    expected = model.action_normalizer.denormalize(flat)
    last, state = td[LAST], td["observation", "state"]
    expected[..., 0] += torch.where(torch.isnan(last[:, 0]), state[:, 2], last[:, 0]).unsqueeze(-1)
    expected[..., 1] += torch.where(torch.isnan(last[:, 1]), state[:, 4], last[:, 1]).unsqueeze(-1)
    torch.testing.assert_close(out[CHUNK], expected)
    assert torch.isfinite(out[CHUNK]).all()


def test_critics_see_the_same_relative_chunk_under_vmap():
    from tensordict import TensorDict as TD

    data = _data(10)
    model = _model([(0, 2)])
    model.fit_normalizers_to_rows(_data())
    nets = model.qvalue_networks()
    td = data.select("observation").set(CHUNK, torch.randn(10, 4, 3))
    direct = torch.stack([net(td.clone())["state_action_value_logits"] for net in nets])
    params = TD.from_modules(*nets, as_module=True)

    def call(p, x):
        with p.to_module(nets[0]):
            return nets[0](x)["state_action_value_logits"]

    vmapped = torch.vmap(call, (0, None))(params, td.clone())
    torch.testing.assert_close(vmapped, direct)


@pytest.mark.parametrize("command_features", [True, False])
def test_command_features_decide_whether_the_last_command_reaches_the_networks(command_features):
    torch.manual_seed(0)
    model = MLPChunkModel(state_dim=5, privileged_dim=2, action_dim=3, chunk_len=4, hidden=(16,),
                          relative_pairs=[(0, 2)], relative_to="measured", command_features=command_features)
    model.fit_normalizers_to_rows(_data())
    assert model.obs_normalizer.size == 5 + 2 + (3 if command_features else 0)
    td = _data(10).select("observation").set("noise", torch.randn(10, 4, 3))
    other = td.clone()
    other[LAST] = td[LAST] + 1.0
    out, out_other = model.policy()(td.clone())[CHUNK], model.policy()(other)[CHUNK]
    chunk = torch.randn(10, 4, 3)
    q = model.qvalue_network()(td.clone().set(CHUNK, chunk))["state_action_value_logits"]
    q_other = model.qvalue_network()(other.clone().set(CHUNK, chunk))["state_action_value_logits"]
    if command_features:
        assert not torch.allclose(out, out_other) and not torch.allclose(q, q_other)
    else:
        torch.testing.assert_close(out, out_other)
        torch.testing.assert_close(q, q_other)
    # a reloaded model keeps the choice
    blob = MLPChunkModel(**model.kwargs)
    blob.load_state_dict(model.state_dict())
    torch.testing.assert_close(blob.policy()(td.clone())[CHUNK], out)


def test_egocentric_features_are_points_minus_anchors_and_survive_vmap_and_reload():
    torch.manual_seed(0)
    ego = ([(0, 1, 2), (2, 3, 4)], [(0, 0, 1), (1, 0, 0)])  # anchors in the state, points in the privileged
    model = MLPChunkModel(state_dim=5, privileged_dim=2, action_dim=3, chunk_len=4, hidden=(16,),
                          relative_pairs=[(0, 2)], relative_to="measured", command_features=False, egocentric=ego)
    model.fit_normalizers_to_rows(_data())
    assert model.obs_dim == model.obs_normalizer.size == 5 + 2 + 3 * 2 * 2
    td = _data(10).select("observation")
    st, pr = td["observation", "state"], td["observation", "privileged"]
    feats = model.flow.obs.features(st, pr, td["observation", "last_action"])
    expected = torch.stack([pr[:, list(p)] - st[:, list(a)] for a in ego[0] for p in ego[1]], 1).flatten(1)
    torch.testing.assert_close(feats[:, 7:], expected)
    # the networks read them: moving a point relative to the grippers changes the chunk
    td.set("noise", torch.randn(10, 4, 3))
    other = td.clone()
    other["observation", "privileged"] = pr + torch.tensor([0.0, 1.0])
    out = model.policy()(td.clone())[CHUNK]
    assert not torch.allclose(out, model.policy()(other)[CHUNK])
    # vmapped critic ensembles (the losses' functional calls) index the same entries
    nets = model.qvalue_networks()
    x = td.clone().set(CHUNK, torch.randn(10, 4, 3))
    direct = torch.stack([net(x.clone())["state_action_value_logits"] for net in nets])
    params = TensorDict.from_modules(*nets, as_module=True)

    def call(p, y):
        with p.to_module(nets[0]):
            return nets[0](y)["state_action_value_logits"]

    torch.testing.assert_close(torch.vmap(call, (0, None))(params, x.clone()), direct)
    # the progress baselines read the same observation vector
    reg, scalar, actor = model.progress_baselines()
    assert reg(td.clone())["progress_regression"].shape[0] == 10 and actor(td.clone())[CHUNK].shape == (10, 4, 3)
    # a model rebuilt from its kwargs (the checkpoint's init) reads the same features
    blob = MLPChunkModel(**model.kwargs)
    blob.load_state_dict(model.state_dict())
    torch.testing.assert_close(blob.policy()(td.clone())[CHUNK], out)


def test_goal_points_are_the_one_hot_chosen_points_minus_the_anchors_and_each_other(tmp_path):
    torch.manual_seed(0)
    # privileged: 2 candidate points (0-5), a one-hot over them (6, 7), 2 more points (8-13), a one-hot (14, 15)
    # whose third entry (16) weighs a third candidate (17-19) that the data never chooses: selections may differ
    # in size
    anchors, points = [(0, 1, 2), (2, 3, 4)], [(0, 1, 2)]
    goals = [((6, 7), ((0, 1, 2), (3, 4, 5))), ((14, 15, 16), ((8, 9, 10), (11, 12, 13), (17, 18, 19)))]
    kw = dict(state_dim=5, privileged_dim=20, action_dim=3, chunk_len=4, hidden=(16,), relative_pairs=[(0, 2)],
              relative_to="measured", command_features=False, egocentric=(anchors, points))
    model = MLPChunkModel(**kw, goal_points=goals, egocentric_readers="policy")
    data = _data(60, privileged_dim=20)
    data["observation", "privileged"][:, 16] = 0.0
    pick = torch.randint(0, 2, (60, 2))
    data["observation", "privileged"][:, 6:8] = torch.nn.functional.one_hot(pick[:, 0], 2).float()
    data["observation", "privileged"][:, 14:16] = torch.nn.functional.one_hot(pick[:, 1], 2).float()
    model.fit_normalizers_to_rows(data)
    assert model.obs_dim == model.obs_normalizer.size == 5 + 20 + 3 * (2 * 1 + 2 * 2 + 1)
    st, pr, la = (data["observation", k] for k in ("state", "privileged", "last_action"))
    feats = model.flow.obs.features(st, pr, la)
    rows = torch.arange(60)
    tip = pr[:, 0:6].reshape(60, 2, 3)[rows, pick[:, 0]]  # the chosen point of each selection
    ring = pr[:, 8:14].reshape(60, 2, 3)[rows, pick[:, 1]]
    expected = torch.cat([tip - st[:, 0:3], tip - st[:, 2:5], ring - st[:, 0:3], ring - st[:, 2:5], tip - ring], 1)
    torch.testing.assert_close(feats[:, 5 + 20 + 6:], expected)
    # the policy reads them (move the unchosen candidate: nothing; the chosen one: the chunk changes)
    td = data[:8].select("observation").set("noise", torch.randn(8, 4, 3))
    out = model.policy()(td.clone())[CHUNK]
    moved = td.clone()
    moved["observation", "privileged"][:, 8:14] += 0.5
    assert not torch.allclose(model.policy()(moved)[CHUNK], out)
    # the value side leaves the whole egocentric block out, goals included
    assert model.value_obs.size == 5 + 20
    # a checkpoint rebuilds the same features
    again = load_checkpoint(model.save(tmp_path / "m.pt"))
    torch.testing.assert_close(again.policy()(td.clone())[CHUNK], out)
    with pytest.raises(ValueError, match="as many weight indices as candidate points"):
        MLPChunkModel(**kw, goal_points=[((6, 7), ((0, 1, 2),))])


def test_policy_only_egocentric_features_leave_the_value_networks_the_rest_of_the_vector(tmp_path):
    torch.manual_seed(0)
    ego = ([(0, 1, 2), (2, 3, 4)], [(0, 0, 1), (1, 0, 0)])
    kw = dict(state_dim=5, privileged_dim=2, action_dim=3, chunk_len=4, hidden=(16,), relative_pairs=[(0, 2)],
              relative_to="measured", command_features=True, egocentric=ego)
    model = MLPChunkModel(**kw, egocentric_readers="policy")
    model.fit_normalizers_to_rows(_data())
    td = _data(10).select("observation")
    st, pr, la = (td["observation", k] for k in ("state", "privileged", "last_action"))
    full = model.obs_normalizer(model.flow.obs.features(st, pr, la))  # [state 5, privileged 2, ego 12, command 3]
    assert full.shape[-1] == model.obs_dim == 5 + 2 + 12 + 3
    keep = [*range(7), *range(19, 22)]
    torch.testing.assert_close(model.value_obs(st, pr, la), full[:, keep])
    assert model.value_obs.size == 10 and model.critics[0].critic.obs_dim == 10 and model.actor.actor.net[0].in_features == 10
    # the policy and the noise predictor read the whole vector; the value side never the egocentric block
    td.set("noise", torch.randn(10, 4, 3)).set(CHUNK, torch.randn(10, 4, 3))
    nets = [model.qvalue_network(0), model.qvalue_network(1), model.actor_network(), model.noise_critic_network(),
            *model.progress_baselines()]
    outs = [net(td.clone()) for net in nets]
    assert outs[0]["state_action_value_logits"].shape == (10, 4, 51)  # one head per chunk step
    assert model.policy()(td.clone())[CHUNK].shape == (10, 4, 3)
    assert model.noise_predictor.net[0].in_features == 22 and model.critics[0].obs is model.noise_critic.obs
    # a checkpoint keeps the choice, and the state dict has the same keys as the all-readers model's
    again = load_checkpoint(model.save(tmp_path / "m.pt"))
    assert again.kwargs["egocentric_readers"] == "policy"
    torch.testing.assert_close(again.qvalue_network(0)(td.clone())["state_action_value_logits"],
                               outs[0]["state_action_value_logits"])
    assert set(MLPChunkModel(**kw).state_dict()) == set(model.state_dict())
    with pytest.raises(ValueError, match="egocentric_readers must be one of"):
        MLPChunkModel(**kw, egocentric_readers="critic")


def test_both_families_implement_the_interface():
    from torchrl_grrl.modules import GRRLConfig, WordTokenizer

    grrl = GRRLModel(GRRLConfig(state_dim=4, action_dim=2, chunk_len=3, d_model=32, max_instruction_len=0,
                                num_atoms=11), WordTokenizer([], max_len=0))
    for model in (_model([(0, 2)]), grrl):
        assert isinstance(model, ChunkModelFamily)
    assert grrl.chunk_len == 3 and grrl.action_dim == 2 and grrl.progress_baselines() is None
    assert _model([]).critic_shared_parameters() == [] and grrl.critic_shared_parameters()


def test_the_tagged_checkpoint_round_trips_and_a_wrong_family_is_refused(tmp_path):
    model = _model([(0, 2)], "measured")
    model.fit_normalizers_to_rows(_data())
    path = model.save(tmp_path / "m.pt")
    again = load_checkpoint(path)
    assert type(again) is MLPChunkModel and again.kwargs == model.kwargs
    for k, v in model.state_dict().items():
        assert torch.equal(again.state_dict()[k], v), k
    assert isinstance(MLPChunkModel.load(path), MLPChunkModel)
    with pytest.raises(CheckpointError, match="is a torchrl_grrl.MLPChunkModel checkpoint, not a torchrl_grrl.GRRLModel"):
        GRRLModel.load(path)
    with pytest.raises(CheckpointError, match="chunk_len: expected 8, checkpoint has 4"):
        load_checkpoint(path, expected_config={"chunk_len": 8})


@pytest.mark.parametrize("bound", [0.0, -1.0, float("inf"), float("nan")])
def test_the_noise_bound_must_be_finite_and_positive_or_none(bound):
    # 0.0 used to mean unbounded (undocumented; None is the switch) and inf gave NaN noise
    kw = dict(state_dim=5, privileged_dim=2, action_dim=3, chunk_len=4, hidden=(16,))
    with pytest.raises(ValueError, match=rf"noise_bound must be finite and > 0, or None \(unbounded\), got {bound}"):
        MLPChunkModel(**kw, noise_bound=bound)
    assert MLPChunkModel(**kw, noise_bound=None).noise_predictor.bound is None
    assert MLPChunkModel(**kw, noise_bound=2.0).noise_predictor.bound == 2.0


def test_the_constructor_kwargs_match_their_checkpoint_when_given_as_tuples(tmp_path):
    # the checkpoint stores sequences as lists; the constructor's own tuple kwargs must still match
    kw = dict(state_dim=5, privileged_dim=2, action_dim=3, chunk_len=4, hidden=(16,), relative_pairs=((0, 2),),
              egocentric=(((0, 1, 2),), ((0, 0, 1),)), goal_points=(((0, 1), ((0, 0, 1), (1, 0, 0))),))
    torch.manual_seed(0)
    path = MLPChunkModel(**kw).save(tmp_path / "m.pt")
    assert isinstance(load_checkpoint(path, expected_config=kw), MLPChunkModel)
    saved = torch.load(path, weights_only=True)["init"]
    assert MLPChunkModel.checkpoint_diff(kw, saved) == {}
    # a real difference is still reported, nested ones included
    assert MLPChunkModel.checkpoint_diff({**kw, "hidden": (32,)}, saved) == {"hidden": ((32,), [16])}
    assert MLPChunkModel.checkpoint_diff({**kw, "relative_pairs": ((0, 1),)}, saved) == {
        "relative_pairs": (((0, 1),), [[0, 2]])}
    with pytest.raises(CheckpointError, match=r"hidden: expected \(16, 16\), checkpoint has \[16\]"):
        load_checkpoint(path, expected_config={**kw, "hidden": (16, 16)})


def test_a_float64_checkpoint_reloads_as_float64_with_the_same_outputs_and_ties(tmp_path):
    model = _model([(0, 2)], "measured")
    model.fit_normalizers_to_rows(_data())
    model = model.double()
    with torch.no_grad():
        model.critics[0].critic.net[0].weight.fill_(1 / 3)  # a value float32 cannot hold
    again = load_checkpoint(model.save(tmp_path / "m.pt"))
    # every floating tensor is float64 again, the non-persistent masks included (not only the saved ones)
    for name, t in [*again.named_parameters(), *again.named_buffers()]:
        if t.is_floating_point():
            assert t.dtype == torch.float64, name
    for k, v in model.state_dict().items():
        assert torch.equal(again.state_dict()[k], v), k
    assert all(isinstance(p, torch.nn.Parameter) for p in again.parameters())
    assert [p.requires_grad for p in again.parameters()] == [p.requires_grad for p in model.parameters()]

    def tied(m):  # names sharing one tensor (shared modules, the shared normaliser buffers)
        groups = {}
        for n, t in [*m.named_parameters(remove_duplicate=False), *m.named_buffers(remove_duplicate=False)]:
            groups.setdefault(id(t), []).append(n)
        return sorted(sorted(g) for g in groups.values() if len(g) > 1)

    assert tied(again) == tied(model) != []
    td = _data(10).double().select("observation").set("noise", torch.randn(10, 4, 3, dtype=torch.float64))
    td.set(CHUNK, torch.randn(10, 4, 3, dtype=torch.float64))
    assert torch.equal(again.policy()(td.clone())[CHUNK], model.policy()(td.clone())[CHUNK])
    q, q_again = model.qvalue_network(0)(td.clone()), again.qvalue_network(0)(td.clone())
    assert torch.equal(q_again["state_action_value_logits"], q["state_action_value_logits"])


def test_the_masked_critic_arch_builds_one_pass_critics_that_reload_and_old_checkpoints_still_match(tmp_path):
    from torchrl_grrl.modules import MaskedChunkCritic, MLPChunkCritic

    torch.manual_seed(0)
    kw = dict(state_dim=5, privileged_dim=2, action_dim=3, chunk_len=4, hidden=(16,), relative_pairs=[(0, 2)])
    model = MLPChunkModel(**kw, critic_arch="masked")
    assert all(isinstance(c.critic, MaskedChunkCritic) for c in model.critics)
    again = load_checkpoint(model.save(tmp_path / "masked.pt"))
    assert all(isinstance(c.critic, MaskedChunkCritic) for c in again.critics)
    with pytest.raises(CheckpointError, match="critic_arch: expected 'per_head', checkpoint has 'masked'"):
        load_checkpoint(tmp_path / "masked.pt", expected_config=MLPChunkModel(**kw).kwargs)
    # a checkpoint saved before the option existed was a per-head one: it matches the default
    default = MLPChunkModel(**kw)
    assert all(isinstance(c.critic, MLPChunkCritic) for c in default.critics)
    saved_before = {k: v for k, v in default.kwargs.items() if k != "critic_arch"}
    assert MLPChunkModel.checkpoint_diff(default.kwargs, saved_before) == {}
    assert MLPChunkModel.checkpoint_diff(model.kwargs, saved_before) == {"critic_arch": ("masked", "per_head")}
    with pytest.raises(ValueError, match="critic_arch must be one of"):
        MLPChunkModel(**kw, critic_arch="transformer")
