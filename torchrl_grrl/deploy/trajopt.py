"""Deployment-time trajectory optimizer for action chunks (paper Sec. 5).

GR-RL refines every predicted chunk "under constraints on jerk and temporal
continuity" before it is executed. This module implements that refinement as a
small convex quadratic programme per action dimension.

**Time convention.** The executed history ``h_{-K}, ..., h_{-1}`` holds the
last ``K`` actions sent to the robot (``h_{-1}`` most recent); the raw chunk
``a_0, ..., a_{H-1}`` and the refined chunk ``x_0, ..., x_{H-1}`` hold the
actions for the next ``H`` control steps. Finite differences run over the
joined sequence ``y = [h; x]`` with a unit time step (the weights absorb
``dt``), so the joint between what was executed and what is planned is
smoothed like any other instant.

**Problem.** For every batch element and action dimension ``d``::

    min_x  ||x - a||^2 + w_jerk[d] ||Δ³y||^2 + w_acc[d] ||Δ²y||^2 + w_vel[d] ||Δy||^2
    s.t.   low[t, d] <= x_t <= high[t, d]                          (box bounds)
           |x_0 - h_{-1}| <= max_joint_step[d]                     (position continuity)
           |(x_0 - h_{-1}) - (h_{-1} - h_{-2})| <= max_joint_velocity_change[d]
                                                                   (velocity continuity)

Every constraint is a box on ``x``, so the problem is a box-constrained QP
``min ½ xᵀMx - rᵀx`` with ``M = I + Σ_k w_k D_kxᵀD_kx`` (SPD, ``M >= I``) and
``r = a - Σ_k w_k D_kxᵀD_kh h``. ``M`` depends only on the horizon, the weights
and the number of valid history entries, so its inverse is factored once at
construction (one matrix per history length ``0..K`` and dimension) and the
unconstrained solution is a batched matrix product. Continuity constraints
need history: with fewer than one (two) executed actions the position
(velocity) constraint is not applied, and differences that would reach before
the first executed action are dropped.

**Bounds.** Clipping the unconstrained solution is *not* the constrained
optimum when ``M`` couples time steps (it does whenever a smoothing weight is
non-zero), so problems whose unconstrained solution leaves the box are solved
by a batched primal-dual active-set method (Hintermüller, Ito & Kunisch 2002)
that stops when the active set is stable, which certifies the KKT conditions.
Near a bound most problems have one or two bound entries at their optimum, so
first the most violated entry is held at its bound, then also the most
violated entry of that solution, or that entry alone (``max_closed_form``):
with one or two entries
held, the equality-constrained optimum has a closed form in ``M^{-1}`` (a
rank-one or rank-two update of the unconstrained one), and a point that is
feasible with multipliers of the right signs is *the* optimum (the problem is
strictly convex). That costs a few batched tensor operations and no
factorisation; only the problems it does not settle go on to PDAS.
PDAS can cycle on matrices that are not M-matrices (``Δ³ᵀΔ³`` is not one), so
problems that do not settle within ``max_iter`` iterations continue with a
primal active-set method (Nocedal & Wright, Alg. 16.3) from the projected PDAS
iterate; it decreases the objective monotonically and terminates finitely.
Every solution is checked against the KKT conditions (projected-gradient
residual) and a problem that fails the check raises. Dimensions with all
smoothing weights zero are separable, where clipping *is* exact. The
bound-constrained problems are few and tiny, so their solve is dispatch-bound:
it runs on the host in NumPy, in float64 (:mod:`torchrl_grrl.deploy.box_qp`),
whatever the device of the chunks, and is not differentiable (a call that
needs gradients through an active bound raises; the unconstrained path is a
matrix product and stays differentiable).

**Rotations.** Euclidean smoothing of rotation vectors breaks at the
``|θ| = π`` wrap, and smoothing quaternion components breaks at sign flips
(``q`` and ``-q`` are the same rotation). Rotation groups are therefore
smoothed in the tangent space at a reference rotation ``R_ref`` -- the last
executed rotation, or the chunk's first raw rotation without history: every
rotation ``R`` (history and chunk) becomes ``δ = log(R_refᵀR)`` in R³ (log map
on the shortest path, which resolves quaternion signs), the QP smooths ``δ``,
and ``R = R_ref exp(δ)`` maps back. The map is exact for motions polynomial in
``δ`` (e.g. rotations about a fixed axis with polynomial angle) and a faithful
local chart while all rotations of the window stay within π of ``R_ref``,
which holds for chunks of a few tenths of a second. Rotation vectors come out
canonical (``|θ| <= π``); quaternions come out unit-norm in the hemisphere of
``R_ref`` (sign-continuous with the history). Box and continuity bounds are not
defined on rotation groups and must be left infinite there.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from torch import nn, Tensor

from torchrl_grrl.deploy.box_qp import solve_box_qp

__all__ = ["TrajectoryOptimizer", "TrajOptInfo"]


@dataclass
class TrajOptInfo:
    """Diagnostics of one :meth:`TrajectoryOptimizer.solve` call.

    Attributes:
        num_problems (int): one-dimensional QPs solved (batch x working dims).
        num_constrained (int): problems whose unconstrained optimum left the box.
        active_set_iterations (int): PDAS iterations used (max over problems).
        num_fallback (int): problems that needed the primal active-set fallback.
        kkt_residual (float): max Jacobi-scaled projected-gradient residual
            ``|x - clip(x - (Mx - r) / diag(M))|`` over constrained problems, in
            action units (0 if none).
        num_closed_form (int): constrained problems solved in closed form with
            one or two bound entries (``max_closed_form``), without PDAS.
    """

    num_problems: int
    num_constrained: int
    active_set_iterations: int
    num_fallback: int
    kkt_residual: float
    num_closed_form: int = 0


def _difference_matrix(length: int, order: int) -> Tensor:
    """``D`` with ``(D y)_i = Δ^order y_i`` (forward differences, unit step)."""
    d = torch.eye(length, dtype=torch.float64)
    for _ in range(order):
        d = d[1:] - d[:-1]
    return d


# ---------------------------------------------------------------- rotations
# Quaternions are scalar-first (w, x, y, z) inside this module; a group's
# index tuple says where each component lives in the action vector.


def _quat_mul(p: Tensor, q: Tensor) -> Tensor:
    pw, px, py, pz = p.unbind(-1)
    qw, qx, qy, qz = q.unbind(-1)
    return torch.stack(
        (
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ),
        -1,
    )


def _quat_conj(q: Tensor) -> Tensor:
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def _raise_infeasible(b: int, w: int, low: float, high: float) -> None:
    raise ValueError(
        "infeasible constraints: the box bounds and the continuity bounds "
        "(max_joint_step / max_joint_velocity_change around the executed "
        f"history) do not intersect at batch element {b}, step 0, working "
        f"dim {w} (low={low:.6g} > high={high:.6g})."
    )


def _rotvec_to_quat(r: Tensor) -> Tensor:
    theta = r.norm(dim=-1, keepdim=True)
    small = theta < 1e-4
    safe = torch.where(small, torch.ones_like(theta), theta)
    # sin(θ/2)/θ with its Taylor expansion near 0
    k = torch.where(small, 0.5 - theta**2 / 48.0, torch.sin(safe / 2) / safe)
    return torch.cat((torch.cos(theta / 2), r * k), -1)


def _quat_to_rotvec(q: Tensor) -> Tensor:
    # shortest path: q and -q are the same rotation
    q = torch.where(q[..., :1] < 0, -q, q)
    w, v = q[..., :1], q[..., 1:]
    s = v.norm(dim=-1, keepdim=True)
    small = s < 1e-6
    theta = 2 * torch.atan2(s, w)
    k = torch.where(small, 2.0 / w.clamp_min(1e-12), theta / torch.where(small, 1.0, s))
    return v * k


class TrajectoryOptimizer(nn.Module):
    """Jerk / continuity trajectory optimizer for action chunks.

    Solves, per batch element and action dimension, the box-constrained QP
    described in this module's docstring (GR-RL Sec. 5: "a trajectory
    optimization module that imposes constraints on jerk and temporal
    continuity to refine the predicted action chunks").

    Args:
        horizon (int): chunk length ``H``.
        action_dim (int): action size ``A``.

    Keyword Args:
        jerk_weight (float or sequence of float): ``w_jerk`` per dimension (a
            scalar is broadcast). Defaults to ``1.0``.
        acceleration_weight (float or sequence of float): ``w_acc``. Defaults to ``0.0``.
        velocity_weight (float or sequence of float): ``w_vel``. Defaults to ``0.0``.
            Non-zero acceleration / velocity weights pull the chunk towards
            constant position / velocity, so a smooth chunk is then no longer a
            fixed point.
        low (float or Tensor, optional): lower bounds broadcastable to ``[H, A]``
            (``-inf`` = none; ``+inf`` raises, no action fits). Defaults to no bound.
        high (float or Tensor, optional): upper bounds broadcastable to ``[H, A]``
            (``+inf`` = none; ``-inf`` raises). Defaults to no bound.
        max_joint_step (float or sequence of float, optional): bound on
            ``|x_0 - h_{-1}|`` per dimension (position continuity; ``0`` pins the
            first action to the last executed one). Defaults to none.
        max_joint_velocity_change (float or sequence of float, optional): bound
            on the velocity jump at the joint,
            ``|(x_0 - h_{-1}) - (h_{-1} - h_{-2})|`` (velocity continuity).
            Defaults to none.
        rotation_vectors (sequence of 3-tuples of int): action indices of
            rotation vectors ``(x, y, z)``, smoothed in the tangent space.
        quaternions (sequence of 4-tuples of int): action indices of unit
            quaternions in ``(w, x, y, z)`` order, whatever their order in the
            action vector (e.g. ``(6, 3, 4, 5)`` for scalar-last at ``3..6``).
        max_iter (int, optional): primal-dual active-set iterations before
            the fallback. Defaults to ``H``.
        tol (float): KKT tolerance in action units (finite, > 0). Defaults to ``1e-6``.
        fallback_iter (int, optional): iterations of the primal active-set
            fallback. Defaults to ``8 * H + 20``.
        max_closed_form (int): bound entries (``0``, ``1`` or ``2``) held
            greedily and solved in closed form before PDAS: the most violated
            entry, then the most violated one of that solution with it or
            alone; ``0`` sends every
            constrained problem to PDAS. Defaults to ``2``.

    Examples:
        >>> import torch
        >>> opt = TrajectoryOptimizer(16, 2, jerk_weight=10.0, low=-1.0, high=1.0)
        >>> chunk = torch.randn(8, 16, 2).clamp(-1, 1)
        >>> history = torch.zeros(8, opt.history_length, 2)
        >>> x = opt(chunk, history)
        >>> x.shape, bool((x.abs() <= 1).all())
        (torch.Size([8, 16, 2]), True)
    """

    def __init__(
        self,
        horizon: int,
        action_dim: int,
        *,
        jerk_weight: float | Sequence[float] = 1.0,
        acceleration_weight: float | Sequence[float] = 0.0,
        velocity_weight: float | Sequence[float] = 0.0,
        low: float | Tensor | None = None,
        high: float | Tensor | None = None,
        max_joint_step: float | Sequence[float] | None = None,
        max_joint_velocity_change: float | Sequence[float] | None = None,
        rotation_vectors: Sequence[Sequence[int]] = (),
        quaternions: Sequence[Sequence[int]] = (),
        max_iter: int | None = None,
        tol: float = 1e-6,
        fallback_iter: int | None = None,
        max_closed_form: int = 2,
    ) -> None:
        super().__init__()
        if not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon must be a positive int, got {horizon!r}.")
        if not isinstance(action_dim, int) or action_dim < 1:
            raise ValueError(f"action_dim must be a positive int, got {action_dim!r}.")
        # a NaN or infinite tolerance would let any solution pass the KKT check
        if not (math.isfinite(tol) and tol > 0):
            raise ValueError(f"tol must be finite and > 0, got {tol}.")
        self.horizon = horizon
        self.action_dim = action_dim
        self.max_iter = horizon if max_iter is None else int(max_iter)
        self.tol = float(tol)
        self.fallback_iter = 8 * horizon + 20 if fallback_iter is None else int(fallback_iter)
        if max_closed_form not in (0, 1, 2):
            raise ValueError(f"max_closed_form must be 0, 1 or 2, got {max_closed_form!r}.")
        self.max_closed_form = int(max_closed_form)

        def per_dim(value, name, default):
            if value is None:
                value = default
            t = torch.as_tensor(value, dtype=torch.float64).flatten()
            if t.numel() == 1:
                t = t.expand(action_dim).clone()
            if t.numel() != action_dim:
                raise ValueError(
                    f"{name} must be a scalar or have action_dim={action_dim} "
                    f"entries, got {t.numel()}."
                )
            if torch.isnan(t).any() or (t < 0).any():
                raise ValueError(f"{name} must be non-negative, got {t.tolist()}.")
            return t

        weights = {
            3: per_dim(jerk_weight, "jerk_weight", 0.0),
            2: per_dim(acceleration_weight, "acceleration_weight", 0.0),
            1: per_dim(velocity_weight, "velocity_weight", 0.0),
        }
        max_step = per_dim(max_joint_step, "max_joint_step", math.inf)
        max_dv = per_dim(max_joint_velocity_change, "max_joint_velocity_change", math.inf)

        def bound(value, name, default):
            t = torch.as_tensor(default if value is None else value, dtype=torch.float64)
            try:
                return t.expand(horizon, action_dim).clone()
            except RuntimeError:
                raise ValueError(
                    f"{name} must broadcast to [horizon, action_dim]="
                    f"[{horizon}, {action_dim}], got shape {tuple(t.shape)}."
                ) from None

        low_t = bound(low, "low", -math.inf)
        high_t = bound(high, "high", math.inf)
        if torch.isnan(low_t).any() or torch.isnan(high_t).any():
            raise ValueError("low/high must not contain NaN.")
        if (low_t > high_t).any():
            bad = (low_t > high_t).nonzero()[0].tolist()
            raise ValueError(f"low > high at [step, dim]={bad}.")
        # no finite action satisfies x >= +inf or x <= -inf (the solver treats infinite bounds as absent)
        for name, t, inf in (("low", low_t, math.inf), ("high", high_t, -math.inf)):
            if (t == inf).any():
                bad = (t == inf).nonzero()[0].tolist()
                raise ValueError(f"{name} is {inf:+} at [step, dim]={bad}: the box is infeasible.")

        # rotation groups -> working representation: positional dims first,
        # then 3 tangent coordinates per rotation group
        groups: list[tuple[str, tuple[int, ...]]] = []
        for kind, size, spec in (("rotvec", 3, rotation_vectors), ("quat", 4, quaternions)):
            for g in spec:
                g = tuple(int(i) for i in g)
                if len(g) != size:
                    raise ValueError(
                        f"each {'rotation_vectors' if kind == 'rotvec' else 'quaternions'} "
                        f"group needs {size} indices, got {g}."
                    )
                groups.append((kind, g))
        used = [i for _, g in groups for i in g]
        if any(i < 0 or i >= action_dim for i in used):
            raise ValueError(f"rotation indices {used} out of range for action_dim={action_dim}.")
        if len(set(used)) != len(used):
            raise ValueError(f"rotation groups overlap: indices {used}.")
        self._groups = groups
        pos_dims = [i for i in range(action_dim) if i not in set(used)]
        self.register_buffer("_pos_dims", torch.tensor(pos_dims, dtype=torch.long), persistent=False)
        for kind, g in groups:
            gi = list(g)
            for order, w in weights.items():
                if not torch.all(w[gi] == w[gi[0]]):
                    raise ValueError(
                        f"rotation group {g} needs one smoothing weight for all its "
                        f"indices (order {order} weights {w[gi].tolist()})."
                    )
            if torch.isfinite(low_t[:, gi]).any() or torch.isfinite(high_t[:, gi]).any():
                raise ValueError(f"low/high must be infinite on rotation group {g}.")
            if torch.isfinite(max_step[gi]).any() or torch.isfinite(max_dv[gi]).any():
                raise ValueError(
                    f"max_joint_step / max_joint_velocity_change must be unset on rotation group {g}."
                )

        def to_working(v: Tensor) -> Tensor:  # [..., A] -> [..., W]
            parts = [v[..., pos_dims]] + [v[..., [g[0]] * 3] for _, g in groups]
            return torch.cat(parts, -1)

        w_work = {k: to_working(v) for k, v in weights.items()}
        self.working_dim = len(pos_dims) + 3 * len(groups)
        K = max([k for k, v in w_work.items() if (v > 0).any()], default=0)
        if torch.isfinite(max_dv).any():
            K = max(K, 2)
        if torch.isfinite(max_step).any() or groups:
            K = max(K, 1)
        self._history_length = K

        # factor once: M_n^{-1}, Q_n = -M_n^{-1} G_n and λmax(M_n) for every
        # number n of valid history entries and every working dimension
        H, W = horizon, self.working_dim
        minv = torch.zeros(K + 1, W, H, H, dtype=torch.float64)
        qmat = torch.zeros(K + 1, W, H, K, dtype=torch.float64)
        mats = torch.zeros(K + 1, W, H, H, dtype=torch.float64)
        gmat = torch.zeros(K + 1, W, H, K, dtype=torch.float64)
        for n in range(K + 1):
            m = torch.eye(H, dtype=torch.float64).expand(W, H, H).clone()
            g = torch.zeros(W, H, K, dtype=torch.float64)
            for order, w in w_work.items():
                if order > K or not (w > 0).any():
                    continue
                d = _difference_matrix(n + H, order)
                dh, dx = d[:, :n], d[:, n:]
                m = m + w[:, None, None] * (dx.T @ dx)
                if n:
                    g[:, :, K - n:] += w[:, None, None] * (dx.T @ dh)
            mats[n] = m
            gmat[n] = g
            minv[n] = torch.linalg.inv(m)
            qmat[n] = -minv[n] @ g
        self.register_buffer("_m", mats, persistent=False)
        self.register_buffer("_minv", minv, persistent=False)
        self.register_buffer("_g", gmat, persistent=False)
        # x = [Q_n | M_n^{-1}] @ [h; a]: one operator per (n, working dim)
        self.register_buffer("_op", torch.cat((qmat, minv), -1), persistent=False)
        # same weights on every working dim: one matrix multiply for all dims
        self._uniform = bool(all((w == w[0]).all() for w in w_work.values())) if W else True
        # separable dims (no smoothing): clipping is the exact solution
        separable = torch.stack([w_work[k] == 0 for k in w_work]).all(0)
        self.register_buffer("_separable", separable, persistent=False)
        self._has_sep = bool(separable.any())
        self.register_buffer("low", to_working(low_t), persistent=False)
        self.register_buffer("high", to_working(high_t), persistent=False)
        self.register_buffer("max_joint_step", to_working(max_step), persistent=False)
        self.register_buffer("max_joint_velocity_change", to_working(max_dv), persistent=False)
        self._has_step = bool(torch.isfinite(self.max_joint_step).any()) and K >= 1
        self._has_dv = bool(torch.isfinite(self.max_joint_velocity_change).any()) and K >= 2
        self._has_box = bool(
            torch.isfinite(self.low).any() or torch.isfinite(self.high).any()
            or self._has_step or self._has_dv
        )
        self._cast_cache: dict = {}
        self._host_cache: tuple | None = None
        self._host_bounds_cache: dict = {}
        # CPU chunks, one operator, full histories: the bookkeeping runs in NumPy (see _solve_time_major);
        # tests switch it off to compare it with the general path
        self._time_major = True

    @property
    def history_length(self) -> int:
        """Number ``K`` of executed actions the optimizer uses (0 if none)."""
        return self._history_length

    def extra_repr(self) -> str:
        return (
            f"horizon={self.horizon}, action_dim={self.action_dim}, "
            f"history_length={self.history_length}, rotation_groups={len(self._groups)}"
        )

    def _buffers_as(self, ref: Tensor) -> dict[str, Tensor]:
        key = (ref.dtype, ref.device, self._m.device)
        cached = self._cast_cache.get(key)
        if cached is None:
            names = ("_op", "low", "high", "max_joint_step", "max_joint_velocity_change")
            cached = {n: getattr(self, n).to(ref) for n in names}
            cached["_separable"] = self._separable.to(ref.device)
            self._cast_cache = {key: cached}
        return cached

    def _apply(self, fn, recurse=True):
        self._cast_cache = {}
        self._host_cache = None
        self._host_bounds_cache = {}
        return super()._apply(fn, recurse)

    # ----------------------------------------------------------- interface
    def forward(
        self,
        chunk: Tensor,
        history: Tensor | None = None,
        history_length: Tensor | None = None,
    ) -> Tensor:
        """Refine ``chunk`` [*B, H, A] given ``history`` [*B, K', A].

        Args:
            chunk (Tensor): raw chunk ``[*B, H, A]``.
            history (Tensor, optional): executed actions ``[*B, K', A]``, oldest
                first, the last entry being the most recent. Only the last
                ``history_length`` (module property) entries are used. ``None``
                means no history (e.g. the first chunk of an episode).
            history_length (Tensor, optional): number of valid (most recent)
                entries of ``history`` per batch element, integer ``[*B]`` or
                ``[*B, 1]``. Defaults to all of them.

        Returns:
            the refined chunk ``[*B, H, A]``.
        """
        return self.solve(chunk, history, history_length)[0]

    def solve(
        self,
        chunk: Tensor,
        history: Tensor | None = None,
        history_length: Tensor | None = None,
    ) -> tuple[Tensor, TrajOptInfo]:
        """Like :meth:`forward`, also returning :class:`TrajOptInfo`."""
        H, A, K = self.horizon, self.action_dim, self.history_length
        if not isinstance(chunk, Tensor) or not chunk.is_floating_point():
            raise TypeError("chunk must be a floating-point tensor.")
        if chunk.ndim < 2 or tuple(chunk.shape[-2:]) != (H, A):
            raise ValueError(
                f"chunk must have shape [*B, horizon={H}, action_dim={A}], got {tuple(chunk.shape)}."
            )
        batch = chunk.shape[:-2]
        N = batch.numel()
        a = chunk.reshape(N, H, A)
        # history -> [N, K, A] right-aligned, plus valid counts n [N]
        full = None  # whether every element has K valid history entries
        if history is None or K == 0:
            h = a.new_zeros(N, K, A)
            n = torch.zeros(N, dtype=torch.long, device=a.device)
            full = K == 0
            if history is not None:
                self._check_history(history, batch)
        elif history_length is None and history.shape[-2] >= K:
            # fast path: a full history
            self._check_history(history, batch)
            h = history.reshape(N, history.shape[-2], A)[:, -K:].to(a)
            n = torch.full((N,), K, dtype=torch.long, device=a.device)
            full = True
        else:
            self._check_history(history, batch)
            hk = history.reshape(N, history.shape[-2], A).to(a)
            avail = hk.shape[1]
            if avail >= K:
                h = hk[:, avail - K:]
            else:
                h = torch.cat((a.new_zeros(N, K - avail, A), hk), 1)
            if history_length is None:
                n = torch.full((N,), min(avail, K), dtype=torch.long, device=a.device)
            else:
                hl = torch.as_tensor(history_length, device=a.device)
                if hl.is_floating_point() or hl.dtype == torch.bool:
                    raise TypeError("history_length must be an integer tensor.")
                if hl.shape == (*batch, 1):
                    hl = hl.squeeze(-1)
                if tuple(hl.shape) != tuple(batch):
                    raise ValueError(
                        f"history_length must have shape {tuple(batch)} or "
                        f"{(*batch, 1)}, got {tuple(hl.shape)}."
                    )
                hl = hl.reshape(N)
                if (hl < 0).any() or (hl > avail).any():
                    raise ValueError(
                        f"history_length must lie in [0, {avail}] (the history's length)."
                    )
                n = hl.clamp(max=K).long()
            valid = torch.arange(K, device=a.device) >= (K - n)[:, None]
            h = torch.where(valid[..., None], h, 0)  # invalid entries may hold anything
        aw, hw = self._to_working(a, h, n)
        xw, info = self._solve_working(aw, hw, n, full)
        out = self._from_working(xw, a, h, n)
        return out.reshape(chunk.shape), info

    def _check_history(self, history: Tensor, batch: torch.Size) -> None:
        A = self.action_dim
        if (
            not isinstance(history, Tensor)
            or history.ndim != len(batch) + 2
            or tuple(history.shape[:-2]) != tuple(batch)
            or history.shape[-1] != A
        ):
            raise ValueError(
                f"history must have shape [*B={tuple(batch)}, K, action_dim={A}], got "
                f"{tuple(history.shape) if isinstance(history, Tensor) else type(history)}."
            )

    # ------------------------------------------------ representation change
    def _references(self, a: Tensor, h: Tensor, n: Tensor) -> list[Tensor]:
        """Reference quaternion per rotation group: last executed, else raw a_0."""
        refs = []
        for kind, g in self._groups:
            last = h[:, -1, list(g)] if self.history_length else a[:, 0, list(g)]
            first = a[:, 0, list(g)]
            src = torch.where((n > 0)[:, None], last, first)
            refs.append(self._as_quat(kind, src))
        return refs

    @staticmethod
    def _as_quat(kind: str, v: Tensor) -> Tensor:
        if kind == "rotvec":
            return _rotvec_to_quat(v)
        norm = v.norm(dim=-1, keepdim=True)
        if (norm < 1e-8).any():
            raise ValueError("quaternion group has a (near-)zero-norm entry.")
        return v / norm

    def _to_working(self, a: Tensor, h: Tensor, n: Tensor) -> tuple[Tensor, Tensor]:
        if not self._groups:
            return a, h
        K = self.history_length
        valid = torch.arange(K, device=a.device) >= (K - n)[:, None]  # [N, K]
        # invalid history rows carry no rotation: fill them with a_0 (then zero)
        h = torch.where(valid[..., None], h, a[:, :1])
        refs = self._references(a, h, n)
        pos = self._pos_dims
        parts_a, parts_h = [a[..., pos]], [h[..., pos]]
        for (kind, g), ref in zip(self._groups, refs):
            inv = _quat_conj(ref)[:, None]
            for src, parts in ((a, parts_a), (h, parts_h)):
                q = self._as_quat(kind, src[..., list(g)])
                parts.append(_quat_to_rotvec(_quat_mul(inv.expand_as(q), q)))
        aw, hw = torch.cat(parts_a, -1), torch.cat(parts_h, -1)
        return aw, torch.where(valid[..., None], hw, 0)

    def _from_working(self, xw: Tensor, a: Tensor, h: Tensor, n: Tensor) -> Tensor:
        if not self._groups:
            return xw
        out = a.clone()
        P = self._pos_dims.numel()
        out[..., self._pos_dims] = xw[..., :P]
        refs = self._references(a, h, n)
        for j, ((kind, g), ref) in enumerate(zip(self._groups, refs)):
            delta = xw[..., P + 3 * j: P + 3 * j + 3]
            q = _quat_mul(ref[:, None].expand(*delta.shape[:-1], 4), _rotvec_to_quat(delta))
            out[..., list(g)] = _quat_to_rotvec(q) if kind == "rotvec" else q
        return out

    # ------------------------------------------------------------- the QP
    def _solve_working(
        self, a: Tensor, h: Tensor, n: Tensor, full: bool | None = None
    ) -> tuple[Tensor, TrajOptInfo]:
        N, H, W = a.shape
        K = self.history_length
        if full is None:
            full = bool((n == K).all()) if N else True
        if (
            self._time_major and full and self._uniform and not self._has_sep and N
            and a.device.type == "cpu" and a.dtype in (torch.float32, torch.float64)
            and not (torch.is_grad_enabled() and (a.requires_grad or h.requires_grad))
        ):
            return self._solve_time_major(a, h)
        buf = self._buffers_as(a)
        # unconstrained optimum x = M_n^{-1} a + Q_n h = Op_n @ [h; a]
        y = torch.cat((h, a), 1) if K else a
        # one sum is finite iff every entry is (short of an overflow, which the exact test then clears)
        if not math.isfinite(float(y.detach().sum())) and not bool(torch.isfinite(y).all()):
            raise ValueError(
                "non-finite values in the chunk or in the valid entries of the history."
            )
        if self._uniform:
            op = buf["_op"][:, 0]
            x = op[K] @ y if full else op[n] @ y
        else:
            op = buf["_op"]
            x = torch.einsum("whk,nkw->nhw", op[K], y) if full else torch.einsum("nwhk,nkw->nhw", op[n], y)
        info = TrajOptInfo(N * W, 0, 0, 0, 0.0)
        if not self._has_box or N == 0:
            return x, info
        box_low, box_high = buf["low"], buf["high"]  # [H, W]
        # continuity bounds act on x_0 only
        low0, high0 = box_low[0].expand(N, W), box_high[0].expand(N, W)
        if self._has_step:
            step = buf["max_joint_step"]
            lo, hi = torch.maximum(low0, h[:, -1] - step), torch.minimum(high0, h[:, -1] + step)
            if full:
                low0, high0 = lo, hi
            else:
                has1 = (n >= 1)[:, None]
                low0, high0 = torch.where(has1, lo, low0), torch.where(has1, hi, high0)
        if self._has_dv:
            dv = buf["max_joint_velocity_change"]
            pred = 2 * h[:, -1] - h[:, -2]
            lo, hi = torch.maximum(low0, pred - dv), torch.minimum(high0, pred + dv)
            if full:
                low0, high0 = lo, hi
            else:
                has2 = (n >= 2)[:, None]
                low0, high0 = torch.where(has2, lo, low0), torch.where(has2, hi, high0)
        if self._has_step or self._has_dv:
            if (low0 > high0).any():
                b, w = (low0 > high0).nonzero()[0].tolist()
                _raise_infeasible(b, w, low0[b, w].item(), high0[b, w].item())
        # every problem's bounds [N, H, W]: the continuity bounds on x_0, the box on the rest
        lo = torch.cat((low0[:, None], box_low[1:].expand(N, H - 1, W)), 1)
        hi = torch.cat((high0[:, None], box_high[1:].expand(N, H - 1, W)), 1)
        clipped = x.clamp(lo, hi)
        sep = buf["_separable"]
        if self._has_sep:
            # no coupling between steps: the clipped value is the exact optimum
            x = torch.where(sep, clipped, x)
            outside = ((clipped != x) & ~sep).any(1)
        else:
            outside = (clipped != x).any(1)
        if not outside.any():
            return x, info
        ni, wi = outside.nonzero(as_tuple=True)
        if torch.is_grad_enabled() and (a.requires_grad or h.requires_grad):
            raise RuntimeError(
                "TrajectoryOptimizer: the bound-constrained solve is not differentiable (it runs in NumPy); "
                "call the optimizer under torch.no_grad() or pass detached chunks."
            )
        # the few constrained problems go to the host, in float64 (see box_qp.py for why)
        low = lo[ni, :, wi].to("cpu", torch.float64).numpy()
        high = hi[ni, :, wi].to("cpu", torch.float64).numpy()
        xu = None
        if self._uniform and full:
            # one matrix for every problem: no per-problem copies of M; the unconstrained optimum and r
            # straight from the joined sequence y = [h; a] (x = Op y, r = a - G h = R y)
            M, minv, op, rop = self._host_operators()
            ys = y[ni, :, wi].to("cpu", torch.float64).numpy()
            xu, r = ys @ op.T, ys @ rop.T
        else:
            nc, wc = n[ni].cpu(), wi.cpu()
            r = a[ni, :, wi].to("cpu", torch.float64)
            M, minv = self._m[nc, wc].cpu().numpy(), self._minv[nc, wc].cpu().numpy()  # [m, H, H]
            if K:
                g = self._g[nc, wc].cpu()
                r = r - torch.einsum("mhk,mk->mh", g, h[ni, :, wi].to("cpu", torch.float64))
            r = r.numpy()
        sol = solve_box_qp(
            M, minv, r, low, high, xu, tol=self.tol, max_iter=self.max_iter,
            fallback_iter=self.fallback_iter, max_closed_form=self.max_closed_form,
        )
        x = x.clone()
        x[ni, :, wi] = torch.from_numpy(sol.x).to(x)
        info.num_constrained = int(ni.numel())
        info.active_set_iterations = sol.pdas_iterations
        info.num_fallback = sol.num_fallback
        info.kkt_residual = sol.kkt_residual
        info.num_closed_form = sol.num_closed_form
        return x, info

    def _solve_time_major(self, a: Tensor, h: Tensor) -> tuple[Tensor, TrajOptInfo]:
        """:meth:`_solve_working` for CPU chunks, one operator and full histories (a deployed policy's case),
        with the same results up to the rounding of the one matrix product, which BLAS may sum in another order
        than the batched one (float32 within a few ulp, bitwise at the benchmark's shape; float64 within 2e-15).

        The joined sequence is laid out time-major, ``[K + H, N, W]``: the unconstrained optimum of the whole
        batch is one matrix product ``Op @ y`` (not ``N`` small ones), and the bound checks reduce over the
        leading (time) axis, which NumPy does at full width -- reductions over a short trailing axis cost
        tens of microseconds at these sizes. The bound bookkeeping (continuity bounds, which problems leave
        the box, gathering them for the host solve, scattering back) runs on NumPy views of the same memory,
        a few microseconds per operation instead of PyTorch's dispatch.
        """
        N, H, W = a.shape
        K = self.history_length
        an, hn = a.detach().numpy(), h.detach().numpy()
        yn = np.empty((K + H, N, W), an.dtype)  # [K + H, N, W], C-contiguous
        yn[:K], yn[K:] = hn.transpose(1, 0, 2), an.transpose(1, 0, 2)
        with np.errstate(over="ignore", invalid="ignore"):
            finite = math.isfinite(float(yn.sum())) or bool(np.isfinite(yn).all())
        if not finite:
            raise ValueError("non-finite values in the chunk or in the valid entries of the history.")
        op = self._buffers_as(a)["_op"][K, 0]  # [H, K + H]
        xt = (op @ torch.from_numpy(yn).view(K + H, N * W)).view(H, N, W)
        info = TrajOptInfo(N * W, 0, 0, 0, 0.0)
        if not self._has_box:
            return xt.transpose(0, 1).contiguous(), info
        low, high, step, dv, rows_equal, low_t, high_t = self._host_bounds(a.dtype)
        x = xt.numpy()  # a view: the scatter below writes into xt
        low0, high0 = low[0], high[0]
        if self._has_step:
            low0, high0 = np.maximum(low0, yn[K - 1] - step), np.minimum(high0, yn[K - 1] + step)
        if self._has_dv:
            pred = 2 * yn[K - 1] - yn[K - 2]
            low0, high0 = np.maximum(low0, pred - dv), np.minimum(high0, pred + dv)
        if self._has_step or self._has_dv:
            bad = low0 > high0
            if bad.any():
                b, w = np.argwhere(bad)[0].tolist()
                _raise_infeasible(b, w, float(low0[b, w]), float(high0[b, w]))
        outside = (x[0] < low0) | (x[0] > high0)  # [N, W]; step 0 holds the continuity bounds
        if H > 1:
            if rows_equal:  # one box for steps 1..H-1: compare each problem's extremes
                outside |= (x[1:].min(0) < low[1]) | (x[1:].max(0) > high[1])
            else:
                outside |= ((x[1:] < low[1:, None]) | (x[1:] > high[1:, None])).any(0)
        ni, wi = outside.nonzero()
        if not ni.size:
            return xt.transpose(0, 1).contiguous(), info
        # the constrained problems' bounds [m, H] in float64: the box's rows, the continuity bounds at step 0
        lo_m, hi_m = low_t[wi], high_t[wi]
        if self._has_step or self._has_dv:
            lo_m[:, 0], hi_m[:, 0] = low0[ni, wi], high0[ni, wi]
        M, minv, op_h, rop = self._host_operators()
        ys = yn[:, ni, wi].T.astype(np.float64, order="C")  # [m, K + H]
        sol = solve_box_qp(
            M, minv, ys @ rop.T, lo_m, hi_m, ys @ op_h.T, tol=self.tol, max_iter=self.max_iter,
            fallback_iter=self.fallback_iter, max_closed_form=self.max_closed_form,
        )
        x[:, ni, wi] = sol.x.T
        info.num_constrained = int(ni.size)
        info.active_set_iterations = sol.pdas_iterations
        info.num_fallback = sol.num_fallback
        info.kkt_residual = sol.kkt_residual
        info.num_closed_form = sol.num_closed_form
        return xt.transpose(0, 1).contiguous(), info

    def _host_bounds(self, dtype: torch.dtype) -> tuple:
        """The bounds as NumPy arrays for :meth:`_solve_time_major`: box ``[H, W]``, step and velocity-change
        bounds ``[W]`` in ``dtype`` (the rounding the general path applies), whether the box rows 1..H-1 are
        equal, and the box transposed ``[W, H]`` in float64 for the host solve."""
        cached = self._host_bounds_cache.get(dtype)
        if cached is None:
            low, high, step, dv = (
                getattr(self, n).to("cpu", dtype).numpy()
                for n in ("low", "high", "max_joint_step", "max_joint_velocity_change")
            )
            rows_equal = bool((low[1:] == low[1:2]).all() and (high[1:] == high[1:2]).all())
            cached = (low, high, step, dv, rows_equal,
                      np.ascontiguousarray(low.T, dtype=np.float64), np.ascontiguousarray(high.T, dtype=np.float64))
            self._host_bounds_cache = {dtype: cached}
        return cached

    def _host_operators(self) -> tuple:
        """``M_K``, ``M_K^{-1}``, ``[Q_K | M_K^{-1}]`` and ``[-G_K | I]`` of working dim 0 as float64 NumPy
        arrays (the uniform, full-history case)."""
        cached = self._host_cache
        if cached is None:
            K, H = self.history_length, self.horizon
            rop = torch.cat((-self._g[K, 0].cpu(), torch.eye(H, dtype=torch.float64)), 1)
            cached = self._host_cache = tuple(
                t.cpu().numpy() for t in (self._m[K, 0], self._minv[K, 0], self._op[K, 0], rop)
            )
        return cached
