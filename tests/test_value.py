import math

import pytest
import torch

from torchrl_grrl.value import CategoricalSupport


def brute_force_project(probs, shift, scale, support):
    """Bellemare et al.'s formula, one atom at a time: the triangular kernel."""
    atoms = [support.v_min + i * support.delta for i in range(support.num_atoms)]
    out = torch.zeros(probs.shape, dtype=torch.float64)
    flat_p = probs.reshape(-1, support.num_atoms).double()
    flat_s = shift.expand(probs.shape[:-1]).reshape(-1).double()
    flat_c = scale.expand(probs.shape[:-1]).reshape(-1).double()
    flat_o = out.view(-1, support.num_atoms)
    for n in range(flat_p.shape[0]):
        for k in range(support.num_atoms):
            z = min(max(flat_s[n] + flat_c[n] * atoms[k], support.v_min), support.v_max)
            for i in range(support.num_atoms):
                weight = max(0.0, 1.0 - abs(z - atoms[i]) / support.delta)
                flat_o[n, i] += flat_p[n, k] * weight
    return out


@pytest.mark.parametrize("v_min,v_max,num_atoms", [(0.0, 1.0, 51), (-2.0, 3.0, 7), (0.0, 1.0, 2)])
def test_project_matches_brute_force(v_min, v_max, num_atoms):
    torch.manual_seed(0)
    support = CategoricalSupport(v_min=v_min, v_max=v_max, num_atoms=num_atoms)
    probs = torch.rand(4, 3, num_atoms, dtype=torch.float64).softmax(-1)
    shift = torch.randn(4, 3, dtype=torch.float64) * (v_max - v_min) * 0.3
    scale = torch.rand(4, 3, dtype=torch.float64)
    scale[0, 0] = 0.0  # terminal: point mass at the shift
    out = support.project(probs, shift, scale)
    ref = brute_force_project(probs, shift, scale, support)
    torch.testing.assert_close(out, ref, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(out.sum(-1), probs.sum(-1))


def test_project_exact_atom_hits_keep_all_mass():
    # b = l = u: with shift 0 and scale 1 every atom lands on itself
    support = CategoricalSupport(num_atoms=11)
    probs = torch.rand(5, 11).softmax(-1)
    out = support.project(probs, torch.zeros(5), torch.ones(5))
    torch.testing.assert_close(out, probs)
    # a terminal target exactly on an atom is a one-hot
    out = support.project(probs, torch.full((5,), 0.3), torch.zeros(5))
    torch.testing.assert_close(out, torch.nn.functional.one_hot(torch.full((5,), 3), 11).float())


def test_project_preserves_mean_inside_support():
    support = CategoricalSupport()
    probs = torch.rand(64, 51, dtype=torch.float64).softmax(-1)
    shift = torch.rand(64, dtype=torch.float64) * 0.1
    scale = torch.full((64,), 0.9, dtype=torch.float64)
    out = support.project(probs, shift, scale)
    torch.testing.assert_close(support.probs_mean(out), shift + scale * support.probs_mean(probs))


def test_project_broadcasts_and_keeps_dtype():
    support = CategoricalSupport(num_atoms=5)
    probs = torch.rand(5).softmax(-1)
    out = support.project(probs, torch.rand(2, 3), torch.rand(2, 3))
    assert out.shape == (2, 3, 5)
    assert out.dtype == torch.float32
    # the other way round: one shift and scale per row of a larger batch of distributions (e.g. an ensemble)
    probs = torch.rand(4, 2, 5).softmax(-1)
    shift, scale = torch.rand(2), torch.rand(2)
    out = support.project(probs, shift, scale)
    assert out.shape == (4, 2, 5)
    for e in range(4):
        torch.testing.assert_close(out[e].double(), brute_force_project(probs[e], shift, scale, support), atol=1e-6, rtol=0)


def test_hl_gauss_matches_erf_formula():
    support = CategoricalSupport(v_min=0.0, v_max=1.0, num_atoms=21)
    targets = torch.tensor([0.0, 0.137, 0.5, 0.99, 1.0], dtype=torch.float64)
    out = support.hl_gauss(targets, sigma_ratio=0.75)
    sigma = 0.75 * support.delta
    for n, y in enumerate(targets.tolist()):
        cdf = lambda x: 0.5 * (1 + math.erf((x - y) / (sigma * math.sqrt(2))))
        edges = [support.v_min - support.delta / 2 + i * support.delta for i in range(22)]
        total = cdf(edges[-1]) - cdf(edges[0])
        ref = [(cdf(edges[i + 1]) - cdf(edges[i])) / total for i in range(21)]
        torch.testing.assert_close(out[n], torch.tensor(ref, dtype=torch.float64), rtol=1e-10, atol=1e-12)
    # targets outside the support are clamped, not turned into zero rows
    assert torch.allclose(support.hl_gauss(torch.tensor([5.0])).sum(-1), torch.ones(1))


def test_two_hot_reuses_torchrl_encoding():
    support = CategoricalSupport(num_atoms=5)
    out = support.two_hot(torch.tensor([0.3, 1.7, -1.0]))
    torch.testing.assert_close(out[0], torch.tensor([0.0, 0.8, 0.2, 0.0, 0.0]))
    torch.testing.assert_close(out[1], torch.tensor([0.0, 0.0, 0.0, 0.0, 1.0]))
    torch.testing.assert_close(support.probs_mean(out[:1]), torch.tensor([0.3]))


def test_mean_and_cross_entropy():
    support = CategoricalSupport(num_atoms=3)
    logits = torch.tensor([[0.0, 0.0, 100.0], [0.0, 0.0, 0.0]])
    torch.testing.assert_close(support.mean(logits), torch.tensor([1.0, 0.5]))
    ce = support.cross_entropy(torch.zeros(3), torch.tensor([1.0, 0.0, 0.0]))
    torch.testing.assert_close(ce, torch.tensor(math.log(3.0)))


@pytest.mark.parametrize(
    "kwargs,match",
    [({"v_min": 1.0, "v_max": 1.0}, "v_min"), ({"num_atoms": 1}, "num_atoms"), ({"v_max": float("inf")}, "finite")],
)
def test_bad_support(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CategoricalSupport(**kwargs)


def test_bad_atom_dimension():
    with pytest.raises(ValueError, match="num_atoms=51"):
        CategoricalSupport().mean(torch.zeros(3, 7))


def test_init_head_starts_the_distribution_at_the_value():
    from torch import nn

    from torchrl_grrl.modules.mlp_chunk import MLPChunkCritic

    support = CategoricalSupport(num_atoms=51)
    torch.manual_seed(0)
    x = torch.randn(64, 8) * 3
    for value in (0.0, 0.3, 1.0):
        head = support.init_head(nn.Linear(8, 51), value)
        means = support.mean(head(x))
        # near the value for any input (the half-Gaussian at an edge sits ~1.6 atoms inside)
        assert (means - value).abs().max() < 0.06
    critic = MLPChunkCritic(5, 2, 4, num_atoms=51, hidden=(16,), init_value=0.0)
    assert support.mean(critic(torch.randn(10, 5), torch.randn(10, 4, 2))).max() < 0.06
    with pytest.raises(ValueError, match="outside"):
        support.init_head(nn.Linear(8, 51), 1.5)
    with pytest.raises(ValueError, match="51 atoms"):
        support.init_head(nn.Linear(8, 11), 0.5)


def test_init_head_rejects_a_layer_without_bias_before_touching_it():
    from torch import nn

    layer = nn.Linear(8, 51, bias=False)
    before = layer.weight.detach().clone()
    with pytest.raises(ValueError, match="no bias"):
        CategoricalSupport(num_atoms=51).init_head(layer, 0.0)
    assert torch.equal(layer.weight, before)  # a rejected call leaves the weights as they were
