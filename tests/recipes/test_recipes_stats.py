"""The evaluation statistics (recipes/shoelace/stats.py) against hand-computed cases."""
import itertools
import math

import numpy as np
import pytest

from recipes.shoelace import stats


def test_success_matrix_orders_by_layout_and_refuses_different_layouts():
    recs = [[{"layout": 1, "success": True}, {"layout": 0, "success": False}],
            [{"layout": 0, "success": True}, {"layout": 1, "success": True}]]
    np.testing.assert_array_equal(stats.success_matrix(recs), [[0.0, 1.0], [1.0, 1.0]])
    with pytest.raises(ValueError, match="same layouts"):
        stats.success_matrix([recs[0], [{"layout": 0, "success": True}]])


def test_per_seed_rates():
    assert stats.per_seed_rates(np.array([[1, 0, 0, 1], [1, 1, 1, 1]])) == [0.5, 1.0]


def test_paired_test_one_seed_is_the_exact_mcnemar_test():
    # b succeeds where a failed on 3 layouts, never the other way: 3 discordant pairs, all one way.
    # Exact two-sided: the sign patterns of (1, 1, 1) with |sum| >= 3 are 2 of 8 -> p = 0.25 = 2 * 0.5^3.
    a = np.array([[0, 0, 0, 1, 0]])
    b = np.array([[1, 1, 1, 1, 0]])
    t = stats.paired_test(a, b)
    assert t["method"] == "exact" and t["nonzero"] == 3 and t["layouts"] == 5
    assert t["p"] == pytest.approx(0.25)
    assert t["diff"] == pytest.approx(3 / 5)
    assert stats.mcnemar_exact(3, 0) == pytest.approx(0.25)
    # 6 vs 1 discordant: McNemar 2 * (1 + 7) / 128 = 0.125
    a = np.array([[0] * 6 + [1] + [1] * 3])
    b = np.array([[1] * 6 + [0] + [1] * 3])
    assert stats.paired_test(a, b)["p"] == pytest.approx(0.125)
    assert stats.mcnemar_exact(6, 1) == pytest.approx(0.125)


def test_paired_test_averages_over_each_rows_seeds_first():
    # per-layout means: a = [1, .5, 0], b = [1, 1, 1] -> d = [0, .5, 1]; the non-zero (.5, 1) signed:
    # |sums| = 1.5, .5, .5, 1.5 -> two of four reach the observed 1.5: p = 0.5
    a = np.array([[1, 0, 0], [1, 1, 0]])
    b = np.array([[1, 1, 1], [1, 1, 1], [1, 1, 1]])  # seed counts may differ
    t = stats.paired_test(a, b)
    assert t["p"] == pytest.approx(0.5) and t["diff"] == pytest.approx(0.5) and t["nonzero"] == 2
    assert stats.paired_test(b, a)["p"] == pytest.approx(0.5)  # two-sided: symmetric
    assert stats.paired_test(a, a)["p"] == 1.0
    with pytest.raises(ValueError, match="layouts"):
        stats.paired_test(a, b[:, :2])


def test_paired_test_monte_carlo_beyond_the_exact_limit():
    n = stats.EXACT_MAX + 14  # 30 layouts, all better: exact p would be 2 / 2^30
    t = stats.paired_test(np.zeros((1, n)), np.ones((1, n)), n_perm=20_000)
    assert t["method"] == "monte_carlo"
    assert t["p"] == pytest.approx(1 / 20_001)  # no draw reaches the observed sum
    # half better, half worse: a difference of 0 is never significant
    a = np.array([[0, 1] * 15])
    assert stats.paired_test(a, 1 - a, n_perm=5000)["p"] == pytest.approx(1.0)


def test_exact_enumeration_agrees_with_brute_force():
    rng = np.random.default_rng(3)
    a, b = rng.integers(0, 2, (2, 9)), rng.integers(0, 2, (3, 9))
    d = b.mean(0) - a.mean(0)
    obs = abs(d.sum())
    brute = np.mean([abs(np.dot(s, d)) >= obs - 1e-9 for s in itertools.product((1, -1), repeat=9)])
    assert stats.paired_test(a, b)["p"] == pytest.approx(brute)


def test_bootstrap_ci_hand_computed_and_both_levels_count():
    assert stats.bootstrap_ci(np.ones((3, 5))) == (1.0, 1.0)
    # one seed, two layouts (0, 1): resampled means 0, .5, 1 with probabilities 1/4, 1/2, 1/4 -> [0, 1]
    assert stats.bootstrap_ci(np.array([[0.0, 1.0]]), n_boot=4000) == (0.0, 1.0)
    # layouts identical across seeds but seeds differ: only seed resampling can make the interval wide
    seeds_differ = np.array([[1.0] * 50, [0.0] * 50, [1.0] * 50])
    lo, hi = stats.bootstrap_ci(seeds_differ)
    assert lo == 0.0 and hi == 1.0
    # the interval holds the mean and narrows with more layouts
    rng = np.random.default_rng(0)
    small, big = rng.random((3, 20)) < 0.4, rng.random((3, 400)) < 0.4
    lo_s, hi_s = stats.bootstrap_ci(small)
    lo_b, hi_b = stats.bootstrap_ci(big)
    assert lo_s <= small.mean() <= hi_s and lo_b <= big.mean() <= hi_b
    assert hi_b - lo_b < hi_s - lo_s
    # a binomial's 95% interval: 400 layouts at 0.4, one seed -> about +-1.96 * sqrt(.24 / 400) = +-0.048
    one = (np.arange(400) % 5 < 2).astype(float)[None]
    lo, hi = stats.bootstrap_ci(one)
    assert (hi - lo) / 2 == pytest.approx(1.96 * math.sqrt(0.24 / 400), rel=0.15)


def test_seed_permutation_test_enumerates_the_splits_of_the_seed_rates():
    # rates a = (0, 0.1, 0.2), b = (0.5, 0.6, 0.7): the observed split is the most extreme of C(6,3) = 20
    a = np.array([[0] * 10, [1] + [0] * 9, [1, 1] + [0] * 8], dtype=float)
    b = np.array([[1] * 5 + [0] * 5, [1] * 6 + [0] * 4, [1] * 7 + [0] * 3], dtype=float)
    t = stats.seed_permutation_test(a, b)
    assert t["splits"] == 20 and t["seeds"] == [3, 3]
    assert t["p"] == pytest.approx(0.1) and t["min_p"] == pytest.approx(0.1)
    assert t["diff"] == pytest.approx(0.5)
    # brute force over relabelings of the pooled rates
    pooled = np.r_[a.mean(1), b.mean(1)]
    stats_ = [abs(pooled[list(c)].mean() - np.delete(pooled, list(c)).mean())
              for c in itertools.combinations(range(6), 3)]
    assert t["p"] == pytest.approx(np.mean(np.array(stats_) >= 0.5 - 1e-12))
    # identical rows: p = 1; the layout-paired test on the same data is far smaller (it fixes the policies)
    assert stats.seed_permutation_test(a, a)["p"] == pytest.approx(1.0)
    assert stats.paired_test(a, b)["p"] < t["p"]
    # unequal sizes: C(5, 2) = 10 splits, the smallest p is 1 / 10
    t2 = stats.seed_permutation_test(a[:2], b)
    assert t2["splits"] == 10 and t2["min_p"] == pytest.approx(0.1)


# ----------------------------------------------------------------------------- over demo sets
def test_paired_test_over_one_set_is_the_paired_test_and_over_two_it_averages_the_sets_differences():
    rng = np.random.default_rng(3)
    a1, b1 = (rng.random((3, 20)) < 0.3).astype(float), (rng.random((3, 20)) < 0.6).astype(float)
    a2, b2 = (rng.random((2, 20)) < 0.1).astype(float), (rng.random((4, 20)) < 0.2).astype(float)
    one = stats.paired_test_over_sets([(a1, b1)])
    ref = stats.paired_test(a1, b1)
    assert {k: one[k] for k in ref} == ref and one["sets"] == 1
    two = stats.paired_test_over_sets([(a1, b1), (a2, b2)])
    d = ((b1.mean(0) - a1.mean(0)) + (b2.mean(0) - a2.mean(0))) / 2
    assert two["diff"] == pytest.approx(d.mean()) and two["nonzero"] == int(np.sum(np.abs(d) > 1e-12))
    assert two["p"] == stats.sign_flip_test(d)["p"] and two["sets"] == 2
    with pytest.raises(ValueError, match="same layouts"):
        stats.paired_test_over_sets([(a1, b1), (a2[:, :5], b2[:, :5])])


def test_stratified_seed_test_permutes_within_sets_only():
    # one seed a side in each of two sets: 2 x 2 assignments; b better by 1 in both sets -> |stat| 1 for
    # (keep, keep) and (swap, swap), 0 for the mixed two: p = 2 / 4, the smallest 1 + 1 seeds in 2 sets give
    pairs = [(np.zeros((1, 4)), np.ones((1, 4))), (np.zeros((1, 4)), np.ones((1, 4)))]
    t = stats.stratified_seed_permutation_test(pairs)
    assert t["p"] == pytest.approx(0.5) and t["min_p"] == pytest.approx(0.5) and t["assignments"] == 4
    assert t["diff"] == pytest.approx(1.0) and t["method"] == "exact"
    # one set: the unstratified exact test
    rng = np.random.default_rng(1)
    a, b = (rng.random((3, 30)) < 0.3).astype(float), (rng.random((3, 30)) < 0.5).astype(float)
    ref = stats.seed_permutation_test(a, b)
    one = stats.stratified_seed_permutation_test([(a, b)])
    assert one["p"] == pytest.approx(ref["p"]) and one["min_p"] == pytest.approx(ref["min_p"])
    # a set that is easy for both rows is a block, not a row effect: rates a = (0.9, 0.1), b = (1.0, 0.2)
    # per set; pooled over sets without blocks the split would be dominated by the set's level
    hi_a, hi_b = np.full((3, 10), 0.9), np.full((3, 10), 1.0)
    lo_a, lo_b = np.full((3, 10), 0.1), np.full((3, 10), 0.2)
    blocked = stats.stratified_seed_permutation_test([(hi_a, hi_b), (lo_a, lo_b)])
    # every seed of b above every seed of a in each set: only the observed assignment and its mirror reach it
    assert blocked["p"] == pytest.approx(2 / 20 ** 2) == pytest.approx(blocked["min_p"])
    unblocked = stats.seed_permutation_test(np.vstack([hi_a, lo_a]), np.vstack([hi_b, lo_b]))
    assert unblocked["p"] > 0.3  # the set levels swamp the difference when the sets are not blocks


def test_stratified_seed_test_monte_carlo_beyond_the_exact_limit(monkeypatch):
    monkeypatch.setattr(stats, "STRATIFIED_EXACT_MAX", 10)
    pairs = [(np.full((3, 5), 0.1 * k), np.full((3, 5), 0.1 * k + 0.2)) for k in range(2)]
    t = stats.stratified_seed_permutation_test(pairs, n_perm=4000)
    assert t["method"] == "monte_carlo" and t["assignments"] == 4000
    # an exact p of 2 / 400: the Monte Carlo estimate near it
    assert t["p"] < 0.03


def test_set_sign_test_two_sets_never_below_one_half():
    t = stats.set_sign_test([0.1, 0.2])
    assert t["p"] == pytest.approx(0.5) and t["min_p"] == pytest.approx(0.5) and t["agree"] == 2
    t = stats.set_sign_test([0.1, -0.2])  # every sign pattern reaches |sum| >= 0.1
    assert t["p"] == pytest.approx(1.0) and t["agree"] == 1 and t["diff"] == pytest.approx(-0.05)
    assert stats.set_sign_test([0.1] * 5)["p"] == pytest.approx(2 / 32)


def test_hierarchical_bootstrap_resamples_sets_and_weighs_them_equally():
    # set A always succeeds (1 seed), set B never (5 seeds): the mean over sets is 0.5 whatever the seed
    # counts; resampling the two sets gives 0, 0.5 or 1 with probabilities 1/4, 1/2, 1/4
    A, B = np.ones((1, 8)), np.zeros((5, 8))
    lo, hi = stats.hierarchical_bootstrap_ci([A, B], n_boot=4000)
    assert (lo, hi) == (0.0, 1.0)
    lo, hi = stats.hierarchical_bootstrap_ci([A, B], n_boot=4000, level=0.4)  # the middle 40%: 0.5 only
    assert lo == hi == 0.5
    # identical sets: the set draw changes nothing, so the interval is the one-set bootstrap's
    rng = np.random.default_rng(2)
    m = (rng.random((3, 50)) < 0.3).astype(float)
    lo, hi = stats.hierarchical_bootstrap_ci([m, m], n_boot=4000)
    ref_lo, ref_hi = stats.bootstrap_ci(m, n_boot=4000)
    assert abs(lo - ref_lo) < 0.03 and abs(hi - ref_hi) < 0.03 and lo < m.mean() < hi
    with pytest.raises(ValueError, match="same layouts"):
        stats.hierarchical_bootstrap_ci([m, m[:, :10]])


def test_variance_components_hand_computed():
    L = 4
    # set 0: seed rates 0.25, 0.75; set 1: seed rates 0.5, 0.5 (each row a policy's outcomes on 4 layouts)
    s0 = np.array([[1, 0, 0, 0], [1, 1, 1, 0]], dtype=float)
    s1 = np.array([[1, 1, 0, 0], [0, 0, 1, 1]], dtype=float)
    v = stats.variance_components([s0, s1])
    rates = np.array([0.25, 0.75, 0.5, 0.5])
    assert v["layout_sd"] == pytest.approx(math.sqrt(np.mean(rates * (1 - rates)) / (L - 1)))
    # pooled within-set variance: (0.125 + 0) / (1 + 1)
    assert v["seed_sd"] == pytest.approx(math.sqrt(0.125 / 2))
    assert v["set_sd"] == pytest.approx(0.0)  # both sets' means are 0.5
    assert v["set_sd_beyond_seeds"] == pytest.approx(0.0)  # clipped at 0, not negative
    # sets far apart beyond their seeds' spread
    v = stats.variance_components([np.zeros((3, 10)), np.ones((3, 10))])
    assert v["seed_sd"] == 0.0 and v["layout_sd"] == 0.0
    assert v["set_sd"] == pytest.approx(math.sqrt(0.5)) and v["set_sd_beyond_seeds"] == pytest.approx(math.sqrt(0.5))
    one = stats.variance_components([np.ones((1, 10))])
    assert one["seed_sd"] is None and one["set_sd"] is None and one["set_sd_beyond_seeds"] is None
    with pytest.raises(ValueError, match="variance_components"):
        stats.variance_components([np.ones((2, 3)), np.ones((2, 4))])


def test_sets_needed_normal_approximation_and_the_sign_tests_floor():
    # d = 0.1, s = 0.1: (1.95996 + 0.84162)^2 = 7.85 -> 8 sets
    assert stats.sets_needed([0.0, 0.1, 0.2]) == 8
    # agreeing sets with no spread still need 6: 2 / 2**5 = 0.0625 is not below 0.05
    assert stats.sets_needed([0.1, 0.1]) == 6
    assert stats.sets_needed([0.1, 0.1], alpha=0.1) == 5
    assert stats.sets_needed([0.1, -0.1]) == math.inf
    assert stats.sets_needed([0.1]) is None


def test_hierarchical_bootstrap_resamples_the_seeds_of_each_draw_of_a_set_anew():
    """A set drawn twice in one bootstrap sample is two draws, each with its own resample of the seeds
    (reusing one resample made the interval too wide). Two sets, each with one always- and one
    never-succeeding seed: a draw's mean is 0, 0.5 or 1 (1/4, 1/2, 1/4), the statistic the mean of two
    independent draws, so P(statistic = 0) = 1/16; with the resample reused it was 1/8."""
    m = np.array([[1.0] * 6, [0.0] * 6])
    # the statistic is the mean of 4 fair coins: 0, .25, .5, .75, 1 with probabilities 1, 4, 6, 4, 1 / 16
    for level, expected in ((0.8, (0.25, 0.75)), (0.95, (0.0, 1.0))):
        assert stats.hierarchical_bootstrap_ci([m, m], n_boot=20_000, level=level) == expected
