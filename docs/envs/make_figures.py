"""Regenerate the frame strips / GIF of docs/envs from teleoperated episodes.

    MUJOCO_GL=egl python docs/envs/make_figures.py
"""
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

from bytemini import STAGE_NAMES, ShoeLacingEnv, TaskConfig  # noqa: E402
from bytemini.teleop import LABEL_CODES, REASON_KEY, TeleopNoise, collect_episode  # noqa: E402
from bytemini.video import replay_frames, save_gif, save_strip  # noqa: E402

HERE = Path(__file__).parent


def first_true(flags, i):
    hit = torch.nonzero(flags[:, i])
    return int(hit[0]) if len(hit) else None


def strip(td, seed, steps, path, title, config=None, options=None):
    frames = replay_frames(td["action"], seed=seed, size=(150, 200), config=config, options=options)
    reasons = td[REASON_KEY][:, 0]
    flags = td["next", "stage_flags"]
    caps = []
    for s in steps:
        on = [n for i, n in enumerate(STAGE_NAMES) if flags[min(s, len(flags) - 1), i]]
        lab = LABEL_CODES[int(reasons[min(s, len(reasons) - 1)])]
        caps.append(f"t={s} {lab} | {on[-1] if on else '-'}")
    save_strip([frames[min(s + 1, len(frames) - 1)] for s in steps], path, captions=caps, columns=4)
    print(title, path, steps)
    return frames


def main():
    env = ShoeLacingEnv()
    # a clean success: one frame per stage
    td, meta = collect_episode(env, seed=2, noise=TeleopNoise.clean())
    assert meta["success"], meta
    flags = td["next", "stage_flags"]
    st = [first_true(flags, i) for i in range(len(STAGE_NAMES))]
    T = td.shape[0]
    steps = [0, st[0], (st[0] + st[1]) // 2, st[1], st[2], (st[2] + st[4]) // 2, st[4] - 20, T - 1]
    frames = strip(td, 2, steps, HERE / "teleop_success.png", "success")
    save_gif(frames[::6], HERE / "teleop_success.gif", fps=8)
    # a missed insertion, backed off and retried: the first seed from 2 on whose
    # operator misses an attempt (half of them aimed off) and then succeeds
    noise = TeleopNoise(miss_prob=0.5, hesitation_prob=0.0, drop_prob=0.0, fail_prob=0.0, jitter=0.0)
    for seed in range(2, 40):
        td, meta = collect_episode(env, seed=seed, noise=noise)
        if meta["success"] and meta["retry_keyframes"]:
            break
    else:
        raise RuntimeError("no seed in 2..39 gives a retried success")
    k = meta["retry_keyframes"][0]
    st = [first_true(td["next", "stage_flags"], i) for i in range(len(STAGE_NAMES))]
    steps = [k - 30, k - 8, k, k + 12, k + 30, st[1], st[2] if st[2] is not None else k + 60, td.shape[0] - 1]
    strip(td, seed, steps, HERE / "teleop_retry.png", "retry")
    print("retry seed", seed, "keyframes", meta["retry_keyframes"], "success", meta["success"])
    # crossed ends (difficulty > 0): the ends cross in front of the toe
    config, options = TaskConfig(difficulty=0.5), {"crossed_ends": "left"}
    td, meta = collect_episode(ShoeLacingEnv(config=config), seed=3, noise=TeleopNoise.clean(), options=options)
    assert meta["success"], meta
    st = [first_true(td["next", "stage_flags"], i) for i in range(len(STAGE_NAMES))]
    steps = [0, st[0] - 15, st[0], (st[0] + st[1]) // 2, st[1], st[2], st[4] - 20, td.shape[0] - 1]
    strip(td, 3, steps, HERE / "teleop_crossed.png", "crossed ends", config=config, options=options)


if __name__ == "__main__":
    main()
