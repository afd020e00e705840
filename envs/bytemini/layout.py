"""Episode layouts: sampling them, and laying the lace out for one.

:func:`sample_layout` draws the randomised layout (shoe pose, size and colour,
lace curvature, instruction, crossed ends, a shoe out of reach or turned
across); :func:`lay_lace` sets the lace joints so that the lace runs through
the two lower eyelets and lies on the table beside the shoe (plain, or with
the ends crossed in front of the toe), and :func:`check_laid_lace` refuses a
lace laid into the shoe.
"""
from __future__ import annotations

import mujoco
import numpy as np

from .robot import SIDES
from .scene import SHOE_COLOURS, SHOE_SCALES, SceneGeometry

__all__ = ["sample_layout", "shoe_out_of_reach", "lay_lace", "check_laid_lace", "FAR_SHOE_X", "TURNED_SHOE_YAW",
           "LAID_LACE_TOLERANCE"]

#: a shoe farther out than this (world x, m) is out of the base's reach:
#: the table edge stops the base at ``table_x[0]`` (0.36 m), which leaves
#: such a shoe over 0.44 m ahead of it
FAR_SHOE_X = 0.80
#: a shoe turned by more than this (rad) lies across the table: facing it
#: would take a base turned by as much, which the table edge leaves no room for
TURNED_SHOE_YAW = 0.95
#: deepest a freshly laid lace may reach into the shoe (m); the settling
#: run must not have to push it out (how hard it pushes is the solver's)
LAID_LACE_TOLERANCE = 5e-4


def shoe_out_of_reach(layout: dict) -> bool:
    """Does ``layout``'s shoe need moving by the robot (far away or turned across)?

    Such episodes (drawn only at difficulty > 0) get
    ``TaskConfig.shoe_move_steps`` more policy steps.
    """
    x, _, yaw = layout["shoe_pose"]
    return bool(x > FAR_SHOE_X or abs(yaw) > TURNED_SHOE_YAW)


def sample_layout(config, rng: np.random.Generator, extra_rng: np.random.Generator,
                  shoe_rng: np.random.Generator) -> dict:
    """Draw a randomised episode layout (see :class:`bytemini.task.TaskConfig`).

    ``rng`` draws the layout proper; ``extra_rng`` the crossed ends and
    ``shoe_rng`` a shoe out of reach or turned across (streams of their own,
    added later: the layouts drawn from ``rng`` stay what they were).
    """
    r, dif = rng, float(config.difficulty)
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
        "target_end": str(r.choice(config.target_ends)),
        "target_eyelet": int(r.choice(config.target_eyelets)),
        # crossed ends: None, or the end lying on top where they cross
        "crossed_ends": None,
    }
    if dif > 0:  # never drawn at difficulty 0 (repeatable layouts)
        x = extra_rng
        if x.uniform() < 0.25 * dif:
            layout["crossed_ends"] = str(x.choice(SIDES))
        # a shoe the base cannot face: out of its reach, or turned across
        # (farther out, so that the lace ends stay on the table)
        z = shoe_rng
        u = z.uniform()
        if u < 0.1 * dif:
            layout["crossed_ends"] = None  # laid plain (crossed, the ends would lie off the table)
            if u < 0.05 * dif:
                layout["shoe_pose"] = (float(z.uniform(0.84, 0.90)), float(sy), float(syaw))
            else:
                yaw = float(z.choice([-1.0, 1.0]) * z.uniform(1.1, 1.5))
                layout["shoe_pose"] = (float(z.uniform(0.62, 0.68)), float(sy), yaw)
    return layout


def rotz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def quat_from_mat(R: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R).reshape(9))
    return q


def min_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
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


def _lace_exit(g: SceneGeometry, scale: float):
    """The start of either half's polyline (shoe frame, +y side): from the shoe midline out through
    the lower eyelet and down its outer side to just above the table. Returns ``(points, x0, y_down,
    r, rho)`` for the caller to continue from."""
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


def _lace_path(g: SceneGeometry, scale: float, kappa: float, sgn: float) -> np.ndarray:
    """Dense polyline (shoe frame) of one half, from the shoe midline outward."""
    pts, x0, yd, r, rho = _lace_exit(g, scale)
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


def _chain_points(L: float, path: np.ndarray, start: np.ndarray, n: int) -> np.ndarray:
    """``n`` points along ``path``, consecutive ones exactly a segment apart."""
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


def _crossed_lace_path(g: SceneGeometry, scale: float, sgn: float, on_top: bool) -> np.ndarray:
    """Dense polyline (shoe frame) of one half whose end crosses the other end.

    The half leaves its lower eyelet and drops to the table as usual, runs
    toward the toe beside the sole, and only once past the sole's front
    turns across the shoe's midline at 60 degrees (the mirrored half
    crosses it there: an X). Laid so by construction: every point of the
    chain is clear of the shoe (a lace laid into the sole is pushed out by
    the solver, and how far is the solver's choice: MuJoCo 4.1 threw the
    shoe). Both halves lie on the table; the end on top rises over the
    other only where they cross. :func:`check_laid_lace` verifies it.
    """
    pts, x0, yd, r, rho = _lace_exit(g, scale)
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


def lay_lace(mm, g: SceneGeometry, shoe_p: np.ndarray, shoe_R: np.ndarray, kappa, crossed: str | None = None) -> None:
    """Set the lace joints of ``mm``'s data (a :class:`bytemini.model.SimModel`) to the lace
    laid out from the shoe at ``shoe_p`` / ``shoe_R``: through the two lower eyelets, the
    halves curving by ``kappa`` (plain) or crossing in front of the toe (``crossed``: the
    end on top)."""
    d = mm.data
    n, L = g.lace_segments_per_side, g.lace_segment
    halves = []
    for h, sgn in enumerate((1.0, -1.0)):
        if crossed is None:
            path = _lace_path(g, mm.scale, kappa[h], sgn)
        else:
            path = _crossed_lace_path(g, mm.scale, sgn, on_top=SIDES[h] == crossed)
        start = path[0] + np.array([0.0, sgn * L / 2, 0.0])
        pts = np.vstack([start, _chain_points(L, path, start, n)])  # n + 1 points
        halves.append(shoe_p + pts @ shoe_R.T)
    left, right = halves
    centre = 0.5 * (left[0] + right[0])
    # root: local +y toward the left half
    y_axis = (left[0] - right[0]) / np.linalg.norm(left[0] - right[0])
    R_root = min_rotation(np.array([0.0, 1.0, 0.0]), y_axis)
    qa = mm.lace_qadr
    d.qpos[qa : qa + 3] = centre
    d.qpos[qa + 3 : qa + 7] = quat_from_mat(R_root)
    m = mm.model
    for h, (pts, prefix, sgn) in enumerate(((left, "l", 1.0), (right, "r", -1.0))):
        R_parent = R_root
        for i in range(1, n + 1):
            a = R_parent @ np.array([0.0, sgn, 0.0])
            b = (pts[i] - pts[i - 1]) / np.linalg.norm(pts[i] - pts[i - 1])
            R_child = min_rotation(a, b) @ R_parent
            rel = R_parent.T @ R_child
            adr = m.jnt_qposadr[m.joint(f"lace_{prefix}{i}").id]
            d.qpos[adr : adr + 4] = quat_from_mat(rel)
            R_parent = R_child


def check_laid_lace(mm, layout: dict, tolerance: float = LAID_LACE_TOLERANCE) -> None:
    """Raise if the lace as laid (contacts after ``mj_forward``, before settling) reaches
    deeper than ``tolerance`` into the shoe."""
    m, d = mm.model, mm.data
    lace = set(mm.lace_body.tolist())
    shoe = mm.shoe_body
    worst, where = 0.0, None
    for c in d.contact[: d.ncon]:
        b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
        if ((b1 in lace and b2 == shoe) or (b2 in lace and b1 == shoe)) and c.dist < worst:
            worst = float(c.dist)
            where = (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, c.geom1), mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, c.geom2))
    if worst < -tolerance:
        raise RuntimeError(
            f"ShoeLacingSim.reset: this layout cannot be laid: the lace reaches {-worst * 1000:.1f} mm into the "
            f"shoe ({where[0]} / {where[1]}; tolerance {tolerance * 1000:.1f} mm). Layout: {layout}."
        )
