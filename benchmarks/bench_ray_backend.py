"""The rollout stages' two backends on one machine: ``collector.backend=local`` against ``ray``.

Measures, in one process and on the same episodes:

* evaluation (``run_episodes``): ``--episodes`` fixed layouts of a small fixed policy (the middle of
  the action box plus a little of the chunk's noise), in the local spawn pool of ``--workers``
  processes and as Ray tasks on a local cluster of ``--workers`` CPUs; each backend once cold (pool
  spawn / Ray workers starting and importing) and ``--repeats`` times warm; the records and actions
  of both are checked equal;
* collection (``make_collector``): ``--batches`` batches of ``--workers`` x ``--steps`` steps of the
  same policy, TorchRL's ``Collector`` over the local ``ParallelEnv`` against its ``RayCollector``
  (weights pushed before every batch), construction and collection timed apart.

Usage::

    python benchmarks/bench_ray_backend.py [--workers 2] [--episodes 8] [--max-steps 100] [--repeats 2]
                                           [--steps 50] [--batches 4]

Prints the timings, then one JSON line: ``{"eval_s": {backend: {"cold", "warm"}}, "eval_equal",
"collect": {backend: {"build_s", "steps_per_s"}}, "ray_init_s", "workers", "episodes", "max_steps",
"load_before", "load_after", "cpus"}`` (``load_*``: the 1-minute load average).
"""
from __future__ import annotations

import argparse
import json
import os
import time

import torch


def policy(facts):
    from tensordict.nn import TensorDictModule

    A = facts["action_dim"]
    layer = torch.nn.Linear(A, A)
    with torch.no_grad():
        layer.weight.copy_(0.05 * torch.eye(A))
        layer.bias.copy_(0.5 * (facts["low"] + facts["high"]))
    return TensorDictModule(layer, in_keys=["noise"], out_keys=[("vla_action", "chunk")])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--max-steps", type=int, default=100)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--batches", type=int, default=4)
    args = p.parse_args(argv)

    import ray
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from recipes.shoelace.config import load_config, validate
    from recipes.shoelace.rollouts import env_facts, make_executor, run_episodes
    from recipes.shoelace.steering_setup import close_collector, make_collector

    load_before = os.getloadavg()[0]
    cfgs = {b: validate(load_config([f"task.max_steps={args.max_steps}", f"collector.backend={b}"]))
            for b in ("local", "ray")}
    facts = env_facts(cfgs["local"])
    executor = make_executor(cfgs["local"], policy(facts), facts)
    t0 = time.perf_counter()
    ray.init(address="local", num_cpus=args.workers, include_dashboard=False, log_to_driver=False)
    ray_init_s = time.perf_counter() - t0

    eval_s, outputs = {}, {}
    for backend, cfg in cfgs.items():
        times = []
        for _ in range(1 + args.repeats):
            actions = []
            t0 = time.perf_counter()
            records, _ = run_episodes(cfg, executor, episodes=args.episodes, seed=1000, workers=args.workers,
                                      desc=f"evaluate ({backend})", actions_out=actions)
            times.append(time.perf_counter() - t0)
        outputs[backend] = records, actions
        eval_s[backend] = {"cold": round(times[0], 2), "warm": round(min(times[1:]), 2)}
        print(f"evaluate {backend}: {args.episodes} episodes cold {times[0]:.1f} s, warm {min(times[1:]):.1f} s")
    (rec_l, act_l), (rec_r, act_r) = outputs["local"], outputs["ray"]
    equal = rec_l == rec_r and all(torch.equal(a, b) for a, b in zip(act_l, act_r))
    print(f"same records and actions: {equal}")

    class _Agent:  # make_collector reads the executor and nothing else when a policy is given
        executor = None

    collect = {}
    for backend, cfg in cfgs.items():
        t0 = time.perf_counter()
        collector = make_collector(cfg, _Agent, workers=args.workers, seed=7, steps_per_env=args.steps,
                                   policy=executor, what="bench")
        build = time.perf_counter() - t0
        frames = 0
        try:
            with set_exploration_type(ExplorationType.RANDOM):
                it = iter(collector)
                next(it)  # the first batch includes the workers' first resets
                t0 = time.perf_counter()
                for _ in range(args.batches):
                    frames += next(it).numel()
                run = time.perf_counter() - t0
        finally:
            close_collector(collector)
        collect[backend] = {"build_s": round(build, 2), "steps_per_s": round(frames / run, 1)}
        print(f"collect {backend}: built in {build:.1f} s, {frames / run:.0f} env steps/s")
    ray.shutdown()
    out = {"eval_s": eval_s, "eval_equal": bool(equal), "collect": collect, "ray_init_s": round(ray_init_s, 2),
           "workers": args.workers, "episodes": args.episodes, "max_steps": args.max_steps,
           "load_before": round(load_before, 2), "load_after": round(os.getloadavg()[0], 2),
           "cpus": os.cpu_count()}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
