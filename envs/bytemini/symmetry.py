"""The ByteMini-v2 mirror symmetry (reflection through the robot's sagittal plane).

The robot, the table, the shoe and the lace are all built mirror-symmetric
(:mod:`bytemini.robot`, :mod:`bytemini.scene`), so mirroring is an exact
signed permutation of every vector:

* ``M = diag(1, -1, 1)`` on positions and velocities (base frame or world);
* rotation vectors and angular velocities (pseudo-vectors): ``(-x, y, -z)``;
  quaternions ``(w, x, y, z) -> (w, -x, y, -z)``; yaw angles flip sign;
* left and right arm blocks swap with *equal* joint angles (the left arm's
  hinge axes are the pseudo-vector mirrors of the right arm's);
* the lace reverses (left tip <-> right tip), the eyelet rows swap, the jaws
  ``finger_pos`` of one gripper map to ``finger_neg`` of the other;
* cameras ``left_wrist`` <-> ``right_wrist`` swap after a horizontal flip,
  ``head`` flips in place; instruction words ``left`` <-> ``right`` swap.

:func:`make_symmetry` publishes this as a :class:`torchrl_grrl.data.symmetry.Symmetry`
for the library's mirror augmentation; :class:`PhysicsMirror` mirrors a full
simulator state (qpos, qvel, welds, controller, task) for the mirror test.
"""
from __future__ import annotations

import numpy as np
from torchrl_grrl.data.symmetry import SignedPermutation, Symmetry

from .robot import SIDES
from .scene import SceneGeometry
from .task import STAGE_NAMES, STATE_DIM, ShoeLacingSim

__all__ = [
    "make_symmetry",
    "state_permutation",
    "action_permutation",
    "privileged_permutation",
    "PhysicsMirror",
]

_POS = (1.0, -1.0, 1.0)  # polar vectors
_ROT = (-1.0, 1.0, -1.0)  # pseudo-vectors (rotation vectors, angular velocities)
_QUAT = (1.0, -1.0, 1.0, -1.0)


class _Builder:
    """Collects ``out[i] = sign * x[src]`` entries."""

    def __init__(self, n: int):
        self.index = [-1] * n
        self.sign = [0.0] * n

    def put(self, dst: int, src: int, signs) -> None:
        for k, s in enumerate(signs):
            self.index[dst + k] = src + k
            self.sign[dst + k] = float(s)

    def pair(self, a: int, b: int, signs) -> None:
        self.put(a, b, signs)
        self.put(b, a, signs)

    def build(self) -> SignedPermutation:
        missing = [i for i, j in enumerate(self.index) if j < 0]
        if missing:
            raise RuntimeError(f"mirror map leaves entries {missing} unassigned")
        return SignedPermutation(tuple(self.index), tuple(self.sign))


def state_permutation() -> SignedPermutation:
    """Mirror of ``("observation", "state")`` (layout in :mod:`bytemini.task`)."""
    b = _Builder(STATE_DIM)
    b.put(0, 0, (1.0, -1.0, -1.0))  # odometry x, y, yaw
    b.put(3, 3, (1.0, -1.0, -1.0))  # vx, vy, wz
    arm = (1.0,) * 14 + _POS + _ROT + (1.0,)
    b.pair(6, 27, arm)
    return b.build()


def action_permutation() -> SignedPermutation:
    """Mirror of ``"action"``: arm blocks swap, base ``(vx, -vy, -wz)``."""
    b = _Builder(17)
    b.pair(0, 7, _POS + _ROT + (1.0,))
    b.put(14, 14, (1.0, -1.0, -1.0))
    return b.build()


def privileged_permutation(geometry: SceneGeometry | None = None) -> SignedPermutation:
    """Mirror of ``("observation", "privileged")`` for a scene geometry."""
    g = geometry or SceneGeometry()
    K = g.num_lace_bodies + 1
    ne = g.num_eyelets
    R = 2 * ne
    n = 3 * K + 3 * R + 6 + 4 + 2 * R + 2 + R + len(STAGE_NAMES)
    b = _Builder(n)
    i = 0
    for k in range(K):  # lace keypoints reverse
        b.put(i + 3 * k, i + 3 * (K - 1 - k), _POS)
    i += 3 * K
    ring = lambda r: (r + ne) % R  # noqa: E731  row swap
    for r in range(R):
        b.put(i + 3 * r, i + 3 * ring(r), _POS)
    i += 3 * R
    b.put(i, i, _POS)
    b.put(i + 3, i + 3, _ROT)
    i += 6
    b.pair(i, i + 2, (1.0, -1.0))  # (holding, held position along the lace)
    i += 4
    for e in range(2):
        for r in range(R):
            b.put(i + e * R + r, i + (1 - e) * R + ring(r), (1.0,))
    i += 2 * R
    b.pair(i, i + 1, (1.0,))
    i += 2
    for r in range(R):
        b.put(i + r, i + ring(r), (1.0,))
    i += R
    b.put(i, i, (1.0,) * len(STAGE_NAMES))
    return b.build()


def make_symmetry(geometry: SceneGeometry | None = None) -> Symmetry:
    """The robot's :class:`~torchrl_grrl.data.symmetry.Symmetry`.

    Examples:
        >>> from bytemini.symmetry import make_symmetry
        >>> sym = make_symmetry()
        >>> sym.mirror_text("thread the left end of the lace through the third eyelet on the right")
        'thread the right end of the lace through the third eyelet on the left'
        >>> sym.camera_partner("left_wrist")
        'right_wrist'
    """
    return Symmetry(
        vectors={
            ("observation", "state"): state_permutation(),
            ("observation", "privileged"): privileged_permutation(geometry),
            "action": action_permutation(),
        },
        camera_pairs=(("left_wrist", "right_wrist"),),
        word_pairs=(("left", "right"),),
    )


def _partner_joint(name: str) -> str:
    for a, b in (("left_", "right_"), ("right_", "left_")):
        if name.startswith(a):
            rest = name[len(a) :]
            if rest.startswith("finger_pos"):
                return b + "finger_neg"
            if rest.startswith("finger_neg"):
                return b + "finger_pos"
            return b + rest
    if name.startswith("lace_l"):
        return "lace_r" + name[6:]
    if name.startswith("lace_r"):
        return "lace_l" + name[6:]
    return name


class PhysicsMirror:
    """Mirrors complete simulator states of one compiled model.

    Args:
        sim (ShoeLacingSim): a simulator whose current model is mirrored.

    Examples:
        >>> from bytemini.task import ShoeLacingSim
        >>> from bytemini.symmetry import PhysicsMirror
        >>> sim = ShoeLacingSim(seed=0)
        >>> _ = sim.reset()
        >>> mirror = PhysicsMirror(sim)
        >>> s = sim.get_state()
        >>> bool(np.allclose(mirror(mirror(s))["qpos"], s["qpos"]))
        True
    """

    def __init__(self, sim: ShoeLacingSim):
        import mujoco

        m = sim.model
        self.nb = sim.m.nb
        qi = _Builder(m.nq)
        vi = _Builder(m.nv)
        for j in range(m.njnt):
            name = m.joint(j).name
            p = m.joint(_partner_joint(name)).id
            qa, qb = m.jnt_qposadr[j], m.jnt_qposadr[p]
            va, vb = m.jnt_dofadr[j], m.jnt_dofadr[p]
            t = m.jnt_type[j]
            if t == mujoco.mjtJoint.mjJNT_FREE:
                qi.put(qa, qb, _POS + _QUAT)
                vi.put(va, vb, _POS + _ROT)
            elif t == mujoco.mjtJoint.mjJNT_BALL:
                qi.put(qa, qb, _QUAT)
                vi.put(va, vb, _ROT)
            else:
                s = -1.0 if name in ("base_y", "base_yaw") else 1.0
                qi.put(qa, qb, (s,))
                vi.put(va, vb, (s,))
        self.qpos = qi.build()
        self.qvel = vi.build()
        ci = _Builder(m.nu)
        for a in range(m.nu):
            name = m.actuator(a).name
            if name in ("base_vx", "base_vy", "base_wz"):
                ci.put(a, a, (1.0 if name == "base_vx" else -1.0,))
            else:
                ci.put(a, m.actuator(_partner_joint(name)).id, (1.0,))
        self.ctrl = ci.build()
        # welds: grasp_{side}_{body} <-> grasp_{other}_{mirror body}
        weld = sim.m.weld
        self.eq_index = np.empty(m.neq, dtype=int)
        for a in range(2):
            for j in range(self.nb):
                self.eq_index[weld[a, j]] = weld[1 - a, self.nb - 1 - j]
            # grasp_{side}_shoe <-> grasp_{other}_shoe
            self.eq_index[sim.m.shoe_weld[a]] = sim.m.shoe_weld[1 - a]

    @staticmethod
    def _np(perm: SignedPermutation, x: np.ndarray) -> np.ndarray:
        return np.asarray(perm.sign) * np.asarray(x)[list(perm.index)]

    def __call__(self, state: dict) -> dict:
        """Mirror a :meth:`ShoeLacingSim.get_state` dictionary."""
        M = np.diag(_POS)
        out = dict(state)
        out["qpos"] = self._np(self.qpos, state["qpos"])
        out["qvel"] = self._np(self.qvel, state["qvel"])
        out["qacc_warmstart"] = self._np(self.qvel, state["qacc_warmstart"])
        out["ctrl"] = self._np(self.ctrl, state["ctrl"])
        out["act"] = np.asarray(state["act"]).copy()
        eq_data = np.asarray(state["eq_data"])[self.eq_index].copy()
        eq_data[:, 0:3] *= _POS  # anchor
        eq_data[:, 3:6] *= _POS  # relative position
        eq_data[:, 6:10] *= _QUAT  # relative rotation
        out["eq_data"] = eq_data
        out["eq_active"] = np.asarray(state["eq_active"])[self.eq_index].copy()
        held = np.asarray(state["held"])[::-1].copy()
        out["held"] = np.where(held >= 0, self.nb - 1 - held, -1)
        out["held_shoe"] = list(state.get("held_shoe", (False, False)))[::-1]
        out["grip_cmd"] = np.asarray(state["grip_cmd"])[::-1].copy()
        out["target_pos"] = np.asarray(state["target_pos"])[::-1] * _POS
        out["target_R"] = M @ np.asarray(state["target_R"])[::-1] @ M
        lay = dict(state["layout"])
        x, y, yaw = lay["shoe_pose"]
        lay["shoe_pose"] = (x, -y, -yaw)
        lay["lace_curvature"] = tuple(lay["lace_curvature"])[::-1]
        lay["target_end"] = SIDES[1 - SIDES.index(lay["target_end"])]
        if lay.get("crossed_ends") is not None:  # the other end lies on top
            lay["crossed_ends"] = SIDES[1 - SIDES.index(lay["crossed_ends"])]
        out["layout"] = lay
        out["picker"] = 1 - state["picker"] if state["picker"] >= 0 else -1
        if "laced_total" in state:  # oriented counts flip sign, rows swap
            lt = state["laced_total"]
            out["laced_total"] = (-lt[1], -lt[0])
        return out

