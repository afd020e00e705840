import math

import numpy as np
import pytest
import torch
from scipy.optimize import lsq_linear

from torchrl_grrl.deploy import TrajectoryOptimizer


def diff(y, order):
    for _ in range(order):
        y = y[..., 1:, :] - y[..., :-1, :]
    return y


def reference_qp(a, hist, n, weights, low, high, max_step=math.inf, max_dv=math.inf):
    """Independent solution of one dimension's QP as a bounded least squares.

    ``||x - a||² + Σ w_k ||Δ^k [h; x]||²`` written as ``||C x - d||²`` and solved
    by scipy's BVLS, with the continuity bounds folded into the box of x_0.
    """
    H = a.shape[0]
    hh = hist[len(hist) - n:] if n else np.zeros(0)
    rows, rhs = [np.eye(H)], [a]
    for order, w in weights.items():
        if w == 0:
            continue
        d = np.eye(n + H)
        for _ in range(order):
            d = d[1:] - d[:-1]
        rows.append(math.sqrt(w) * d[:, n:])
        rhs.append(-math.sqrt(w) * d[:, :n] @ hh)
    lo, hi = np.broadcast_to(low, H).astype(float).copy(), np.broadcast_to(high, H).astype(float).copy()
    if n >= 1:
        lo[0], hi[0] = max(lo[0], hh[-1] - max_step), min(hi[0], hh[-1] + max_step)
    if n >= 2:
        p = 2 * hh[-1] - hh[-2]
        lo[0], hi[0] = max(lo[0], p - max_dv), min(hi[0], p + max_dv)
    res = lsq_linear(np.vstack(rows), np.concatenate(rhs), bounds=(lo, hi), method="bvls", tol=1e-14)
    return res.x


@pytest.mark.parametrize("jerk,acc,vel", [(10.0, 0.0, 0.0), (1.0, 0.5, 0.1), (200.0, 0.0, 0.0)])
@pytest.mark.parametrize("box", [False, True])
def test_matches_independent_qp(jerk, acc, vel, box):
    g = torch.Generator().manual_seed(0)
    B, H, A = 12, 10, 3
    kwargs = {}
    if box:
        kwargs = dict(low=-0.6, high=torch.tensor([0.6, 0.4, 0.8]), max_joint_step=0.15,
                      max_joint_velocity_change=0.2)
    opt = TrajectoryOptimizer(H, A, jerk_weight=jerk, acceleration_weight=acc, velocity_weight=vel, **kwargs)
    a = torch.randn(B, H, A, generator=g, dtype=torch.float64) * 0.6
    hist = (torch.rand(B, 5, A, generator=g, dtype=torch.float64) - 0.5) * 0.1
    hist_len = torch.randint(0, 6, (B,), generator=g)
    x, info = opt.solve(a, hist, hist_len)
    if box:
        assert info.num_constrained > 0
    high = kwargs.get("high", torch.full((A,), math.inf))
    for b in range(B):
        for d in range(A):
            ref = reference_qp(
                a[b, :, d].numpy(), hist[b, :, d].numpy(), min(int(hist_len[b]), opt.history_length),
                {3: jerk, 2: acc, 1: vel},
                kwargs.get("low", -math.inf), float(high[d]),
                kwargs.get("max_joint_step", math.inf), kwargs.get("max_joint_velocity_change", math.inf),
            )
            np.testing.assert_allclose(x[b, :, d].numpy(), ref, atol=1e-9)


def test_float32_and_batch_shapes_agree_with_float64():
    g = torch.Generator().manual_seed(1)
    opt = TrajectoryOptimizer(8, 2, jerk_weight=30.0, low=-1.0, high=1.0)
    a = torch.randn(3, 4, 8, 2, generator=g, dtype=torch.float64)
    hist = torch.randn(3, 4, 3, 2, generator=g, dtype=torch.float64).clamp(-1, 1)
    x64 = opt(a, hist)
    x32 = opt(a.float(), hist.float())
    assert x32.dtype == torch.float32 and x32.shape == a.shape
    torch.testing.assert_close(x32.double(), x64, atol=1e-5, rtol=0)
    # batch dims are independent: an unbatched call gives the same row
    torch.testing.assert_close(opt(a[1, 2], hist[1, 2]), x64[1, 2])
    assert (x64.abs() <= 1).all()


def test_clipping_is_not_the_constrained_optimum():
    """With coupled steps, clipping the unconstrained solution is feasible but worse."""
    H = 12
    opt = TrajectoryOptimizer(H, 1, jerk_weight=5.0, low=-1.0, high=1.0)
    free = TrajectoryOptimizer(H, 1, jerk_weight=5.0)
    t = torch.linspace(0, 1, H, dtype=torch.float64)
    a = (1.5 * torch.sin(math.pi * t))[None, :, None]
    hist = torch.zeros(1, 3, 1, dtype=torch.float64)
    x = opt(a, hist)
    clipped = free(a, hist).clamp(-1, 1)

    def cost(v):
        y = torch.cat([hist, v], 1)
        return ((v - a) ** 2).sum() + 5.0 * (diff(y, 3) ** 2).sum()

    assert (clipped - x).abs().max() > 0.05
    assert cost(x) < cost(clipped) - 1e-4
    ref = reference_qp(a[0, :, 0].numpy(), np.zeros(3), 3, {3: 5.0}, -1.0, 1.0)
    np.testing.assert_allclose(x[0, :, 0].numpy(), ref, atol=1e-9)


def test_separable_dims_are_clipped_exactly():
    opt = TrajectoryOptimizer(6, 2, jerk_weight=[5.0, 0.0], low=-0.5, high=0.5)
    a = torch.linspace(-1, 1, 12).reshape(1, 6, 2)
    x = opt(a, torch.zeros(1, 3, 2))
    torch.testing.assert_close(x[..., 1], a[..., 1].clamp(-0.5, 0.5))


def test_continuity_constraints_hold_at_the_joint():
    g = torch.Generator().manual_seed(2)
    B, H, A = 64, 16, 4
    hist = torch.cumsum(torch.full((B, 3, A), 0.02), 1)
    a = hist[:, -1:, :] + 0.3 + 0.2 * torch.randn(B, H, A, generator=g)  # a jump of ~0.3
    pinned = TrajectoryOptimizer(H, A, jerk_weight=5.0, max_joint_step=0.0)
    torch.testing.assert_close(pinned(a, hist)[:, 0], hist[:, -1])
    step = TrajectoryOptimizer(H, A, jerk_weight=5.0, max_joint_step=0.05, max_joint_velocity_change=0.04)
    x = step(a, hist)
    v_prev = hist[:, -1] - hist[:, -2]
    assert ((x[:, 0] - hist[:, -1]).abs() <= 0.05 + 1e-6).all()
    assert ((x[:, 0] - hist[:, -1] - v_prev).abs() <= 0.04 + 1e-6).all()
    # without history there is nothing to be continuous with: no constraint
    x0 = step(a, hist, torch.zeros(B, dtype=torch.long))
    free = TrajectoryOptimizer(H, A, jerk_weight=5.0)
    torch.testing.assert_close(x0, free(a))


def test_jerk_reduction_on_noisy_chunks():
    g = torch.Generator().manual_seed(3)
    B, H, A = 128, 16, 6
    t = torch.arange(-3, H, dtype=torch.float32)[None, :, None] / H
    smooth = torch.sin(2.0 * t + torch.rand(B, 1, A, generator=g) * 6)
    noisy = smooth + 0.05 * torch.randn(B, H + 3, A, generator=g)
    hist, a = smooth[:, :3], noisy[:, 3:]
    opt = TrajectoryOptimizer(H, A, jerk_weight=20.0)
    x = opt(a, hist)
    jerk_raw = diff(torch.cat([hist, a], 1), 3).pow(2).sum()
    jerk_opt = diff(torch.cat([hist, x], 1), 3).pow(2).sum()
    assert jerk_opt < 0.02 * jerk_raw
    # and the result stays close to the underlying smooth motion
    assert (x - smooth[:, 3:]).pow(2).mean() < (a - smooth[:, 3:]).pow(2).mean()


@pytest.mark.parametrize("degree", [0, 1, 2])
def test_polynomial_continuation_is_unchanged(degree):
    g = torch.Generator().manual_seed(4 + degree)
    B, H, A = 8, 16, 5
    coef = torch.randn(degree + 1, B, 1, A, generator=g, dtype=torch.float64) * 0.1
    t = torch.arange(-4, H, dtype=torch.float64)[None, :, None] / H
    y = sum(c * t**k for k, c in enumerate(coef))
    hist, a = y[:, :4], y[:, 4:]
    opt = TrajectoryOptimizer(H, A, jerk_weight=100.0, low=-10.0, high=10.0,
                              max_joint_step=1.0, max_joint_velocity_change=1.0)
    torch.testing.assert_close(opt(a, hist), a, atol=1e-10, rtol=0)
    # the same chunk with a cubic term is changed
    if degree == 2:
        assert (opt(a + 0.5 * t[:, 4:] ** 3, hist) - (a + 0.5 * t[:, 4:] ** 3)).abs().max() > 1e-4


def _rotvec_to_matrix(r):
    theta = r.norm(dim=-1, keepdim=True).unsqueeze(-1)
    k = r / r.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    kx, ky, kz = k.unbind(-1)
    zero = torch.zeros_like(kx)
    K = torch.stack([zero, -kz, ky, kz, zero, -kx, -ky, kx, zero], -1).reshape(*r.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=r.dtype)
    return eye + torch.sin(theta) * K + (1 - torch.cos(theta)) * K @ K


def test_rotation_vectors_smoothed_across_the_pi_wrap():
    """About a fixed axis the tangent chart reduces to smoothing the unwrapped angle."""
    g = torch.Generator().manual_seed(5)
    B, H = 4, 16
    t = torch.arange(-3, H, dtype=torch.float64)[None, :] / H
    angle = math.pi - 0.3 + 0.8 * t + 0.02 * torch.randn(B, H + 3, generator=g, dtype=torch.float64)
    axis = torch.nn.functional.normalize(torch.randn(B, 1, 3, generator=g, dtype=torch.float64), dim=-1)
    # canonical rotation vectors: angle wrapped to (-pi, pi] flips the vector
    wrapped = torch.remainder(angle + math.pi, 2 * math.pi) - math.pi
    rv = wrapped[..., None] * axis
    pos = torch.randn(B, H + 3, 2, generator=g, dtype=torch.float64) * 0.1
    act = torch.cat([pos[..., :1], rv, pos[..., 1:]], -1)  # rotation at dims 1..3
    opt = TrajectoryOptimizer(H, 5, jerk_weight=10.0, rotation_vectors=[(1, 2, 3)])
    x = opt(act[:, 3:], act[:, :3])
    scalar = TrajectoryOptimizer(H, 1, jerk_weight=10.0)
    ang_ref = scalar(angle[:, 3:, None], angle[:, :3, None])[..., 0]
    torch.testing.assert_close(_rotvec_to_matrix(x[..., 1:4]), _rotvec_to_matrix(ang_ref[..., None] * axis), atol=1e-9, rtol=0)
    assert (x[..., 1:4].norm(dim=-1) <= math.pi + 1e-9).all()
    # positional dims are smoothed independently of the rotation
    pos_only = TrajectoryOptimizer(H, 2, jerk_weight=10.0)
    torch.testing.assert_close(x[..., [0, 4]], pos_only(act[:, 3:, [0, 4]], act[:, :3, [0, 4]]))


def test_quaternions_sign_flips_and_exactness():
    g = torch.Generator().manual_seed(6)
    B, H = 5, 12
    t = torch.arange(-3, H, dtype=torch.float64)[None, :] / H
    angle = 0.4 + 0.5 * t + 0.3 * t**2  # quadratic angle about a fixed axis
    axis = torch.nn.functional.normalize(torch.randn(B, 1, 3, generator=g, dtype=torch.float64), dim=-1)
    angle = angle.expand(B, H + 3)
    q = torch.cat([torch.cos(angle / 2)[..., None], torch.sin(angle / 2)[..., None] * axis], -1)
    flips = torch.where(torch.rand(B, H + 3, 1, generator=g) < 0.5, -1.0, 1.0).double()
    q_flipped = q * flips
    # scalar-last layout in the action vector: (x, y, z, w) at dims 0..3
    act = torch.cat([q_flipped[..., 1:], q_flipped[..., :1]], -1)
    opt = TrajectoryOptimizer(H, 4, jerk_weight=50.0, quaternions=[(3, 0, 1, 2)])
    x = opt(act[:, 3:], act[:, :3])
    xq = torch.cat([x[..., 3:], x[..., :3]], -1)
    torch.testing.assert_close(xq.norm(dim=-1), torch.ones(B, H, dtype=torch.float64))
    # same rotations as the input (a polynomial motion in the chart), in the
    # hemisphere of the last executed quaternion
    ref = q[:, 3:] * torch.sign((q[:, 3:] * q_flipped[:, 2:3]).sum(-1, keepdim=True))
    torch.testing.assert_close(xq, ref, atol=1e-9, rtol=0)
    # naive Euclidean smoothing of the flipped components is far off
    naive = TrajectoryOptimizer(H, 4, jerk_weight=50.0)(act[:, 3:], act[:, :3])
    assert (naive - x).abs().max() > 0.1


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(jerk_weight=-1.0), "non-negative"),
        (dict(jerk_weight=[1.0, 2.0]), "action_dim=3"),
        (dict(low=1.0, high=0.0), "low > high"),
        # an infeasible box (no finite action fits) and a NaN / infinite tol used to be accepted
        (dict(low=math.inf), r"low is \+inf at \[step, dim\]=\[0, 0\]"),
        (dict(high=torch.tensor([0.0, 1.0, -math.inf])), r"high is -inf at \[step, dim\]=\[0, 2\]"),
        (dict(low=math.inf, high=math.inf), r"low is \+inf"),
        (dict(tol=math.nan), "tol must be finite and > 0, got nan"),
        (dict(tol=math.inf), "tol must be finite and > 0, got inf"),
        (dict(tol=0.0), "tol must be finite and > 0, got 0.0"),
        (dict(low=torch.zeros(5)), "broadcast"),
        (dict(rotation_vectors=[(0, 1)]), "needs 3 indices"),
        (dict(rotation_vectors=[(0, 1, 2)], quaternions=[(0, 1, 2, 2)]), "overlap"),
        (dict(rotation_vectors=[(0, 1, 5)]), "out of range"),
        (dict(rotation_vectors=[(0, 1, 2)], low=-1.0), "infinite on rotation"),
        (dict(rotation_vectors=[(0, 1, 2)], jerk_weight=[1.0, 1.0, 2.0]), "one smoothing weight"),
    ],
)
def test_bad_construction(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TrajectoryOptimizer(4, 3, **kwargs)


def test_bad_inputs():
    opt = TrajectoryOptimizer(4, 2, jerk_weight=1.0, low=-1.0, high=1.0, max_joint_step=0.1)
    with pytest.raises(ValueError, match="horizon=4"):
        opt(torch.zeros(3, 5, 2))
    with pytest.raises(ValueError, match="history must have shape"):
        opt(torch.zeros(3, 4, 2), torch.zeros(2, 3, 2))
    with pytest.raises(ValueError, match="history_length must lie"):
        opt(torch.zeros(3, 4, 2), torch.zeros(3, 3, 2), torch.tensor([0, 1, 4]))
    with pytest.raises(TypeError, match="integer"):
        opt(torch.zeros(3, 4, 2), torch.zeros(3, 3, 2), torch.zeros(3))
    with pytest.raises(ValueError, match="non-finite"):
        opt(torch.full((3, 4, 2), math.nan))
    with pytest.raises(ValueError, match="infeasible"):
        # executed history outside the box by more than the allowed joint step
        opt(torch.zeros(1, 4, 2), torch.full((1, 3, 2), 1.5))
    with pytest.raises(TypeError, match="floating"):
        opt(torch.zeros(3, 4, 2, dtype=torch.long))


def test_fallback_path_is_exact():
    """Forcing the primal active-set fallback (no PDAS iterations) gives the same optimum."""
    g = torch.Generator().manual_seed(7)
    a = torch.randn(32, 16, 2, generator=g, dtype=torch.float64) * 1.5
    hist = torch.zeros(32, 3, 2, dtype=torch.float64)
    fast = TrajectoryOptimizer(16, 2, jerk_weight=1000.0, low=-1.0, high=1.0)
    safe = TrajectoryOptimizer(16, 2, jerk_weight=1000.0, low=-1.0, high=1.0, max_iter=0, max_closed_form=0)
    x, info = safe.solve(a, hist)
    assert info.num_fallback == info.num_constrained > 0
    torch.testing.assert_close(x, fast(a, hist), atol=1e-8, rtol=0)
    ref = reference_qp(a[0, :, 0].numpy(), np.zeros(3), 3, {3: 1000.0}, -1.0, 1.0)
    np.testing.assert_allclose(x[0, :, 0].numpy(), ref, atol=1e-8)


@pytest.mark.parametrize("amplitude", [1.05, 1.3, 2.0])
def test_closed_form_pdas_and_fallback_give_the_same_optimum(amplitude):
    """Every constrained problem solved three ways: one or two bound entries held in closed form (the default,
    PDAS for the rest), PDAS alone, the primal fallback alone; all agree with the independent solver. The
    amplitudes give optima with one or two bound entries (closed form) and with more (PDAS)."""
    g = torch.Generator().manual_seed(3)
    B, H, A = 24, 16, 3
    t = torch.arange(-3, H, dtype=torch.float64) / H
    y = amplitude * torch.sin((1 + 2 * torch.rand(B, 1, A, generator=g, dtype=torch.float64)) * t[None, :, None]
                              + 6.3 * torch.rand(B, 1, A, generator=g, dtype=torch.float64))
    hist, a = y[:, :3].clamp(-0.99, 0.99), y[:, 3:] + 0.02 * torch.randn(B, H, A, generator=g, dtype=torch.float64)
    kw = dict(jerk_weight=10.0, low=-1.0, high=1.0, max_joint_step=0.25)
    x, info = TrajectoryOptimizer(H, A, **kw).solve(a, hist)
    x_pdas, info_pdas = TrajectoryOptimizer(H, A, max_closed_form=0, **kw).solve(a, hist)
    x_fb, info_fb = TrajectoryOptimizer(H, A, max_closed_form=0, max_iter=0, **kw).solve(a, hist)
    assert info.num_constrained == info_pdas.num_constrained == info_fb.num_fallback > 0
    assert info.num_closed_form > 0 and info_pdas.num_closed_form == 0
    torch.testing.assert_close(x, x_pdas, atol=1e-9, rtol=0)
    torch.testing.assert_close(x, x_fb, atol=1e-9, rtol=0)
    bound = ((x - 1).abs() < 1e-9) | ((x + 1).abs() < 1e-9)
    counts = bound.sum(1)  # bound entries per (element, dim) problem
    if amplitude == 2.0:
        assert int(counts.max()) >= 3 and info.num_closed_form < info.num_constrained  # PDAS solved the rest
    for b in range(0, B, 3):
        for d in range(A):
            ref = reference_qp(a[b, :, d].numpy(), hist[b, :, d].numpy(), 3, {3: 10.0}, -1.0, 1.0, 0.25)
            np.testing.assert_allclose(x[b, :, d].numpy(), ref, atol=1e-9)


def test_closed_form_keeps_fixed_entries_and_accepts_only_kkt_points():
    """A pinned first action (max_joint_step=0: low == high at step 0) must be in every accepted set; with
    one or two entries held, the accepted candidate is the independent solver's optimum."""
    g = torch.Generator().manual_seed(5)
    B, H, A = 16, 8, 2
    a = torch.randn(B, H, A, generator=g, dtype=torch.float64) * 1.2
    hist = (torch.rand(B, 3, A, generator=g, dtype=torch.float64) - 0.5)
    opt = TrajectoryOptimizer(H, A, jerk_weight=5.0, low=-1.0, high=1.0, max_joint_step=0.0)
    x, info = opt.solve(a, hist)
    assert info.num_closed_form > 0
    torch.testing.assert_close(x[:, 0], hist[:, -1])  # pinned
    for b in range(B):
        for d in range(A):
            # BVLS needs low < high: pinned to within 1e-10 (moves the optimum by about as much)
            ref = reference_qp(a[b, :, d].numpy(), hist[b, :, d].numpy(), 3, {3: 5.0}, -1.0, 1.0, 1e-10)
            np.testing.assert_allclose(x[b, :, d].numpy(), ref, atol=1e-9)
    with pytest.raises(ValueError, match="max_closed_form must be 0, 1 or 2"):
        TrajectoryOptimizer(H, A, max_closed_form=3)


@pytest.mark.parametrize("shared", [True, False])
@pytest.mark.parametrize("max_closed_form", [0, 1, 2])
def test_box_qp_solver_matches_bounded_least_squares(shared, max_closed_form):
    """``solve_box_qp`` on random SPD problems (shared and per-problem matrices, some entries fixed)
    against scipy's BVLS on the equivalent least squares ``||Lᵀx - L⁻¹r||²`` (``M = LLᵀ``)."""
    from torchrl_grrl.deploy.box_qp import solve_box_qp

    rng = np.random.default_rng(3)
    m, H = 40, 7
    mats = []
    for _ in range(1 if shared else m):
        q = rng.standard_normal((H, H))
        mats.append(np.eye(H) + q @ q.T)
    M = mats[0] if shared else np.stack(mats)
    minv = np.linalg.inv(M)
    r = rng.standard_normal((m, H)) * 3
    low, high = np.full((m, H), -1.0), np.full((m, H), 1.0)
    high[:, 2] = np.inf  # an entry without an upper bound
    low[::5, 4] = high[::5, 4] = 0.3  # fixed entries
    out = solve_box_qp(M, minv, r, low, high, max_closed_form=max_closed_form)
    assert 0 < out.num_closed_form < m if max_closed_form else out.num_closed_form == 0
    for k in range(m):
        Mk = M if shared else M[k]
        # fixed entries substituted, the free ones by BVLS on the reduced problem
        free, fix = low[k] < high[k], low[k] == high[k]
        ref = low[k].copy()
        L = np.linalg.cholesky(Mk[np.ix_(free, free)])
        rf = r[k][free] - Mk[np.ix_(free, fix)] @ low[k][fix]
        ref[free] = lsq_linear(L.T, np.linalg.solve(L, rf), bounds=(low[k][free], high[k][free]),
                               method="bvls", tol=1e-14).x
        np.testing.assert_allclose(out.x[k], ref, atol=1e-7)
    assert out.kkt_residual < 1e-9


def test_bound_constrained_solves_refuse_gradients():
    opt = TrajectoryOptimizer(8, 2, jerk_weight=10.0, low=-0.5, high=0.5)
    chunk = torch.linspace(-1, 1, 8)[:, None].expand(8, 2).clone().requires_grad_(True)
    with pytest.raises(RuntimeError, match="not differentiable"):
        opt(chunk[None])
    with torch.no_grad():
        assert (opt(chunk[None]).abs() <= 0.5).all()
    inside = (0.1 * chunk).detach().requires_grad_(True)  # no bound active: the matrix product, differentiable
    opt(inside[None]).sum().backward()
    assert inside.grad is not None


@pytest.mark.parametrize(
    "xu, held",
    [
        # the most violated entry (0) is not held at the optimum; the next one (1) alone is
        ([-1.029, -1.028, -1.004, -0.957, -0.885, -0.789, -0.672, -0.543, -0.398, -0.247, -0.079, 0.08,
          0.246, 0.4, 0.547, 0.676], [1]),
        # the optimum holds the most violated entry (3) and one (0) that only holding 3 pushes out: its
        # multiplier's sign is judged at the lower bound it is held at, not by the sign of xu_0 - low
        ([-0.991, -1.048, -1.079, -1.098, -1.08, -1.049, -0.984, -0.913, -0.812, -0.695, -0.568, -0.426,
          -0.281, -0.124, 0.035, 0.189], [0, 3]),
    ],
)
def test_closed_form_settles_optima_the_greedy_pair_misses(xu, held):
    """Two shapes of one- and two-entry optima that PDAS used to solve (2 and 5 iterations): the closed form
    settles them, and the solution is the independent solver's."""
    from torchrl_grrl.deploy.box_qp import solve_box_qp

    opt = TrajectoryOptimizer(16, 1, jerk_weight=10.0)
    M, minv = opt._m[0, 0].numpy(), opt._minv[0, 0].numpy()
    xu = np.array([xu])
    r, low, high = xu @ M, -np.ones((1, 16)), np.ones((1, 16))
    out = solve_box_qp(M, minv, r, low, high, xu)
    assert out.num_closed_form == 1 and out.pdas_iterations == 0
    L = np.linalg.cholesky(M)
    ref = lsq_linear(L.T, np.linalg.solve(L, r[0]), bounds=(low[0], high[0]), method="bvls", tol=1e-14).x
    np.testing.assert_allclose(out.x[0], ref, atol=1e-12)
    assert np.flatnonzero(np.isclose(np.abs(out.x[0]), 1.0, rtol=0, atol=1e-12)).tolist() == held


def same_statistics(info, ref):
    """Equal counts; the KKT residual (round-off of an optimum) within round-off."""
    fields = ("num_problems", "num_constrained", "active_set_iterations", "num_fallback", "num_closed_form")
    return all(getattr(info, f) == getattr(ref, f) for f in fields) and abs(info.kkt_residual - ref.kkt_residual) < 1e-9


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize(
    "kwargs",
    [
        dict(jerk_weight=10.0, low=-1.0, high=1.0, max_joint_step=0.25),
        dict(jerk_weight=10.0, acceleration_weight=1.0, low=-1.0, high=torch.linspace(0.6, 1.0, 5),
             max_joint_step=0.3, max_joint_velocity_change=0.6),
        dict(jerk_weight=10.0, low=torch.linspace(-1.0, -0.8, 12)[:, None].expand(12, 5), high=1.0),
        dict(velocity_weight=2.0, low=-1.0, high=1.0, max_joint_step=0.2),  # one history entry
        dict(jerk_weight=10.0),  # no bounds
    ],
)
def test_cpu_time_major_path_matches_the_general_path(kwargs, dtype, monkeypatch):
    """CPU chunks with full histories take the time-major NumPy bookkeeping; the general path (what other
    devices and partial histories run) gives the same chunks and the same solve statistics."""
    calls = []
    time_major = TrajectoryOptimizer._solve_time_major
    monkeypatch.setattr(TrajectoryOptimizer, "_solve_time_major",
                        lambda self, *args: calls.append(1) or time_major(self, *args))
    g = torch.Generator().manual_seed(11)
    B, H, A = 40, 12, 5
    t = torch.arange(-4, H, dtype=torch.float64) / H
    y = 1.15 * torch.sin((1 + 2 * torch.rand(B, 1, A, generator=g, dtype=torch.float64)) * t[None, :, None]
                         + 6.3 * torch.rand(B, 1, A, generator=g, dtype=torch.float64))
    hist = y[:, :4].clamp(-0.75, 0.75).to(dtype)
    chunk = (y[:, 4:] + 0.02 * torch.randn(B, H, A, generator=g, dtype=torch.float64)).to(dtype)
    opt = TrajectoryOptimizer(H, A, **kwargs)
    x, info = opt.solve(chunk, hist)
    assert calls == [1]
    opt._time_major = False
    x_ref, info_ref = opt.solve(chunk, hist)
    assert calls == [1]
    assert x.is_contiguous() and x.dtype == dtype and x.shape == chunk.shape
    torch.testing.assert_close(x, x_ref, atol=4e-6 if dtype == torch.float32 else 1e-12, rtol=0)  # the one product may round otherwise
    assert same_statistics(info, info_ref)
    if "low" in kwargs:
        assert info.num_constrained > 0


def test_cpu_time_major_path_errors_and_gradients():
    """The time-major path raises what the general path raises, and stays differentiable where no bound is
    active."""
    opt = TrajectoryOptimizer(8, 2, jerk_weight=10.0, low=-0.5, high=0.5, max_joint_step=0.1)
    hist = torch.zeros(3, 3, 2)
    with pytest.raises(ValueError, match="non-finite"):
        opt(torch.full((3, 8, 2), math.nan), hist)
    messages = []
    for time_major in (True, False):
        opt._time_major = time_major
        with pytest.raises(ValueError, match="infeasible") as err:
            opt(torch.zeros(3, 8, 2), torch.full((3, 3, 2), 0.7))  # 0.2 outside the box, steps of 0.1
        messages.append(str(err.value))
    assert messages[0] == messages[1]
    opt._time_major = True
    chunk = torch.linspace(-1, 1, 8)[:, None].expand(8, 2).clone().requires_grad_(True)
    with pytest.raises(RuntimeError, match="not differentiable"):
        opt(chunk[None], torch.zeros(1, 3, 2))
    inside = (0.01 * chunk).detach().requires_grad_(True)
    opt(inside[None], torch.zeros(1, 3, 2)).sum().backward()
    assert inside.grad is not None and torch.isfinite(inside.grad).all()


def test_cpu_time_major_path_matches_the_general_path_on_random_configurations():
    """Random horizons, dimensions, weights, rotation groups and every bound kind: the time-major path gives
    the general path's chunks (float32 within a few ulp: the one product may round otherwise), raises the same
    errors and reports the same solve statistics."""
    rng = np.random.default_rng(0)
    worst, compared = {torch.float32: 0.0, torch.float64: 0.0}, 0
    for trial in range(80):
        H, rot = int(rng.choice([2, 4, 8, 16])), bool(rng.random() < 0.3)
        P = int(rng.integers(1, 7))
        A = P + (3 if rot else 0)

        def per_dim(v):  # rotation groups carry no bounds
            t = torch.full((A,), v)
            t[P:] = math.inf if v > 0 else -math.inf
            return t

        kw = dict(jerk_weight=float(rng.choice([0.0, 0.5, 10.0, 300.0])),
                  acceleration_weight=float(rng.choice([0.0, 1.0])), velocity_weight=float(rng.choice([0.0, 2.0])))
        if not any(kw.values()):
            kw["velocity_weight"] = 1.0
        if rng.random() < 0.8:
            kw.update(low=per_dim(-rng.uniform(0.6, 1.0)), high=per_dim(rng.uniform(0.6, 1.0)))
        if rng.random() < 0.5:
            kw["max_joint_step"] = per_dim(rng.uniform(0.1, 0.5))
        if rng.random() < 0.3:
            kw["max_joint_velocity_change"] = per_dim(rng.uniform(0.2, 0.8))
        if rot:
            kw["rotation_vectors"] = [tuple(range(P, A))]
        opt = TrajectoryOptimizer(H, A, **kw)
        K, dtype, B = opt.history_length, [torch.float32, torch.float64][trial % 2], int(rng.choice([1, 3, 17, 64]))
        g = torch.Generator().manual_seed(trial)
        t = torch.arange(-K, H, dtype=torch.float64) / H
        y = rng.uniform(0.8, 1.5) * torch.sin((1 + 2 * torch.rand(B, 1, A, generator=g, dtype=torch.float64))
                                              * t[None, :, None] + 6.3 * torch.rand(B, 1, A, generator=g, dtype=torch.float64))
        hist = y[:, :K].clamp(-0.55, 0.55).to(dtype)
        chunk = (y[:, K:] + 0.02 * torch.randn(B, H, A, generator=g, dtype=torch.float64)).to(dtype)
        out = []
        for time_major in (True, False):
            opt._time_major = time_major
            try:
                out.append(opt.solve(chunk, hist))
            except ValueError as err:  # infeasible continuity bounds: the same message from both
                out.append(str(err))
        if isinstance(out[0], str) or isinstance(out[1], str):
            assert out[0] == out[1]
            continue
        (x, info), (x_ref, info_ref) = out
        assert same_statistics(info, info_ref)
        worst[dtype] = max(worst[dtype], (x - x_ref).abs().max().item())
        compared += 1
    assert compared >= 60
    assert worst[torch.float32] < 4e-6 and worst[torch.float64] < 1e-13
