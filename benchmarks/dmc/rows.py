"""The benchmark rows, one function per (task, row, seed), each returning a JSON-able dict.

* :func:`row_filter` (row 1): the distributional Q-chunking critic
  (:class:`~torchrl_grrl.objectives.CategoricalTD3BCLoss`) vs the scalar TD3+BC chunk critic
  (TorchRL's ``TD3BCLoss`` on chunk transitions) vs regression on ``t/T``, at equal gradient steps;
  each scores every step (:class:`~torchrl_grrl.data.ProgressScorer`), the same δ-drop filter
  (:func:`~torchrl_grrl.data.filter_dataset`) flags steps, and
  :func:`~torchrl_grrl.data.filter_quality.filter_report` compares the flags with the
  demonstrator's failed-attempt labels (AUROC of the drop, F1 of the mask). Also: Spearman rank
  correlation of each model's value with the true discounted success of the demonstration
  (``γ^(T-1-t) I(τ)``, the Monte-Carlo return of the recorded episode), and each critic's mean
  over-estimation of it.
* :func:`row_bc` (row 2): flow-matching chunk BC (:class:`~torchrl_grrl.objectives.FlowMatchingChunkLoss`
  on :class:`~torchrl_grrl.modules.MLPChunkModel`) on every demonstration step vs on the steps the
  distributional filter keeps (:class:`~torchrl_grrl.data.FilteredChunkSampler`); success rate of
  each policy over the same evaluation episodes.
* :func:`row_dropin` (row 5, H = 1): see its docstring.
* :func:`row_mirror` (row 3): filtered BC on the first 25 / 50 / 100% of the demonstrations, with
  and without :class:`~torchrl_grrl.data.MirrorTransform` (each batch mirrored with p = 0.5).
"""
from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer, TensorStorage
from torchrl.envs.transforms import ActionChunkTransform, Compose
from torchrl.objectives import SoftUpdate

from torchrl_grrl.data import (add_hindsight_failures, discounted_return, FilteredChunkSampler, filter_dataset,
                               MarkSliceEnds, MirrorTransform, ProgressScorer, TrajectoryDataset)
from torchrl_grrl.data.filter_quality import filter_report
from torchrl_grrl.io import write_json_atomic
from torchrl_grrl.data.progress_baselines import chunk_transitions, fit_regression_progress, make_scalar_td3bc_loss
from torchrl_grrl.modules import MLPChunkModel
from torchrl_grrl.modules.family import flow_policy
from torchrl_grrl.modules.mlp_model import NORM_CHUNK, OBS_KEYS
from torchrl_grrl.objectives import CategoricalTD3BCLoss, FlowMatchingChunkLoss, load_trained_qvalue, td3_update_step
from torchrl_grrl.value import CategoricalSupport

from benchmarks.dmc.demos import build_dataset
from benchmarks.dmc.tasks import flat_obs, make_env, reseed_env, symmetry, TASKS, TaskSpec

__all__ = ["Budget", "BUDGETS", "row_filter", "row_bc", "row_mirror", "row_dropin", "row_qchunk", "run_unit", "dataset_for", "evaluate"]

PROGRESS_MODELS = ("distributional", "scalar", "regression")


@dataclass(frozen=True)
class Budget:
    """Sizes of one run.

    Attributes:
        seeds: default number of seeds.
        num_demos: demonstrations per (task, seed).
        chunk: action-chunk length H (also the filter window).
        execute: actions executed per predicted chunk at evaluation (receding horizon).
        hidden: hidden width of every MLP (two layers).
        critic_steps: gradient steps of *each* progress model (equal budgets).
        bc_steps: gradient steps of each flow-BC policy.
        eval_episodes: evaluation episodes per policy (the same seeds for every policy).
        delta: δ of the drop filter.
        steer_frames: environment steps of each row-4 agent (equal budgets).
        steer_batch: frames per collector batch (updates follow each batch).
        steer_start: frames collected before the first update.
        steer_utd: gradient updates per collected frame.
        steer_evals: evaluations along the row-4 curve (step 0 and the end included).
    """

    seeds: int
    num_demos: int
    chunk: int = 8
    execute: int = 4
    hidden: int = 128
    critic_steps: int = 1500
    bc_steps: int = 1500
    eval_episodes: int = 20
    delta: float = 0.05
    batch_slices: int = 8
    slice_len: int = 16
    bc_batch: int = 256
    steer_frames: int = 2000
    steer_batch: int = 100
    steer_start: int = 200
    steer_utd: float = 0.25
    steer_evals: int = 3


BUDGETS = {
    "tiny": Budget(seeds=1, num_demos=6, hidden=32, critic_steps=20, bc_steps=20, eval_episodes=2,
                   steer_frames=40, steer_batch=20, steer_start=10, steer_utd=0.1, steer_evals=2),
    "small": Budget(seeds=3, num_demos=30, critic_steps=800, bc_steps=800),
    # sized by measurement to the 3 h on 2 cores (docs/benchmarks/dmc/README.md, 2026-12-18): with 6000 /
    # 6000 steps and 20000 steering frames one (task, seed) unit took 30.8 min on one core (~6.4 h in all)
    "full": Budget(seeds=5, num_demos=100, hidden=256, critic_steps=3000, bc_steps=4000, eval_episodes=50,
                   steer_frames=8000, steer_batch=200, steer_start=1000, steer_utd=0.25, steer_evals=5),
}


def dataset_for(spec: TaskSpec, budget: Budget, seed: int, root: Path) -> TrajectoryDataset:
    """The (task, seed) demonstrations plus their hindsight failures, generated once under ``root``."""
    # the path names everything the data depend on, so a cache never serves another budget's data
    path = root / spec.name / f"seed{seed}" / f"demos{budget.num_demos}"
    ds = build_dataset(spec, path, num_demos=budget.num_demos, seed=seed)
    if not any(m.source == "hindsight" for m in ds.metadata):
        add_hindsight_failures(ds)
        ds = TrajectoryDataset(path)
    return ds


def _teleop_rows(ds: TrajectoryDataset) -> torch.Tensor:
    teleop = torch.tensor([m.source == "teleop" for m in ds.metadata])
    return teleop[ds.data["episode"]]


def _model(spec: TaskSpec, ds: TrajectoryDataset, budget: Budget, keep=None, rows=None) -> MLPChunkModel:
    state_dim = ds.schema["observation/state"]["shape"][-1]
    action_dim = ds.schema["action"]["shape"][-1]
    model = MLPChunkModel(state_dim=state_dim, privileged_dim=1, action_dim=action_dim, chunk_len=budget.chunk,
                          hidden=(budget.hidden,) * 2, relative_to="none", command_features=False,
                          critic_init_value=0.0)
    rows = ds.data.select("observation", "action", "episode").to_tensordict() if rows is None else rows
    return model.fit_normalizers_to_rows(rows, _teleop_rows(ds) if keep is None else keep)


def _leaves(params) -> list:
    out, seen = [], set()
    for t in params.values(True, True):
        if t.is_leaf and t.requires_grad and id(t) not in seen:
            seen.add(id(t))
            out.append(t)
    return out


_COLUMNS = ["observation", "action", "episode", ("next", "observation"), ("next", "reward"), ("next", "done"),
            ("next", "terminated"), ("next", "truncated")]


#: Named settings of the distributional critic's temporal-difference target (row 1's ``--critic``).
#: ``paper``: the paper's TD3 target (the target actor's chunk at the next state, the ensemble's
#: lowest-mean member). ``sarsa_mean``: SARSA on the dataset's own next chunk (``bootstrap="data"``)
#: and the members' mixture (``target_ensemble="mean"``), the setting under which the shoelace
#: recipe's critic propagated value; ``sarsa_mean_mc``: the same after a Monte-Carlo warm start
#: (the first quarter of the critic's steps regress every head on the data's discounted return,
#: :meth:`~torchrl_grrl.objectives.CategoricalTD3BCLoss.return_loss`).
#: ``mc``: every step is that Monte-Carlo regression, on the demonstrations only (hindsight failures
#: weigh 0), the shoelace recipe's final choice; ``mc_hindsight``: the same with the hindsight copies.
CRITIC_CONFIGS = {
    "paper": dict(bootstrap="actor", target_ensemble="min", mc_warmstart=0.0, hindsight=True),
    "sarsa_mean": dict(bootstrap="data", target_ensemble="mean", mc_warmstart=0.0, hindsight=True),
    "sarsa_mean_mc": dict(bootstrap="data", target_ensemble="mean", mc_warmstart=0.25, hindsight=True),
    "mc": dict(bootstrap="data", target_ensemble="mean", mc_warmstart=1.0, hindsight=False),
    "mc_hindsight": dict(bootstrap="data", target_ensemble="mean", mc_warmstart=1.0, hindsight=True),
}


def _distributional_loss(spec, model, cfg) -> CategoricalTD3BCLoss:
    low, high = torch.full((model.action_dim,), -1.0), torch.full((model.action_dim,), 1.0)
    return CategoricalTD3BCLoss(model.actor_network(), model.qvalue_networks(), num_atoms=model.num_atoms,
                                gamma=spec.gamma, alpha=0.05, policy_noise=0.05, noise_clip=0.1, bounds=(low, high),
                                check_inputs=False, action_scale=model.action_normalizer.std.clone(),
                                bootstrap=cfg["bootstrap"], target_ensemble=cfg["target_ensemble"])


def _train_distributional(spec, ds, budget, progress=None, critic: str = "paper", train_actor: bool | None = None):
    """``(loss, model)``: the distributional critic under ``CRITIC_CONFIGS[critic]`` (and its TD3+BC actor
    when ``train_actor``; default: when the TD target reads it), trained from the current torch RNG state."""
    cfg = CRITIC_CONFIGS[critic]
    model = _model(spec, ds, budget)
    loss = _distributional_loss(spec, model, cfg)
    updater = SoftUpdate(loss, tau=0.05)
    warm = int(round(cfg["mc_warmstart"] * budget.critic_steps))
    if warm or not cfg["hindsight"]:  # the data's discounted return from every step, a column in memory
        rows = ds.data.select(*_COLUMNS).to_tensordict()
        rows[loss.tensor_keys.return_to_go] = discounted_return(
            rows["next", "reward"].reshape(1, -1), rows["next", "done"].reshape(1, -1), spec.gamma).reshape(-1, 1).float()
        storage = TensorStorage(rows if cfg["hindsight"] else rows[_teleop_rows(ds)])
    else:
        storage = ds.storage(_COLUMNS, in_memory=True)
    rb = TensorDictReplayBuffer(
        storage=storage,
        # span=True: slices overhang episode ends, so the rewarded last steps are not under-sampled
        sampler=SliceSampler(slice_len=budget.slice_len, traj_key="episode", output_layout="batch_time",
                             strict_length=False, span=True, cache_values=True),
        batch_size=budget.batch_slices * budget.slice_len)
    prepare = Compose(MarkSliceEnds(), ActionChunkTransform(budget.chunk))
    opt_q = torch.optim.Adam(_leaves(loss.qvalue_network_params), lr=1e-3)
    opt_a = torch.optim.Adam(_leaves(loss.actor_network_params), lr=1e-3)
    # a critic that bootstraps on the data's next chunk reads no actor: train one only where it is used
    train_actor = cfg["bootstrap"] == "actor" if train_actor is None else train_actor
    for i in range(budget.critic_steps):
        batch = prepare(rb.sample())
        if i < warm:
            value, _ = loss.return_loss(batch)
            opt_q.zero_grad(set_to_none=True)
            value.backward()
            opt_q.step()
        else:
            td3_update_step(loss, batch, opt_q, opt_a if train_actor and i % 2 == 0 else None)
        updater.step()  # during the warm start too: the TD updates start from the warm critic
        if progress is not None:
            progress.update(1)
    return loss, model


def distributional_critic(spec, ds, budget, seed: int, root: Path, progress=None,
                          critic: str = "paper") -> tuple[CategoricalTD3BCLoss, MLPChunkModel]:
    """``(loss, model)`` of the (task, seed)'s distributional critic under ``CRITIC_CONFIGS[critic]``, trained
    once from ``torch.manual_seed(seed)`` and kept under ``root`` (rows 1, 4 and 5's H > 1 read the same
    critic, whichever of them runs first; a fresh copy each call)."""
    from torchrl_grrl.io import save_atomic

    cfg = CRITIC_CONFIGS[critic]
    key = json.dumps({"budget": budget_json(budget), "critic": cfg, "data": ds.root.name}, sort_keys=True)
    path = root / spec.name / f"seed{seed}" / "critics" / f"{critic}-{hashlib.sha1(key.encode()).hexdigest()[:12]}.pt"
    if path.is_file():
        state = torch.load(path, weights_only=False)
        model = MLPChunkModel.from_checkpoint_init(state["model_init"])
        model.load_state_dict(state["model"])
        loss = _distributional_loss(spec, model, cfg)
        own = loss.state_dict(keep_vars=True)
        # the ensemble's expanded views of the model's shared buffers (normalisers) take no copy: they
        # came back with the model's state; every other tensor is loaded
        shared = {k for k, v in own.items() if 0 in v.stride()}
        if set(own) != set(state["loss"]) or any(not torch.equal(own[k], state["loss"][k]) for k in shared):
            raise RuntimeError(f"{path}: the saved critic does not match this code's model and loss; delete it")
        loss.load_state_dict({k: v for k, v in state["loss"].items() if k not in shared}, strict=False)
        if progress is not None:
            progress.update(budget.critic_steps)
        return loss, model
    torch.manual_seed(seed)
    loss, model = _train_distributional(spec, ds, budget, progress, critic=critic)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_atomic({"model_init": model.checkpoint_init(), "model": model.state_dict(), "loss": loss.state_dict(),
                 "key": key}, path)
    return loss, model


def _train_scalar(spec, ds, budget, model, progress=None):
    reg, scalar, actor = model.progress_baselines()
    low, high = torch.full((model.action_dim,), -1.0), torch.full((model.action_dim,), 1.0)
    loss = make_scalar_td3bc_loss(actor, scalar, chunk_size=budget.chunk, gamma=spec.gamma, bounds=(low, high),
                                  alpha=0.05)
    updater = SoftUpdate(loss, tau=0.05)
    keys = [*OBS_KEYS, "action", "episode", ("next", "reward"), ("next", "done"), ("next", "terminated")]
    keys += [("next", *k) for k in OBS_KEYS]
    trans = chunk_transitions(ds.data.select(*keys).to_tensordict(), chunk_size=budget.chunk, gamma=spec.gamma,
                              obs_keys=OBS_KEYS)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(trans.shape[0]), batch_size=budget.batch_slices * budget.slice_len)
    rb.extend(trans)
    opt_q = torch.optim.Adam(_leaves(loss.qvalue_network_params), lr=1e-3)
    opt_a = torch.optim.Adam(_leaves(loss.actor_network_params), lr=1e-3)
    for i in range(budget.critic_steps):
        td3_update_step(loss, rb.sample(), opt_q, opt_a if i % 2 == 0 else None)
        updater.step()
        if progress is not None:
            progress.update(1)
    return load_trained_qvalue(loss, scalar), reg


def _spearman(a: torch.Tensor, b: torch.Tensor) -> float:
    from scipy.stats import spearmanr

    r = spearmanr(a.double().numpy(), b.double().numpy()).statistic
    return float(r) if np.isfinite(r) else float("nan")


def row_filter(spec: TaskSpec, budget: Budget, seed: int, root: Path, progress=None, critic: str = "paper") -> dict:
    """Row 1 on one seed (the distributional critic under ``CRITIC_CONFIGS[critic]``); leaves the
    annotations ``progress_<model>`` / ``suboptimal_<model>`` in the dataset."""
    ds = dataset_for(spec, budget, seed, root)
    t0 = time.time()
    loss, model = distributional_critic(spec, ds, budget, seed, root, progress, critic=critic)
    dist = load_trained_qvalue(loss, model.qvalue_network(0))
    torch.manual_seed(seed)  # the baselines' own stream, whether the critic was trained here or read
    scalar, reg = _train_scalar(spec, ds, budget, model, progress)
    fit_regression_progress(reg, ds, steps=budget.critic_steps, batch_size=budget.batch_slices * budget.slice_len,
                            lr=1e-3, generator=torch.Generator().manual_seed(seed))
    if progress is not None:
        progress.update(budget.critic_steps)
    models = {"distributional": (dist, CategoricalSupport(num_atoms=model.num_atoms), "state_action_value_logits"),
              "scalar": (scalar, None, "state_action_value"),
              "regression": (reg, None, "progress_regression")}
    data = ds.data
    ret = discounted_return(data["next", "reward"].reshape(1, -1), data["next", "done"].reshape(1, -1),
                            spec.gamma).reshape(-1)
    teleop = _teleop_rows(ds)
    out = {"auroc": {}, "f1": {}, "precision": {}, "recall": {}, "spearman": {}, "overestimation": {}}
    for name, (net, support, value_key) in models.items():
        scorer = ProgressScorer(net, chunk_size=budget.chunk, support=support).set_keys(value=value_key)
        rho = scorer(ds, key=f"progress_{name}")
        filter_dataset(ds, horizon=budget.chunk, delta=budget.delta, progress_key=f"progress_{name}",
                       mask_key=f"suboptimal_{name}", drop_key=f"drop_{name}")
        rep = filter_report(ds, drop_key=f"drop_{name}", mask_key=f"suboptimal_{name}", label_horizon=budget.chunk)
        for k in ("auroc", "f1", "precision", "recall"):
            out[k][name] = rep[k]
        out["spearman"][name] = _spearman(rho[teleop], ret[teleop])
        if name != "regression":  # a regression on t/T is no value estimate
            out["overestimation"][name] = float((rho[teleop].double() - ret[teleop].double()).mean())
    out["labelled_steps"], out["positives"] = rep["steps"], rep["positives"]
    out["demo_success"] = float(np.mean([m.success for m in ds.metadata if m.source == "teleop"]))
    out["train_s"] = time.time() - t0
    out["critic"] = {"name": critic, **CRITIC_CONFIGS[critic]}
    return out


# --------------------------------------------------------------------------------------- BC + evaluation
def _train_bc(spec, ds, budget, keep, *, mirror: bool, seed: int, progress=None) -> MLPChunkModel:
    torch.manual_seed(seed)
    rows = ds.data.select("observation", "action", "episode").to_tensordict()
    sym = symmetry(spec) if mirror else None
    fit_rows, fit_keep = rows, keep
    if mirror:  # normalise for the data the policy sees: both mirror images
        mirrored = MirrorTransform(sym, p=1.0)(rows.clone())
        mirrored["episode"] = rows["episode"] + int(rows["episode"].max()) + 1
        fit_rows, fit_keep = torch.cat([rows, mirrored]), torch.cat([keep, keep])
    model = _model(spec, ds, budget, keep=fit_keep, rows=fit_rows)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(rows.shape[0]),
                                sampler=FilteredChunkSampler(chunk_size=budget.chunk, mask_key=None, mask=~keep),
                                batch_size=budget.bc_batch)
    rb.extend(rows)
    # the sampler attaches the chunk after buffer transforms: mirror the sampled batch itself
    post = MirrorTransform(sym, p=0.5, generator=torch.Generator().manual_seed(seed)) if mirror else None
    norm = model.chunk_normalizer_module()
    loss = FlowMatchingChunkLoss(model.velocity_network())
    loss.set_keys(action=NORM_CHUNK)
    opt = torch.optim.Adam(loss.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(1, budget.bc_steps))
    for _ in range(budget.bc_steps):
        batch = rb.sample()
        batch = post(batch) if post is not None else batch
        value = loss(norm(batch))["loss_flow"]
        opt.zero_grad()
        value.backward()
        opt.step()
        sched.step()
        if progress is not None:
            progress.update(1)
    return model


EVAL_SEED = 10_000_019  # evaluation episodes never share a seed with a demonstration
# per process and task: the evaluation envs, reseeded per evaluation (one evaluation at a time in a process)
_ENV_POOL: dict[str, list] = {}


def _evaluation_envs(spec: TaskSpec, episodes: int, seed: int) -> tuple[list, list]:
    """The fixed evaluation episodes of ``seed`` (the same for every policy) and their first observations;
    an episode that starts already successful is reset again (it would measure nothing)."""
    pool = _ENV_POOL.setdefault(spec.name, [])
    pool.extend(make_env(spec, 0) for _ in range(episodes - len(pool)))
    envs = [reseed_env(pool[i], EVAL_SEED + 1000 * seed + i) for i in range(episodes)]
    obs = []
    for env in envs:
        ts = env.reset()
        while spec.success(env.physics):
            ts = env.reset()
        obs.append(flat_obs(ts.observation))
    return envs, obs


@torch.no_grad()
def evaluate(spec: TaskSpec, model: MLPChunkModel, *, episodes: int, execute: int, seed: int = 0,
             policy=None) -> float:
    """Success rate of the flow policy (ε = 0; or ``policy``, any module of the model's keys writing the
    chunk) over ``episodes`` suite episodes run in lockstep, re-planning every ``execute`` steps (receding
    horizon); the episode seeds depend only on ``seed``."""
    policy = flow_policy(model, noise="zero") if policy is None else policy
    envs, obs = _evaluation_envs(spec, episodes, seed)
    A = model.action_dim
    last = np.zeros((episodes, A), np.float32)
    alive = np.ones(episodes, bool)
    success = np.zeros(episodes, bool)
    plan = np.zeros((episodes, model.chunk_len, A), np.float32)
    for t in range(spec.max_steps):
        if t % execute == 0:
            idx = np.flatnonzero(alive)
            td = TensorDict({("observation", "state"): torch.from_numpy(np.stack([obs[i] for i in idx])),
                             ("observation", "privileged"): torch.zeros(len(idx), 1),
                             ("observation", "last_action"): torch.from_numpy(last[idx])}, [len(idx)])
            plan[idx] = policy(td)["vla_action", "chunk"].clamp(-1, 1).numpy()
        for i in np.flatnonzero(alive):
            a = plan[i, t % execute]
            ts = envs[i].step(a)
            obs[i], last[i] = flat_obs(ts.observation), a
            if spec.success(envs[i].physics):
                success[i], alive[i] = True, False
        if not alive.any():
            break
    return float(success.mean())


def _filtered_keep(ds: TrajectoryDataset) -> torch.Tensor:
    if "suboptimal_distributional" not in {k if isinstance(k, str) else "/".join(k) for k in ds.annotation_keys}:
        raise RuntimeError(f"{ds.root}: no distributional filter annotations (row 1 has to run first)")
    return _teleop_rows(ds) & ~ds.annotation("suboptimal_distributional").clone().bool()


def row_bc(spec: TaskSpec, budget: Budget, seed: int, root: Path, progress=None) -> dict:
    """Row 2 on one seed: BC on every demo step vs on the filtered steps."""
    ds = dataset_for(spec, budget, seed, root)
    out = {}
    for name, keep in (("bc", _teleop_rows(ds)), ("filtered", _filtered_keep(ds))):
        model = _train_bc(spec, ds, budget, keep, mirror=False, seed=seed, progress=progress)
        out[f"{name}_success"] = evaluate(spec, model, episodes=budget.eval_episodes, execute=budget.execute, seed=seed)
        out[f"{name}_rows"] = int(keep.sum())
    out["filtered_minus_bc"] = out["filtered_success"] - out["bc_success"]
    return out


MIRROR_FRACTIONS = (0.25, 0.5, 1.0)


def row_mirror(spec: TaskSpec, budget: Budget, seed: int, root: Path, progress=None) -> dict:
    """Row 3 on one seed: filtered BC on the first 25 / 50 / 100% of the demos, with and without the mirror."""
    ds = dataset_for(spec, budget, seed, root)
    keep_all = _filtered_keep(ds)
    episode = ds.data["episode"]
    teleop = [i for i, m in enumerate(ds.metadata) if m.source == "teleop"]
    out = {}
    for frac in MIRROR_FRACTIONS:
        n = max(1, math.ceil(frac * len(teleop)))
        chosen = torch.zeros(ds.num_trajectories, dtype=torch.bool)
        chosen[teleop[:n]] = True
        keep = keep_all & chosen[episode]
        pct = int(round(100 * frac))
        for mirror in (False, True):
            model = _train_bc(spec, ds, budget, keep, mirror=mirror, seed=seed, progress=progress)
            out[f"{'mirror' if mirror else 'plain'}_{pct}pct"] = evaluate(
                spec, model, episodes=budget.eval_episodes, execute=budget.execute, seed=seed)
        out[f"gain_{pct}pct"] = out[f"mirror_{pct}pct"] - out[f"plain_{pct}pct"]
    return out


def has_mirror(task: str) -> bool:
    return TASKS[task].has_mirror


def row_steps(row: str, budget: Budget) -> int:
    """Gradient steps a row takes (for the progress bar)."""
    return {"filter": 3 * budget.critic_steps, "bc": 2 * budget.bc_steps,
            "mirror": 2 * len(MIRROR_FRACTIONS) * budget.bc_steps, "dropin": 2 * budget.critic_steps,
            "qchunk": 2 * budget.critic_steps,
            "steer": budget.bc_steps + budget.critic_steps
            + 4 * int(budget.steer_utd * max(0, budget.steer_frames - budget.steer_start))}[row]


def budget_json(budget: Budget) -> dict:
    return asdict(budget)


# ------------------------------------------------------------------------------------ row 5: drop-in
class _Q(torch.nn.Module):
    """``(observation, action) -> value``: one MLP on the concatenation; ``atoms`` > 1 gives per-head
    logits ``[*B, 1, atoms]`` of a one-step chunk (what CategoricalTD3BCLoss reads)."""

    def __init__(self, obs_dim, act_dim, hidden, atoms: int = 1):
        super().__init__()
        from torchrl.modules import MLP

        self.atoms = atoms
        self.net = MLP(in_features=obs_dim + act_dim, out_features=atoms, num_cells=[hidden, hidden],
                       activation_class=torch.nn.ReLU)

    def forward(self, obs, act):
        if self.atoms == 1:
            return self.net(torch.cat([obs, act], -1))
        return self.net(torch.cat([obs, act.flatten(-2)], -1)).unsqueeze(-2)


def _transitions(ds: TrajectoryDataset) -> TensorDict:
    data = ds.data
    return TensorDict({
        "observation": data["observation", "state"].clone(),
        "action": data["action"].clone(),
        "next": {"observation": data["next", "observation", "state"].clone(),
                 "reward": data["next", "reward"].clone(),
                 "done": data["next", "done"].clone(),
                 "terminated": data["next", "terminated"].clone()},
    }, [len(ds)])


@torch.no_grad()
def _evaluate_actor(spec: TaskSpec, actor, key, *, episodes: int, seed: int, obs_key="observation") -> float:
    """Success of a deterministic per-step actor (reads ``obs_key``, writes ``key``)."""
    envs, obs = _evaluation_envs(spec, episodes, seed)
    alive, success = np.ones(episodes, bool), np.zeros(episodes, bool)
    for _ in range(spec.max_steps):
        idx = np.flatnonzero(alive)
        td = TensorDict({obs_key: torch.from_numpy(np.stack([obs[i] for i in idx]))}, [len(idx)])
        act = actor(td)[key].reshape(len(idx), -1).clamp(-1, 1).numpy()
        for j, i in enumerate(idx):
            obs[i] = flat_obs(envs[i].step(act[j]).observation)
            if spec.success(envs[i].physics):
                success[i], alive[i] = True, False
        if not alive.any():
            break
    return float(success.mean())


def row_dropin(spec: TaskSpec, budget: Budget, seed: int, root: Path, progress=None) -> dict:
    """Row 5 (H = 1) on one seed: a stock TorchRL offline TD3+BC loop (TorchRL ``Actor`` / ``ValueOperator``
    MLPs, ``TensorDictReplayBuffer``, ``SoftUpdate``, delayed actor) run once with TorchRL's ``TD3BCLoss``
    and once with ``CategoricalTD3BCLoss`` in its place (the same actor; the critic's last layer widened to
    51 atoms; one-step chunks from TorchRL's ``UnsqueezeTransform``). Success of each deterministic actor,
    and ms per update."""
    from torchrl.data import Bounded
    from torchrl.envs.transforms import UnsqueezeTransform
    from torchrl.modules import Actor, MLP, ValueOperator
    from torchrl.objectives import TD3BCLoss

    ds = dataset_for(spec, budget, seed, root)
    trans = _transitions(ds)
    obs_dim, act_dim = trans["observation"].shape[-1], trans["action"].shape[-1]
    action_spec = Bounded(-torch.ones(act_dim), torch.ones(act_dim), (act_dim,))
    out = {}
    for name in ("torchrl_td3bc", "categorical_h1"):
        torch.manual_seed(seed)
        categorical = name == "categorical_h1"
        layers = [MLP(in_features=obs_dim, out_features=act_dim, num_cells=[budget.hidden] * 2,
                      activation_class=torch.nn.ReLU), torch.nn.Tanh()]
        if categorical:
            layers.append(torch.nn.Unflatten(-1, (1, act_dim)))
            actor = Actor(torch.nn.Sequential(*layers), in_keys=["observation"], out_keys=[("vla_action", "chunk")])
            critic = TensorDictModule(_Q(obs_dim, act_dim, budget.hidden, atoms=51),
                                      in_keys=["observation", ("vla_action", "chunk")],
                                      out_keys=["state_action_value_logits"])
            loss = CategoricalTD3BCLoss(actor, critic, gamma=spec.gamma, alpha=2.5, bounds=(-1.0, 1.0))
            transform = UnsqueezeTransform(dim=-2, in_keys=["action"], out_keys=[("vla_action", "chunk")])
        else:
            actor = Actor(torch.nn.Sequential(*layers), in_keys=["observation"], spec=action_spec)
            critic = ValueOperator(_Q(obs_dim, act_dim, budget.hidden), in_keys=["observation", "action"])
            loss = TD3BCLoss(actor, critic, action_spec=action_spec, alpha=2.5)
            loss.make_value_estimator(gamma=spec.gamma)
            transform = None
        data = trans
        if categorical:  # the loss reads a pad mask even for one-step chunks (none is padded)
            data = trans.clone()
            data["action_is_pad"] = torch.zeros(trans.shape[0], 1, dtype=torch.bool)
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(trans.shape[0]), batch_size=256, transform=transform)
        rb.extend(data)
        updater = SoftUpdate(loss, tau=0.005)
        opt_q = torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=3e-4)
        opt_a = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=3e-4)
        t0 = time.perf_counter()
        for i in range(budget.critic_steps):
            batch = rb.sample()
            values = loss(batch)
            opt_q.zero_grad()
            values["loss_qvalue"].backward()
            opt_q.step()
            if i % 2 == 0:  # TD3's delayed actor update
                values = loss(batch)
                opt_a.zero_grad()
                values["loss_actor"].backward()
                opt_a.step()
            updater.step()
            if progress is not None:
                progress.update(1)
        out[f"{name}_ms_per_update"] = 1e3 * (time.perf_counter() - t0) / max(1, budget.critic_steps)
        key = ("vla_action", "chunk") if categorical else "action"
        out[f"{name}_success"] = _evaluate_actor(spec, actor, key, episodes=budget.eval_episodes, seed=seed)
    out["categorical_minus_torchrl"] = out["categorical_h1_success"] - out["torchrl_td3bc_success"]
    return out


def row_qchunk(spec: TaskSpec, budget: Budget, seed: int, root: Path, progress=None) -> dict:
    """Row 5, second part, on one seed: offline Q-chunking (``CategoricalTD3BCLoss`` with H = ``budget.chunk``)
    vs H = 1, the same networks, data and gradient steps; success of each trained TD3+BC actor (receding
    horizon over its chunk, ``min(H, execute)`` actions per decision)."""
    import dataclasses

    ds = dataset_for(spec, budget, seed, root)
    out = {}
    for H in (1, budget.chunk):
        if H == budget.chunk:  # the H > 1 critic and actor are row 1's (its paper setting trains the actor)
            loss, model = distributional_critic(spec, ds, budget, seed, root, progress, critic="paper")
        else:
            torch.manual_seed(seed)
            loss, model = _train_distributional(spec, ds, dataclasses.replace(budget, chunk=H), progress,
                                                critic="paper")
        with loss.actor_network_params.to_module(loss.actor_network):
            out[f"h{H}_success"] = evaluate(spec, model, episodes=budget.eval_episodes,
                                            execute=min(H, budget.execute), seed=seed, policy=loss.actor_network)
    out["chunk"], out["chunked_success"] = budget.chunk, out[f"h{budget.chunk}_success"]
    out["chunked_minus_h1"] = out["chunked_success"] - out["h1_success"]
    return out


def run_unit(task: str, seed: int, rows: list[str], budget_name: str, out: Path, cache: Path, bar=None,
             critic: str = "paper") -> dict:
    """Run (or reuse) the rows of one (task, seed); every result file is written atomically as it is done.
    Returns ``{row: record}`` (the file's content: ``result``, ``wall_s``, the budget)."""
    torch.set_num_threads(1)  # small MLPs: one thread per process beats oversubscribed cores
    budget = BUDGETS[budget_name]
    from benchmarks.dmc.steer import row_steer

    fns = {"filter": row_filter, "bc": row_bc, "mirror": row_mirror, "dropin": row_dropin, "qchunk": row_qchunk,
           "steer": row_steer}
    results = {}
    for row in rows:
        path = out / task / row / f"seed{seed}.json"
        if bar is not None:
            bar.set_postfix_str(f"{task} {row} seed {seed}")
        if path.is_file():
            record = json.loads(path.read_text())
            if bar is not None:
                bar.update(row_steps(row, budget))
        else:
            start = time.time()
            kwargs = {"critic": critic} if row in ("filter", "steer") else {}
            res = fns[row](TASKS[task], budget, seed, cache, progress=bar, **kwargs)
            record = {"task": task, "row": row, "seed": seed, "budget": budget_name, "critic": critic,
                      "budget_config": budget_json(budget), "wall_s": time.time() - start, "result": res}
            path.parent.mkdir(parents=True, exist_ok=True)
            write_json_atomic(path, record)
        results[row] = record
    return results
