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
MOVE = next(k for k, v in LABEL_CODES.items() if v == "move_shoe")


def first_true(flags, i):
    hit = torch.nonzero(flags[:, i])
    return int(hit[0]) if len(hit) else None


#: a wider view than the close-up, for the shoe turn (it follows the shoe too)
WIDE = {"distance": 0.95, "azimuth": 205.0, "elevation": -48.0}
#: a fixed side view (the robot on the left, the table's far side on the right) for the pull
SIDE = {"distance": 1.15, "azimuth": 90.0, "elevation": -40.0, "lookat": (0.62, 0.0, 0.78)}


def strip(td, seed, steps, path, title, config=None, options=None, camera="closeup"):
    frames = replay_frames(td["action"], seed=seed, size=(150, 200), config=config, options=options, camera=camera)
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
    # a shoe out of the base's reach, pulled near by its heel tab; a shoe turned
    # across the table, straightened (difficulty 0.5, the shoe pose fixed by layout options)
    for name, pose, cam in (("teleop_shoe_pull.png", (0.86, 0.0, 0.05), SIDE), ("teleop_shoe_turn.png", (0.65, 0.0, 1.3), WIDE)):
        options = {"shoe_pose": pose, "crossed_ends": None}
        td, meta = collect_episode(ShoeLacingEnv(config=config), seed=2, noise=TeleopNoise.clean(), options=options)
        assert meta["success"] and (meta["shoe_moved"]["pull"] or meta["shoe_moved"]["turn"]), meta
        moving = torch.nonzero(td[REASON_KEY][:, 0] == MOVE)[:, 0]
        # the jaws on the tab (12 mm: jaw opening ~0.2 of its travel) while the shoe moves
        jaws = td["next", "observation", "state"][:, [26, 47]].min(-1).values
        held = [int(t) for t in moving if 0.1 < jaws[t] < 0.3]
        g0, g1 = held[0], held[-1]
        st = [first_true(td["next", "stage_flags"], i) for i in range(len(STAGE_NAMES))]
        steps = [0, g0 - 12, g0, (g0 + g1) // 2, g1, st[0], st[1], td.shape[0] - 1]
        strip(td, 2, steps, HERE / name, name, config=config, options=options, camera=cam)
        print(name, "moved", meta["shoe_moved"], "move_shoe steps", len(moving), "tab held", g0, g1, "stages", st)


if __name__ == "__main__":
    main()
