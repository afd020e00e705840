"""MaskedChunkCritic: every head in one pass, with MLPChunkCritic's exact causality; it trains in the loss.

Its full-chunk-head path is tested with the per-head critic's in tests/modules/test_full_chunk_head.py."""
import pytest
import torch
from tensordict.nn import TensorDictModule

from torchrl_grrl.modules import MaskedChunkCritic, MLPChunkCritic
from torchrl_grrl.objectives import CategoricalTD3BCLoss
from torchrl_grrl.value import CategoricalSupport

from tests.objectives.loss_fixtures import ACT, OBS, make_actor, make_slices

H, ATOMS = 4, 11


def _jacobian_norms(critic, obs, chunk):
    """``[H heads, H actions]``: how much head j's logits move with action i (summed |d logits / d a_i|)."""
    jac = torch.autograd.functional.jacobian(lambda c: critic(obs, c), chunk)  # [H, N, H, A]
    return jac.abs().sum((1, 3))


def test_head_j_depends_on_the_state_and_actions_0_to_j_only():
    torch.manual_seed(0)
    critic = MaskedChunkCritic(OBS, ACT, H, num_atoms=ATOMS, hidden=(32, 32))
    obs, chunk = torch.randn(OBS), torch.randn(H, ACT)
    norms = _jacobian_norms(critic, obs, chunk)
    later = torch.ones(H, H).triu(1).bool()  # [head j, action i]: i > j
    assert torch.all(norms[later] == 0)  # exactly: the masks cut those paths
    assert torch.all(norms[~later] > 0)  # and every allowed one is used
    obs_grad = torch.autograd.functional.jacobian(lambda o: critic(o, chunk), obs)  # [H, N, OBS]
    assert torch.all(obs_grad.abs().sum((1, 2)) > 0)  # every head reads the state


def test_init_value_starts_every_head_where_the_per_head_critic_starts():
    torch.manual_seed(0)
    support = CategoricalSupport(num_atoms=ATOMS)
    critic = MaskedChunkCritic(OBS, ACT, H, num_atoms=ATOMS, hidden=(32,), init_value=0.0)
    with torch.no_grad():
        values = support.mean(critic(torch.randn(64, OBS), torch.randn(64, H, ACT)))  # [64, H]
        default = support.mean(MaskedChunkCritic(OBS, ACT, H, num_atoms=ATOMS, hidden=(32,))(
            torch.randn(64, OBS), torch.randn(64, H, ACT)))
        # the per-head critic's start from the same init_head
        reference = support.mean(MLPChunkCritic(OBS, ACT, H, num_atoms=ATOMS, hidden=(32,), init_value=0.0)(
            torch.randn(64, OBS), torch.randn(64, H, ACT))).mean()
    assert values.shape == (64, H)
    assert float((values - reference).abs().max()) < 0.02
    assert float(default.mean()) > reference + 0.2  # without it the heads start near the support's middle


def test_bad_sizes_are_errors_naming_the_problem():
    with pytest.raises(ValueError, match="at least horizon=4 units"):
        MaskedChunkCritic(OBS, ACT, 4, hidden=(3,))
    critic = MaskedChunkCritic(OBS, ACT, H, num_atoms=ATOMS, hidden=(8,))
    with pytest.raises(ValueError, match=r"chunk must be \[\.\.\., 4, 2\]"):
        critic(torch.randn(2, OBS), torch.randn(2, H + 1, ACT))


@pytest.mark.parametrize("ensemble_init", ["copy", "resample"])
def test_it_trains_in_the_loss_and_stays_causal_in_every_ensemble_member(ensemble_init):
    torch.manual_seed(0)
    net = MaskedChunkCritic(OBS, ACT, H, num_atoms=ATOMS, hidden=(32, 32))
    critic = TensorDictModule(net, ["observation", ("vla_action", "chunk")], ["state_action_value_logits"])
    loss = CategoricalTD3BCLoss(make_actor(H), critic, num_atoms=ATOMS, ensemble_init=ensemble_init,
                                bootstrap="data", alpha=0.0)
    data = make_slices(batch=4, steps=9, horizon=H)
    opt = torch.optim.Adam(loss.parameters(), lr=3e-3)
    first = None
    for _ in range(150):
        out = loss(data)
        if first is None:
            first = float(out["loss_qvalue"])
        opt.zero_grad()
        (out["loss_qvalue"] + out["loss_actor"]).backward()
        opt.step()
    assert float(out["loss_qvalue"]) < 0.7 * first
    # each trained member, put back into the network, is still causal (the masks are not parameters)
    for k in range(2):
        member = loss.qvalue_network_params[k]
        with member.to_module(critic):
            norms = _jacobian_norms(net, torch.randn(OBS), torch.randn(H, ACT))
        assert torch.all(norms[torch.ones(H, H).triu(1).bool()] == 0)
