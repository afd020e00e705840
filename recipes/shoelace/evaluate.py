"""Stage 5: evaluate every offline (variant, training seed) on the same fixed layouts, per task stage.

    python -m recipes.shoelace.evaluate [key=value ...]

Every policy of ``train_policy`` (each variant, each of ``train_policy.seeds``) runs
``evaluate.episodes`` episodes on ``evaluate.workers`` parallel simulators (TorchRL
``ParallelEnv``), receding-horizon execution (:class:`torchrl_grrl.deploy.RecedingHorizonExecutor`,
optionally through the trajectory optimiser), once per ``evaluate.noise`` pass: ``zero`` (ε = 0,
the headline) and/or ``sample`` (ε ~ N(0, I)). The layouts are seeded from ``evaluate.seed``, so
episode ``j`` is the same layout for every policy and pass: the report pairs rows on them.

Outputs, per (variant, seed, noise), ``<run>/evaluate/<variant>/seed_<s>_<noise>.json``
(resumable: a file that exists is not evaluated again) with ``summary`` (per-stage rates, Wilson 95%
intervals), ``episodes`` (one record per layout: ``layout``, ``env_seed``, the stage flags, ``success``,
``length``, ``failure``) and ``clips`` (the actions of the first success and the first failure, for
the report's videos); then ``results.json``::

    {"best": variant,              # best variant by mean ε = 0 rates (success, then deeper stages)
     "episodes": n, "seed": evaluate.seed, "noise": [...], "seeds": [...],
     "policies": {variant: {"summary": pooled ε = 0 summary over the seeds,
                            "policy": "train_policy/<variant>/policy_model.pt" (the online stages' one:
                                      the first seed's),
                            "steer_seed": first seed,
                            "seeds": {"<s>": {"policy": "train_policy/<variant>/seed_<s>/policy_model.pt",
                                              "noise": {"zero": {"file": ..., "success": rate}, ...}}}}}}

Paths are relative to the run directory. In pixel mode also ``frames_<variant>.png`` strips of the
first episode (first seed, first pass).
"""
from __future__ import annotations

import json
import time

import torch

from recipes.shoelace.models import load_model
from recipes.shoelace.rollouts import env_facts, evaluate_policy, summarize_records
from recipes.shoelace.rundir import require_done, run_dir, stage_dir, stage_main, StagePaused
from torchrl_grrl.io import write_json_atomic


def best_key(summary: dict, index: int) -> tuple:
    """Rank policies by success, then by the deepest task stages reached (pulled tight, handed over,
    threaded, picked), then by pipeline order: with no successes the policy that gets furthest is steered."""
    stages = ("success", "pulled_tight", "handed_over", "threaded", "picked")
    return (*(summary[k]["rate"] for k in stages), index)


def result_path(cfg, variant: str, seed: int, noise: str):
    """``<run>/evaluate/<variant>/seed_<seed>_<noise>.json``."""
    return stage_dir(cfg, "evaluate") / variant / f"seed_{int(seed)}_{noise}.json"


def run(cfg) -> dict:
    from torchrl_grrl.modules import flow_policy

    require_done(cfg, "train_policy", "evaluate")
    out = stage_dir(cfg, "evaluate")
    run_root = run_dir(cfg)
    facts = env_facts(cfg)
    device = torch.device(cfg.device)
    seeds = [int(s) for s in cfg.train_policy.seeds]
    noises = list(cfg.evaluate.noise)
    episodes, layout_seed = int(cfg.evaluate.episodes), int(cfg.evaluate.seed)
    policies = {}
    limit = cfg.evaluate.get("time_limit_min")
    t0, todo = time.perf_counter(), [(n, v, s) for n in noises for v in cfg.train_policy.variants for s in seeds]
    # pass-major order: every policy's ε = 0 pass is done before any sampled-ε pass (a study part that
    # stops early has the headline rows complete)
    for noise in noises:
        for variant in cfg.train_policy.variants:
            for seed in seeds:
                path = result_path(cfg, variant, seed, noise)
                policy_rel = f"train_policy/{variant}/seed_{seed}/policy_model.pt"
                entry = policies.setdefault(variant, {"seeds": {}}).setdefault("seeds", {}).setdefault(
                    str(seed), {"policy": policy_rel, "noise": {}})
                if path.is_file():  # resume: this (policy, pass) was evaluated already
                    res = json.loads(path.read_text())
                else:
                    path.parent.mkdir(parents=True, exist_ok=True)
                    model = load_model(run_root / policy_rel).to(device).eval()
                    first = seed == seeds[0] and noise == noises[0]
                    # the sampled-ε draws: the same stream for every policy, whatever was evaluated (or resumed) before
                    torch.manual_seed(layout_seed)
                    res = evaluate_policy(cfg, flow_policy(model, noise=noise), facts,
                                          name=f"{variant} seed {seed} ε={noise}", episodes=episodes, seed=layout_seed,
                                          frames_path=out / f"frames_{variant}.png" if cfg.env.pixels and first
                                          else None)
                    write_json_atomic(path, res)
                    left = sum(not result_path(cfg, *t[1:], t[0]).is_file() for t in todo)
                    if limit is not None and left and time.perf_counter() - t0 > 60 * float(limit):
                        raise StagePaused(f"evaluate.time_limit_min={limit} reached with {len(todo) - left} of "
                                          f"{len(todo)} (variant, seed, noise) evaluations done")
                entry["noise"][noise] = {"file": str(path.relative_to(run_root)),
                                         "success": res["summary"]["success"]["rate"],
                                         "records": res["episodes"]}
    headline = noises[0]
    for variant, p in policies.items():
        records = [r for s in seeds for r in p["seeds"][str(s)]["noise"][headline]["records"]]
        p["summary"] = summarize_records(records)  # pooled over the seeds (rates = mean over seeds)
        p["policy"] = f"train_policy/{variant}/policy_model.pt"
        p["steer_seed"] = seeds[0]
        for s in p["seeds"].values():
            for v in s["noise"].values():
                v.pop("records")
    order = list(cfg.train_policy.variants)
    best = max(order, key=lambda v: best_key(policies[v]["summary"], order.index(v)))
    write_json_atomic(out / "results.json", {"best": best, "episodes": episodes, "seed": layout_seed,
                                             "noise": noises, "seeds": seeds, "policies": policies})
    parts = ", ".join(f"{v} {p['summary']['success']['rate']:.0%} (picked {p['summary']['picked']['rate']:.0%})"
                      for v, p in policies.items())
    return {"line": f"success at ε={headline} over {episodes} layouts x {len(seeds)} seeds: {parts}; best: {best}",
            "best": best, "success": {v: p["summary"]["success"]["rate"] for v, p in policies.items()}}


def main(argv=None):
    return stage_main("evaluate", run, argv)


if __name__ == "__main__":
    main()
