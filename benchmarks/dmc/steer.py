"""Row 4: online steering of a weak BC flow policy vs DSRL-style distillation vs TD3 / SAC from scratch.

Every agent gets the same number of environment steps (``Budget.steer_frames``), collected by a
TorchRL ``Collector`` from :class:`SuiteEnv` (the suite task as a TorchRL env, the benchmark's sparse
terminal success reward), with the same update-to-data ratio; each is evaluated deterministically
(the evaluation episodes of rows 2-3) at ``Budget.steer_evals`` evenly spaced points, step 0 included.

* ``grrl``: the library's steering agent on the row-2 BC flow policy (frozen):
  :class:`~torchrl_grrl.deploy.SteeredFlowPolicy` (zero-initialised noise predictor, exploration in
  noise space) in a :class:`~torchrl_grrl.deploy.RecedingHorizonExecutor`;
  :func:`~torchrl_grrl.deploy.make_steering_losses` (the action critic starts from row 1's
  distributional critic, trained here on the same data; the noise critic distilled from it with half
  of its noise from ``N(0, I)``, the hinge norm penalty) updated by
  :class:`~torchrl_grrl.deploy.SteeringUpdater`.
* ``dsrl``: the same agent with the distillation noise from ``N(0, I)`` only (``gaussian_prob=1``).
* ``td3`` / ``sac``: TorchRL's ``TD3Loss`` / ``SACLoss`` on per-step actions, fresh MLPs.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import Bounded, Categorical, Composite, LazyTensorStorage, SliceSampler, TensorDictReplayBuffer, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.transforms import ActionChunkTransform, InitTracker, TransformedEnv
from torchrl.objectives import SoftUpdate

from torchrl_grrl.data import MarkSliceEnds
from torchrl_grrl.deploy import RecedingHorizonExecutor
from torchrl_grrl.deploy.steering import make_steering_losses, SteeredFlowPolicy, SteeringUpdater
from torchrl_grrl.objectives import load_trained_qvalue
from torchrl_grrl.value import CategoricalSupport

from benchmarks.dmc.tasks import flat_obs, make_env, reseed_env, TaskSpec

__all__ = ["SuiteEnv", "STEER_AGENTS", "GAUSSIAN_PROB", "make_steering_agent", "row_steer"]

STEER_AGENTS = ("grrl", "dsrl", "td3", "sac")
STATE = ("observation", "state")


class SuiteEnv(EnvBase):
    """A benchmark task as a TorchRL env: ``("observation", "state")`` (the flattened suite observation),
    ``("observation", "privileged")`` (zeros; the flow model's slot), ``("observation", "last_action")``;
    reward 1 and ``terminated`` at the first step where the success predicate holds, ``truncated`` at
    ``max_steps``. Episode ``k`` after construction uses suite seed ``seed + k`` (reset states that
    already succeed are redrawn, like the evaluation)."""

    def __init__(self, spec: TaskSpec, seed: int):
        super().__init__(batch_size=torch.Size([]))
        self.task_spec, self._seed, self._episodes = spec, int(seed), 0
        self._env = make_env(spec, self._seed)
        ts = self._env.reset()
        dim = flat_obs(ts.observation).shape[0]
        act = self._env.action_spec()
        self.action_dim = int(act.shape[0])
        self.observation_spec = Composite(observation=Composite(
            state=Unbounded((dim,)), privileged=Unbounded((1,)), last_action=Unbounded((self.action_dim,))))
        self.action_spec = Bounded(-torch.ones(self.action_dim), torch.ones(self.action_dim), (self.action_dim,))
        self.reward_spec = Unbounded((1,))
        flag = Categorical(2, (1,), dtype=torch.bool)
        self.done_spec = Composite(done=flag.clone(), terminated=flag.clone(), truncated=flag.clone())

    def _obs(self, ts, last) -> TensorDict:
        return TensorDict({"state": torch.from_numpy(flat_obs(ts.observation)), "privileged": torch.zeros(1),
                           "last_action": torch.as_tensor(last, dtype=torch.float32)}, [])

    def _reset(self, tensordict=None):
        reseed_env(self._env, self._seed + self._episodes)  # as a fresh make_env, without recompiling
        self._episodes += 1
        ts = self._env.reset()
        while self.task_spec.success(self._env.physics):
            ts = self._env.reset()
        self._t = 0
        false = torch.zeros(1, dtype=torch.bool)
        return TensorDict({"observation": self._obs(ts, np.zeros(self.action_dim)), "done": false.clone(),
                           "terminated": false.clone(), "truncated": false.clone()}, [])

    def _step(self, tensordict):
        a = tensordict["action"].clamp(-1, 1).detach().numpy().astype(np.float64)
        ts = self._env.step(a)
        self._t += 1
        success = bool(self.task_spec.success(self._env.physics))
        truncated = self._t >= self.task_spec.max_steps and not success
        return TensorDict({"observation": self._obs(ts, a), "reward": torch.tensor([float(success)]),
                           "done": torch.tensor([success or truncated]), "terminated": torch.tensor([success]),
                           "truncated": torch.tensor([truncated])}, [])

    def _set_seed(self, seed):
        if seed is not None:
            self._seed, self._episodes = int(seed), 0
        return seed


STEER_SEED = 20_000_033  # online episodes share no seed with a demonstration or an evaluation


def _collector(env, policy, frames_per_batch: int, total: int):
    from torchrl.collectors import Collector

    return Collector(env, policy, frames_per_batch=frames_per_batch, total_frames=total)


def _checkpoints(total: int, evals: int, frames_per_batch: int) -> list[int]:
    """``evals`` points from 0 to ``total`` on the collector's batch grid."""
    pts = np.linspace(0, total, max(2, evals))
    return sorted({int(round(p / frames_per_batch)) * frames_per_batch for p in pts})


def _run_online(policy, collector, agent_update, evaluate_now, budget, explore_step=None, start=None) -> list[list]:
    """Collect ``budget.steer_frames`` frames; after each batch, ``agent_update(batch, frames)``; the
    success curve ``[[frames, success], ...]`` from ``evaluate_now()`` at the checkpoints (at step 0
    ``start`` where the caller already evaluated the same deterministic policy)."""
    points = _checkpoints(budget.steer_frames, budget.steer_evals, budget.steer_batch)
    curve = [[0, evaluate_now() if start is None else start]]
    frames = 0
    for batch in collector:
        frames += batch.numel()
        if explore_step is not None:
            explore_step(batch.numel())
        agent_update(batch, frames)
        if frames in points[1:]:
            curve.append([frames, evaluate_now()])
        if frames >= budget.steer_frames:
            break
    collector.shutdown()
    return curve


GAUSSIAN_PROB = {"grrl": 0.5, "dsrl": 1.0}  # the distillation's share of N(0, I) noise per steering agent


def make_steering_agent(spec, budget, bc_model, qvalue_network, agent: str):
    """``(steered policy, (Q_φ loss, Q_φ' loss, π_θ' loss), updater, executor)`` of steering agent
    ``agent`` (``"grrl"`` or ``"dsrl"``) on ``bc_model``'s frozen flow, its action critic a copy of
    the trained ``qvalue_network``."""
    H, A = bc_model.chunk_len, bc_model.action_dim
    flow = bc_model.policy()
    predictor = bc_model.noise_predictor_network()
    steered = SteeredFlowPolicy(predictor, flow, horizon=H, action_dim=A, sigma_init=1.0, sigma_end=0.3,
                                annealing_num_steps=budget.steer_frames)
    losses = make_steering_losses(flow_policy=flow, noise_predictor=predictor,
                                  noise_critic=bc_model.noise_critic_network(), qvalue_network=qvalue_network,
                                  gamma=spec.gamma, support=CategoricalSupport(num_atoms=bc_model.num_atoms),
                                  gaussian_prob=GAUSSIAN_PROB[agent])
    updater = SteeringUpdater(*losses, lr=3e-4, tau=0.005)
    executor = RecedingHorizonExecutor(steered, horizon=H, action_dim=A, execute_steps=budget.execute)
    return steered, losses, updater, executor


def _steer_agent(spec, budget, seed, bc_model, critic_loss, critic_model, agent, progress, bc_success=None):
    from benchmarks.dmc.rows import evaluate

    H = bc_model.chunk_len
    qnet = load_trained_qvalue(critic_loss, critic_model.qvalue_network(0))
    steered, losses, updater, executor = make_steering_agent(spec, budget, bc_model, qnet, agent)
    predictor, flow = steered.module[-3], steered.module[-1]
    env = TransformedEnv(SuiteEnv(spec, STEER_SEED + 1000 * seed), InitTracker())
    collector = _collector(env, executor, budget.steer_batch, budget.steer_frames)
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(budget.steer_frames),
        sampler=SliceSampler(slice_len=budget.slice_len, traj_key=("collector", "traj_ids"),
                             output_layout="batch_time", strict_length=False, span=True),
        batch_size=budget.batch_slices * budget.slice_len)
    prepare = TensorDictSequential(MarkSliceEnds(), ActionChunkTransform(H))
    keep = ["observation", "action", "noise", "is_init", ("collector", "traj_ids"), ("next", "observation"),
            ("next", "reward"), ("next", "done"), ("next", "terminated"), ("next", "truncated")]
    steering = losses[2]

    def update(batch, frames):
        rb.extend(batch.reshape(-1).select(*keep, strict=False))
        n = int(round(budget.steer_utd * batch.numel())) if frames > budget.steer_start else 0
        for _ in range(n):
            updater.step(prepare(rb.sample()))
            if progress is not None:
                progress.update(1)

    def evaluate_now():
        with steering.noise_predictor_params.to_module(predictor):
            policy = TensorDictSequential(predictor, flow)
            return evaluate(spec, bc_model, episodes=budget.eval_episodes, execute=budget.execute, seed=seed,
                            policy=policy)

    # before any update the predictor (zero-initialised last layer) outputs ε = 0 exactly: its deterministic
    # policy is the BC flow at ε = 0, whose success the caller measured on the same episodes
    return _run_online(steered, collector, update, evaluate_now, budget, explore_step=steered.step, start=bc_success)


def _action_agent(spec, budget, seed, kind: str, progress):
    """TorchRL TD3 / SAC from scratch on per-step actions (TorchRL's modules, losses, collector, buffer)."""
    from torchrl.modules import (Actor, AdditiveGaussianModule, MLP, ProbabilisticActor, TanhNormal,
                                 ValueOperator)
    from torchrl.modules.distributions import NormalParamExtractor
    from torchrl.objectives import SACLoss, TD3Loss

    from benchmarks.dmc.rows import _evaluate_actor

    torch.manual_seed(seed)
    env = TransformedEnv(SuiteEnv(spec, STEER_SEED + 1000 * seed), InitTracker())
    A = env.base_env.action_dim
    D = env.observation_spec["observation", "state"].shape[-1]
    spec_a = env.action_spec
    hidden = [budget.hidden] * 2

    class _Q(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.net = MLP(in_features=D + A, out_features=1, num_cells=hidden, activation_class=torch.nn.ReLU)

        def forward(self, obs, act):
            return self.net(torch.cat([obs, act], -1))

    qvalue = ValueOperator(_Q(), in_keys=[STATE, "action"])
    if kind == "td3":
        actor = Actor(torch.nn.Sequential(MLP(in_features=D, out_features=A, num_cells=hidden,
                                              activation_class=torch.nn.ReLU), torch.nn.Tanh()),
                      in_keys=[STATE], spec=spec_a)
        explore = TensorDictSequential(actor, AdditiveGaussianModule(spec_a, sigma_init=0.2, sigma_end=0.2))
        loss = TD3Loss(actor, qvalue, action_spec=spec_a)
        deterministic = actor
    else:
        net = torch.nn.Sequential(MLP(in_features=D, out_features=2 * A, num_cells=hidden,
                                      activation_class=torch.nn.ReLU), NormalParamExtractor())
        actor = ProbabilisticActor(TensorDictModule(net, [STATE], ["loc", "scale"]), in_keys=["loc", "scale"],
                                   spec=spec_a, distribution_class=TanhNormal,
                                   distribution_kwargs={"low": -1.0, "high": 1.0}, return_log_prob=False)
        explore = actor
        loss = SACLoss(actor, qvalue, action_spec=spec_a)
        deterministic = actor
    loss.make_value_estimator(gamma=spec.gamma)
    updater = SoftUpdate(loss, tau=0.005)
    optim = torch.optim.Adam(loss.parameters(), lr=3e-4)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(budget.steer_frames),
                                batch_size=budget.batch_slices * budget.slice_len)
    collector = _collector(env, explore, budget.steer_batch, budget.steer_frames)
    keep = ["observation", "action", ("next", "observation"), ("next", "reward"), ("next", "done"),
            ("next", "terminated"), ("next", "truncated")]
    state = {"updates": 0}

    def update(batch, frames):
        rb.extend(batch.reshape(-1).select(*keep))
        n = int(round(budget.steer_utd * batch.numel())) if frames > budget.steer_start else 0
        for _ in range(n):
            values = loss(rb.sample())
            total = sum(v for k, v in values.items() if k.startswith("loss_")
                        and (kind == "sac" or k != "loss_actor" or state["updates"] % 2 == 0))
            optim.zero_grad(set_to_none=True)
            total.backward()
            optim.step()
            updater.step()
            state["updates"] += 1
            if progress is not None:
                progress.update(1)

    def evaluate_now():
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return _evaluate_actor(spec, deterministic, "action", episodes=budget.eval_episodes, seed=seed,
                                   obs_key=STATE)

    return _run_online(explore, collector, update, evaluate_now, budget,
                       explore_step=(explore[-1].step if kind == "td3" else None))


def row_steer(spec: TaskSpec, budget, seed: int, root: Path, progress=None, critic: str = "paper") -> dict:
    """Row 4 on one seed: the success curves (``[[env steps, success], ...]``) of the four agents from
    equal env-step budgets, the weak BC policy's success (their common start for ``grrl`` / ``dsrl``)
    and each agent's final success. The steering agents' action critic starts from a distributional
    critic trained offline under ``CRITIC_CONFIGS[critic]``."""
    from benchmarks.dmc.rows import _teleop_rows, _train_bc, dataset_for, distributional_critic, evaluate

    ds = dataset_for(spec, budget, seed, root)
    torch.manual_seed(seed)
    bc = _train_bc(spec, ds, budget, _teleop_rows(ds), mirror=False, seed=seed, progress=progress)
    out = {"bc_success": evaluate(spec, bc, episodes=budget.eval_episodes, execute=budget.execute, seed=seed),
           "curves": {}, "final": {}, "wall_s": {}, "frames": budget.steer_frames}
    critic_loss, critic_model = distributional_critic(spec, ds, budget, seed, root, progress, critic=critic)
    for agent in STEER_AGENTS:
        t0 = time.time()
        torch.manual_seed(seed)
        if agent in ("grrl", "dsrl"):
            bc_copy = type(bc).from_checkpoint_init(bc.checkpoint_init())
            bc_copy.load_state_dict(bc.state_dict())  # each steering agent gets a fresh predictor and critic
            curve = _steer_agent(spec, budget, seed, bc_copy, critic_loss, critic_model, agent, progress,
                                 bc_success=out["bc_success"])
        else:
            curve = _action_agent(spec, budget, seed, agent, progress)
        out["curves"][agent], out["final"][agent] = curve, curve[-1][1]
        out["wall_s"][agent] = time.time() - t0
    out["grrl_minus_bc"] = out["final"]["grrl"] - out["bc_success"]
    out["critic"] = critic
    return out
