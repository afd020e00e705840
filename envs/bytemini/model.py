"""One compiled shoe size: the MuJoCo model and data, every index the simulator
needs, the per-step views into the data, and the arms' home posture.

:class:`bytemini.task.ShoeLacingSim` keeps one :class:`SimModel` per shoe size
(built at first use) and works on the raw ``mujoco.MjModel`` / ``MjData``
behind a ``dm_control`` Physics.
"""
from __future__ import annotations

import mujoco
import numpy as np

from .controller import DiffIKController, mat_to_rotvec, two_rows
from .robot import SIDES
from .scene import SceneGeometry, lace_body_names, scene_xml

__all__ = ["SimModel", "BAD_WARNING_SLICE"]

_BAD_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
)
_BAD_WARNING_IDX = np.array([int(w) for w in _BAD_WARNINGS])
#: MuJoCo's bad-state warnings (qpos, qvel, qacc): consecutive in mjtWarning,
#: one slice of the counters
BAD_WARNING_SLICE = slice(int(_BAD_WARNING_IDX[0]), int(_BAD_WARNING_IDX[-1]) + 1)
if not np.array_equal(np.arange(BAD_WARNING_SLICE.start, BAD_WARNING_SLICE.stop), _BAD_WARNING_IDX):
    raise RuntimeError(f"bytemini: expected consecutive MuJoCo bad-state warnings, got {_BAD_WARNING_IDX.tolist()}.")


class SimModel:
    """One compiled shoe size with every index the simulator needs."""

    def __init__(self, geom: SceneGeometry, scale: float):
        from dm_control import mujoco as dm_mujoco

        self.scale = scale
        # a dm_control Physics owns the structs; the simulator works on the raw
        # mujoco.MjModel / MjData behind it (no per-call wrapper overhead)
        self.physics = dm_mujoco.Physics.from_xml_string(scene_xml(geom, shoe_scale=scale))
        self.model = self.physics.model.ptr
        m = self.model
        self.data = self.physics.data.ptr
        self.ctrl = DiffIKController(m)
        names = lace_body_names(geom)
        self.lace_body = np.array([m.body(n).id for n in names])
        self.lace_dof = np.concatenate(
            [np.arange(m.jnt_dofadr[m.body_jntadr[b]], m.jnt_dofadr[m.body_jntadr[b]] + m.body_dofnum[b]) for b in self.lace_body]
        )
        self.tip_site = np.array([m.site("lace_l_tip").id, m.site("lace_r_tip").id])
        self.seg_centre_site = np.array([m.site(f"{n}_c").id for n in names])
        self.mid_body = m.body("lace_mid").id
        self.shoe_body = m.body("shoe").id
        self.shoe_qadr = m.jnt_qposadr[m.joint("shoe").id]
        self.shoe_dadr = m.jnt_dofadr[m.joint("shoe").id]
        self.lace_qadr = m.jnt_qposadr[m.joint("lace_mid").id]
        self.eyelet_site = np.array(
            [m.site(f"eyelet_{row}{k}").id for row in SIDES for k in range(geom.num_eyelets)]
        )
        nb = len(names)
        self.weld = np.array([[m.equality(f"grasp_{s}_{b}").id for b in names] for s in SIDES])
        self.shoe_weld = [int(m.equality(f"grasp_{s}_shoe").id) for s in SIDES]
        self.tab_site = int(m.site("heel_tab").id)
        self.tab_geom = int(m.geom("heel_tab").id)
        self.gripper_body = np.array([m.body(f"{s}_link7").id for s in SIDES])
        self.finger_q = np.array(
            [[m.jnt_qposadr[m.joint(f"{s}_finger_{f}").id] for f in ("pos", "neg")] for s in SIDES]
        )
        self.finger_dof = np.array(
            [[m.jnt_dofadr[m.joint(f"{s}_finger_{f}").id] for f in ("pos", "neg")] for s in SIDES]
        )
        self.shoe_geoms = np.array([i for i in range(m.ngeom) if m.geom_bodyid[i] == self.shoe_body])
        # per-step reads as views into this model's MjData (it lives as long as
        # the model): the arms' joint blocks and finger joints as [2, k] views,
        # the lace polyline's bodies (all but the middle one, left tip -> right
        # tip) and the ring sign of the inward axes (-y on the left row)
        c, d = self.ctrl, self.data
        self.v_arm_q = two_rows(d.qpos, c.qadr[:, 0], 7)
        self.v_arm_qd = two_rows(d.qvel, c.dadr[:, 0], 7)
        if not np.all(self.finger_q[:, 1] == self.finger_q[:, 0] + 1):
            raise RuntimeError(f"bytemini: expected consecutive finger joints, got {self.finger_q.tolist()}.")
        self.v_finger_q = two_rows(d.qpos, self.finger_q[:, 0], 2)
        n = geom.lace_segments_per_side
        self.poly_body = np.concatenate([self.lace_body[:n], self.lace_body[n + 1 :]])
        ne = geom.num_eyelets
        self.ring_sign = np.concatenate([np.full(ne, -1.0), np.ones(ne)])[:, None]
        self.upper_geoms = np.array([m.geom(n).id for n in ("upper", "toe")])
        # MjData attribute access builds a new array view each time: the
        # per-step reads use these (views into the same buffers)
        self.v_qpos, self.v_qvel = d.qpos, d.qvel
        self.v_xpos, self.v_xmat, self.v_site_xpos = d.xpos, d.xmat, d.site_xpos
        self.v_bad_warnings = d.warning.number[BAD_WARNING_SLICE]
        s0 = int(c.site[0])  # the two pinch sites are consecutive (checked by the controller)
        self.v_pinch_xpos = d.site_xpos[s0 : s0 + 2]
        self.v_pinch_xmat = d.site_xmat[s0 : s0 + 2].reshape(2, 3, 3)
        self.v_shoe_xmat = d.xmat[self.shoe_body].reshape(3, 3)
        self.v_shoe_y = self.v_shoe_xmat[:, 1]
        self.nb = nb
        self.q_home = self._home_posture()
        self.ctrl.q_home = self.q_home.copy()
        self.native = None  # the NativeTick of ``data`` (built at first use)

    def _home_posture(self) -> np.ndarray:
        """IK solution for both grippers pointing down above the table."""
        m, d = self.model, mujoco.MjData(self.model)
        target = np.array([[0.42, 0.2, 0.95], [0.42, -0.2, 0.95]])
        c = self.ctrl
        init = np.array([-0.4, 0.0, 0.0, -1.4, 0.0, 1.8, 0.0])
        for a in range(2):
            d.qpos[c.qadr[a]] = init
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        for _ in range(200):
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            for a in range(2):
                sid = c.site[a]
                e = np.concatenate([target[a] - d.site_xpos[sid], 0.5 * mat_to_rotvec(d.site_xmat[sid].reshape(3, 3).T)])
                mujoco.mj_jacSite(m, d, jacp, jacr, sid)
                J = np.vstack([jacp[:, c.dadr[a]], 0.5 * jacr[:, c.dadr[a]]])
                dq = J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(6), e)
                d.qpos[c.qadr[a]] = np.clip(d.qpos[c.qadr[a]] + dq, c.lo[a], c.hi[a])
        return np.array([d.qpos[c.qadr[a]] for a in range(2)])

