"""Stage 6: rollouts of the best offline policy into the off-policy buffer; critic re-alignment.

    python -m recipes.shoelace.warmup [key=value ...]

The best offline policy (by evaluation success) runs with ``N(0, warmup.sigma^2 I)`` noise (the
steered policy with a zero noise predictor and exploration scale ``warmup.sigma``; 1 is exactly the
offline policy, less stays nearer its ε = 0 mode, where evaluation runs it) in a TorchRL
``Collector`` over ``warmup.workers`` parallel simulators. Its rollouts warm-start the off-policy
buffer of :class:`torchrl_grrl.data.DualReplayBuffer`; then the action and noise critics are
re-aligned on them (``SteeringUpdater.round(..., update_actor=False)``; backbone frozen, noise
predictor untouched) so that online steering starts from critics of the policy it steers.
Outputs ``<run>/warmup/rollouts/batch_*.pt`` (resumable per batch), ``agent.pt``.
"""
from __future__ import annotations

import torch

from recipes.shoelace.rollouts import restore_threads
from recipes.shoelace.rundir import load_batches, require_done, stage_dir, stage_main
from recipes.shoelace.steering_setup import build_agent, collect_episodes, for_replay, make_collector, make_replay
from recipes.shoelace.training import make_logger, train_loop
from torchrl_grrl.io import save_atomic


def run(cfg) -> dict:
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    require_done(cfg, "evaluate", "warmup")
    out = stage_dir(cfg, "warmup")
    rollouts = out / "rollouts"
    rollouts.mkdir(exist_ok=True)
    w = cfg.warmup
    sigma = float(w.sigma)  # 1: the offline policy's own N(0, I)
    agent = build_agent(cfg, sigma_init=sigma, sigma_end=sigma, annealing_frames=1)
    saved = load_batches(rollouts)  # resume: batches already collected
    records = [r for b in saved for r in b["episodes"]]
    if len(records) < int(w.episodes):
        collector = make_collector(cfg, agent, workers=int(w.workers), seed=int(cfg.seed) * 7 + 40_000 + len(saved),
                                   steps_per_env=int(cfg.steer.steps_per_batch))

        def keep(batch, recs):
            item = {"data": for_replay(batch, keep_text=agent.policy_model.reads_instruction).cpu(), "episodes": recs}
            save_atomic(item, rollouts / f"batch_{len(saved):05d}.pt")
            saved.append(item)

        try:
            with set_exploration_type(ExplorationType.RANDOM):
                records += collect_episodes(collector, agent, int(w.episodes) - len(records), "warmup rollouts",
                                            on_batch=keep)
        finally:
            collector.shutdown()
            restore_threads(cfg)
    replay = make_replay(cfg)
    for b in saved:
        replay.warm_start(b["data"], policy_version=0)
    device = torch.device(cfg.device)
    logger = make_logger(cfg, "warmup")
    n = int(cfg.steer.batch_slices)
    last = {}
    if int(w.realign_updates) > 0:
        last = train_loop(desc="critic re-alignment", steps=int(w.realign_updates),
                          step_fn=lambda i: dict(agent.updater.step(replay.sample(n).to(device), update_actor=False)),
                          state={"agent": agent}, ckpt_path=out / "checkpoint.pt", checkpoint_every=50,
                          logger=logger, prefix="realign/")
    save_atomic(agent.state_dict(), out / "agent.pt")
    success = sum(r["success"] for r in records) / max(len(records), 1)
    steps = sum(b["data"].numel() for b in saved)
    return {
        "line": f"{len(records)} offline-policy episodes ({success:.0%} successful, {steps} steps) in the off-policy "
                f"buffer; critics re-aligned for {int(w.realign_updates)} updates "
                f"(loss_qvalue {last.get('loss_qvalue', float('nan')):.3f})",
        "episodes": len(records), "success": success, "steps": steps, "final_metrics": last,
        "records": records,
    }


def main(argv=None):
    return stage_main("warmup", run, argv)


if __name__ == "__main__":
    main()
