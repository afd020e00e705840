"""Stage 7: online latent-noise RL -- steer the frozen flow policy's noise with the dual buffers.

    python -m recipes.shoelace.steer [key=value ...]

The steered policy (noise predictor -> Gaussian exploration in noise space -> frozen flow policy
-> receding-horizon executor) collects episodes in a TorchRL ``Collector`` over ``steer.workers``
parallel simulators; every ``episodes_per_round`` finished episodes, ``updates_per_round``
updates of :class:`torchrl_grrl.deploy.steering.SteeringUpdater` (categorical TD3 on the executed
actions, noise-critic distillation, steering loss) on batches half off-policy (warm-up rollouts and
data of older policy versions) and half on-policy (the two newest versions), the paper's cadence
(:class:`~torchrl_grrl.deploy.steering.SteeringSchedule`). Each round is a new policy version.
Optional periodic evaluation every ``eval_every`` rounds; a final evaluation of the steered policy
(deterministic: predicted noise, no exploration) on the same fixed-seed episodes as ``evaluate``.

It steers the policy the warm-up started from (``steer.start_from``, seed ``steer.start_seed``),
inside the steering loss's noise-space trust region (``steer.trust_region``, ``steer.trust_scale``:
:class:`torchrl_grrl.objectives.SteeringActorLoss`).

Outputs ``<run>/steer/online.json`` (per-episode outcomes), ``online_curve.json`` =
``{"round": [...], "env_steps": [...], "episodes": [...], "success": [...], "eval_success": [...]}``
(per round ``r``: the episodes the policy after ``r`` update rounds collected,
their success rate, the online env steps and episodes so far, the periodic evaluation of that version
or ``null``) and its plot ``online_curve.png`` (the paper's Fig. 6 right: success against rounds and
env steps, the starting policy's evaluated success dashed), ``final.json`` (the final evaluation),
``rollouts/batch_*.pt`` and ``checkpoint.pt`` (after every collector batch: a crash loses at most
one batch of collection).

A resumed stage replays the saved batches into the buffers and goes on from the checkpoint's agent, but
it is not bitwise the uninterrupted run: its new collector is seeded by the batch count (other episodes
than the interrupted collector would have gone on to) and the updates draw from the fresh process's
torch RNG (the checkpoint holds no RNG state).
"""
from __future__ import annotations

import json

import torch

from recipes.shoelace.rollouts import evaluate_policy, restore_threads
from recipes.shoelace.rundir import load_batches, load_if_exists, require_done, run_dir, stage_dir, stage_main
from recipes.shoelace.steering_setup import (build_agent, close_collector, collect_episodes, for_replay, make_collector,
                                             make_replay, start_success)
from recipes.shoelace.training import log_scalars, make_logger
from torchrl_grrl.io import save_atomic, savefig_atomic, write_json_atomic


def online_curve(episodes: list[dict], evals: list[dict], steps_by_version: dict, rounds: int) -> dict:
    """Per policy ``r`` (after ``r`` update rounds, 0 .. rounds): the success rate of the episodes it
    collected (``None`` for the last policy, which collects none), the online env steps and episodes up to
    the end of its collection, and its periodic evaluation's success where one ran (``None`` elsewhere)."""
    evals_by_round = {int(e["round"]): e["summary"]["success"]["rate"] for e in evals}
    curve = {"round": [], "env_steps": [], "episodes": [], "success": [], "eval_success": []}
    steps = seen = 0
    for r in range(rounds + 1):
        mine = [e for e in episodes if int(e["round"]) == r]
        steps += int(steps_by_version.get(str(r), 0))
        seen += len(mine)
        if not mine and r not in evals_by_round:
            continue
        curve["round"].append(r)
        curve["env_steps"].append(steps)
        curve["episodes"].append(seen)
        curve["success"].append(sum(bool(e["success"]) for e in mine) / len(mine) if mine else None)
        curve["eval_success"].append(evals_by_round.get(r))
    return curve


def plot_online_curve(curve: dict, path, *, start_rate: float | None, start_name: str, final_rate: float | None) -> None:
    """Fig. 6 (right) style: online success per round and against env steps, the start dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2), sharey=True)
    for ax, xkey, xlabel in ((axes[0], "round", "steering round (policy version)"),
                             (axes[1], "env_steps", "online env steps")):
        x = curve[xkey]
        online = [(xi, 100 * v) for xi, v in zip(x, curve["success"]) if v is not None]
        if online:
            ax.plot(*zip(*online), "o-", color="tab:blue", ms=3, label="online episodes")
        ev = [(xi, v) for xi, v in zip(x, curve["eval_success"]) if v is not None]
        if ev:
            ax.plot(*zip(*[(xi, 100 * v) for xi, v in ev]), "s", color="tab:orange", ms=5, label="periodic evaluation")
        if start_rate is not None:
            ax.axhline(100 * start_rate, color="gray", ls="--", lw=1.2, label=f"start: {start_name} (evaluation)")
        if final_rate is not None:
            ax.axhline(100 * final_rate, color="tab:green", ls=":", lw=1.2, label="steered (final evaluation)")
        ax.set_xlabel(xlabel)
        ax.set_ylim(-3, 103)
        ax.grid(alpha=0.3)
    axes[0].xaxis.get_major_locator().set_params(integer=True)
    axes[0].set_ylabel("success rate (%)")
    axes[0].legend(fontsize=7, loc="best")
    fig.suptitle("online steering: success per round", fontsize=9)
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=110)
    plt.close(fig)


def warmup_agent_state(cfg) -> dict:
    """The warm-up's agent (re-aligned critics, predictor, optimisers) to start steering from, without its
    exploration frames: the warm-up's sigma is constant, and its frames would anneal steering's schedule
    before its first round (8000 warm-up frames against the quick preset's 6000 annealing frames)."""
    sd = torch.load(run_dir(cfg) / "warmup" / "agent.pt", weights_only=False)
    sd.pop("sigma_steps", None)
    return sd


def run(cfg) -> dict:
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_grrl.deploy.steering import SteeringSchedule

    require_done(cfg, "warmup", "steer")
    out = stage_dir(cfg, "steer")
    rollouts = out / "rollouts"
    rollouts.mkdir(exist_ok=True)
    s = cfg.steer
    total_episodes = int(s.rounds) * int(s.episodes_per_round)
    schedule = SteeringSchedule(episodes_per_round=int(s.episodes_per_round), updates_per_round=int(s.updates_per_round))
    # exploration anneals over the expected online frames
    agent = build_agent(cfg, sigma_init=float(s.sigma_init), sigma_end=float(s.sigma_end),
                        annealing_frames=total_episodes * int(cfg.task.max_steps) // 2)
    device = torch.device(cfg.device)
    replay = make_replay(cfg)
    for b in load_batches(run_dir(cfg) / "warmup" / "rollouts"):
        replay.warm_start(b["data"], policy_version=0)
    ck = load_if_exists(out / "checkpoint.pt")
    state = {"rounds_done": 0, "episodes": [], "batches": 0, "evals": [], "steps_by_version": {}}
    if ck is not None:
        agent.load_state_dict(ck["agent"])
        state = ck["state"]
        state.setdefault("steps_by_version", {})
    else:
        agent.load_state_dict(warmup_agent_state(cfg))
    for i in range(state["batches"]):  # resume: replay the online batches into the buffers
        b = torch.load(rollouts / f"batch_{i:05d}.pt", weights_only=False)
        replay.extend(b["data"], policy_version=b["version"])
    logger = make_logger(cfg, "steer")
    n = int(s.batch_slices)

    def sample():
        return replay.sample(n).to(device)

    def on_batch(batch, recs):
        version = 1 + state["rounds_done"]  # version 0 is the offline policy of the warm-up
        data = for_replay(batch, keep_text=agent.policy_model.reads_instruction).cpu()
        save_atomic({"data": data, "version": version, "episodes": recs}, rollouts / f"batch_{state['batches']:05d}.pt")
        replay.extend(data, policy_version=version)
        state["batches"] += 1
        key = str(state["rounds_done"])  # the version that collected this batch
        state["steps_by_version"][key] = state["steps_by_version"].get(key, 0) + int(batch.numel())
        for r in recs:
            r["round"] = state["rounds_done"]
        state["episodes"] += recs
        due = schedule.rounds_due(len(state["episodes"]), state["rounds_done"])
        for _ in range(min(due, int(s.rounds) - state["rounds_done"])):
            metrics = agent.updater.round(sample, schedule.updates_per_round, update_actor=True)
            state["rounds_done"] += 1
            log_scalars(logger, {f"steer/{k}": v for k, v in metrics.items()}, state["rounds_done"])
            recent = state["episodes"][-int(s.episodes_per_round):]
            logger.log_scalar("steer/round_success", sum(r["success"] for r in recent) / len(recent),
                              step=state["rounds_done"])
            if int(s.eval_every) and state["rounds_done"] % int(s.eval_every) == 0:
                res = evaluate_policy(cfg, agent.steered, agent.facts, name=f"round {state['rounds_done']}",
                                      episodes=int(s.eval_episodes), seed=int(cfg.evaluate.seed))
                state["evals"].append({"round": state["rounds_done"], "episodes_seen": len(state["episodes"]),
                                       "summary": res["summary"]})
                logger.log_scalar("steer/eval_success", res["summary"]["success"]["rate"], step=state["rounds_done"])
        save_atomic({"agent": agent.state_dict(), "state": state}, out / "checkpoint.pt")

    remaining = total_episodes - len(state["episodes"])
    if state["rounds_done"] < int(s.rounds) and remaining > 0:
        collector = make_collector(cfg, agent, workers=int(s.workers),
                                   seed=int(cfg.seed) * 7 + 80_000 + state["batches"],
                                   steps_per_env=int(s.steps_per_batch), what="steer",
                                   tasks_alongside=1 if int(s.eval_every) else 0)  # periodic evaluations
        try:
            with set_exploration_type(ExplorationType.RANDOM):
                collect_episodes(collector, agent, remaining, "steer (online episodes)", on_batch=on_batch)
        finally:
            close_collector(collector)
            restore_threads(cfg)
    # rounds still due when collection stopped (the last episodes of a round)
    while state["rounds_done"] < int(s.rounds):
        agent.updater.round(sample, schedule.updates_per_round, update_actor=True)
        state["rounds_done"] += 1
    save_atomic({"agent": agent.state_dict(), "state": state}, out / "checkpoint.pt")
    write_json_atomic(out / "online.json", {"episodes": state["episodes"], "evals": state["evals"],
                                            "episodes_per_round": int(s.episodes_per_round)})
    final_path = out / "final.json"
    if final_path.is_file():
        final = json.loads(final_path.read_text())
    else:
        final = evaluate_policy(cfg, agent.steered, agent.facts, name="steered", episodes=int(cfg.evaluate.episodes),
                                seed=int(cfg.evaluate.seed),
                                frames_path=out / "frames_steered.png" if cfg.env.pixels else None)
        write_json_atomic(final_path, final)
    online = state["episodes"]
    fs = final["summary"]
    variant, seed, _ = agent.start
    start_rate = start_success(cfg, variant, seed)
    curve = online_curve(online, state["evals"], state["steps_by_version"], int(s.rounds))
    write_json_atomic(out / "online_curve.json", {**curve, "start_from": variant, "start_seed": seed,
                                                  "start_success": start_rate, "final_success": fs["success"]["rate"],
                                                  "episodes_per_round": int(s.episodes_per_round)})
    plot_online_curve(curve, out / "online_curve.png", start_rate=start_rate, start_name=variant,
                      final_rate=fs["success"]["rate"])
    rates = [v for v in curve["success"] if v is not None]
    first, last = (rates[0], rates[-1]) if rates else (0.0, 0.0)
    start_txt = f"{start_rate:.0%}" if start_rate is not None else "not evaluated"
    return {
        "line": f"steered {variant} (seed {seed}; evaluated {start_txt}): {len(online)} online episodes in "
                f"{state['rounds_done']} rounds ({sum(state['steps_by_version'].values())} env steps; success "
                f"first round {first:.0%}, last round {last:.0%}; curve "
                f"{' '.join(f'{v:.0%}' for v in rates)}); steered policy {fs['success']['rate']:.0%} "
                f"over {fs['episodes']} evaluation episodes (picked {fs['picked']['rate']:.0%})",
        "online_episodes": len(online), "rounds": state["rounds_done"], "final_success": fs["success"]["rate"],
        "start_from": variant, "start_seed": seed, "start_success": start_rate, "online_curve": curve,
    }


def main(argv=None):
    return stage_main("steer", run, argv)


if __name__ == "__main__":
    main()
