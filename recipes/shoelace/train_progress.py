"""Stage 2: the categorical TD3+BC Q-chunking critic (task progress) on demos + hindsight failures.

    python -m recipes.shoelace.train_progress [key=value ...]

Trains :class:`torchrl_grrl.objectives.CategoricalTD3BCLoss` on slices of the demonstration
dataset (TorchRL ``SliceSampler`` over the memory-mapped storage + ``ActionChunkTransform``), and,
for the filter-quality ablation, the scalar TD3+BC critic and the regression progress model of
:mod:`torchrl_grrl.data.progress_baselines`. Outputs ``<run>/train_progress/critic_model.pt``
(a self-contained model checkpoint whose critics are the trained ones) and ``baselines.pt``.
Resumable: ``checkpoint.pt`` / ``checkpoint_scalar.pt`` every ``checkpoint_every`` steps.
"""
from __future__ import annotations

import torch

from recipes.shoelace.demos import dataset_path, teleop_rows
from recipes.shoelace.models import build_model, dataset_transform, OBS_KEYS
from recipes.shoelace.rollouts import env_facts
from recipes.shoelace.rundir import require_done, stage_dir, stage_main
from recipes.shoelace.training import make_logger, train_loop
from torchrl_grrl.io import save_atomic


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


def _td3_step(loss, opt_q, opt_a, updater, sample, device):
    from torchrl_grrl.objectives import td3_update_step

    def step(i):
        # TD3's delayed actor update: the actor steps every other critic step
        metrics = td3_update_step(loss, sample().to(device), opt_q, opt_a if i % 2 == 0 else None)
        updater.step()
        return metrics

    return step


def run(cfg) -> dict:
    from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer
    from torchrl.envs.transforms import ActionChunkTransform
    from torchrl.objectives import SoftUpdate

    from torchrl_grrl.data import MarkSliceEnds, TrajectoryDataset
    from torchrl_grrl.data.progress_baselines import chunk_transitions, fit_regression_progress, make_scalar_td3bc_loss
    from torchrl_grrl.objectives import CategoricalTD3BCLoss, load_trained_qvalue

    require_done(cfg, "collect_demos", "train_progress")
    out = stage_dir(cfg, "train_progress")
    ds = TrajectoryDataset(dataset_path(cfg))
    facts = env_facts(cfg)
    device = torch.device(cfg.device)
    p = cfg.train_progress
    H = int(cfg.chunk_len)
    model = build_fitted_model(cfg, ds, facts).to(device)
    bounds = (facts["low"].to(device), facts["high"].to(device))
    loss = CategoricalTD3BCLoss(model.actor_network(), model.qvalue_networks(), num_atoms=int(cfg.num_atoms),
                                gamma=float(cfg.gamma), alpha=float(p.alpha), policy_noise=float(p.policy_noise),
                                noise_clip=float(p.noise_clip), bounds=bounds, check_inputs=False,
                                # BC measured in data std units (TD3+BC's [-1, 1] convention), not metres
                                action_scale=model.action_normalizer.std.clone()).to(device)
    updater = SoftUpdate(loss, tau=float(p.tau))
    # only the columns the loss reads, in RAM unless there are camera images
    columns = ["observation", "action", "episode", ("next", "observation"), ("next", "reward"), ("next", "done"),
               ("next", "terminated"), ("next", "truncated")]
    # span=True: slices may overhang an episode's ends, so its last (rewarded) steps are sampled as
    # often as any other (the default start-only sampling under-samples them ~slice_len times)
    rb = TensorDictReplayBuffer(
        storage=ds.storage(columns, in_memory=not cfg.env.pixels),
        sampler=SliceSampler(slice_len=int(p.slice_len), traj_key="episode", output_layout="batch_time",
                             strict_length=False, span=True, cache_values=True),
        batch_size=int(p.batch_slices) * int(p.slice_len),
    )
    # MarkSliceEnds must see the sampler's slice ends, which the buffer attaches after its own
    # transforms: so the chunking runs on the sample
    to_chunks = dataset_transform(model.reads_instruction, ds, MarkSliceEnds(), ActionChunkTransform(H))

    def sample():
        return to_chunks(rb.sample())
    # leaves only: parameters the critics share (a GR-RL model's backbone) appear in the stacked critic
    # params as an expanded view; they are trained with the critic (and kept out of the actor's optimiser)
    shared = model.critic_shared_parameters()
    q_params = _leaves(loss.qvalue_network_params) + [p_ for p_ in shared if p_.requires_grad]
    opt_q = torch.optim.Adam(q_params, lr=float(p.lr))
    opt_a = torch.optim.Adam(_leaves(loss.actor_network_params, exclude=q_params), lr=float(p.lr))
    logger = make_logger(cfg, "train_progress")
    last = train_loop(desc="train_progress", steps=int(p.steps),
                      step_fn=_td3_step(loss, opt_q, opt_a, updater, sample, device),
                      state={"loss": loss, "opt_q": opt_q, "opt_a": opt_a}, ckpt_path=out / "checkpoint.pt",
                      checkpoint_every=int(p.checkpoint_every), logger=logger, prefix="distributional/")
    load_trained_qvalue(loss, model.qvalue_networks())
    model.cpu().save(out / "critic_model.pt")
    model.to(device)

    baselines = {}
    nets = model.progress_baselines() if int(p.baseline_steps) > 0 else None  # None: the family has none
    if nets is not None:
        reg, scalar, actor = (m.to(device) for m in nets)
        sloss = make_scalar_td3bc_loss(actor, scalar, chunk_size=H, gamma=float(cfg.gamma), bounds=bounds,
                                       alpha=float(p.alpha)).to(device)
        supdater = SoftUpdate(sloss, tau=float(p.tau))
        keys = [*OBS_KEYS, "action", "episode", ("next", "reward"), ("next", "done"), ("next", "terminated")]
        keys += [("next", *k) for k in OBS_KEYS]
        trans = chunk_transitions(ds.data.select(*keys).clone(), chunk_size=H, gamma=float(cfg.gamma),
                                  obs_keys=OBS_KEYS)
        srb = TensorDictReplayBuffer(storage=LazyTensorStorage(trans.shape[0]),
                                     batch_size=int(p.batch_slices) * int(p.slice_len))
        srb.extend(trans)
        sq = torch.optim.Adam(_leaves(sloss.qvalue_network_params), lr=float(p.lr))
        sa = torch.optim.Adam(_leaves(sloss.actor_network_params), lr=float(p.lr))
        train_loop(desc="train_progress (scalar baseline)", steps=int(p.baseline_steps),
                   step_fn=_td3_step(sloss, sq, sa, supdater, srb.sample, device),
                   state={"loss": sloss, "opt_q": sq, "opt_a": sa}, ckpt_path=out / "checkpoint_scalar.pt",
                   checkpoint_every=int(p.checkpoint_every), logger=logger, prefix="scalar/")
        load_trained_qvalue(sloss, scalar)
        baselines = {"scalar": scalar.cpu().state_dict()}
        if any(m.success for m in ds.metadata):  # the regression targets come from successful demos
            losses = fit_regression_progress(reg, ds, steps=int(p.baseline_steps),
                                             batch_size=int(p.batch_slices) * int(p.slice_len), lr=1e-3)
            logger.log_scalar("regression/loss", losses[-1], step=len(losses))
            baselines["regression"] = reg.cpu().state_dict()
    save_atomic(baselines, out / "baselines.pt")
    return {
        "line": f"critic trained {int(p.steps)} steps (loss_qvalue {last.get('loss_qvalue', float('nan')):.3f})"
                + (f"; baselines: {', '.join(baselines)}" if baselines else "; no baselines"),
        "final_metrics": last, "baselines": sorted(baselines),
    }


def main(argv=None):
    return stage_main("train_progress", run, argv)


if __name__ == "__main__":
    main()
