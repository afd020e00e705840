"""NoiseDistillationLoss and SteeringActorLoss, and latent-noise steering of a bimodal flow."""
import pytest
import torch
from torch import nn
from tensordict import TensorDict
from tensordict.nn import TensorDictModule as Mod

from torchrl_grrl.modules.mlp_chunk import MLPChunkCritic, MLPChunkFlow
from torchrl_grrl.objectives import FlowMatchingChunkLoss, NoiseDistillationLoss, SteeringActorLoss
from torchrl_grrl.value import CategoricalSupport

D, H, A, N = 2, 2, 1, 11
CHUNK = ("vla_action", "chunk")


class NoiseMLP(nn.Module):
    def __init__(self, out, hidden=64):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(D + H * A, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, out))

    def forward(self, obs, noise):
        return self.net(torch.cat([obs, noise.flatten(-2)], -1))


class Predictor(nn.Module):
    def __init__(self):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(D, 64), nn.SiLU(), nn.Linear(64, H * A))
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, obs):
        return self.net(obs).unflatten(-1, (H, A))


class ModeCritic(nn.Module):
    """Analytic action critic: value ~ 1 when the chunk is in the positive mode."""

    def __init__(self):
        super().__init__()
        self.support = CategoricalSupport(num_atoms=N)

    def forward(self, obs, chunk):
        y = torch.sigmoid(20 * chunk.mean((-2, -1)))
        logits = -200.0 * (self.support.atoms - y.unsqueeze(-1)).pow(2)
        return logits.unsqueeze(-2).expand(*chunk.shape[:-2], H, N)


def modules(flow):
    policy = Mod(flow, in_keys=["observation", "noise"], out_keys=[CHUNK])
    critic = Mod(ModeCritic(), in_keys=["observation", CHUNK], out_keys=["state_action_value_logits"])
    predictor = Mod(Predictor(), in_keys=["observation"], out_keys=["noise"])
    noise_critic = Mod(NoiseMLP(N), in_keys=["observation", "noise"], out_keys=["noise_value_logits"])
    return policy, critic, predictor, noise_critic


@pytest.fixture(scope="module")
def bimodal_flow():
    """A flow policy trained by BC on two equally likely modes, +0.6 and -0.6."""
    torch.manual_seed(0)
    flow = MLPChunkFlow(D, A, H, hidden=(64, 64))
    bc = FlowMatchingChunkLoss(Mod(flow, ["observation", ("flow", "noisy_chunk"), ("flow", "time")], [("flow", "velocity")], method="velocity"))
    optim = torch.optim.Adam(bc.parameters(), lr=3e-3)
    for _ in range(1000):
        mode = torch.randint(0, 2, (256, 1, 1)).float() * 1.2 - 0.6
        data = TensorDict({"observation": torch.randn(256, D), "vla_action": {"chunk": mode.expand(256, H, A)}}, [256])
        optim.zero_grad()
        bc(data)["loss_flow"].backward()
        optim.step()
    for p in flow.parameters():
        p.requires_grad_(False)
    return flow


def test_steering_moves_actions_into_the_rewarded_mode(bimodal_flow):
    torch.manual_seed(1)
    policy, critic, predictor, noise_critic = modules(bimodal_flow)
    distill = NoiseDistillationLoss(noise_critic, critic, policy, predictor, num_atoms=N)
    steer = SteeringActorLoss(predictor, noise_critic, num_atoms=N, penalty_coef=1.0)
    opt_q = torch.optim.Adam(distill.parameters(), lr=3e-3)
    opt_pi = torch.optim.Adam(steer.parameters(), lr=3e-3)
    for _ in range(400):
        batch = TensorDict({"observation": torch.randn(256, D)}, [256])
        opt_q.zero_grad()
        distill(batch)["loss_noise_qvalue"].backward()
        opt_q.step()
        opt_pi.zero_grad()
        steer(batch)["loss_steering"].backward()
        opt_pi.step()
    states = TensorDict({"observation": torch.randn(2000, D)}, [2000])
    with torch.no_grad():
        steered = policy(predictor(states.clone()))[CHUNK]
        gaussian = policy(states.clone().set("noise", torch.randn(2000, H, A)))[CHUNK]
        eps = predictor(states.clone())["noise"]
    frozen_rate = (gaussian.mean((-2, -1)) > 0).float().mean()
    steered_rate = (steered.mean((-2, -1)) > 0).float().mean()
    assert 0.3 < frozen_rate < 0.7  # the frozen policy with N(0, I) noise is bimodal
    assert steered_rate >= 0.9
    half_sq = 0.5 * eps.pow(2).sum((-2, -1))
    beta = steer.noise_beta(eps)
    assert beta == 0.5 * H * A
    assert (half_sq <= beta + 0.25).float().mean() >= 0.95


def test_penalty_holds_the_noise_norm_at_beta():
    # a noise critic whose value keeps growing with eps_0: only the penalty stops it
    class Growing(nn.Module):
        def __init__(self):
            super().__init__()
            self.support = CategoricalSupport(num_atoms=N)

        def forward(self, obs, noise):
            y = torch.sigmoid(noise[..., 0, 0])
            return -200.0 * (self.support.atoms - y.unsqueeze(-1)).pow(2)

    torch.manual_seed(0)
    predictor = Mod(Predictor(), in_keys=["observation"], out_keys=["noise"])
    steer = SteeringActorLoss(predictor, Mod(Growing(), ["observation", "noise"], ["noise_value_logits"]),
                              num_atoms=N, penalty_coef=5.0)
    optim = torch.optim.Adam(steer.parameters(), lr=1e-2)
    for _ in range(600):
        optim.zero_grad()
        out = steer(TensorDict({"observation": torch.randn(128, D)}, [128]))
        out["loss_steering"].backward()
        optim.step()
    assert abs(out["half_sq_norm"].item() - out["beta"].item()) < 0.15
    assert out["noise_value"] > 0.75


def test_steering_gradients_reach_only_the_predictor(bimodal_flow):
    policy, critic, predictor, noise_critic = modules(bimodal_flow)
    steer = SteeringActorLoss(predictor, noise_critic, num_atoms=N, beta=0.1, penalty_coef=2.0, reduction="none")
    nn.init.normal_(predictor.module.net[-1].weight)
    batch = TensorDict({"observation": torch.randn(16, D)}, [16])
    out = steer(batch)
    out["loss_steering"].sum().backward()
    assert all(p.grad is not None for p in predictor.parameters())
    assert all(p.grad is None for p in noise_critic.parameters())
    assert set(steer.parameters()) == set(predictor.parameters())
    # the formula, by hand
    with torch.no_grad():
        eps = predictor(batch.clone())["noise"]
        value = CategoricalSupport(num_atoms=N).mean(noise_critic(batch.clone().set("noise", eps))["noise_value_logits"])
        ref = -value + 2.0 * (0.5 * eps.pow(2).sum((-2, -1)) - 0.1).clamp_min(0)
    torch.testing.assert_close(out["loss_steering"], ref)


def test_distillation_targets_and_gradients(bimodal_flow):
    torch.manual_seed(0)
    policy, critic, predictor, noise_critic = modules(bimodal_flow)
    nn.init.normal_(predictor.module.net[-1].weight)
    distill = NoiseDistillationLoss(noise_critic, critic, policy, predictor, num_atoms=N, gaussian_prob=0.0, reduction="none")
    batch = TensorDict({"observation": torch.randn(16, D)}, [16])
    before = batch.clone()
    out = distill(batch)
    with torch.no_grad():
        eps = predictor(batch.clone())["noise"]
        chunk = policy(batch.clone().set("noise", eps))[CHUNK]
        target = critic(batch.clone().set(CHUNK, chunk))["state_action_value_logits"][..., -1, :].softmax(-1)
        logits = noise_critic(batch.clone().set("noise", eps))["noise_value_logits"]
    torch.testing.assert_close(out["loss_noise_qvalue"], CategoricalSupport.cross_entropy(logits, target))
    assert out["gaussian_fraction"] == 0
    out["loss_noise_qvalue"].sum().backward()
    assert all(p.grad is not None for p in noise_critic.parameters())
    assert all(p.grad is None for p in predictor.parameters())
    assert set(distill.parameters()) == set(noise_critic.parameters())
    assert (batch == before).all()
    always = NoiseDistillationLoss(noise_critic, critic, policy, predictor, num_atoms=N, gaussian_prob=1.0)
    assert always(batch)["gaussian_fraction"] == 1


def test_distillation_uses_the_lowest_ensemble_member(bimodal_flow):
    policy, _, predictor, noise_critic = modules(bimodal_flow)
    critic = Mod(MLPChunkCritic(D, A, H, num_atoms=N, hidden=(8,)), ["observation", CHUNK], ["state_action_value_logits"])
    members = [MLPChunkCritic(D, A, H, num_atoms=N, hidden=(8,)) for _ in range(2)]
    with torch.no_grad():
        members[0].net[-1].bias[-1] = 10.0  # member 0 is optimistic: member 1 must be used
    params = TensorDict.from_modules(*[Mod(m, ["observation", CHUNK], ["state_action_value_logits"]) for m in members], as_module=True)
    distill = NoiseDistillationLoss(noise_critic, critic, policy, predictor, num_atoms=N, gaussian_prob=0.0,
                                    qvalue_params=params, reduction="none")
    batch = TensorDict({"observation": torch.randn(8, D)}, [8])
    out = distill(batch)
    with torch.no_grad():
        eps = predictor(batch.clone())["noise"]
        chunk = policy(batch.clone().set("noise", eps))[CHUNK]
        target = members[1](batch["observation"], chunk)[..., -1, :].softmax(-1)
        logits = noise_critic(batch.clone().set("noise", eps))["noise_value_logits"]
    torch.testing.assert_close(out["loss_noise_qvalue"], CategoricalSupport.cross_entropy(logits, target))


def test_distillation_can_target_the_ensembles_mixture(bimodal_flow):
    policy, _, predictor, noise_critic = modules(bimodal_flow)
    critic = Mod(MLPChunkCritic(D, A, H, num_atoms=N, hidden=(8,)), ["observation", CHUNK], ["state_action_value_logits"])
    members = [MLPChunkCritic(D, A, H, num_atoms=N, hidden=(8,)) for _ in range(2)]
    with torch.no_grad():
        members[0].net[-1].bias[-1] = 10.0
    params = TensorDict.from_modules(*[Mod(m, ["observation", CHUNK], ["state_action_value_logits"]) for m in members], as_module=True)
    batch = TensorDict({"observation": torch.randn(8, D)}, [8])
    with torch.no_grad():
        eps = predictor(batch.clone())["noise"]
        chunk = policy(batch.clone().set("noise", eps))[CHUNK]
        probs = [m(batch["observation"], chunk)[..., -1, :].softmax(-1) for m in members]
        logits = noise_critic(batch.clone().set("noise", eps))["noise_value_logits"]
    for how, target in (("min", probs[1]), ("mean", (probs[0] + probs[1]) / 2)):
        distill = NoiseDistillationLoss(noise_critic, critic, policy, predictor, num_atoms=N, gaussian_prob=0.0,
                                        qvalue_params=params, target_ensemble=how, reduction="none")
        out = distill(batch)
        torch.testing.assert_close(out["loss_noise_qvalue"], CategoricalSupport.cross_entropy(logits, target))
    with pytest.raises(ValueError, match="target_ensemble must be one of 'min', 'mean'"):
        NoiseDistillationLoss(noise_critic, critic, policy, predictor, num_atoms=N, target_ensemble="median")


def test_bad_inputs(bimodal_flow):
    policy, critic, predictor, noise_critic = modules(bimodal_flow)
    with pytest.raises(ValueError, match="gaussian_prob"):
        NoiseDistillationLoss(noise_critic, critic, policy, predictor, num_atoms=N, gaussian_prob=1.5)
    with pytest.raises(ValueError, match="beta"):
        SteeringActorLoss(predictor, noise_critic, beta=-1.0)
    wrong = NoiseDistillationLoss(noise_critic, critic, policy, predictor, num_atoms=21)
    with pytest.raises(ValueError, match="logits"):
        wrong(TensorDict({"observation": torch.randn(4, D)}, [4]))
    steer = SteeringActorLoss(predictor, noise_critic, num_atoms=N)
    with pytest.raises(KeyError, match="noise"):
        steer.set_keys(noise="eps")
        steer(TensorDict({"observation": torch.randn(4, D)}, [4]))


def test_steering_rejects_noise_critic_logits_with_an_extra_batch_dim():
    # [B, 1, N] logits would broadcast the [B, 1] value against the [B] penalty into a [B, B] loss
    class ExtraDim(NoiseMLP):
        def forward(self, obs, noise):
            return super().forward(obs, noise).unsqueeze(-2)

    torch.manual_seed(0)
    predictor = Mod(Predictor(), in_keys=["observation"], out_keys=["noise"])
    steer = SteeringActorLoss(predictor, Mod(ExtraDim(N), ["observation", "noise"], ["noise_value_logits"]),
                              num_atoms=N, reduction="none")
    with pytest.raises(ValueError, match=r"noise-critic logits must be \[\*batch, num_atoms\], got \[4, 1, 11\]"):
        steer(TensorDict({"observation": torch.randn(4, D)}, [4]))


class Growing(nn.Module):
    """A noise critic whose value keeps growing with eps_0: only the trust region stops the predictor."""

    def __init__(self):
        super().__init__()
        self.support = CategoricalSupport(num_atoms=N)

    def forward(self, obs, noise):
        y = torch.sigmoid(noise[..., 0, 0])
        return -200.0 * (self.support.atoms - y.unsqueeze(-1)).pow(2)


def train_against_growing(steps=600, **kwargs):
    torch.manual_seed(0)
    predictor = Mod(Predictor(), in_keys=["observation"], out_keys=["noise"])
    steer = SteeringActorLoss(predictor, Mod(Growing(), ["observation", "noise"], ["noise_value_logits"]),
                              num_atoms=N, **kwargs)
    optim = torch.optim.Adam(steer.parameters(), lr=1e-2)
    for _ in range(steps):
        optim.zero_grad()
        out = steer(TensorDict({"observation": torch.randn(128, D)}, [128]))
        out["loss_steering"].backward()
        optim.step()
    with torch.no_grad():
        eps = predictor(TensorDict({"observation": torch.randn(512, D)}, [512]))["noise"]
    return steer, out, eps


def test_noise_scale_sizes_the_norm_region():
    # beta = d s^2 / 2: the predictor goes as far as s-scaled Gaussian exploration typically reaches
    steer, out, eps = train_against_growing(penalty_coef=5.0, noise_scale=0.5)
    assert steer.noise_beta(eps) == pytest.approx(0.5 * H * A * 0.25)
    assert abs(out["half_sq_norm"].item() - 0.5 * H * A * 0.25) < 0.1
    wide, _, wide_eps = train_against_growing(penalty_coef=5.0)  # s = 1: beta = d/2
    assert wide_eps.pow(2).sum((-2, -1)).mean() > 3 * eps.pow(2).sum((-2, -1)).mean()


def test_box_region_bounds_every_dimension():
    steer, out, eps = train_against_growing(penalty_coef=5.0, trust_region="box", noise_scale=0.7)
    assert float(out["beta"]) == pytest.approx(0.7)
    # the pushed dimension sits at the bound (exact penalty: a little beyond at most), the others stay inside
    assert (eps[..., 0, 0] - 0.7).abs().max() < 0.1
    assert eps.abs().max() < 0.8
    assert out["noise_value"] > 0.6
    assert out["abs_max_noise"].item() == pytest.approx(eps.abs().flatten(-2).max(-1).values.mean().item(), abs=0.05)


@pytest.mark.parametrize("trust_region", ["norm", "box"])
def test_trust_region_penalty_by_hand(trust_region):
    torch.manual_seed(0)
    linear = nn.Linear(D, H * A)  # eps = obs: samples on both sides of the bound
    with torch.no_grad():
        linear.weight.copy_(torch.eye(D))
        linear.bias.zero_()
    predictor = Mod(nn.Sequential(linear, nn.Unflatten(-1, (H, A))), ["observation"], ["noise"])
    noise_critic = Mod(NoiseMLP(N), in_keys=["observation", "noise"], out_keys=["noise_value_logits"])
    steer = SteeringActorLoss(predictor, noise_critic, num_atoms=N, penalty_coef=3.0, trust_region=trust_region,
                              noise_scale=0.4, reduction="none")
    batch = TensorDict({"observation": 0.5 * torch.randn(32, D)}, [32])
    before = batch.clone()
    out = steer(batch)
    with torch.no_grad():
        eps = batch["observation"].unflatten(-1, (H, A))
        value = CategoricalSupport(num_atoms=N).mean(noise_critic(batch.clone().set("noise", eps))["noise_value_logits"])
        if trust_region == "box":
            penalty = (eps.abs() - 0.4).clamp_min(0).sum((-2, -1))
        else:
            penalty = (0.5 * eps.pow(2).sum((-2, -1)) - 0.5 * H * A * 0.16).clamp_min(0)
    assert penalty.gt(0).any() and penalty.eq(0).any()  # both sides of the bound are exercised
    torch.testing.assert_close(out["loss_steering"], -value + 3.0 * penalty)
    torch.testing.assert_close(out["noise_penalty"], penalty.mean())
    assert (batch == before).all()
    out["loss_steering"].sum().backward()
    assert linear.weight.grad is not None and all(p.grad is None for p in noise_critic.parameters())


def test_bad_trust_region_options(bimodal_flow):
    _, _, predictor, noise_critic = modules(bimodal_flow)
    with pytest.raises(ValueError, match="trust_region must be one of 'norm', 'box'"):
        SteeringActorLoss(predictor, noise_critic, trust_region="ball")
    with pytest.raises(ValueError, match="noise_scale must be > 0"):
        SteeringActorLoss(predictor, noise_critic, noise_scale=0.0)
    with pytest.raises(ValueError, match="beta is the threshold of trust_region='norm'"):
        SteeringActorLoss(predictor, noise_critic, trust_region="box", beta=1.0)
