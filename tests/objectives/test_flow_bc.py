import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from torchrl_grrl.modules.mlp_chunk import MLPChunkFlow
from torchrl_grrl.objectives import FlowMatchingChunkLoss

D, H, A, B = 3, 4, 2, 6
VEL_KEYS = ["observation", ("flow", "noisy_chunk"), ("flow", "time")]


def make_velocity(flow):
    return TensorDictModule(flow, in_keys=VEL_KEYS, out_keys=[("flow", "velocity")], method="velocity")


def make_data(seed=0):
    g = torch.Generator().manual_seed(seed)
    pad = torch.zeros(B, H, dtype=torch.bool)
    pad[0, 2:] = True
    pad[1, 1:] = True
    return TensorDict(
        {"observation": torch.randn(B, D, generator=g), "vla_action": {"chunk": torch.rand(B, H, A, generator=g) * 2 - 1},
         "action_is_pad": pad},
        [B],
    )


def test_matches_manual_computation():
    torch.manual_seed(0)
    flow = MLPChunkFlow(D, A, H, hidden=(16,))
    loss = FlowMatchingChunkLoss(make_velocity(flow), reduction="none")
    data = make_data()
    torch.manual_seed(5)
    out = loss(data)
    torch.manual_seed(5)
    chunk = data["vla_action", "chunk"]
    noise = torch.randn_like(chunk)
    t = torch.rand(B, 1)
    x = (1 - t[..., None]) * noise + t[..., None] * chunk
    err = (flow.velocity(data["observation"], x, t) - (chunk - noise)).pow(2).mean(-1)
    valid = ~data["action_is_pad"]
    ref = (err * valid).sum(-1) / valid.sum(-1)
    torch.testing.assert_close(out["loss_flow"], ref)


def test_padded_steps_carry_no_loss_and_weights_apply():
    torch.manual_seed(0)
    loss = FlowMatchingChunkLoss(make_velocity(MLPChunkFlow(D, A, H, hidden=(16,))), reduction="none")
    data = make_data()
    torch.manual_seed(1)
    a = loss(data)["loss_flow"]
    torch.manual_seed(1)
    no_pad = loss(data.exclude("action_is_pad"))["loss_flow"]  # absent mask: every step is real
    assert not torch.allclose(a[:2], no_pad[:2]) and torch.allclose(a[2:], no_pad[2:])
    loss.set_keys(sample_weight="keep")
    weighted = data.clone().set("keep", torch.tensor([1.0, 0.0, 2.0, 1.0, 1.0, 0.5]))
    torch.manual_seed(1)
    c = loss(weighted)["loss_flow"]
    torch.testing.assert_close(c, a * weighted["keep"])
    mean = FlowMatchingChunkLoss(loss.velocity_network)
    mean.load_state_dict(loss.state_dict())
    mean.set_keys(sample_weight="keep")
    torch.manual_seed(1)
    torch.testing.assert_close(mean(weighted)["loss_flow"], (a * weighted["keep"]).sum() / weighted["keep"].sum())


def test_gradients_and_input_untouched():
    flow = MLPChunkFlow(D, A, H, hidden=(16,))
    loss = FlowMatchingChunkLoss(make_velocity(flow))
    data = make_data()
    before = data.clone()
    loss(data)["loss_flow"].backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in flow.parameters())
    assert (data == before).all() and set(data.keys(True, True)) == set(before.keys(True, True))


def test_learns_a_bimodal_chunk_distribution():
    torch.manual_seed(0)
    flow = MLPChunkFlow(1, 1, 2, hidden=(64, 64))
    loss = FlowMatchingChunkLoss(make_velocity(flow))
    optim = torch.optim.Adam(loss.parameters(), lr=3e-3)
    for _ in range(1500):
        mode = torch.randint(0, 2, (256, 1, 1)).float() * 1.2 - 0.6
        data = TensorDict({"observation": torch.zeros(256, 1), "vla_action": {"chunk": mode.expand(256, 2, 1)}}, [256])
        optim.zero_grad()
        loss(data)["loss_flow"].backward()
        optim.step()
    with torch.no_grad():
        samples = flow(torch.zeros(2000, 1))
    near = ((samples - 0.6).abs() < 0.15).all(-2).all(-1) | ((samples + 0.6).abs() < 0.15).all(-2).all(-1)
    assert near.float().mean() > 0.9
    assert 0.3 < (samples[:, 0, 0] > 0).float().mean() < 0.7


def test_beta_time_sampling_favours_the_noisy_end():
    # pi0: tau = 0.999 (1 - b), b ~ Beta(1.5, 1), with noise at t = 0: E[t] = 0.999 * 0.4
    loss = FlowMatchingChunkLoss(make_velocity(MLPChunkFlow(D, A, H, hidden=(16,))), time_sampling="beta")
    torch.manual_seed(0)
    t = loss._sample_time(torch.zeros(100_000, H, A))
    assert t.shape == (100_000, 1)
    assert t.min() >= 0 and t.max() <= 0.999
    # the sample mean's standard error is 0.26 / sqrt(1e5) < 1e-3; the data-end skew has mean 0.6
    assert abs(t.mean().item() - 0.3996) < 5e-3
    assert (t < 0.5).float().mean() > 0.6


def test_bad_inputs():
    loss = FlowMatchingChunkLoss(make_velocity(MLPChunkFlow(D, A, H, hidden=(16,))))
    data = make_data()
    with pytest.raises(ValueError, match="action_is_pad"):
        loss(data.clone().set("action_is_pad", torch.zeros(B, H - 1, dtype=torch.bool)))
    loss.set_keys(sample_weight="keep")
    with pytest.raises(KeyError, match="keep"):
        loss(data)
    with pytest.raises(ValueError, match="time_sampling"):
        FlowMatchingChunkLoss(loss.velocity_network, time_sampling="normal")
    class Truncating(torch.nn.Module):
        def forward(self, obs, noisy, time):
            return noisy[..., :-1, :]

    wrong = FlowMatchingChunkLoss(TensorDictModule(Truncating(), in_keys=VEL_KEYS, out_keys=[("flow", "velocity")]))
    with pytest.raises(ValueError, match="velocity"):
        wrong(data)
