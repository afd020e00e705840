"""Latent-noise steering lifts a weak, bimodal BC flow policy on a sparse-reward task.

The task (``SideReach``): a point starts at 0 and must end beyond 0.9 on the side
given by ``g = ±1`` in its observation; 8 steps of ``x += 0.3 a``; reward 1 at the
end on success. The "teleoperator" goes the wrong way half of the time, so a BC
flow policy is bimodal and succeeds about half of the time with N(0, I) noise.
Online steering (noise predictor + distilled noise critic + categorical TD3 on the
executed actions, receding-horizon execution through the trajectory optimiser,
collected by a TorchRL Collector) must raise the success rate by a clear margin.
"""
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule as Mod
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import Bounded, Composite, LazyTensorStorage, SliceSampler, TensorDictReplayBuffer, Unbounded
from torchrl.envs import EnvBase, InitTracker, TransformedEnv
from torchrl.envs.transforms import ActionChunkTransform
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_grrl.deploy import RecedingHorizonExecutor, TrajectoryOptimizer
from torchrl_grrl.deploy.steering import SteeredFlowPolicy, SteeringSchedule, SteeringUpdater, make_steering_losses
from torchrl_grrl.modules.mlp_chunk import MLPChunkCritic, MLPChunkFlow
from torchrl_grrl.objectives import FlowMatchingChunkLoss
from torchrl_grrl.value import CategoricalSupport

from steering_helpers import LastHead

STEPS, H, A, OBS = 8, 4, 1, 3
CHUNK = ("vla_action", "chunk")


class SideReach(EnvBase):
    """Batched: x in R, goal side g = ±1, observation [x, g, t / STEPS]."""

    def __init__(self, num_envs, seed=0):
        super().__init__(batch_size=torch.Size([num_envs]))
        self.observation_spec = Composite(observation=Unbounded((num_envs, OBS)), shape=(num_envs,))
        self.action_spec = Bounded(-1.0, 1.0, (num_envs, A))
        self.reward_spec = Unbounded((num_envs, 1))
        self._set_seed(seed)
        self.x = torch.zeros(num_envs)
        self.g = torch.ones(num_envs)
        self.t = torch.zeros(num_envs)

    def _obs(self):
        return torch.stack([self.x, self.g, self.t / STEPS], -1)

    def _reset(self, tensordict=None):
        reset = torch.ones(self.batch_size, dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            reset = tensordict["_reset"].reshape(-1)
        n = int(reset.sum())
        self.x = torch.where(reset, torch.zeros_like(self.x), self.x)
        g = torch.randint(0, 2, (n,), generator=self.rng).float() * 2 - 1
        self.g = self.g.clone()
        self.g[reset] = g
        self.t = torch.where(reset, torch.zeros_like(self.t), self.t)
        zeros = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict(observation=self._obs(), done=zeros, terminated=zeros.clone(), batch_size=self.batch_size)

    def _step(self, tensordict):
        a = tensordict["action"].reshape(-1).clamp(-1, 1)
        self.x = self.x + 0.3 * a
        self.t = self.t + 1
        done = (self.t >= STEPS).unsqueeze(-1)
        reward = (done.squeeze(-1) & (self.x * self.g > 0.9)).float().unsqueeze(-1)
        return TensorDict(observation=self._obs(), reward=reward, done=done, terminated=done.clone(),
                          batch_size=self.batch_size)

    def _set_seed(self, seed):
        self.rng = torch.Generator().manual_seed(int(seed) if seed is not None else 0)


def train_weak_bc_flow(seed):
    """BC on demos that head to the goal or away from it with equal probability."""
    g = torch.Generator().manual_seed(seed)
    n = 1024
    side = torch.randint(0, 2, (n,), generator=g).float() * 2 - 1
    wrong = torch.where(torch.rand(n, generator=g) < 0.5, -1.0, 1.0)
    t = torch.randint(0, STEPS, (n,), generator=g).float()
    x = side * wrong * 0.3 * 0.8 * t  # on-distribution positions
    obs = torch.stack([x, side, t / STEPS], -1)
    chunk = (0.8 * side * wrong).view(n, 1, 1).expand(n, H, A) + 0.05 * torch.randn(n, H, A, generator=g)
    flow = MLPChunkFlow(OBS, A, H, hidden=(64, 64))
    bc = FlowMatchingChunkLoss(Mod(flow, ["observation", ("flow", "noisy_chunk"), ("flow", "time")],
                                   [("flow", "velocity")], method="velocity"))
    optim = torch.optim.Adam(bc.parameters(), lr=3e-3)
    data = TensorDict({"observation": obs, "vla_action": {"chunk": chunk.clamp(-1, 1)}}, [n])
    for _ in range(600):
        optim.zero_grad()
        bc(data[torch.randint(0, n, (256,), generator=g)])["loss_flow"].backward()
        optim.step()
    return flow


@torch.no_grad()
def success_rate(executor, episodes=256, seed=123):
    env = TransformedEnv(SideReach(episodes, seed=seed), InitTracker())
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(STEPS, executor, break_when_any_done=False)
    return rollout["next", "reward"].sum(-2).mean().item()


def run_steering(seed, rounds=10):
    torch.manual_seed(seed)
    flow = Mod(train_weak_bc_flow(seed), ["observation", "noise"], [CHUNK])

    class Predictor(nn.Module):
        def __init__(self):
            super().__init__()
            self.net = nn.Sequential(nn.Linear(OBS, 64), nn.SiLU(), nn.Linear(64, H * A))
            nn.init.zeros_(self.net[-1].weight)
            nn.init.zeros_(self.net[-1].bias)

        def forward(self, obs):
            return self.net(obs).unflatten(-1, (H, A))

    class NoiseCritic(nn.Module):
        def __init__(self):
            super().__init__()
            self.net = nn.Sequential(nn.Linear(OBS + H * A, 128), nn.SiLU(), nn.Linear(128, 128), nn.SiLU(), nn.Linear(128, 51))

        def forward(self, obs, noise):
            return self.net(torch.cat([obs, noise.flatten(-2)], -1))

    predictor = Mod(Predictor(), ["observation"], ["noise"])
    noise_critic = Mod(NoiseCritic(), ["observation", "noise"], ["noise_value_logits"])
    critic = Mod(MLPChunkCritic(OBS, A, H, hidden=(128, 128)), ["observation", CHUNK], ["state_action_value_logits"])
    policy = SteeredFlowPolicy(predictor, flow, horizon=H, action_dim=A, sigma_init=1.0, sigma_end=0.5,
                               annealing_num_steps=rounds * 12 * STEPS)
    optimizer = TrajectoryOptimizer(H, A, jerk_weight=0.1, low=-1.0, high=1.0)
    executor = RecedingHorizonExecutor(policy, horizon=H, action_dim=A, execute_steps=2, optimizer=optimizer)
    frozen_rate = success_rate(RecedingHorizonExecutor(flow, horizon=H, action_dim=A, execute_steps=2,
                                                       optimizer=optimizer), seed=seed + 100)

    losses = make_steering_losses(flow_policy=flow, noise_predictor=predictor, noise_critic=noise_critic,
                                  qvalue_network=critic, gamma=0.97, support=CategoricalSupport())
    updater = SteeringUpdater(*losses, lr=1e-3, tau=0.02)
    schedule = SteeringSchedule(episodes_per_round=12, updates_per_round=50)
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(20_000),
        sampler=SliceSampler(slice_len=STEPS, traj_key=("collector", "traj_ids"), output_layout="batch_time"),
        transform=ActionChunkTransform(H),  # chunks of the *executed* actions
        batch_size=32 * STEPS,
    )
    env = TransformedEnv(SideReach(12, seed=seed), InitTracker())
    collector = Collector(env, executor, frames_per_batch=12 * STEPS, total_frames=(rounds + 2) * 12 * STEPS)
    episodes, rounds_done = 0, 0
    for i, batch in enumerate(collector):
        buffer.extend(batch.reshape(-1))
        episodes += int(batch["next", "done"].sum())
        policy.step(batch.numel())
        for _ in range(schedule.rounds_due(episodes, rounds_done)):
            # the first two rounds only align the critics with the offline policy's rollouts
            updater.round(buffer.sample, schedule.updates_per_round, update_actor=rounds_done >= 2)
            rounds_done += 1
    collector.shutdown()
    steered_rate = success_rate(executor, seed=seed + 100)
    with torch.no_grad():
        eps = predictor(TensorDict(observation=SideReach(256, seed=seed)._reset()["observation"], batch_size=[256]))["noise"]
    return frozen_rate, steered_rate, 0.5 * eps.pow(2).sum((-2, -1)), losses[2].noise_beta(eps)


def test_steering_agent_policy_records_noise_and_chunks():
    torch.manual_seed(0)
    flow = Mod(MLPChunkFlow(OBS, A, H, hidden=(16,)), ["observation", "noise"], [CHUNK])
    predictor = Mod(nn.Sequential(nn.Linear(OBS, H * A), nn.Unflatten(-1, (H, A))), ["observation"], ["noise"])
    policy = SteeredFlowPolicy(predictor, flow, horizon=H, action_dim=A)
    assert not any(p.requires_grad for p in flow.parameters())
    executor = RecedingHorizonExecutor(policy, horizon=H, action_dim=A, execute_steps=2)
    env = TransformedEnv(SideReach(3), InitTracker())
    collector = Collector(env, executor, frames_per_batch=3 * STEPS, total_frames=3 * STEPS)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch["noise"].shape == (3, STEPS, H, A)
    assert batch["vla_action", "raw_chunk"].shape == (3, STEPS, H, A)
    assert batch["vla_action", "executed_chunk"].shape == (3, STEPS, H, A)
    steps = batch["vla_action", "chunk_step"].squeeze(-1)
    executed = batch["vla_action", "executed_chunk"].gather(2, steps.view(3, STEPS, 1, 1).expand(3, STEPS, 1, A)).squeeze(2)
    torch.testing.assert_close(executed, batch["action"])
    # in deterministic mode the noise is the predictor's; in exploration mode it is perturbed
    td = TensorDict(observation=torch.randn(4, OBS), batch_size=[4])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        torch.testing.assert_close(policy(td.clone())["noise"], predictor(td.clone())["noise"])
    with set_exploration_type(ExplorationType.RANDOM):
        assert not torch.allclose(policy(td.clone())["noise"], predictor(td.clone())["noise"])


def test_schedule():
    schedule = SteeringSchedule(episodes_per_round=12, updates_per_round=50)
    assert schedule.rounds_due(11, 0) == 0 and schedule.rounds_due(25, 1) == 1 and schedule.rounds_due(36, 0) == 3
    assert schedule.update_to_data == pytest.approx(50 / 12)
    with pytest.raises(ValueError, match="episodes_per_round"):
        SteeringSchedule(episodes_per_round=0)


@pytest.mark.parametrize("seed", [0, pytest.param(1, marks=pytest.mark.slow), pytest.param(2, marks=pytest.mark.slow)])
def test_steering_raises_success_over_the_frozen_policy(seed):
    frozen, steered, half_sq, beta = run_steering(seed)
    assert 0.25 < frozen < 0.75, frozen  # the frozen BC policy is genuinely weak (bimodal)
    assert steered > frozen + 0.25, (frozen, steered)
    assert (half_sq <= beta + 0.5).float().mean() > 0.95


def test_updater_state_round_trips_for_a_resume():
    """SteeringUpdater.state_dict / load_state_dict carry the losses (weights, targets), the optimisers and the
    update count: a fresh updater that loads them continues where the first one stopped."""
    from torchrl_grrl.modules.mlp_chunk import MLPChunkActor

    def build(seed):
        torch.manual_seed(seed)
        flow = Mod(MLPChunkFlow(OBS, A, H, hidden=(8,)), ["observation", "noise"], [CHUNK])
        predictor = Mod(MLPChunkActor(OBS, A, H, hidden=(8,), bounded=False), ["observation"], ["noise"])
        noise_critic = Mod(LastHead(MLPChunkCritic(OBS, A, H, hidden=(8,))), ["observation", "noise"],
                           ["noise_value_logits"])
        critic = Mod(MLPChunkCritic(OBS, A, H, hidden=(8,)), ["observation", CHUNK], ["state_action_value_logits"])
        losses = make_steering_losses(flow_policy=flow, noise_predictor=predictor, noise_critic=noise_critic,
                                      qvalue_network=critic, gamma=0.9, support=CategoricalSupport())
        return SteeringUpdater(*losses, lr=1e-3, tau=0.1)

    first = build(0)
    with torch.no_grad():
        for loss in (first.qvalue_loss, first.distillation, first.steering):
            for p in loss.parameters():
                p.add_(0.25)
    first.num_updates = 7
    state = first.state_dict()
    second = build(1)
    second.load_state_dict(state)
    assert second.num_updates == 7
    for a, b in zip(state["losses"], second.state_dict()["losses"]):
        assert a.keys() == b.keys()
        for k in a:
            if a[k].stride() and 0 in a[k].stride():
                continue  # an expanded view of a shared buffer (constant)
            assert torch.equal(a[k], b[k]), k
