"""The online agent shared by ``warmup`` and ``steer``: steered flow policy, losses, updater, replay.

Pieces, all from the library's public API:

* the starting offline flow policy (``steer.start_from``, :func:`start_policy`), frozen, behind a fresh noise predictor (zero-initialised: it starts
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
from pathlib import Path

import torch

from recipes.shoelace.models import load_model
from recipes.shoelace.rollouts import env_facts, make_batched_env, make_executor
from recipes.shoelace.config import START_BEST
from recipes.shoelace.rundir import read_done, run_dir
from recipes.shoelace.training import progress_bar

# what the replay keeps of a rollout step (the rest is executor bookkeeping or per-episode text)
_KEEP = ["observation", "action", "noise", "stage_flags", "failure_code", "is_init", "collector",
         ("next", "observation"), ("next", "reward"), ("next", "done"), ("next", "terminated"),
         ("next", "truncated"), ("next", "stage_flags"), ("next", "failure_code")]


@dataclass
class SteeringAgent:
    facts: dict
    start: tuple  # (variant, seed, checkpoint path) of the steered offline policy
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


def _evaluation_results(cfg) -> dict:
    import json

    path = run_dir(cfg) / "evaluate" / "results.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def start_policy(cfg) -> tuple[str, int, Path]:
    """``(variant, seed, checkpoint path)`` of the offline policy that warm-up and steering start from.

    ``steer.start_from`` names a ``train_policy`` variant (``best``: the one ``evaluate`` ranked
    first), ``steer.start_seed`` its training seed. The checkpoint is the one ``evaluate/results.json``
    names for that (variant, seed) (``policies[variant]["seeds"][seed]["policy"]``, relative to the
    run), else ``train_policy/<variant>/seed_<seed>/policy_model.pt``, else (a run trained with one
    seed) ``train_policy/<variant>/policy_model.pt`` for seed 0. Raises ``FileNotFoundError`` naming
    what was looked for when that variant or seed was not trained.
    """
    run = run_dir(cfg)
    results = _evaluation_results(cfg)
    variant = str(cfg.steer.start_from)
    if variant == START_BEST:
        variant = results.get("best") or best_offline_variant(cfg)
    seed = int(cfg.steer.start_seed)
    seeds = (results.get("policies", {}).get(variant) or {}).get("seeds")
    if isinstance(seeds, dict) and seeds:
        entry = seeds.get(str(seed))
        if entry is None:
            raise FileNotFoundError(
                f"steer.start_seed={seed}: evaluate/results.json in {run} has no seed {seed} of variant "
                f"'{variant}' (trained seeds: {sorted(seeds, key=int)}); choose one of them.")
        candidates = [run / entry["policy"]]
    else:
        candidates = [run / "train_policy" / variant / f"seed_{seed}" / "policy_model.pt"]
        if seed == 0:
            candidates.append(run / "train_policy" / variant / "policy_model.pt")
    for path in candidates:
        if path.is_file():
            return variant, seed, path
    trained = sorted(p.name for p in (run / "train_policy").iterdir() if p.is_dir()) if (run / "train_policy").is_dir() else []
    raise FileNotFoundError(
        f"steer.start_from='{cfg.steer.start_from}' (variant '{variant}', seed {seed}): no policy checkpoint in "
        f"{run} (looked for {', '.join(str(c.relative_to(run)) for c in candidates)}; trained variants: {trained}); "
        f"train it (train_policy.variants) or start from one of those.")


def start_success(cfg, variant: str, seed: int) -> float | None:
    """The evaluated success rate (ε = 0 where evaluated so) of the starting policy: that seed's when
    ``evaluate`` reports seeds, else the variant's; ``None`` when it was not evaluated."""
    policy = _evaluation_results(cfg).get("policies", {}).get(variant) or {}
    per_noise = ((policy.get("seeds") or {}).get(str(seed)) or {}).get("noise") or {}
    if per_noise:
        entry = per_noise.get("zero") or next(iter(per_noise.values()))
        return float(entry["success"])
    summary = policy.get("summary")
    return float(summary["success"]["rate"]) if summary else None


def build_agent(cfg, *, sigma_init: float, sigma_end: float, annealing_frames: int) -> SteeringAgent:
    from torchrl_grrl.deploy.steering import SteeredFlowPolicy, SteeringUpdater, make_steering_losses
    from torchrl_grrl.value import CategoricalSupport

    facts = env_facts(cfg)
    device = torch.device(cfg.device)
    start = start_policy(cfg)
    policy_model = load_model(start[2]).to(device)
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
                                  penalty_coef=float(cfg.steer.penalty_coef), trust_region=str(cfg.steer.trust_region),
                                  noise_scale=float(cfg.steer.trust_scale))
    losses = tuple(l.to(device) for l in losses)
    updater = SteeringUpdater(*losses, lr=float(cfg.steer.lr), tau=float(cfg.steer.tau))
    # the noise critic scores the chunk that ε produces, so the executed actions must be that chunk's:
    # receding execution whatever executor.kind says (an ensemble would execute a blend of chunks)
    executor = make_executor(cfg, steered, facts, kind="receding")
    return SteeringAgent(facts, start, policy_model, critic_model, steered, executor, losses, updater)


def make_replay(cfg, *, off_policy_capacity: int | None = None):
    from torchrl.envs.transforms import ActionChunkTransform

    from torchrl_grrl.data import DualReplayBuffer

    off = int(cfg.steer.off_policy_capacity) if off_policy_capacity is None else int(off_policy_capacity)
    return DualReplayBuffer(slice_len=int(cfg.steer.slice_len), off_policy_capacity=off,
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


def make_collector(cfg, agent, *, workers: int, seed: int, steps_per_env: int, policy=None, env=None,
                   what: str = "the collector", tasks_alongside: int = 0):
    """A TorchRL ``Collector`` of ``policy`` (default: the agent's executor) over ``workers`` simulators:
    a new batched env, or ``env`` (a batched env of ``workers`` made by ``make_batched_env``) seeded again
    with ``seed`` (reused across collectors: a spawn costs seconds; :func:`close_collector` with
    ``keep_env=True`` keeps it). With ``collector.backend=ray``: TorchRL's Ray collector, ``workers``
    remote workers each over one simulator, the policy's weights pushed to them before every batch
    (:func:`recipes.shoelace.ray_backend.make_ray_collector`; ``env`` unused; ``tasks_alongside``: the
    episode tasks that run while it collects, counted in the CPUs asked of the cluster)."""
    from torchrl.collectors import Collector

    from recipes.shoelace.ray_backend import make_ray_collector, use_ray

    policy = agent.executor if policy is None else policy
    if use_ray(cfg):
        return make_ray_collector(cfg, policy, workers=workers, seed=seed, steps_per_env=steps_per_env, what=what,
                                  tasks_alongside=tasks_alongside)
    if env is None:
        env = make_batched_env(cfg, workers, seed)
    else:
        env.set_seed(seed)
    return Collector(env, policy, frames_per_batch=workers * steps_per_env, total_frames=-1)


def close_collector(collector, *, keep_env: bool = False) -> None:
    """Shut ``collector`` down (``keep_env``: a local collector leaves its batched env open for the next)."""
    from torchrl.collectors.distributed import RayCollector

    if isinstance(collector, RayCollector):
        collector.shutdown()  # its remote workers (the Ray runtime stays up for the next stage)
    else:
        collector.shutdown(close_env=not keep_env)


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
