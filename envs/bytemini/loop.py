"""The inner loop of a policy step, Python reference implementation.

A policy step (:data:`POLICY_DT`) runs ``SUBSTEPS`` physics steps with a
controller tick (100 Hz differential IK, then the grasp logic) every
:data:`CONTROL_EVERY` of them; after the physics the simulator checks the
state, reads the lace keypoints, counts their crossings of the eyelet rings
and builds the observation. A *loop* object does those four parts for
:class:`bytemini.task.ShoeLacingSim`:

``advance(n, settle=False)``
    ``n`` controller ticks with their physics steps (``settle``: all on the
    schedule's first row, no kinematics at the end: the settling run of a reset);
``post_step()``
    the bad-state check and the keypoints (``None`` for a bad state, else the
    keypoints' largest move, their lowest height and the relative points
    :meth:`~bytemini.lace.LaceTopology.ring_sides` may reuse);
``count_crossings(rel, s)``
    the crossing counts of the step (whether the lace tunnelled);
``observe(p0, Rb, st)``
    the observation after :func:`bytemini.observation.base_state`.

:class:`PythonLoop` here is the reference; :class:`bytemini.native.NativeLoop`
runs the same parts in compiled code with bitwise the same results. The
simulator picks one per call (:meth:`ShoeLacingSim._loop`) and never branches
on which it has.
"""
from __future__ import annotations

import mujoco
import numpy as np

from . import observation

__all__ = ["PythonLoop", "POLICY_DT", "PHYSICS_DT", "CONTROL_EVERY", "SUBSTEPS"]

POLICY_DT = 0.04
PHYSICS_DT = 0.002
CONTROL_EVERY = 5  # physics steps per controller tick: 100 Hz
#: physics steps per policy step
SUBSTEPS = int(round(POLICY_DT / PHYSICS_DT))


class PythonLoop:
    """The reference loop of a :class:`~bytemini.task.ShoeLacingSim` (see the module doc)."""

    def __init__(self, sim):
        self.sim = sim

    def advance(self, n: int, settle: bool = False) -> None:
        sim = self.sim
        m, d = sim.model, sim.data
        if settle:
            for _ in range(n):
                self.control_tick(0)
                mujoco.mj_step(m, d, CONTROL_EVERY)
            return
        ticks = sim.substeps // CONTROL_EVERY
        for _ in range(n):
            self.control_tick(min(sim._tick, ticks - 1))
            sim._tick += 1
            mujoco.mj_step(m, d, CONTROL_EVERY)
        mujoco.mj_kinematics(m, d)

    def control_tick(self, tick: int) -> None:
        """The controller on schedule row ``tick``, then the grasp logic."""
        sim = self.sim
        mm = sim.m
        mm.ctrl.apply_fast(mm.data, sim._sched_pos[tick], sim._sched_R[tick], sim._grip_cmd, sim._base_vel)
        sim.grasps.update(mm, sim._grip_cmd)

    def post_step(self):
        mm, lace = self.sim.m, self.sim.lace
        # MuJoCo resets a state it finds non-finite and counts a warning: any of
        # them, a non-finite state or a runaway velocity ends the episode as an
        # instability (max |x| is NaN or inf exactly when an entry is)
        bad = mm.v_bad_warnings.any()
        if bad or not (np.abs(mm.v_qpos).max() < np.inf and np.abs(mm.v_qvel).max() <= 200.0):
            return None
        lace.keypoints_world(mm)
        kp = lace.kp
        # the keypoints' largest move and lowest height (all above / any below a height)
        return np.abs(kp - lace.prev_kp).max(), kp[:, 2].min(), None

    def count_crossings(self, rel: np.ndarray, s: np.ndarray) -> bool:
        return self.sim.lace.count(rel, s)

    def observe(self, p0, Rb, st):
        return observation.observe(self.sim, p0, Rb, st)
