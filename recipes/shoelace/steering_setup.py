"""The online agent shared by ``warmup`` and ``steer``: steered flow policy, losses, updater, replay.

Pieces, all from the library's public API:

* the best offline flow policy, frozen, behind a fresh noise predictor (zero-initialised: it starts
  as the offline policy) in :class:`torchrl_grrl.deploy.steering.SteeredFlowPolicy`, executed by
  :class:`torchrl_grrl.deploy.RecedingHorizonExecutor` (which records raw chunk, executed actions
  and noise);
* the action critic initialised from the trained progress critic, the noise critic and the
  steering loss from :func:`torchrl_grrl.deploy.steering.make_steering_losses`, updated by
  :class:`torchrl_grrl.deploy.steering.SteeringUpdater`;
* :class:`torchrl_grrl.data.DualReplayBuffer` (off-policy ring warm-started with the offline
  policy's rollouts, on-policy buffer of the two newest policy versions), whose slices go through
  ``ActionChunkTransform`` over the *executed* actions.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from recipes.shoelace.models import load_model
from recipes.shoelace.rollouts import env_facts, make_batched_env, make_executor
from recipes.shoelace.rundir import read_done, run_dir
from recipes.shoelace.training import progress_bar

# what the replay keeps of a rollout step (the rest is executor bookkeeping or per-episode text)
_KEEP = ["observation", "action", "noise", "stage_flags", "failure_code", "is_init", "collector",
         ("next", "observation"), ("next", "reward"), ("next", "done"), ("next", "terminated"),
         ("next", "truncated"), ("next", "stage_flags"), ("next", "failure_code")]


@dataclass
class SteeringAgent:
    facts: dict
    policy_model: object
    critic_model: object
    steered: object
    executor: object
    losses: tuple
    updater: object

    def state_dict(self) -> dict:
        """The updater's state (:meth:`SteeringUpdater.state_dict`) plus the exploration's annealing frames."""
        return {**self.updater.state_dict(), "sigma_steps": int(self.steered_exploration_step())}

    def steered_exploration_step(self) -> int:
        return int(getattr(self, "_frames", 0))

    def step_exploration(self, frames: int) -> None:
        self._frames = self.steered_exploration_step() + int(frames)
        self.steered.step(int(frames))

    def load_state_dict(self, sd: dict) -> None:
        self.updater.load_state_dict(sd)
        frames = int(sd.get("sigma_steps", 0))
        if frames:
            self.step_exploration(frames)


def best_offline_variant(cfg) -> str:
    info = read_done(cfg, "evaluate")
    return info["summary"]["best"]


def build_agent(cfg, *, sigma_init: float, sigma_end: float, annealing_frames: int) -> SteeringAgent:
    from torchrl_grrl.deploy.steering import SteeredFlowPolicy, SteeringUpdater, make_steering_losses
    from torchrl_grrl.value import CategoricalSupport

    facts = env_facts(cfg)
    device = torch.device(cfg.device)
    variant = best_offline_variant(cfg)
    policy_model = load_model(run_dir(cfg) / "train_policy" / variant / "policy_model.pt").to(device)
    critic_model = load_model(run_dir(cfg) / "train_progress" / "critic_model.pt").to(device)
    critic_model.freeze_backbone(True)  # re-alignment and online updates train the critic heads only
    H, A = int(cfg.chunk_len), facts["action_dim"]
    flow = policy_model.policy()
    predictor = policy_model.noise_predictor_network()
    noise_critic = policy_model.noise_critic_network()
    steered = SteeredFlowPolicy(predictor, flow, horizon=H, action_dim=A, sigma_init=sigma_init,
                                sigma_end=sigma_end, annealing_num_steps=max(int(annealing_frames), 1))
    losses = make_steering_losses(flow_policy=flow, noise_predictor=predictor, noise_critic=noise_critic,
                                  qvalue_network=critic_model.qvalue_network(0), gamma=float(cfg.gamma),
                                  support=CategoricalSupport(num_atoms=int(cfg.num_atoms)),
                                  penalty_coef=float(cfg.steer.penalty_coef))
    losses = tuple(l.to(device) for l in losses)
    updater = SteeringUpdater(*losses, lr=float(cfg.steer.lr), tau=float(cfg.steer.tau))
    # the noise critic scores the chunk that ε produces, so the executed actions must be that chunk's:
    # receding execution whatever executor.kind says (an ensemble would execute a blend of chunks)
    executor = make_executor(cfg, steered, facts, kind="receding")
    return SteeringAgent(facts, policy_model, critic_model, steered, executor, losses, updater)


def make_replay(cfg):
    from torchrl.envs.transforms import ActionChunkTransform

    from torchrl_grrl.data import DualReplayBuffer

    return DualReplayBuffer(slice_len=int(cfg.steer.slice_len), off_policy_capacity=int(cfg.steer.off_policy_capacity),
                            on_policy_capacity=int(cfg.steer.on_policy_capacity),
                            transform=ActionChunkTransform(int(cfg.chunk_len)))


def for_replay(batch, *, keep_text: bool = False):
    """A collector batch reduced to what the replay and the losses read (``keep_text``: the instruction too,
    for models that read it)."""
    keep = _KEEP + (["language_instruction"] if keep_text else [])
    present = [k for k in keep if k in batch.keys(True)]
    return batch.select(*present)


def finished_episodes(batch) -> list[dict]:
    """Episodes that ended in a ``[num_envs, T]`` collector batch, in order of completion."""
    from recipes.shoelace.rollouts import STAGE_FLAG_NAMES

    done = batch["next", "done"].squeeze(-1)
    out = []
    idx = torch.nonzero(done)
    order = sorted(idx.tolist(), key=lambda et: (et[1], et[0]))
    for e, t in order:
        flags = batch["next", "stage_flags"][e, t].tolist()
        rec = {n: bool(f) for n, f in zip(STAGE_FLAG_NAMES[:4], flags[:4])}
        rec["success"] = bool(batch["next", "reward"][e, t].item() > 0)
        out.append(rec)
    return out


def make_collector(cfg, agent, *, workers: int, seed: int, steps_per_env: int):
    from torchrl.collectors import Collector

    env = make_batched_env(cfg, workers, seed)
    return Collector(env, agent.executor, frames_per_batch=workers * steps_per_env, total_frames=-1)


def collect_episodes(collector, agent, episodes: int, desc: str, on_batch=None) -> list[dict]:
    """Run the collector until ``episodes`` episodes have finished; ``on_batch(batch, records)`` per batch."""
    records = []
    bar = progress_bar(episodes, desc)
    try:
        for batch in collector:
            recs = finished_episodes(batch)
            records += recs
            agent.step_exploration(batch.numel())
            bar.update(min(len(recs), max(episodes - bar.n, 0)))
            if on_batch is not None:
                on_batch(batch, recs)
            if len(records) >= episodes:
                break
    finally:
        bar.close()
    return records
