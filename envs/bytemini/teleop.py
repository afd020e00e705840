"""A scripted, human-like teleoperator for the shoe-lacing task.

The planner reads privileged simulator facts (lace keypoints, eyelet poses,
grasps) and completes the task the way a teleoperator would:

0. a shoe the base cannot face (drawn only at difficulty > 0): one beyond
   where the table edge lets the base bring it to ``shoe_at`` ahead, or
   turned by more than ``turn_tol``. The base drives up (at most to
   ``base_margin`` from the table edge, which stops the torso), the arm on
   the heel tab's side grasps the tab top-down (jaws across it: the grasp
   welds like a lace grasp) and carries the shoe as one piece with the hand:
   a far one to ``shoe_pull_to`` ahead of the base, a turned one where it
   lies, both straightened to face the base; it lets go and goes home. These
   steps are labelled ``move_shoe``, an optimal code (``OPTIMAL_CODES``);
1. turn the base to face the shoe if it is rotated (more than ``face_tol``),
   then drive the base closer if the shoe is far (closer still when crossed
   ends lie in front of the toe, or the ends of a shoe moved by hand trail
   behind it, out of comfortable reach);
2. the arm on the side where the instructed end lies (the *inserter*: the
   end's own side, the other one with crossed ends) picks it just behind its
   stiff tip, top-down, jaws across the lace, once the arm has arrived above
   and at the grasp point (it lags fast moves);
3. carries it over the shoe to the outside of the target eyelet, aligns the
   tip with the eyelet axis (closing the loop on the observed tip position),
   and pushes it through (outside -> inside); a miss backs off and retries;
4. the other arm (the *receiver*) takes the end that came through (hand-over;
   a grasp of any other part of the lace is a miss), the inserter lets go and
   retreats;
5. the receiver pulls the lace tight, closed-loop on the env's own slack
   measure (``ShoeLacingSim.lace_slack``: on until the "pulled tight" test
   holds and the lace stops shortening; a pull that only drags the shoe is
   handed to the other arm and pulled again), puts the end down and lets go.

The env's success is the last stage: the end threaded *and* pulled tight, at
rest, nobody holding it. A threaded end let go before the pull is no success
(the episode goes on), so a successful episode has passed through every stage
flag; the operator never lets go of a threaded end before it is tight, and one
who gives up keeps holding it.

Human-like behaviour, each with its own knob in :class:`TeleopNoise`:
hesitations (pauses), speed changes, jitter, deliberately missed insertions
(an aiming offset, detected by the crossing count, backed off and retried),
drops during transport (re-grasped) and occasional unrecoverable failures
(the operator fumbles the end off the shoe and gives up). Every step carries
a ground-truth label (``LABEL_CODES``) and every retry starts a *retry
keyframe* (the step index where the operator begins to undo a failed
attempt), which is what the library's hindsight relabelling consumes.

A retry has three parts, each with its own codes:

* the **failed attempt**, from its start (the aimed-off push or one that
  stops short, the approach of a grasp that misses, the drop, the pull that
  does not tighten) up to the
  retry keyframe: ``missed_insertion``, ``missed_grasp``, ``dropped``,
  ``loose_pull`` (:data:`FAILED_ATTEMPT_CODES`; every step of the span carries
  the attempt's code, a pause or tremor in it included). ``FAILED_ATTEMPT_KEY``
  marks exactly these steps; the metadata lists the spans
  (``failed_attempts``: ``(start, keyframe, code)``);
* the **back-off** from the retry keyframe on: ``retry_backoff`` (along the
  eyelet axis after a missed insertion), ``regrasp`` (opening and lifting
  clear after a missed grasp or a drop);
* the **retry** itself, the next attempt: ``retry_attempt``.

All three are suboptimal (``LABEL_KEY``), as every retry step was before the
failed attempt had a code of its own.

:func:`collect_episode` runs one episode through :class:`ShoeLacingEnv` and
returns the TED TensorDict (layout in :mod:`bytemini.torchrl_env`) plus a
metadata dict.
"""
from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from .controller import mat_to_rotvec
from .task import POLICY_DT
from .torchrl_env import ShoeLacingEnv

__all__ = ["TeleopNoise", "ScriptedTeleoperator", "collect_episode", "Label", "LABEL_CODES", "OPTIMAL_CODES",
           "FAILED_ATTEMPT_CODES", "LABEL_KEY", "REASON_KEY", "FAILED_ATTEMPT_KEY"]

#: per-step ground truth "this step is suboptimal" (bool ``[T, 1]``), the key
#: ``torchrl_grrl.data.dataset`` stores as its ground-truth label column
LABEL_KEY = "suboptimal_label"
#: per-step reason code (int64 ``[T, 1]``), see :data:`LABEL_CODES`
REASON_KEY = "suboptimal_reason"
#: per-step ground truth "this step belongs to a failed attempt" (bool ``[T, 1]``): the steps
#: from a failed attempt's start to its retry keyframe (:data:`FAILED_ATTEMPT_CODES`), not the
#: back-off, not the retry
FAILED_ATTEMPT_KEY = "failed_attempt_label"


class Label(IntEnum):
    """Per-step label reason codes (the integers the datasets store; 0 = optimal).

    A retry's three parts: the failed attempt (``MISSED_INSERTION``, ``MISSED_GRASP``,
    ``DROPPED``, ``LOOSE_PULL``: :data:`FAILED_ATTEMPT_CODES`), the back-off
    (``RETRY_BACKOFF`` after an insertion, ``REGRASP`` after a grasp or a drop), the
    next attempt (``RETRY_ATTEMPT``).
    """

    OPTIMAL = 0
    HESITATION = 1
    JITTER = 2
    MISSED_INSERTION = 3
    RETRY_BACKOFF = 4
    DROPPED = 5
    REGRASP = 6
    UNRECOVERABLE = 7
    MISSED_GRASP = 8
    LOOSE_PULL = 9
    MOVE_SHOE = 10
    #: the attempt after a back-off (appended: the codes above keep their integers)
    RETRY_ATTEMPT = 11


#: The code table as data files and metadata carry it: ``{code: name}``
#: (plain ints, lower-case names), derived from :class:`Label`.
LABEL_CODES = {int(c): c.name.lower() for c in Label}
#: Reason codes of optimal steps (``LABEL_KEY`` is False): plain progress, and
#: the steps that pull a far shoe near or straighten a turned one (needed by
#: the layout, not a mistake; a code of their own so that they can be found).
OPTIMAL_CODES = (int(Label.OPTIMAL), int(Label.MOVE_SHOE))
_OPTIMAL = frozenset(OPTIMAL_CODES)
#: Reason codes of a failed attempt (``FAILED_ATTEMPT_KEY`` is True): the steps from the
#: attempt's start to its retry keyframe, the code naming what failed.
FAILED_ATTEMPT_CODES = (int(Label.MISSED_INSERTION), int(Label.DROPPED), int(Label.MISSED_GRASP),
                        int(Label.LOOSE_PULL))
_FAILED = frozenset(FAILED_ATTEMPT_CODES)


@dataclass(frozen=True)
class TeleopNoise:
    """How human the operator is. :meth:`clean` is a perfect operator.

    Keyword Args:
        hesitation_prob (float): chance, per motion segment, of a pause.
        hesitation_steps (tuple): range of a pause, policy steps.
        speed_range (tuple): per-segment speed multiplier range.
        jitter (float): std of the hand tremor (m), low-pass filtered.
        miss_prob (float): chance that an insertion attempt is aimed off.
        miss_offset (float): aiming error of a missed attempt (m).
        drop_prob (float): chance of dropping the end during transport.
        fail_prob (float): chance of an unrecoverable fumble per episode.
        jitter_label (float): tremor amplitude (m) above which a step is
            labelled suboptimal for jitter.
        dart_std (float): std (m) of a slowly varying offset added to the
            executed pinch targets but not to the recorded action (DART, Laskey
            et al. 2017: the demos then visit states a little off the
            operator's path, labelled with the operator's command, which
            steers back to it). 0: off (what is executed is what is recorded).
        dart_corr (float): per-step AR(1) correlation of that offset.
        lineup_error (float): std (m) of the error, in the eyelet's plane, of the
            operator's first line-up outside the eyelet (recorded: a coarse
            approach), which its closed-loop corrections on the observed tip
            then cancel before the push -- demos that show how a line-up a
            centimetre off is corrected. 0: the operator lines up exactly.
        lineup_servo (bool): how the operator closes the loop on the observed tip
            at the eyelet. False: three corrections, each after a 5-step wait to
            look (the command stands still while it looks). True: it servos
            every step (the command moves by ``servo_gain`` of the tip's offset
            from the eyelet's axis until the offset stays under ``servo_tol``),
            and keeps servoing sideways during the push until the tip reaches
            the ring's plane: each recorded command is then a function of what
            the robot observes at that step, with no waits whose length the
            observation cannot tell.
        servo_gain (float): fraction of the observed sideways offset the command
            moves per step when servoing (the arm lags a few steps: small).
        servo_tol (float): offset (m) under which the servoed line-up is done.
        miss_first_attempt (bool): a systematic misjudgement: the first insertion
            attempt of every episode is aimed off, always straight above the ring
            by ``miss_offset`` (then backed off and retried as any miss; later
            attempts miss with ``miss_prob``). A random miss is one a policy
            rarely copies (at a given state the operator mostly pushes straight)
            and whose retry shows it how to recover; this one is what the
            operator always does at that state, so BC copies it.
    """

    hesitation_prob: float = 0.25
    hesitation_steps: tuple = (4, 14)
    speed_range: tuple = (0.75, 1.3)
    jitter: float = 0.0012
    miss_prob: float = 0.3
    miss_offset: float = 0.02
    drop_prob: float = 0.08
    fail_prob: float = 0.05
    jitter_label: float = 0.003
    dart_std: float = 0.0
    dart_corr: float = 0.95
    lineup_error: float = 0.0
    lineup_servo: bool = False
    servo_gain: float = 0.15
    servo_tol: float = 0.0015
    miss_first_attempt: bool = False

    def __post_init__(self):
        if not 0 < self.servo_gain <= 1:
            raise ValueError(f"TeleopNoise: servo_gain must be in (0, 1], got {self.servo_gain!r}.")
        if not self.servo_tol > 0:
            raise ValueError(f"TeleopNoise: servo_tol must be > 0 (m), got {self.servo_tol!r}.")
        if not self.lineup_error >= 0:
            raise ValueError(f"TeleopNoise: lineup_error must be >= 0 (m), got {self.lineup_error!r}.")
        if not self.dart_std >= 0:
            raise ValueError(f"TeleopNoise: dart_std must be >= 0 (m), got {self.dart_std!r}.")
        if not 0 <= self.dart_corr < 1:
            raise ValueError(f"TeleopNoise: dart_corr must be in [0, 1), got {self.dart_corr!r}.")

    @classmethod
    def clean(cls) -> "TeleopNoise":
        return cls(
            hesitation_prob=0.0,
            speed_range=(1.0, 1.0),
            jitter=0.0,
            miss_prob=0.0,
            drop_prob=0.0,
            fail_prob=0.0,
        )


def _rotz(psi: float) -> np.ndarray:
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _wrap(a: float) -> float:
    return (a + np.pi) % (2 * np.pi) - np.pi


class _Abort(Exception):
    pass


@dataclass
class _Hand:
    pos: np.ndarray  # world
    yaw: float  # world yaw of the gripper x axis
    grip: float = 1.0


@dataclass
class ScriptedTeleoperator:
    """Privileged planner with human-like noise; drives a :class:`ShoeLacingEnv`.

    Keyword Args:
        noise (TeleopNoise): behaviour knobs (default: human-like).
        seed (int): seed of the operator's own randomness.
        max_attempts (int): insertion / grasp attempts before giving up.
    """

    noise: TeleopNoise = field(default_factory=TeleopNoise)
    seed: int = 0
    max_attempts: int = 4
    tip_past: float = 0.04  # how far the tip is pushed through (m)
    top_up_lift: float = 0.012  # lift (m) of a second push when the tip stopped short
    take_at: float = 0.027  # where the receiver takes the end, past the eyelet (m)
    take_step: float = 0.01  # how much farther out each retry of the take aims (m)
    approach_open: float = 0.55  # jaw opening when reaching for the lace (narrow: misses the rest of it)
    take_open: float = 0.35  # narrower still when taking the end past the eyelet (other lace lies close by)
    tempo: float = 0.7  # scales every motion's duration
    reach_x: float = 0.5  # farthest comfortable grasp point ahead of the base (m)
    face_tol: float = 0.3  # shoe yaw (rad) beyond which the operator turns the base to face it
    pull_moves: int = 12  # most 2 cm pull increments after the hand-over
    pull_progress: float = 0.003  # slack decrease (m) per increment below which the lace has stopped shortening
    pull_drag: float = 0.06  # shoe displacement (m) that, with no progress, ends a pull as failed
    max_pull_attempts: int = 2  # pulls (with a re-grasp between) before giving up
    shoe_at: float = 0.47  # where the shoe should sit ahead of the base (m)
    shoe_pull_to: float = 0.36  # where a pulled shoe is put down ahead of the base (m)
    base_margin: float = 0.02  # how close (m) the operator drives the base to the table edge
    turn_tol: float = 0.9  # shoe yaw (rad) beyond which the operator straightens the shoe by hand
    tab_reach: float = 0.42  # where the heel tab should sit ahead of the base for the grasp (m)
    shoe_speed: float = 0.08  # speed (m/s) of a shoe pulled along the table
    shoe_turn_rate: float = 0.8  # rate (rad/s) of a shoe turned on the table

    def __post_init__(self):
        self.rng = np.random.default_rng(self.seed)
        # the execution perturbation draws from its own stream: the operator's choices (misses,
        # pauses, speeds) for a seed are the same with and without it
        self._dart_rng = np.random.default_rng([self.seed, 1])
        self._lineup_rng = np.random.default_rng([self.seed, 2])  # likewise the coarse line-up's error

    # -- plumbing --------------------------------------------------------------
    def run(self, env: ShoeLacingEnv, *, seed: int | None = None, options: dict | None = None) -> tuple[TensorDict, dict]:
        """Run one episode; returns (TED TensorDict ``[T]``, metadata).

        ``options`` fix layout fields of the episode (see ``ShoeLacingSim.reset``).
        """
        if seed is not None:
            env.set_seed(seed)
        self.env, self.sim = env, env.sim
        self._td = env.reset(options=options)
        self._steps: list[TensorDict] = []
        self._labels: list[Label] = []
        self._retry_keyframes: list[int] = []
        self._failed_attempts: list[tuple[int, int, int]] = []
        self._open_attempt: tuple[int, Label] | None = None  # a failure under way (labelled as it happens)
        self._done = False
        self._shoe_moved = {"pull": False, "turn": False}
        self._jit = np.zeros((2, 3))
        self._dart = np.zeros((2, 3))  # world-frame offset of the executed pinch targets (DART)
        self._precise: set[int] = set()  # arms inside a grasp or an insertion: no DART offset
        self._base_cmd = np.zeros(3)
        sim = self.sim
        home = sim.pinch_pose_base()[0]
        p0, Rb = sim.base_pose()
        self.hands = [_Hand(p0 + Rb @ home[a], sim.base_yaw()) for a in range(2)]
        self._home_base = home.copy()
        self.fail_now = self.rng.uniform() < self.noise.fail_prob
        try:
            self._script()
            for _ in range(60):  # let the lace come to rest
                self._emit(Label.OPTIMAL)
        except _Abort:
            pass
        td = torch.stack(self._steps, 0)
        T = td.shape[0]
        if self._open_attempt is not None:
            # the episode ended inside an aimed-off push or a drop: a failed attempt
            # with no retry keyframe (its span ends with the episode)
            start, code = self._open_attempt
            self._failed_attempts.append((start, T, int(code)))
        if not td["next", "done"][-1].item():
            # the operator stops the episode: a truncation, so it ends done
            td["next", "truncated"][-1] = True
            td["next", "done"][-1] = True
        reasons = torch.tensor(self._labels[:T], dtype=torch.int64).unsqueeze(-1)
        td.set(REASON_KEY, reasons)
        td.set(LABEL_KEY, ~torch.isin(reasons, torch.tensor(OPTIMAL_CODES)))
        td.set(FAILED_ATTEMPT_KEY, torch.isin(reasons, torch.tensor(FAILED_ATTEMPT_CODES)))
        success = bool(td["next", "reward"].sum() > 0)
        meta = {
            "success": success,
            "retry_keyframes": [k for k in self._retry_keyframes if k < T],
            # (start, retry keyframe, code) of every failed attempt; T for one the episode's end cut short
            "failed_attempts": [a for a in self._failed_attempts if a[1] <= T],
            "instruction": sim.instruction,
            "layout": dict(sim.layout),
            "stage_reached": {n: bool(td["next", "stage_flags"][-1, i]) for i, n in enumerate(sim.stage_names)},
            "failure": sim.failure_codes[int(td["next", "failure_code"][-1].item())],
            "num_steps": T,
            # the operator pulled the shoe near / straightened it (heel tab)
            "shoe_moved": self._shoe_moved,
            "noise": self.noise,
            "label_codes": LABEL_CODES,
        }
        return td, meta

    def _action(self, offset: np.ndarray | None = None) -> np.ndarray:
        """The operator's command; ``offset`` (world, per arm) is added to the pinch targets."""
        sim = self.sim
        p0, Rb = sim.base_pose()
        base_yaw = sim.base_yaw()
        a = np.zeros(17)
        for k, h in enumerate(self.hands):
            pos = h.pos + self._jit[k] if offset is None else h.pos + self._jit[k] + offset[k]
            a[7 * k : 7 * k + 3] = Rb.T @ (pos - p0)
            a[7 * k + 3 : 7 * k + 6] = np.array([0.0, 0.0, _wrap(h.yaw - base_yaw)])
            a[7 * k + 6] = h.grip
        a[14:17] = self._base_cmd
        return a

    def _emit(self, label: int) -> None:
        if self._done:
            raise _Abort
        n = self.noise
        if n.jitter > 0:
            self._jit = 0.8 * self._jit + 0.6 * self.rng.normal(0, n.jitter, (2, 3))
            if label in _OPTIMAL and np.abs(self._jit).max() > n.jitter_label:
                label = Label.JITTER
        action = torch.as_tensor(self._action(), dtype=torch.float32)
        if n.dart_std > 0:
            c = n.dart_corr
            draw = self._dart_rng.normal(0, n.dart_std, (2, 3))  # drawn every step: the stream stays aligned
            # an arm at precise work (a grasp, lining up and pushing through the eyelet) works unperturbed:
            # its offset fades out within a few steps (an operator cannot take a lace end 3 mm off)
            for k in range(2):
                if k in self._precise:
                    self._dart[k] *= 0.7
                else:
                    self._dart[k] = c * self._dart[k] + np.sqrt(1 - c * c) * draw[k]
            executed = torch.as_tensor(self._action(self._dart), dtype=torch.float32)
            td = self.env.step(self._td.set("action", executed))
            td = td.clone().set("action", action)  # recorded: the operator's command (the DART label)
        else:
            td = self.env.step(self._td.set("action", action)).clone()
        self._steps.append(td)
        self._labels.append(label)
        nxt = td["next"]
        if nxt["done"].item():
            self._done = True
            raise _Abort
        self._td = step_mdp(td)

    def _retry(self, attempt_start: int, code: Label) -> None:
        """Mark a retry keyframe here; every step of the failed attempt (from
        ``attempt_start``) becomes ``code``, one of :data:`FAILED_ATTEMPT_CODES`."""
        if int(code) not in _FAILED:
            raise ValueError(f"ScriptedTeleoperator._retry: {code!r} is not a failed-attempt code {FAILED_ATTEMPT_CODES}.")
        k = len(self._steps)
        if self._failed_attempts and attempt_start < self._failed_attempts[-1][1]:
            raise RuntimeError(f"ScriptedTeleoperator._retry: the failed attempt {attempt_start}..{k} overlaps another one.")
        for i in range(attempt_start, k):
            self._labels[i] = code
        self._retry_keyframes.append(k)
        self._failed_attempts.append((attempt_start, k, int(code)))
        self._open_attempt = None

    def _hesitate(self, label_if_any: Label = Label.HESITATION) -> None:
        n = self.noise
        if n.hesitation_prob > 0 and self.rng.uniform() < n.hesitation_prob:
            for _ in range(int(self.rng.integers(*n.hesitation_steps))):
                self._emit(label_if_any)

    def _move(self, targets: dict, duration: float, label: Label = Label.OPTIMAL, hesitate: bool = True) -> None:
        """Move hands ``{arm: (pos, yaw, grip)}`` with a smooth profile."""
        if hesitate:
            self._hesitate()
        speed = self.rng.uniform(*self.noise.speed_range)
        steps = max(int(round(self.tempo * duration / POLICY_DT / speed)), 1)
        start = {a: (self.hands[a].pos.copy(), self.hands[a].yaw, self.hands[a].grip) for a in targets}
        for i in range(1, steps + 1):
            s = i / steps
            s = s * s * (3 - 2 * s)  # smoothstep
            for a, (p, yaw, g) in targets.items():
                p_a, y_a, g_a = start[a]
                h = self.hands[a]
                h.pos = p_a + s * (np.asarray(p) - p_a)
                h.yaw = y_a + s * _wrap(yaw - y_a) if yaw is not None else h.yaw
                h.grip = g if g is not None else h.grip
            self._emit(label)

    @contextmanager
    def _precision(self, *arms: int):
        """``arms`` at precise work: no DART offset on them while inside (the current one fades out)."""
        before = set(self._precise)
        self._precise.update(arms)
        try:
            yield
        finally:
            self._precise = before

    def _wait(self, steps: int, label: Label = Label.OPTIMAL) -> None:
        for _ in range(steps):
            self._emit(label)

    def _settle(self, arm: int, label: Label = Label.OPTIMAL, tol: float = 0.002, max_steps: int = 25) -> None:
        """Hold still until the pinch point has caught up with the hand command.

        The arm lags a fast move by up to ~1 cm; closing the jaws before it
        has arrived grasps above a lace lying low (a missed grasp).
        """
        for _ in range(max_steps):
            # with DART the arm tracks the perturbed target: wait for that one
            if np.linalg.norm(self.sim.pinch_position(arm) - self.hands[arm].pos - self._dart[arm]) < tol:
                return
            self._emit(label)

    # -- facts -------------------------------------------------------------------
    def _info(self):
        return self.sim.privileged_info()

    def _end_points(self, e: int) -> np.ndarray:
        """Keypoints of end ``e`` from its tip inward."""
        kp = self._info()["keypoints"]
        return kp if e == 0 else kp[::-1]

    def _end_piece_bodies(self, e: int, pieces) -> list:
        nb = self.sim.num_lace_bodies
        return [p if e == 0 else nb - 1 - p for p in pieces]

    # -- the task ------------------------------------------------------------------
    def _script(self) -> None:
        sim, g = self.sim, self.sim.geom
        e = sim.target_end
        # inserter: the arm on the side where the end lies (the end's own side,
        # the other one when the ends are laid crossed), receiver: the other arm
        ins = e if sim.layout.get("crossed_ends") is None else 1 - e
        rec = 1 - ins
        T = sim.target_ring
        top = g.table_top
        # 0. a shoe the base cannot face (beyond where the table edge stops the
        # base, or turned across the table): pull it near / straighten it by
        # its heel tab first
        shoe_pull, shoe_turn = self._shoe_needs_moving()
        if shoe_pull or shoe_turn:
            self._move_shoe(shoe_pull, shoe_turn)
        # 1. turn to face a rotated shoe, then drive so that it sits at a
        # comfortable spot in front of the base
        R_shoe = sim.shoe_pose()[1]
        base_yaw = sim.base_yaw()
        turn = _wrap(float(np.arctan2(R_shoe[1, 0], R_shoe[0, 0])) - base_yaw)
        if abs(turn) > self.face_tol:
            wz = 0.4
            self._base_cmd = np.array([0.0, 0.0, np.sign(turn) * wz])
            self._ride_along(int(np.ceil(abs(turn) / (wz * POLICY_DT))))
            self._base_cmd = np.zeros(3)
            self._ride_along(8)
        p0, Rb = sim.base_pose()
        shoe = sim.shoe_pose()[0]  # where it is now, after the base turned
        rel = Rb.T @ (shoe - p0)
        goal = np.array([0.47, 0.0])
        if sim.layout.get("crossed_ends") is not None or shoe_pull or shoe_turn:
            # crossed ends lie in front of the toe (and the ends of a shoe
            # moved by hand trail behind it): come closer, until the grasp
            # point is within comfortable reach of the arm
            gp = Rb.T @ (self._grasp_point(e)[0] - p0)
            goal[0] -= max(0.0, gp[0] - (rel[0] - goal[0]) - self.reach_x)
        err = rel[:2] - goal
        if shoe_pull or shoe_turn:  # by the table edge: no farther than it lets the base
            err[0] = min(err[0], self._base_x_max() - p0[0])
        if np.linalg.norm(err) > 0.02:
            v = 0.15
            steps = int(np.ceil(np.linalg.norm(err) / (v * POLICY_DT)))
            self._base_cmd = np.array([*(v * err / np.linalg.norm(err)), 0.0])
            self._ride_along(steps)
            self._base_cmd = np.zeros(3)
            self._ride_along(8)
        # 2. pick the end just behind its stiff tip
        with self._precision(ins):
            self._pick(ins, e)
        # 3. carry it over the shoe to the outside of the target eyelet, push through
        if self.fail_now:
            self._fumble(ins)
        self._insert(ins, e, T)
        # 4. hand over to the receiver
        self._receive(rec, ins, e, T)
        # 5. pull tight, put down, let go
        self._pull_and_put_down(rec, ins, e, T)

    def _ride_along(self, steps: int, label: Label = Label.OPTIMAL) -> None:
        """Steps of the base command with the hands holding their home pose in the base frame."""
        sim = self.sim
        for _ in range(steps):
            p0, Rb = sim.base_pose()
            base_yaw = sim.base_yaw()
            for a in range(2):
                self.hands[a].pos = p0 + Rb @ self._home_base[a]
                self.hands[a].yaw = base_yaw
            self._emit(label)

    # -- moving the shoe -------------------------------------------------------------
    def _shoe_pose(self):
        """World position and yaw of the shoe."""
        pos, R = self.sim.shoe_pose()
        return pos, float(np.arctan2(R[1, 0], R[0, 0]))

    def _base_x_max(self) -> float:
        """The farthest base x the table edge lets the operator drive to (the torso front is the base origin)."""
        return self.sim.geom.table_x[0] - self.base_margin

    def _shoe_needs_moving(self) -> tuple[bool, bool]:
        """(pull, turn): the shoe is beyond where the base can bring it to
        ``shoe_at`` (after facing it), or turned by more than ``turn_tol``."""
        sim = self.sim
        shoe, yaw = self._shoe_pose()
        base_yaw = sim.base_yaw()
        turn = abs(_wrap(yaw - base_yaw)) > self.turn_tol
        face = yaw if abs(_wrap(yaw - base_yaw)) > self.face_tol and not turn else base_yaw
        pull = shoe[0] - self.shoe_at * np.cos(face) > self._base_x_max()
        return bool(pull), bool(turn)

    def _drive_to(self, goal_world: np.ndarray, label: Label) -> None:
        """Drive the base (no turn) to a world x-y position, x capped by the table edge."""
        sim = self.sim
        p0, Rb = sim.base_pose()
        goal = np.array([min(goal_world[0], self._base_x_max()), goal_world[1], 0.0])
        err = (Rb.T @ (goal - p0))[:2]
        if np.linalg.norm(err) > 0.02:
            v = 0.2
            steps = int(np.ceil(np.linalg.norm(err) / (v * POLICY_DT)))
            self._base_cmd = np.array([*(v * err / np.linalg.norm(err)), 0.0])
            self._ride_along(steps, label)
            self._base_cmd = np.zeros(3)
            self._ride_along(8, label)

    def _grasp_tab(self, arm: int, label: Label) -> bool:
        """Grasp the heel tab top-down, jaws across it (along the shoe's x axis)."""
        sim = self.sim
        base_yaw = sim.base_yaw()
        side = 1.0 if arm == 0 else -1.0
        for attempt in range(self.max_attempts):
            t0 = len(self._steps)
            tab = self._info()["heel_tab"]
            _, yaw = self._shoe_pose()
            # the gripper's jaws close along its y axis: its x axis across the
            # shoe, the way that points away from the robot's midline (mirror-symmetric)
            cands = (yaw + np.pi / 2, yaw - np.pi / 2)
            psi = min(cands, key=lambda c: abs(_wrap(c - base_yaw - side * np.pi / 2)))
            psi = base_yaw + _wrap(psi - base_yaw)
            self._move({arm: (tab + np.array([0.0, 0.0, 0.06]), psi, self.approach_open)}, 1.3, label)
            self._settle(arm, label)
            tab = self._info()["heel_tab"]
            self._move({arm: (tab, psi, self.approach_open)}, 0.6, label, hesitate=False)
            self._settle(arm, label)
            self._move({arm: (self.hands[arm].pos, psi, 0.0)}, 0.25, label, hesitate=False)
            self._wait(6, label)
            if self._info()["held_shoe"][arm]:
                return True
            self._retry(t0, Label.MISSED_GRASP)
            self._let_go(arm, Label.REGRASP)
            label = Label.RETRY_ATTEMPT
        return False

    def _move_shoe(self, pull: bool, turn: bool) -> None:
        """Pull a far shoe near and/or straighten a turned one by its heel tab.

        The base drives up (as close as the table edge lets it) until the tab
        is within reach; the arm on the tab's side grasps it and carries the
        shoe, as one rigid piece with the hand, ahead of the
        base on its midline (``shoe_pull_to``; a shoe only turned is turned
        where it lies), straightened to face the base; then it lets go and
        returns home. Labelled ``move_shoe`` (optimal).
        """
        sim, label = self.sim, Label.MOVE_SHOE
        self._shoe_moved = {"pull": pull, "turn": turn}
        shoe, yaw = self._shoe_pose()
        p0, Rb = sim.base_pose()
        tab = self._info()["heel_tab"]
        # drive so that the tab sits tab_reach ahead of the base
        self._drive_to(p0 + Rb @ np.array([(Rb.T @ (tab - p0))[0] - self.tab_reach, 0.0, 0.0]), label)
        p0, Rb = sim.base_pose()
        base_yaw = sim.base_yaw()
        tab_rel = Rb.T @ (self._info()["heel_tab"] - p0)
        arm = 0 if tab_rel[1] > 0 else 1
        if not self._grasp_tab(arm, label):
            self._give_up()
        # carry: the hand keeps its pose relative to the shoe
        shoe, yaw = self._shoe_pose()
        h = self.hands[arm]
        rel_p = _rotz(yaw).T @ (h.pos - shoe)
        rel_yaw = _wrap(h.yaw - yaw)
        # a far shoe comes closer than where the operator works, so that its
        # lace ends, which trail behind it, come within reach
        goal_p = p0 + Rb @ np.array([self.shoe_pull_to, 0.0, 0.0])
        goal_yaw = base_yaw  # straightened too: by the table edge the base cannot turn to face it
        if not pull:  # turned only: turn it where it is
            goal_p = shoe.copy()
        goal_p[2] = shoe[2]
        ang = _wrap(goal_yaw - yaw)
        dist = float(np.linalg.norm((goal_p - shoe)[:2]))
        speed = self.rng.uniform(*self.noise.speed_range)
        duration = max(1.0, dist / self.shoe_speed, abs(ang) / self.shoe_turn_rate)
        steps = max(int(round(duration / POLICY_DT / speed)), 1)
        for i in range(1, steps + 1):
            u = i / steps
            u = u * u * (3 - 2 * u)
            sp, sy = shoe + u * (goal_p - shoe), yaw + u * ang
            h.pos = sp + _rotz(sy) @ rel_p
            h.yaw = sy + rel_yaw
            self._emit(label)
        self._wait(6, label)
        # let go, lift, back home
        self._move({arm: (h.pos, h.yaw, 1.0)}, 0.3, label, hesitate=False)
        self._move({arm: (h.pos + np.array([0.0, 0.0, 0.08]), h.yaw, 1.0)}, 0.4, label, hesitate=False)
        p0, Rb = sim.base_pose()
        base_yaw = sim.base_yaw()
        self._move({arm: (p0 + Rb @ self._home_base[arm], base_yaw, 1.0)}, 0.7, label, hesitate=False)

    def _grasp_point(self, e: int):
        pts = self._end_points(e)
        # the middle of the third link from the tip, behind the stiff end
        a, b = pts[2], pts[3]
        u = (b - a) / np.linalg.norm(b - a)
        p = 0.5 * (a + b)
        yaw = float(np.arctan2(-u[1], -u[0]))  # gripper x toward the tip
        return p, yaw

    def _pick(self, arm: int, e: int, label: Label = Label.OPTIMAL) -> None:
        top = self.sim.geom.table_top
        for attempt in range(self.max_attempts):
            t0 = len(self._steps)
            p, yaw = self._grasp_point(e)
            above = p + np.array([0.0, 0.0, 0.06])
            self._move({arm: (above, yaw, self.approach_open)}, 1.4, label)
            self._settle(arm, label)
            p, yaw = self._grasp_point(e)
            z = max(p[2] + 0.003, top + 0.006)
            self._move({arm: (np.array([p[0], p[1], z]), yaw, self.approach_open)}, 0.6, label, hesitate=attempt == 0)
            self._settle(arm, label)
            self._move({arm: (self.hands[arm].pos, yaw, 0.0)}, 0.25, label, hesitate=False)
            self._wait(6, label)
            held = self.sim.privileged_info()["held"][arm]
            if held >= 0 and held in self._end_piece_bodies(e, range(0, 4)):
                self._move({arm: (self.hands[arm].pos + np.array([0, 0, 0.08]), None, 0.0)}, 0.7, label, hesitate=False)
                return
            # missed the grasp: open, back up, retry
            self._retry(t0, Label.MISSED_GRASP)
            self._move({arm: (self.hands[arm].pos + np.array([0, 0, 0.05]), None, 1.0)}, 0.5, Label.REGRASP, hesitate=False)
            label = Label.RETRY_ATTEMPT
        self._give_up()

    def _fumble(self, arm: int) -> None:
        """Unrecoverable: the operator flings the end away and gives up."""
        h = self.hands[arm]
        out = h.pos + np.array([-0.05, 0.25 if arm == 0 else -0.25, 0.05])
        self._move({arm: (out, h.yaw, 0.0)}, 0.6, Label.UNRECOVERABLE, hesitate=False)
        self._move({arm: (out, h.yaw, 1.0)}, 0.2, Label.UNRECOVERABLE, hesitate=False)
        self._give_up()

    def _give_up(self) -> None:
        """The operator stops (the episode ends unsuccessful, labelled unrecoverable).

        The hands open, except when the end is threaded: an arm holding the
        lace keeps holding it (a given-up attempt never comes to rest as a
        threaded end nobody holds, whatever the env's success rule).
        """
        sim = self.sim
        threaded = self._info()["end_counts"][sim.target_end, sim.target_ring] == 1
        held = self._info()["held"]
        for a in range(2):
            if not (threaded and held[a] >= 0):
                self.hands[a].grip = 1.0
        self._wait(30, Label.UNRECOVERABLE)
        raise _Abort

    def _insert(self, arm: int, e: int, T: int) -> None:
        sim, g = self.sim, self.sim.geom
        info = self._info()
        c, n = info["ring_centres"][T], info["ring_normals"][T]
        yaw = float(np.arctan2(n[1], n[0]))  # gripper x along the inward axis
        s = 2.5 * g.lace_segment  # tip stick-out ahead of the pinch
        lift = 0.05
        # over the shoe, then down outside the eyelet
        mid = 0.5 * (self.hands[arm].pos + c - n * (0.015 + s))
        mid[2] = c[2] + 0.09
        self._move({arm: (mid, 0.5 * (self.hands[arm].yaw + yaw), 0.0)}, 1.2)
        self._maybe_drop(arm, e)
        pre = c - n * (0.015 + s)
        far = pre - n * 0.035
        # come down well outside the eyelet (the stiff end clears its top) ...
        self._move({arm: (far + np.array([0, 0, lift]), yaw, 0.0)}, 1.2)
        self._move({arm: (far, yaw, 0.0)}, 0.7)
        # ... then line up just outside it
        with self._precision(arm):
            self._push_through(arm, e, T, pre, yaw, c, n)

    def _push_through(self, arm: int, e: int, T: int, pre, yaw: float, c, n) -> None:
        """Line up just outside the eyelet and push the end through (with retries)."""
        # a coarse first line-up (off by ~lineup_error in the eyelet's plane); the corrections below cancel it
        side = np.cross(n, [0.0, 0.0, 1.0])
        side /= np.linalg.norm(side)
        e1, e2 = self._lineup_rng.normal(0.0, 1.0, 2) * self.noise.lineup_error
        self._move({arm: (pre + e1 * side + e2 * np.cross(side, n), yaw, 0.0)}, 0.6)
        label = Label.OPTIMAL
        servo = self.noise.lineup_servo
        for attempt in range(self.max_attempts):
            # close the loop on the observed tip: cancel its offset from the axis
            if servo:
                self._servo_lineup(arm, e, c, n, label)
            else:
                for _ in range(3):
                    self._wait(5, label)
                    h = self.hands[arm]
                    self._move({arm: (h.pos - 0.8 * self._tip_lateral(e, c, n), yaw, 0.0)}, 0.25, label, hesitate=False)
            # the random draw is made either way: a systematic first miss leaves the later draws as they were
            miss = self.noise.miss_prob > 0 and self.rng.uniform() < self.noise.miss_prob
            systematic = self.noise.miss_first_attempt and attempt == 0
            miss = miss or systematic
            aim = np.zeros(3)
            start = self.hands[arm].pos.copy()
            t0 = len(self._steps)
            if miss:
                # aimed off before the push, above or beside-and-above the ring
                # (the tip passes over its rim, clear of the neighbouring rings
                # and the shoe), so that the attempt really misses; straight above for the systematic one
                side = np.cross(n, [0.0, 0.0, 1.0])
                ang = 0.5 * np.pi if systematic else self.rng.uniform(0.25 * np.pi, 0.75 * np.pi)
                aim = self.noise.miss_offset * (np.cos(ang) * side + np.sin(ang) * np.array([0, 0, 1.0]))
                self._open_attempt = (t0, Label.MISSED_INSERTION)
                self._move({arm: (start + aim, yaw, 0.0)}, 0.3, Label.MISSED_INSERTION, hesitate=False)
            # the tip ends tip_past beyond the plane: short of the opposite row
            push = start + n * (0.015 + self.tip_past) + aim
            if servo and not miss:
                self._servo_push(arm, e, c, n, push, label)
            else:
                self._move({arm: (push, yaw, 0.0)}, 1.0, Label.MISSED_INSERTION if miss else label)
            self._wait(4, Label.MISSED_INSERTION if miss else label)
            if self._info()["end_counts"][e, T] == 1:
                # through, but the tip may have stopped short of where the
                # receiver takes it (against the lace lying inside): push on
                # by what is missing, lifting the tip over the obstacle
                past = self._tip_past(e, T)
                if past < self.take_at + 0.01:
                    h = self.hands[arm]
                    lift = np.array([0.0, 0.0, self.top_up_lift])
                    self._move({arm: (h.pos + n * (self.take_at + 0.015 - past) + lift, yaw, 0.0)}, 0.4, label, hesitate=False)
                    self._wait(3, label)
                    past = self._tip_past(e, T)
                # still stuck short (the end bent at the rim, too little of it
                # through to take): back off and push again, like a miss (the
                # last attempt goes on to the hand-over as it is)
                through = self._info()["end_counts"][e, T] == 1
                if through and (past >= self.take_at - 0.005 or attempt == self.max_attempts - 1):
                    if miss:
                        # aimed off, yet through (the offset is small): no failed attempt after all, so
                        # its steps are the attempt's own and no span is left open to the episode's end
                        for i in range(t0, len(self._labels)):
                            if self._labels[i] == Label.MISSED_INSERTION:
                                self._labels[i] = label
                        self._open_attempt = None
                    return
            # missed: back off along the axis and retry
            self._retry(t0, Label.MISSED_INSERTION)
            self._move({arm: (start - n * 0.03, yaw, 0.0)}, 0.8, Label.RETRY_BACKOFF, hesitate=False)
            self._move({arm: (start, yaw, 0.0)}, 0.5, Label.RETRY_BACKOFF, hesitate=False)
            self._maybe_regrasp(arm, e)
            label = Label.RETRY_ATTEMPT
        self._give_up()

    def _tip_lateral(self, e: int, c, n) -> np.ndarray:
        """The observed tip of end ``e``'s offset from the axis through ``c`` along ``n`` (world, m)."""
        d = self._end_points(e)[0] - c
        return d - n * (d @ n)

    def _servo_lineup(self, arm: int, e: int, c, n, label: Label, max_steps: int = 30) -> None:
        """Servo the pinch every step until the tip's sideways offset has stayed under ``servo_tol`` for 3
        steps (or ``max_steps``): the command moves by ``servo_gain`` of the offset it observes."""
        k, tol, calm = self.noise.servo_gain, self.noise.servo_tol, 0
        for _ in range(max_steps):
            lateral = self._tip_lateral(e, c, n)
            calm = calm + 1 if np.linalg.norm(lateral) < tol else 0
            if calm >= 3:
                return
            self.hands[arm].pos = self.hands[arm].pos - k * lateral
            self._emit(label)

    def _servo_push(self, arm: int, e: int, c, n, push, label: Label) -> None:
        """The push along the axis (the same smooth profile as a move) with the servo still cancelling the
        tip's sideways offset each step until the tip reaches the ring's plane (past it the ring guides it)."""
        speed = self.rng.uniform(*self.noise.speed_range)
        steps = max(int(round(self.tempo * 1.0 / POLICY_DT / speed)), 1)
        start = self.hands[arm].pos.copy()
        along = (np.asarray(push) - start) @ n
        side = np.zeros(3)  # the servo's accumulated sideways correction
        for i in range(1, steps + 1):
            s = i / steps
            s = s * s * (3 - 2 * s)
            if (self._end_points(e)[0] - c) @ n < 0:
                side = side - self.noise.servo_gain * self._tip_lateral(e, c, n)
            self.hands[arm].pos = start + s * along * n + side
            self._emit(label)

    def _tip_past(self, e: int, T: int) -> float:
        """How far (m) the tip of end ``e`` is past ring ``T``'s plane, inward (the shoe may have moved)."""
        info = self._info()
        return float((self._end_points(e)[0] - info["ring_centres"][T]) @ info["ring_normals"][T])

    def _maybe_drop(self, arm: int, e: int) -> None:
        if self.noise.drop_prob > 0 and self.rng.uniform() < self.noise.drop_prob:
            h = self.hands[arm]
            t0 = len(self._steps)
            self._open_attempt = (t0, Label.DROPPED)
            self._move({arm: (h.pos, h.yaw, 1.0)}, 0.2, Label.DROPPED, hesitate=False)
            self._wait(15, Label.DROPPED)
            self._retry(t0, Label.DROPPED)
            self._move({arm: (h.pos + np.array([0, 0, 0.04]), h.yaw, 1.0)}, 0.4, Label.REGRASP, hesitate=False)
            self._pick(arm, e, label=Label.RETRY_ATTEMPT)

    def _maybe_regrasp(self, arm: int, e: int) -> None:
        held = self._info()["held"][arm]
        if held < 0 or held not in self._end_piece_bodies(e, range(0, 4)):
            self._move({arm: (self.hands[arm].pos + np.array([0, 0, 0.04]), None, 1.0)}, 0.4, Label.REGRASP, hesitate=False)
            self._pick(arm, e, label=Label.RETRY_ATTEMPT)

    def _take_point(self, e: int, c: np.ndarray, n: np.ndarray, at: float | None = None) -> np.ndarray:
        """The point of the end ``at`` (default ``take_at``) past the eyelet plane (or its tip)."""
        at = self.take_at if at is None else at
        pts = self._end_points(e)
        dist = (pts - c) @ n
        for i in range(len(pts) - 1):
            if dist[i] >= at >= dist[i + 1]:
                t = (dist[i] - at) / (dist[i] - dist[i + 1])
                return pts[i] + t * (pts[i + 1] - pts[i])
        return pts[0]

    def _take(self, rec: int, e: int, T: int, label: Label, attempt: int = 0) -> bool:
        """One attempt of the receiver at taking the end past the target eyelet.

        A retry takes it a little farther out (``take_step`` per attempt), away
        from whatever stopped the jaws (the other gripper, a rim, the lace).
        """
        # both arms: the other one holds the end being taken
        with self._precision(rec, 1 - rec):
            return self._take_once(rec, e, T, label, attempt)

    def _take_once(self, rec: int, e: int, T: int, label: Label, attempt: int) -> bool:
        info = self._info()
        c, n = info["ring_centres"][T], info["ring_normals"][T]
        yaw = float(np.arctan2(n[1], n[0]))
        at = self.take_at + self.take_step * attempt
        target = self._take_point(e, c, n, at)
        self._move({rec: (target + np.array([0, 0, 0.06]), yaw, self.take_open)}, 1.3, label)
        for dz in (0.02, 0.002):  # descend in two stages, re-aiming at the lace
            target = self._take_point(e, c, n, at)
            self._move({rec: (target + np.array([0, 0, dz]), yaw, self.take_open)}, 0.35, label, hesitate=False)
        self._settle(rec, label)
        self._move({rec: (self.hands[rec].pos, yaw, 0.0)}, 0.25, label, hesitate=False)
        self._wait(4, label)
        held = self._info()["held"][rec]
        # the end itself (its last five bodies, what the env's hand-over test
        # counts), not another part of the lace lying under the jaws
        return bool(held >= 0 and held in self._end_piece_bodies(e, range(0, 5)))

    def _let_go(self, arm: int, label: Label) -> None:
        """Open and lift clear (a missed or a failed grasp)."""
        self._move({arm: (self.hands[arm].pos + np.array([0, 0, 0.05]), None, 1.0)}, 0.5, label, hesitate=False)

    def _receive(self, rec: int, ins: int, e: int, T: int) -> None:
        label = Label.OPTIMAL
        for attempt in range(self.max_attempts):
            t0 = len(self._steps)
            if self._take(rec, e, T, label, attempt):
                break
            self._retry(t0, Label.MISSED_GRASP)
            self._let_go(rec, Label.REGRASP)
            label = Label.RETRY_ATTEMPT
        else:
            self._give_up()
        # the inserter lets go and retreats
        n = self._info()["ring_normals"][T]
        h = self.hands[ins]
        self._move({ins: (h.pos, h.yaw, 1.0)}, 0.3, Label.OPTIMAL, hesitate=False)
        self._move({ins: (h.pos + np.array([0, 0, 0.08]) - n * 0.03, h.yaw, 1.0)}, 0.8, Label.OPTIMAL, hesitate=False)

    def _pull(self, rec: int, T: int, label: Label) -> None:
        """Pull the held end up, then inward and up, until the lace is tight.

        Closed-loop on the env's own slack measure (the arc test of "pulled
        tight"): one 2 cm increment at a time, on until the test holds and the
        lace has stopped shortening, at most ``pull_moves`` increments. A pull
        that drags the shoe along (``pull_drag``) without the lace getting any
        shorter is stopped early: the lace is caught (a loop over the
        receiver's fingers, or lace drawn through the lower eyelet instead).
        """
        sim = self.sim
        info = self._info()
        n = info["ring_normals"][T]
        shoe0 = sim.shoe_pose()[0][:2]
        h = self.hands[rec]
        # up first (the tip must clear the opposite row), then inward and up
        self._move({rec: (h.pos + np.array([0, 0, 0.05]), h.yaw, 0.0)}, 0.6, label)
        start = h.pos.copy()
        s = self._info()["slack"]
        slack = [] if s is None else [s]
        for k in range(1, self.pull_moves + 1):
            goal = start + n * 0.02 * k + np.array([0, 0, 0.01 * k])
            self._move({rec: (goal, h.yaw, 0.0)}, 0.35, label, hesitate=False)
            s = self._info()["slack"]
            if s is None:  # the end came out of an eyelet: no use pulling on
                return
            slack.append(s)
            stalled = len(slack) >= 3 and slack[-3] - s < 2 * self.pull_progress
            dragged = np.linalg.norm(sim.shoe_pose()[0][:2] - shoe0) > self.pull_drag
            if stalled and (sim.stages[3] or dragged):
                return

    def _pull_and_put_down(self, rec: int, ins: int, e: int, T: int) -> None:
        sim = self.sim
        puller, label = rec, Label.OPTIMAL
        for attempt in range(self.max_pull_attempts):
            t0 = len(self._steps)
            with self._precision(0, 1):  # a pull that wanders leaves the lace loose
                self._pull(puller, T, label)
            if sim.stages[3]:
                break
            # the lace did not come tight: the other (free) arm takes the end
            # just past the eyelet, the puller lets go, and the new one pulls
            # (the retry; letting go first would drop the tension gained)
            self._retry(t0, Label.LOOSE_PULL)
            label, other = Label.RETRY_ATTEMPT, 1 - puller
            for k in range(self.max_attempts):
                t1 = len(self._steps)
                if self._take(other, e, T, label, k):
                    break
                self._retry(t1, Label.MISSED_GRASP)
                self._let_go(other, Label.REGRASP)
            else:
                self._give_up()
            self._let_go(puller, label)
            puller = other
        else:
            # never tight: the operator stops, holding the lace (no put-down)
            self._give_up()
        self._wait(5)
        # put down: onto the shoe top or the table, then let go and lift
        g = sim.geom
        h = self.hands[puller]
        down = h.pos + self._info()["ring_normals"][T] * 0.03
        down[2] = g.table_top + g.upper_top + 0.012
        self._move({puller: (down, h.yaw, 0.0)}, 1.0)
        self._move({puller: (down, h.yaw, 1.0)}, 0.3, hesitate=False)
        self._move({puller: (down + np.array([0, 0, 0.08]), h.yaw, 1.0)}, 0.8, hesitate=False)


def collect_episode(
    env: ShoeLacingEnv,
    *,
    seed: int,
    noise: TeleopNoise | None = None,
    options: dict | None = None,
) -> tuple[TensorDict, dict]:
    """One teleoperated episode (TED TensorDict ``[T]`` + metadata).

    Examples:
        >>> from bytemini.torchrl_env import ShoeLacingEnv
        >>> from bytemini.teleop import TeleopNoise, collect_episode
        >>> td, meta = collect_episode(ShoeLacingEnv(), seed=0, noise=TeleopNoise.clean())
        >>> td["suboptimal_label"].shape[-1], "retry_keyframes" in meta
        (1, True)
    """
    op = ScriptedTeleoperator(noise=noise or TeleopNoise(), seed=seed)
    td, meta = op.run(env, seed=seed, options=options)
    meta["seed"] = seed
    return td, meta
