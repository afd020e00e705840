"""Stage 4: flow-matching BC on (a) all demos, (b) filtered demos, (c) filtered + mirror augmentation.

    python -m recipes.shoelace.train_policy [key=value ...]

The paper's three offline rows. Batches come from a TorchRL ``TensorDictReplayBuffer`` over the
dataset's memory-mapped storage with :class:`torchrl_grrl.data.FilteredChunkSampler` (the
filter's mask is honoured without copying data; the hindsight copies are always excluded) and,
for ``filtered_mirror``, :class:`torchrl_grrl.data.MirrorTransform` with the robot's published
:func:`bytemini.symmetry.make_symmetry` (plus the last-action observation; each sample mirrored with probability ``mirror_p``).
The loss is :class:`torchrl_grrl.objectives.FlowMatchingChunkLoss` on normalised chunks (Adam, an
optional cosine learning-rate decay, and an exponential moving average of the weights that becomes
the saved policy, as diffusion-policy training does).
Outputs ``<run>/train_policy/<variant>/policy_model.pt``; each variant resumes from its
``checkpoint.pt``, and finished variants are not retrained.
"""
from __future__ import annotations

import torch

from recipes.shoelace.demos import dataset_path, keep_mask, teleop_rows
from recipes.shoelace.models import build_model, dataset_transform, model_class, NORM_CHUNK
from recipes.shoelace.rollouts import env_facts, robot_symmetry
from recipes.shoelace.rundir import require_done, stage_dir, stage_main
from recipes.shoelace.training import make_logger, train_loop


def make_bc_sampler(cfg, ds, variant: str):
    """``(sample, keep)``: a function returning one BC batch of the variant, and the rows it samples from.

    The mirror runs on the sampled batch, not as a replay-buffer transform: the buffer attaches the
    sampler's chunk (``("vla_action", "chunk")``, ``"action_is_pad"``) *after* its transforms, so a
    buffer transform would mirror the state and action but leave the chunk target unmirrored.
    """
    from torchrl.data import TensorDictReplayBuffer

    from torchrl_grrl.data import FilteredChunkSampler, MirrorTransform

    keep = teleop_rows(ds) if variant == "all" else keep_mask(ds)
    mirror = None
    if variant == "filtered_mirror":
        mirror = MirrorTransform(robot_symmetry(), p=float(cfg.train_policy.mirror_p))
    # only the columns BC reads; in RAM unless there are camera images (then read from the memmap)
    storage = ds.storage(["observation", "action", "episode"], in_memory=not cfg.env.pixels)
    rb = TensorDictReplayBuffer(storage=storage,
                                sampler=FilteredChunkSampler(chunk_size=int(cfg.chunk_len), mask_key=None, mask=~keep),
                                batch_size=int(cfg.train_policy.batch_size))
    post = dataset_transform(model_class(cfg).reads_instruction, ds, mirror)

    def sample():
        batch = rb.sample()
        return post(batch) if post is not None else batch

    return sample, keep


def train_variant(cfg, ds, facts, variant: str, logger) -> dict:
    from torchrl_grrl.objectives import FlowMatchingChunkLoss

    out = stage_dir(cfg, "train_policy") / variant
    out.mkdir(exist_ok=True)
    final = out / "policy_model.pt"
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

    last = train_loop(desc=f"train_policy ({variant})", steps=steps, step_fn=step, state=state,
                      ckpt_path=out / "checkpoint.pt", checkpoint_every=int(tp.checkpoint_every), logger=logger,
                      prefix=f"{variant}/")
    if ema is not None:  # parameters averaged; buffers (the fitted normalisers) never change
        model.load_state_dict(ema.module.state_dict())
    model.cpu().save(final)
    return {"loss_flow": last.get("loss_flow"), "rows": int(keep.sum())}


def run(cfg) -> dict:
    from torchrl_grrl.data import TrajectoryDataset

    require_done(cfg, "filter", "train_policy")
    ds = TrajectoryDataset(dataset_path(cfg))
    facts = env_facts(cfg)
    logger = make_logger(cfg, "train_policy")
    results = {v: train_variant(cfg, ds, facts, v, logger) for v in cfg.train_policy.variants}
    parts = ", ".join(f"{v}: {r['rows']} rows, loss {r['loss_flow']:.3f}" for v, r in results.items())
    return {"line": f"flow BC ({int(cfg.train_policy.steps)} steps each) -- {parts}", "variants": results}


def main(argv=None):
    return stage_main("train_policy", run, argv)


if __name__ == "__main__":
    main()
