"""Data-pipeline throughput: progress scoring, and dual- vs single-buffer replay sampling.

1. **Progress scoring** of a memory-mapped dataset with a state-only MLP chunk
   critic (:class:`~torchrl_grrl.modules.mlp_chunk.MLPChunkCritic`), streamed in
   blocks by :class:`~torchrl_grrl.data.progress.ProgressScorer` and stored as
   an annotation: transitions/s, and its ratio to the bare critic forward pass
   on the same (pre-chunked, in-memory) inputs measured in this run (the full-chunk
   head alone, :func:`~torchrl_grrl.modules.full_chunk_head_only`, as the scorer asks).
2. **Replay sampling**: :class:`~torchrl_grrl.data.replay.DualReplayBuffer`
   (half the data off-policy, half on-policy over two versions) against one
   TorchRL ``TensorDictReplayBuffer`` holding the same transitions, both with
   ``SliceSampler(output_layout="batch_time", span=True)`` + ``MarkSliceEnds``
   + ``ActionChunkTransform``:
   the ratio of their sampling times (goal <= 1.25).

Ends with one JSON line holding ``dual_over_single_sample`` and
``progress_transitions_per_s`` (and ``cpu``, the machine). ``--profile`` adds where each sampling call
spends its time (the functions with the most cumulative time, from cProfile).

    python benchmarks/bench_replay.py [--steps 100000] [--reps 200] [--profile]
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.envs.transforms import ActionChunkTransform, Compose

from torchrl_grrl.data.dataset import TrajectoryDataset, TrajectoryMetadata
from torchrl_grrl.data.progress import ProgressScorer
from torchrl_grrl.data.replay import DualReplayBuffer, MarkSliceEnds
from torchrl_grrl.modules import full_chunk_head_only
from torchrl_grrl.modules.mlp_chunk import MLPChunkCritic
from torchrl_grrl.value import CategoricalSupport

from machine_info import cpu_description

STATE = ("observation", "state")


def trajectories(num, length, state_dim, action_dim, seed=0):
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(num):
        T = length
        last = torch.arange(T).eq(T - 1).unsqueeze(-1)
        out.append(TensorDict({
            STATE: torch.randn(T, state_dim, generator=g),
            "action": torch.rand(T, action_dim, generator=g) * 2 - 1,
            ("next", STATE): torch.randn(T, state_dim, generator=g),
            ("next", "reward"): last.float(),
            ("next", "done"): last.clone(),
            ("next", "terminated"): last.clone(),
        }, [T]))
    return out


def best_of(fn, reps, rounds=3):
    best = float("inf")
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(reps):
            fn()
        best = min(best, (time.perf_counter() - t0) / reps)
    return best


def interleaved_medians(fn_a, fn_b, reps):
    """Median time per call of two functions timed alternately (robust to a shared, busy machine)."""
    ta, tb = [], []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn_a()
        t1 = time.perf_counter()
        fn_b()
        t2 = time.perf_counter()
        ta.append(t1 - t0)
        tb.append(t2 - t1)
    return float(torch.tensor(ta).median()), float(torch.tensor(tb).median())


def profile_calls(name: str, fn, reps: int, top: int = 12) -> None:
    """Print the functions ``fn`` spends the most cumulative time in, per call."""
    import cProfile
    import pstats

    prof = cProfile.Profile()
    prof.enable()
    for _ in range(reps):
        fn()
    prof.disable()
    stats = pstats.Stats(prof)
    total = stats.total_tt
    rows = sorted(stats.stats.items(), key=lambda kv: kv[1][3], reverse=True)
    print(f"profile, {name}: {total / reps * 1e3:.2f} ms of Python time per call; by cumulative time:")
    shown = 0
    for (path, line, func), (_, ncalls, _, cum, _) in rows:
        if func in ("<lambda>", "profile_calls") or path == "~":
            continue
        where = f"{Path(path).parent.name}/{Path(path).name}:{line}"
        print(f"  {cum / reps * 1e3:7.3f} ms {ncalls / reps:6.1f} calls  {func} ({where})")
        shown += 1
        if shown == top:
            break


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=100_000, help="transitions in the scored dataset")
    p.add_argument("--traj-len", type=int, default=200, help="steps per trajectory")
    p.add_argument("--state-dim", type=int, default=32, help="state size (a bimanual robot's proprioception)")
    p.add_argument("--action-dim", type=int, default=14, help="per-step action size")
    p.add_argument("--chunk", type=int, default=16, help="chunk size H")
    p.add_argument("--hidden", type=int, default=256, help="critic MLP width")
    p.add_argument("--block", type=int, default=8192, help="rows per scoring block")
    p.add_argument("--replay-steps", type=int, default=40_000, help="transitions in the replay buffers")
    p.add_argument("--slices", type=int, default=64, help="slices per replay sample")
    p.add_argument("--slice-len", type=int, default=17, help="steps per slice (chunk + 1)")
    p.add_argument("--reps", type=int, default=100, help="samples per timing round")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--profile", action="store_true", help="where each sampling call spends its time (cProfile)")
    args = p.parse_args(argv)
    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    H = args.chunk
    print(cpu_description())

    # ---------------------------------------------------------------- progress scoring
    root = tempfile.mkdtemp(prefix="bench_replay_") + "/data"
    n_traj = max(1, args.steps // args.traj_len)
    trajs = trajectories(n_traj, args.traj_len, args.state_dim, args.action_dim)
    ds = TrajectoryDataset.create(root, trajs, [TrajectoryMetadata("task", True)] * n_traj)
    del trajs
    critic = TensorDictModule(
        MLPChunkCritic(args.state_dim, args.action_dim, H, num_atoms=51, hidden=(args.hidden, args.hidden)),
        in_keys=[STATE, ("vla_action", "chunk")], out_keys=["state_action_value_logits"])
    support = CategoricalSupport(num_atoms=51)
    scorer = ProgressScorer(critic, chunk_size=H, support=support, block_size=args.block)
    scorer(TrajectoryDataset(root))  # warm-up
    t0 = time.perf_counter()
    scorer(TrajectoryDataset(root))
    t_score = time.perf_counter() - t0
    n = len(ds)
    progress_tps = n / t_score
    # baseline: the bare critic forward on in-memory, pre-chunked blocks of the same size
    rows = ds.data[: args.block].clone()
    chunked = ActionChunkTransform(H)(rows.select("action", ("next", "done")).unsqueeze(0))[0]
    state, chunk = rows[STATE], chunked["vla_action", "chunk"]
    with torch.no_grad(), full_chunk_head_only():
        t_fwd = best_of(lambda: support.mean(critic.module(state, chunk)[..., -1, :]), reps=3, rounds=2)
    forward_tps = args.block / t_fwd
    print(f"progress scoring: {n} transitions in {t_score:.2f}s = {progress_tps:,.0f} transitions/s "
          f"(bare critic forward: {forward_tps:,.0f}/s; scorer / forward = {progress_tps / forward_tps:.2f})")

    # ---------------------------------------------------------------- replay sampling
    n_rep = max(4, args.replay_steps // args.traj_len)
    data = trajectories(n_rep, args.traj_len, args.state_dim, args.action_dim, seed=1)
    # the same sampler configuration as each DualReplayBuffer member, the same post-processing
    single = TensorDictReplayBuffer(
        storage=LazyTensorStorage(args.replay_steps + args.traj_len),
        sampler=SliceSampler(slice_len=args.slice_len, traj_key="episode", output_layout="batch_time",
                             strict_length=False, span=True, cache_values=True),
        batch_size=args.slices * args.slice_len,
    )
    prepare = Compose(MarkSliceEnds(), ActionChunkTransform(H))
    for i, traj in enumerate(data):
        traj = traj.clone()
        traj["episode"] = torch.full((traj.shape[0],), i)
        single.extend(traj)
    half = n_rep // 2
    dual = DualReplayBuffer(slice_len=args.slice_len, off_policy_capacity=args.replay_steps + args.traj_len,
                            on_policy_capacity=args.replay_steps + args.traj_len,
                            transform=ActionChunkTransform(H))
    dual.warm_start(torch.cat(data[:half]), policy_version=0)
    quarter = (n_rep - half) // 2
    dual.extend(torch.cat(data[half:half + quarter]), policy_version=1)
    dual.extend(torch.cat(data[half + quarter:]), policy_version=2)
    assert len(dual) == len(single), (len(dual), len(single))
    assert dual.on_policy_versions == [1, 2]
    for _ in range(5):  # warm caches
        prepare(single.sample())
        dual.sample(args.slices)
    t_single, t_dual = interleaved_medians(lambda: prepare(single.sample()), lambda: dual.sample(args.slices),
                                           args.reps)
    ratio = t_dual / t_single
    print(f"replay sampling ({args.slices} slices x {args.slice_len} steps, chunk {H}, {len(single)} transitions): "
          f"single {t_single * 1e3:.2f} ms, dual {t_dual * 1e3:.2f} ms, dual / single = {ratio:.2f} (goal <= 1.25)")
    if args.profile:
        profile_calls("single buffer + transforms", lambda: prepare(single.sample()), args.reps)
        profile_calls("DualReplayBuffer.sample", lambda: dual.sample(args.slices), args.reps)
    headline = {
        "dual_over_single_sample": round(ratio, 3),
        "progress_transitions_per_s": round(progress_tps, 1),
        "progress_scorer_over_bare_forward": round(progress_tps / forward_tps, 3),
        "single_sample_ms": round(t_single * 1e3, 3),
        "dual_sample_ms": round(t_dual * 1e3, 3),
        "dataset_transitions": n,
        "cpu": cpu_description(),
    }
    print(json.dumps(headline))
    return headline


if __name__ == "__main__":
    main()
