"""make_steering_losses keeps the trained critic it is given (issue 19)."""
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule as Mod
from torch import nn

from torchrl_grrl.deploy import make_steering_losses
from torchrl_grrl.modules.mlp_chunk import MLPChunkCritic, MLPChunkFlow
from torchrl_grrl.value import CategoricalSupport

OBS, A, H, N = 3, 2, 4, 11
CHUNK = ("vla_action", "chunk")


class Predictor(nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(OBS, H * A)

    def forward(self, obs):
        return self.lin(obs).unflatten(-1, (H, A))


class NoiseCritic(nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(OBS + H * A, N)

    def forward(self, obs, noise):
        return self.lin(torch.cat([obs, noise.flatten(-2)], -1))


def trained_critic(seed):
    torch.manual_seed(seed)
    critic = Mod(MLPChunkCritic(OBS, A, H, num_atoms=N, hidden=(16,)), ["observation", CHUNK], ["state_action_value_logits"])
    with torch.no_grad():  # weights no re-sampling would produce: "trained"
        for p in critic.parameters():
            p.copy_(torch.randn_like(p))
    return critic


def build(qvalue_network, **kwargs):
    torch.manual_seed(0)
    flow = Mod(MLPChunkFlow(OBS, A, H, hidden=(16,)), ["observation", "noise"], [CHUNK])
    predictor = Mod(Predictor(), ["observation"], ["noise"])
    noise_critic = Mod(NoiseCritic(), ["observation", "noise"], ["noise_value_logits"])
    losses = make_steering_losses(flow_policy=flow, noise_predictor=predictor, noise_critic=noise_critic,
                                  qvalue_network=qvalue_network, support=CategoricalSupport(num_atoms=N), **kwargs)
    return losses, flow, predictor


def test_a_single_trained_critic_is_kept_in_every_member_target_and_the_distillation():
    critic = trained_critic(1)
    trained = TensorDict.from_module(critic).clone()
    (qvalue_loss, distill, _), flow, predictor = build(critic, num_qvalue_nets=2)
    assert (qvalue_loss.qvalue_network_params == trained.expand(2)).all()
    assert (qvalue_loss.target_qvalue_network_params == trained.expand(2)).all()
    assert distill.qvalue_params is qvalue_loss.qvalue_network_params
    # the distillation's target is the trained critic's own distribution
    distill.gaussian_prob, distill.reduction = 0.0, "none"
    batch = TensorDict({"observation": torch.randn(6, OBS)}, [6])
    with torch.no_grad():
        noise = predictor(batch.clone())["noise"]
        chunk = flow(batch.clone().set("noise", noise))[CHUNK]
        expected = critic(batch.clone().set(CHUNK, chunk))["state_action_value_logits"][..., -1, :].softmax(-1)
        logits = distill.noise_critic(batch.clone().set("noise", noise))["noise_value_logits"]
    torch.testing.assert_close(distill(batch)["loss_noise_qvalue"], CategoricalSupport.cross_entropy(logits, expected))


def test_a_list_of_trained_critics_keeps_each_members_weights():
    critics = [trained_critic(1), trained_critic(2)]
    (qvalue_loss, distill, _), _, _ = build(critics)
    for e, critic in enumerate(critics):
        assert (qvalue_loss.qvalue_network_params[e] == TensorDict.from_module(critic)).all()
        assert (qvalue_loss.target_qvalue_network_params[e] == TensorDict.from_module(critic)).all()
    assert distill.qvalue_params is qvalue_loss.qvalue_network_params


@pytest.mark.parametrize("bootstrap,how", [("actor", "min"), ("data", "mean")])
def test_bootstrap_and_target_ensemble_reach_both_losses(bootstrap, how):
    (qvalue_loss, distill, _), _, _ = build(trained_critic(1), bootstrap=bootstrap, target_ensemble=how)
    assert qvalue_loss.bootstrap == bootstrap and qvalue_loss.ensemble_init == "copy"
    assert qvalue_loss.target_ensemble == how and distill.target_ensemble == how


def test_the_trust_region_reaches_the_steering_loss():
    (_, _, steering), _, _ = build(trained_critic(1), trust_region="box", noise_scale=0.5, penalty_coef=2.0)
    assert (steering.trust_region, steering.noise_scale, steering.penalty_coef) == ("box", 0.5, 2.0)
    (_, _, steering), _, _ = build(trained_critic(1), noise_scale=0.5)
    assert steering.noise_beta(torch.zeros(H, A)) == pytest.approx(0.5 * H * A * 0.25)


def test_an_encoder_is_frozen_and_run_by_every_loss_on_batches_of_raw_observations():
    """encoder=: the predictor, the flow and the noise critic read its features; the batches carry only the
    observations (the distillation and steering losses got the bare modules and raised KeyError)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parents[1] / "objectives"))
    from loss_fixtures import ACT, OBS, make_slices

    from torchrl_grrl.deploy.steering import SteeredFlowPolicy, SteeringUpdater
    from steering_helpers import LastHead
    from torchrl_grrl.modules.mlp_chunk import MLPChunkActor

    torch.manual_seed(0)
    H, F = 3, 6
    encoder = Mod(nn.Linear(OBS, F), ["observation"], ["feat"])
    flow = Mod(MLPChunkFlow(F, ACT, H, hidden=(8,)), ["feat", "noise"], [CHUNK])
    predictor = Mod(MLPChunkActor(F, ACT, H, hidden=(8,), bounded=False), ["feat"], ["noise"])
    noise_critic = Mod(LastHead(MLPChunkCritic(F, ACT, H, hidden=(8,), num_atoms=11)), ["feat", "noise"],
                       ["noise_value_logits"])
    critic = Mod(MLPChunkCritic(OBS, ACT, H, hidden=(8,), num_atoms=11), ["observation", CHUNK],
                 ["state_action_value_logits"])
    SteeredFlowPolicy(predictor, flow, horizon=H, action_dim=ACT, encoder=encoder)
    assert not any(p.requires_grad for p in encoder.parameters())
    before = [p.clone() for p in encoder.parameters()]
    losses = make_steering_losses(flow_policy=flow, noise_predictor=predictor, noise_critic=noise_critic,
                                  qvalue_network=critic, gamma=0.9, support=CategoricalSupport(num_atoms=11),
                                  encoder=encoder)
    updater = SteeringUpdater(*losses)
    trained = [*updater.predictor_params, *updater.noise_critic_params]
    trained_before = [p.detach().clone() for p in trained]
    metrics = updater.step(make_slices(batch=4, steps=7, horizon=H))
    assert torch.isfinite(metrics["loss_noise_qvalue"]) and torch.isfinite(metrics["loss_steering"])
    assert all(torch.equal(a, b) for a, b in zip(before, encoder.parameters()))  # frozen, in no optimiser
    assert all(p.shape != q.shape or p is not q for p in trained for q in encoder.parameters())
    assert not all(torch.equal(a, b) for a, b in zip(trained_before, trained))  # the predictor and critic learn
