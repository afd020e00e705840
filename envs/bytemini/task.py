"""The shoe-lacing task: the episode, instruction, reward, stages, failures.

:class:`ShoeLacingSim` is the simulator core (numpy in, numpy out, no
TensorDict), used by the TorchRL env, the teleoperator and the tests;
:mod:`bytemini.dm_task` exposes it as a ``dm_control`` Task
(:func:`~bytemini.dm_task.make_dm_env`). The parts it is built from:

========================= ==========================================================
:mod:`bytemini.model`     one compiled shoe size: MuJoCo model / data, indices, views
:mod:`bytemini.layout`    the randomised layout and the lace laid out for it
:mod:`bytemini.schedule`  the controller targets of a step's ticks (interpolation)
:mod:`bytemini.grasp`     welds: lace and heel-tab grasps, slips, the tab switch
:mod:`bytemini.lace`      lace keypoints, crossings of the eyelet rings, slack
:mod:`bytemini.observation` the observation vectors
:mod:`bytemini.loop`      a step's inner loop (reference); :mod:`bytemini.native` the
                          same loop compiled, behind the same four methods
========================= ==========================================================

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

Stages and success: the stage flags (:data:`STAGE_NAMES`) latch once reached
within an episode: ``picked`` (a gripper holds the instructed end), ``threaded``
(the end through the instructed eyelet, nothing else crossed), ``handed_over``
(the other gripper holds the threaded end), ``pulled_tight`` (threaded and the
lace between the end's lower eyelet and the instructed one tight,
:meth:`ShoeLacingSim.lace_slack` below :attr:`ShoeLacingSim.taut_allowance`),
``put_down`` (the success step). Success -- reward 1, the episode terminates
-- is the paper's last stage: the end threaded now, ``pulled_tight`` reached,
the lace at rest on the table and nobody holding it. A threaded end let go
before it was pulled tight comes to rest too, but is no success: the episode
goes on (the robot may still take it and pull).
"""
from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass, field

import mujoco
import numpy as np

# headless by default: dm_control picks its GL backend at import time
os.environ.setdefault("MUJOCO_GL", "egl")

from . import layout as _layout
from . import native as _native
from . import schedule as _schedule
from .controller import mat_to_rotvec
from .grasp import Grasps
from .lace import LaceTopology
from .loop import CONTROL_EVERY, PHYSICS_DT, POLICY_DT, SUBSTEPS, PythonLoop  # noqa: F401 (timing, re-exported)
from .model import SimModel
from .observation import STATE_DIM, base_state, privileged_dim
from .robot import SIDES
from .scene import SHOE_COLOURS, SHOE_SCALES, SceneGeometry

__all__ = [
    "TaskConfig",
    "ShoeLacingSim",
    "ACTION_STATE_PAIRS",
    "EGOCENTRIC_POINTS",
    "GOAL_POINTS",
    "make_dm_env",
    "STAGE_NAMES",
    "FAILURE_CODES",
    "ORDINALS",
]

#: Stage flags, in order (latched once reached within an episode; success needs ``pulled_tight``).
STAGE_NAMES = ("picked", "threaded", "handed_over", "pulled_tight", "put_down")
#: Termination reasons.
FAILURE_CODES = {0: "none", 1: "lace_off_table", 2: "wrong_eyelet", 3: "physics_instability", 4: "tunnelling"}
ORDINALS = ("first", "second", "third", "fourth", "fifth", "sixth")

ACTION_DIM = 17
#: ``(action index, state index)``: the state entry that measures each commanded pose entry
#: (pinch position and rotation vector of each arm, both in the base frame). Policies that
#: predict pose targets relative to the measured pose use it.
ACTION_STATE_PAIRS = tuple(
    (7 * a + i, 6 + 21 * a + 14 + i) for a in range(2) for i in range(6)
)
#: ``(anchors, points)`` for egocentric features (``MLPChunkModel(egocentric=...)``): the two pinch
#: positions in the state, the 22 lace keypoints and 10 eyelet centres in the privileged vector of the
#: default scene (all in the base frame)
EGOCENTRIC_POINTS = (
    tuple(tuple(6 + 21 * a + 14 + i for i in range(3)) for a in range(2)),
    tuple(tuple(3 * k + i for i in range(3)) for k in range(22 + 10)),
)
# where the target one-hots start in the privileged vector of the default scene: keypoints, eyelet
# centres, shoe origin (3 each), shoe rotation vector (3), grasps (4), end counts (2 x 10)
_ONEHOTS = 3 * (22 + 10 + 1) + 3 + 4 + 2 * 10
#: ``((weights, candidates), ...)`` for goal features (``MLPChunkModel(goal_points=...)``): the instructed
#: end's tip (the end one-hot over the first and the last lace keypoint) and the instructed eyelet's centre
#: (the ring one-hot over the 10 eyelet centres), privileged indices of the default scene
GOAL_POINTS = (
    ((_ONEHOTS, _ONEHOTS + 1), (tuple(range(3)), tuple(3 * 21 + i for i in range(3)))),
    (tuple(_ONEHOTS + 2 + r for r in range(10)), tuple(tuple(3 * (22 + r) + i for i in range(3)) for r in range(10))),
)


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



def __getattr__(name):
    # make_dm_env lives in bytemini.dm_task (which imports this module)
    if name == "make_dm_env":
        from .dm_task import make_dm_env

        return make_dm_env
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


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
    #: see :data:`bytemini.layout.FAR_SHOE_X`, :data:`~bytemini.layout.TURNED_SHOE_YAW`
    far_shoe_x = _layout.FAR_SHOE_X
    turned_shoe_yaw = _layout.TURNED_SHOE_YAW
    #: deepest a freshly laid lace may reach into the shoe (m), see :func:`bytemini.layout.check_laid_lace`
    laid_lace_tolerance = _layout.LAID_LACE_TOLERANCE

    def __init__(self, *, config: TaskConfig | None = None, seed: int | None = None):
        self.config = config or TaskConfig()
        self.geom = self.config.geometry
        self._models: dict[int, SimModel] = {}
        self.seed(seed)
        self._size_index = 1
        self.m = self._get_model(1)
        lo = [0.15, -0.55, 0.70, -np.pi, -np.pi, -np.pi, 0.0]
        hi = [0.85, 0.55, 1.25, np.pi, np.pi, np.pi, 1.0]
        self.action_low = np.array(lo + lo + [-0.2, -0.2, -0.5])
        self.action_high = np.array(hi + hi + [0.2, 0.2, 0.5])
        self.num_keypoints = self.geom.num_lace_bodies + 1
        self.privileged_dim = privileged_dim(self.num_keypoints, self.geom.num_eyelets, len(STAGE_NAMES))
        self.state_dim = STATE_DIM
        self.action_dim = ACTION_DIM
        self._episode_ready = False
        self._others, self._others_for = None, None
        self._rv = np.empty((3, 3))  # rotation-vector scratch of the observation
        #: the grasps of both grippers (:mod:`bytemini.grasp`)
        self.grasps = Grasps(self.geom, self.config)
        #: the lace against the eyelets (:mod:`bytemini.lace`)
        self.lace = LaceTopology(self.geom)
        self._python_loop = PythonLoop(self)
        self._native_loop = _native.NativeLoop(self)
        #: run the controller ticks, grasp fast path and physics steps of
        #: :meth:`advance`, and the post-step checks and observation, in compiled
        #: code (:mod:`bytemini.native`; bitwise the same trajectories). From
        #: ``BYTEMINI_NATIVE`` (unset / ``auto``: when a C compiler is there,
        #: ``0``: never, ``1``: required); may be set to ``False`` to force the
        #: Python path.
        self.use_native = _native.load() is not None

    # -- models ----------------------------------------------------------------
    def _get_model(self, size_index: int) -> SimModel:
        if size_index not in self._models:
            self._models[size_index] = SimModel(self.geom, SHOE_SCALES[size_index])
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

    # -- the loop ----------------------------------------------------------------
    def _loop(self):
        """The loop of this call: the native one (:class:`bytemini.native.NativeLoop`)
        when :attr:`use_native` and the library is there, else the Python reference
        (:class:`bytemini.loop.PythonLoop`). The one place that chooses."""
        if self.use_native:
            loop = self._native_loop.ready()
            if loop is not None:
                return loop
        return self._python_loop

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
        self.m = mm = self._get_model(int(layout["size_index"]))
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.eq_active[:] = 0
        c = mm.ctrl
        for a in range(2):
            d.qpos[c.qadr[a]] = mm.q_home[a]
        m.geom_rgba[mm.upper_geoms] = np.asarray(SHOE_COLOURS[int(layout["colour_index"])])
        self.grasps.enable_tab(mm, self.shoe_out_of_reach(layout))
        # shoe pose
        sx, sy, syaw = layout["shoe_pose"]
        d.qpos[mm.shoe_qadr : mm.shoe_qadr + 3] = (sx, sy, self.geom.table_top)
        d.qpos[mm.shoe_qadr + 3 : mm.shoe_qadr + 7] = (np.cos(syaw / 2), 0.0, 0.0, np.sin(syaw / 2))
        crossed = layout["crossed_ends"]
        if crossed not in (None, *SIDES):
            raise ValueError(f"ShoeLacingSim.reset: crossed_ends must be None, 'left' or 'right', got {crossed!r}.")
        _layout.lay_lace(mm, self.geom, np.array([sx, sy, self.geom.table_top]), _layout.rotz(syaw),
                         layout["lace_curvature"], crossed)
        mujoco.mj_forward(m, d)
        _layout.check_laid_lace(mm, layout, self.laid_lace_tolerance)
        self.grasps.release_all()
        self._grip_cmd = np.ones(2)
        pos, R = c.pinch_pose_base(d)
        self._target_pos = pos.copy()
        self._target_R = R.copy()
        self._target_q = _schedule.mat_quats(self._target_R)
        self._prev_pos, self._prev_R = pos.copy(), R.copy()
        self._base_vel = np.zeros(3)
        # settle the lace with the robot holding still
        self._hold_schedule()
        self._loop().advance(self.config.settle_steps // CONTROL_EVERY, settle=True)
        d.time = 0.0
        mujoco.mj_kinematics(m, d)
        self._start_task(layout)
        self.steps = 0
        self.stages = np.zeros(len(STAGE_NAMES), dtype=bool)
        self.picker = -1
        lace = self.lace
        lace.start(mm)
        ne = self.geom.num_eyelets
        lace.laced_total = (lace.total[0], lace.total[ne])
        if abs(lace.laced_total[0]) != 1 or abs(lace.laced_total[1]) != 1:
            raise RuntimeError(f"ShoeLacingSim.reset: the laid-out lace is not through the lower eyelets ({lace.total}).")
        self._last_obs = None
        self._episode_ready = True
        obs = self._observation()
        self._last_obs = obs
        return obs

    def _start_task(self, layout: dict) -> None:
        """The instruction, target and step limit of ``layout``; no failure, no events yet."""
        self.target_end = SIDES.index(layout["target_end"])
        self.target_eyelet = int(layout["target_eyelet"])
        self.target_ring = (1 - self.target_end) * self.geom.num_eyelets + self.target_eyelet
        self.instruction = self.instruction_text(layout["target_end"], self.target_eyelet)
        self._target_onehots()
        self.max_steps = self._step_limit()
        self.failure = 0
        self.tunnel_events = 0
        self.grasps.slip_events = 0

    @staticmethod
    def shoe_out_of_reach(layout: dict) -> bool:
        """Does ``layout``'s shoe need moving by the robot (far away or turned across)?

        Such episodes (drawn only at difficulty > 0) get
        ``TaskConfig.shoe_move_steps`` more policy steps
        (:func:`bytemini.layout.shoe_out_of_reach`).
        """
        return _layout.shoe_out_of_reach(layout)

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
        """Draw the randomised episode layout from the simulator's generators
        (:func:`bytemini.layout.sample_layout`)."""
        return _layout.sample_layout(self.config, self.rng, self._extra_rng, self._shoe_rng)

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

    substeps = SUBSTEPS
    # interpolation weights of the controller ticks within a policy step
    _alpha = _schedule.tick_weights(substeps // CONTROL_EVERY)
    _alpha_flat = _alpha[:, :, 0]

    def set_action(self, action) -> None:
        """Validate (shape, finiteness; clip to bounds) and latch a policy action:
        the controller targets of its ticks (:func:`bytemini.schedule.interpolate`)."""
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
        self._target_q, self._sched_pos, self._sched_R = _schedule.interpolate(
            self._prev_pos, self._prev_R, self._target_q, a2, self._target_pos, self._alpha, self._alpha_flat)
        # the last tick's target is the new target (the same rotation, rounded
        # the way the schedule rounds it)
        self._target_R = self._sched_R[-1]

    def advance(self, nstep: int) -> None:
        """Run ``nstep`` physics steps, with a controller tick every 5 (100 Hz).

        With :attr:`use_native` the ticks, the grasp fast path and the physics
        steps run in one call of the compiled loop (:class:`bytemini.native.NativeLoop`),
        bitwise the same as the Python loop (:class:`bytemini.loop.PythonLoop`,
        the reference; ``BYTEMINI_NATIVE=0`` selects that one).
        """
        if nstep % CONTROL_EVERY:
            raise ValueError(f"ShoeLacingSim.advance: nstep must be a multiple of {CONTROL_EVERY}, got {nstep}.")
        self._loop().advance(nstep // CONTROL_EVERY)

    def _hold_schedule(self) -> None:
        self._sched_pos, self._sched_R = _schedule.hold(self._target_pos, self._target_R, self.substeps // CONTROL_EVERY)
        self._tick = 0

    # -- task logic --------------------------------------------------------------
    def _after_step(self):
        g, cfg, lace = self.geom, self.config, self.lace
        self.steps += 1
        loop = self._loop()
        # the bad-state check, the keypoints, their largest move and lowest height
        post = loop.post_step()
        if post is None:
            self.failure = 3
            self._episode_ready = False
            return self._last_obs, 0.0, True, False
        kp_step, kz_min, rel = post
        kp = lace.kp
        ne = g.num_eyelets
        rel, s = lace.ring_sides(kp, rel)
        tunnel = loop.count_crossings(rel, s)
        total = lace.total
        e, T = self.target_end, self.target_ring
        lower = (0, ne)
        # Python values of the (small) counts: the same comparisons as numpy's
        tl = total.tolist()
        laced = tl[0] == lace.laced_total[0] and tl[ne] == lace.laced_total[1]
        others = self._others
        if others is None or self._others_for != (ne, T):
            others = self._others = [r for r in range(2 * ne) if r not in lower and r != T]
            self._others_for = (ne, T)
        others_crossed = any(tl[r] != 0 for r in others)  # = total[others].any()
        ec_e, ec_o = lace.end_counts[e, T].item(), lace.end_counts[1 - e, T].item()
        threaded = bool(laced and ec_e == 1 and ec_o == 0 and not others_crossed)
        wrong = bool(others_crossed or ec_o != 0)
        # stages
        n = g.lace_segments_per_side
        end_lo = 0 if e == 0 else 2 * n + 1 - 5  # the 5 lace bodies at the end
        held = self.grasps.held.tolist()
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
        speed = kp_step / POLICY_DT
        lace.prev_kp = kp  # a fresh array every step, never written in place
        on_table = bool(kz_min > g.table_top - 0.01)
        resting = bool(speed < 0.05 and held[0] < 0 and held[1] < 0)
        # the paper's task ends with the lace pulled tight: a threaded end let
        # go before the pull comes to rest too, but is no success
        success = threaded and bool(self.stages[3]) and resting and on_table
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
        obs = self._observation(loop)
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
        while either ring is not crossed (:meth:`bytemini.lace.LaceTopology.slack`).
        "pulled tight" is this below :attr:`taut_allowance` (with the end
        threaded); the teleoperator pulls on the same measure.
        """
        lower_ring = 0 if self.target_end == 0 else self.geom.num_eyelets
        return self.lace.slack(lower_ring, self.target_ring)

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

    # -- observations --------------------------------------------------------------
    def _observation(self, loop=None) -> OrderedDict:
        """The observation (:mod:`bytemini.observation`); ``loop``: the caller's :meth:`_loop`."""
        st, p0, Rb = base_state(self.m)
        return (loop or self._loop()).observe(p0, Rb, st)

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
            "held": self.grasps.held.copy(),
            "held_shoe": list(self.grasps.held_shoe),
            "grip_cmd": self._grip_cmd.copy(),
            "target_pos": self._target_pos.copy(),
            "target_R": self._target_R.copy(),
            "layout": dict(self.layout),
            "steps": self.steps,
            "stages": self.stages.copy(),
            "picker": self.picker,
            "laced_total": tuple(float(t) for t in self.lace.laced_total),
        }

    def _current_size(self) -> int:
        for k, v in self._models.items():
            if v is self.m:
                return k
        raise RuntimeError("current model not in the cache")

    def set_state(self, state: dict) -> OrderedDict:
        """Restore :meth:`get_state` output (possibly mirrored) and return the observation."""
        self.layout = dict(state["layout"])
        self.m = mm = self._get_model(int(state["size_index"]))
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        m.geom_rgba[mm.upper_geoms] = np.asarray(SHOE_COLOURS[int(self.layout["colour_index"])])
        self.grasps.enable_tab(mm, self.shoe_out_of_reach(self.layout))
        d.qpos[:] = state["qpos"]
        d.qvel[:] = state["qvel"]
        d.act[:] = state["act"]
        d.ctrl[:] = state["ctrl"]
        d.qacc_warmstart[:] = state["qacc_warmstart"]
        d.eq_active[:] = state["eq_active"]
        m.eq_data[:] = state["eq_data"]
        d.time = state["time"]
        self.grasps.held = np.array(state["held"]).copy()
        self.grasps.held_shoe = [bool(h) for h in state.get("held_shoe", (False, False))]
        self._grip_cmd = np.array(state["grip_cmd"]).copy()
        self._target_pos = np.array(state["target_pos"]).copy()
        self._target_R = np.array(state["target_R"]).copy()
        self._target_q = _schedule.mat_quats(self._target_R)
        self._prev_pos, self._prev_R = self._target_pos.copy(), self._target_R.copy()
        self._base_vel = np.zeros(3)
        self._hold_schedule()
        mujoco.mj_forward(m, d)
        self._start_task(self.layout)
        self.steps = int(state["steps"])
        self.stages = np.array(state["stages"]).copy()
        self.picker = int(state["picker"])
        lace = self.lace
        lace.start(mm)
        ne = self.geom.num_eyelets
        lace.laced_total = tuple(state.get("laced_total", (lace.total[0], lace.total[ne])))
        self._episode_ready = True
        obs = self._observation()
        self._last_obs = obs
        return obs

    # -- facts for planners and tests ------------------------------------------------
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
        d, mm, lace = self.data, self.m, self.lace
        return {
            "keypoints": lace.kp.copy(),
            "ring_centres": lace.ring_c.copy(),
            "ring_normals": lace.ring_n.copy(),
            "shoe_R": d.xmat[mm.shoe_body].reshape(3, 3).copy(),
            "held": self.grasps.held.copy(),
            "held_shoe": list(self.grasps.held_shoe),
            "heel_tab": d.site_xpos[mm.tab_site].copy(),
            "end_counts": lace.end_counts.copy(),
            "total_counts": lace.total.copy(),
            "base_pose": mm.ctrl.base_pose(d, mm.ctrl.base_q),
            "failure": self.failure,
            "slack": self.lace_slack(),
        }
