"""Statistics of the evaluation protocol: per-seed rates, a bootstrap CI over seeds and layouts, paired tests.

A row of the results table is a matrix ``m`` of shape ``[seeds, layouts]``: ``m[s, j]`` is 1 when the
policy trained with seed ``s`` succeeded on evaluation layout ``j`` (every row is evaluated on the
same layouts, so column ``j`` means the same layout in every row). Plain numpy; no torch.

* :func:`per_seed_rates`: the success rate of each training seed, ``m.mean(1)``.
* :func:`bootstrap_ci`: percentile interval of the mean under a two-level bootstrap -- resample the
  seeds with replacement, then the layouts with replacement (one layout resample shared by the
  resampled seeds, since the layouts are crossed with the seeds, not nested in them). Both sources
  of variation -- which seeds were trained, which layouts were drawn -- widen the interval.
* :func:`paired_test`: two rows on the same layouts; per layout, the success averaged over each row's
  seeds, ``d_j = mean_s b[s, j] - mean_s a[s, j]``; statistic ``mean_j d_j``; a two-sided sign-flip
  permutation test (under H0 the two rows' labels are exchangeable on each layout, so each ``d_j`` is
  as likely to have the other sign). Exact enumeration over the layouts with ``d_j != 0`` when there
  are at most :data:`EXACT_MAX` of them, else Monte Carlo with the ``(1 + hits) / (1 + draws)``
  estimate. With one seed per row and 0/1 outcomes the exact test is the exact McNemar test (binomial
  on the discordant layouts). It holds each row's trained policies fixed: it asks whether *these*
  policies differ on the layout distribution, not whether another training seed would.
* :func:`seed_permutation_test`: the training-seed-level counterpart -- the per-seed rates of the two
  rows pooled, every split into groups of the two rows' sizes enumerated (two-sided, exact). It
  counts the seed-to-seed spread; with 3 + 3 seeds its smallest possible p is 2 / C(6, 3) = 0.1.

Over several demo sets (the same protocol repeated with independent demonstrations, ``seed=k``; every
set evaluated on the same layouts), a row is a list of such matrices, one per set:

* :func:`hierarchical_bootstrap_ci`: resample the sets, then the seeds within each drawn set, then the
  layouts (one resample shared by every set and seed); the statistic is the mean over the drawn sets
  of each set's mean, so every set weighs the same whatever its seed count.
* :func:`paired_test_over_sets`: per layout, the difference of the rows averaged over each set's seeds
  and then over the sets; the sign-flip test of :func:`paired_test` on those differences (the sets and
  the trained policies held fixed).
* :func:`stratified_seed_permutation_test`: the seed-level test with the rows' labels permuted within
  each set only (the set is a block: a demo set that is easy for both rows does not count as a row
  effect); statistic the mean over sets of each set's difference of mean per-seed rates.
* :func:`set_sign_test`: the demo-set-level test -- an exact sign-flip test of the per-set
  differences; with K sets its smallest p is 2 / 2**K (0.5 for two sets: it can show that sets
  disagree, never confirm an effect).
* :func:`variance_components`: where a row's spread comes from -- the layout sampling error of one
  trained policy's rate, the training seeds within a set, the demo sets beyond what their seeds explain.
* :func:`sets_needed`: how many demo sets a set-level test would need to see a difference of the size
  observed, at the spread the per-set differences showed (a normal approximation: a planning figure).
"""
from __future__ import annotations

import itertools
import math
from typing import Sequence

import numpy as np

#: the largest number of non-zero paired differences enumerated exactly (2**16 sign patterns)
EXACT_MAX = 16


def success_matrix(per_seed_records: Sequence[Sequence[dict]], key: str = "success") -> np.ndarray:
    """``[seeds, layouts]`` float array of ``record[key]`` from each seed's per-episode records.

    Records are ordered by their ``"layout"`` field (their position when they have none); every seed
    must cover the same layouts."""
    if not per_seed_records:
        raise ValueError("success_matrix: no seeds.")
    rows, layouts = [], None
    for s, recs in enumerate(per_seed_records):
        idx = [int(r.get("layout", j)) for j, r in enumerate(recs)]
        if layouts is None:
            layouts = sorted(idx)
        elif sorted(idx) != layouts:
            raise ValueError(f"success_matrix: seed {s} covers other layouts than seed 0 "
                             f"({len(idx)} vs {len(layouts)} episodes); rows must be evaluated on the same layouts.")
        by_layout = dict(zip(idx, recs))
        rows.append([float(bool(by_layout[j][key])) for j in layouts])
    return np.asarray(rows, dtype=float)


def per_seed_rates(m: np.ndarray) -> list[float]:
    """The success rate of every seed (row of ``m``)."""
    return [float(x) for x in np.asarray(m, dtype=float).mean(axis=1)]


def bootstrap_ci(m: np.ndarray, *, n_boot: int = 10_000, level: float = 0.95, seed: int = 0) -> tuple[float, float]:
    """Percentile ``level`` interval of ``m.mean()``: resample seeds, then layouts (see the module doc)."""
    m = np.asarray(m, dtype=float)
    if m.ndim != 2 or m.size == 0:
        raise ValueError(f"bootstrap_ci: m must be a non-empty [seeds, layouts] array, got shape {m.shape}.")
    k, n = m.shape
    rng = np.random.default_rng(seed)
    stats = np.empty(n_boot)
    chunk = max(1, 2_000_000 // (k * n))  # bound the memory of one vectorised block
    for start in range(0, n_boot, chunk):
        b = min(chunk, n_boot - start)
        si = rng.integers(0, k, size=(b, k))
        lj = rng.integers(0, n, size=(b, n))
        stats[start: start + b] = m[si[:, :, None], lj[:, None, :]].mean(axis=(1, 2))
    alpha = (1.0 - level) / 2
    lo, hi = np.quantile(stats, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def paired_test(a: np.ndarray, b: np.ndarray, *, n_perm: int = 100_000, seed: int = 0) -> dict:
    """Two-sided sign-flip permutation test of row ``b`` against row ``a`` on the same layouts.

    Args:
        a, b: ``[seeds, layouts]`` outcome arrays (the seed counts may differ, the layouts may not).

    Returns ``{"p", "diff" (mean over layouts of b - a), "layouts", "nonzero" (layouts with d != 0),
    "method" ("exact" or "monte_carlo"), "draws"}``.
    """
    a, b = np.atleast_2d(np.asarray(a, dtype=float)), np.atleast_2d(np.asarray(b, dtype=float))
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"paired_test: the rows cover different numbers of layouts ({a.shape[1]} vs {b.shape[1]}).")
    return sign_flip_test(b.mean(axis=0) - a.mean(axis=0), n_perm=n_perm, seed=seed)


def sign_flip_test(d, *, n_perm: int = 100_000, seed: int = 0) -> dict:
    """Two-sided sign-flip permutation test of ``mean(d) = 0`` for paired differences ``d`` (one per layout).

    Returns the dict of :func:`paired_test` (``"layouts"`` is ``len(d)``)."""
    d = np.asarray(d, dtype=float).ravel()
    n = d.size
    observed = abs(d.sum())
    nz = d[np.abs(d) > 1e-12]
    tol = 1e-9 * max(1.0, observed)
    if nz.size == 0:
        return {"p": 1.0, "diff": 0.0, "layouts": n, "nonzero": 0, "method": "exact", "draws": 1}
    if nz.size <= EXACT_MAX:
        signs = np.array(list(itertools.product((1.0, -1.0), repeat=nz.size)))
        sums = np.abs(signs @ nz)
        p = float(np.mean(sums >= observed - tol))
        method, draws = "exact", len(signs)
    else:
        rng = np.random.default_rng(seed)
        hits, done = 0, 0
        while done < n_perm:
            m = min(20_000, n_perm - done)
            signs = rng.choice((1.0, -1.0), size=(m, nz.size))
            hits += int(np.sum(np.abs(signs @ nz) >= observed - tol))
            done += m
        p = (1 + hits) / (1 + n_perm)
        method, draws = "monte_carlo", n_perm
    return {"p": float(min(1.0, p)), "diff": float(d.mean()), "layouts": n, "nonzero": int(nz.size),
            "method": method, "draws": int(draws)}


def seed_permutation_test(a: np.ndarray, b: np.ndarray) -> dict:
    """Exact two-sided permutation test of the mean per-seed rate of row ``b`` against row ``a``.

    Args:
        a, b: ``[seeds, layouts]`` outcome arrays (any seed counts; the rates are per seed, so the
            layouts only need to be the same for the rates to be comparable).

    Returns ``{"p", "diff" (mean of b's seed rates - mean of a's), "seeds": [k_a, k_b], "splits"
    (the number of splits enumerated), "min_p" (the smallest p any data could give)}``.
    """
    ra = np.atleast_2d(np.asarray(a, dtype=float)).mean(axis=1)
    rb = np.atleast_2d(np.asarray(b, dtype=float)).mean(axis=1)
    ka, kb = ra.size, rb.size
    pooled = np.concatenate([ra, rb])
    observed = abs(rb.mean() - ra.mean())
    tol = 1e-9 * max(1.0, observed)
    hits = total = 0
    for idx in itertools.combinations(range(ka + kb), kb):
        mask = np.zeros(ka + kb, dtype=bool)
        mask[list(idx)] = True
        hits += abs(pooled[mask].mean() - pooled[~mask].mean()) >= observed - tol
        total += 1
    # a split and its mirror image give the same |statistic|: the observed split and its mirror (when
    # the sizes are equal) always count, so the smallest p is 2 / total there and 1 / total otherwise
    min_p = (2 if ka == kb else 1) / total
    return {"p": float(hits / total), "diff": float(rb.mean() - ra.mean()), "seeds": [int(ka), int(kb)],
            "splits": int(total), "min_p": float(min_p)}


def mcnemar_exact(discordant_b: int, discordant_c: int) -> float:
    """Two-sided exact McNemar p-value: ``2 * P(X <= min(b, c))``, ``X ~ Binomial(b + c, 1/2)``, capped at 1."""
    n, k = discordant_b + discordant_c, min(discordant_b, discordant_c)
    if n == 0:
        return 1.0
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n)


def _check_sets(name: str, sets) -> list[np.ndarray]:
    out = [np.atleast_2d(np.asarray(m, dtype=float)) for m in sets]
    if not out:
        raise ValueError(f"{name}: no demo sets.")
    widths = {m.shape[1] for m in out}
    if len(widths) != 1 or any(m.size == 0 for m in out):
        raise ValueError(f"{name}: every set must be a non-empty [seeds, layouts] array over the same layouts, "
                         f"got shapes {[m.shape for m in out]}.")
    return out


def hierarchical_bootstrap_ci(sets, *, n_boot: int = 10_000, level: float = 0.95, seed: int = 0) -> tuple[float, float]:
    """Percentile interval of the mean over demo sets of each set's mean success (see the module doc).

    Args:
        sets: one ``[seeds, layouts]`` array per demo set (seed counts may differ, layouts may not).
    """
    sets = _check_sets("hierarchical_bootstrap_ci", sets)
    K, n = len(sets), sets[0].shape[1]
    rng = np.random.default_rng(seed)
    stats_ = np.empty(n_boot)
    chunk = max(1, 2_000_000 // (K * max(m.shape[0] for m in sets) * n))
    for start in range(0, n_boot, chunk):
        b = min(chunk, n_boot - start)
        ki = rng.integers(0, K, size=(b, K))
        lj = rng.integers(0, n, size=(b, n))
        total = np.zeros(b)
        for d in range(K):  # every draw of a set resamples its seeds anew (a set drawn twice is two draws)
            for k, m in enumerate(sets):
                rows = np.flatnonzero(ki[:, d] == k)
                si = rng.integers(0, m.shape[0], size=(rows.size, m.shape[0]))
                # set k's resampled mean in the bootstrap samples whose draw d is set k
                total[rows] += m[si[:, :, None], lj[rows, None, :]].mean(axis=(1, 2))
        stats_[start: start + b] = total / K
    alpha = (1.0 - level) / 2
    lo, hi = np.quantile(stats_, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def paired_test_over_sets(pairs, *, n_perm: int = 100_000, seed: int = 0) -> dict:
    """Layout-paired test of row ``b`` against row ``a`` pooled over demo sets.

    Args:
        pairs: one ``(a, b)`` per demo set, each a ``[seeds, layouts]`` array, every set on the same layouts.

    Returns :func:`sign_flip_test`'s dict on ``d_j = mean_k (mean_s b_k[s, j] - mean_s a_k[s, j])``, with
    ``"sets"`` (K) added.
    """
    pairs = list(pairs)
    a_sets = _check_sets("paired_test_over_sets", [a for a, _ in pairs])
    b_sets = _check_sets("paired_test_over_sets", [b for _, b in pairs])
    if a_sets[0].shape[1] != b_sets[0].shape[1]:
        raise ValueError(f"paired_test_over_sets: the rows cover different numbers of layouts "
                         f"({a_sets[0].shape[1]} vs {b_sets[0].shape[1]}).")
    d = np.mean([b.mean(axis=0) - a.mean(axis=0) for a, b in zip(a_sets, b_sets)], axis=0)
    return {**sign_flip_test(d, n_perm=n_perm, seed=seed), "sets": len(pairs)}


#: the most within-set label assignments enumerated exactly by :func:`stratified_seed_permutation_test`
STRATIFIED_EXACT_MAX = 200_000


def stratified_seed_permutation_test(pairs, *, n_perm: int = 100_000, seed: int = 0) -> dict:
    """Seed-level permutation test of row ``b`` against row ``a``, the labels permuted within each demo set.

    Args:
        pairs: one ``(a, b)`` per demo set, each a ``[seeds, layouts]`` array.

    Returns ``{"p", "diff" (mean over sets of mean(b's seed rates) - mean(a's)), "sets", "assignments"
    (enumerated or drawn), "method" ("exact" or "monte_carlo"), "min_p" (exact: the smallest p any data
    could give)}``.
    """
    blocks, equal = [], []
    for a, b in pairs:
        ra = np.atleast_2d(np.asarray(a, dtype=float)).mean(axis=1)
        rb = np.atleast_2d(np.asarray(b, dtype=float)).mean(axis=1)
        equal.append(ra.size == rb.size)
        pooled = np.concatenate([ra, rb])
        # every way to pick which of the pooled seeds carry row b's label: the set's difference under each
        splits = []
        for idx in itertools.combinations(range(pooled.size), rb.size):
            mask = np.zeros(pooled.size, dtype=bool)
            mask[list(idx)] = True
            splits.append(pooled[mask].mean() - pooled[~mask].mean())
        blocks.append((float(rb.mean() - ra.mean()), np.asarray(splits)))
    if not blocks:
        raise ValueError("stratified_seed_permutation_test: no demo sets.")
    K = len(blocks)
    observed = abs(sum(o for o, _ in blocks) / K)
    tol = 1e-9 * max(1.0, observed)
    total = math.prod(len(s) for _, s in blocks)
    if total <= STRATIFIED_EXACT_MAX:
        sums = np.zeros(1)
        for _, s in blocks:  # every combination of the sets' splits (outer sum)
            sums = (sums[:, None] + s[None, :]).ravel()
        stat = np.abs(sums / K)
        p, method, draws = float(np.mean(stat >= observed - tol)), "exact", total
        # the observed assignment always counts, and so does its mirror image (every set's labels swapped)
        # when every set has as many seeds on each side: the smallest p any data can give
        min_p = (2 if all(eq for eq in equal) else 1) / total
    else:
        rng = np.random.default_rng(seed)
        draws_ = np.zeros(n_perm)
        for _, s in blocks:
            draws_ += s[rng.integers(0, len(s), size=n_perm)]
        hits = int(np.sum(np.abs(draws_ / K) >= observed - tol))
        p, method, draws, min_p = (1 + hits) / (1 + n_perm), "monte_carlo", n_perm, 1 / (1 + n_perm)
    return {"p": float(min(1.0, p)), "diff": float(sum(o for o, _ in blocks) / K), "sets": K,
            "assignments": int(draws), "method": method, "min_p": float(min_p)}


def set_sign_test(diffs) -> dict:
    """Exact two-sided sign-flip test of the per-demo-set differences ``diffs`` (one per set).

    Returns ``{"p", "diff" (their mean), "sets", "agree" (sets whose difference has the mean's sign),
    "min_p" (2 / 2**K: the smallest p K sets can give)}``."""
    d = np.asarray(diffs, dtype=float).ravel()
    if d.size == 0:
        raise ValueError("set_sign_test: no demo sets.")
    K = d.size
    t = sign_flip_test(d)
    sign = np.sign(d.mean())
    agree = int(np.sum(np.sign(d) == sign)) if sign != 0 else 0
    return {"p": t["p"], "diff": float(d.mean()), "sets": int(K), "agree": agree, "min_p": float(2 / 2 ** K)}


def variance_components(sets) -> dict:
    """Standard deviations (in success fraction) of a row's rates at the three levels of the protocol.

    Args:
        sets: one ``[seeds, layouts]`` array per demo set.

    Returns ``{"layout_sd"``: the sampling error of one trained policy's rate over the layouts,
    ``sqrt(mean over policies of r (1 - r) / (L - 1))``; ``"seed_sd"``: the spread of the per-seed rates
    within a set, pooled over the sets (``None`` with one seed per set); ``"set_sd"``: the spread of the
    per-set means (``None`` with one set); ``"set_sd_beyond_seeds"``: what of it the seeds do not explain,
    ``sqrt(max(0, var(set means) - seed_sd**2 / seeds))`` (``None`` where either is)}``.
    """
    sets = _check_sets("variance_components", sets)
    L = sets[0].shape[1]
    rates = [m.mean(axis=1) for m in sets]
    flat = np.concatenate(rates)
    layout_sd = float(np.sqrt(np.mean(flat * (1 - flat)) / (L - 1))) if L > 1 else None
    df = sum(r.size - 1 for r in rates)
    seed_var = sum(float(((r - r.mean()) ** 2).sum()) for r in rates) / df if df else None
    means = np.array([r.mean() for r in rates])
    set_var = float(means.var(ddof=1)) if means.size > 1 else None
    beyond = None
    if set_var is not None and seed_var is not None:
        per_set_seeds = np.mean([1.0 / r.size for r in rates])  # the mean of 1/S: seed counts may differ
        beyond = float(np.sqrt(max(0.0, set_var - seed_var * per_set_seeds)))
    return {"layout_sd": layout_sd, "seed_sd": None if seed_var is None else float(np.sqrt(seed_var)),
            "set_sd": None if set_var is None else float(np.sqrt(set_var)), "set_sd_beyond_seeds": beyond}


def sets_needed(diffs, *, alpha: float = 0.05, power: float = 0.8) -> float | None:
    """Demo sets a two-sided set-level test at ``alpha`` needs to detect the mean of ``diffs`` with ``power``.

    ``diffs`` are the per-set differences between two rows; with their mean ``d`` and standard deviation
    ``s`` the normal approximation gives ``((z_{1-alpha/2} + z_power) s / |d|)**2`` (rounded up), and never
    fewer than the sets :func:`set_sign_test` needs to go below ``alpha`` at all (``2 / 2**K < alpha``:
    6 at 0.05). ``inf`` when the mean is 0, ``None`` with fewer than 2 sets (no spread to read). A planning
    figure from the observed spread, not a test.
    """
    from statistics import NormalDist

    d = np.asarray(diffs, dtype=float).ravel()
    if d.size < 2:
        return None
    mean, sd = abs(float(d.mean())), float(d.std(ddof=1))
    if mean == 0:
        return math.inf
    z = NormalDist().inv_cdf(1 - alpha / 2) + NormalDist().inv_cdf(power)
    floor = math.floor(math.log2(2 / alpha)) + 1  # the smallest K with 2 / 2**K < alpha
    return float(max(floor, math.ceil((z * sd / mean) ** 2)))
