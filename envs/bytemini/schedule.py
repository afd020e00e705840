"""The controller targets of a policy step's ticks: interpolated from the previous
target to the new one, linear in position and geodesic in rotation.

:class:`bytemini.task.ShoeLacingSim` latches an action into a schedule of
``ticks`` targets (``[ticks, 2, 3]`` positions, ``[ticks, 2, 3, 3]`` rotation
matrices) that the controller ticks of :meth:`~bytemini.task.ShoeLacingSim.advance`
follow, row by row.
"""
from __future__ import annotations

import math

import mujoco
import numpy as np

__all__ = ["tick_weights", "interpolate", "hold", "mat_quats"]

_EYE3 = np.eye(3)


def tick_weights(ticks: int) -> np.ndarray:
    """Interpolation weights ``[ticks, 1, 1]`` of the controller ticks within a policy step."""
    return (np.arange(1, ticks + 1) / ticks)[:, None, None]


def interpolate(prev_pos: np.ndarray, prev_R: np.ndarray, prev_q: list, a2: np.ndarray, target_pos: np.ndarray,
                alpha: np.ndarray, alpha_flat: np.ndarray) -> tuple[list, np.ndarray, np.ndarray]:
    """The schedule from the previous targets to the new ones.

    Args:
        prev_pos, prev_R: the previous targets ``[2, 3]``, ``[2, 3, 3]``.
        prev_q: the previous rotation targets as unit quaternions (Python floats).
        a2: the two arms' rows ``[2, 7]`` of the action (position, rotation vector, grip).
        target_pos: the new position targets ``[2, 3]``.
        alpha, alpha_flat: :func:`tick_weights` and its ``[:, :, 0]``.

    Returns:
        ``(target_q, sched_pos, sched_R)``: the new rotation targets as
        quaternions, the positions ``[ticks, 2, 3]`` and rotations
        ``[ticks, 2, 3, 3]`` of the ticks (the last row is the new target, as
        the schedule rounds it).
    """
    # controller targets for the ticks of this policy step: linear in
    # position, geodesic in rotation, from the previous target to the new.
    # Rotations as unit quaternions in Python floats (two arms: cheaper
    # than small numpy arrays): the relative rotation q_t q_p^* as an
    # axis u and angle th, then R_k = (I + sin(a_k th) [u] + (1 - cos(a_k th)) [u]^2) R_p.
    rows = a2.tolist()
    qp = prev_q
    qt, axes, angles = [], [], []
    for k in range(2):
        vx, vy, vz = rows[k][3:6]
        th = math.sqrt(vx * vx + vy * vy + vz * vz)
        if th > 1e-12:
            f = math.sin(0.5 * th) / th
            q1 = (math.cos(0.5 * th), f * vx, f * vy, f * vz)
        else:
            q1 = (1.0, 0.5 * vx, 0.5 * vy, 0.5 * vz)
        qt.append(q1)
        w1, x1, y1, z1 = q1
        w2, x2, y2, z2 = qp[k]
        # q1 * conj(q2), the shorter way round (w >= 0)
        w = w1 * w2 + x1 * x2 + y1 * y2 + z1 * z2
        x = w2 * x1 - w1 * x2 - y1 * z2 + z1 * y2
        y = w2 * y1 - w1 * y2 - z1 * x2 + x1 * z2
        z = w2 * z1 - w1 * z2 - x1 * y2 + y1 * x2
        if w < 0.0:
            w, x, y, z = -w, -x, -y, -z
        sn = math.sqrt(x * x + y * y + z * z)
        if sn > 1e-12:
            axes.append((x / sn, y / sn, z / sn))
            angles.append(2.0 * math.atan2(sn, w))
        else:
            axes.append((1.0, 0.0, 0.0))
            angles.append(0.0)
    (ux, uy, uz), (vx, vy, vz) = axes
    K = np.array([
        [[0.0, -uz, uy], [uz, 0.0, -ux], [-uy, ux, 0.0]],
        [[0.0, -vz, vy], [vz, 0.0, -vx], [-vy, vx, 0.0]],
    ])
    ath = alpha_flat * angles  # [ticks, 2]
    sk = np.sin(ath)[..., None, None]
    ck = (1.0 - np.cos(ath))[..., None, None]
    sched_pos = prev_pos + alpha * (target_pos - prev_pos)
    sched_R = (_EYE3 + sk * K + ck * (K @ K)) @ prev_R
    return qt, sched_pos, sched_R


def hold(target_pos: np.ndarray, target_R: np.ndarray, ticks: int) -> tuple[np.ndarray, np.ndarray]:
    """A schedule that holds the targets: ``ticks`` copies of each."""
    sched_pos = np.repeat(np.ascontiguousarray(target_pos, dtype=float)[None], ticks, 0)
    sched_R = np.repeat(np.ascontiguousarray(target_R, dtype=float)[None], ticks, 0)
    return sched_pos, sched_R


def mat_quats(R: np.ndarray) -> list:
    """Unit quaternions (w, x, y, z; Python floats) of rotation matrices ``[n, 3, 3]``."""
    q = np.empty(4)
    out = []
    for Ri in R:
        mujoco.mju_mat2Quat(q, np.ascontiguousarray(Ri, dtype=float).reshape(9))
        out.append(tuple(q.tolist()))
    return out
