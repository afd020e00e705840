"""End-to-end: the model's TensorDict networks trained by the library's losses (keys only)."""
import pytest
import torch
from grrl_helpers import INSTRUCTIONS, make_model
from tensordict import NonTensorStack, TensorDict

from torchrl_grrl.objectives import (CategoricalTD3BCLoss, FlowMatchingChunkLoss, NoiseDistillationLoss, SteeringActorLoss,
                                     load_trained_qvalue)


def vla_slices(cfg, batch=4, steps=6, seed=0):
    """Random [B, T] slices in the VLA schema and TED layout.

    Actions are a fixed function of the state, so there is something to clone;
    the last step of every slice terminates, with reward 1 on even slices.
    """
    g = torch.Generator().manual_seed(seed)
    H, A, S = cfg.chunk_len, cfg.action_dim, cfg.state_dim
    states = torch.randn(batch, steps + 1, S, generator=g)
    weight = torch.randn(S, A, generator=g)
    actions = torch.tanh(states[:, :steps] @ weight)
    index = torch.arange(steps)[:, None] + torch.arange(H)
    pad = index >= steps
    chunk = actions[:, index.clamp_max(steps - 1)]  # padded steps repeat the last action
    terminated = torch.zeros(batch, steps, 1, dtype=torch.bool)
    terminated[:, -1] = True
    reward = torch.zeros(batch, steps, 1)
    reward[::2, -1] = 1.0

    def obs(s):
        out = {"state": s}
        if cfg.cameras:
            out["image"] = {
                c: torch.randint(0, 256, (*s.shape[:-1], 3, *cfg.image_size), generator=g, dtype=torch.uint8)
                for c in cfg.cameras
            }
        return out

    text = NonTensorStack(*[NonTensorStack(*[INSTRUCTIONS[b % 3]] * steps) for b in range(batch)])
    return TensorDict(
        {
            "observation": obs(states[:, :steps]),
            "language_instruction": text,
            "action": actions,
            "vla_action": {"chunk": chunk},
            "action_is_pad": pad.expand(batch, steps, H).clone(),
            "next": {
                "observation": obs(states[:, 1:]),
                "reward": reward,
                "terminated": terminated,
                "done": terminated.clone(),
                "truncated": torch.zeros_like(terminated),
            },
        },
        batch_size=[batch, steps],
    )


def mean(xs):
    return sum(xs) / len(xs)


@pytest.mark.parametrize(
    "cameras", [(), pytest.param(("head",), marks=pytest.mark.slow)], ids=["state_only", "pixels"]
)
def test_critic_and_flow_policy_train_together(cameras):
    torch.manual_seed(0)
    model = make_model(cameras=cameras, num_atoms=11, backbone_layers=2)
    cfg = model.config
    data = vla_slices(cfg)
    model.fit_normalizers(state=data["observation", "state"], action=data["vla_action", "chunk"], action_mask=~data["action_is_pad"])

    td3 = CategoricalTD3BCLoss(model.actor_network(), model.qvalue_networks(), num_atoms=cfg.num_atoms, gamma=0.9)
    flow = FlowMatchingChunkLoss(model.velocity_network())
    # The shared backbone and the flow expert are the model's own parameters; the
    # critic heads are the TD3 loss's stacked copy (a TorchRL ensemble).
    params = {id(p): p for p in [*model.parameters(), *td3.parameters(), *flow.parameters()] if p.requires_grad}
    optim = torch.optim.Adam(params.values(), lr=3e-3)

    def evaluate():
        # Fixed flow times, noises and smoothing noise: a before/after comparison free of sampling noise.
        with torch.no_grad(), torch.random.fork_rng():
            torch.manual_seed(123)
            q = mean([td3(data)["loss_qvalue"].item() for _ in range(2)])
            f = mean([flow(data)["loss_flow"].item() for _ in range(4)])
        return q, f

    q_before, flow_before = evaluate()
    for _ in range(20):
        out = td3(data)
        out_flow = flow(data)
        loss = out["loss_qvalue"] + out["loss_actor"] + out_flow["loss_flow"]
        optim.zero_grad()
        loss.backward()
        optim.step()
        assert torch.isfinite(out["loss_actor"])
    q_after, flow_after = evaluate()
    # The cross-entropy is bounded below by the targets' entropy, so compare drops, not ratios to 0.
    assert q_after < q_before - 0.3, (q_before, q_after)
    assert flow_after < 0.9 * flow_before, (flow_before, flow_after)

    # The trained critics go back into the model, and so into its checkpoint.
    load_trained_qvalue(td3, model.qvalue_networks())
    for i in range(2):
        torch.testing.assert_close(model.critics[i].head.weight, td3.qvalue_network_params["module", "1", "expert", "head", "weight"][i])


def test_noise_distillation_and_steering_plug_in():
    torch.manual_seed(0)
    model = make_model(cameras=(), num_atoms=11, noise_bound=3.0).freeze_backbone()
    cfg = model.config
    data = vla_slices(cfg).reshape(-1)  # flat batch of states
    td3 = CategoricalTD3BCLoss(model.actor_network(), model.qvalue_networks(), num_atoms=cfg.num_atoms, gamma=0.9)
    distill = NoiseDistillationLoss(
        model.noise_critic_network(),
        model.qvalue_network(),
        model.policy(),
        model.noise_predictor_network(),
        qvalue_params=td3.qvalue_network_params,
        num_atoms=cfg.num_atoms,
    )
    steer = SteeringActorLoss(model.noise_predictor_network(), model.noise_critic_network(), num_atoms=cfg.num_atoms)
    trainable = [*model.noise_critic.parameters(), *model.noise_predictor.parameters()]
    optim = torch.optim.Adam(trainable, lr=1e-2)
    before = {n: p.clone() for n, p in model.named_parameters() if not n.startswith(("noise_critic", "noise_predictor"))}
    losses = []
    for _ in range(10):
        out = distill(data)
        out_steer = steer(data)
        optim.zero_grad()
        (out["loss_noise_qvalue"] + out_steer["loss_steering"]).backward()
        optim.step()
        losses.append(out["loss_noise_qvalue"].item())
        assert torch.isfinite(out_steer["loss_steering"])
    assert mean(losses[-3:]) < mean(losses[:3]), losses
    for n, p in model.named_parameters():
        if n in before:
            assert torch.equal(p, before[n]), n  # backbone, flow and action critics untouched


def test_flow_policy_learns_state_dependent_chunks_in_normalized_space():
    # Actions far from unit scale (mean 5, spread 0.1): the normalised flow learns
    # the state dependence, not just the mean.
    torch.manual_seed(0)
    model = make_model(cameras=(), chunk_len=4, action_dim=3, d_model=48, flow_space="normalized")
    cfg = model.config
    n = 256
    state = torch.randn(n, cfg.state_dim)
    weight = torch.randn(cfg.state_dim, cfg.chunk_len * cfg.action_dim)
    chunk = 5.0 + 0.1 * torch.tanh(state @ weight).reshape(n, cfg.chunk_len, cfg.action_dim)
    data = TensorDict(
        {"observation": {"state": state}, "vla_action": {"chunk": chunk}, "action_is_pad": torch.zeros(n, cfg.chunk_len, dtype=torch.bool)},
        [n],
    )
    data["language_instruction"] = NonTensorStack(*[INSTRUCTIONS[i % 3] for i in range(n)])
    model.fit_normalizers(state=state, action=chunk)
    data = model.chunk_normalizer_module()(data)
    loss = FlowMatchingChunkLoss(model.velocity_network())
    loss.set_keys(action=("vla_action", "normalized_chunk"))
    optim = torch.optim.Adam(model.parameters(), lr=8e-3)
    for _ in range(200):
        batch = data[torch.randint(0, n, (64,))]
        out = loss(batch)
        optim.zero_grad()
        out["loss_flow"].backward()
        optim.step()
    with torch.no_grad():
        sampled = model.policy()(data[:128].clone())["vla_action", "chunk"]
    error = (sampled - chunk[:128]).pow(2).mean()
    variance = chunk.var(0).mean()
    assert error < 0.3 * variance, (error, variance)  # predicting the mean chunk scores 1.0


def test_frozen_backbone_stays_fixed_under_td3_while_heads_train():
    torch.manual_seed(0)
    model = make_model(cameras=(), num_atoms=11).freeze_backbone()
    cfg = model.config
    data = vla_slices(cfg)
    td3 = CategoricalTD3BCLoss(model.actor_network(), model.qvalue_networks(), num_atoms=cfg.num_atoms, gamma=0.9)
    trainable = [p for p in td3.parameters() if p.requires_grad]
    backbone = {n: p.clone() for n, p in model.backbone.named_parameters()}
    heads = td3.qvalue_network_params["module", "1", "expert", "head", "weight"].clone()
    optim = torch.optim.Adam(trainable, lr=1e-2)
    out = td3(data)
    optim.zero_grad()
    (out["loss_qvalue"] + out["loss_actor"]).backward()
    optim.step()
    assert all(torch.equal(p, backbone[n]) for n, p in model.backbone.named_parameters())
    assert not any(p.requires_grad for p in td3.qvalue_network_params["module", "0"].values(True, True))
    assert not torch.equal(td3.qvalue_network_params["module", "1", "expert", "head", "weight"], heads)


@pytest.mark.slow
def test_critic_learns_task_progress():
    # Sparse reward 1 at the end of even slices: the full-chunk head's mean
    # (progress rho) must separate successes from failures near the end.
    from torchrl.objectives import SoftUpdate

    from torchrl_grrl.value import CategoricalSupport

    torch.manual_seed(0)
    model = make_model(cameras=(), num_atoms=11)
    cfg = model.config
    data = vla_slices(cfg, batch=8, steps=8)
    model.fit_normalizers(state=data["observation", "state"], action=data["vla_action", "chunk"], action_mask=~data["action_is_pad"])
    td3 = CategoricalTD3BCLoss(model.actor_network(), model.qvalue_networks(), num_atoms=cfg.num_atoms, gamma=0.9)
    updater = SoftUpdate(td3, tau=0.05)
    params = {id(p): p for p in [*model.parameters(), *td3.parameters()] if p.requires_grad}
    optim = torch.optim.Adam(params.values(), lr=3e-3)
    for _ in range(300):
        out = td3(data)
        optim.zero_grad()
        (out["loss_qvalue"] + out["loss_actor"]).backward()
        optim.step()
        updater.step()
    load_trained_qvalue(td3, model.qvalue_networks())
    with torch.no_grad():
        logits = model.qvalue_network()(data.clone())["state_action_value_logits"]
    progress = CategoricalSupport(num_atoms=cfg.num_atoms).mean(logits[..., -1, :])  # [B, T]
    success, failure = progress[::2, -4:], progress[1::2, -4:]
    assert success.mean() > 0.55 and failure.mean() < 0.2, (success, failure)
    assert (progress[::2].mean(0) > progress[1::2].mean(0) - 0.05).all()


def test_precomputed_cache_gives_the_same_td3_loss():
    # With a frozen backbone the cache can be computed once per batch (root and
    # "next") and the expert-only modules handed to the loss.
    torch.manual_seed(0)
    model = make_model(cameras=("head",), num_atoms=11).freeze_backbone()
    cfg = model.config
    data = vla_slices(cfg)
    full = CategoricalTD3BCLoss(model.actor_network(), model.qvalue_networks(), num_atoms=cfg.num_atoms, gamma=0.9)
    experts = CategoricalTD3BCLoss(
        model.actor_module(), [model.critic_module(i) for i in range(2)], num_atoms=cfg.num_atoms, gamma=0.9
    )
    cached = data.clone()
    with torch.no_grad():
        model.backbone_module()(cached)
        next_td = cached.get("next")
        next_td.set("language_instruction", cached.get("language_instruction"))
        model.backbone_module()(next_td)
    with torch.random.fork_rng():
        torch.manual_seed(5)
        reference = full(data)
    with torch.random.fork_rng():
        torch.manual_seed(5)
        out = experts(cached)
    for key in ("loss_qvalue", "loss_actor"):
        torch.testing.assert_close(out[key], reference[key])
