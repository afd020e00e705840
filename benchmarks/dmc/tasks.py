"""The dm-control suite tasks of the benchmark: success predicate, scripted expert, fumble, mirror map.

Every task is a stock ``dm_control.suite`` environment (state observations, flattened in the
suite's key order) with the paper's setting put on top: an episode ends at the first step where the
task's *success predicate* holds (sparse reward 1 there, terminal) or at ``max_steps`` (a failure).
The predicates are the suite's own sparse criteria, made Markov where the suite rewards a pose
rather than an event (cartpole: upright and centred *and nearly still*).

Each task also has

* a deterministic closed-form **expert** reading the physics state (PD / IK / LQR controllers;
  no learning), which the demonstrator of :mod:`benchmarks.dmc.demos` perturbs;
* an **aimed-off attempt**: the expert aimed at a wrong goal (a false target, a wrong push), the
  teleoperator's failed attempt that is then retried;
* where the task has a left-right symmetry, the library's
  :class:`~torchrl_grrl.data.symmetry.Symmetry` over the flattened observation and the action, and
  the same reflection on the simulator's state (``mirror_physics``), which the tests use to check
  that the map is a symmetry of the dynamics.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Callable

import numpy as np

os.environ.setdefault("MUJOCO_GL", "disable")  # no rendering: keep glfw from probing for a display

from torchrl_grrl.data.symmetry import SignedPermutation, Symmetry

__all__ = ["TaskSpec", "TASKS", "make_env", "reseed_env", "flat_obs", "symmetry", "mirror_physics"]

STATE = ("observation", "state")
LAST_ACTION = ("observation", "last_action")


@dataclass(frozen=True)
class TaskSpec:
    """What the benchmark knows about one suite task.

    Attributes:
        name: ``domain-task`` as the CLI spells it.
        domain, task: the ``dm_control.suite.load`` arguments.
        max_steps: episode limit (control steps; shorter than the suite's 1000 where the expert
            needs far fewer).
        gamma: discount of the progress critics (long tasks get a longer horizon).
        instruction: the per-trajectory language instruction stored in the dataset.
        success: ``physics -> bool``, the terminal success predicate.
        typical_steps: about how long the clean expert takes (aimed-off attempts start in its
            first 70%).
        fumble_steps: ``(low, high)`` length of an aimed-off attempt.
        pause_max: longest pause of the demonstrator (steps).
        expert: ``(physics, aim, rng) -> action``; ``aim`` is ``None`` (the true goal) or what
            ``aim_off`` drew.
        aim_off: ``(physics, rng) -> aim``, a wrong goal for an aimed-off attempt.
        obs_signs / obs_perm, action_signs: the mirror map (``None``: no published mirror).
        mirror_qpos: ``(qpos, qvel, physics) -> None``, the same reflection on the simulator state
            (in place), including any task state outside ``qpos`` (the reacher's target).
    """

    name: str
    domain: str
    task: str
    max_steps: int
    gamma: float
    instruction: str
    success: Callable
    expert: Callable
    aim_off: Callable
    obs_signs: tuple | None = None
    action_signs: tuple | None = None
    mirror_state: Callable | None = None
    typical_steps: int = 100
    fumble_steps: tuple = (10, 30)
    pause_max: int = 12

    @property
    def has_mirror(self) -> bool:
        return self.obs_signs is not None


# ----------------------------------------------------------------------------------------- point mass
def _pm_success(physics) -> bool:
    return float(physics.mass_to_target_dist()) < float(physics.named.model.geom_size["target", 0])


def _pm_expert(physics, aim, rng):
    goal = np.zeros(2) if aim is None else aim
    pos = physics.named.data.qpos[["root_x", "root_y"]]
    vel = physics.named.data.qvel[["root_x", "root_y"]]
    # a critically-damped-ish PD on the tendon forces (gear 0.1, mass 0.3, joint damping 1)
    return np.clip(40.0 * (goal - pos) - 4.0 * vel, -1.0, 1.0)


def _pm_hard_expert(physics, aim, rng):
    # point_mass-hard draws random actuator directions per episode (the tendons' coefficients):
    # the PD's joint force f = gear * W^T u is inverted for u
    f = _pm_expert(physics, aim, rng)
    W = np.asarray(physics.model.wrap_prm[:4], dtype=np.float64).reshape(2, 2)
    return np.clip(np.linalg.solve(W.T, f), -1.0, 1.0)


def _pm_aim_off(physics, rng):
    ang = rng.uniform(0, 2 * math.pi)
    return rng.uniform(0.08, 0.16) * np.array([math.cos(ang), math.sin(ang)])


def _pm_mirror(physics):
    physics.named.data.qpos["root_x"] *= -1
    physics.named.data.qvel["root_x"] *= -1


# -------------------------------------------------------------------------------------------- reacher
_L1, _L2 = 0.12, 0.12  # shoulder -> wrist, wrist -> finger (reacher.xml)


def _reacher_success(physics) -> bool:
    # the suite's sparse criterion (finger within the target) *and* the arm nearly still: a touch
    # in passing is not a success, so episodes last long enough for retries
    radii = physics.named.model.geom_size[["target", "finger"], 0].sum()
    still = float(np.abs(physics.named.data.qvel[["shoulder", "wrist"]]).max()) < 0.5
    return float(physics.finger_to_target_dist()) <= float(radii) and still


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def _reacher_expert(physics, aim, rng):
    goal = physics.named.model.geom_pos["target", ["x", "y"]].copy() if aim is None else aim
    q = physics.named.data.qpos[["shoulder", "wrist"]].copy()
    qd = physics.named.data.qvel[["shoulder", "wrist"]].copy()
    r = float(np.clip(np.linalg.norm(goal), 1e-3, _L1 + _L2 - 1e-4))
    c2 = np.clip((r * r - _L1 ** 2 - _L2 ** 2) / (2 * _L1 * _L2), -1.0, 1.0)
    best = None
    for s in (1.0, -1.0):  # the elbow branch nearer the current wrist angle
        t2 = s * math.acos(c2)
        t1 = math.atan2(goal[1], goal[0]) - math.atan2(_L2 * math.sin(t2), _L1 + _L2 * math.cos(t2))
        err = np.array([_wrap(t1 - q[0]), t2 - q[1]])
        if best is None or abs(t2 - q[1]) < abs(best[1] - q[1]):
            best = (err, t2)
    err = best[0]
    return np.clip(np.array([6.0, 4.0]) * err - np.array([0.6, 0.4]) * qd, -1.0, 1.0)


def _reacher_aim_off(physics, rng):
    goal = physics.named.model.geom_pos["target", ["x", "y"]].copy()
    ang = rng.choice([-1.0, 1.0]) * rng.uniform(math.radians(60), math.radians(120))
    c, s = math.cos(ang), math.sin(ang)
    return np.array([c * goal[0] - s * goal[1], s * goal[0] + c * goal[1]])


def _reacher_mirror(physics):
    # reflection through the x axis: both joint angles and the target's y change sign
    physics.named.data.qpos[["shoulder", "wrist"]] *= -1
    physics.named.data.qvel[["shoulder", "wrist"]] *= -1
    physics.named.model.geom_pos["target", "y"] *= -1


# ------------------------------------------------------------------------------------------- cartpole
def _cp_success(physics) -> bool:
    x, theta = physics.named.data.qpos["slider"][0], physics.named.data.qpos["hinge_1"][0]
    xd, thetad = physics.named.data.qvel["slider"][0], physics.named.data.qvel["hinge_1"][0]
    return bool(abs(x) < 0.25 and math.cos(theta) > 0.995 and abs(thetad) < 1.0 and abs(xd) < 1.0)


_CP_LQR = {}
_CP_PUMP = [25.0, 1.0, 1.0, 0.3]  # energy gain, its clip, cart centring on x and x velocity


def _cp_gain(physics):
    """LQR gain of the balance controller, from the simulator's own linearisation at the top."""
    key = id(physics.model.ptr) if hasattr(physics.model, "ptr") else 0
    if key in _CP_LQR:
        return _CP_LQR[key]
    import mujoco
    import scipy.linalg

    m, d = physics.model.ptr, mujoco.MjData(physics.model.ptr)
    d.qpos[:] = 0
    d.qvel[:] = 0
    d.ctrl[:] = 0
    mujoco.mj_forward(m, d)
    nx = 2 * m.nv
    A = np.zeros((nx, nx))
    B = np.zeros((nx, m.nu))
    saved = m.opt.integrator
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER  # finite differences need a one-stage integrator
    try:
        mujoco.mjd_transitionFD(m, d, 1e-6, True, A, B, None, None)
    finally:
        m.opt.integrator = saved
    Q = np.diag([5.0, 20.0, 1.0, 1.0])
    R = np.diag([0.5])
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    _CP_LQR[key] = K
    return K


def _cp_expert(physics, aim, rng):
    x, theta = physics.named.data.qpos["slider"][0], _wrap(physics.named.data.qpos["hinge_1"][0])
    xd, thetad = physics.named.data.qvel["slider"][0], physics.named.data.qvel["hinge_1"][0]
    if aim is not None:  # an aimed-off swing: a push the wrong way
        return np.array([aim])
    if math.cos(theta) > 0.85:  # balance (LQR on the physics step, 10 ms)
        K = _cp_gain(physics)
        u = -K @ np.array([x, theta, xd, thetad])
        return np.clip(u, -1.0, 1.0)
    # energy pumping towards the upright energy, with a weak pull back to the rail's centre
    lc, g, mass = 0.5, 9.81, 0.1
    inertia = mass * 1.0 / 3.0
    energy = 0.5 * inertia * thetad ** 2 + mass * g * lc * (math.cos(theta) - 1.0)
    u = -_CP_PUMP[0] * (0.0 - energy) * np.sign(thetad * math.cos(theta) + 1e-9)
    u = float(np.clip(u, -_CP_PUMP[1], _CP_PUMP[1])) - _CP_PUMP[2] * x - _CP_PUMP[3] * xd
    return np.clip(np.array([u]), -1.0, 1.0)


def _cp_aim_off(physics, rng):
    return float(rng.choice([-1.0, 1.0]) * rng.uniform(0.4, 0.9))


def _cp_mirror(physics):
    physics.named.data.qpos[["slider", "hinge_1"]] *= -1
    physics.named.data.qvel[["slider", "hinge_1"]] *= -1


TASKS: dict[str, TaskSpec] = {
    "point_mass-easy": TaskSpec(
        "point_mass-easy", "point_mass", "easy", max_steps=400, gamma=0.99,
        instruction="move the point mass onto the target",
        success=_pm_success, expert=_pm_expert, aim_off=_pm_aim_off, typical_steps=120, fumble_steps=(25, 50),
        # obs [x, y, vx, vy]; action [t1 (x), t2 (y)]: reflect x
        obs_signs=(-1, 1, -1, 1), action_signs=(-1, 1), mirror_state=_pm_mirror),
    # hidden random actuator directions per episode: a reflection of the observation is not a
    # symmetry of the dynamics, so the task publishes no mirror map
    "point_mass-hard": TaskSpec(
        "point_mass-hard", "point_mass", "hard", max_steps=400, gamma=0.99,
        instruction="move the point mass onto the target",
        success=_pm_success, expert=_pm_hard_expert, aim_off=_pm_aim_off, typical_steps=120, fumble_steps=(25, 50)),
    "reacher-easy": TaskSpec(
        "reacher-easy", "reacher", "easy", max_steps=200, gamma=0.99,
        instruction="touch the target with the finger",
        success=_reacher_success, expert=_reacher_expert, aim_off=_reacher_aim_off, typical_steps=30,
        fumble_steps=(8, 20),
        # obs [shoulder, wrist, to_target x, y, shoulder vel, wrist vel]: reflect through the x axis
        obs_signs=(-1, -1, 1, -1, -1, -1), action_signs=(-1, -1), mirror_state=_reacher_mirror),
    "cartpole-swingup_sparse": TaskSpec(
        "cartpole-swingup_sparse", "cartpole", "swingup_sparse", max_steps=400, gamma=0.995,
        instruction="swing the pole up and hold it still",
        success=_cp_success, expert=_cp_expert, aim_off=_cp_aim_off, pause_max=4, typical_steps=180,
        fumble_steps=(15, 40),
        # obs [x, cos, sin, x vel, theta vel]; action [force]: x, theta, a negate
        obs_signs=(-1, 1, -1, -1, -1), action_signs=(-1,), mirror_state=_cp_mirror),
    "reacher-hard": TaskSpec(
        "reacher-hard", "reacher", "hard", max_steps=200, gamma=0.99,
        instruction="touch the small target with the finger",
        success=_reacher_success, expert=_reacher_expert, aim_off=_reacher_aim_off, typical_steps=30,
        fumble_steps=(8, 20),
        obs_signs=(-1, -1, 1, -1, -1, -1), action_signs=(-1, -1), mirror_state=_reacher_mirror),
}


def _reward_not_computed(physics) -> float:
    return float("nan")


def make_env(spec: TaskSpec, seed: int):
    """The stock suite env (its own time limit is longer than ``max_steps``, which the callers apply).

    The suite's own reward is not computed (every ``TimeStep.reward`` is NaN): the benchmark's reward
    is its sparse success predicate, and the suite's shaped tolerance reward costs 57-80% of a
    point-mass or reacher step (measured: 155 -> 36 us per point_mass-easy step)."""
    from dm_control import suite

    env = suite.load(spec.domain, spec.task, task_kwargs={"random": int(seed)})
    env.task.get_reward = _reward_not_computed  # this instance only
    return env


def reseed_env(env, seed: int):
    """``env`` (a :func:`make_env` env of the same task) made to run as ``make_env(spec, seed)`` would.

    ``suite.load`` parses and compiles the model (~0.1 s, the cost of a 20-episode evaluation's
    setup many times over); a suite task draws everything an episode depends on from its
    ``RandomState`` at ``reset()`` (which also resets the simulator's data and overwrites the model
    fields the task randomises), so a fresh ``RandomState(seed)`` replays the fresh env. dm-control
    has no public setter: the task's ``_random`` is replaced (the tests compare with fresh loads).
    """
    if not isinstance(getattr(env.task, "_random", None), np.random.RandomState):
        raise TypeError(f"{type(env.task).__name__} keeps no RandomState in _random; use make_env")
    env.task._random = np.random.RandomState(int(seed))
    return env


def flat_obs(observation) -> np.ndarray:
    """The suite's observation dict flattened in its key order (float32)."""
    return np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in observation.values()]).astype(np.float32)


def symmetry(spec: TaskSpec) -> Symmetry:
    """The task's mirror map as the library's :class:`Symmetry` (state, last action, action)."""
    if not spec.has_mirror:
        raise ValueError(f"task {spec.name!r} has no mirror map")
    obs = SignedPermutation(tuple(range(len(spec.obs_signs))), spec.obs_signs)
    act = SignedPermutation(tuple(range(len(spec.action_signs))), spec.action_signs)
    return Symmetry(vectors={STATE: obs, LAST_ACTION: act, "action": act})


def mirror_physics(spec: TaskSpec, physics) -> None:
    """Reflect the simulator's state in place (and ``mj_forward`` so observations follow)."""
    if spec.mirror_state is None:
        raise ValueError(f"task {spec.name!r} has no mirror map")
    spec.mirror_state(physics)
    physics.forward()
