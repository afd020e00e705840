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
    d = b.mean(axis=0) - a.mean(axis=0)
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
