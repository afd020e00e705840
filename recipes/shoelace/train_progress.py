"""Stage 2: the categorical TD3+BC Q-chunking critic (task progress) on demos + hindsight failures.

    python -m recipes.shoelace.train_progress [key=value ...]

Trains :class:`torchrl_grrl.objectives.CategoricalTD3BCLoss` on slices of the demonstration
dataset (TorchRL ``SliceSampler`` over the storage + ``ActionChunkTransform``): the first
``train_progress.mc_warmstart`` updates regress every head on the data's own discounted return
(:meth:`~torchrl_grrl.objectives.CategoricalTD3BCLoss.return_loss`, a Monte-Carlo warm start),
the others are temporal-difference updates with the target ``bootstrap`` / ``target_ensemble``
choose (``data`` + ``mean`` by default: SARSA on the dataset's own next chunk, the members'
mixture; ``actor`` + ``min`` is the paper's TD3+BC). Every step weighs the same in the loss
(hindsight failures ``hindsight_weight`` times as much, :func:`step_weights`). And, for the
filter-quality ablation, the scalar TD3+BC critic and the regression progress model
of :mod:`torchrl_grrl.data.progress_baselines` with the same budget (``steps`` updates of
``batch_slices * slice_len`` samples each, unless ``baseline_steps`` says otherwise).

**Held-out check.** ``train_progress.heldout_demos`` successful teleoperated demos (evenly spaced
in recording order, at most half of the successful ones) and their hindsight failures are left
out of every model's training. After training, ρ of the critic along each of them is compared
with the discounted Monte-Carlo success ``G_t = γ^(T-1-t)`` (the success discounted from step
``t`` to the terminal step ``T-1``; the critic is chunk-level, and its full-chunk head at step
``t`` has the same target, :func:`torchrl_grrl.data.progress_mc_error`). The pooled mean
absolute error is written to ``progress_check.json`` and printed; the filter stage refuses to
run when it is above ``train_progress.mae_threshold`` (``filter.require_progress_check``).

Outputs ``<run>/train_progress/critic_model.pt`` (a self-contained model checkpoint whose critics
are the trained ones), ``baselines.pt`` and ``progress_check.json``. Resumable:
``checkpoint.pt`` / ``checkpoint_scalar.pt`` every ``checkpoint_every`` steps.
"""
from __future__ import annotations

import torch

from recipes.shoelace.demos import dataset_path, teleop_rows
from recipes.shoelace.models import build_model, dataset_transform, OBS_KEYS, with_instructions
from recipes.shoelace.rollouts import env_facts
from recipes.shoelace.rundir import PROGRESS_CHECK, require_done, stage_dir, stage_main
from recipes.shoelace.training import make_logger, train_loop
from torchrl_grrl.io import save_atomic, write_json_atomic


def heldout_demos(ds, k: int) -> list[int]:
    """The successful teleoperated demos held out for the progress check: ``k`` of them, evenly
    spaced in recording order (deterministic), never more than half of the successful ones."""
    succ = [i for i, m in enumerate(ds.metadata) if m.source == "teleop" and m.success]
    k = min(int(k), len(succ) // 2)
    return [succ[int((j + 0.5) * len(succ) / k)] for j in range(k)]


def training_rows(ds, heldout) -> torch.Tensor:
    """``[N]`` bool: rows of every trajectory but the held-out ones and their hindsight failures
    (exact prefixes of them)."""
    held = set(heldout)
    out = torch.tensor([i not in held and m.parent not in held for i, m in enumerate(ds.metadata)])
    return out[ds.data["episode"].clone()]


def build_fitted_model(cfg, ds, facts):
    model = build_model(cfg, **{k: facts[k] for k in ("state_dim", "privileged_dim", "action_dim", "cameras",
                                                      "image_size", "instructions")})
    rows = teleop_rows(ds)
    return model.fit_normalizers_to_rows(ds.data.select("observation", "action", "episode").to_tensordict(), rows)


def _leaves(params, exclude=()) -> list:
    """Trainable leaf tensors of a loss's parameter TensorDict (minus ``exclude``)."""
    skip = {id(t) for t in exclude}
    out, seen = [], set()
    for t in params.values(True, True):
        if t.is_leaf and t.requires_grad and id(t) not in skip and id(t) not in seen:
            seen.add(id(t))
            out.append(t)
    return out


def _td3_step(loss, opt_q, opt_a, updater, sample, device, warm_start: int = 0):
    from torchrl_grrl.objectives import td3_update_step

    # a critic that bootstraps on the data's own next chunk reads no actor: none is trained
    train_actor = getattr(loss, "bootstrap", "actor") == "actor"

    def step(i):
        if i < warm_start:  # Monte-Carlo warm start: the critic regresses on the data's own return
            loss_mc, _ = loss.return_loss(sample().to(device))
            opt_q.zero_grad(set_to_none=True)
            loss_mc.backward()
            opt_q.step()
            updater.step()  # the targets follow, so the TD updates start from the warm critic
            return {"loss_return": loss_mc.detach()}
        # TD3's delayed actor update: the actor steps every other critic step
        metrics = td3_update_step(loss, sample().to(device), opt_q, opt_a if train_actor and i % 2 == 0 else None)
        updater.step()
        return metrics

    return step


def step_weights(ds, rows, hindsight_weight: float) -> torch.Tensor:
    """``[rows.sum()]`` loss weight of each training row: every step of the data weighs the same,
    a hindsight failure's step ``hindsight_weight`` times as much.

    TorchRL's ``SliceSampler`` draws trajectories uniformly, not steps: the steps of a short
    trajectory -- a hindsight failure is a prefix of its original -- are drawn ``T_orig / m`` times
    as often as its original's, and would outweigh the original's continuation at the very same
    states. Weighting each step by its trajectory's length (normalised to mean 1) undoes that."""
    lengths = ds.traj_length.double()
    hind = torch.tensor([m.source == "hindsight" for m in ds.metadata])
    per_traj = lengths * torch.where(hind, torch.tensor(float(hindsight_weight), dtype=torch.float64), 1.0)
    episode = ds.data["episode"].clone()[rows]
    w = per_traj[episode]
    return (w / w.mean()).float()


def make_critic(cfg, ds, facts, device, train):
    """The model, its categorical TD3+BC loss as ``train_progress`` configures it, and a sampler of
    chunked slices of the ``train`` rows (with per-step loss weights, :func:`step_weights`)."""
    from torchrl.data import SliceSampler, TensorDictReplayBuffer, TensorStorage
    from torchrl.envs.transforms import ActionChunkTransform

    from torchrl_grrl.data import discounted_return, MarkSliceEnds
    from torchrl_grrl.objectives import CategoricalTD3BCLoss

    p = cfg.train_progress
    H = int(cfg.chunk_len)
    model = build_fitted_model(cfg, ds, facts).to(device)
    bounds = (facts["low"].to(device), facts["high"].to(device))
    loss = CategoricalTD3BCLoss(model.actor_network(), model.qvalue_networks(), num_atoms=int(cfg.num_atoms),
                                gamma=float(cfg.gamma), bootstrap=str(p.bootstrap),
                                target_ensemble=str(p.target_ensemble), alpha=float(p.alpha),
                                policy_noise=float(p.policy_noise), noise_clip=float(p.noise_clip), bounds=bounds,
                                check_inputs=False, use_prioritized_weights=True,
                                # BC measured in data std units (TD3+BC's [-1, 1] convention), not metres
                                action_scale=model.action_normalizer.std.clone()).to(device)
    # only the columns the loss reads, in RAM unless there are camera images
    columns = ["observation", "action", "episode", ("next", "observation"), ("next", "reward"), ("next", "done"),
               ("next", "terminated"), ("next", "truncated")]
    data = ds.data.select(*columns)
    if not bool(train.all()):  # the training rows only (a copy; each episode's rows stay contiguous)
        data = data[train]
    elif not cfg.env.pixels:
        data = data.to_tensordict()
    data = data.clone(False)  # a new column can be added (the memory-mapped columns stay where they are)
    data.set(loss.tensor_keys.priority_weight, step_weights(ds, train, float(p.hindsight_weight)))
    if int(p.mc_warmstart) > 0:  # the data's discounted return from every step, for the warm start
        ret = discounted_return(ds.data["next", "reward"].clone().reshape(-1).float(),
                                ds.data["next", "done"].clone().reshape(-1).bool(), float(cfg.gamma))
        data.set(loss.tensor_keys.return_to_go, ret[train])
    # span=True: slices may overhang an episode's ends, so its last (rewarded) steps are sampled as
    # often as any other (the default start-only sampling under-samples them ~slice_len times)
    rb = TensorDictReplayBuffer(
        storage=TensorStorage(data),
        sampler=SliceSampler(slice_len=int(p.slice_len), traj_key="episode", output_layout="batch_time",
                             strict_length=False, span=True, cache_values=True),
        batch_size=int(p.batch_slices) * int(p.slice_len),
    )
    # MarkSliceEnds must see the sampler's slice ends, which the buffer attaches after its own
    # transforms: so the chunking runs on the sample
    to_chunks = dataset_transform(model.reads_instruction, ds, MarkSliceEnds(), ActionChunkTransform(H))

    def sample():
        return to_chunks(rb.sample())

    return model, loss, sample


def run(cfg) -> dict:
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    from torchrl.objectives import SoftUpdate

    from torchrl_grrl.data import TrajectoryDataset
    from torchrl_grrl.data.progress_baselines import chunk_transitions, fit_regression_progress, make_scalar_td3bc_loss
    from torchrl_grrl.objectives import load_trained_qvalue

    require_done(cfg, "collect_demos", "train_progress")
    out = stage_dir(cfg, "train_progress")
    ds = TrajectoryDataset(dataset_path(cfg))
    facts = env_facts(cfg)
    device = torch.device(cfg.device)
    p = cfg.train_progress
    H = int(cfg.chunk_len)
    heldout = heldout_demos(ds, int(p.heldout_demos))
    train = training_rows(ds, heldout)
    model, loss, sample = make_critic(cfg, ds, facts, device, train)
    bounds = (facts["low"].to(device), facts["high"].to(device))
    updater = SoftUpdate(loss, tau=float(p.tau))
    # leaves only: parameters the critics share (a GR-RL model's backbone) appear in the stacked critic
    # params as an expanded view; they are trained with the critic (and kept out of the actor's optimiser)
    shared = model.critic_shared_parameters()
    q_params = _leaves(loss.qvalue_network_params) + [p_ for p_ in shared if p_.requires_grad]
    opt_q = torch.optim.Adam(q_params, lr=float(p.lr))
    opt_a = torch.optim.Adam(_leaves(loss.actor_network_params, exclude=q_params), lr=float(p.lr))
    logger = make_logger(cfg, "train_progress")
    last = train_loop(desc="train_progress", steps=int(p.steps),
                      step_fn=_td3_step(loss, opt_q, opt_a, updater, sample, device, int(p.mc_warmstart)),
                      state={"loss": loss, "opt_q": opt_q, "opt_a": opt_a}, ckpt_path=out / "checkpoint.pt",
                      checkpoint_every=int(p.checkpoint_every), logger=logger, prefix="distributional/")
    load_trained_qvalue(loss, model.qvalue_networks())
    model.cpu().save(out / "critic_model.pt")
    model.to(device)

    baselines = {}
    steps_b = int(p.steps) if p.baseline_steps is None else int(p.baseline_steps)  # equal budget by default
    nets = model.progress_baselines() if steps_b > 0 else None  # None: the family has none
    if nets is not None:
        reg, scalar, actor = (m.to(device) for m in nets)
        # the paper's scalar TD3+BC: target actor's smoothed chunk, min of the twin critics
        sloss = make_scalar_td3bc_loss(actor, scalar, chunk_size=H, gamma=float(cfg.gamma), bounds=bounds,
                                       alpha=float(p.alpha), policy_noise=float(p.policy_noise),
                                       noise_clip=float(p.noise_clip)).to(device)
        supdater = SoftUpdate(sloss, tau=float(p.tau))
        keys = [*OBS_KEYS, "action", "episode", ("next", "reward"), ("next", "done"), ("next", "terminated")]
        keys += [("next", *k) for k in OBS_KEYS]
        trans = chunk_transitions(ds.data.select(*keys).clone(), chunk_size=H, gamma=float(cfg.gamma),
                                  obs_keys=OBS_KEYS)[train]
        # rows are drawn uniformly (every step alike already); a hindsight step weighs as in the main critic
        hind = torch.tensor([m.source == "hindsight" for m in ds.metadata])[ds.data["episode"].clone()[train]]
        trans.set("priority_weight", torch.where(hind, float(p.hindsight_weight), 1.0))
        srb = TensorDictReplayBuffer(storage=LazyTensorStorage(trans.shape[0]),
                                     batch_size=int(p.batch_slices) * int(p.slice_len))
        srb.extend(trans)
        sq = torch.optim.Adam(_leaves(sloss.qvalue_network_params), lr=float(p.lr))
        sa = torch.optim.Adam(_leaves(sloss.actor_network_params), lr=float(p.lr))
        train_loop(desc="train_progress (scalar baseline)", steps=steps_b,
                   step_fn=_td3_step(sloss, sq, sa, supdater, srb.sample, device),
                   state={"loss": sloss, "opt_q": sq, "opt_a": sa}, ckpt_path=out / "checkpoint_scalar.pt",
                   checkpoint_every=int(p.checkpoint_every), logger=logger, prefix="scalar/")
        load_trained_qvalue(sloss, scalar)
        baselines = {"scalar": scalar.cpu().state_dict()}
        if any(m.success for m in ds.metadata):  # the regression targets come from successful demos
            losses = fit_regression_progress(reg, ds, steps=steps_b, batch_size=int(p.batch_slices) * int(p.slice_len),
                                             lr=float(p.lr), rows=train)
            logger.log_scalar("regression/loss", losses[-1], step=len(losses))
            baselines["regression"] = reg.cpu().state_dict()
    save_atomic(baselines, out / "baselines.pt")
    check = progress_check(cfg, model, ds, heldout, device)
    write_json_atomic(out / PROGRESS_CHECK, check)
    print(f"train_progress: {check['line']}", flush=True)
    return {
        "line": f"critic trained {int(p.steps)} steps ({min(int(p.mc_warmstart), int(p.steps))} Monte-Carlo; "
                + ", ".join(f"{k} {v:.3f}" for k, v in last.items() if k.startswith("loss_")) + ")"
                + (f"; baselines ({steps_b} steps): {', '.join(baselines)}" if baselines else "; no baselines")
                + f"; {check['line']}",
        "final_metrics": last, "baselines": sorted(baselines), "progress_check": check,
    }


def progress_check(cfg, model, ds, heldout, device) -> dict:
    """ρ of the trained critic against the discounted Monte-Carlo success on the held-out demos."""
    from torchrl_grrl.data import progress_mc_error, ProgressScorer
    from torchrl_grrl.value import CategoricalSupport

    p = cfg.train_progress
    critic = model.qvalue_network(0).to(device)  # what the filter scores
    if model.reads_instruction:
        critic = with_instructions(critic, ds.instructions())
    scorer = ProgressScorer(critic, chunk_size=int(cfg.chunk_len), reading=str(p.reading),
                            support=CategoricalSupport(num_atoms=int(cfg.num_atoms)), device=device)
    err = progress_mc_error(scorer, ds, heldout, gamma=float(cfg.gamma))
    mae, threshold = err["mae"], float(p.mae_threshold)
    passed = bool(heldout) and mae <= threshold
    if heldout:
        line = (f"progress check on {len(heldout)} held-out successful demos: MAE(ρ, γ^(T-1-t)) = {mae:.3f} "
                f"{'<=' if passed else '>'} {threshold} ({'passed' if passed else 'FAILED'})")
    else:
        line = "progress check: no held-out demo (fewer than 2 successful demos, or heldout_demos=0): not passed"
    return {"mae_heldout": mae if heldout else None, "threshold": threshold, "passed": passed,
            "episodes": len(heldout), "gamma": float(cfg.gamma), "reading": str(p.reading), "steps": err["steps"],
            "max_abs_error": err["max_abs"] if heldout else None, "per_episode_mae": err["per_trajectory"],
            "heldout_trajectories": heldout, "target": "gamma^(T-1-t): success discounted from step t to the "
                                                       "terminal step, on the full-chunk head of the data's chunk",
            "bootstrap": str(p.bootstrap), "target_ensemble": str(p.target_ensemble), "updates": int(p.steps),
            "line": line}


def main(argv=None):
    return stage_main("train_progress", run, argv)


if __name__ == "__main__":
    main()
