"""Stage 6: rollouts of offline-trained policies into the off-policy buffer; critic re-alignment, checked.

    python -m recipes.shoelace.warmup [key=value ...]

The starting offline policy (``steer.start_from``, by default filtered + mirror as in the paper;
:func:`recipes.shoelace.steering_setup.start_policy`) -- and with ``warmup.source=offline`` (default)
every other offline-trained (variant, seed) too, ``warmup.episodes`` split evenly (the paper warms
the buffer "with online rollouts of offline-trained checkpoints") -- runs with
``N(0, warmup.sigma^2 I)`` noise (the policy behind a zero noise predictor at exploration scale
``warmup.sigma``; 1 is exactly the offline policy, less stays nearer its ε = 0 mode, where
evaluation runs it) in a TorchRL ``Collector`` over ``warmup.workers`` parallel simulators. The
rollouts warm-start the off-policy buffer of :class:`torchrl_grrl.data.DualReplayBuffer` (the
action critic learns from any policy's transitions; the noise critic is distilled through the
steered flow, whatever noise the data carries); then the action and noise critics
are re-aligned on them (``SteeringUpdater.step(..., update_actor=False)``; backbone frozen, noise
predictor untouched) so that online steering starts from critics of the policy it steers.

``warmup.realign_target`` is what the action critic is fitted to: ``td`` its temporal-difference
target, ``return`` each rollout's own discounted return (Monte-Carlo: the rollouts are whole episodes
with known outcomes, as the demos are for ``train_progress``'s warm start).

The re-alignment is checked: every ``warmup.heldout_every``-th warm-up episode (in the order of
:func:`warmup_episodes`, a deterministic split) is kept out of it, and on ``warmup.heldout_batches``
fixed batches of held-out slices the action critic is measured before and after against the
rollouts' own return (cross-entropy and mean |value - return|: a target the updates do not move;
``improved`` is judged on it) and by its TD loss against its current target networks.
Outputs ``<run>/warmup/rollouts/batch_*.pt`` (resumable per batch), ``agent.pt`` and
``realign_check.json`` = ``{"heldout_return_loss_before", "heldout_return_loss_after",
"heldout_value_mae_before", "heldout_value_mae_after", "heldout_loss_before", "heldout_loss_after",
"train_loss_before", "train_loss_after", "heldout_episodes", "heldout_successes", "heldout_steps",
"train_episodes", "updates", "realign_target", "improved", ...}``.
"""
from __future__ import annotations

import json
from pathlib import Path

import torch

from recipes.shoelace.ray_backend import use_ray
from recipes.shoelace.rollouts import make_batched_env, restore_threads
from recipes.shoelace.rundir import load_batches, require_done, run_dir, stage_dir, stage_main
from recipes.shoelace.steering_setup import (build_agent, close_collector, collect_episodes, for_replay, make_collector,
                                             make_replay)
from recipes.shoelace.training import make_logger, train_loop
from torchrl_grrl.io import save_atomic, write_json_atomic


def warmup_episodes(batches: list[dict]) -> list:
    """The episodes ``[T_e]`` of saved collector batches (``{"data": [num_envs, T]}``), env by env in time
    order: each env's rows are joined across batches and cut where an episode starts (``is_init``) or the
    previous step was done. A resumed collection (a new collector, fresh resets) cuts correctly too.

    Consecutive batches with the same number of envs are read together; where the number changes (a run
    resumed with another ``warmup.workers``: a new collector, so fresh resets) the streams are cut, and
    every batch's envs are read, however many it has."""
    episodes = []
    i = 0
    while i < len(batches):  # runs of consecutive batches with one env count
        num_envs = batches[i]["data"].shape[0]
        j = i
        while j < len(batches) and batches[j]["data"].shape[0] == num_envs:
            j += 1
        for e in range(num_envs):
            stream = torch.cat([b["data"][e] for b in batches[i:j]])
            done = stream["next", "done"].reshape(-1)
            start = stream["is_init"].reshape(-1).clone() if "is_init" in stream.keys() else torch.zeros_like(done)
            start[0] = True
            start[1:] |= done[:-1]
            bounds = [*torch.nonzero(start).flatten().tolist(), stream.shape[0]]
            episodes += [stream[a:b] for a, b in zip(bounds, bounds[1:])]
        i = j
    return episodes


def split_heldout(episodes: list, every: int) -> tuple[list, list]:
    """``(train, heldout)``: every ``every``-th episode held out (none for ``every=0`` or too few episodes)."""
    if every <= 0 or len(episodes) < 2:
        return list(episodes), []
    heldout = [ep for i, ep in enumerate(episodes) if i % every == every - 1]
    if not heldout:  # fewer episodes than `every`: hold out the last one
        return list(episodes[:-1]), [episodes[-1]]
    return [ep for i, ep in enumerate(episodes) if i % every != every - 1], heldout


def fixed_batches(cfg, episodes: list, count: int, seed: int) -> list:
    """``count`` batches of ``steer.batch_slices`` slices of ``episodes``, sampled once under a fixed seed
    (the same slices before and after re-alignment)."""
    replay = make_replay(cfg, off_policy_capacity=max(sum(ep.shape[0] for ep in episodes), int(cfg.steer.slice_len)))
    for ep in episodes:
        replay.warm_start(ep, policy_version=0)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return [replay.sample(int(cfg.steer.batch_slices)) for _ in range(count)]


def with_return(episode, gamma: float, key="return_to_go"):
    """A copy of ``episode`` (``[T]``) with its own discounted return from each step under ``key``: the fixed
    target of the Monte-Carlo re-alignment and of the re-alignment check."""
    from torchrl_grrl.data import discounted_return

    ret = discounted_return(episode["next", "reward"].reshape(-1).float(), episode["next", "done"].reshape(-1).bool(),
                            gamma)
    return episode.clone(False).set(key, ret.reshape(episode.shape))


def warmup_sources(cfg, start: tuple) -> list[tuple[str, int, Path]]:
    """``(variant, seed, checkpoint)`` of the policies whose rollouts warm the off-policy buffer.

    ``warmup.source=start``: the steered policy alone; ``offline``: every offline-trained (variant, seed)
    that ``evaluate/results.json`` lists, the starting one first (the paper warms the buffer "with online
    rollouts of offline-trained checkpoints")."""
    if str(cfg.warmup.source) == "start":
        return [tuple(start)]
    results = json.loads((run_dir(cfg) / "evaluate" / "results.json").read_text())
    out = [tuple(start)]
    for variant, policy in results.get("policies", {}).items():
        for seed, entry in sorted((policy.get("seeds") or {}).items(), key=lambda kv: int(kv[0])):
            path = run_dir(cfg) / entry["policy"]
            if (variant, int(seed)) != (start[0], int(start[1])):
                if not path.is_file():
                    raise FileNotFoundError(f"warmup.source=offline: {variant} seed {seed}'s checkpoint {path} "
                                            f"(named by evaluate/results.json) is missing.")
                out.append((variant, int(seed), path))
    return out


def quotas(total: int, k: int) -> list[int]:
    """``total`` episodes split over ``k`` sources as evenly as possible, the first ones taking the rest."""
    return [total // k + (i < total % k) for i in range(k)]


def source_executor(cfg, agent, source: tuple, sigma: float):
    """The agent's own executor for the starting policy; for another offline checkpoint, that policy behind
    its own (untrained, zero) noise predictor at exploration scale ``sigma``, executed the same way."""
    if (source[0], int(source[1])) == (agent.start[0], int(agent.start[1])):
        return agent.executor
    from torchrl_grrl.deploy.steering import SteeredFlowPolicy

    from recipes.shoelace.models import load_model
    from recipes.shoelace.rollouts import make_executor

    model = load_model(source[2]).to(torch.device(cfg.device))
    steered = SteeredFlowPolicy(model.noise_predictor_network(), model.policy(), horizon=int(cfg.chunk_len),
                                action_dim=agent.facts["action_dim"], sigma_init=sigma, sigma_end=sigma,
                                annealing_num_steps=1)
    return make_executor(cfg, steered, agent.facts, kind="receding")


def run(cfg) -> dict:
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    require_done(cfg, "evaluate", "warmup")
    out = stage_dir(cfg, "warmup")
    rollouts = out / "rollouts"
    rollouts.mkdir(exist_ok=True)
    w = cfg.warmup
    sigma = float(w.sigma)  # 1: the offline policy's own N(0, I)
    agent = build_agent(cfg, sigma_init=sigma, sigma_end=sigma, annealing_frames=1)
    variant, seed, _ = agent.start
    saved = load_batches(rollouts)  # resume: batches already collected
    sources = warmup_sources(cfg, agent.start)
    start_key = [agent.start[0], int(agent.start[1])]
    env = None  # one batched env for every source's collector
    try:
        for source, quota in zip(sources, quotas(int(w.episodes), len(sources))):
            key = [source[0], int(source[1])]
            have = sum(len(b["episodes"]) for b in saved if b.get("source", start_key) == key)
            if have >= quota:
                continue
            executor = source_executor(cfg, agent, source, sigma)
            seed_k = int(cfg.seed) * 7 + 40_000 + len(saved)
            if env is None and not use_ray(cfg):
                env = make_batched_env(cfg, int(w.workers), seed_k)
            collector = make_collector(cfg, agent, workers=int(w.workers), seed=seed_k,
                                       steps_per_env=int(cfg.steer.steps_per_batch), policy=executor, env=env,
                                       what="warmup")

            def keep(batch, recs, key=key):
                item = {"data": for_replay(batch, keep_text=agent.policy_model.reads_instruction).cpu(),
                        "episodes": recs, "source": key}
                save_atomic(item, rollouts / f"batch_{len(saved):05d}.pt")
                saved.append(item)

            try:
                with set_exploration_type(ExplorationType.RANDOM):
                    collect_episodes(collector, agent, quota - have, f"warmup rollouts ({key[0]} seed {key[1]})",
                                     on_batch=keep)
            finally:
                close_collector(collector, keep_env=True)
    finally:
        if env is not None:
            env.close()
        restore_threads(cfg)
    records = [r for b in saved for r in b["episodes"]]
    per_source = {}
    for b in saved:
        name = "{} seed {}".format(*b.get("source", start_key))
        c = per_source.setdefault(name, {"episodes": 0, "successes": 0})
        c["episodes"] += len(b["episodes"])
        c["successes"] += sum(r["success"] for r in b["episodes"])
    device = torch.device(cfg.device)
    ret_key = agent.losses[0].tensor_keys.return_to_go
    train_eps, heldout_eps = split_heldout([with_return(ep, float(cfg.gamma), ret_key) for ep in warmup_episodes(saved)],
                                           int(w.heldout_every))
    replay = make_replay(cfg)
    for ep in train_eps:
        replay.warm_start(ep, policy_version=0)
    check_batches = {}
    if heldout_eps:
        seed_check = int(cfg.seed) * 7 + 41_000
        check_batches = {"heldout": [b.to(device) for b in fixed_batches(cfg, heldout_eps, int(w.heldout_batches), seed_check)],
                         "train": [b.to(device) for b in fixed_batches(cfg, train_eps, int(w.heldout_batches), seed_check + 1)]}

    def measure():  # TD loss against the current targets, and against each rollout's own return (fixed)
        m = {k: agent.updater.critic_loss(v) for k, v in check_batches.items()}
        for k, v in check_batches.items():
            err = agent.updater.critic_return_error(v)
            m[f"{k}_return"], m[f"{k}_value_mae"] = err["loss"], err["value_mae"]
        return m

    # the offline critic's figures: measured before train_loop restores a resumed re-alignment's checkpoint
    before = measure()
    write_json_atomic(out / "realign_before.json", before)
    logger = make_logger(cfg, "warmup")
    n = int(cfg.steer.batch_slices)
    last = {}
    if int(w.realign_updates) > 0:
        last = train_loop(desc="critic re-alignment", steps=int(w.realign_updates),
                          step_fn=lambda i: dict(agent.updater.step(replay.sample(n).to(device), update_actor=False,
                                                                    critic_target=str(w.realign_target))),
                          state={"agent": agent}, ckpt_path=out / "checkpoint.pt", checkpoint_every=50,
                          logger=logger, prefix="realign/")
    after = measure()
    ep_success = lambda ep: bool((ep["next", "reward"] > 0).any())  # noqa: E731
    check = {
        "heldout_loss_before": before.get("heldout"), "heldout_loss_after": after.get("heldout"),
        "train_loss_before": before.get("train"), "train_loss_after": after.get("train"),
        "heldout_return_loss_before": before.get("heldout_return"), "heldout_return_loss_after": after.get("heldout_return"),
        "heldout_value_mae_before": before.get("heldout_value_mae"), "heldout_value_mae_after": after.get("heldout_value_mae"),
        "train_return_loss_before": before.get("train_return"), "train_return_loss_after": after.get("train_return"),
        # judged on the fixed target: the TD loss's target networks move with the updates
        "improved": bool(after["heldout_return"] < before["heldout_return"]) if heldout_eps else None,
        "heldout_episodes": len(heldout_eps), "heldout_successes": sum(ep_success(ep) for ep in heldout_eps),
        "heldout_steps": sum(ep.shape[0] for ep in heldout_eps), "train_episodes": len(train_eps),
        "train_successes": sum(ep_success(ep) for ep in train_eps), "heldout_every": int(w.heldout_every),
        "heldout_batches": int(w.heldout_batches), "batch_slices": n, "updates": int(w.realign_updates),
        "realign_target": str(w.realign_target),
        "loss": "loss_qvalue of the action critic (categorical TD cross-entropy against its target networks)",
        "return_loss": "cross-entropy of the action critic to each rollout's own discounted return (two-hot), "
                       "and value_mae the mean |value - return|: a target the updates do not move",
    }
    write_json_atomic(out / "realign_check.json", check)
    save_atomic(agent.state_dict(), out / "agent.pt")
    success = sum(r["success"] for r in records) / max(len(records), 1)
    steps = sum(b["data"].numel() for b in saved)
    if heldout_eps:
        check_line = (f"held-out critic against the rollouts' own return: loss {check['heldout_return_loss_before']:.3f} -> "
                      f"{check['heldout_return_loss_after']:.3f}, value error {check['heldout_value_mae_before']:.3f} -> "
                      f"{check['heldout_value_mae_after']:.3f}; TD loss {check['heldout_loss_before']:.3f} -> "
                      f"{check['heldout_loss_after']:.3f} ({len(heldout_eps)} episodes, {check['heldout_successes']} "
                      f"successful; training split TD {check['train_loss_before']:.3f} -> {check['train_loss_after']:.3f})")
    else:
        check_line = "no held-out episodes (warmup.heldout_every=0 or too few episodes): re-alignment unchecked"
    from recipes.shoelace.rollouts import STAGE_FLAG_NAMES

    stage_counts = {k: sum(bool(r.get(k)) for r in records) for k in STAGE_FLAG_NAMES}
    # the policies that rolled out (fewer episodes than sources leave the last ones without a quota)
    of = f"{variant} (seed {seed})" if len(per_source) == 1 else f"{len(per_source)} offline policies"
    return {
        "line": f"{len(records)} episodes of {of} at σ={sigma:g} ({success:.0%} successful, "
                f"{sum(r['success'] for r in records)} successes, threaded {stage_counts['threaded']}, pulled tight "
                f"{stage_counts['pulled_tight']}, {steps} steps) in the off-policy buffer; critics "
                f"re-aligned for {int(w.realign_updates)} updates on the {w.realign_target} target (loss_qvalue {last.get('loss_qvalue', float('nan')):.3f}); "
                + check_line,
        "episodes": len(records), "success": success, "successes": sum(r["success"] for r in records),
        "steps": steps, "stage_counts": stage_counts, "final_metrics": last, "records": records, "start_from": variant, "start_seed": seed,
        "sigma": sigma, "realign_check": check, "source": str(w.source), "per_source": per_source,
    }


def main(argv=None):
    return stage_main("warmup", run, argv)


if __name__ == "__main__":
    main()
