"""The shoe-lacing task as a ``dm_control`` Task: :func:`make_dm_env` builds a
``dm_env.Environment`` (through ``dm_control.rl.control``) whose Physics and
Task drive the same :class:`bytemini.task.ShoeLacingSim` that the TorchRL env
uses, so both interfaces produce identical trajectories.
"""
from __future__ import annotations

from collections import OrderedDict

import numpy as np

from .task import ACTION_DIM, STAGE_NAMES, STATE_DIM, ShoeLacingSim, TaskConfig

__all__ = ["make_dm_env"]


def _dm_classes():
    """Build the dm_control classes lazily (keeps ``import bytemini`` light)."""
    from dm_control import mujoco as dm_mujoco
    from dm_control.rl import control
    from dm_env import specs

    class LacingPhysics(dm_mujoco.Physics):
        """The Physics of the simulator's current model; ``step`` runs the
        100 Hz controller and the grasp logic between 5-step physics chunks."""

        sim: "ShoeLacingSim"

        def step(self, nstep: int = 1):
            self.sim.advance(nstep)

        def reset_context(self):
            import contextlib

            return contextlib.nullcontext()

    class ShoeLacingTask(control.Task):
        """The shoe-lacing task (reward, stages, failures) as a dm_control Task."""

        def __init__(self, sim: ShoeLacingSim):
            self.sim = sim
            self._obs = None
            self._reward = 0.0
            self._terminated = False
            self._truncated = False

        def initialize_episode(self, physics):
            self._obs = self.sim.reset()
            if physics.data.ptr is not self.sim.data:  # another shoe size
                physics._reload_from_data(self.sim.m.physics.data)
            self._reward, self._terminated, self._truncated = 0.0, False, False

        def before_step(self, action, physics):
            self.sim.set_action(action)

        def after_step(self, physics):
            self._obs, self._reward, self._terminated, self._truncated = self.sim._after_step()

        def action_spec(self, physics):
            return specs.BoundedArray(
                (ACTION_DIM,), np.float64, self.sim.action_low, self.sim.action_high, name="action"
            )

        def observation_spec(self, physics):
            return OrderedDict(
                state=specs.Array((STATE_DIM,), np.float32, name="state"),
                privileged=specs.Array((self.sim.privileged_dim,), np.float32, name="privileged"),
                stage_flags=specs.Array((len(STAGE_NAMES),), bool, name="stage_flags"),
            )

        def get_observation(self, physics):
            return self._obs

        def get_reward(self, physics):
            return self._reward

        def get_termination(self, physics):
            # a termination ends with discount 0, the step limit (truncation,
            # the simulator's, which may depend on the layout) with discount 1
            if self._terminated:
                return 0.0
            return 1.0 if self._truncated else None

    return LacingPhysics, ShoeLacingTask, control


def make_dm_env(*, config: TaskConfig | None = None, seed: int | None = None):
    """A ``dm_env.Environment`` of the task through ``dm_control.rl.control``.

    The Task and the Physics drive the same :class:`ShoeLacingSim` that the
    TorchRL env uses, so both interfaces produce identical trajectories.

    Examples:
        >>> from bytemini.dm_task import make_dm_env
        >>> env = make_dm_env(seed=0)
        >>> ts = env.reset()
        >>> sorted(ts.observation)
        ['privileged', 'stage_flags', 'state']
        >>> ts = env.step(env.sim.hold_action())
        >>> float(ts.reward)
        0.0
    """
    LacingPhysics, ShoeLacingTask, control = _dm_classes()
    sim = ShoeLacingSim(config=config, seed=seed)
    physics = LacingPhysics(sim.m.physics.data)
    physics.sim = sim
    env = control.Environment(
        physics,
        ShoeLacingTask(sim),
        time_limit=float("inf"),  # the simulator truncates (see get_termination)
        n_sub_steps=sim.substeps,
        flat_observation=False,
    )
    env.sim = sim
    return env
