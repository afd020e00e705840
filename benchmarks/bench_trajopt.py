"""Trajectory optimizer cost vs one policy sampling call (issue 6, acceptance 1).

Times ``TrajectoryOptimizer`` (H=16, A=14, jerk weight 10, box bounds [-1, 1],
position-continuity bound 0.25) on batches of chunks and divides by the time of
one sampling call of a small flow policy (TorchRL's ``FlowMatchingModel``, an
MLP 64+224+1 -> 256 -> 256 -> 224, 10 Euler steps) on the same batch, both
measured in this run, single-threaded, median of repeats.

Chunks are smooth continuations of the executed history plus noise (what a
trained policy emits), in two regimes:

* ``inactive``: the chunk stays inside the bounds -- the common case; the
  solve is the cached-factor matrix product plus the feasibility check;
* ``active``: the motion touches the bounds (amplitude 1.0), so about a third of the
  per-dimension problems is bound-constrained: most have one or two entries at a bound at their
  optimum and are solved in closed form with those entries held (the most violated first), the
  rest by PDAS. The same problems are also timed with PDAS alone (``max_closed_form=0``, the
  solver before the closed-form step) as the in-run baseline.

Headline (last line, JSON): ``solve_over_policy_call`` and
``solve_us_per_chunk`` for the inactive regime at batch 64,
``active_solve_over_policy_call`` (and its ``active_constrained_fraction``,
``active_closed_form_fraction``, ``active_pdas_solve_over_policy_call``) for
the active one; every batch size and regime are in the same JSON object, and ``cpu`` (the machine:
the ratios compare only on the same CPU).

``--profile`` adds, at the headline batch and for both regimes (the chunks the headline timed), where a
solve spends its time: the host (NumPy) solve of the bound-constrained problems by part, the batch's part
(the matrix product and the bound bookkeeping: in NumPy for CPU chunks, see
``TrajectoryOptimizer._solve_time_major``), and the PyTorch operators (profiler, self CPU time) with how
many it dispatches per solve.

Usage: ``python benchmarks/bench_trajopt.py [--repeats 30] [--batches 1 16 64 256] [--profile]``
"""
from __future__ import annotations

import argparse
import json
import math
import time

import torch
from torch import nn
from torchrl.modules import FlowMatchingModel

from torchrl_grrl.deploy import TrajectoryOptimizer

from machine_info import cpu_description

H, A, OBS = 16, 14, 64
HEADLINE_BATCH = 64


def median_time(fn, repeats: int) -> float:
    for _ in range(3):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    times.sort()
    return times[len(times) // 2]


def smooth_chunks(batch: int, amplitude: float, generator: torch.Generator):
    """History [B, 3, A] and chunk [B, H, A] on one sinusoid per dim, plus noise."""
    t = torch.arange(-3, H, dtype=torch.float32) / H
    phase = torch.rand(batch, 1, A, generator=generator) * 2 * math.pi
    freq = 1.0 + 2.0 * torch.rand(batch, 1, A, generator=generator)
    y = amplitude * torch.sin(freq * t[None, :, None] + phase)
    hist = y[:, :3].clamp(-1, 1)
    chunk = y[:, 3:] + 0.02 * torch.randn(batch, H, A, generator=generator)
    return chunk, hist


def profile_solve(opt, chunk, hist, repeats: int, top: int = 10) -> None:
    """Print where one solve spends its time: the bound-constrained problems' host solve by part
    (``box_qp``: closed form, PDAS's equality-constrained steps, the rest), then the PyTorch operators
    of the whole solve and how many it dispatches."""
    import functools

    from torch.profiler import ProfilerActivity, profile

    from torchrl_grrl.deploy import box_qp, trajopt

    spent = {"host box-QP solve (total)": 0.0, "  closed form (one or two bound entries)": 0.0,
             "  equality-constrained steps (PDAS / fallback)": 0.0, "  primal active-set fallback": 0.0}
    names = {"host box-QP solve (total)": (trajopt, "solve_box_qp"),
             "  closed form (one or two bound entries)": (box_qp, "_closed_form"),
             "  equality-constrained steps (PDAS / fallback)": (box_qp, "_eqp"),
             "  primal active-set fallback": (box_qp, "_primal_active_set")}
    originals = {part: getattr(mod, name) for part, (mod, name) in names.items()}

    def timed(part, fn):
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                spent[part] += time.perf_counter() - t0
        return wrapper

    total = 0.0
    try:
        for part, (mod, name) in names.items():
            setattr(mod, name, timed(part, originals[part]))
        for _ in range(repeats):
            t0 = time.perf_counter()
            opt(chunk, hist)
            total += time.perf_counter() - t0
    finally:
        for part, (mod, name) in names.items():
            setattr(mod, name, originals[part])
    print(f"  {total / repeats * 1e6:8.0f} us per solve; by part:")
    for part, sec in spent.items():
        print(f"    {part:48s} {sec / repeats * 1e6:8.0f} us {sec / total:6.1%}")
    host = spent["host box-QP solve (total)"]
    print(f"    {'the batch (products, bounds, gathers, scatter)':48s} {(total - host) / repeats * 1e6:8.0f} us "
          f"{(total - host) / total:6.1%}")
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(repeats):
            opt(chunk, hist)
    events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    op_total = sum(e.self_cpu_time_total for e in events)
    # views (as_strided, view, select, ...) cost almost nothing each; count the rest as dispatched work
    calls = sum(e.count for e in events if e.self_cpu_time_total / max(e.count, 1) > 1.0)
    print(f"  {op_total / repeats:8.0f} us of PyTorch operator time per solve, {calls / repeats:.0f} operator calls "
          f"of > 1 us each; top operators:")
    for e in events[:top]:
        print(f"    {e.key:36s} {e.self_cpu_time_total / repeats:8.0f} us {e.self_cpu_time_total / op_total:6.1%} "
              f"{e.count / repeats:6.1f} calls")


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16, 64, 256])
    parser.add_argument("--profile", action="store_true", help="where the solve's time goes, at the headline batch")
    args = parser.parse_args(argv)
    if HEADLINE_BATCH not in args.batches:
        args.batches.append(HEADLINE_BATCH)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)

    net = nn.Sequential(
        nn.Linear(OBS + H * A + 1, 256), nn.SiLU(), nn.Linear(256, 256), nn.SiLU(), nn.Linear(256, H * A)
    )
    policy = FlowMatchingModel(net, H * A, num_steps=10)
    opt = TrajectoryOptimizer(H, A, jerk_weight=10.0, low=-1.0, high=1.0, max_joint_step=0.25)
    pdas = TrajectoryOptimizer(H, A, jerk_weight=10.0, low=-1.0, high=1.0, max_joint_step=0.25, max_closed_form=0)

    cpu = cpu_description()
    print(cpu)
    rows = {}
    with torch.no_grad():
        for batch in sorted(args.batches):
            obs = torch.randn(batch, OBS, generator=gen)
            noise = torch.randn(batch, H * A, generator=gen)
            policy_s = median_time(lambda: policy(obs, noise), args.repeats)
            row = {"policy_call_us": policy_s * 1e6}
            timed = {}
            for regime, amplitude in (("inactive", 0.6), ("active", 1.0)):
                chunk, hist = timed[regime] = smooth_chunks(batch, amplitude, gen)
                _, info = opt.solve(chunk, hist)
                solve_s = median_time(lambda: opt(chunk, hist), args.repeats)
                row[regime] = {
                    "solve_us": solve_s * 1e6,
                    "solve_us_per_chunk": solve_s * 1e6 / batch,
                    "solve_over_policy_call": solve_s / policy_s,
                    "constrained_fraction": info.num_constrained / info.num_problems,
                    "closed_form_fraction": info.num_closed_form / max(info.num_constrained, 1),
                    "active_set_iterations": info.active_set_iterations,
                }
                if regime == "active":  # the same problems by PDAS alone (no closed-form step)
                    pdas_s = median_time(lambda: pdas(chunk, hist), args.repeats)
                    row[regime]["pdas_solve_over_policy_call"] = pdas_s / policy_s
                    row[regime]["pdas_active_set_iterations"] = pdas.solve(chunk, hist)[1].active_set_iterations
            rows[batch] = row
            print(
                f"batch {batch:4d}: policy {row['policy_call_us']:9.0f} us | "
                + " | ".join(
                    f"{r}: solve {row[r]['solve_us']:8.0f} us "
                    f"({row[r]['solve_us_per_chunk']:7.1f} us/chunk, "
                    f"{100 * row[r]['constrained_fraction']:4.1f}% constrained) "
                    f"ratio {row[r]['solve_over_policy_call']:.3f}"
                    for r in ("inactive", "active")
                )
                + f" (PDAS alone {row['active']['pdas_solve_over_policy_call']:.3f}; "
                f"{100 * row['active']['closed_form_fraction']:.1f}% of the constrained problems in closed form)"
            )
            if args.profile and batch == HEADLINE_BATCH:
                for regime, (chunk, hist) in timed.items():  # the chunks the headline timed
                    print(f"profile, batch {batch}, {regime} regime:")
                    profile_solve(opt, chunk, hist, args.repeats)
    head = rows[HEADLINE_BATCH]["inactive"]
    active = rows[HEADLINE_BATCH]["active"]
    headline = {
        "solve_over_policy_call": round(head["solve_over_policy_call"], 4),
        "active_solve_over_policy_call": round(active["solve_over_policy_call"], 4),
        "active_constrained_fraction": round(active["constrained_fraction"], 4),
        "active_pdas_solve_over_policy_call": round(active["pdas_solve_over_policy_call"], 4),
        "active_closed_form_fraction": round(active["closed_form_fraction"], 4),
        "solve_us_per_chunk": round(head["solve_us_per_chunk"], 2),
        "headline_batch": HEADLINE_BATCH,
        "horizon": H,
        "action_dim": A,
        "cpu": cpu,
        "by_batch": {
            str(b): {
                "policy_call_us": round(r["policy_call_us"], 1),
                **{
                    f"{reg}_{k}": round(v, 4)
                    for reg in ("inactive", "active")
                    for k, v in r[reg].items()
                },
            }
            for b, r in rows.items()
        },
    }
    print(json.dumps(headline))
    return headline


if __name__ == "__main__":
    main()
