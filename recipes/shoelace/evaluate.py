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

from recipes.shoelace.common import (
    env_facts,
    make_executor,
    read_done,
    require_done,
    run_dir,
    run_episodes,
    stage_dir,
    stage_main,
    summarize_records,
    write_json_atomic,
)
from recipes.shoelace.models import load_model


def save_frame_strip(frames: torch.Tensor, path, *, count: int = 8, title: str = "") -> None:
    """``count`` evenly spaced frames ``[T, 3, H, W]`` side by side as one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    idx = torch.linspace(0, frames.shape[0] - 1, min(count, frames.shape[0])).long()
    fig, axes = plt.subplots(1, len(idx), figsize=(1.6 * len(idx), 1.9))
    for ax, i in zip(list(axes) if len(idx) > 1 else [axes], idx.tolist()):
        ax.imshow(frames[i].permute(1, 2, 0).numpy())
        ax.set_title(f"t={i}", fontsize=7)
        ax.axis("off")
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    tmp = str(path) + ".tmp.png"
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    import os

    os.replace(tmp, path)


def evaluate_policy(cfg, policy, facts, *, name: str, episodes: int, seed: int, frames_path=None) -> dict:
    executor = make_executor(cfg, policy, facts)
    records, frames = run_episodes(cfg, executor, episodes=episodes, seed=seed, workers=int(cfg.evaluate.workers),
                                   desc=f"evaluate ({name})", keep_frames=frames_path is not None)
    if frames is not None and frames_path is not None:
        save_frame_strip(frames, frames_path, title=f"{name}: first evaluation episode")
    return {"summary": summarize_records(records), "episodes": records}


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
