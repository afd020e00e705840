"""ByteMini-v2 shoe-lacing simulation (dm-control), see :mod:`bytemini.torchrl_env`
for the episode data format and :mod:`bytemini.task` for the action layout."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")

from .task import ACTION_STATE_PAIRS, EGOCENTRIC_POINTS, FAILURE_CODES, GOAL_POINTS, STAGE_NAMES, ShoeLacingSim, TaskConfig  # noqa: E402
from .dm_task import make_dm_env  # noqa: E402
from .torchrl_env import CAMERAS, ShoeLacingEnv, make_env, register_gymnasium  # noqa: E402

register_gymnasium()

__all__ = [
    "ACTION_STATE_PAIRS",
    "EGOCENTRIC_POINTS",
    "CAMERAS",
    "FAILURE_CODES",
    "GOAL_POINTS",
    "STAGE_NAMES",
    "ShoeLacingEnv",
    "ShoeLacingSim",
    "TaskConfig",
    "make_dm_env",
    "make_env",
    "register_gymnasium",
]
