"""Stage 4: flow-matching BC on (a) all demos, (b) filtered demos, (c) oracle-filtered demos, (d) filtered + mirror.

    python -m recipes.shoelace.train_policy [key=value ...]

The paper's three offline rows and an oracle: ``oracle_filtered`` removes the ground-truth
failed-attempt steps (the dataset's ``"failed_attempt_label"`` column) exactly as ``filtered``
removes the steps the progress filter flags, so the two rows differ only in which steps go.
Batches come from a TorchRL ``TensorDictReplayBuffer`` over the dataset's memory-mapped storage with :class:`torchrl_grrl.data.FilteredChunkSampler` (the
filter's mask is honoured without copying data; the hindsight copies are always excluded) and,
for ``filtered_mirror``, :class:`torchrl_grrl.data.MirrorTransform` with the robot's published
:func:`bytemini.symmetry.make_symmetry` (plus the last-action observation; each sample mirrored with probability ``mirror_p``).
The loss is :class:`torchrl_grrl.objectives.FlowMatchingChunkLoss` on normalised chunks (Adam, an
optional cosine learning-rate decay, and an exponential moving average of the weights that becomes
the saved policy, as diffusion-policy training does).
Every variant is trained once per ``train_policy.seeds`` entry (the seed sets the initial weights and
the batch order; the same seed gives every variant the same initial weights). Outputs
``<run>/train_policy/<variant>/seed_<s>/policy_model.pt``; each (variant, seed) resumes from its
``checkpoint.pt`` and finished ones are not retrained. ``<run>/train_policy/<variant>/policy_model.pt``
is a copy of the first seed's policy: the variant's policy for the online stages.
"""
from __future__ import annotations

import shutil

import torch

from recipes.shoelace.demos import dataset_path, keep_mask, teleop_rows
from recipes.shoelace.models import build_model, dataset_transform, model_class, NORM_CHUNK
from recipes.shoelace.rollouts import env_facts, robot_symmetry
from recipes.shoelace.rundir import require_done, stage_dir, stage_main
from recipes.shoelace.training import make_logger, train_loop
from torchrl_grrl.io import atomic_path


#: the dataset column of the ground-truth failed-attempt steps (``bytemini.teleop.FAILED_ATTEMPT_KEY``,
#: written per trajectory by ``collect_demos``)
FAILED_ATTEMPT_COLUMN = "failed_attempt_label"


def oracle_keep_mask(ds) -> torch.Tensor:
    """``[N]`` bool: teleop rows that are not labelled as part of a failed attempt (the oracle filter)."""
    if FAILED_ATTEMPT_COLUMN not in ds.data.keys():
        raise KeyError(
            f"train_policy: variant 'oracle_filtered' needs the dataset column '{FAILED_ATTEMPT_COLUMN}' "
            f"(ground-truth failed-attempt steps), which the demos in {ds.root} do not have; collect the demos "
            f"again with a collect_demos that writes it (force=[collect_demos]) or drop 'oracle_filtered' from "
            f"train_policy.variants.")
    failed = ds.data[FAILED_ATTEMPT_COLUMN].clone().reshape(len(ds)).bool()
    return teleop_rows(ds) & ~failed


def variant_keep(ds, variant: str, filter_model: str = "distributional") -> torch.Tensor:
    """``[N]`` bool: the rows a variant's BC samples chunk starts from (``filter_model``: whose δ-drop mask
    the filtered variants use, ``filter.model``)."""
    if variant == "all":
        return teleop_rows(ds)
    if variant == "oracle_filtered":
        return oracle_keep_mask(ds)
    return keep_mask(ds, filter_model)  # filtered, filtered_mirror: the filter's keep mask


def seed_dir(cfg, variant: str, seed: int):
    """``<run>/train_policy/<variant>/seed_<seed>``: one training's outputs."""
    return stage_dir(cfg, "train_policy") / variant / f"seed_{int(seed)}"


def make_bc_sampler(cfg, ds, variant: str):
    """``(sample, keep)``: a function returning one BC batch of the variant, and the rows it samples from.

    The mirror runs on the sampled batch, not as a replay-buffer transform: the buffer attaches the
    sampler's chunk (``("vla_action", "chunk")``, ``"action_is_pad"``) *after* its transforms, so a
    buffer transform would mirror the state and action but leave the chunk target unmirrored.
    """
    from torchrl.data import TensorDictReplayBuffer

    from torchrl_grrl.data import FilteredChunkSampler, MirrorTransform

    keep = variant_keep(ds, variant, cfg.filter.model)
    mirror = None
    if variant == "filtered_mirror":
        mirror = MirrorTransform(robot_symmetry(), p=float(cfg.train_policy.mirror_p))
    # only the columns BC reads; in RAM unless there are camera images (then read from the memmap)
    storage = ds.storage(["observation", "action", "episode"], in_memory=not cfg.env.pixels)
    rb = TensorDictReplayBuffer(storage=storage,
                                sampler=FilteredChunkSampler(chunk_size=int(cfg.chunk_len), mask_key=None, mask=~keep,
                                                             cut_at_excluded=bool(cfg.train_policy.cut_chunks)),
                                batch_size=int(cfg.train_policy.batch_size))
    post = dataset_transform(model_class(cfg).reads_instruction, ds, mirror)

    def sample():
        batch = rb.sample()
        return post(batch) if post is not None else batch

    return sample, keep


def train_variant(cfg, ds, facts, variant: str, logger, seed: int = 0) -> dict:
    """Train one (variant, seed); a finished one (its ``policy_model.pt`` exists) is not retrained."""
    from torchrl_grrl.objectives import FlowMatchingChunkLoss

    out = seed_dir(cfg, variant, seed)
    out.mkdir(parents=True, exist_ok=True)
    final = out / "policy_model.pt"
    # rows BC samples from (filtered_mirror: both mirror images of each)
    rows_used = int(variant_keep(ds, variant, cfg.filter.model).sum()) * (2 if variant == "filtered_mirror" else 1)
    if final.is_file():  # done before (an interrupted stage's finished seeds): its last logged loss
        ck = torch.load(out / "checkpoint.pt", weights_only=False) if (out / "checkpoint.pt").is_file() else {}
        return {"loss_flow": ck.get("metrics", {}).get("loss_flow"), "rows": rows_used, "seed": int(seed),
                "resumed": True}
    # the seed decides the initial weights and the batches (a resumed run restores the RNG from its checkpoint)
    torch.manual_seed(int(cfg.seed) * 100_003 + int(seed))
    device = torch.device(cfg.device)
    sample, keep = make_bc_sampler(cfg, ds, variant)
    model = build_model(cfg, **{k: facts[k] for k in ("state_dim", "privileged_dim", "action_dim", "cameras",
                                                      "image_size", "instructions")})
    rows = ds.data.select("observation", "action", "episode").to_tensordict()
    if variant == "filtered_mirror":  # normalise for the data the policy will see: both mirror images
        from torchrl_grrl.data import MirrorTransform

        mirrored = MirrorTransform(robot_symmetry(), p=1.0)(rows.clone())
        mirrored["episode"] = rows["episode"] + int(rows["episode"].max()) + 1
        rows, keep = torch.cat([rows, mirrored]), torch.cat([keep, keep])
    model.fit_normalizers_to_rows(rows, keep)
    model.to(device)
    norm = model.chunk_normalizer_module()
    loss = FlowMatchingChunkLoss(model.velocity_network())
    loss.set_keys(action=NORM_CHUNK)
    tp = cfg.train_policy
    steps = int(tp.steps)
    opt = torch.optim.Adam(loss.parameters(), lr=float(tp.lr))
    state = {"model": model, "opt": opt}
    sched = None
    if tp.lr_schedule == "cosine":
        sched = state["sched"] = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    ema = None
    if float(tp.ema_decay) > 0:
        # the rolled-out policy is the weights' moving average (as diffusion-policy training does):
        # single flow-BC runs swing widely across training seeds (picked 25-100% for the last iterate)
        from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

        ema = state["ema"] = AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(float(tp.ema_decay)))

    def step(i):
        batch = norm(sample().to(device))
        value = loss(batch)["loss_flow"]
        opt.zero_grad()
        value.backward()
        opt.step()
        if sched is not None:
            sched.step()
        if ema is not None:
            ema.update_parameters(model)
        return {"loss_flow": value.detach()}

    last = train_loop(desc=f"train_policy ({variant}, seed {seed})", steps=steps, step_fn=step, state=state,
                      ckpt_path=out / "checkpoint.pt", checkpoint_every=int(tp.checkpoint_every), logger=logger,
                      prefix=f"{variant}/seed_{seed}/")
    if ema is not None:  # parameters averaged; buffers (the fitted normalisers) never change
        model.load_state_dict(ema.module.state_dict())
    model.cpu().save(final)
    return {"loss_flow": last.get("loss_flow"), "rows": rows_used, "seed": int(seed)}


def _train_job(cfg_container: dict, facts: dict, variant: str, seed: int) -> dict:
    """One (variant, seed) training in a worker process (one torch thread, its own logger)."""
    from omegaconf import OmegaConf

    from torchrl_grrl.data import TrajectoryDataset

    torch.set_num_threads(1)
    cfg = OmegaConf.create(cfg_container)
    return train_variant(cfg, TrajectoryDataset(dataset_path(cfg)), facts, variant,
                         make_logger(cfg, "train_policy"), seed=seed)


def _train_all(cfg, ds, facts, jobs: list[tuple[str, int]]) -> dict:
    """``{(variant, seed): result}``; ``train_policy.workers`` trainings at a time. Each training seeds itself
    from (``cfg.seed``, its seed) and runs on one thread, so the results do not depend on the worker count."""
    workers = min(int(cfg.train_policy.workers), len(jobs))
    if workers <= 1:
        logger = make_logger(cfg, "train_policy")
        return {(v, s): train_variant(cfg, ds, facts, v, logger, seed=s) for v, s in jobs}
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from omegaconf import OmegaConf

    container = OmegaConf.to_container(cfg, resolve=True)
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        futures = {(v, s): pool.submit(_train_job, container, facts, v, s) for v, s in jobs}
        return {k: f.result() for k, f in futures.items()}


def run(cfg) -> dict:
    from torchrl_grrl.data import TrajectoryDataset

    require_done(cfg, "filter", "train_policy")
    ds = TrajectoryDataset(dataset_path(cfg))
    facts = env_facts(cfg)
    seeds = [int(s) for s in cfg.train_policy.seeds]
    if "oracle_filtered" in cfg.train_policy.variants:
        oracle_keep_mask(ds)  # fail before any training when the ground-truth column is missing
    trained = _train_all(cfg, ds, facts, [(v, s) for v in cfg.train_policy.variants for s in seeds])
    results = {}
    for v in cfg.train_policy.variants:
        per_seed = {str(s): trained[(v, s)] for s in seeds}
        # the variant's policy for the online stages: the first seed's (fixed in advance, not picked by evaluation)
        first = seed_dir(cfg, v, seeds[0]) / "policy_model.pt"
        with atomic_path(first.parent.parent / "policy_model.pt") as tmp:
            shutil.copyfile(first, tmp)
        losses = [r["loss_flow"] for r in per_seed.values() if r["loss_flow"] is not None]
        results[v] = {"rows": per_seed[str(seeds[0])]["rows"], "seeds": per_seed,
                      "loss_flow": sum(losses) / len(losses) if losses else None}
    parts = ", ".join(f"{v}: {r['rows']} rows" + (f", loss {r['loss_flow']:.3f}" if r["loss_flow"] is not None else "")
                      for v, r in results.items())
    return {"line": f"flow BC ({int(cfg.train_policy.steps)} steps each, seeds {seeds}) -- {parts}",
            "variants": results}


def main(argv=None):
    return stage_main("train_policy", run, argv)


if __name__ == "__main__":
    main()
