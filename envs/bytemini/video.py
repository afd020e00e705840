"""Video export of episodes: replay recorded actions and render them.

Episodes are deterministic given the seed and the actions, so a recorded
TED TensorDict is rendered by replaying its actions from the same seed.
Frames are written as an animated GIF or as a labelled frame strip (PNG,
Pillow only, no ffmpeg), both through a temporary file and an atomic rename.

Examples:
    >>> from bytemini.torchrl_env import ShoeLacingEnv
    >>> from bytemini.video import replay_frames
    >>> env = ShoeLacingEnv(seed=0)
    >>> td = env.rollout(3)
    >>> frames = replay_frames(td["action"], seed=0, size=(48, 64))
    >>> len(frames), frames[0].shape
    (4, (48, 64, 3))
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

from .task import ShoeLacingSim, TaskConfig  # noqa: E402

__all__ = ["replay_frames", "save_gif", "save_strip", "CLOSEUP"]

#: free camera looking at the shoe from the robot's right-front
CLOSEUP = {"distance": 0.42, "azimuth": 215.0, "elevation": -42.0}


def replay_frames(
    actions,
    *,
    seed: int,
    config: TaskConfig | None = None,
    camera: str | dict = "closeup",
    size: tuple[int, int] = (120, 160),
    every: int = 1,
    options: dict | None = None,
) -> list[np.ndarray]:
    """Frames ``[H, W, 3]`` uint8 of the initial state and every ``every``-th step.

    Args:
        actions: ``[T, 17]`` actions (tensor or array) of an episode.

    Keyword Args:
        seed (int): the episode seed (as given to the env / teleoperator).
        config (TaskConfig, optional): the task settings of the episode.
        camera (str or dict): a model camera (``head``, ``left_wrist``,
            ``right_wrist``) or ``"closeup"`` / a dict of free-camera
            ``distance``, ``azimuth``, ``elevation`` looking at the shoe
            (following it), or at a fixed world point ``lookat`` when the
            dict has one.
        size ((H, W)): frame size.
        every (int): keep one frame in ``every`` steps.
        options (dict, optional): the layout fields the episode fixed at reset.
    """
    import mujoco

    actions = np.asarray(actions, dtype=np.float64)
    if actions.ndim != 2 or actions.shape[1] != 17:
        raise ValueError(f"replay_frames: actions must be [T, 17], got {actions.shape}.")
    if every < 1:
        raise ValueError(f"replay_frames: every must be >= 1, got {every}.")
    sim = ShoeLacingSim(config=config, seed=seed)
    sim.reset(options=options)
    H, W = size
    renderer = mujoco.Renderer(sim.model, height=H, width=W)
    for f in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SKYBOX):
        renderer.scene.flags[f] = 0
    free, fixed = None, None
    if camera == "closeup" or isinstance(camera, dict):
        free = mujoco.MjvCamera()
        for k, v in (CLOSEUP if camera == "closeup" else camera).items():
            if k == "lookat":
                fixed = np.asarray(v, dtype=float)
            else:
                setattr(free, k, v)

    def shot():
        if free is not None:
            free.lookat[:] = sim.data.xpos[sim.m.shoe_body] + np.array([0.0, 0.0, 0.08]) if fixed is None else fixed
            renderer.update_scene(sim.data, free)
        else:
            renderer.update_scene(sim.data, camera=camera)
        return renderer.render().copy()

    frames = [shot()]
    try:
        for t, a in enumerate(actions):
            obs, r, term, trunc = sim.step(a)
            if (t + 1) % every == 0 or term or trunc or t == len(actions) - 1:
                frames.append(shot())
            if term or trunc:
                break
    finally:
        renderer.close()
    return frames


def _atomic_save(image, path: Path, **kwargs) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    image.save(tmp, format=path.suffix.lstrip(".").upper().replace("JPG", "JPEG"), **kwargs)
    os.replace(tmp, path)


def save_gif(frames: Sequence[np.ndarray], path, *, fps: float = 10.0) -> None:
    """Write an animated GIF (atomically)."""
    from PIL import Image

    if not frames:
        raise ValueError("save_gif: no frames.")
    images = [Image.fromarray(f).convert("P", palette=Image.ADAPTIVE, colors=128) for f in frames]
    _atomic_save(images[0], path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)


def save_strip(frames: Sequence[np.ndarray], path, *, captions: Sequence[str] | None = None, columns: int = 4) -> None:
    """Write frames as a grid with one caption per frame (atomically)."""
    from PIL import Image, ImageDraw

    if not frames:
        raise ValueError("save_strip: no frames.")
    if captions is not None and len(captions) != len(frames):
        raise ValueError(f"save_strip: {len(frames)} frames but {len(captions)} captions.")
    H, W = frames[0].shape[:2]
    cap_h = 14 if captions else 0
    rows = (len(frames) + columns - 1) // columns
    canvas = Image.new("RGB", (columns * W, rows * (H + cap_h)), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    for i, f in enumerate(frames):
        x, y = (i % columns) * W, (i // columns) * (H + cap_h)
        canvas.paste(Image.fromarray(f), (x, y + cap_h))
        if captions:
            draw.text((x + 3, y + 1), captions[i], fill=(0, 0, 0))
    _atomic_save(canvas, path, optimize=True)
