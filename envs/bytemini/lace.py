"""The lace against the eyelets: keypoints, crossing topology, slack.

The lace is a polyline of ``nb + 1`` keypoints from the left tip to the right
tip. For every eyelet ring the polyline's pieces crossing the ring's disk
(radius = ring centre line) are counted with sign (+1 along the ring's inward
axis, from the outside of the row toward the shoe's middle). The portion of the
lace beyond the crossing of an end's own lower eyelet is "the end"; its counts
through every ring are the end counts (threading, see :mod:`bytemini.task`).
A change of a ring's total count that is not the change of the two tip pieces'
crossings is the lace passing through the ring's rod: tunnelling.
"""
from __future__ import annotations

import numpy as np

__all__ = ["polyline_world", "LaceTopology"]


def polyline_world(mm, out: np.ndarray | None = None) -> np.ndarray:
    """The ``nb + 1`` lace points of ``mm`` (a :class:`bytemini.model.SimModel`),
    left tip to right tip (world frame)."""
    if out is None:
        out = np.empty((mm.nb + 1, 3))
    sx = mm.v_site_xpos
    out[0] = sx[mm.tip_site[0]]
    np.take(mm.v_xpos, mm.poly_body, axis=0, out=out[1:-1])  # l_n .. l_1, r_1 .. r_n origins
    out[-1] = sx[mm.tip_site[1]]
    return out


class LaceTopology:
    """The lace keypoints of the current step and their crossings of the eyelet rings.

    Args:
        geom (SceneGeometry): eyelet count and radius, lace segment length.

    Attributes:
        kp: lace keypoints ``[nb + 1, 3]`` (world), a fresh array every step.
        prev_kp: the previous step's.
        ring_c, ring_n: eyelet ring centres and inward axes ``[R, 3]`` (left row, right row).
        world_pts: the rows the observation puts in the base frame in one
            product: keypoints, ring centres, shoe origin (``kp`` and
            ``ring_c`` are views into it).
        sigma: signed crossings ``[R, nb]`` (rings x pieces); total: ``[R]``;
        tip_pieces: the crossings of the two tip pieces ``[R]``.
        end_counts: per end (left, right), its portion's count through every ring ``[2, R]``.
        lower_piece: per end, the piece crossing its lower eyelet (``-1``: none).
        laced_total: the totals through the two lower eyelets when the episode started.
    """

    def __init__(self, geom):
        self.geom = geom

    def keypoints_world(self, mm) -> None:
        """Read the keypoints, ring centres and axes of ``mm``'s data."""
        nk = mm.nb + 1
        # one fresh buffer per step: lace points, eyelet centres, shoe origin
        # (the rows the observation expresses in the base frame in one product)
        W = np.empty((nk + len(mm.eyelet_site) + 1, 3))
        self.kp = polyline_world(mm, W[:nk])
        self.ring_c = np.take(mm.v_site_xpos, mm.eyelet_site, axis=0, out=W[nk:-1])
        W[-1] = mm.v_xpos[mm.shoe_body]
        self.world_pts = W
        # inward axes: -y of the shoe on the left row, +y on the right row
        self.ring_n = mm.ring_sign * mm.v_shoe_y

    def start(self, mm) -> None:
        """The keypoints and counts of a fresh (or restored) episode's first observation."""
        self.keypoints_world(mm)
        self.prev_kp = self.kp.copy()
        self.sigma = self.crossings(self.kp)
        self.total = self.sigma.sum(1)
        self.tip_pieces = self.sigma[:, [0, -1]].sum(1)
        self.end_counts = self.count_ends(self.sigma)

    def ring_sides(self, kp: np.ndarray, rel: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The polyline points relative to every ring centre ``[R, P+1, 3]`` and
        their signed distances from the ring planes ``[R, P+1]`` (C-contiguous).

        ``rel``: the first when the caller has it (``bm_post``'s, the same values).
        """
        if rel is None:
            rel = kp[None] - self.ring_c[:, None]  # [R, P+1, 3]
        return rel, (rel @ self.ring_n[:, :, None])[..., 0]

    def crossings(self, kp: np.ndarray, rel: np.ndarray | None = None, s: np.ndarray | None = None) -> np.ndarray:
        """Signed crossings ``[rings, pieces]`` of the polyline (oriented left tip -> right tip).

        ``rel``, ``s``: :meth:`ring_sides` of ``kp`` when the caller has them.
        """
        if rel is None:
            rel, s = self.ring_sides(kp)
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

    def count_ends(self, sigma: np.ndarray) -> np.ndarray:
        """Per end (left, right), its portion's count through every ring, ``[2, R]``.

        The left end's portion is the pieces between the left tip and the
        crossing of the left lower eyelet, counted toward the tip; likewise for
        the right end. An end whose lower eyelet is not crossed counts zero.
        Sets :attr:`lower_piece`.
        """
        ne = self.geom.num_eyelets
        out = np.zeros((2, sigma.shape[0]))
        self.lower_piece = [-1, -1]
        left = np.nonzero(sigma[0])[0]
        right = np.nonzero(sigma[ne])[0]
        if len(left):
            iL = int(left[0])
            self.lower_piece[0] = iL
            out[0] = -sigma[:, :iL].sum(1)
        if len(right):
            iR = int(right[-1])
            self.lower_piece[1] = iR
            out[1] = sigma[:, iR + 1 :].sum(1)
        return out

    def count(self, rel: np.ndarray, s: np.ndarray) -> bool:
        """This step's counts from :meth:`ring_sides` (sets :attr:`sigma`, :attr:`total`,
        :attr:`tip_pieces`, :attr:`end_counts`); whether the lace tunnelled."""
        sigma = self.crossings(self.kp, rel, s)
        total = sigma.sum(1)
        # A legitimate change of a ring's total count comes from a tip piece
        # passing through it (the tip went through the ring) or is zero (the
        # crossing slid along the lace); anything else is the lace passing
        # through the ring's rod: tunnelling.
        tip_pieces = sigma[:, 0] + sigma[:, -1]  # = the two-column sum, bitwise
        d_total = total - self.total
        d_tip = tip_pieces - self.tip_pieces
        tunnel = bool(((d_total != 0) & (d_total != d_tip)).any())
        self.end_counts = self.count_ends(sigma)
        self.sigma, self.total, self.tip_pieces = sigma, total, tip_pieces
        return tunnel

    def crossing_param(self, ring: int):
        """Position along the lace (in pieces from the left tip) of a ring's crossing, or ``None``."""
        hits = np.nonzero(self.sigma[ring])[0]
        if not len(hits):
            return None
        i = int(hits[0])
        kp, c, n = self.kp, self.ring_c[ring], self.ring_n[ring]
        sa, sb = (kp[i] - c) @ n, (kp[i + 1] - c) @ n
        return i + sa / (sa - sb)

    def slack(self, ring_a: int, ring_b: int) -> float | None:
        """Arc length (m) along the lace between its crossings of two rings minus
        the distance of the ring centres; ``None`` while either is not crossed."""
        u0 = self.crossing_param(ring_a)
        u1 = self.crossing_param(ring_b)
        if u0 is None or u1 is None:
            return None
        arc = abs(u1 - u0) * self.geom.lace_segment
        return float(arc - np.linalg.norm(self.ring_c[ring_b] - self.ring_c[ring_a]))
