"""The compiled loop of a policy step: :class:`NativeLoop`, the same four parts as
:class:`bytemini.loop.PythonLoop` (see :mod:`bytemini.loop`) on ``tick.c``'s
functions, bitwise the same results."""
from __future__ import annotations

from collections import OrderedDict

import mujoco
import numpy as np

from ..loop import CONTROL_EVERY
from ..model import BAD_WARNING_SLICE
from . import FIXED_TICK, HOLDING, NO_KINEMATICS, TAB_ON, NativeTick, load

__all__ = ["NativeLoop"]


class NativeLoop:
    """The native loop of a :class:`~bytemini.task.ShoeLacingSim`.

    :meth:`ready` gives it with the :class:`NativeTick` of the simulator's
    current model (built at first use, rebuilt when the controller's parameters
    or the grasp windows change), or ``None`` when the library is unavailable
    (the simulator then runs its :class:`~bytemini.loop.PythonLoop`).
    """

    def __init__(self, sim):
        self.sim = sim
        self.nt = None

    def tick(self):
        """The :class:`NativeTick` of the current model, or ``None`` (no library)."""
        sim = self.sim
        mm = sim.m
        nt = mm.native
        windows = sim.grasps.native_windows
        if nt is None or not nt.matches(mm.ctrl, mm.data) or nt.windows != windows:
            lib = load()
            if lib is None:
                return None
            if not np.all(mm.finger_dof[:, 1] == mm.finger_dof[:, 0] + 1):
                raise RuntimeError(f"bytemini: expected consecutive finger dofs, got {mm.finger_dof.tolist()}.")
            nk = mm.nb + 1
            cp = [nk, len(mm.eyelet_site), mm.tip_site[0], mm.tip_site[1], mm.shoe_body,
                  BAD_WARNING_SLICE.start, BAD_WARNING_SLICE.stop, *mm.poly_body, *mm.eyelet_site]
            nt = mm.native = NativeTick(
                lib, mm.ctrl, mm.data, windows, mm.finger_q[:, 0].tolist(), mm.finger_dof[:, 0].tolist(),
                sim.substeps // CONTROL_EVERY, CONTROL_EVERY, (cp, mm.ring_sign[:, 0]),
            )
            nt.windows = windows
        return nt

    def ready(self):
        """This loop, bound to the current model's :class:`NativeTick`, or ``None``."""
        nt = self.tick()
        if nt is None:
            return None
        self.nt = nt
        return self

    def advance(self, n: int, settle: bool = False) -> None:
        """``n`` ticks in compiled code (see :class:`bytemini.loop.PythonLoop`).

        A tick whose grasp logic has something to do (a grasp held, or a
        gripper closed on something lace- or tab-thick) gets its controller
        tick in C, then :meth:`bytemini.grasp.Grasps.update` and its physics
        steps here.
        """
        sim, nt = self.sim, self.nt
        # settle: the same ticks (all on schedule row 0), no kinematics after
        flags = FIXED_TICK | NO_KINEMATICS if settle else 0
        nt.load_schedule(sim._sched_pos, sim._sched_R, sim._grip_cmd, sim._base_vel)
        fixed = flags & FIXED_TICK
        grasps = sim.grasps
        if grasps.tab_on:
            flags |= TAB_ON
        while True:
            k = nt.advance(0 if fixed else sim._tick, n, flags | HOLDING if grasps.holding else flags)
            if not fixed:
                sim._tick += k
            n -= k
            if not n:  # all done, mj_kinematics included
                return
            # tick k: controller done, grasp logic and physics here
            grasps.update(sim.m, sim._grip_cmd)
            if not fixed:
                sim._tick += 1
            mujoco.mj_step(sim.model, sim.data, CONTROL_EVERY)
            n -= 1
            if not n:
                if not flags & NO_KINEMATICS:
                    mujoco.mj_kinematics(sim.model, sim.data)
                return

    def post_step(self):
        """The bad-state check, the keypoints and their speed and height in one C call (``bm_post``)."""
        nt, lace, mm = self.nt, self.sim.lace, self.sim.m
        buf = np.empty(nt.post_size)
        rel = np.empty(nt.rel_shape)  # fresh, as numpy's subtraction would give it
        if nt.post(buf, lace.prev_kp, rel):
            return None
        nk, nw = mm.nb + 1, nt.post_rows
        W = lace.world_pts = buf[: 3 * nw].reshape(nw, 3)
        lace.kp, lace.ring_c = W[:nk], W[nk:-1]
        lace.ring_n = buf[3 * nw :].reshape(-1, 3)
        kp_step, kz_min = nt.post_out.tolist()
        return kp_step, kz_min, rel

    def count_crossings(self, rel: np.ndarray, s: np.ndarray) -> bool:
        """The crossings, tip pieces, tunnelling check and end counts in one C call
        (``bm_cross``); an entry on a ring's rim (-1) goes to the numpy code."""
        sim = self.sim
        lace, g = sim.lace, sim.geom
        R, P = s.shape
        P -= 1
        cb = np.empty(R * P + 4 * R)
        cr = self.nt.cross(rel, s, g.num_eyelets, g.eyelet_radius, lace.total, lace.tip_pieces, cb)
        if cr < 0:
            return lace.count(rel, s)
        i = R * P
        lace.sigma, lace.total, lace.tip_pieces = cb[:i].reshape(R, P), cb[i : i + R], cb[i + R : i + 2 * R]
        lace.end_counts = cb[i + 2 * R :].reshape(2, R)
        lace.lower_piece = self.nt.cross_lower.tolist()
        return bool(cr)

    def observe(self, p0, Rb, st) -> OrderedDict:
        """:func:`bytemini.observation.observe` with ``bm_obs`` for the entries
        between the matmuls: the same float32 values."""
        sim, nt = self.sim, self.nt
        mm, lace = sim.m, sim.lace
        W = lace.world_pts  # lace keypoints, eyelet centres, shoe origin
        i = 3 * len(W)
        if nt._obs_args is None or nt.obs_oi[6] != i:
            c = mm.ctrl
            nt.obs_layout(c.qadr[:, 0].tolist(), c.dadr[:, 0].tolist(), mm.finger_q[:, 0].tolist(), i, mm.nb,
                          2 * sim.geom.num_eyelets, 2 * c.finger_travel)
        arms = st[6:].reshape(2, 21)
        np.matmul(mm.v_pinch_xpos - p0, Rb, out=arms[:, 14:17])
        R = np.matmul(Rb.T, mm.v_pinch_xmat)  # [2, 3, 3], base frame
        pr = np.empty(sim.privileged_dim, dtype=np.float32)
        np.matmul(W - p0, Rb, out=pr[:i].reshape(-1, 3))
        h0, h1 = sim.grasps.held.tolist()
        nt.obs(R, Rb.T @ mm.v_shoe_xmat, int(h0), int(h1), lace.end_counts, st, pr)
        i += 7 + 2 * len(mm.eyelet_site)
        j = i + len(sim._onehots)
        pr[i:j] = sim._onehots  # target end, target ring
        pr[j:] = sim.stages
        return OrderedDict(state=st, privileged=pr, stage_flags=sim.stages.copy())
