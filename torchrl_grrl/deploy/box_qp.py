"""Batched box-constrained convex QPs, ``min ½xᵀMx - rᵀx`` s.t. ``low <= x <= high``, in NumPy.

The bound-constrained subproblems of :class:`~torchrl_grrl.deploy.TrajectoryOptimizer` are tiny (one per
chunk and action dimension, ``H`` variables each, a few hundred at a time) and a solve is a few dozen
element-wise steps on ``[m, H]`` arrays: the work is dispatch-bound, and a NumPy call costs about a
quarter of a PyTorch operator call at these sizes. So they are solved here, on the host, in float64
(with float32 the round-off, ~ cond(M) * 1e-7, would exceed the KKT tolerance); the optimizer moves the
few constrained problems over and the solutions back.

Method (``M`` SPD, factored once by the caller, which passes ``M^{-1}``):

1. **Closed form for one or two bound entries** (``max_closed_form``): hold the most violated entry of
   the unconstrained optimum at its bound, then also the most violated entry of that solution (or that
   entry alone, where the unconstrained optimum violates it too). With the
   entries ``B`` held at ``c`` the optimum is ``x = xu - M^{-1}_{:B} λ``, ``M^{-1}_{BB} λ = xu_B - c``;
   a candidate that is feasible with multipliers of the right signs satisfies the KKT conditions and is
   *the* optimum (strict convexity).
2. **Primal-dual active set** (Hintermüller, Ito & Kunisch 2002) for the rest, from the closed form's
   last candidate, until the active sets stop moving (which certifies KKT).
3. **Primal active set** (Nocedal & Wright, Alg. 16.3) for problems on which PDAS cycles (it can on
   matrices that are not M-matrices, and ``Δ³ᵀΔ³`` is not one): monotone, finite.

Every solution is checked against the KKT conditions (Jacobi-scaled projected-gradient residual); a
problem that fails raises.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["BoxQPResult", "solve_box_qp"]


@dataclass
class BoxQPResult:
    """What :func:`solve_box_qp` returns.

    Attributes:
        x (np.ndarray): the solutions ``[m, H]``.
        pdas_iterations (int): PDAS iterations used (max over problems).
        num_fallback (int): problems that needed the primal active-set fallback.
        kkt_residual (float): max Jacobi-scaled projected-gradient residual (0 if no problem).
        num_closed_form (int): problems solved in closed form with one or two bound entries.
    """

    x: np.ndarray
    pdas_iterations: int
    num_fallback: int
    kkt_residual: float
    num_closed_form: int


def _matvec(A: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``A v`` per problem: ``A`` shared ``[H, H]`` (symmetric) or ``[m, H, H]``."""
    return v @ A if A.ndim == 2 else np.einsum("mij,mj->mi", A, v)


def _eqp(minv: np.ndarray, xu: np.ndarray, bound: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimise ``½xᵀMx - rᵀx`` s.t. ``x = c`` on the ``bound`` mask, from ``M^{-1}`` and ``xu = M^{-1} r``.

    The multipliers solve ``(E M^{-1} Eᵀ) λ = E xu - c`` and ``x = xu - M^{-1} Eᵀ λ``; the system is kept
    at full size ``H`` with the identity on the free entries (right-hand side 0 there, so their ``λ`` is
    0): one batched solve whatever the bound counts. Returns ``x`` and ``r - Mx = Eᵀλ``.
    """
    H = xu.shape[-1]
    S = np.where(bound[:, :, None] & bound[:, None, :], minv, np.eye(H))
    rhs = np.where(bound, xu - c, 0.0)
    lam = np.linalg.solve(S, rhs[..., None])[..., 0]
    return np.where(bound, c, xu - _matvec(minv, lam)), lam


def _closed_form(minv, xu, low, high, fixed, eps, diag_m, max_closed_form):
    """Step 1 of the method: returns candidates ``[m, H]``, which are solved ``[m]``, PDAS's start sets
    (lower, upper) for the others: the last candidate's held entries and the bounds it violates."""
    diag_minv = np.diagonal(minv, axis1=-2, axis2=-1)
    has_fixed = bool(fixed.any())
    low_e, high_e = low - eps, high + eps
    problem = np.arange(xu.shape[0])[:, None]  # fancy indexing beats take_along_axis at these sizes

    def row(idx):  # row idx [m, 1] of M^{-1} (= its column), per problem: [m, H]
        return minv[idx[:, 0]] if minv.ndim == 2 else minv[problem[:, 0], idx[:, 0]]

    def at(values, idx):  # values [H] (shared) or [m, H] at idx [m, k]
        return values[idx] if values.ndim == 1 else values[problem, idx]

    def most_violated(x, exclude=None):
        below, above = low - x, x - high
        past = np.where(above > below, above, -below)  # x - c, c the nearer violated bound
        viol = np.maximum(below, above)
        if has_fixed:
            viol = np.where(fixed, np.inf, viol)  # fixed entries are held first
        if exclude is not None:
            viol[problem, exclude] = -np.inf
        i = viol.argmax(-1)[:, None]
        return i, past, viol[problem, i]

    def feasible(x):
        return ((x >= low_e) & (x <= high_e)).all(-1)

    def start_sets(x, idx, dist):
        side = np.zeros_like(x)
        side[problem, idx] = dist  # x - c at the held entries: > 0 at an upper bound
        at_low = fixed | (x < low_e) | (side < 0)
        return at_low, ((x > high_e) | (side > 0)) & ~at_low

    i, past, vi = most_violated(xu)
    # xu_i - c_i: a violated entry's multiplier has the right sign by construction; a problem whose xu is
    # feasible holds nothing (its xu is the optimum)
    di = np.where(vi > 0, past[problem, i], 0.0)
    col_i, sii = row(i), at(diag_minv, i)
    li = di / sii
    x = xu - li * col_i
    solved = feasible(x)
    nfixed = fixed.sum(-1, keepdims=True) if has_fixed else None
    if has_fixed:  # every fixed entry must be held
        solved &= (nfixed <= fixed[problem, i])[:, 0]
    if max_closed_form < 2 or solved.all():
        return x, solved, lambda: start_sets(x, i, di)
    j, past2, _ = most_violated(x, exclude=i)
    col_j, sjj = row(j), at(diag_minv, j)
    sij = col_i[problem, j]
    dj = past2[problem, j] + li * sij  # xu_j - c_j = (x_j - c_j) + (xu_j - x_j)
    det = sii * sjj - sij * sij  # > 0 for i != j (a principal minor of an SPD matrix)
    with np.errstate(divide="ignore", invalid="ignore"):  # i == j only where step 1 solved it
        lij, lji = (sjj * di - sij * dj) / det, (sii * dj - sij * di) / det
    x2 = xu - lij * col_i - lji * col_j
    # multipliers' signs: side * λ >= -eps * diag(M) at both held entries, side = +1 at an upper bound and
    # -1 at a lower one: the sign of x - c where the entry was violated (xu for i, x for j; xu_j - c_j can
    # have the other sign when only holding i pushed x_j out)
    ij = np.concatenate((i, j), 1)
    side_j = np.sign(past2[problem, j])
    signs = np.concatenate((np.sign(di), side_j), 1) * np.concatenate((lij, lji), 1) + eps * at(diag_m, ij) >= 0
    ok2 = ~solved & feasible(x2) & signs.all(-1)
    if has_fixed:
        ok2 &= (nfixed <= fixed[problem, i].astype(int) + fixed[problem, j])[:, 0]
    x, solved = np.where(ok2[:, None], x2, x), solved | ok2
    if not solved.all():
        # j alone: holding the most violated entry i can push a neighbour j out while the optimum holds
        # j only; where xu violates j's bound too (same side) its multiplier has the right sign
        xj = xu - (dj / sjj) * col_j
        okj = ~solved & (np.sign(dj) == side_j)[:, 0] & feasible(xj)
        if has_fixed:
            okj &= (nfixed <= fixed[problem, j])[:, 0]
        x, solved = np.where(okj[:, None], xj, x), solved | okj
    return x, solved, lambda: start_sets(x2, ij, np.concatenate((di, dj), 1))


def _primal_active_set(minv, xu, x, low, high, fixed, eps, diag, max_iter):
    """Primal active-set method (monotone, finite), batched with masks; finished problems leave the batch.

    Each iteration either steps towards the minimiser on the current working set (adding the first
    blocking bound) or, at that minimiser, drops the bound with the most wrong-signed multiplier; a
    problem stops when every multiplier has the right sign.
    """
    result = np.clip(x, low, high)
    x = result.copy()
    wl = fixed | (x <= low)
    wu = ~wl & (x >= high)
    todo = np.arange(x.shape[0])
    for _ in range(max_iter):
        if not todo.size:
            break
        free = ~(wl | wu)
        xe, lam = _eqp(minv, xu, wl | wu, x)
        p = np.where(free, xe - x, 0.0)
        still = (np.abs(p) <= eps).all(-1)
        # at a working-set minimiser: drop the worst multiplier, or stop
        lam = lam / diag
        wrong = np.maximum(np.where(wl & ~fixed, lam, -np.inf), np.where(wu, -lam, -np.inf))
        j, worst = wrong.argmax(-1), wrong.max(-1)
        optimal = still & (worst <= eps[:, 0])
        drop = still & ~optimal
        x = np.where(still[:, None], np.clip(xe, low, high), x)
        onehot = (np.arange(x.shape[-1]) == j[:, None]) & drop[:, None]
        wl, wu = wl & ~onehot, wu & ~onehot
        # otherwise step towards the EQP solution until a bound blocks
        move = ~still
        with np.errstate(divide="ignore", invalid="ignore"):
            to_low = np.where(free & (p < 0), (low - x) / np.where(p < 0, p, -1.0), np.inf)
            to_high = np.where(free & (p > 0), (high - x) / np.where(p > 0, p, 1.0), np.inf)
        ratio = np.maximum(np.minimum(to_low, to_high), 0.0)
        k, alpha = ratio.argmin(-1), ratio.min(-1)
        block = move & (alpha < 1)
        step = np.where(block, alpha, 1.0)
        x = np.where(move[:, None], x + step[:, None] * p, x)
        hit = (np.arange(x.shape[-1]) == k[:, None]) & block[:, None]
        hit_low = hit & (to_low <= to_high)
        x = np.where(hit_low, low, np.where(hit & ~hit_low, high, x))
        wl, wu = wl | hit_low, wu | (hit & ~hit_low)
        result[todo] = x
        if optimal.any():
            keep = ~optimal
            if minv.ndim == 3:
                minv = minv[keep]
            xu, x, low, high, fixed, eps, diag, wl, wu, todo = (
                v[keep] for v in (xu, x, low, high, fixed, eps, diag, wl, wu, todo)
            )
    return result


def solve_box_qp(
    M: np.ndarray,
    minv: np.ndarray,
    r: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    xu: np.ndarray | None = None,
    *,
    tol: float = 1e-6,
    max_iter: int | None = None,
    fallback_iter: int | None = None,
    max_closed_form: int = 2,
) -> BoxQPResult:
    """Solve ``m`` box-constrained QPs ``min ½xᵀMx - rᵀx`` s.t. ``low <= x <= high`` (float64).

    Args:
        M (np.ndarray): SPD matrices ``[m, H, H]`` or one shared ``[H, H]``.
        minv (np.ndarray): their inverses, same shape.
        r (np.ndarray): linear terms ``[m, H]``.
        low (np.ndarray): lower bounds ``[m, H]`` (``-inf`` = none).
        high (np.ndarray): upper bounds ``[m, H]``.
        xu (np.ndarray, optional): the unconstrained optima ``M^{-1} r`` if the caller has them.

    Keyword Args:
        tol (float): primal tolerance in the problem's units (scaled by ``1 + max|xu|``).
        max_iter (int, optional): PDAS iterations before the primal active-set fallback. Defaults to ``H``.
        fallback_iter (int, optional): iterations of the fallback. Defaults to ``8 * H + 20``.
        max_closed_form (int): bound entries (0, 1 or 2) tried in closed form before PDAS.

    Returns:
        a :class:`BoxQPResult`.

    Raises:
        RuntimeError: a problem fails the KKT check (did not converge).

    Examples:
        >>> import numpy as np
        >>> M = np.array([[2.0, 1.0], [1.0, 2.0]])
        >>> out = solve_box_qp(M, np.linalg.inv(M), np.array([[3.0, 3.0]]), np.full((1, 2), -1.0),
        ...                    np.array([[0.5, 1.0]]))
        >>> out.x.round(6).tolist(), out.num_closed_form
        ([[0.5, 1.0]], 1)
    """
    m, H = r.shape
    max_iter = H if max_iter is None else int(max_iter)
    fallback_iter = 8 * H + 20 if fallback_iter is None else int(fallback_iter)
    if xu is None:
        xu = _matvec(minv, r)
    # primal tolerance in problem units; dual tolerances are scaled by diag(M) (the gradient change of
    # moving one x_i by eps)
    # (the max over a contiguous leading axis: NumPy reduces a short trailing axis row by row, ~5x slower)
    scale = np.abs(xu.T, order="C").max(0)[:, None] if m else np.zeros((0, 1))
    eps = max(tol, 64 * np.finfo(np.float64).eps) * (1 + scale)
    diag_m = np.diagonal(M, axis1=-2, axis2=-1)  # [H] shared, else [m, H]
    fixed = low == high
    shared = M.ndim == 2
    todo = np.arange(m)
    mt = minv
    nclosed = 0
    # --- primal-dual active set: λ = r - Mx = μ_upper - μ_lower. Problems whose sets stop moving are
    # settled (same sets, same iterate) and leave the working batch, so a few cycling ones do not keep
    # all busy.
    if max_closed_form and m:
        out, solved, start = _closed_form(minv, xu, low, high, fixed, eps, diag_m, max_closed_form)
        nclosed = int(solved.sum())
        if nclosed == m:
            todo = todo[:0]
        else:
            alt, aut = start()
    else:  # PDAS's usual start: the bounds the unconstrained optimum violates
        out = xu.copy()
        alt = fixed | (xu < low)
        aut = ~alt & (xu > high)
    if todo.size:
        eg = eps * diag_m
        ut, lt, ht, lte, hte, ft = xu, low, high, low - eps, high + eps, fixed
        if nclosed:
            left = ~solved
            todo, alt, aut = todo[left], alt[left], aut[left]
            mt = mt if shared else mt[left]
            ut, lt, ht, lte, hte, ft, eg = (v[left] for v in (ut, lt, ht, lte, hte, ft, eg))
    iters = 0
    xt = None
    for _ in range(max_iter):
        if not todo.size:
            break
        iters += 1
        xt, lam = _eqp(mt, ut, alt | aut, np.where(alt, lt, ht))  # c matters on the bound entries only
        # hysteresis: leave the active set only with a clearly wrong multiplier
        new_al = ft | np.where(alt, lam < eg, xt < lte)
        new_au = ~new_al & np.where(aut, lam > -eg, xt > hte)
        moved = (new_al != alt).any(-1) | (new_au != aut).any(-1)
        alt, aut = new_al, new_au
        if not moved.all():
            out[todo[~moved]] = xt[~moved]
            todo, alt, aut, xt = todo[moved], alt[moved], aut[moved], xt[moved]
            mt = mt if shared else mt[moved]
            ut, lt, ht, lte, hte, ft, eg = (v[moved] for v in (ut, lt, ht, lte, hte, ft, eg))
    if todo.size and iters:
        out[todo] = xt  # unsettled: the fallback starts from the last iterate
    nfb = int(todo.size)
    if nfb:
        out[todo] = _primal_active_set(
            minv if shared else minv[todo], xu[todo], out[todo], low[todo], high[todo], fixed[todo],
            eps[todo], np.broadcast_to(diag_m, xu.shape)[todo], fallback_iter,
        )
    out = np.clip(out, low, high)  # removes round-off only: iterates are feasible
    if not m:
        return BoxQPResult(out, iters, nfb, 0.0, nclosed)
    # Jacobi-scaled projected-gradient residual: zero iff x satisfies KKT
    g = _matvec(M, out) - r
    res = np.abs(out - np.clip(out - g / diag_m, low, high))
    if (res > 10 * eps).any():
        bad = (res > 10 * eps).any(-1)
        raise RuntimeError(
            f"TrajectoryOptimizer: {int(bad.sum())} bound-constrained problems did not converge (KKT residual "
            f"{res.max():.3g}); increase max_iter / fallback_iter or loosen tol."
        )
    return BoxQPResult(out, iters, nfb, float(res.max()), nclosed)
