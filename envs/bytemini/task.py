"""The shoe-lacing task: randomisation, instruction, reward, stages, failures.

:class:`ShoeLacingSim` is the simulator core (numpy in, numpy out, no
TensorDict), used by the TorchRL env, the teleoperator and the tests;
:class:`ShoeLacingTask` exposes the same logic as a ``dm_control`` Task, and
:func:`make_dm_env` builds a ``dm_env`` environment from it.

Action (17 float, robot base frame: x forward, y left, z up; the frame moves
with the base):

====== =================================================================
index  meaning
====== =================================================================
0:3    left pinch-point position target (m)
3:6    left pinch rotation target, rotation vector (rad); identity = the
       gripper points down, jaws close along y
6      left gripper command, 0 closed .. 1 open
7:14   the same for the right arm
14:17  base velocity (vx, vy, wz) in the base frame (m/s, rad/s)
====== =================================================================

Out-of-bound actions are clipped to :attr:`ShoeLacingSim.action_low` /
``action_high`` (documented clip); a wrong shape or a non-finite entry raises.
The mirror map of every vector is a signed permutation (see
:mod:`bytemini.symmetry`): positions flip ``y``, rotation vectors flip ``x``
and ``z``, arms swap.

State (48 float): base odometry x, y, yaw; base velocity vx, vy, wz (base
frame); then per arm (left, right): 7 joint angles, 7 joint velocities, pinch
position (3) and rotation vector (3) in the base frame, jaw opening in [0, 1].

Privileged (``privileged_dim`` = 143 float with the default scene, base
frame): 22 lace keypoints (the polyline of the 21 links from the left tip to
the right tip, 66); the 10 eyelet centres (left row 0..4, right row 0..4;
30); shoe position (3) and rotation vector (3); per gripper: holding flag and
held position along the lace in [-1, 1] (-1 left tip); per lace end (left,
right) the signed crossing count of that end's portion through every eyelet
(20); the target end one-hot (2); the target eyelet one-hot (10); the stage
flags (5). A grasp of the shoe's heel tab (a gripper welded to the shoe, to
pull it near or turn it) is not a holding flag: it shows in the shoe pose
moving with the hand and in the jaw opening (the tab is 12 mm thick, the
lace 6 mm).

Threading: for every eyelet ring the lace polyline's pieces crossing the
ring's disk (radius = ring centre line) are counted with sign (+1 along the
ring's inward axis, i.e. from the outside of the row toward the shoe's
middle). The portion of the lace beyond the crossing of the
end's own lower eyelet is "the end"; the end is threaded through an eyelet
when its count there is +1. A change of a ring's total count that is not the
change of the two tip pieces' crossings (the tip went through) is the lace
passing through the ring's rod: a tunnelling event (a physics failure).
"""
from __future__ import annotations

import math
import os
from collections import OrderedDict
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np

# headless by default: dm_control picks its GL backend at import time
os.environ.setdefault("MUJOCO_GL", "egl")

from . import native as _native
from .controller import DiffIKController, mat_to_rotvec, rotvec_to_mat, rotvec_to_quat, two_rows
from .robot import ARM_JOINTS, SIDES
from .scene import SHOE_COLOURS, SHOE_SCALES, SceneGeometry, lace_body_names, scene_xml

__all__ = [
    "TaskConfig",
    "ShoeLacingSim",
    "ACTION_STATE_PAIRS",
    "make_dm_env",
    "STAGE_NAMES",
    "FAILURE_CODES",
    "ORDINALS",
]

#: Stage flags, in order (latched once reached within an episode).
STAGE_NAMES = ("picked", "threaded", "handed_over", "pulled_tight", "put_down")
#: Termination reasons.
FAILURE_CODES = {0: "none", 1: "lace_off_table", 2: "wrong_eyelet", 3: "physics_instability", 4: "tunnelling"}
ORDINALS = ("first", "second", "third", "fourth", "fifth", "sixth")

STATE_DIM = 6 + 2 * 21
_BAD_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
)
_BAD_WARNING_IDX = np.array([int(w) for w in _BAD_WARNINGS])
# the three are consecutive in mjtWarning: one slice of the counters
_BAD_WARNING_SLICE = slice(int(_BAD_WARNING_IDX[0]), int(_BAD_WARNING_IDX[-1]) + 1)
if not np.array_equal(np.arange(_BAD_WARNING_SLICE.start, _BAD_WARNING_SLICE.stop), _BAD_WARNING_IDX):
    raise RuntimeError(f"bytemini: expected consecutive MuJoCo bad-state warnings, got {_BAD_WARNING_IDX.tolist()}.")
ACTION_DIM = 17
#: ``(action index, state index)``: the state entry that measures each commanded pose entry
#: (pinch position and rotation vector of each arm, both in the base frame). Policies that
#: predict pose targets relative to the measured pose use it.
ACTION_STATE_PAIRS = tuple(
    (7 * a + i, 6 + 21 * a + 14 + i) for a in range(2) for i in range(6)
)
POLICY_DT = 0.04
PHYSICS_DT = 0.002
CONTROL_EVERY = 5  # physics steps per controller tick: 100 Hz


@dataclass(frozen=True)
class TaskConfig:
    """Task and randomisation settings.

    Keyword Args:
        difficulty (float): in [0, 1]; scales the shoe-pose and lace-layout
            randomisation and the chances of a far-away or rotated shoe and
            of crossed ends (the two free ends laid crossing in front of the
            toe, probability ``0.25 * difficulty``), of a shoe out of the
            base's reach (on the far side of the table, ``0.05 * difficulty``)
            and of a shoe turned across the table (yaw 1.1-1.5 rad,
            ``0.05 * difficulty``); the last three are never drawn at 0, where
            the layouts are repeatable, and the last two always without crossed
            ends. A shoe out of reach or turned across cannot be faced by
            driving or turning the base (the table edge stops the torso at
            base x = ``table_x[0]``): the robot has to pull or turn the shoe
            by its heel tab.
        target_eyelets (tuple of int): eyelet indices an instruction may name
            (0 is the lower eyelet the lace already goes through).
        target_ends (tuple of str): lace ends an instruction may name.
        max_steps (int): policy steps before truncation (25 Hz).
        shoe_move_steps (int): extra policy steps of an episode whose shoe
            the robot has to move first (:meth:`ShoeLacingSim.shoe_out_of_reach`;
            never at difficulty 0).
        grasp_force_cap (float): weld force (N) above which a grasp slips.
        shoe_grasp_force_cap (float): the same for a grasp of the shoe's heel tab.
        grasp_capture (float): how forgiving a lace grasp is (m). 0: the jaws
            must close *onto* the lace (stopped by it, the squeezed segment
            between the pads). > 0: jaws that close (onto the lace or fully)
            with a lace segment within this distance of the pinch point take
            it -- a grasp that tolerates a pinch a little above or beside the
            lace, a difficulty knob of cloned policies' precision.
        terminate_on_failure (bool): end the episode on a detected failure.
        settle_steps (int): physics steps run after the lace is laid out.
        geometry (SceneGeometry): scene dimensions.
    """

    difficulty: float = 0.5
    target_eyelets: tuple = (1, 2, 3, 4)
    target_ends: tuple = ("left", "right")
    max_steps: int = 600
    shoe_move_steps: int = 200
    grasp_force_cap: float = 25.0
    shoe_grasp_force_cap: float = 60.0
    grasp_capture: float = 0.0
    terminate_on_failure: bool = True
    settle_steps: int = 150
    geometry: SceneGeometry = field(default_factory=SceneGeometry)

    def __post_init__(self):
        if not 0.0 <= float(self.difficulty) <= 1.0:
            raise ValueError(f"TaskConfig.difficulty must be in [0, 1], got {self.difficulty}.")
        n = self.geometry.num_eyelets
        if not self.target_eyelets or any(not 1 <= int(k) < n for k in self.target_eyelets):
            raise ValueError(f"TaskConfig.target_eyelets must be non-empty indices in 1..{n - 1}, got {self.target_eyelets}.")
        if not self.target_ends or any(e not in SIDES for e in self.target_ends):
            raise ValueError(f"TaskConfig.target_ends must be a non-empty subset of {SIDES}, got {self.target_ends}.")
        if int(self.max_steps) < 1:
            raise ValueError(f"TaskConfig.max_steps must be >= 1, got {self.max_steps}.")
        if not 0.0 <= float(self.grasp_capture) <= 0.03:
            raise ValueError(f"TaskConfig.grasp_capture must be in [0, 0.03] m, got {self.grasp_capture}.")
        if int(self.shoe_move_steps) < 0:
            raise ValueError(f"TaskConfig.shoe_move_steps must be >= 0, got {self.shoe_move_steps}.")


def _rotz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _quat_from_mat(R: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R).reshape(9))
    return q


_EYE3 = np.eye(3)


def _mat_quats(R: np.ndarray) -> list:
    """Unit quaternions (w, x, y, z; Python floats) of rotation matrices ``[n, 3, 3]``."""
    q = np.empty(4)
    out = []
    for Ri in R:
        mujoco.mju_mat2Quat(q, np.ascontiguousarray(Ri, dtype=float).reshape(9))
        out.append(tuple(q.tolist()))
    return out


def _min_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation matrix taking unit vector ``a`` to unit vector ``b`` (no twist)."""
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -0.999999:
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


class _Model:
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
        self.v_bad_warnings = d.warning.number[_BAD_WARNING_SLICE]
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


class ShoeLacingSim:
    """Simulator core of the shoe-lacing task.

    Keyword Args:
        config (TaskConfig): task settings (default ``TaskConfig()``).
        seed (int, optional): seed of the episode randomisation.

    Examples:
        >>> from bytemini.task import ShoeLacingSim
        >>> sim = ShoeLacingSim(seed=0)
        >>> obs = sim.reset()
        >>> obs["state"].shape, obs["privileged"].shape
        ((48,), (143,))
        >>> obs, reward, terminated, truncated = sim.step(sim.hold_action())
        >>> reward
        0.0
    """

    stage_names = STAGE_NAMES
    failure_codes = FAILURE_CODES

    def __init__(self, *, config: TaskConfig | None = None, seed: int | None = None):
        self.config = config or TaskConfig()
        self.geom = self.config.geometry
        self._models: dict[int, _Model] = {}
        self.seed(seed)
        self._size_index = 1
        self.m = self._get_model(1)
        lo = [0.15, -0.55, 0.70, -np.pi, -np.pi, -np.pi, 0.0]
        hi = [0.85, 0.55, 1.25, np.pi, np.pi, np.pi, 1.0]
        self.action_low = np.array(lo + lo + [-0.2, -0.2, -0.5])
        self.action_high = np.array(hi + hi + [0.2, 0.2, 0.5])
        ne2 = 2 * self.geom.num_eyelets
        self.num_keypoints = self.geom.num_lace_bodies + 1
        self.privileged_dim = 3 * self.num_keypoints + 3 * ne2 + 6 + 4 + 2 * ne2 + 2 + ne2 + len(STAGE_NAMES)
        self.state_dim = STATE_DIM
        self.action_dim = ACTION_DIM
        self._episode_ready = False
        self._others, self._others_for = None, None
        self._rv = np.empty((3, 3))  # rotation-vector scratch of the observation
        # the jaw gaps (m) at which a closed gripper grasps: onto the lace, onto
        # the heel tab (twice as thick); _update_grasps and the native fast path
        # (which hands such ticks back) both read them from here
        lr, tab = self.geom.lace_radius, 2 * self.geom.heel_tab_half[0]
        self._lace_gap = (2 * lr - 0.002, 2 * lr + 0.0015)
        self._tab_gap = (tab - 0.002, tab + 0.002)
        # what the native fast path hands back: with a grasp capture any closed
        # gap below the lace window's top
        self._native_windows = (-math.inf if self.config.grasp_capture > 0 else self._lace_gap[0],
                                self._lace_gap[1], *self._tab_gap)
        #: run the controller ticks, grasp fast path and physics steps of
        #: :meth:`advance` in compiled code (:mod:`bytemini.native`; bitwise
        #: the same trajectories). From ``BYTEMINI_NATIVE`` (unset / ``auto``:
        #: when a C compiler is there, ``0``: never, ``1``: required); may be
        #: set to ``False`` to force the Python path.
        self.use_native = _native.load() is not None

    # -- models ----------------------------------------------------------------
    def _get_model(self, size_index: int) -> _Model:
        if size_index not in self._models:
            self._models[size_index] = _Model(self.geom, SHOE_SCALES[size_index])
        return self._models[size_index]

    @property
    def model(self) -> mujoco.MjModel:
        return self.m.model

    @property
    def data(self) -> mujoco.MjData:
        return self.m.data

    def seed(self, seed: int | None) -> None:
        self.rng = np.random.default_rng(seed)
        # independent streams for the randomisations added later (crossed
        # ends; then a shoe out of reach or turned across): the layouts drawn
        # from ``rng``, and the crossed ends, stay what they were
        kids = np.random.SeedSequence(seed).spawn(2)
        self._extra_rng = np.random.default_rng(kids[0])
        self._shoe_rng = np.random.default_rng(kids[1])

    # -- episode ---------------------------------------------------------------
    def reset(self, *, options: dict | None = None) -> OrderedDict:
        """Start an episode; ``options`` may fix any randomised field (see :meth:`sample_layout`)."""
        layout = self.sample_layout()
        if options:
            unknown = set(options) - set(layout)
            if unknown:
                raise KeyError(f"ShoeLacingSim.reset: unknown layout options {sorted(unknown)}; known: {sorted(layout)}.")
            layout.update(options)
        self.layout = layout
        self.m = self._get_model(int(layout["size_index"]))
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.eq_active[:] = 0
        c = self.m.ctrl
        for a in range(2):
            d.qpos[c.qadr[a]] = self.m.q_home[a]
        m.geom_rgba[self.m.upper_geoms] = np.asarray(SHOE_COLOURS[int(layout["colour_index"])])
        self._enable_tab(self.shoe_out_of_reach(layout))
        # shoe pose
        sx, sy, syaw = layout["shoe_pose"]
        d.qpos[self.m.shoe_qadr : self.m.shoe_qadr + 3] = (sx, sy, self.geom.table_top)
        d.qpos[self.m.shoe_qadr + 3 : self.m.shoe_qadr + 7] = (np.cos(syaw / 2), 0.0, 0.0, np.sin(syaw / 2))
        crossed = layout["crossed_ends"]
        if crossed not in (None, *SIDES):
            raise ValueError(f"ShoeLacingSim.reset: crossed_ends must be None, 'left' or 'right', got {crossed!r}.")
        self._lay_lace(np.array([sx, sy, self.geom.table_top]), _rotz(syaw), layout["lace_curvature"], crossed)
        mujoco.mj_forward(m, d)
        self._check_laid_lace(layout)
        self._held = np.full(2, -1)
        self._held_shoe = [False, False]  # a gripper welded to the shoe (heel tab)
        self._grip_cmd = np.ones(2)
        pos, R = c.pinch_pose_base(d)
        self._target_pos = pos.copy()
        self._target_R = R.copy()
        self._target_q = _mat_quats(self._target_R)
        self._prev_pos, self._prev_R = pos.copy(), R.copy()
        self._base_vel = np.zeros(3)
        # settle the lace with the robot holding still
        self._hold_schedule()
        nt = self._native_tick()
        if nt is None:
            for _ in range(self.config.settle_steps // CONTROL_EVERY):
                self._control_tick(0)
                mujoco.mj_step(m, d, CONTROL_EVERY)
        else:  # the same ticks (all on schedule row 0), in one call
            self._run_native(nt, self.config.settle_steps // CONTROL_EVERY, _native.FIXED_TICK | _native.NO_KINEMATICS)
        d.time = 0.0
        mujoco.mj_kinematics(m, d)
        self.target_end = SIDES.index(layout["target_end"])
        self.target_eyelet = int(layout["target_eyelet"])
        self.target_ring = (1 - self.target_end) * self.geom.num_eyelets + self.target_eyelet
        self.instruction = self.instruction_text(layout["target_end"], self.target_eyelet)
        self._target_onehots()
        self.steps = 0
        self.max_steps = self._step_limit()
        self.stages = np.zeros(len(STAGE_NAMES), dtype=bool)
        self.picker = -1
        self.failure = 0
        self.tunnel_events = 0
        self.slip_events = 0
        self._keypoints_world()
        self._prev_kp = self._kp.copy()
        self._sigma = self._crossings(self._kp)
        self._total = self._sigma.sum(1)
        self._tip_pieces = self._sigma[:, [0, -1]].sum(1)
        self._laced_total = (self._total[0], self._total[self.geom.num_eyelets])
        if abs(self._laced_total[0]) != 1 or abs(self._laced_total[1]) != 1:
            raise RuntimeError(f"ShoeLacingSim.reset: the laid-out lace is not through the lower eyelets ({self._total}).")
        self._end_counts = self._count_ends(self._sigma)
        self._last_obs = None
        self._episode_ready = True
        obs = self._observation()
        self._last_obs = obs
        return obs

    #: a shoe farther out than this (world x, m) is out of the base's reach:
    #: the table edge stops the base at ``table_x[0]`` (0.36 m), which leaves
    #: such a shoe over 0.44 m ahead of it
    far_shoe_x = 0.80
    #: a shoe turned by more than this (rad) lies across the table: facing it
    #: would take a base turned by as much, which the table edge leaves no room for
    turned_shoe_yaw = 0.95

    @classmethod
    def shoe_out_of_reach(cls, layout: dict) -> bool:
        """Does ``layout``'s shoe need moving by the robot (far away or turned across)?

        Such episodes (drawn only at difficulty > 0) get
        ``TaskConfig.shoe_move_steps`` more policy steps.
        """
        x, _, yaw = layout["shoe_pose"]
        return bool(x > cls.far_shoe_x or abs(yaw) > cls.turned_shoe_yaw)

    def _step_limit(self) -> int:
        """Policy steps of this episode before truncation."""
        cfg = self.config
        return int(cfg.max_steps) + (int(cfg.shoe_move_steps) if self.shoe_out_of_reach(self.layout) else 0)

    def _target_onehots(self) -> None:
        """The target end and ring one-hots of the privileged observation (fixed per episode)."""
        ne2 = 2 * self.geom.num_eyelets
        self._onehots = np.zeros(2 + ne2, dtype=np.float32)
        self._onehots[self.target_end] = 1.0
        self._onehots[2 + self.target_ring] = 1.0

    @staticmethod
    def instruction_text(end: str, eyelet: int) -> str:
        other = "right" if end == "left" else "left"
        return f"thread the {end} end of the lace through the {ORDINALS[eyelet]} eyelet on the {other}"

    def sample_layout(self) -> dict:
        """Draw the randomised episode layout from the simulator's generator."""
        r, dif = self.rng, float(self.config.difficulty)
        sx = 0.54 + dif * r.uniform(-0.03, 0.03)
        sy = dif * r.uniform(-0.05, 0.05)
        syaw = dif * r.uniform(-0.3, 0.3)
        if r.uniform() < 0.3 * dif:  # far away: the base has to drive closer
            sx += r.uniform(0.06, 0.14)
        if r.uniform() < 0.3 * dif:  # rotated
            syaw += r.choice([-1.0, 1.0]) * r.uniform(0.25, 0.5)
        layout = {
            "size_index": int(r.integers(len(SHOE_SCALES))),
            "colour_index": int(r.integers(len(SHOE_COLOURS))),
            "shoe_pose": (float(sx), float(sy), float(syaw)),
            "lace_curvature": tuple(float(k) for k in dif * r.uniform(-3.0, 3.0, size=2)),
            "target_end": str(r.choice(self.config.target_ends)),
            "target_eyelet": int(r.choice(self.config.target_eyelets)),
            # crossed ends: None, or the end lying on top where they cross
            "crossed_ends": None,
        }
        if dif > 0:  # never drawn at difficulty 0 (repeatable layouts)
            x = self._extra_rng
            if x.uniform() < 0.25 * dif:
                layout["crossed_ends"] = str(x.choice(SIDES))
            # a shoe the base cannot face: out of its reach, or turned across
            # (farther out, so that the lace ends stay on the table)
            z = self._shoe_rng
            u = z.uniform()
            if u < 0.1 * dif:
                layout["crossed_ends"] = None  # laid plain (crossed, the ends would lie off the table)
                if u < 0.05 * dif:
                    layout["shoe_pose"] = (float(z.uniform(0.84, 0.90)), float(sy), float(syaw))
                else:
                    yaw = float(z.choice([-1.0, 1.0]) * z.uniform(1.1, 1.5))
                    layout["shoe_pose"] = (float(z.uniform(0.62, 0.68)), float(sy), yaw)
        return layout

    def _lace_exit(self, scale: float):
        """The start of either half's polyline (shoe frame, +y side): from the shoe midline out through
        the lower eyelet and down its outer side to just above the table. Returns ``(points, x0, y_down,
        r, rho)`` for the caller to continue from."""
        g = self.geom
        x0 = scale * g.eyelet_x0
        zl = g.eyelet_height
        r = g.lace_radius + 0.0005
        ye = scale * g.eyelet_row_y + 0.015
        rho = 0.02
        pts = [np.array([x0, 0.0, zl]), np.array([x0, ye, zl])]
        for t in np.linspace(0, np.pi / 2, 12)[1:]:  # outward -> down
            pts.append(np.array([x0, ye + rho * np.sin(t), zl - rho + rho * np.cos(t)]))
        yd = ye + rho
        pts.append(np.array([x0, yd, r + rho]))
        return pts, x0, yd, r, rho

    def _lace_path(self, scale: float, kappa: float, sgn: float) -> np.ndarray:
        """Dense polyline (shoe frame) of one half, from the shoe midline outward."""
        pts, x0, yd, r, rho = self._lace_exit(scale)
        for t in np.linspace(0, np.pi / 2, 12)[1:]:  # down -> outward on the table
            pts.append(np.array([x0, yd + rho - rho * np.cos(t), r + rho - rho * np.sin(t)]))
        p = pts[-1].copy()
        heading = np.pi / 2  # +y in the shoe frame
        ds = 0.004
        for i in range(150):
            if i * ds < 0.15:
                heading += kappa * ds
            p = p + ds * np.array([np.cos(heading), np.sin(heading), 0.0])
            pts.append(p.copy())
        path = np.array(pts)
        path[:, 1] *= sgn
        return path

    def _chain_points(self, path: np.ndarray, start: np.ndarray, n: int) -> np.ndarray:
        """``n`` points along ``path``, consecutive ones exactly a segment apart."""
        L = self.geom.lace_segment
        # j: index of the first path vertex beyond the current point
        out, cur = [], start
        j = int(np.argmin(np.linalg.norm(path - start, axis=1))) + 1
        for _ in range(n):
            d = np.linalg.norm(path[j:] - cur, axis=1)
            k = np.nonzero(d >= L)[0]
            if len(k) == 0:
                nxt = cur + L * (path[-1] - path[-2]) / np.linalg.norm(path[-1] - path[-2])
            else:
                k = j + int(k[0])
                a = cur if k == j else path[k - 1]
                b = path[k]
                # larger root of |a + t (b - a) - cur| = L on the bracketing piece
                ab, ac = b - a, a - cur
                qa, qb, qc = ab @ ab, 2 * ab @ ac, ac @ ac - L * L
                t = (-qb + np.sqrt(max(qb * qb - 4 * qa * qc, 0.0))) / (2 * qa)
                nxt = a + np.clip(t, 0.0, 1.0) * ab
                j = k
            out.append(nxt)
            cur = nxt
        return np.array(out)

    def _crossed_lace_path(self, scale: float, sgn: float, on_top: bool) -> np.ndarray:
        """Dense polyline (shoe frame) of one half whose end crosses the other end.

        The half leaves its lower eyelet and drops to the table as usual, runs
        toward the toe beside the sole, and only once past the sole's front
        turns across the shoe's midline at 60 degrees (the mirrored half
        crosses it there: an X). Laid so by construction: every point of the
        chain is clear of the shoe (a lace laid into the sole is pushed out by
        the solver, and how far is the solver's choice: MuJoCo 4.1 threw the
        shoe). Both halves lie on the table; the end on top rises over the
        other only where they cross. :meth:`_check_laid_lace` verifies it.
        """
        g = self.geom
        pts, x0, yd, r, rho = self._lace_exit(scale)
        for t in np.linspace(0, np.pi / 2, 12)[1:]:  # down -> toward the toe on the table
            pts.append(np.array([x0 + rho - rho * np.cos(t), yd, r + rho - rho * np.sin(t)]))
        # straight on until the lace clears the sole's front (the toe's front
        # is no farther), then a right turn of radius R down to heading -60 deg,
        # then straight across the midline: x only grows past the front, so no
        # chord of the chain can reach back into the shoe
        x_turn = g.shoe_front * scale + g.lace_radius + 0.01
        R, heading, ds = 0.03, 0.0, 0.002
        p = pts[-1].copy()
        while p[0] < x_turn:
            p = p + np.array([ds, 0.0, 0.0])
            pts.append(p.copy())
        for _ in range(300):
            if heading > -np.pi / 3:
                heading = max(heading - ds / R, -np.pi / 3)
            p = p + ds * np.array([np.cos(heading), np.sin(heading), 0.0])
            pts.append(p.copy())
        path = np.array(pts)
        if on_top:  # over the other half where they cross (at y = 0): flat top, cosine flanks
            lift = 2 * g.lace_radius + 0.001
            flat, flank = 0.012, 0.02
            ay = np.abs(path[:, 1])
            w = np.where(ay < flat, 1.0, 0.5 * (1 + np.cos(np.pi * np.clip((ay - flat) / flank, 0.0, 1.0))))
            on_table = path[:, 2] <= r + 1e-9
            path[on_table, 2] += lift * w[on_table]
        path[:, 1] *= sgn
        return path

    def _lay_lace(self, shoe_p: np.ndarray, shoe_R: np.ndarray, kappa, crossed: str | None = None) -> None:
        g, d, mm = self.geom, self.data, self.m
        n, L = g.lace_segments_per_side, g.lace_segment
        halves = []
        for h, sgn in enumerate((1.0, -1.0)):
            if crossed is None:
                path = self._lace_path(mm.scale, kappa[h], sgn)
            else:
                path = self._crossed_lace_path(mm.scale, sgn, on_top=SIDES[h] == crossed)
            start = path[0] + np.array([0.0, sgn * L / 2, 0.0])
            pts = np.vstack([start, self._chain_points(path, start, n)])  # n + 1 points
            halves.append(shoe_p + pts @ shoe_R.T)
        left, right = halves
        centre = 0.5 * (left[0] + right[0])
        # root: local +y toward the left half
        y_axis = (left[0] - right[0]) / np.linalg.norm(left[0] - right[0])
        R_root = _min_rotation(np.array([0.0, 1.0, 0.0]), y_axis)
        qa = self.m.lace_qadr
        d.qpos[qa : qa + 3] = centre
        d.qpos[qa + 3 : qa + 7] = _quat_from_mat(R_root)
        m = self.model
        for h, (pts, prefix, sgn) in enumerate(((left, "l", 1.0), (right, "r", -1.0))):
            R_parent = R_root
            for i in range(1, n + 1):
                a = R_parent @ np.array([0.0, sgn, 0.0])
                b = (pts[i] - pts[i - 1]) / np.linalg.norm(pts[i] - pts[i - 1])
                R_child = _min_rotation(a, b) @ R_parent
                rel = R_parent.T @ R_child
                adr = m.jnt_qposadr[m.joint(f"lace_{prefix}{i}").id]
                d.qpos[adr : adr + 4] = _quat_from_mat(rel)
                R_parent = R_child

    #: deepest a freshly laid lace may reach into the shoe (m); the settling
    #: run must not have to push it out (how hard it pushes is the solver's)
    laid_lace_tolerance = 5e-4

    def _check_laid_lace(self, layout: dict) -> None:
        """Raise if the lace as laid (before settling) reaches into the shoe."""
        m, d, mm = self.model, self.data, self.m
        lace = set(mm.lace_body.tolist())
        shoe = mm.shoe_body
        worst, where = 0.0, None
        for c in d.contact[: d.ncon]:
            b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
            if ((b1 in lace and b2 == shoe) or (b2 in lace and b1 == shoe)) and c.dist < worst:
                worst = float(c.dist)
                where = (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, c.geom1), mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, c.geom2))
        if worst < -self.laid_lace_tolerance:
            raise RuntimeError(
                f"ShoeLacingSim.reset: this layout cannot be laid: the lace reaches {-worst * 1000:.1f} mm into the "
                f"shoe ({where[0]} / {where[1]}; tolerance {self.laid_lace_tolerance * 1000:.1f} mm). Layout: {layout}."
            )

    # -- stepping --------------------------------------------------------------
    def hold_action(self) -> np.ndarray:
        """The action that keeps both grippers where they are (open) and the base still."""
        pos, R = self.m.ctrl.pinch_pose_base(self.data)
        out = np.zeros(ACTION_DIM)
        for a in range(2):
            out[7 * a : 7 * a + 3] = pos[a]
            out[7 * a + 3 : 7 * a + 6] = mat_to_rotvec(R[a])
            out[7 * a + 6] = self._grip_cmd[a] if self._episode_ready else 1.0
        return out

    def validate_action(self, action) -> np.ndarray:
        a = np.asarray(action, dtype=float)
        if a.shape != (ACTION_DIM,):
            raise ValueError(f"ShoeLacingSim.step: action must have shape ({ACTION_DIM},), got {a.shape}.")
        if not np.isfinite(a).all():
            bad = np.nonzero(~np.isfinite(a))[0].tolist()
            raise ValueError(f"ShoeLacingSim.step: action has non-finite entries at {bad}.")
        return np.minimum(np.maximum(a, self.action_low), self.action_high)

    def step(self, action) -> tuple[OrderedDict, float, bool, bool]:
        """Advance one policy step (40 ms = 20 physics steps, 4 controller ticks).

        Returns:
            ``(observation, reward, terminated, truncated)``.
        """
        self.set_action(action)
        self.advance(self.substeps)
        return self._after_step()

    substeps = int(round(POLICY_DT / PHYSICS_DT))
    # interpolation weights of the controller ticks within a policy step
    _alpha = (np.arange(1, substeps // CONTROL_EVERY + 1) / (substeps // CONTROL_EVERY))[:, None, None]

    def set_action(self, action) -> None:
        """Validate (shape, finiteness; clip to bounds) and latch a policy action."""
        if not self._episode_ready:
            raise RuntimeError("ShoeLacingSim.step called before reset() or after the episode ended.")
        a = self.validate_action(action)
        # the targets are replaced, never written in place: no copies needed
        self._prev_pos, self._prev_R = self._target_pos, self._target_R
        a2 = a[:14].reshape(2, 7)
        self._target_pos = a2[:, 0:3].copy()
        self._grip_cmd = a2[:, 6].copy()
        self._base_vel = a[14:17]
        self._tick = 0
        # controller targets for the ticks of this policy step: linear in
        # position, geodesic in rotation, from the previous target to the new.
        # Rotations as unit quaternions in Python floats (two arms: cheaper
        # than small numpy arrays): the relative rotation q_t q_p^* as an
        # axis u and angle th, then R_k = (I + sin(a_k th) [u] + (1 - cos(a_k th)) [u]^2) R_p.
        rows = a2.tolist()
        qp = self._target_q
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
        self._target_q = qt
        (ux, uy, uz), (vx, vy, vz) = axes
        K = np.array([
            [[0.0, -uz, uy], [uz, 0.0, -ux], [-uy, ux, 0.0]],
            [[0.0, -vz, vy], [vz, 0.0, -vx], [-vy, vx, 0.0]],
        ])
        ath = self._alpha_flat * angles  # [ticks, 2]
        sk = np.sin(ath)[..., None, None]
        ck = (1.0 - np.cos(ath))[..., None, None]
        alpha = self._alpha
        self._sched_pos = self._prev_pos + alpha * (self._target_pos - self._prev_pos)
        self._sched_R = (_EYE3 + sk * K + ck * (K @ K)) @ self._prev_R
        # the last tick's target is the new target (the same rotation, rounded
        # the way the schedule rounds it)
        self._target_R = self._sched_R[-1]

    _alpha_flat = _alpha[:, :, 0]

    def advance(self, nstep: int) -> None:
        """Run ``nstep`` physics steps, with a controller tick every 5 (100 Hz).

        With :attr:`use_native` the ticks, the grasp fast path and the physics
        steps run in one call of the compiled loop (:mod:`bytemini.native`),
        bitwise the same as the Python loop below (``BYTEMINI_NATIVE=0``
        selects that one).
        """
        if nstep % CONTROL_EVERY:
            raise ValueError(f"ShoeLacingSim.advance: nstep must be a multiple of {CONTROL_EVERY}, got {nstep}.")
        nt = self._native_tick()
        if nt is not None:
            self._run_native(nt, nstep // CONTROL_EVERY, 0)
            return
        # the reference implementation (bytemini.native/tick.c mirrors it)
        m, d = self.model, self.data
        ticks = self.substeps // CONTROL_EVERY
        for _ in range(nstep // CONTROL_EVERY):
            self._control_tick(min(self._tick, ticks - 1))
            self._tick += 1
            mujoco.mj_step(m, d, CONTROL_EVERY)
        mujoco.mj_kinematics(m, d)

    def _native_tick(self):
        """The :class:`bytemini.native.NativeTick` of the current model, or ``None`` (Python path)."""
        if not self.use_native:
            return None
        mm = self.m
        nt = mm.native
        windows = self._native_windows
        if nt is None or not nt.matches(mm.ctrl, mm.data) or nt.windows != windows:
            lib = _native.load()
            if lib is None:
                return None
            if not np.all(mm.finger_dof[:, 1] == mm.finger_dof[:, 0] + 1):
                raise RuntimeError(f"bytemini: expected consecutive finger dofs, got {mm.finger_dof.tolist()}.")
            nk = mm.nb + 1
            cp = [nk, len(mm.eyelet_site), mm.tip_site[0], mm.tip_site[1], mm.shoe_body,
                  _BAD_WARNING_SLICE.start, _BAD_WARNING_SLICE.stop, *mm.poly_body, *mm.eyelet_site]
            nt = mm.native = _native.NativeTick(
                lib, mm.ctrl, mm.data, windows, mm.finger_q[:, 0].tolist(), mm.finger_dof[:, 0].tolist(),
                self.substeps // CONTROL_EVERY, CONTROL_EVERY, (cp, mm.ring_sign[:, 0]),
            )
            nt.windows = windows
        return nt

    def _run_native(self, nt, n: int, flags: int) -> None:
        """``n`` ticks of :meth:`advance` (``flags``: :mod:`bytemini.native`'s) in compiled code.

        A tick whose grasp logic has something to do (a grasp held, or a
        gripper closed on something lace- or tab-thick) gets its controller
        tick in C, then :meth:`_update_grasps` and its physics steps here.
        """
        nt.load_schedule(self._sched_pos, self._sched_R, self._grip_cmd, self._base_vel)
        fixed = flags & _native.FIXED_TICK
        holding_flag = _native.HOLDING
        if self._tab_on:
            flags |= _native.TAB_ON
        while True:
            held, hs = self._held.tolist(), self._held_shoe
            holding = held[0] >= 0 or held[1] >= 0 or hs[0] or hs[1]
            k = nt.advance(0 if fixed else self._tick, n, flags | holding_flag if holding else flags)
            if not fixed:
                self._tick += k
            n -= k
            if not n:  # all done, mj_kinematics included
                return
            # tick k: controller done, grasp logic and physics here
            self._update_grasps()
            if not fixed:
                self._tick += 1
            mujoco.mj_step(self.model, self.data, CONTROL_EVERY)
            n -= 1
            if not n:
                if not flags & _native.NO_KINEMATICS:
                    mujoco.mj_kinematics(self.model, self.data)
                return

    def _control_tick(self, tick: int) -> None:
        mm = self.m
        mm.ctrl.apply_fast(self.data, self._sched_pos[tick], self._sched_R[tick], self._grip_cmd, self._base_vel)
        self._update_grasps()

    def _hold_schedule(self) -> None:
        ticks = self.substeps // CONTROL_EVERY
        self._sched_pos = np.repeat(np.ascontiguousarray(self._target_pos, dtype=float)[None], ticks, 0)
        self._sched_R = np.repeat(np.ascontiguousarray(self._target_R, dtype=float)[None], ticks, 0)
        self._tick = 0

    def _update_grasps(self) -> None:
        # per tick: Python values of the (small) grasp state, and the common
        # case (nothing held, both grippers open) settled without numpy
        held_l, grip_l, hs = self._held.tolist(), self._grip_cmd.tolist(), self._held_shoe
        if held_l[0] < 0 and held_l[1] < 0 and grip_l[0] >= 0.5 and grip_l[1] >= 0.5 and not (hs[0] or hs[1]):
            return
        d, mm, g = self.data, self.m, self.geom
        for a in range(2):
            if hs[a]:  # holding the shoe by its heel tab
                if grip_l[a] > 0.5:
                    self._release_shoe(a)
                elif self._weld_force(mm.shoe_weld[a]) > self.config.shoe_grasp_force_cap:
                    self._release_shoe(a)
                    self.slip_events += 1
                continue
            held = held_l[a]
            if held >= 0:
                eq = mm.weld[a, held]
                if grip_l[a] > 0.5:
                    self._release(a)
                    continue
                rows = np.nonzero((d.efc_type[: d.nefc] == 0) & (d.efc_id[: d.nefc] == eq))[0]
                if len(rows) >= 3 and np.linalg.norm(d.efc_force[rows[:3]]) > self.config.grasp_force_cap:
                    self._release(a)
                    self.slip_events = getattr(self, "slip_events", 0) + 1
                continue
            if grip_l[a] >= 0.5:
                continue
            f0, f1 = mm.v_finger_q[a].tolist()
            gap = f0 + f1  # = the two-element sum, bitwise
            # the jaws must have closed *onto* the lace (stopped by it), so that
            # the squeezed segment lies aligned between the pads when welded
            capture = self.config.grasp_capture
            (lo, hi), (tlo, thi) = self._lace_gap, self._tab_gap
            onto = lo < gap < hi
            if not onto and not (capture > 0 and gap <= lo):
                # or onto the heel tab, which is twice as thick as the lace
                if tlo < gap < thi and abs(d.qvel[mm.finger_dof[a]]).max() <= 0.01:
                    self._try_grasp_shoe(a)
                continue
            if abs(d.qvel[mm.finger_dof[a]]).max() > 0.01:
                continue
            p = d.site_xpos[mm.ctrl.site[a]]
            kp = self._polyline_world()
            seg_a, seg_b = kp[:-1], kp[1:]
            ab = seg_b - seg_a
            t = np.clip(np.einsum("ij,ij->i", p - seg_a, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
            dist = np.linalg.norm(seg_a + t[:, None] * ab - p, axis=1)
            j = int(np.argmin(dist))
            if dist[j] > g.lace_radius + (0.006 if onto else capture):
                continue
            # polyline piece j is carried by lace body j (both ordered from the left tip)
            self._attach(a, j)

    def _attach(self, a: int, j: int) -> None:
        m, d, mm = self.model, self.data, self.m
        b1, b2 = mm.gripper_body[a], mm.lace_body[j]
        eq = mm.weld[a, j]
        R1 = d.xmat[b1].reshape(3, 3)
        m.eq_data[eq, 3:6] = R1.T @ (d.xpos[b2] - d.xpos[b1])
        qi = np.empty(4)
        mujoco.mju_negQuat(qi, d.xquat[b1])
        rq = np.empty(4)
        mujoco.mju_mulQuat(rq, qi, d.xquat[b2])
        m.eq_data[eq, 6:10] = rq
        d.eq_active[eq] = 1
        self._held[a] = j

    def _weld_force(self, eq: int) -> float:
        """Norm of the translational force of an active weld (its first three constraint rows)."""
        d = self.data
        rows = np.nonzero((d.efc_type[: d.nefc] == 0) & (d.efc_id[: d.nefc] == eq))[0]
        return float(np.linalg.norm(d.efc_force[rows[:3]])) if len(rows) >= 3 else 0.0

    def _enable_tab(self, on: bool) -> None:
        """Make the heel tab a part of this episode (collides with the
        grippers, graspable, rendered) or not (no collision, no grasp, hidden).

        It is on only in episodes whose shoe the robot has to move
        (:meth:`shoe_out_of_reach`, never at difficulty 0): a gripper that
        brushes the tab changes the physics, and a visible tab the images, of
        episodes that never need it (measured: 2 of 40 noisy difficulty-0
        episodes touched it).
        """
        m, t = self.model, self.m.tab_geom
        self._tab_on = bool(on)
        # the broadphase filters bodies by the union of their geoms' bits
        # (compiled), so the tab's own body gets the same switch
        m.geom_conaffinity[t] = m.body_conaffinity[m.geom_bodyid[t]] = 8 if on else 0
        m.geom_group[t] = 1 if on else 4  # the renderers show groups 0-2
        m.geom_rgba[t, 3] = 1.0 if on else 0.0

    def _try_grasp_shoe(self, a: int) -> None:
        """Weld gripper ``a`` to the shoe when its pinch point is between the
        jaws' hold on the heel tab (inside the tab's box, a few mm of slack
        along its faces)."""
        d, mm, g = self.data, self.m, self.geom
        if self._held_shoe[1 - a] or not self._tab_on:
            return  # one hand on the shoe at a time; no tab in this episode
        R = mm.v_xmat[mm.shoe_body].reshape(3, 3)
        loc = (d.site_xpos[mm.ctrl.site[a]] - d.site_xpos[mm.tab_site]) @ R
        hx, hy, hz = g.heel_tab_half
        if abs(loc[0]) < hx and abs(loc[1]) < hy + 0.004 and abs(loc[2]) < hz + 0.004:
            m, b1, b2, eq = self.model, mm.gripper_body[a], mm.shoe_body, mm.shoe_weld[a]
            R1 = d.xmat[b1].reshape(3, 3)
            m.eq_data[eq, 3:6] = R1.T @ (d.xpos[b2] - d.xpos[b1])
            qi, rq = np.empty(4), np.empty(4)
            mujoco.mju_negQuat(qi, d.xquat[b1])
            mujoco.mju_mulQuat(rq, qi, d.xquat[b2])
            m.eq_data[eq, 6:10] = rq
            d.eq_active[eq] = 1
            self._held_shoe[a] = True

    def _release_shoe(self, a: int) -> None:
        self.data.eq_active[self.m.shoe_weld[a]] = 0
        self._held_shoe[a] = False

    def _release(self, a: int) -> None:
        self.data.eq_active[self.m.weld[a, self._held[a]]] = 0
        self._held[a] = -1

    # -- geometry of the lace ----------------------------------------------------
    def _polyline_world(self, out: np.ndarray | None = None) -> np.ndarray:
        """22 lace points, left tip to right tip (world frame)."""
        mm = self.m
        if out is None:
            out = np.empty((mm.nb + 1, 3))
        sx = mm.v_site_xpos
        out[0] = sx[mm.tip_site[0]]
        np.take(mm.v_xpos, mm.poly_body, axis=0, out=out[1:-1])  # l_n .. l_1, r_1 .. r_n origins
        out[-1] = sx[mm.tip_site[1]]
        return out

    def _keypoints_world(self) -> None:
        mm = self.m
        nk = mm.nb + 1
        # one fresh buffer per step: lace points, eyelet centres, shoe origin
        # (the rows the observation expresses in the base frame in one product)
        W = np.empty((nk + len(mm.eyelet_site) + 1, 3))
        self._kp = self._polyline_world(W[:nk])
        self._ring_c = np.take(mm.v_site_xpos, mm.eyelet_site, axis=0, out=W[nk:-1])
        W[-1] = mm.v_xpos[mm.shoe_body]
        self._world_pts = W
        # inward axes: -y of the shoe on the left row, +y on the right row
        self._ring_n = mm.ring_sign * mm.v_shoe_y

    def _ring_sides(self, kp: np.ndarray, rel: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The polyline points relative to every ring centre ``[R, P+1, 3]`` and
        their signed distances from the ring planes ``[R, P+1]`` (C-contiguous).

        ``rel``: the first when the caller has it (``bm_post``'s, the same values).
        """
        if rel is None:
            rel = kp[None] - self._ring_c[:, None]  # [R, P+1, 3]
        return rel, (rel @ self._ring_n[:, :, None])[..., 0]

    def _crossings(self, kp: np.ndarray, rel: np.ndarray | None = None, s: np.ndarray | None = None) -> np.ndarray:
        """Signed crossings ``[rings, pieces]`` of the polyline (oriented left tip -> right tip).

        ``rel``, ``s``: :meth:`_ring_sides` of ``kp`` when the caller has them.
        """
        if rel is None:
            rel, s = self._ring_sides(kp)
        sa, sb = s[:, :-1], s[:, 1:]
        # +1 from the back (< 0) to the front (>= 0) of the plane, -1 the other
        # way, else 0 (the state is finite here: no NaN sides)
        sign = np.subtract(sb >= 0, sa >= 0, dtype=float)
        # only the few pieces that cross a ring's plane need the in-ring test
        r, p = np.nonzero(sign)
        inside = np.zeros(sign.shape, dtype=bool)
        if len(r):
            sar = sa[r, p]
            t = sar / (sar - sb[r, p])
            ra = rel[r, p]
            x = ra + t[:, None] * (rel[r, p + 1] - ra)
            inside[r, p] = np.sqrt(np.add.reduce(x * x, axis=-1)) < self.geom.eyelet_radius
        return sign * inside

    def _count_ends(self, sigma: np.ndarray) -> np.ndarray:
        """Per end (left, right), its portion's count through every ring, ``[2, R]``.

        The left end's portion is the pieces between the left tip and the
        crossing of the left lower eyelet, counted toward the tip; likewise for
        the right end. An end whose lower eyelet is not crossed counts zero.
        """
        ne = self.geom.num_eyelets
        out = np.zeros((2, sigma.shape[0]))
        self._lower_piece = [-1, -1]
        left = np.nonzero(sigma[0])[0]
        right = np.nonzero(sigma[ne])[0]
        if len(left):
            iL = int(left[0])
            self._lower_piece[0] = iL
            out[0] = -sigma[:, :iL].sum(1)
        if len(right):
            iR = int(right[-1])
            self._lower_piece[1] = iR
            out[1] = sigma[:, iR + 1 :].sum(1)
        return out

    # -- task logic --------------------------------------------------------------
    def _after_step(self):
        d, mm, g, cfg = self.data, self.m, self.geom, self.config
        self.steps += 1
        nt = self._native_tick()
        if nt is not None:
            # the bad-state check, _keypoints_world and the keypoint speed and
            # height below in one C call (bytemini.native: the same values)
            buf = np.empty(nt.post_size)
            rel = np.empty(nt.rel_shape)  # fresh, as numpy's subtraction would give it
            if nt.post(buf, self._prev_kp, rel):
                self.failure = 3
                self._episode_ready = False
                return self._last_obs, 0.0, True, False
            nk, nw = mm.nb + 1, nt.post_rows
            W = self._world_pts = buf[: 3 * nw].reshape(nw, 3)
            self._kp, self._ring_c = W[:nk], W[nk:-1]
            self._ring_n = buf[3 * nw :].reshape(-1, 3)
            kp_step, kz_min = nt.post_out.tolist()
        else:
            # MuJoCo resets a state it finds non-finite and counts a warning: any of
            # them, a non-finite state or a runaway velocity ends the episode as an
            # instability (max |x| is NaN or inf exactly when an entry is)
            bad = mm.v_bad_warnings.any()
            if bad or not (np.abs(mm.v_qpos).max() < np.inf and np.abs(mm.v_qvel).max() <= 200.0):
                self.failure = 3
                self._episode_ready = False
                return self._last_obs, 0.0, True, False
            self._keypoints_world()
            kp_step = None
            rel = None
        kp = self._kp
        ne = g.num_eyelets
        rel, s = self._ring_sides(kp, rel)
        cr = -1
        if nt is not None:
            # the rest of _crossings, the tip pieces, the tunnelling check
            # below and _count_ends in one C call (bytemini.native: the same
            # values; -1: an entry on a ring's rim for the numpy code)
            R, P = s.shape
            P -= 1
            cb = np.empty(R * P + 4 * R)
            cr = nt.cross(rel, s, ne, g.eyelet_radius, self._total, self._tip_pieces, cb)
        if cr >= 0:
            i = R * P
            sigma, total, tip_pieces = cb[:i].reshape(R, P), cb[i : i + R], cb[i + R : i + 2 * R]
            self._end_counts = cb[i + 2 * R :].reshape(2, R)
            self._lower_piece = nt.cross_lower.tolist()
            tunnel = bool(cr)
        else:
            sigma = self._crossings(kp, rel, s)
            total = sigma.sum(1)
            # A legitimate change of a ring's total count comes from a tip piece
            # passing through it (the tip went through the ring) or is zero (the
            # crossing slid along the lace); anything else is the lace passing
            # through the ring's rod: tunnelling.
            tip_pieces = sigma[:, 0] + sigma[:, -1]  # = the two-column sum, bitwise
            d_total = total - self._total
            d_tip = tip_pieces - self._tip_pieces
            tunnel = bool(((d_total != 0) & (d_total != d_tip)).any())
            self._end_counts = self._count_ends(sigma)
        self._tip_pieces = tip_pieces
        self._sigma, self._total = sigma, total
        e, T = self.target_end, self.target_ring
        lower = (0, ne)
        # Python values of the (small) counts: the same comparisons as numpy's
        tl = total.tolist()
        laced = tl[0] == self._laced_total[0] and tl[ne] == self._laced_total[1]
        others = self._others
        if others is None or self._others_for != (ne, T):
            others = self._others = [r for r in range(2 * ne) if r not in lower and r != T]
            self._others_for = (ne, T)
        others_crossed = any(tl[r] != 0 for r in others)  # = total[others].any()
        ec_e, ec_o = self._end_counts[e, T].item(), self._end_counts[1 - e, T].item()
        threaded = bool(laced and ec_e == 1 and ec_o == 0 and not others_crossed)
        wrong = bool(others_crossed or ec_o != 0)
        # stages
        n = g.lace_segments_per_side
        end_lo = 0 if e == 0 else 2 * n + 1 - 5  # the 5 lace bodies at the end
        held = self._held.tolist()
        holders = [a for a in range(2) if end_lo <= held[a] < end_lo + 5]
        if holders and not self.stages[0]:
            self.stages[0] = True
            self.picker = holders[0]
        if threaded:
            self.stages[1] = True
        if self.stages[1] and self.picker >= 0 and any(h != self.picker for h in holders) and threaded:
            self.stages[2] = True
        if threaded and self._taut():
            self.stages[3] = True
        if kp_step is None:
            speed = np.abs(kp - self._prev_kp).max() / POLICY_DT
            kz_min = kp[:, 2].min()  # all above / any below a height
        else:
            speed = kp_step / POLICY_DT
        self._prev_kp = kp  # a fresh array every step, never written in place
        on_table = bool(kz_min > g.table_top - 0.01)
        resting = bool(speed < 0.05 and held[0] < 0 and held[1] < 0)
        success = threaded and resting and on_table
        if success:
            self.stages[4] = True
        off_table = bool(kz_min < g.table_top - 0.08)
        self.failure = 0
        if tunnel:
            self.tunnel_events += 1
            self.failure = 4
        elif off_table:
            self.failure = 1
        elif wrong:
            self.failure = 2
        obs = self._observation(nt)
        self._last_obs = obs
        terminated = bool(success or (self.failure and cfg.terminate_on_failure))
        truncated = bool(not terminated and self.steps >= self.max_steps)
        if terminated or truncated:
            self._episode_ready = False
        return obs, float(success), terminated, truncated

    def lace_slack(self) -> float | None:
        """Slack (m) of the lace between the target end's lower eyelet and the target eyelet.

        The arc length along the lace polyline between its crossings of the
        two rings minus the straight distance of the ring centres; ``None``
        while either ring is not crossed. "pulled tight" is this below
        :attr:`taut_allowance` (with the end threaded); the teleoperator pulls
        on the same measure.
        """
        e = self.target_end
        lower_ring = 0 if e == 0 else self.geom.num_eyelets
        T = self.target_ring
        u0 = self._crossing_param(lower_ring)
        u1 = self._crossing_param(T)
        if u0 is None or u1 is None:
            return None
        arc = abs(u1 - u0) * self.geom.lace_segment
        return float(arc - np.linalg.norm(self._ring_c[T] - self._ring_c[lower_ring]))

    def _taut(self) -> bool:
        """Is the lace between the end's lower eyelet and the target eyelet tight?

        The arc length along the lace between the two crossings is compared
        with the straight distance of the eyelets plus an allowance for
        wrapping around the two rims (see :attr:`taut_allowance`).
        """
        slack = self.lace_slack()
        return slack is not None and slack < self.taut_allowance

    #: slack (m) allowed on top of the eyelet distance for "pulled tight". The
    #: lace is a chain of 3.6 cm links that folds only at its joints, and it
    #: wraps 180 degrees around the rim of each of the two eyelets: pulled as
    #: tight as it goes (the shoe slides along rather than the lace getting any
    #: shorter) it keeps 3-14 cm of slack, most for the first eyelet (measured
    #: with the scripted operator, 100 clean episodes at difficulty 0.5: at most
    #: 0.143 m), while a lace that has not been pulled has 0.17-0.32 m.
    taut_allowance = 0.15

    def _crossing_param(self, ring: int):
        """Position along the lace (in pieces from the left tip) of a ring's crossing."""
        hits = np.nonzero(self._sigma[ring])[0]
        if not len(hits):
            return None
        i = int(hits[0])
        kp, c, n = self._kp, self._ring_c[ring], self._ring_n[ring]
        sa, sb = (kp[i] - c) @ n, (kp[i + 1] - c) @ n
        return i + sa / (sa - sb)

    # -- observations --------------------------------------------------------------
    def _observation(self, nt=False) -> OrderedDict:
        # nt: the caller's _native_tick() (False: looked up here)
        # Written straight into float32 arrays (float64 math, one rounding).
        mm, c = self.m, self.m.ctrl
        qpos, qvel = mm.v_qpos, mm.v_qvel
        b0, bd0 = c.base_q[0], c.base_dof[0]  # consecutive (checked by the controller)
        x, y, yaw = qpos[b0 : b0 + 3].tolist()
        cy, sy = math.cos(yaw), math.sin(yaw)
        p0, Rb = c.base_frame_from(x, y, cy, sy)
        st = np.empty(STATE_DIM, dtype=np.float32)
        vx, vy, wz = qvel[bd0 : bd0 + 3].tolist()
        st[0:6] = (x, y, yaw, cy * vx + sy * vy, cy * vy - sy * vx, wz)
        if nt is False:
            nt = self._native_tick()
        if nt is not None:  # the same entries, the matmuls' in numpy, the rest in C
            return self._observation_native(nt, mm, p0, Rb, st)
        arms = st[6:].reshape(2, 21)  # per arm: q, qd, pinch position, rotation vector, jaw
        arms[:, 0:7] = mm.v_arm_q
        arms[:, 7:14] = mm.v_arm_qd
        np.matmul(mm.v_pinch_xpos - p0, Rb, out=arms[:, 14:17])
        R = np.matmul(Rb.T, mm.v_pinch_xmat)  # [2, 3, 3], base frame
        rv = self._rv
        mat_to_rotvec(R[0], out=rv[0])
        mat_to_rotvec(R[1], out=rv[1])
        fq = mm.v_finger_q
        arms[:, 20] = (fq[:, 0] + fq[:, 1]) / (2 * c.finger_travel)
        mat_to_rotvec(Rb.T @ mm.v_shoe_xmat, out=rv[2])
        arms[:, 17:20] = rv[:2]
        pr = np.empty(self.privileged_dim, dtype=np.float32)
        W = self._world_pts  # lace keypoints, eyelet centres, shoe origin
        i = 3 * len(W)
        np.matmul(W - p0, Rb, out=pr[:i].reshape(-1, 3))
        pr[i : i + 3] = rv[2]
        i += 3
        nb = mm.nb
        for h in self._held.tolist():
            pr[i] = float(h >= 0)
            pr[i + 1] = (2.0 * h / (nb - 1) - 1.0) if h >= 0 else 0.0
            i += 2
        ne2 = 2 * self.geom.num_eyelets
        pr[i : i + 2 * ne2] = self._end_counts.reshape(-1)
        i += 2 * ne2
        pr[i : i + 2 + ne2] = self._onehots  # target end, target ring
        i += 2 + ne2
        pr[i:] = self.stages
        return OrderedDict(state=st, privileged=pr, stage_flags=self.stages.copy())

    def _observation_native(self, nt, mm, p0, Rb, st) -> OrderedDict:
        """The rest of :meth:`_observation` with ``bm_obs`` (:mod:`bytemini.native`) for
        the entries between the matmuls: the same float32 values."""
        W = self._world_pts  # lace keypoints, eyelet centres, shoe origin
        i = 3 * len(W)
        if nt._obs_args is None or nt.obs_oi[6] != i:
            c = mm.ctrl
            nt.obs_layout(c.qadr[:, 0].tolist(), c.dadr[:, 0].tolist(), mm.finger_q[:, 0].tolist(), i, mm.nb,
                          2 * self.geom.num_eyelets, 2 * c.finger_travel)
        arms = st[6:].reshape(2, 21)
        np.matmul(mm.v_pinch_xpos - p0, Rb, out=arms[:, 14:17])
        R = np.matmul(Rb.T, mm.v_pinch_xmat)  # [2, 3, 3], base frame
        pr = np.empty(self.privileged_dim, dtype=np.float32)
        np.matmul(W - p0, Rb, out=pr[:i].reshape(-1, 3))
        h0, h1 = self._held.tolist()
        nt.obs(R, Rb.T @ mm.v_shoe_xmat, int(h0), int(h1), self._end_counts, st, pr)
        i += 7 + 2 * len(mm.eyelet_site)
        j = i + len(self._onehots)
        pr[i:j] = self._onehots  # target end, target ring
        pr[j:] = self.stages
        return OrderedDict(state=st, privileged=pr, stage_flags=self.stages.copy())

    # -- full state (for mirroring and exact replays) -------------------------------
    def get_state(self) -> dict:
        """Everything that determines the future: physics, controller, grasps, task."""
        d, m = self.data, self.model
        return {
            "size_index": self._current_size(),
            "qpos": d.qpos.copy(),
            "qvel": d.qvel.copy(),
            "act": d.act.copy(),
            "ctrl": d.ctrl.copy(),
            "qacc_warmstart": d.qacc_warmstart.copy(),
            "eq_active": d.eq_active.copy(),
            "eq_data": m.eq_data.copy(),
            "time": float(d.time),
            "held": self._held.copy(),
            "held_shoe": list(self._held_shoe),
            "grip_cmd": self._grip_cmd.copy(),
            "target_pos": self._target_pos.copy(),
            "target_R": self._target_R.copy(),
            "layout": dict(self.layout),
            "steps": self.steps,
            "stages": self.stages.copy(),
            "picker": self.picker,
            "laced_total": tuple(float(t) for t in self._laced_total),
        }

    def _current_size(self) -> int:
        for k, v in self._models.items():
            if v is self.m:
                return k
        raise RuntimeError("current model not in the cache")

    def set_state(self, state: dict) -> OrderedDict:
        """Restore :meth:`get_state` output (possibly mirrored) and return the observation."""
        self.layout = dict(state["layout"])
        self.m = self._get_model(int(state["size_index"]))
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        m.geom_rgba[self.m.upper_geoms] = np.asarray(SHOE_COLOURS[int(self.layout["colour_index"])])
        self._enable_tab(self.shoe_out_of_reach(self.layout))
        d.qpos[:] = state["qpos"]
        d.qvel[:] = state["qvel"]
        d.act[:] = state["act"]
        d.ctrl[:] = state["ctrl"]
        d.qacc_warmstart[:] = state["qacc_warmstart"]
        d.eq_active[:] = state["eq_active"]
        m.eq_data[:] = state["eq_data"]
        d.time = state["time"]
        self._held = np.array(state["held"]).copy()
        self._held_shoe = [bool(h) for h in state.get("held_shoe", (False, False))]
        self._grip_cmd = np.array(state["grip_cmd"]).copy()
        self._target_pos = np.array(state["target_pos"]).copy()
        self._target_R = np.array(state["target_R"]).copy()
        self._target_q = _mat_quats(self._target_R)
        self._prev_pos, self._prev_R = self._target_pos.copy(), self._target_R.copy()
        self._base_vel = np.zeros(3)
        self._hold_schedule()
        mujoco.mj_forward(m, d)
        self.target_end = SIDES.index(self.layout["target_end"])
        self.target_eyelet = int(self.layout["target_eyelet"])
        self.target_ring = (1 - self.target_end) * self.geom.num_eyelets + self.target_eyelet
        self.instruction = self.instruction_text(self.layout["target_end"], self.target_eyelet)
        self._target_onehots()
        self.steps = int(state["steps"])
        self.max_steps = self._step_limit()
        self.stages = np.array(state["stages"]).copy()
        self.picker = int(state["picker"])
        self.failure = 0
        self.tunnel_events = 0
        self.slip_events = 0
        self._keypoints_world()
        self._prev_kp = self._kp.copy()
        self._sigma = self._crossings(self._kp)
        self._total = self._sigma.sum(1)
        self._tip_pieces = self._sigma[:, [0, -1]].sum(1)
        self._laced_total = tuple(state.get("laced_total", (self._total[0], self._total[self.geom.num_eyelets])))
        self._end_counts = self._count_ends(self._sigma)
        self._episode_ready = True
        obs = self._observation()
        self._last_obs = obs
        return obs

    # -- info for planners and tests ------------------------------------------------
    def base_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The base's world position ``(x, y, 0)`` and rotation matrix (fresh arrays)."""
        c = self.m.ctrl
        return c.base_pose(self.data, c.base_q)

    def base_yaw(self) -> float:
        """The base's world yaw (rad, odometry)."""
        return float(self.data.qpos[self.m.ctrl.base_q][2])

    def pinch_pose_base(self) -> tuple[np.ndarray, np.ndarray]:
        """Both pinch points in the base frame: positions ``[2, 3]``, rotation matrices ``[2, 3, 3]``."""
        return self.m.ctrl.pinch_pose_base(self.data)

    def pinch_position(self, arm: int) -> np.ndarray:
        """World position of gripper ``arm``'s pinch point (0 left, 1 right; a copy)."""
        return self.data.site_xpos[self.m.ctrl.site[arm]].copy()

    def shoe_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World position of the shoe's origin and its rotation matrix (copies)."""
        d, b = self.data, self.m.shoe_body
        return d.xpos[b].copy(), d.xmat[b].reshape(3, 3).copy()

    @property
    def num_lace_bodies(self) -> int:
        """Lace bodies (links), left tip to right tip; the held positions of
        :meth:`privileged_info` index them."""
        return self.m.nb

    def privileged_info(self) -> dict:
        """World-frame facts for the scripted teleoperator (not observations)."""
        d, mm = self.data, self.m
        return {
            "keypoints": self._kp.copy(),
            "ring_centres": self._ring_c.copy(),
            "ring_normals": self._ring_n.copy(),
            "shoe_R": d.xmat[mm.shoe_body].reshape(3, 3).copy(),
            "held": self._held.copy(),
            "held_shoe": list(self._held_shoe),
            "heel_tab": d.site_xpos[mm.tab_site].copy(),
            "end_counts": self._end_counts.copy(),
            "total_counts": self._total.copy(),
            "base_pose": mm.ctrl.base_pose(d, mm.ctrl.base_q),
            "failure": self.failure,
            "slack": self.lace_slack(),
        }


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
        >>> from bytemini.task import make_dm_env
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
