"""Success of the scripted teleoperator on randomised shoe-lacing episodes.

Runs ``--episodes`` clean-mode episodes (a perfect operator) and as many with
the default human-like noise (hesitations, speed changes, jitter, missed
insertions, drops, rare unrecoverable fumbles), on the same seeds. Baseline in
the same run: the clean operator; the noisy figures are also printed as ratios
to it. Optionally writes both sets through the library's dataset format
(``--out DIR``: ``DIR/clean`` and ``DIR/noisy``).

Usage::

    python benchmarks/bench_teleop.py --episodes 100 [--difficulty 0.5] [--out /tmp/teleop]

Ends with one JSON line: ``clean_success_rate``, ``noisy_success_rate``,
``retry_episode_fraction`` (noisy episodes with at least one retry keyframe),
``clean_retry_episode_fraction`` (the same for the clean operator, whose
retries are not the noise knobs' doing), plus per-stage rates and counts
(episodes that ever set each stage flag, next to the successes, and the
successes that skipped a stage: 0 when the stage table is monotone), label
statistics and the clean success on the crossed-ends and rotated-shoe
episodes and on those where the operator pulled the shoe near or turned it by
its heel tab (``[episodes, rate]``; the noisy operator's too for the latter).
"""
from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from bytemini import STAGE_NAMES, ShoeLacingEnv, TaskConfig  # noqa: E402
from bytemini.teleop import FAILED_ATTEMPT_KEY, LABEL_CODES, LABEL_KEY, REASON_KEY, ScriptedTeleoperator, TeleopNoise, collect_episode  # noqa: E402


def _rate(metas, pick):
    """(episodes, success rate) of the episodes whose layout ``pick`` selects."""
    sel = [m["success"] for m in metas if pick(m["layout"])]
    return len(sel), (float(np.mean(sel)) if sel else None)


def run(noise: TeleopNoise, seeds, config: TaskConfig):
    env = ShoeLacingEnv(config=config)
    episodes, metas = [], []
    t0 = time.perf_counter()
    for s in seeds:
        td, meta = collect_episode(env, seed=int(s), noise=noise)
        episodes.append(td)
        metas.append(meta)
    wall = time.perf_counter() - t0
    steps = sum(m["num_steps"] for m in metas)
    reasons = torch.cat([td[REASON_KEY][:, 0] for td in episodes])
    suboptimal = torch.cat([td[LABEL_KEY][:, 0] for td in episodes])
    stats = {
        "success_rate": float(np.mean([m["success"] for m in metas])),
        "retry_episode_fraction": float(np.mean([len(m["retry_keyframes"]) > 0 for m in metas])),
        "stage_rates": {n: float(np.mean([m["stage_reached"][n] for m in metas])) for n in STAGE_NAMES},
        # episodes that ever set each flag (the flags latch), next to the successes; a
        # success that skipped a stage would make the stage table non-monotone
        "stage_counts": {"episodes": len(metas), "success": sum(m["success"] for m in metas),
                         **{n: sum(m["stage_reached"][n] for m in metas) for n in STAGE_NAMES}},
        "success_without_all_stages": sum(m["success"] and not all(m["stage_reached"].values()) for m in metas),
        "failures": {f: sum(m["failure"] == f for m in metas) for f in sorted({m["failure"] for m in metas})},
        "mean_steps": steps / len(metas),
        "suboptimal_step_fraction": float(suboptimal.float().mean()),
        # the failed attempts alone (from their start to their retry keyframe)
        "failed_attempt_step_fraction": float(torch.cat([td[FAILED_ATTEMPT_KEY][:, 0] for td in episodes]).float().mean()),
        "label_counts": {LABEL_CODES[int(c)]: int((reasons == c).sum()) for c in torch.unique(reasons)},
        "env_steps_per_s": steps / wall,
    }
    # the layouts that need more than the plain approach (difficulty > 0)
    face_tol = ScriptedTeleoperator.face_tol
    stats["crossed_ends"] = _rate(metas, lambda lay: lay.get("crossed_ends") is not None)
    stats["rotated"] = _rate(metas, lambda lay: abs(lay["shoe_pose"][2]) > face_tol)
    # episodes whose operator pulled the shoe near / turned it by its heel tab:
    # [episodes, clean success rate] as for the layouts above
    for key, moved in (("shoe_pull", lambda m: m["shoe_moved"]["pull"]),
                       ("shoe_turn", lambda m: m["shoe_moved"]["turn"]),
                       ("shoe_moved", lambda m: m["shoe_moved"]["pull"] or m["shoe_moved"]["turn"])):
        sel = [m["success"] for m in metas if moved(m)]
        stats[key] = (len(sel), float(np.mean(sel)) if sel else None)
    return episodes, metas, stats


def write(out: str, env_spec, episodes, metas, name: str):
    from torchrl_grrl.data.dataset import TrajectoryDataset, TrajectoryMetadata

    trajs, records = [], []
    for td, m in zip(episodes, metas):
        # per-trajectory text lives in the metadata
        trajs.append(td.exclude(("next", "language_instruction")))
        records.append(
            TrajectoryMetadata(
                instruction=m["instruction"],
                success=m["success"],
                retry_keyframes=tuple(m["retry_keyframes"]),
                source="teleop",
                extra={"seed": m["seed"], "layout": m["layout"], "stage_reached": m["stage_reached"],
                       "failure": m["failure"], "noise": name},
            )
        )
    TrajectoryDataset.create(os.path.join(out, name), trajs, records, env_spec=env_spec, env_id="bytemini/shoelace")


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0, help="first episode seed")
    p.add_argument("--difficulty", type=float, default=0.5)
    p.add_argument("--out", default=None, help="write the episodes as TrajectoryDatasets here")
    args = p.parse_args()
    torch.set_num_threads(1)
    config = TaskConfig(difficulty=args.difficulty)
    seeds = range(args.seed, args.seed + args.episodes)
    clean_eps, clean_meta, clean = run(TeleopNoise.clean(), seeds, config)
    noisy_eps, noisy_meta, noisy = run(TeleopNoise(), seeds, config)
    for name, st in (("clean (baseline)", clean), ("human-like noise", noisy)):
        print(f"{name:18s} success {st['success_rate']:.3f}  retries in {st['retry_episode_fraction']:.3f} of episodes  "
              f"mean length {st['mean_steps']:.0f} steps  suboptimal steps {st['suboptimal_step_fraction']:.3f}  "
              f"failed-attempt steps {st['failed_attempt_step_fraction']:.3f}")
        print(" " * 19 + "stages " + ", ".join(f"{k} {v:.2f}" for k, v in st["stage_rates"].items()))
        print(" " * 19 + "episodes with the flag " + ", ".join(f"{k} {v}" for k, v in st["stage_counts"].items())
              + f"; successes that skipped a stage {st['success_without_all_stages']}")
        print(" " * 19 + f"failures {st['failures']}  labels {st['label_counts']}")
        print(" " * 19 + "success on crossed ends {1} ({0} episodes), on rotated shoes {3} ({2} episodes)".format(
            *st["crossed_ends"], *st["rotated"]))
        print(" " * 19 + "shoe pulled near {1} ({0} episodes), turned by hand {3} ({2} episodes), either {5} ({4})".format(
            *st["shoe_pull"], *st["shoe_turn"], *st["shoe_moved"]))
    ratio = noisy["success_rate"] / max(clean["success_rate"], 1e-9)
    print(f"noisy / clean success ratio: {ratio:.3f}")
    if args.out:
        spec = ShoeLacingEnv(config=config).full_observation_spec
        write(args.out, spec, clean_eps, clean_meta, "clean")
        write(args.out, spec, noisy_eps, noisy_meta, "noisy")
        print(f"wrote {args.out}/clean and {args.out}/noisy")
    print(json.dumps({
        "clean_success_rate": clean["success_rate"],
        "noisy_success_rate": noisy["success_rate"],
        "retry_episode_fraction": noisy["retry_episode_fraction"],
        "clean_retry_episode_fraction": clean["retry_episode_fraction"],
        "noisy_over_clean_success": round(ratio, 4),
        "clean_stage_rates": clean["stage_rates"],
        "noisy_stage_rates": noisy["stage_rates"],
        "clean_stage_counts": clean["stage_counts"],
        "noisy_stage_counts": noisy["stage_counts"],
        "clean_success_without_all_stages": clean["success_without_all_stages"],
        "noisy_success_without_all_stages": noisy["success_without_all_stages"],
        "noisy_suboptimal_step_fraction": round(noisy["suboptimal_step_fraction"], 4),
        "clean_crossed_ends_episodes_success": list(clean["crossed_ends"]),
        "clean_rotated_episodes_success": list(clean["rotated"]),
        "clean_shoe_pull_episodes_success": list(clean["shoe_pull"]),
        "clean_shoe_turn_episodes_success": list(clean["shoe_turn"]),
        "noisy_shoe_moved_episodes_success": list(noisy["shoe_moved"]),
        "episodes": args.episodes,
        "difficulty": args.difficulty,
    }))


if __name__ == "__main__":
    main()
