"""The full-chunk-head hint: critics may skip the heads a reader does not read; results do not change."""
import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_grrl.modules import MaskedChunkCritic, MLPChunkCritic, full_chunk_head_only, only_full_chunk_head_requested
from torchrl_grrl.objectives import CategoricalTD3BCLoss

from tests.objectives.loss_fixtures import ACT, OBS, make_actor, make_slices

H, ATOMS = 4, 11


def test_the_hint_is_scoped_nested_and_off_by_default():
    assert not only_full_chunk_head_requested()
    with full_chunk_head_only():
        assert only_full_chunk_head_requested()
        with full_chunk_head_only(False):  # a reader that needs every head
            assert not only_full_chunk_head_requested()
        assert only_full_chunk_head_requested()
    assert not only_full_chunk_head_requested()
    with pytest.raises(RuntimeError):
        with full_chunk_head_only():
            raise RuntimeError("boom")
    assert not only_full_chunk_head_requested()  # reset even when the block raises


@pytest.mark.parametrize("critic_cls", [MLPChunkCritic, MaskedChunkCritic])
def test_chunk_critics_compute_only_the_last_head_with_the_same_value_and_gradients(critic_cls):
    torch.manual_seed(0)
    critic = critic_cls(OBS, ACT, H, num_atoms=ATOMS, hidden=(32, 32))
    obs = torch.randn(6, OBS)
    chunk = torch.randn(6, H, ACT, requires_grad=True)
    full = critic(obs, chunk)
    assert full.shape == (6, H, ATOMS)
    g_full = torch.autograd.grad(full[..., -1, :].logsumexp(-1).sum(), [chunk, *critic.parameters()])
    with full_chunk_head_only():
        last = critic(obs, chunk)
    assert last.shape == (6, 1, ATOMS)
    torch.testing.assert_close(last[..., -1, :], full[..., -1, :])
    g_last = torch.autograd.grad(last[..., -1, :].logsumexp(-1).sum(), [chunk, *critic.parameters()])
    for a, b in zip(g_last, g_full):
        torch.testing.assert_close(a, b)
    # broadcasting of a shared observation, as in the full path
    with full_chunk_head_only():
        assert critic(torch.randn(OBS), torch.randn(3, H, ACT)).shape == (3, 1, ATOMS)


class _AllHeads(nn.Module):
    """The same critic, ignoring the hint (as any network that does not know it)."""

    def __init__(self, inner):
        super().__init__()
        self.inner = inner

    def forward(self, observation, chunk):
        with full_chunk_head_only(False):
            return self.inner(observation, chunk)


class _Spy(nn.Module):
    def __init__(self, inner):
        super().__init__()
        self.inner, self.calls = inner, []

    def forward(self, observation, chunk):
        out = self.inner(observation, chunk)
        self.calls.append((only_full_chunk_head_requested(), out.shape[-2]))
        return out


def _critic_module(net):
    return TensorDictModule(net, ["observation", ("vla_action", "chunk")], ["state_action_value_logits"])


def test_the_loss_asks_for_the_last_head_only_where_it_reads_only_that_one():
    torch.manual_seed(0)
    spy = _Spy(MLPChunkCritic(OBS, ACT, H, num_atoms=ATOMS, hidden=(16,)))
    loss = CategoricalTD3BCLoss(make_actor(H), _critic_module(spy), num_atoms=ATOMS, deactivate_vmap=True)
    loss(make_slices(horizon=H))
    # the online term reads every head; the bootstrap and the actor term only the last one
    assert (False, H) in spy.calls and (True, 1) in spy.calls
    assert all(heads == (1 if hinted else H) for hinted, heads in spy.calls)


@pytest.mark.parametrize("bootstrap", ["actor", "data"])
def test_the_loss_gives_the_same_losses_and_gradients_whether_the_critic_honours_the_hint(bootstrap):
    torch.manual_seed(0)
    net = MLPChunkCritic(OBS, ACT, H, num_atoms=ATOMS, hidden=(16, 16))
    actor = make_actor(H)
    data = make_slices(horizon=H, steps=9)
    results = []
    for critic in (_critic_module(net), _critic_module(_AllHeads(net))):
        loss = CategoricalTD3BCLoss(actor, critic, num_atoms=ATOMS, ensemble_init="copy", bootstrap=bootstrap)
        torch.manual_seed(1)  # the same target-policy smoothing noise
        out = loss(data)
        grads = torch.autograd.grad(out["loss_actor"] + out["loss_qvalue"], list(loss.parameters()),
                                    allow_unused=True)
        results.append((out["loss_actor"].detach(), out["loss_qvalue"].detach(), grads))
    (a1, q1, g1), (a2, q2, g2) = results
    torch.testing.assert_close(a1, a2)
    torch.testing.assert_close(q1, q2)
    for x, y in zip(g1, g2):
        assert (x is None) == (y is None)
        if x is not None:
            torch.testing.assert_close(x, y)
