"""Stage 5: evaluate every offline policy on the same fixed-seed episodes, per task stage.

    python -m recipes.shoelace.evaluate [key=value ...]

``evaluate.episodes`` episodes per policy on ``evaluate.workers`` parallel simulators (TorchRL
``ParallelEnv``), receding-horizon execution (:class:`torchrl_grrl.deploy.RecedingHorizonExecutor`,
optionally through the trajectory optimiser). Reports, per policy, the rate of episodes that
picked the correct lace end, threaded the correct eyelet, handed over, pulled tight, and succeeded,
each with a Wilson 95% interval. Outputs ``<run>/evaluate/<variant>.json`` (resumable per policy),
``results.json`` and, in pixel mode, ``frames_<variant>.png`` strips of the first episode.
"""
from __future__ import annotations

import json

import torch

from recipes.shoelace.models import load_model
from recipes.shoelace.rollouts import env_facts, evaluate_policy
from recipes.shoelace.rundir import require_done, run_dir, stage_dir, stage_main
from torchrl_grrl.io import write_json_atomic


def best_key(summary: dict, index: int) -> tuple:
    """Rank policies by success, then by the deepest task stages reached (pulled tight, handed over,
    threaded, picked), then by pipeline order: with no successes the policy that gets furthest is steered."""
    stages = ("success", "pulled_tight", "handed_over", "threaded", "picked")
    return (*(summary[k]["rate"] for k in stages), index)


def run(cfg) -> dict:
    from torchrl_grrl.modules import flow_policy

    require_done(cfg, "train_policy", "evaluate")
    out = stage_dir(cfg, "evaluate")
    facts = env_facts(cfg)
    device = torch.device(cfg.device)
    results = {}
    for variant in cfg.train_policy.variants:
        path = out / f"{variant}.json"
        if path.is_file():  # resume: this policy was evaluated already
            results[variant] = json.loads(path.read_text())
            continue
        model = load_model(run_dir(cfg) / "train_policy" / variant / "policy_model.pt").to(device).eval()
        res = evaluate_policy(cfg, flow_policy(model, noise=cfg.evaluate.noise), facts, name=variant,
                              episodes=int(cfg.evaluate.episodes), seed=int(cfg.evaluate.seed),
                              frames_path=out / f"frames_{variant}.png" if cfg.env.pixels else None)
        write_json_atomic(path, res)
        results[variant] = res
    order = list(cfg.train_policy.variants)
    best = max(order, key=lambda v: best_key(results[v]["summary"], order.index(v)))
    write_json_atomic(out / "results.json", {"best": best, "policies": results})
    parts = ", ".join(f"{v} {r['summary']['success']['rate']:.0%} (picked {r['summary']['picked']['rate']:.0%})"
                      for v, r in results.items())
    return {"line": f"success over {int(cfg.evaluate.episodes)} episodes: {parts}; best: {best}",
            "best": best, "success": {v: r["summary"]["success"]["rate"] for v, r in results.items()}}


def main(argv=None):
    return stage_main("evaluate", run, argv)


if __name__ == "__main__":
    main()
