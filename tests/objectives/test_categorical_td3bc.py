import copy

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs.transforms import ActionChunkTransform
from torchrl.objectives import SoftUpdate

from loss_fixtures import ACT, OBS, make_actor, make_critic, make_slices
from torchrl_grrl.modules.mlp_chunk import MLPChunkActor, MLPChunkCritic
from torchrl_grrl.objectives import CategoricalTD3BCLoss, load_loss_state, load_trained_qvalue
from torchrl_grrl.value import CategoricalSupport

H, ATOMS, GAMMA = 3, 11, 0.9


@pytest.fixture
def slices():
    return make_slices()


def make_loss(horizon=H, **kwargs):
    torch.manual_seed(0)
    kwargs.setdefault("num_atoms", ATOMS)
    kwargs.setdefault("gamma", GAMMA)
    return CategoricalTD3BCLoss(make_actor(horizon), make_critic(horizon, num_atoms=kwargs["num_atoms"]), **kwargs)


def reference_targets(loss, td):
    """A plain loop over (b, t, j) using the networks directly (policy_noise=0)."""
    support = loss.support
    B, T = td.batch_size
    chunk_key, pad = ("vla_action", "chunk"), td["action_is_pad"]
    reward = td["next", "reward"].squeeze(-1)
    term = td["next", "terminated"].squeeze(-1)
    actor, critic = loss.actor_network, loss.qvalue_network
    with torch.no_grad():
        next_obs = td["next", "observation"]
        with loss.target_actor_network_params.to_module(actor):
            next_chunk = actor.module(next_obs)
        members = []
        for e in range(loss.num_qvalue_nets):
            with loss.target_qvalue_network_params[e].to_module(critic):
                members.append(critic.module(next_obs, next_chunk)[..., -1, :].softmax(-1))
        members = torch.stack(members)
    out = torch.zeros(B, T, H, support.num_atoms)
    valid = torch.zeros(B, T, H, dtype=torch.bool)
    for b in range(B):
        for t in range(T):
            for j in range(H):
                if pad[b, t, j] or t + j >= T:
                    continue
                valid[b, t, j] = True
                ret = sum(GAMMA**i * reward[b, t + i].item() for i in range(j + 1))
                means = [support.probs_mean(members[e, b, t + j]).item() for e in range(members.shape[0])]
                z_next = members[min(range(len(means)), key=means.__getitem__), b, t + j]
                scale = GAMMA ** (j + 1) * (0.0 if term[b, t + j] else 1.0)
                # triangular-kernel projection, atom by atom
                for k in range(support.num_atoms):
                    z = min(max(ret + scale * support.atoms[k].item(), support.v_min), support.v_max)
                    for i in range(support.num_atoms):
                        out[b, t, j, i] += z_next[k] * max(0.0, 1 - abs(z - support.atoms[i].item()) / support.delta)
    return out, valid


def test_targets_match_hand_written_loop():
    loss = make_loss(policy_noise=0.0)
    td = make_slices(horizon=H)
    target, valid, _ = loss.target_distribution(td)
    ref, ref_valid = reference_targets(loss, td)
    assert torch.equal(valid, ref_valid)
    # padding is where the chunk passes the episode end or the slice end
    assert not valid[0, 3, 1] and not valid[0, 2, 2] and valid[0, 4, 2]
    assert not valid[1, 2, 1] and valid[1, 2, 0]
    torch.testing.assert_close(target[valid], ref[valid], atol=1e-5, rtol=1e-5)


def test_truncation_bootstraps_termination_does_not():
    loss = make_loss(policy_noise=0.0)
    td = make_slices(horizon=H)
    td["next", "reward"][1, 2] = 0.05  # r + gamma z stays inside [0, 1]: the projection keeps the mean
    target, valid, next_probs = loss.target_distribution(td)
    support = loss.support
    r = td["next", "reward"].squeeze(-1)
    # terminated at (0, 3): head 0 of t=3 is a projected point mass at r
    torch.testing.assert_close(support.probs_mean(target[0, 3, 0]), r[0, 3])
    # truncated at (1, 2): head 0 of t=2 bootstraps from the next state's value
    expected = r[1, 2] + GAMMA * support.probs_mean(next_probs[1, 2])
    torch.testing.assert_close(support.probs_mean(target[1, 2, 0]), expected, atol=1e-6, rtol=0)


@pytest.mark.parametrize("success", [True, False])
def test_sparse_reward_reproduces_paper_chunk_reward(success):
    # one episode of T steps, r[T] = 1 on success: for every chunk start t > T - H the
    # target of the chunk's last valid head is gamma^(T - t) I(tau) (steps numbered 1..T)
    T, horizon = 9, 4
    td = TensorDict(
        {
            "observation": torch.randn(1, T, OBS),
            "action": torch.rand(1, T, ACT) * 2 - 1,
            "next": {
                "observation": torch.randn(1, T, OBS),
                "reward": torch.zeros(1, T, 1),
                "done": torch.zeros(1, T, 1, dtype=torch.bool),
                "terminated": torch.zeros(1, T, 1, dtype=torch.bool),
            },
        },
        batch_size=[1, T],
    )
    td["next", "done"][0, -1] = td["next", "terminated"][0, -1] = True
    td["next", "reward"][0, -1] = float(success)
    td = ActionChunkTransform(horizon)(td)
    loss = make_loss(horizon, num_atoms=51)
    target, valid, _ = loss.target_distribution(td)
    for t in range(T - horizon + 1, T + 1):  # 1-based chunk starts t > T - H
        last = int(valid[0, t - 1].sum()) - 1
        assert last == T - t
        value = loss.support.probs_mean(target[0, t - 1, last])
        torch.testing.assert_close(value, torch.tensor(GAMMA ** (T - t) * float(success)), atol=1e-6, rtol=0)


def test_outputs_and_reduction_none_shapes(slices):
    loss = make_loss(reduction="none")
    out = loss(slices)
    B, T = slices.batch_size
    assert out["loss_qvalue"].shape == (B, T, H)
    assert out["loss_actor"].shape == (B, T)
    assert out["td_error"].shape == (B, T)
    assert out["pred_value"].shape == (2, B, T, H)
    valid = ~slices["action_is_pad"]
    assert (out["loss_qvalue"][~valid] == 0).all() and (out["loss_qvalue"][valid] > 0).all()
    for key in ("lmbd", "bc_loss", "value_mean", "target_mean"):
        assert out[key].shape == () and not out[key].requires_grad
    mean = make_loss()(slices)
    torch.testing.assert_close(mean["loss_qvalue"], out["loss_qvalue"].sum() / valid.sum())
    summed = make_loss(reduction="sum")(slices)
    torch.testing.assert_close(summed["loss_qvalue"], out["loss_qvalue"].sum())


def test_values_stay_in_support(slices):
    out = make_loss()(slices)
    for key in ("pred_value", "target_value", "next_state_value", "state_action_value_actor"):
        assert (out[key] >= -1e-6).all() and (out[key] <= 1 + 1e-6).all()


def test_gradients_reach_exactly_the_intended_parameters(slices):
    loss = make_loss()
    out = loss(slices)
    out["loss_qvalue"].backward(retain_graph=True)
    actor_grads = [p.grad for p in loss.actor_network_params.values(True, True) if p.requires_grad]
    critic_grads = [p.grad for p in loss.qvalue_network_params.values(True, True) if p.requires_grad]
    assert all(g is None for g in actor_grads)
    assert all(g is not None and g.abs().sum() > 0 for g in critic_grads)
    loss.zero_grad()
    for p in loss.parameters():
        p.grad = None
    out = loss(slices)
    out["loss_actor"].backward()
    actor_grads = [p.grad for p in loss.actor_network_params.values(True, True) if p.requires_grad]
    critic_grads = [p.grad for p in loss.qvalue_network_params.values(True, True) if p.requires_grad]
    assert all(g is not None and g.abs().sum() > 0 for g in actor_grads)
    assert all(g is None for g in critic_grads)
    targets = [p.grad for p in loss.target_actor_network_params.values(True, True)]
    targets += [p.grad for p in loss.target_qvalue_network_params.values(True, True)]
    assert all(g is None for g in targets)


def test_target_params_untouched_by_backward_and_moved_by_softupdate(slices):
    loss = make_loss()
    updater = SoftUpdate(loss, tau=0.5)
    before = loss.target_qvalue_network_params.clone()
    optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
    out = loss(slices)
    (out["loss_qvalue"] + out["loss_actor"]).backward()
    optim.step()
    after_step = loss.target_qvalue_network_params
    assert (before == after_step).all()
    updater.step()
    moved = loss.target_qvalue_network_params
    expected = before.apply(lambda b, p: 0.5 * b + 0.5 * p, loss.qvalue_network_params.data)
    torch.testing.assert_close(moved.data, expected)
    assert not (moved == before).all()


def test_key_remapping_gives_the_same_loss(slices):
    loss = make_loss()
    torch.manual_seed(0)
    remapped = CategoricalTD3BCLoss(
        make_actor(H, obs_key="obs", chunk_key="my_chunk"),
        make_critic(H, num_atoms=ATOMS, obs_key="obs", chunk_key="my_chunk", out_key="logits"),
        num_atoms=ATOMS,
        gamma=GAMMA,
    )
    remapped.set_keys(action="my_chunk", value_logits="logits", action_is_pad="pad", reward="rew",
                      terminated="term", done="dn", priority="prio")
    remapped.load_state_dict(loss.state_dict())
    data = TensorDict(
        {
            "obs": slices["observation"],
            "my_chunk": slices["vla_action", "chunk"],
            "pad": slices["action_is_pad"],
            "next": {
                "obs": slices["next", "observation"],
                "rew": slices["next", "reward"],
                "term": slices["next", "terminated"],
                "dn": slices["next", "done"],
            },
        },
        batch_size=slices.batch_size,
    )
    torch.manual_seed(1)
    a = loss(slices)
    torch.manual_seed(1)
    b = remapped(data)
    torch.testing.assert_close(a["loss_qvalue"], b["loss_qvalue"])
    torch.testing.assert_close(a["loss_actor"], b["loss_actor"])
    assert "prio" in b.keys() and "td_error" not in b.keys()
    assert ("next", "rew") in remapped.in_keys and "pad" in remapped.in_keys


@pytest.mark.parametrize("dtype", [torch.int64, torch.bool, torch.bfloat16])
def test_integer_bool_and_half_rewards_give_the_float_target(slices, dtype):
    # a 0/1 success reward stored as int or bool (or bf16, exact for 0/1): the discounts must
    # not be built in the reward's dtype (int64 rounds gamma to 0, bf16 to 0.898)
    loss = make_loss(policy_noise=0.0)
    binary = slices.clone()
    binary["next", "reward"] = (slices["next", "reward"] > 0.5).float()
    expected, valid, _ = loss.target_distribution(binary)
    binary["next", "reward"] = binary["next", "reward"].to(dtype)
    target, cast_valid, _ = loss.target_distribution(binary)
    assert target.dtype == expected.dtype and torch.equal(cast_valid, valid)
    torch.testing.assert_close(target[valid], expected[valid])


def test_state_dict_round_trip(slices):
    loss = make_loss()
    optim = torch.optim.SGD(loss.parameters(), lr=0.1)
    out = loss(slices)
    (out["loss_qvalue"] + out["loss_actor"]).backward()
    optim.step()
    clone = make_loss()
    clone.load_state_dict(copy.deepcopy(loss.state_dict()))
    torch.manual_seed(3)
    a = loss(slices)
    torch.manual_seed(3)
    b = clone(slices)
    for key in ("loss_qvalue", "loss_actor", "pred_value"):
        torch.testing.assert_close(a[key], b[key])


def test_load_loss_state_rejects_entries_of_another_shape():
    # a 1-member ensemble's checkpoint must not be broadcast into both members of a 2-member loss
    one, two = make_loss(num_qvalue_nets=1), make_loss(num_qvalue_nets=2)
    before = copy.deepcopy(two.state_dict())
    with pytest.raises(ValueError, match=r"qvalue_network_params.*\[1, .*\[2, "):
        load_loss_state(two, one.state_dict())
    assert all(torch.equal(v, before[k]) for k, v in two.state_dict().items())  # nothing was copied
    load_loss_state(two, before)


def test_load_loss_state_restores_a_buffer_the_ensemble_members_share():
    """Critics that share one buffer (a fitted observation shift) are kept by the loss as an expanded
    (stride-0) view of it, its only entry: loading the loss's state must restore it (it was skipped,
    leaving a fresh critic's buffer unfitted); members that disagree on it cannot load into one buffer."""

    class Shift(nn.Module):
        def __init__(self):
            super().__init__()
            self.register_buffer("mean", torch.zeros(OBS))

    class ShiftedCritic(nn.Module):
        def __init__(self, shift):
            super().__init__()
            self.shift, self.inner = shift, MLPChunkCritic(OBS, ACT, H, num_atoms=11, hidden=(8,))

        def forward(self, observation, chunk):
            return self.inner(observation - self.shift.mean, chunk)

    def make():
        shift = Shift()
        critics = [TensorDictModule(ShiftedCritic(shift), ["observation", ("vla_action", "chunk")],
                                    ["state_action_value_logits"]) for _ in range(2)]
        actor = TensorDictModule(MLPChunkActor(OBS, ACT, H, hidden=(8,)), ["observation"], [("vla_action", "chunk")])
        return shift, CategoricalTD3BCLoss(actor, critics, num_atoms=11)

    key = "qvalue_network_params.module.shift.mean"
    shift, trained = make()
    assert trained.state_dict(keep_vars=True)[key].stride()[0] == 0
    shift.mean.copy_(torch.linspace(-1.0, 1.0, OBS))  # fitted after the loss was built
    saved = copy.deepcopy(trained.state_dict())
    fresh_shift, fresh = make()
    load_loss_state(fresh, saved)
    assert torch.equal(fresh_shift.mean, torch.linspace(-1.0, 1.0, OBS))
    for k, v in saved.items():
        assert torch.equal(fresh.state_dict()[k], v), k
    disagree = copy.deepcopy(saved)
    disagree[key] = disagree[key].clone()
    disagree[key][1] += 1.0
    before = copy.deepcopy(fresh.state_dict())
    with pytest.raises(ValueError, match=r"shift\.mean.*differs along dimension\(s\) \[0\]"):
        load_loss_state(fresh, disagree)
    assert all(torch.equal(v, before[k]) for k, v in fresh.state_dict().items())


def test_load_trained_qvalue_target_needs_target_params():
    # without a target critic, TorchRL's getattr returns the online params: target=True must refuse
    loss = make_loss(delay_qvalue=False)
    with pytest.raises(ValueError, match="no target critic parameters"):
        load_trained_qvalue(loss, target=True)
    load_trained_qvalue(loss)
    delayed = make_loss()
    with torch.no_grad():
        delayed.target_qvalue_network_params.apply_(lambda p: p.add_(1.0))
    trained = load_trained_qvalue(delayed, target=True, member=1)
    assert (TensorDict.from_module(trained) == delayed.target_qvalue_network_params[1]).all()
    # one module per member, also as an nn.ModuleList
    members = torch.nn.ModuleList(copy.deepcopy(delayed.qvalue_network) for _ in range(2))
    assert load_trained_qvalue(delayed, members, target=True) is members
    for i in range(2):
        assert (TensorDict.from_module(members[i]) == delayed.target_qvalue_network_params[i]).all()


def test_vmap_equals_loop(slices):
    a_loss = make_loss()
    b_loss = make_loss(deactivate_vmap=True)
    torch.manual_seed(4)
    a = a_loss(slices)
    torch.manual_seed(4)
    b = b_loss(slices)
    for key in ("loss_qvalue", "loss_actor", "pred_value", "target_value"):
        torch.testing.assert_close(a[key], b[key])


def test_input_is_not_modified(slices):
    before = slices.clone()
    make_loss()(slices)
    assert set(slices.keys(True, True)) == set(before.keys(True, True))
    assert (slices == before).all()


def test_flat_batch_with_horizon_one():
    td = make_slices(batch=1, steps=8, horizon=1, episode_ends=False)[0]
    loss = make_loss(horizon=1)
    out = loss(td)
    assert out["loss_qvalue"].shape == () and torch.isfinite(out["loss_qvalue"])


def test_td3_mode_without_bc(slices):
    loss = make_loss(alpha=None)
    out = loss(slices)
    torch.testing.assert_close(out["loss_actor"], -out["state_action_value_actor"].mean())
    assert out["lmbd"] == 1


def test_bc_term_is_measured_in_action_scale_units(slices):
    base = make_loss()(slices)["bc_loss"]
    # one scale for all dims divides the squared error by scale², a per-dim scale weighs each dim
    torch.testing.assert_close(make_loss(action_scale=0.5)(slices)["bc_loss"], base / 0.25)
    loss = make_loss(action_scale=torch.tensor([1.0, 2.0]))
    with torch.no_grad():
        pi = loss.actor_network(slices.select(*loss.actor_network.in_keys).clone())["vla_action", "chunk"]
    diff = (pi - slices["vla_action", "chunk"]) / torch.tensor([1.0, 2.0])
    valid = ~slices["action_is_pad"]
    expected = ((diff.pow(2).mean(-1) * valid).sum(-1) / valid.sum(-1))[valid[..., 0]].mean()
    torch.testing.assert_close(loss(slices)["bc_loss"], expected)
    with pytest.raises(ValueError, match="action_scale"):
        make_loss(action_scale=0.0)
    with pytest.raises(ValueError, match="action_scale has 3 entries"):
        make_loss(action_scale=torch.ones(3))(slices)


def test_lambda_is_clamped(slices):
    assert make_loss(alpha=1e6, max_lmbd=7.0)(slices)["lmbd"] == 7.0


def test_td3_update_step_matches_separate_terms(slices):
    from torchrl_grrl.objectives import td3_update_step

    loss = make_loss()
    q_opt = torch.optim.SGD(loss.qvalue_network_params.values(True, True), lr=0.1)
    a_opt = torch.optim.SGD(loss.actor_network_params.values(True, True), lr=0.1)
    critic_before = loss.qvalue_network_params.clone()
    actor_before = loss.actor_network_params.clone()
    torch.manual_seed(0)
    metrics = td3_update_step(loss, slices, q_opt, None)  # a delayed step: critic only
    assert set(metrics) == {"loss_qvalue"}
    assert not (loss.qvalue_network_params == critic_before).all()
    assert (loss.actor_network_params == actor_before).all()
    metrics = td3_update_step(loss, slices, q_opt, a_opt)
    assert set(metrics) == {"loss_qvalue", "loss_actor"}
    assert not (loss.actor_network_params == actor_before).all()


def test_keyword_call(slices):
    loss = make_loss()
    loss.select_out_keys("loss_qvalue", "loss_actor")
    present = [k for k in loss.in_keys if k in slices.keys(True)]  # the mask is optional
    kwargs = {"_".join(k) if isinstance(k, tuple) else k: slices.get(k) for k in present}
    lq, la = loss(**kwargs)
    assert lq.shape == () and la.shape == ()
    # the optional entries are in_keys too: a selection of them keeps the mask's effect
    masked = slices.clone()
    mask = torch.ones(*slices.batch_size, dtype=torch.bool)
    mask[:, -2:] = False
    masked["collector", "mask"] = mask
    assert ("collector", "mask") in loss.in_keys and ("next", "done") in loss.in_keys
    torch.manual_seed(0)
    full = loss(masked)
    torch.manual_seed(0)
    selected = loss(masked.select(*loss.in_keys))
    torch.testing.assert_close(full["loss_qvalue"], selected["loss_qvalue"])
    torch.manual_seed(0)
    assert not torch.allclose(loss(slices)["loss_qvalue"], full["loss_qvalue"])


def test_collector_mask_drops_padding_steps(slices):
    loss = make_loss(reduction="none")
    masked = slices.clone()
    masked["collector", "mask"] = torch.ones(*slices.batch_size, dtype=torch.bool)
    masked["collector", "mask"][2, -2:] = False
    out = loss(masked)
    assert (out["loss_qvalue"][2, -2:] == 0).all()
    assert (out["loss_qvalue"][2, -4, 2] == 0)  # head reading a masked step


def test_bad_inputs(slices):
    loss = make_loss()
    with pytest.raises(KeyError, match="action_is_pad"):
        loss(slices.exclude("action_is_pad"))
    with pytest.raises(KeyError, match="next"):
        loss.qvalue_loss(slices.exclude("next"))
    bad = slices.clone()
    bad["action_is_pad"] = bad["action_is_pad"][..., :2].clone().expand(3, 7, 2)
    with pytest.raises(ValueError, match="action_is_pad"):
        loss(bad.exclude("vla_action").set(("vla_action", "chunk"), slices["vla_action", "chunk"]))
    nan = slices.clone()
    nan["next", "reward"][0, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        loss(nan)
    crossing = slices.clone()
    crossing["action_is_pad"] = torch.zeros_like(crossing["action_is_pad"])
    with pytest.raises(ValueError, match="episode end"):
        loss(crossing)
    wrong = make_loss(num_atoms=11)
    wrong.support = CategoricalSupport(num_atoms=21)
    with pytest.raises(ValueError, match="critic logits"):
        wrong(slices)
    with pytest.raises(ValueError, match="gamma"):
        make_loss(gamma=1.5)
    with pytest.raises(ValueError, match="v_min"):
        make_loss(v_min=1.0, v_max=0.0)
    with pytest.raises(ValueError, match="reduction"):
        make_loss(reduction="avg")
