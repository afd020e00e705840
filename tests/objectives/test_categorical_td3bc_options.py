"""CategoricalTD3BCLoss's explicit choices: ensemble_init, bootstrap and target_ensemble."""
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs.transforms import ActionChunkTransform

from loss_fixtures import make_actor, make_critic, make_slices
from torchrl_grrl.objectives import CategoricalTD3BCLoss
from torchrl_grrl.value import CategoricalSupport

H, ATOMS, GAMMA = 3, 11, 0.9
CHUNK = ("vla_action", "chunk")


def weights(module):
    return TensorDict.from_module(module)


def params_of(loss, target=False):
    return loss.target_qvalue_network_params if target else loss.qvalue_network_params


# -- ensemble_init -------------------------------------------------------------------


def test_resample_is_the_default_and_re_draws_every_member():
    torch.manual_seed(0)
    actor, critic = make_actor(H), make_critic(H)
    trained = weights(critic).clone()
    torch.manual_seed(1)
    loss = CategoricalTD3BCLoss(actor, critic, num_atoms=ATOMS)
    torch.manual_seed(1)
    explicit = CategoricalTD3BCLoss(actor, critic, num_atoms=ATOMS, ensemble_init="resample")
    assert loss.ensemble_init == "resample"
    assert (loss.qvalue_network_params == explicit.qvalue_network_params).all()
    online = params_of(loss)
    for name, value in critic.named_parameters():
        key = tuple(name.split("."))
        stacked = online.get(key)
        # TorchRL's behaviour: every member re-drawn between the tensor's min and max
        assert all(not torch.equal(stacked[e], value) for e in range(2)), name
        assert not torch.equal(stacked[0], stacked[1]), name
        assert stacked.min() >= value.min() and stacked.max() <= value.max()
    assert (params_of(loss, target=True) == online.data).all()
    assert (weights(critic) == trained).all()  # the module itself is not touched


@pytest.mark.parametrize("members", [1, 3])
def test_copy_puts_the_modules_weights_in_every_member_and_target(members):
    torch.manual_seed(0)
    actor, critic = make_actor(H), make_critic(H)
    critic.module.net[0].weight.requires_grad_(False)  # e.g. a frozen backbone layer
    rng = torch.get_rng_state()
    loss = CategoricalTD3BCLoss(actor, critic, num_atoms=ATOMS, num_qvalue_nets=members, ensemble_init="copy")
    assert torch.equal(torch.get_rng_state(), rng)  # copying draws nothing
    expected = weights(critic).expand(members)
    assert (params_of(loss) == expected).all()
    assert (params_of(loss, target=True) == expected).all()
    for name, value in critic.named_parameters():
        stacked = params_of(loss).get(tuple(name.split(".")))
        assert stacked.requires_grad == value.requires_grad, name
        assert stacked.data_ptr() != value.data_ptr()  # the members are the loss's own copies
    # training moves the loss's members, not the module
    before = weights(critic).clone()
    trainable = [p for p in loss.qvalue_network_params.values(True, True) if p.requires_grad]
    assert len(trainable) == 3  # the frozen layer is not among them
    optim = torch.optim.SGD(trainable, lr=0.5)
    loss(make_slices(horizon=H))["loss_qvalue"].backward()
    optim.step()
    assert (weights(critic) == before).all()
    assert not (params_of(loss) == expected).all()


@pytest.mark.parametrize("ensemble_init", ["resample", "copy"])
def test_a_list_keeps_each_members_own_weights(ensemble_init):
    torch.manual_seed(0)
    critics = [make_critic(H) for _ in range(2)]
    loss = CategoricalTD3BCLoss(make_actor(H), critics, num_atoms=ATOMS, ensemble_init=ensemble_init)
    for e, critic in enumerate(critics):
        assert (params_of(loss)[e] == weights(critic)).all()
        assert (params_of(loss, target=True)[e] == weights(critic)).all()


def test_bad_choices_name_the_keyword():
    with pytest.raises(ValueError, match=r"ensemble_init must be one of 'resample', 'copy', got 'clone'"):
        CategoricalTD3BCLoss(make_actor(H), make_critic(H), num_atoms=ATOMS, ensemble_init="clone")
    with pytest.raises(ValueError, match=r"bootstrap must be one of 'actor', 'data', got 'sarsa'"):
        CategoricalTD3BCLoss(make_actor(H), make_critic(H), num_atoms=ATOMS, bootstrap="sarsa")
    with pytest.raises(ValueError, match=r"target_ensemble must be one of 'min', 'mean', got 'max'"):
        CategoricalTD3BCLoss(make_actor(H), make_critic(H), num_atoms=ATOMS, target_ensemble="max")


def test_explicit_defaults_are_the_defaults():
    slices = make_slices(horizon=H)
    out = []
    for kwargs in ({}, dict(ensemble_init="resample", bootstrap="actor", target_ensemble="min", delay_actor=True)):
        torch.manual_seed(0)
        loss = CategoricalTD3BCLoss(make_actor(H), make_critic(H), num_atoms=ATOMS, gamma=GAMMA, **kwargs)
        torch.manual_seed(1)
        out.append((loss(slices), loss.state_dict()))
    (a, sa), (b, sb) = out
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    for key in a.keys(True, True):
        assert torch.equal(a[key], b[key]), key


# -- independent reference ----------------------------------------------------------------


def project_by_hand(support, probs, shift, scale):
    """Triangular-kernel C51 projection, atom by atom."""
    out = torch.zeros(support.num_atoms)
    for k in range(support.num_atoms):
        z = min(max(shift + scale * support.atoms[k].item(), support.v_min), support.v_max)
        for i in range(support.num_atoms):
            out[i] += probs[k] * max(0.0, 1 - abs(z - support.atoms[i].item()) / support.delta)
    return out


def reduce_by_hand(support, members, how):
    """members: list of [N] probability vectors."""
    if how == "mean":
        return sum(members) / len(members)
    means = [float((p * support.atoms).sum()) for p in members]
    return members[means.index(min(means))]


# -- target_ensemble, actor bootstrap -------------------------------------------------------


@pytest.mark.parametrize("how", ["min", "mean"])
def test_actor_bootstrap_with_each_ensemble_reduction_matches_a_hand_computation(how):
    torch.manual_seed(0)
    critics = [make_critic(H) for _ in range(3)]
    with torch.no_grad():
        critics[0].module.net[-1].bias[-1] += 3.0  # the members disagree clearly
    actor = make_actor(H)
    loss = CategoricalTD3BCLoss(actor, critics, num_qvalue_nets=3, num_atoms=ATOMS, gamma=GAMMA,
                                policy_noise=0.0, target_ensemble=how)
    td = make_slices(horizon=H)
    target, valid, next_probs = loss.target_distribution(td)
    support, (B, T) = loss.support, td.batch_size
    with torch.no_grad():
        next_obs = td["next", "observation"]
        next_chunk = actor.module(next_obs)
        members = [c.module(next_obs, next_chunk)[..., -1, :].softmax(-1) for c in critics]
    reward, term = td["next", "reward"].squeeze(-1), td["next", "terminated"].squeeze(-1)
    for b in range(B):
        for t in range(T):
            z = reduce_by_hand(support, [m[b, t] for m in members], how)
            torch.testing.assert_close(next_probs[b, t], z)
            if how == "mean":  # the mixture's mean is the members' average mean
                mean = sum(float((m[b, t] * support.atoms).sum()) for m in members) / 3
                torch.testing.assert_close(support.probs_mean(next_probs[b, t]).item(), mean, atol=1e-6, rtol=0)
            for j in range(H):
                if not valid[b, t, j]:
                    continue
                u = t + j
                ret = sum(GAMMA**i * reward[b, t + i].item() for i in range(j + 1))
                scale = 0.0 if term[b, u] else GAMMA ** (j + 1)
                z = reduce_by_hand(support, [m[b, u] for m in members], how)
                torch.testing.assert_close(target[b, t, j], project_by_hand(support, z, ret, scale), atol=1e-5, rtol=0)


def test_mean_and_min_differ_where_the_members_disagree():
    torch.manual_seed(0)
    critics = [make_critic(H) for _ in range(2)]
    with torch.no_grad():
        critics[0].module.net[-1].bias[-1] += 3.0
    td = make_slices(horizon=H)
    means = {}
    for how in ("min", "mean"):
        loss = CategoricalTD3BCLoss(make_actor(H), critics, num_atoms=ATOMS, policy_noise=0.0, target_ensemble=how)
        means[how] = loss.support.probs_mean(loss.target_distribution(td)[2])
    assert (means["mean"] >= means["min"] - 1e-6).all() and (means["mean"] > means["min"] + 1e-3).any()


# -- bootstrap="data" ---------------------------------------------------------------------


class TableCritic(nn.Module):
    """Logits read from a table by observation id (and head), plus a chunk-dependent bump."""

    def __init__(self, ids, seed):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.table = nn.Parameter(torch.randn(ids, H, ATOMS, generator=g) * 2)
        self.bump = nn.Parameter(torch.randn(H, ATOMS, generator=g))

    def forward(self, obs, chunk):
        return self.table[obs[..., 0].long()] + chunk[..., 0, 0, None, None] * self.bump

    def logits_by_hand(self, obs_id, head, first_action):
        return self.table[obs_id, head].detach() + first_action * self.bump[head].detach()


B, T, IDS = 2, 6, 20


def table_slices():
    """Two slices of T=6 steps with contiguous observation ids (10 b + t).

    Slice 0: terminated at step 2 (a new episode starts at 3), not done at its last step 5.
    Slice 1: truncated at step 3 (a new episode starts at 4), terminated at its last step 5.
    """
    done = torch.zeros(B, T, 1, dtype=torch.bool)
    terminated = torch.zeros_like(done)
    terminated[0, 2] = done[0, 2] = True
    done[1, 3] = True
    terminated[1, 5] = done[1, 5] = True
    ids = torch.arange(B)[:, None] * 10 + torch.arange(T)
    next_ids = ids + 1
    next_ids[done.squeeze(-1)] = 9 + 10 * torch.arange(B)[:, None].expand(B, T)[done.squeeze(-1)]  # terminal states
    g = torch.Generator().manual_seed(5)
    td = TensorDict(
        {
            "observation": ids.unsqueeze(-1).float(),
            "action": torch.rand(B, T, 1, generator=g) * 2 - 1,
            "next": {
                "observation": next_ids.unsqueeze(-1).float(),
                "reward": torch.rand(B, T, 1, generator=g) * 0.1,
                "done": done,
                "terminated": terminated,
                "truncated": done & ~terminated,
            },
        },
        batch_size=[B, T],
    )
    return ActionChunkTransform(H)(td)


def table_loss(how="min", **kwargs):
    critics = [TensorDictModule(TableCritic(IDS, seed=e), ["observation", CHUNK], ["state_action_value_logits"])
               for e in range(2)]
    actor = TensorDictModule(nn.Linear(1, H), ["observation"], [CHUNK])  # shape-compatible, unused by the target
    actor.module.forward = lambda obs: torch.zeros(*obs.shape[:-1], H, 1)
    loss = CategoricalTD3BCLoss(actor, critics, num_atoms=ATOMS, gamma=GAMMA, bootstrap="data",
                                target_ensemble=how, **kwargs)
    return loss, critics


def data_targets_by_hand(td, critics, how):
    """Loop over (b, t, j) straight from the episode structure, not from the loss's masks."""
    support = CategoricalSupport(num_atoms=ATOMS)
    done, term = td["next", "done"].squeeze(-1), td["next", "terminated"].squeeze(-1)
    reward, action = td["next", "reward"].squeeze(-1), td["action"].squeeze(-1)
    obs_id = td["observation"].squeeze(-1).long()
    out = torch.zeros(B, T, H, ATOMS)
    valid = torch.zeros(B, T, H, dtype=torch.bool)
    heads_read = set()

    def episode_end(b, u):  # last step of the episode holding step u (inside the slice)
        while u < T - 1 and not done[b, u]:
            u += 1
        return u

    for b in range(B):
        for t in range(T):
            for j in range(H):
                u = t + j
                if u >= T or any(done[b, t + i] for i in range(j)):
                    continue  # past the slice or past the episode end: padded
                ret = sum(GAMMA**i * reward[b, t + i].item() for i in range(j + 1))
                if term[b, u]:
                    z_next, scale = torch.full((ATOMS,), 1.0 / ATOMS), 0.0
                elif done[b, u] or u + 1 >= T:
                    continue  # truncated, or the next chunk lies past the slice: no loss
                else:
                    nxt = u + 1
                    k = min(H - 1, T - 1 - nxt, episode_end(b, nxt) - nxt)  # last unpadded head
                    heads_read.add(k)
                    members = [c.module.logits_by_hand(obs_id[b, nxt], k, action[b, nxt]).softmax(-1) for c in critics]
                    z_next, scale = reduce_by_hand(support, members, how), GAMMA ** (j + 1)
                valid[b, t, j] = True
                out[b, t, j] = project_by_hand(support, z_next, ret, scale)
    assert heads_read == {0, 1, 2}  # padded next chunks are read at their last valid head
    return out, valid


@pytest.mark.parametrize("how", ["min", "mean"])
def test_data_bootstrap_matches_a_hand_computation(how):
    td = table_slices()
    loss, critics = table_loss(how)
    with torch.no_grad():  # move the online critics: the target must read the target params
        for p in loss.qvalue_network_params.values(True, True):
            p.add_(torch.randn(p.shape, generator=torch.Generator().manual_seed(9)))
    target, valid, _ = loss.target_distribution(td)
    ref, ref_valid = data_targets_by_hand(td, critics, how)
    assert torch.equal(valid, ref_valid)
    torch.testing.assert_close(target[valid], ref[valid], atol=1e-5, rtol=0)
    # the cases by name
    assert valid[0, 2, 0] and valid[0, 1, 1]  # terminated at step 2: no bootstrap needed
    assert not valid[0, 5, 0] and not valid[0, 4, 1]  # their bootstrap step 6 lies past the slice
    assert valid[0, 4, 0] and valid[0, 3, 1]  # step 5's chunk, padded past the slice, is read at head 0
    assert not valid[1, 3, 0] and not valid[1, 2, 1] and not valid[1, 1, 2]  # truncated at step 3
    assert valid[1, 5, 0] and valid[1, 4, 1]  # terminated at the last slice step
    actor_valid = CategoricalTD3BCLoss(loss.actor_network, critics, num_atoms=ATOMS).target_distribution(td)[1]
    assert actor_valid[1, 3, 0] and actor_valid[0, 5, 0]  # the actor bootstrap has a value there
    assert torch.isfinite(loss(td)["loss_qvalue"])


def test_data_bootstrap_drops_heads_whose_next_step_is_masked():
    td = table_slices()
    td["collector", "mask"] = torch.ones(B, T, dtype=torch.bool)
    td["collector", "mask"][0, 4:] = False
    loss, _ = table_loss()
    _, valid, _ = loss.target_distribution(td)
    assert not valid[0, 3, 0]  # its next step 4 is masked
    assert not valid[0, 4:].any()
    assert valid[0, 0, 0]


def test_data_bootstrap_reads_no_actor_and_keeps_no_target_actor():
    td = table_slices()
    loss, _ = table_loss()
    assert not loss.delay_actor and loss._modules.get("target_actor_network_params") is None
    assert ("next", "done") in loss.in_keys and ("next", "observation") not in loss.in_keys

    def refuse(obs):
        raise AssertionError("the data bootstrap called the actor")

    loss.actor_network.module.forward = refuse
    loss.target_distribution(td)
    kept, _ = table_loss(delay_actor=True)
    assert kept._modules.get("target_actor_network_params") is not None


def test_data_bootstrap_still_trains_the_actor():
    torch.manual_seed(0)
    loss = CategoricalTD3BCLoss(make_actor(H), make_critic(H), num_atoms=ATOMS, bootstrap="data")
    out = loss(make_slices(horizon=H))
    (out["loss_qvalue"] + out["loss_actor"]).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in loss.actor_network_params.values(True, True))
    assert torch.isfinite(out["bc_loss"]) and out["bc_loss"] > 0


def test_data_bootstrap_needs_episode_ends_and_contiguous_slices():
    td = table_slices()
    loss, _ = table_loss()
    with pytest.raises(KeyError, match="done"):
        loss.target_distribution(td.exclude(("next", "done")))
    # a flat batch of independent transitions is not a slice
    shuffled = td.reshape(-1)[torch.randperm(B * T, generator=torch.Generator().manual_seed(0))]
    shuffled["action_is_pad"] = torch.zeros_like(shuffled["action_is_pad"])
    shuffled["action_is_pad"][:, 1:] = True
    shuffled["next", "done"] = torch.zeros_like(shuffled["next", "done"])
    with pytest.raises(ValueError, match="time-contiguous"):
        loss.target_distribution(shuffled)
    unchecked, _ = table_loss(check_inputs=False)
    unchecked.target_distribution(shuffled)


def test_continuity_check_reads_only_pairs_of_valid_steps():
    # the in-progress trajectory at the buffer's end: 4 real steps, the last not done, padded by
    # repeats of step 3 with ("collector", "mask") False: the pad is not a continuation
    td = make_slices(batch=1, steps=6, horizon=H, episode_ends=False).clone()  # clone: obs and next obs share storage
    for key in ("observation", ("next", "observation"), ("next", "reward"), ("next", "done"), ("next", "terminated")):
        td[key][:, 4:] = td[key][:, 3:4]
    td["collector", "mask"] = torch.tensor([[True] * 4 + [False] * 2])
    torch.manual_seed(0)
    loss = CategoricalTD3BCLoss(make_actor(H), make_critic(H), num_atoms=ATOMS, bootstrap="data")
    _, valid, _ = loss.target_distribution(td)
    assert valid[0].sum(-1).tolist() == [3, 2, 1, 0, 0, 0]
    # a break between two valid steps still raises, with the mask present
    broken = td.clone()
    broken["observation"][0, 2] += 1.0
    with pytest.raises(ValueError, match="time-contiguous"):
        loss.target_distribution(broken)


# -- return_loss (Monte-Carlo warm start) --------------------------------------------


def test_return_loss_fits_every_valid_head_to_the_datas_return_and_reads_no_target():
    torch.manual_seed(0)
    data = make_slices(horizon=H)
    data["return_to_go"] = torch.rand(*data.batch_size, 1)
    data["action_is_pad"][0, 1] = torch.tensor([False, True, True])  # padded heads get no loss
    loss = CategoricalTD3BCLoss(make_actor(H), make_critic(H, num_atoms=ATOMS), num_atoms=ATOMS,
                                bootstrap="data", reduction="none")
    value, meta = loss.return_loss(data)
    assert value.shape == (*data.batch_size, H)
    assert (value[0, 1, 1:] == 0).all() and (value[0, 1, 0] > 0).all()
    # the target of every head of step t is the two-hot return G_t
    support = CategoricalSupport(num_atoms=ATOMS)
    torch.testing.assert_close(meta["target_value"][..., 0], data["return_to_go"][..., 0])
    torch.testing.assert_close(meta["target_value"][..., 2], data["return_to_go"][..., 0])
    logits = loss._logits(loss._critic_input(data, data[CHUNK]), loss.qvalue_network_params, H)
    expected = support.cross_entropy(logits, support.two_hot(data["return_to_go"].expand(*data.batch_size, H))).sum(0)
    torch.testing.assert_close(value[~data["action_is_pad"]], expected[~data["action_is_pad"]])
    # gradients reach the online critic only (no target, no actor)
    loss.reduction = "mean"
    loss.return_loss(data)[0].backward()
    trainable = [p for p in loss.qvalue_network_params.values(True, True) if p.requires_grad]
    assert trainable and all(p.grad is not None and p.grad.abs().sum() > 0 for p in trainable)
    assert all(p.grad is None for p in loss.actor_network_params.values(True, True))
    # fitted long enough, the critic's every head reads the return
    opt = torch.optim.Adam(trainable, lr=1e-2)
    for _ in range(300):
        opt.zero_grad()
        loss.return_loss(data)[0].backward()
        opt.step()
    _, meta = loss.return_loss(data)
    valid = ~data["action_is_pad"]
    assert (meta["pred_value"] - meta["target_value"]).abs()[:, valid].max() < 0.05
    del data["return_to_go"]
    with pytest.raises(KeyError, match="return_to_go"):
        loss.return_loss(data)
