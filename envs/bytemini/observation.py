"""The observation vectors of :class:`bytemini.task.ShoeLacingSim` (layout in
:mod:`bytemini.task`): ``state`` (proprioception, float32 ``[48]``) and
``privileged`` (lace, eyelets, shoe, grasps, counts, target, stages), written
straight into float32 arrays (float64 math, one rounding).

:func:`observe` is the reference implementation; the native loop
(:class:`bytemini.native.NativeLoop`) fills the same entries with ``bm_obs``.
"""
from __future__ import annotations

import math
from collections import OrderedDict

import numpy as np

from .controller import mat_to_rotvec

__all__ = ["STATE_DIM", "privileged_dim", "base_state", "observe"]

#: base odometry (3) and velocity (3), then per arm 21 entries
STATE_DIM = 6 + 2 * 21


def privileged_dim(num_keypoints: int, num_eyelets: int, num_stages: int) -> int:
    """Length of the privileged vector: keypoints, eyelet centres, shoe pose, grasps,
    end counts, target one-hots, stage flags."""
    ne2 = 2 * num_eyelets
    return 3 * num_keypoints + 3 * ne2 + 6 + 4 + 2 * ne2 + 2 + ne2 + num_stages


def base_state(mm) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A fresh state vector with its base entries (odometry, base-frame velocity)
    written, and the base frame ``(p0, Rb)`` (the controller's buffers: read
    before its next ``base_frame`` call)."""
    c = mm.ctrl
    qpos, qvel = mm.v_qpos, mm.v_qvel
    b0, bd0 = c.base_q[0], c.base_dof[0]  # consecutive (checked by the controller)
    x, y, yaw = qpos[b0 : b0 + 3].tolist()
    cy, sy = math.cos(yaw), math.sin(yaw)
    p0, Rb = c.base_frame_from(x, y, cy, sy)
    st = np.empty(STATE_DIM, dtype=np.float32)
    vx, vy, wz = qvel[bd0 : bd0 + 3].tolist()
    st[0:6] = (x, y, yaw, cy * vx + sy * vy, cy * vy - sy * vx, wz)
    return st, p0, Rb


def observe(sim, p0: np.ndarray, Rb: np.ndarray, st: np.ndarray) -> OrderedDict:
    """The rest of the observation of ``sim`` (after :func:`base_state`): the arms'
    entries of ``st`` and the privileged vector."""
    mm = sim.m
    c, lace = mm.ctrl, sim.lace
    arms = st[6:].reshape(2, 21)  # per arm: q, qd, pinch position, rotation vector, jaw
    arms[:, 0:7] = mm.v_arm_q
    arms[:, 7:14] = mm.v_arm_qd
    np.matmul(mm.v_pinch_xpos - p0, Rb, out=arms[:, 14:17])
    R = np.matmul(Rb.T, mm.v_pinch_xmat)  # [2, 3, 3], base frame
    rv = sim._rv
    mat_to_rotvec(R[0], out=rv[0])
    mat_to_rotvec(R[1], out=rv[1])
    fq = mm.v_finger_q
    arms[:, 20] = (fq[:, 0] + fq[:, 1]) / (2 * c.finger_travel)
    mat_to_rotvec(Rb.T @ mm.v_shoe_xmat, out=rv[2])
    arms[:, 17:20] = rv[:2]
    pr = np.empty(sim.privileged_dim, dtype=np.float32)
    W = lace.world_pts  # lace keypoints, eyelet centres, shoe origin
    i = 3 * len(W)
    np.matmul(W - p0, Rb, out=pr[:i].reshape(-1, 3))
    pr[i : i + 3] = rv[2]
    i += 3
    nb = mm.nb
    for h in sim.grasps.held.tolist():
        pr[i] = float(h >= 0)
        pr[i + 1] = (2.0 * h / (nb - 1) - 1.0) if h >= 0 else 0.0
        i += 2
    ne2 = 2 * sim.geom.num_eyelets
    pr[i : i + 2 * ne2] = lace.end_counts.reshape(-1)
    i += 2 * ne2
    pr[i : i + 2 + ne2] = sim._onehots  # target end, target ring
    i += 2 + ne2
    pr[i:] = sim.stages
    return OrderedDict(state=st, privileged=pr, stage_flags=sim.stages.copy())
