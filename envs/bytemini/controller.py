"""Low-level control: wrist-pose targets to joint servo targets.

The policy runs at 25 Hz and sends, per arm, a pinch-point pose in the robot
base frame (position + rotation vector) and a gripper command; this module
runs at 100 Hz (every 5 physics steps of 2 ms) and turns the pose into arm
joint targets by damped-least-squares differential IK,

.. math::

    \\Delta q = J^\\top (J J^\\top + \\lambda^2 I)^{-1} e
        + (I - J^+ J)\\, k_n (q_{home} - q),

with ``e`` the 6-D pose error (position, rotation vector of ``R^* R^\\top``),
clipped per tick and per joint. The arm servos (MuJoCo position actuators with
torque limits) track ``q + Δq`` on the gravity-compensated arms, so a blocked
arm stays compliant instead of winding up. The target is interpolated linearly
(position) and geodesically (rotation) from the previous policy action to the
new one over the policy period, which keeps servo commands smooth.
"""
from __future__ import annotations

import math

import mujoco
import numpy as np

from .robot import ARM_JOINTS, SIDES

__all__ = ["DiffIKController", "quat_to_rotvec", "rotvec_to_quat", "rotvec_to_mat", "mat_to_rotvec"]


def rotvec_to_quat(v: np.ndarray) -> np.ndarray:
    """Rotation vector(s) ``[..., 3]`` to unit quaternions ``[..., 4]`` (w, x, y, z)."""
    v = np.asarray(v, dtype=float)
    ang = np.linalg.norm(v, axis=-1, keepdims=True)
    half = 0.5 * ang
    # sin(x/2)/x -> 1/2 as x -> 0
    k = np.where(ang > 1e-9, np.sin(half) / np.maximum(ang, 1e-12), 0.5 - ang**2 / 48.0)
    return np.concatenate([np.cos(half), k * v], axis=-1)


def rotvec_to_mat(v: np.ndarray) -> np.ndarray:
    """Rotation vectors ``[..., 3]`` to matrices ``[..., 3, 3]`` (Rodrigues)."""
    v = np.asarray(v, dtype=float)
    # |v| as np.linalg.norm computes it, without its dispatch
    th = np.sqrt(np.add.reduce(v * v, axis=-1))[..., None, None]
    # the skew matrix [v]x, row-major, in one gather; its diagonal is v_0 * 0
    # (a signed zero), which gives the same matrix bitwise as exact zeros:
    # it only ever meets 1 + (+-0) or a sum with a non-zero term or a +0
    K = (v[..., _K_SRC] * _K_SIGN).reshape(v.shape[:-1] + (3, 3))
    small = th < 1e-8
    if small.any():
        ths = np.where(small, 1.0, th)
        a = np.where(small, 1.0 - th**2 / 6, np.sin(ths) / ths)
        b = np.where(small, 0.5 - th**2 / 24, (1 - np.cos(ths)) / ths**2)
    else:  # the common case, same values as the masked branch
        a = np.sin(th) / th
        b = (1 - np.cos(th)) / th**2
    return _EYE3 + a * K + b * (K @ K)


_K_SRC = np.array([0, 2, 1, 2, 0, 0, 1, 0, 0])
_K_SIGN = np.array([0.0, -1.0, 1.0, 1.0, 0.0, -1.0, -1.0, 1.0, 0.0])


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Unit quaternion(s) ``[..., 4]`` (w, x, y, z) to rotation vectors (angle in ``[0, π]``)."""
    q = np.asarray(q, dtype=float)
    q = np.where(q[..., :1] < 0, -q, q)
    w = np.clip(q[..., :1], -1.0, 1.0)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    ang = 2.0 * np.arctan2(s, w)
    k = np.where(s > 1e-9, ang / np.maximum(s, 1e-12), 2.0 / np.maximum(w, 1e-12))
    return k * q[..., 1:]


_Q = np.empty(4)
_EYE3 = np.eye(3)
_solve = np.linalg._umath_linalg.solve


def mat_to_rotvec(R: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Rotation matrix ``[3, 3]`` to a rotation vector (angle in ``[0, π]``).

    ``out``: a C-contiguous float64 ``[3]`` array to write into (returned).
    """
    mujoco.mju_mat2Quat(_Q, np.ascontiguousarray(R, dtype=float).reshape(9))
    if _Q[0] < 0:
        np.negative(_Q, out=_Q)
    if out is None:
        out = np.empty(3)
    mujoco.mju_quat2Vel(out, _Q, 1.0)
    return out


def two_rows(arr: np.ndarray, starts, width: int) -> np.ndarray:
    """``arr[starts[0] : starts[0] + width]`` and the same at ``starts[1]`` as one ``[2, width]`` view."""
    a0, a1 = int(starts[0]), int(starts[1])
    step = arr.strides[0]
    return np.lib.stride_tricks.as_strided(arr[a0:], shape=(2, width), strides=((a1 - a0) * step, step))


class DiffIKController:
    """Damped-least-squares IK for both arms of one :class:`mujoco.MjModel`.

    Args:
        model (mujoco.MjModel): the compiled scene.

    Keyword Args:
        damping (float): DLS damping ``λ`` (metres / radians).
        max_joint_step (float): per-tick cap on ``|Δq|`` (rad); 0.08 rad per
            10 ms is 8 rad/s.
        nullspace_gain (float): pull toward the home posture in the null space.
        rotation_weight (float): metres per radian in the pose error.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        *,
        damping: float = 0.01,
        max_joint_step: float = 0.08,
        nullspace_gain: float = 0.02,
        rotation_weight: float = 0.3,
    ):
        self.model = model
        self.damping = float(damping)
        self.max_joint_step = float(max_joint_step)
        self.nullspace_gain = float(nullspace_gain)
        self.rotation_weight = float(rotation_weight)
        jid = lambda n: model.joint(n).id  # noqa: E731
        self.qadr = np.array([[model.jnt_qposadr[jid(f"{s}_{j}")] for j in ARM_JOINTS] for s in SIDES])
        self.dadr = np.array([[model.jnt_dofadr[jid(f"{s}_{j}")] for j in ARM_JOINTS] for s in SIDES])
        self.act = np.array([[model.actuator(f"{s}_{j}").id for j in ARM_JOINTS] for s in SIDES])
        self.finger_act = np.array([[model.actuator(f"{s}_finger_{f}").id for f in ("pos", "neg")] for s in SIDES])
        self.base_act = np.array([model.actuator(n).id for n in ("base_vx", "base_vy", "base_wz")])
        self.base_q = np.array([model.jnt_qposadr[jid(n)] for n in ("base_x", "base_y", "base_yaw")])
        self.base_dof = np.array([model.jnt_dofadr[jid(n)] for n in ("base_x", "base_y", "base_yaw")])
        self.site = np.array([model.site(f"{s}_pinch").id for s in SIDES])
        self.lo = model.jnt_range[[[jid(f"{s}_{j}") for j in ARM_JOINTS] for s in SIDES], 0]
        self.hi = model.jnt_range[[[jid(f"{s}_{j}") for j in ARM_JOINTS] for s in SIDES], 1]
        self.finger_travel = float(model.jnt_range[jid("left_finger_pos"), 1])
        self.q_home = np.zeros((2, 7))
        # preallocated buffers of the control tick (one Jacobian buffer per
        # arm, rows 0:3 translational and 3:6 rotational, filled in place by
        # mj_jacSite)
        self._jac = np.zeros((2, 6, model.nv))
        self._eye6 = np.eye(6)
        self._damp_eye6 = (self.damping**2) * self._eye6
        self._J = np.empty((2, 6, 7))
        self._e = np.empty((2, 6))
        self._quat = np.empty((2, 4))
        self._A = np.empty((2, 6, 6))
        self._Rb = np.eye(3)
        self._p0 = np.zeros(3)
        self._frame_R = np.eye(3)
        self._frame_p = np.zeros(3)
        self._site_i = [int(i) for i in self.site]
        # the joints of a chain are consecutive in qpos / qvel, and so are the
        # two pinch sites (checked here): the tick reads and writes them as
        # strided views instead of gathering index arrays
        for adr in (self.qadr, self.dadr, self.base_q, self.base_dof, self.site, self.act, self.finger_act, self.base_act):
            a = np.atleast_2d(adr)
            if not np.all(np.diff(a, axis=-1) == 1):
                raise RuntimeError(f"DiffIKController: expected consecutive model addresses, got {adr.tolist()}.")
        self._bq0 = int(self.base_q[0])
        self._q0 = [int(a[0]) for a in self.qadr]
        self._d0 = [int(a[0]) for a in self.dadr]
        self._site0 = int(self.site[0])
        self._bound = None  # the MjData the views below look into
        # flat indices of each arm's 7 Jacobian columns in the [2, 6, nv] buffer,
        # and the row weights (rotational rows in metres per radian)
        nv = model.nv
        self._jac_idx = np.array(
            [[[(a * 6 + r) * nv + d0 + j for j in range(7)] for r in range(6)] for a, d0 in enumerate(self._d0)]
        )
        w = self.rotation_weight
        self._grip_key, self._grip_ctrl = None, None
        self._inv_w = 1.0 / w  # mju_quat2Vel(res, q, dt) = rotation vector / dt
        self._e_pos_rows = [self._e[a, :3] for a in range(2)]
        self._e_rot = [self._e[a, 3:] for a in range(2)]
        self._WR = np.empty((3, 3))
        self._Rb9 = self._Rb.reshape(9)
        self._Rerr = np.empty((3, 3))
        self._Rerr9 = self._Rerr.reshape(9)
        self._rhs = np.empty((2, 6))
        self._tmp6 = np.empty(6)
        self._sol = np.empty((2, 6))
        self._dq = np.empty((2, 7))
        self._quat_rows = [self._quat[a] for a in range(2)]
        self._jac_rows = [(self._jac[a, :3], self._jac[a, 3:]) for a in range(2)]
        self._jac_flat = self._jac.reshape(-1)
        self._jac_rot_flat = [self._jac[a, 3:].reshape(-1) for a in range(2)]  # views
        self._A9 = [self._A[a].reshape(-1) for a in range(2)]  # views
        self._damp9 = self._damp_eye6.reshape(-1)
        self._n = np.empty((2, 7))
        self.q_home = self.q_home  # sets the posture-term constant

    @property
    def q_home(self) -> np.ndarray:
        """Home posture ``[2, 7]`` the null-space term pulls toward."""
        return self._q_home

    @q_home.setter
    def q_home(self, value) -> None:
        self._q_home = np.array(value, dtype=float)
        self._gain_home = self.nullspace_gain * self._q_home

    def _bind(self, data: mujoco.MjData) -> None:
        """Views into ``data``'s buffers for the tick (valid while ``data`` lives)."""

        self._bound = data
        self._v_qpos = data.qpos
        self._v_arm_q = two_rows(data.qpos, self.qadr[:, 0], 7)
        self._v_arm_q_rows = [data.qpos[q0 : q0 + 7] for q0 in self._q0]
        self._v_base_q = data.qpos[self._bq0 : self._bq0 + 3]
        self._v_ctrl_arm = two_rows(data.ctrl, self.act[:, 0], 7)
        self._v_ctrl_finger = two_rows(data.ctrl, self.finger_act[:, 0], 2)
        b0 = int(self.base_act[0])
        self._v_ctrl_base = data.ctrl[b0 : b0 + 3]
        s0 = self._site0
        self._v_site_xpos = data.site_xpos[s0 : s0 + 2]
        self._v_site_xmat = data.site_xmat[s0 : s0 + 2].reshape(2, 3, 3)
        self._site_xpos_rows = [self._v_site_xpos[a] for a in range(2)]
        self._site_xmat_rows = [self._v_site_xmat[a] for a in range(2)]

    # -- frames ---------------------------------------------------------------
    @staticmethod
    def base_pose(data: mujoco.MjData, base_q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x, y, yaw = data.qpos[base_q]
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return np.array([x, y, 0.0]), R

    def base_frame(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`base_pose` (same values) in two buffers of the controller that
        the next call overwrites: for per-step code that does not keep them."""
        x, y, yaw = data.qpos[self._bq0 : self._bq0 + 3].tolist()
        c, s = math.cos(yaw), math.sin(yaw)  # = numpy's float64 cos/sin (libm)
        R, p = self._frame_R, self._frame_p
        R[0, 0], R[0, 1], R[1, 0], R[1, 1] = c, -s, s, c
        p[0], p[1] = x, y
        return p, R

    def base_frame_from(self, x: float, y: float, c: float, s: float) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`base_frame` from the base position and ``cos``/``sin`` of its yaw (same buffers)."""
        R, p = self._frame_R, self._frame_p
        R[0, 0], R[0, 1], R[1, 0], R[1, 1] = c, -s, s, c
        p[0], p[1] = x, y
        return p, R

    def pinch_pose_base(self, data: mujoco.MjData, base=None) -> tuple[np.ndarray, np.ndarray]:
        """Pinch positions ``[2, 3]`` and rotation matrices ``[2, 3, 3]`` in the base frame.

        ``base``: the :meth:`base_pose` of ``data`` when the caller has it.
        """
        p0, Rb = self.base_pose(data, self.base_q) if base is None else base
        s0 = self._site0  # the two pinch sites are consecutive
        pos = (data.site_xpos[s0 : s0 + 2] - p0) @ Rb
        R = np.matmul(Rb.T, data.site_xmat[s0 : s0 + 2].reshape(2, 3, 3))
        return pos, R

    # -- control --------------------------------------------------------------
    def apply(
        self,
        data: mujoco.MjData,
        target_pos: np.ndarray,
        target_rot: np.ndarray,
        gripper: np.ndarray,
        base_vel: np.ndarray,
    ) -> None:
        """One control tick: write ``data.ctrl`` for arms, grippers and base.

        Args:
            target_pos: ``[2, 3]`` pinch targets in the base frame.
            target_rot: ``[2, 3, 3]`` target rotations in the base frame.
            gripper: ``[2]`` commands in ``[0, 1]`` (0 closed, 1 open).
            base_vel: ``[3]`` (vx, vy, wz) in the base frame.
        """
        self.apply_fast(
            data,
            np.ascontiguousarray(target_pos, dtype=float),
            np.ascontiguousarray(target_rot, dtype=float),
            np.asarray(gripper, dtype=float),
            np.asarray(base_vel, dtype=float),
        )

    def apply_fast(self, data: mujoco.MjData, target_pos: np.ndarray, target_rot: np.ndarray, gripper: np.ndarray, base_vel: np.ndarray) -> None:
        """:meth:`apply` for C-contiguous float64 arrays (no conversion or checks).

        The reference implementation of the tick: ``bytemini/native/tick.c``
        (``ctrl_tick``) mirrors it operation by operation, and the simulator
        runs that one by default (:mod:`bytemini.native`); change the two together.
        """
        # Hot path (4 calls per policy step). The small per-arm products and
        # the 6x6 solve are MuJoCo's mju_* routines on preallocated buffers
        # (a call costs less than a numpy ufunc on arrays this small); the
        # element-wise parts stay numpy over both arms at once.
        if data is not self._bound:
            self._bind(data)
        x, y, yaw = self._v_base_q.tolist()
        # Python floats: math.cos/sin are the libm calls numpy's float64
        # cos/sin make (same values), without numpy scalars
        c, s = math.cos(yaw), math.sin(yaw)
        Rb = self._Rb
        Rb[0, 0], Rb[0, 1], Rb[1, 0], Rb[1, 1] = c, -s, s, c
        p0 = self._p0
        p0[0], p0[1] = x, y
        mu = mujoco
        m, inv_w, WR, Rerr, Rerr9, w = self.model, self._inv_w, self._WR, self._Rerr, self._Rerr9, self.rotation_weight
        quat, epos, erot, jrows, sx, sm = self._quat_rows, self._e_pos_rows, self._e_rot, self._jac_rows, self._site_xpos_rows, self._site_xmat_rows
        for a in range(2):
            # position error: p0 + Rb p* - p, rotation error: rotation vector
            # of (Rb R*) R^T (times the rotation weight), both in the world frame
            ea = epos[a]
            mu.mju_mulMatVec3(ea, self._Rb9, target_pos[a])
            mu.mju_addTo3(ea, p0)
            mu.mju_subFrom3(ea, sx[a])
            mu.mju_mulMatMat(WR, Rb, target_rot[a])
            mu.mju_mulMatMatT(Rerr, WR, sm[a])
            qa = quat[a]
            mu.mju_mat2Quat(qa, Rerr9)
            if qa[0] < 0:
                np.negative(qa, out=qa)
            mu.mju_quat2Vel(erot[a], qa, inv_w)
            jp, jr = jrows[a]
            mu.mj_jacSite(m, data, jp, jr, self._site_i[a])
            # rotational rows times w, in place over all nv columns (the same
            # product per entry as scaling the 7 gathered ones)
            jr_flat = self._jac_rot_flat[a]
            mu.mju_scl(jr_flat, jr_flat, w)
        # each arm's 7 columns in one gather
        J = self._J
        self._jac_flat.take(self._jac_idx, out=J)
        q_rows = self._v_arm_q_rows
        # dq = n + J^T (J J^T + λ² I)^-1 (e - J n): DLS step plus the posture
        # term n projected (with the damped inverse) onto the null space.
        # n = k_n (q_home - q) as gain_home + (-k_n) q (bitwise the same).
        # MuJoCo's mju_* calls on preallocated buffers: in the tick, between
        # physics chunks that have evicted the caches, each costs well under a
        # numpy ufunc call on arrays this small.
        n, A9, rhs, tmp, sol, dq, e, damp9 = self._n, self._A9, self._rhs, self._tmp6, self._sol, self._dq, self._e, self._damp9
        gh, neg_kn, A = self._gain_home, -self.nullspace_gain, self._A
        for a in range(2):
            Ja, Aa, na, dqa = J[a], A[a], n[a], dq[a]
            mu.mju_addScl(na, gh[a], q_rows[a], neg_kn)
            mu.mju_mulMatMatT(Aa, Ja, Ja)
            mu.mju_addTo(A9[a], damp9)
            mu.mju_mulMatVec(tmp, Ja, na)
            mu.mju_sub(rhs[a], e[a], tmp)
            mu.mju_cholFactor(Aa, 0.0)  # A is SPD (damped)
            mu.mju_cholSolve(sol[a], Aa, rhs[a])
            mu.mju_mulMatTVec(dqa, Ja, sol[a])
            mu.mju_addTo(dqa, na)
        # np.minimum/maximum: np.clip's dispatch costs more than the math here
        np.maximum(dq, -self.max_joint_step, out=dq)
        np.minimum(dq, self.max_joint_step, out=dq)
        dq += self._v_arm_q
        np.minimum(np.maximum(dq, self.lo, out=dq), self.hi, out=self._v_ctrl_arm)
        # gripper: 0 closed (a small negative target squeezes), 1 open; the
        # command changes once per policy step, so its targets are kept by value
        g_key = gripper.tolist() if type(gripper) is np.ndarray else np.asarray(gripper, dtype=float).tolist()
        if g_key != self._grip_key:
            g = np.minimum(np.maximum(np.asarray(gripper, dtype=float), 0.0), 1.0)
            self._grip_ctrl = (-0.004 + (self.finger_travel + 0.004) * g)[:, None]
            self._grip_key = g_key
        self._v_ctrl_finger[...] = self._grip_ctrl
        # base: body-frame velocity to world-frame joint velocity targets
        vx, vy, wz = base_vel.tolist()
        cb = self._v_ctrl_base
        cb[0], cb[1], cb[2] = c * vx - s * vy, s * vx + c * vy, wz
