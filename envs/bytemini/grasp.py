"""Grasps: the welds of the grippers to the lace and to the shoe's heel tab.

A closed gripper whose jaws stopped on the lace (the jaw gap in the lace
window, or with ``TaskConfig.grasp_capture`` any closed gap below it) with a
lace piece at the pinch point is welded to the lace body carrying that piece;
jaws stopped on the heel tab (twice as thick) with the pinch point in the tab's
box weld the gripper to the shoe. A grasp ends when the gripper opens, or slips
when its weld force passes the cap (``grasp_force_cap`` /
``shoe_grasp_force_cap``). :meth:`Grasps.update` runs once per controller tick.
"""
from __future__ import annotations

import math

import mujoco
import numpy as np

from .lace import polyline_world

__all__ = ["Grasps"]


class Grasps:
    """The grasp state of both grippers and the per-tick grasp logic.

    Args:
        geom (SceneGeometry): lace and heel-tab dimensions.
        config (TaskConfig): force caps and the grasp capture.

    Attributes:
        held: per gripper, the lace body it holds (``-1``: none), int ``[2]``.
        held_shoe: per gripper, whether it holds the shoe by its heel tab.
        slip_events: grasps lost to the force cap in this episode.
        tab_on: whether the heel tab is part of this episode (:meth:`enable_tab`).
        lace_gap, tab_gap: the jaw gaps (m, open intervals) of a grasp onto the
            lace and onto the tab.
        native_windows: what the native fast path hands back to :meth:`update`
            (``lace_lo, lace_hi, tab_lo, tab_hi``; with a grasp capture any
            closed gap below the lace window's top).
    """

    def __init__(self, geom, config):
        self.geom, self.config = geom, config
        lr, tab = geom.lace_radius, 2 * geom.heel_tab_half[0]
        self.lace_gap = (2 * lr - 0.002, 2 * lr + 0.0015)
        self.tab_gap = (tab - 0.002, tab + 0.002)
        self.native_windows = (-math.inf if config.grasp_capture > 0 else self.lace_gap[0],
                               self.lace_gap[1], *self.tab_gap)
        self.tab_on = False
        self.slip_events = 0
        self.release_all()

    def release_all(self) -> None:
        """Forget every grasp (the welds themselves are the MjData's)."""
        self.held = np.full(2, -1)
        self.held_shoe = [False, False]  # a gripper welded to the shoe (heel tab)

    @property
    def holding(self) -> bool:
        """Does either gripper hold the lace or the shoe?"""
        held, hs = self.held.tolist(), self.held_shoe
        return held[0] >= 0 or held[1] >= 0 or hs[0] or hs[1]

    def update(self, mm, grip_cmd: np.ndarray) -> None:
        """One controller tick of the grasp logic on ``mm`` (a :class:`bytemini.model.SimModel`)
        under the gripper commands ``grip_cmd`` ``[2]`` (0 closed .. 1 open)."""
        # per tick: Python values of the (small) grasp state, and the common
        # case (nothing held, both grippers open) settled without numpy
        held_l, grip_l, hs = self.held.tolist(), grip_cmd.tolist(), self.held_shoe
        if held_l[0] < 0 and held_l[1] < 0 and grip_l[0] >= 0.5 and grip_l[1] >= 0.5 and not (hs[0] or hs[1]):
            return
        d, g = mm.data, self.geom
        for a in range(2):
            if hs[a]:  # holding the shoe by its heel tab
                if grip_l[a] > 0.5:
                    self._release_shoe(mm, a)
                elif self._weld_force(d, mm.shoe_weld[a]) > self.config.shoe_grasp_force_cap:
                    self._release_shoe(mm, a)
                    self.slip_events += 1
                continue
            held = held_l[a]
            if held >= 0:
                eq = mm.weld[a, held]
                if grip_l[a] > 0.5:
                    self._release(mm, a)
                    continue
                rows = np.nonzero((d.efc_type[: d.nefc] == 0) & (d.efc_id[: d.nefc] == eq))[0]
                if len(rows) >= 3 and np.linalg.norm(d.efc_force[rows[:3]]) > self.config.grasp_force_cap:
                    self._release(mm, a)
                    self.slip_events += 1
                continue
            if grip_l[a] >= 0.5:
                continue
            f0, f1 = mm.v_finger_q[a].tolist()
            gap = f0 + f1  # = the two-element sum, bitwise
            # the jaws must have closed *onto* the lace (stopped by it), so that
            # the squeezed segment lies aligned between the pads when welded
            capture = self.config.grasp_capture
            (lo, hi), (tlo, thi) = self.lace_gap, self.tab_gap
            onto = lo < gap < hi
            if not onto and not (capture > 0 and gap <= lo):
                # or onto the heel tab, which is twice as thick as the lace
                if tlo < gap < thi and abs(d.qvel[mm.finger_dof[a]]).max() <= 0.01:
                    self._try_grasp_shoe(mm, a)
                continue
            if abs(d.qvel[mm.finger_dof[a]]).max() > 0.01:
                continue
            p = d.site_xpos[mm.ctrl.site[a]]
            kp = polyline_world(mm)
            seg_a, seg_b = kp[:-1], kp[1:]
            ab = seg_b - seg_a
            t = np.clip(np.einsum("ij,ij->i", p - seg_a, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
            dist = np.linalg.norm(seg_a + t[:, None] * ab - p, axis=1)
            j = int(np.argmin(dist))
            if dist[j] > g.lace_radius + (0.006 if onto else capture):
                continue
            # polyline piece j is carried by lace body j (both ordered from the left tip)
            self._weld(mm, mm.weld[a, j], mm.gripper_body[a], mm.lace_body[j])
            self.held[a] = j

    @staticmethod
    def _weld(mm, eq: int, b1: int, b2: int) -> None:
        """Activate weld ``eq`` of body ``b1`` to ``b2`` as they are now (relative pose kept)."""
        m, d = mm.model, mm.data
        R1 = d.xmat[b1].reshape(3, 3)
        m.eq_data[eq, 3:6] = R1.T @ (d.xpos[b2] - d.xpos[b1])
        qi, rq = np.empty(4), np.empty(4)
        mujoco.mju_negQuat(qi, d.xquat[b1])
        mujoco.mju_mulQuat(rq, qi, d.xquat[b2])
        m.eq_data[eq, 6:10] = rq
        d.eq_active[eq] = 1

    @staticmethod
    def _weld_force(d, eq: int) -> float:
        """Norm of the translational force of an active weld (its first three constraint rows)."""
        rows = np.nonzero((d.efc_type[: d.nefc] == 0) & (d.efc_id[: d.nefc] == eq))[0]
        return float(np.linalg.norm(d.efc_force[rows[:3]])) if len(rows) >= 3 else 0.0

    def enable_tab(self, mm, on: bool) -> None:
        """Make the heel tab a part of this episode (collides with the
        grippers, graspable, rendered) or not (no collision, no grasp, hidden).

        It is on only in episodes whose shoe the robot has to move
        (:func:`bytemini.layout.shoe_out_of_reach`, never at difficulty 0): a
        gripper that brushes the tab changes the physics, and a visible tab the
        images, of episodes that never need it (measured: 2 of 40 noisy
        difficulty-0 episodes touched it).
        """
        m, t = mm.model, mm.tab_geom
        self.tab_on = bool(on)
        # the broadphase filters bodies by the union of their geoms' bits
        # (compiled), so the tab's own body gets the same switch
        m.geom_conaffinity[t] = m.body_conaffinity[m.geom_bodyid[t]] = 8 if on else 0
        m.geom_group[t] = 1 if on else 4  # the renderers show groups 0-2
        m.geom_rgba[t, 3] = 1.0 if on else 0.0

    def _try_grasp_shoe(self, mm, a: int) -> None:
        """Weld gripper ``a`` to the shoe when its pinch point is between the
        jaws' hold on the heel tab (inside the tab's box, a few mm of slack
        along its faces)."""
        d, g = mm.data, self.geom
        if self.held_shoe[1 - a] or not self.tab_on:
            return  # one hand on the shoe at a time; no tab in this episode
        R = mm.v_xmat[mm.shoe_body].reshape(3, 3)
        loc = (d.site_xpos[mm.ctrl.site[a]] - d.site_xpos[mm.tab_site]) @ R
        hx, hy, hz = g.heel_tab_half
        if abs(loc[0]) < hx and abs(loc[1]) < hy + 0.004 and abs(loc[2]) < hz + 0.004:
            self._weld(mm, mm.shoe_weld[a], mm.gripper_body[a], mm.shoe_body)
            self.held_shoe[a] = True

    def _release_shoe(self, mm, a: int) -> None:
        mm.data.eq_active[mm.shoe_weld[a]] = 0
        self.held_shoe[a] = False

    def _release(self, mm, a: int) -> None:
        mm.data.eq_active[mm.weld[a, self.held[a]]] = 0
        self.held[a] = -1
