"""Filter quality of three progress models against ground-truth mistake labels (paper Sec. 3.1).

Trains, on one demonstration dataset (plus its hindsight failures):

* ``distributional``: the categorical Q-chunking TD3+BC critic
  (:class:`~torchrl_grrl.objectives.CategoricalTD3BCLoss`), progress = mean of
  the full-chunk head;
* ``scalar``: a non-distributional chunk critic with TorchRL's
  :class:`~torchrl.objectives.TD3BCLoss` (chunk transitions, discount γ^H);
* ``regression``: regress ``(t+1)/T`` on successful trajectories;

scores every transition with each, applies the same δ-drop filter, and prints
precision / recall / F1 / AUROC of "suboptimal" per step against the labels
(hindsight copies excluded), plus a plot of ρ along one trajectory with its
retry keyframes and labelled mistakes. Ends with one JSON line of the table.

Without ``--dataset`` it generates the synthetic waypoint demonstrator
(:mod:`torchrl_grrl.data.synthetic`); point ``--dataset`` at a
:class:`~torchrl_grrl.data.dataset.TrajectoryDataset` (state-only models read
``--obs-key``) to evaluate another one. The dataset is copied to a temporary
directory first (annotations are written there, the original is untouched).

    python benchmarks/filter_quality.py [--dataset PATH] [--steps 3000] [--delta 0.1]
"""
from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.envs.transforms import ActionChunkTransform, Compose
from torchrl.objectives import SoftUpdate

from torchrl_grrl.data.dataset import TrajectoryDataset
from torchrl_grrl.data.filter_quality import filter_report, plot_progress
from torchrl_grrl.data.hindsight import add_hindsight_failures
from torchrl_grrl.data.progress import ProgressScorer, filter_dataset
from torchrl_grrl.data.replay import MarkSliceEnds
from torchrl_grrl.data.progress_baselines import (
    chunk_transitions,
    fit_regression_progress,
    make_scalar_td3bc_loss,
)
from torchrl_grrl.data.synthetic import waypoint_demonstrations
from torchrl_grrl.modules.mlp_chunk import MLPChunkActor, MLPChunkCritic, RegressionProgressModel, ScalarChunkCritic
from torchrl_grrl.objectives import CategoricalTD3BCLoss, load_trained_qvalue, td3_update_step
from torchrl_grrl.value import CategoricalSupport


def parse_key(s: str):
    parts = tuple(s.split("/"))
    return parts[0] if len(parts) == 1 else parts


def train_distributional(ds, obs_key, obs_dim, act_dim, args):
    H = args.chunk
    actor = TensorDictModule(MLPChunkActor(obs_dim, act_dim, H, hidden=(args.hidden,) * 2),
                             in_keys=[obs_key], out_keys=[("vla_action", "chunk")])
    critic = TensorDictModule(MLPChunkCritic(obs_dim, act_dim, H, num_atoms=args.atoms, hidden=(args.hidden,) * 2),
                              in_keys=[obs_key, ("vla_action", "chunk")], out_keys=["state_action_value_logits"])
    loss = CategoricalTD3BCLoss(actor, critic, num_atoms=args.atoms, gamma=args.gamma, bounds=(-1.0, 1.0),
                                check_inputs=False).to(args.device)
    updater = SoftUpdate(loss, tau=args.tau)
    rb = TensorDictReplayBuffer(
        storage=ds.storage(),
        # span=True: slices may overhang episode ends, so terminal steps (the reward) are not under-sampled
        sampler=SliceSampler(slice_len=args.slice_len, traj_key="episode", output_layout="batch_time",
                             strict_length=False, span=True, cache_values=True),
        batch_size=args.batch * args.slice_len,
    )
    # after sampling: the sampler's slice-end marker is attached after replay-buffer transforms run
    prepare = Compose(MarkSliceEnds(), ActionChunkTransform(H))
    opt_q = torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=args.lr)
    opt_a = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=args.lr)
    for step in range(args.steps):
        td3_update_step(loss, prepare(rb.sample()).to(args.device), opt_q, opt_a if step % 2 == 0 else None)
        updater.step()
    return load_trained_qvalue(loss, critic.to(args.device))


def train_scalar(ds, obs_key, obs_dim, act_dim, args):
    H = args.chunk
    actor = TensorDictModule(MLPChunkActor(obs_dim, act_dim, H, hidden=(args.hidden,) * 2),
                             in_keys=[obs_key], out_keys=[("vla_action", "chunk")])
    critic = TensorDictModule(ScalarChunkCritic(obs_dim, act_dim, H, hidden=(args.hidden,) * 2),
                              in_keys=[obs_key, ("vla_action", "chunk")], out_keys=["state_action_value"])
    loss = make_scalar_td3bc_loss(actor, critic, chunk_size=H, gamma=args.gamma).to(args.device)
    updater = SoftUpdate(loss, tau=args.tau)
    trans = chunk_transitions(ds.data.clone(), chunk_size=H, gamma=args.gamma, obs_keys=[obs_key])
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(trans.shape[0]), batch_size=args.batch * args.slice_len)
    rb.extend(trans)
    opt_q = torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=args.lr)
    opt_a = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=args.lr)
    for step in range(args.steps):
        td3_update_step(loss, rb.sample().to(args.device), opt_q, opt_a if step % 2 == 0 else None)
        updater.step()
    return load_trained_qvalue(loss, critic.to(args.device))


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", default=None, help="TrajectoryDataset directory (default: synthetic)")
    p.add_argument("--obs-key", default="observation/state", help="state key the models read ('/'-nested)")
    p.add_argument("--num-demos", type=int, default=80, help="synthetic demonstrations to generate")
    p.add_argument("--chunk", type=int, default=8, help="chunk size H (also the filter window)")
    p.add_argument("--slice-len", type=int, default=16, help="slice length of the critic's training batches")
    p.add_argument("--batch", type=int, default=16, help="slices per batch")
    p.add_argument("--steps", type=int, default=3000, help="gradient steps per model")
    p.add_argument("--gamma", type=float, default=0.99, help="discount")
    p.add_argument("--atoms", type=int, default=51, help="categorical atoms")
    p.add_argument("--hidden", type=int, default=128, help="hidden width of the MLPs")
    p.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate of the critics and actors")
    p.add_argument("--tau", type=float, default=0.01, help="soft target-network update rate")
    p.add_argument("--models", default="distributional,scalar,regression",
                   help="comma-separated subset of the progress models to train and report")
    p.add_argument("--delta", type=float, default=0.1, help="δ of the drop filter")
    p.add_argument("--label-horizon", type=int, default=None,
                   help="dilate labels over the chunk (default: --chunk; 1 = step to step)")
    p.add_argument("--plot", default=None, help="where to save the progress plot (default: temp dir)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu", help="where the models train and score")
    args = p.parse_args()
    torch.manual_seed(args.seed)
    torch.set_num_threads(min(torch.get_num_threads(), 2))
    obs_key = parse_key(args.obs_key)
    work = Path(tempfile.mkdtemp(prefix="filter_quality_"))
    root = work / "data"
    if args.dataset is None:
        trajs, meta = waypoint_demonstrations(args.num_demos, seed=args.seed)
        ds = TrajectoryDataset.create(root, trajs, meta, env_id="synthetic-waypoints")
    else:
        shutil.copytree(args.dataset, root)
        ds = TrajectoryDataset(root)
    add_hindsight_failures(ds, drop_annotations=True)
    ds = TrajectoryDataset(root)
    obs_dim = ds.schema["/".join(obs_key) if isinstance(obs_key, tuple) else obs_key]["shape"][-1]
    act_dim = ds.schema["action"]["shape"][-1]
    print(f"dataset: {ds}")
    H = args.chunk
    support = CategoricalSupport(num_atoms=args.atoms)
    models = {}
    wanted = [m.strip() for m in args.models.split(",") if m.strip()]
    unknown = set(wanted) - {"distributional", "scalar", "regression"}
    if unknown or not wanted:
        raise SystemExit(f"--models: unknown or empty selection {sorted(unknown) or args.models!r}")
    if "distributional" in wanted:
        t0 = time.time()
        models["distributional"] = (train_distributional(ds, obs_key, obs_dim, act_dim, args), support,
                                    "state_action_value_logits")
        print(f"trained distributional critic in {time.time() - t0:.0f}s")
    if "scalar" in wanted:
        t0 = time.time()
        models["scalar"] = (train_scalar(ds, obs_key, obs_dim, act_dim, args), None, "state_action_value")
        print(f"trained scalar TD3+BC critic in {time.time() - t0:.0f}s")
    if "regression" in wanted:
        t0 = time.time()
        reg = TensorDictModule(RegressionProgressModel(obs_dim, hidden=(args.hidden,) * 2),
                               in_keys=[obs_key], out_keys=["progress_regression"]).to(args.device)
        fit_regression_progress(reg, ds, steps=args.steps, batch_size=args.batch * args.slice_len, lr=1e-3)
        models["regression"] = (reg, None, "progress_regression")
        print(f"trained regression progress model in {time.time() - t0:.0f}s")

    table = {}
    label_h = args.label_horizon or H
    for name, (model, sup, value_key) in models.items():
        scorer = ProgressScorer(model, chunk_size=H, support=sup).set_keys(value=value_key)
        scorer(ds, key=f"progress_{name}")
        filter_dataset(ds, horizon=H, delta=args.delta, progress_key=f"progress_{name}",
                       mask_key=f"suboptimal_{name}", drop_key=f"drop_{name}")
        table[name] = filter_report(ds, drop_key=f"drop_{name}", mask_key=f"suboptimal_{name}",
                                    label_horizon=label_h)

    first = next(iter(table.values()))
    print(f"\nfilter quality (δ={args.delta}, window H={H}, labels dilated over {label_h} steps, "
          f"{first['steps']} labelled steps, {first['positives']} positive)")
    print(f"{'model':<16}{'precision':>10}{'recall':>10}{'F1':>10}{'AUROC':>10}{'flagged':>10}")
    for name, r in table.items():
        print(f"{name:<16}{r['precision']:>10.3f}{r['recall']:>10.3f}{r['f1']:>10.3f}{r['auroc']:>10.3f}{r['flagged']:>10d}")

    # the paper's figure: a successful trajectory with retries and labelled mistakes
    meta = ds.metadata
    pick = next((i for i, m in enumerate(meta) if m.success and len(m.retry_keyframes) >= 2),
                next((i for i, m in enumerate(meta) if m.retry_keyframes), 0))
    traj = ds.trajectory(pick)
    plot_path = args.plot or str(work / "progress.png")
    main_model = next(iter(table))
    labels = {"distributional": "distributional", "scalar": "scalar TD3+BC", "regression": "regression t/T"}
    plot_progress(plot_path, traj[f"progress_{main_model}"], retry_keyframes=meta[pick].retry_keyframes,
                  labels=traj["suboptimal_label"], flagged=traj[f"suboptimal_{main_model}"],
                  main_label=f"progress ρ ({labels[main_model]})",
                  others={labels[k]: traj[f"progress_{k}"] for k in table if k != main_model},
                  title=f"trajectory {pick}: progress, retry keyframes, labelled mistakes (δ={args.delta})")
    print(f"progress plot: {plot_path}")
    print(json.dumps({"delta": args.delta, "chunk": H, **{k: {m: round(v, 4) if isinstance(v, float) else v
                                                             for m, v in r.items()} for k, r in table.items()}}))


if __name__ == "__main__":
    main()
