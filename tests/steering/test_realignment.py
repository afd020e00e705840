"""Critic re-alignment (paper Sec. 4): critics trained on rollouts with the backbone frozen."""
import torch
from tensordict import NonTensorStack, TensorDict

from torchrl_grrl.deploy import SteeringUpdater, make_steering_losses
from torchrl_grrl.modules import GRRLConfig, GRRLModel, WordTokenizer
from torchrl_grrl.value import CategoricalSupport

TEXT = ["thread the left end", "thread the right end"]


def rollout_slices(cfg, batch=4, steps=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    H, A, S = cfg.chunk_len, cfg.action_dim, cfg.state_dim
    states = torch.randn(batch, steps + 1, S, generator=g)
    actions = torch.rand(batch, steps, A, generator=g) * 2 - 1
    index = torch.arange(steps)[:, None] + torch.arange(H)
    done = torch.zeros(batch, steps, 1, dtype=torch.bool)
    done[:, -1] = True
    reward = torch.zeros(batch, steps, 1)
    reward[::2, -1] = 1.0
    text = NonTensorStack(*[NonTensorStack(*[TEXT[b % 2]] * steps) for b in range(batch)])
    return TensorDict(
        {
            "observation": {"state": states[:, :steps]},
            "language_instruction": text,
            "action": actions,
            "vla_action": {"chunk": actions[:, index.clamp_max(steps - 1)]},
            "action_is_pad": (index >= steps).expand(batch, steps, H).clone(),
            "next": {"observation": {"state": states[:, 1:]}, "reward": reward, "terminated": done, "done": done.clone()},
        },
        [batch, steps],
    )


def snapshot(params):
    return [p.detach().clone() for p in params]


def changed(before, params):
    return any(not torch.equal(b, p) for b, p in zip(before, params))


def small_agent():
    """``(cfg, model, updater)``: a tiny GR-RL model with its backbone frozen and a steering updater over it."""
    torch.manual_seed(0)
    cfg = GRRLConfig(state_dim=6, action_dim=3, chunk_len=4, cameras=(), d_model=32, num_atoms=11, max_instruction_len=8)
    model = GRRLModel(cfg, WordTokenizer.build(TEXT, max_len=8)).freeze_backbone()
    losses = make_steering_losses(
        flow_policy=model.policy(num_steps=3),
        noise_predictor=model.noise_predictor_network(),
        noise_critic=model.noise_critic_network(),
        qvalue_network=model.qvalue_networks(),
        support=CategoricalSupport(num_atoms=cfg.num_atoms),
        gamma=0.9,
    )
    return cfg, model, SteeringUpdater(*losses, lr=1e-2)


def test_realignment_trains_critic_heads_with_the_backbone_frozen():
    cfg, model, updater = small_agent()
    backbone = list(model.backbone.parameters())
    predictor = list(model.noise_predictor.parameters())
    flow = list(model.action_expert.parameters())
    heads = list(updater.critic_params)
    noise_critic = list(model.noise_critic.parameters())
    before = {name: snapshot(p) for name, p in
              dict(backbone=backbone, predictor=predictor, flow=flow, heads=heads, noise_critic=noise_critic).items()}
    assert all(not p.requires_grad for p in backbone)
    batch = rollout_slices(cfg)
    first = updater.step(batch, update_actor=False)
    for _ in range(5):
        last = updater.step(batch, update_actor=False)
    assert not changed(before["backbone"], backbone)
    assert not changed(before["predictor"], predictor) and not changed(before["flow"], flow)
    assert changed(before["heads"], heads) and changed(before["noise_critic"], noise_critic)
    assert last["loss_qvalue"] < first["loss_qvalue"]
    assert "loss_steering" not in last.keys()
    # then the online phase also moves the predictor, and still not the backbone
    updater.step(batch)
    assert changed(before["predictor"], predictor) and not changed(before["backbone"], backbone)


def test_realignment_lowers_the_critic_loss_on_held_out_rollouts():
    """The re-alignment check of the warm-up: rollouts the updates never saw get a lower critic loss."""
    cfg, model, updater = small_agent()
    train = [rollout_slices(cfg, batch=8, seed=s) for s in range(4)]
    heldout = [rollout_slices(cfg, batch=8, seed=100 + s) for s in range(2)]
    heads = [p.detach().clone() for p in updater.critic_params]
    before = updater.critic_loss(heldout)
    assert updater.critic_loss(heldout) == before  # a measurement: deterministic, and nothing moves
    assert all(torch.equal(h, p) for h, p in zip(heads, updater.critic_params))
    for i in range(30):
        updater.step(train[i % len(train)], update_actor=False)
    after = updater.critic_loss(heldout)
    assert after < 0.9 * before, (before, after)
    import pytest

    with pytest.raises(ValueError, match="no batches"):
        updater.critic_loss([])


def with_return(batch, gamma):
    from torchrl_grrl.data import discounted_return

    ret = torch.stack([discounted_return(batch["next", "reward"][b].reshape(-1), batch["next", "done"][b].reshape(-1), gamma)
                       for b in range(batch.shape[0])])
    return batch.set("return_to_go", ret)


def test_monte_carlo_realignment_fits_the_rollouts_own_return():
    """``critic_target="return"``: the critic regresses on each rollout's discounted return; the check against
    that fixed target goes down on held-out rollouts, and measuring it moves nothing."""
    import pytest

    cfg, model, updater = small_agent()
    train = [with_return(rollout_slices(cfg, batch=8, seed=s), 0.9) for s in range(4)]
    heldout = [with_return(rollout_slices(cfg, batch=8, seed=100 + s), 0.9) for s in range(2)]
    heads = [p.detach().clone() for p in updater.critic_params]
    before = updater.critic_return_error(heldout)
    assert all(torch.equal(h, p) for h, p in zip(heads, updater.critic_params))
    assert 0 <= before["value_mae"] <= 1
    for i in range(40):
        metrics = updater.step(train[i % len(train)], update_actor=False, critic_target="return")
    after = updater.critic_return_error(heldout)
    assert after["loss"] < 0.9 * before["loss"] and after["value_mae"] < before["value_mae"], (before, after)
    # the regression target is the return itself: half the rollouts succeed at their last step
    assert float(metrics["target_mean"]) == pytest.approx(float(torch.cat([b["return_to_go"] for b in train]).mean()), abs=0.2)
    with pytest.raises(ValueError, match="critic_target must be 'td' or 'return'"):
        updater.step(train[0], critic_target="mc")
    with pytest.raises(ValueError, match="no batches"):
        updater.critic_return_error([])
    with pytest.raises(KeyError, match="return_to_go"):
        updater.critic_return_error([rollout_slices(cfg)])
