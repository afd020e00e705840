"""Rollout speed of the shoe-lacing env in TorchRL's ``ParallelEnv``: how the parent waits for its workers.

TorchRL 0.15's ``ParallelEnv`` with shared buffers (its default, ``use_buffers=True``) has the parent
*spin-poll* shared-memory flags while the workers step; with ``use_buffers=False`` it blocks in
``select`` on the workers' pipes. On a machine with as many cores as workers the spinning parent takes
a core's share from the simulators. This measures a rollout of the same seeded random actions three
ways, in the same run, alternating ``--repeats`` times:

* ``serial``: ``SerialEnv(workers)`` in this process (the baseline: no parallelism, no waiting),
* ``spin``: ``ParallelEnv(workers, use_buffers=True)``,
* ``block``: ``ParallelEnv(workers, use_buffers=False)`` (what the recipes use).

Usage::

    python benchmarks/bench_batched_env.py [--workers 2] [--steps 300] [--repeats 2]

Prints env steps per second per mode and their ratios against ``serial``, then one JSON line:
``{"block_over_spin": speed-up of block over spin, "block_over_serial": ..., "spin_over_serial": ...,
"steps_per_s": {mode: s}, "workers", "steps", "repeats", "cpus"}``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from functools import partial

import torch


def _make(threads: int):
    torch.set_num_threads(threads)
    from bytemini import make_env

    return make_env()


def make(mode: str, workers: int):
    from torchrl.envs import EnvCreator, ParallelEnv, SerialEnv

    fn = partial(_make, 1)
    if mode == "serial":
        return SerialEnv(workers, fn)
    return ParallelEnv(workers, EnvCreator(fn), mp_start_method="spawn", use_buffers=(mode == "spin"))


def timed_rollout(env, steps: int, seed: int) -> float:
    """Seconds for ``steps`` batched steps of seeded random actions (episodes reset as they end)."""
    env.set_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    spec = env.full_action_spec[env.action_key]
    low, high = spec.space.low, spec.space.high
    td = env.reset()
    t0 = time.perf_counter()
    for _ in range(steps):
        # small moves around the middle of the action box: the arms stay in reach, as a policy's would
        td.set(env.action_key, (low + high) / 2 + 0.05 * (high - low) * (torch.rand(low.shape, generator=gen) - 0.5))
        _, td = env.step_and_maybe_reset(td)
    return time.perf_counter() - t0


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--repeats", type=int, default=2)
    a = p.parse_args(argv)
    for name in ("workers", "steps", "repeats"):
        if getattr(a, name) < 1:
            sys.exit(f"bench_batched_env: --{name} must be >= 1, got {getattr(a, name)}")
    torch.set_num_threads(1)
    modes = ("serial", "spin", "block")
    times = {m: [] for m in modes}
    for r in range(a.repeats):
        for m in modes:
            env = make(m, a.workers)
            try:
                timed_rollout(env, 5, seed=r)  # warm-up: workers started, first reset paid
                times[m].append(timed_rollout(env, a.steps, seed=100 + r))
            finally:
                env.close()
            print(f"repeat {r} {m:6s}: {a.steps * a.workers / times[m][-1]:7.1f} env steps/s", flush=True)
    speed = {m: a.steps * a.workers * len(times[m]) / sum(times[m]) for m in modes}
    print(f"\n{a.workers} workers, {a.steps} steps x {a.repeats} repeats, {os.cpu_count()} CPUs")
    for m in modes:
        print(f"  {m:6s}: {speed[m]:7.1f} env steps/s  ({speed[m] / speed['serial']:.2f}x serial)")
    out = {"block_over_spin": speed["block"] / speed["spin"], "block_over_serial": speed["block"] / speed["serial"],
           "spin_over_serial": speed["spin"] / speed["serial"], "steps_per_s": speed, "workers": a.workers,
           "steps": a.steps, "repeats": a.repeats, "cpus": os.cpu_count()}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
