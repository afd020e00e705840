"""The native control loop (bytemini.native, tick.c) against the Python path.

The compiled loop must give bitwise the same trajectories as the Python
reference implementation: whole teleoperated episodes (grasps, hand-overs,
releases, a shoe pulled by its heel tab) are compared step by step on the
physics state, the controls and the observations. Also: the fallback without
a compiler (one warning, the Python path), ``BYTEMINI_NATIVE=1`` without one
(an error), ``BYTEMINI_NATIVE=0``, and the atomic cache write.
"""
import math
import os
import threading
import warnings

import mujoco
import numpy as np
import pytest

from bytemini import ShoeLacingEnv, ShoeLacingSim, TaskConfig, native
from bytemini.teleop import TeleopNoise, collect_episode

needs_cc = pytest.mark.skipif(native.find_compiler() is None, reason="no C compiler")


@pytest.fixture
def fresh_native(monkeypatch, tmp_path):
    """A clean loader state (no library loaded, no warning given), restored afterwards."""
    monkeypatch.delenv("BYTEMINI_NATIVE", raising=False)
    native._reset_for_tests()
    yield tmp_path
    monkeypatch.undo()
    native._reset_for_tests()


def _record(env, native_on, **kw):
    """A teleoperated episode with the native loop on or off; per step the action,
    the physics state, the controls, the welds and the observation."""
    sim = env.sim
    sim.use_native = native_on
    rows, calls = [], {"native": 0, "grasp_ticks": 0}
    step, reset, ug = sim.step, sim.reset, sim.grasps.update

    def rec(obs):
        d = sim.data
        rows.append([d.qpos.copy(), d.qvel.copy(), d.ctrl.copy(), d.act.copy(), d.qacc_warmstart.copy(),
                     d.eq_active.copy(), sim.model.eq_data.copy(), obs["state"].copy(), obs["privileged"].copy(),
                     obs["stage_flags"].copy(), np.array([d.time])])

    def rec_step(a):
        out = step(a)
        rec(out[0])
        rows[-1] += [np.asarray(a, dtype=float).copy(), np.array(out[1:], dtype=float)]
        return out

    def rec_reset(**k):
        obs = reset(**k)
        rec(obs)
        return obs

    def counted_grasps(*a):
        calls["grasp_ticks"] += 1
        return ug(*a)

    sim.step, sim.reset, sim.grasps.update = rec_step, rec_reset, counted_grasps
    nt_cls_advance = native.NativeTick.advance

    def counted_advance(self, *a):
        calls["native"] += 1
        return nt_cls_advance(self, *a)

    native.NativeTick.advance = counted_advance
    try:
        td, meta = collect_episode(env, **kw)
    finally:
        native.NativeTick.advance = nt_cls_advance
        del sim.step, sim.reset, sim.grasps.update
    return rows, calls, meta


def _assert_same(a, b):
    assert len(a) == len(b), f"episode lengths differ: {len(a)} vs {len(b)}"
    for t, (ra, rb) in enumerate(zip(a, b)):
        for k, (x, y) in enumerate(zip(ra, rb)):
            assert np.array_equal(x, y), f"step {t - 1}: entry {k} differs (max |d| {np.abs(x - y).max()})"


# each episode must exercise a part of the grasp logic; whether the operator
# then succeeds is the solver's chaos, not what this test is about
EPISODES = {
    "clean-d0": dict(difficulty=0.0, seed=2, noise=TeleopNoise.clean(), options=None, exercises="handover"),
    "noisy-d0": dict(difficulty=0.0, seed=7, noise=TeleopNoise(), options=None, exercises="handover"),
    "noisy-d0.5": dict(difficulty=0.5, seed=3, noise=TeleopNoise(), options=None, exercises="handover"),
    # a shoe out of reach: pulled near by its heel tab (tab grasp, release)
    "shoe-pull-d0.5": dict(difficulty=0.5, seed=2, noise=TeleopNoise.clean(),
                           options={"shoe_pose": (0.86, 0.0, 0.05), "crossed_ends": None}, exercises="tab"),
}


@needs_cc
@pytest.mark.parametrize("name", sorted(EPISODES))
def test_native_tick_is_bitwise_the_python_path_over_teleop_episodes(name, fresh_native):
    e = EPISODES[name]
    cfg = TaskConfig(difficulty=e["difficulty"])
    kw = dict(seed=e["seed"], noise=e["noise"], options=e["options"])
    py, py_calls, py_meta = _record(ShoeLacingEnv(config=cfg), False, **kw)
    nat, nat_calls, nat_meta = _record(ShoeLacingEnv(config=cfg), True, **kw)
    assert py_calls["native"] == 0 and nat_calls["native"] > len(nat)  # each path ran what it should
    assert py_meta["stage_reached"]["picked"]
    if e["exercises"] == "handover":
        # both grippers held the lace at once, and the native loop handed those ticks to Python
        assert max(r[5].sum() for r in py) >= 2
    else:
        assert py_meta["shoe_moved"]["pull"]  # the heel tab was grasped, pulled and let go
    assert 0 < nat_calls["grasp_ticks"] < py_calls["grasp_ticks"]
    _assert_same(py, nat)


def _random_rollout(sim, steps=40, seed=5, reset=True):
    rng = np.random.default_rng(seed)
    out = [sim.reset()["state"].copy()] if reset else []
    for _ in range(steps):
        a = 0.5 * (sim.hold_action() + rng.uniform(sim.action_low, sim.action_high))
        a[[6, 13]] = rng.uniform(0.0, 1.0, 2)
        obs, _, term, trunc = sim.step(a)
        out.append(np.concatenate([obs["state"], sim.data.qpos, sim.data.qvel, sim.data.ctrl]))
        if term or trunc:
            break
    return out


def _mutated_lib(fresh_native, old: str, new: str):
    """tick.c with ``old`` (which must occur) replaced by ``new``, built into a fresh cache and loaded."""
    with open(native.SOURCE) as f:
        src = f.read()
    assert old in src
    mutated = fresh_native / "tick_mutated.c"
    mutated.write_text(src.replace(old, new))
    return native._load_lib(native.build(str(fresh_native / "cache"), source=str(mutated)))


@needs_cc
def test_the_comparison_catches_a_changed_operation_order(fresh_native, monkeypatch):
    """tick.c with the position error summed in another order (p* - p + p0
    instead of p* + p0 - p) is a different trajectory: the bitwise checks above
    would fail on such a change."""
    lib = _mutated_lib(fresh_native, "    mju_addTo3(ea, p0);\n    mju_subFrom3(ea, d->site_xpos + 3 * site[a]);\n",
                       "    mju_subFrom3(ea, d->site_xpos + 3 * site[a]);\n    mju_addTo3(ea, p0);\n")
    ref = ShoeLacingSim(seed=5)
    ref.use_native = False
    want = _random_rollout(ref)
    good = ShoeLacingSim(seed=5)
    assert good.use_native
    assert all(np.array_equal(x, y) for x, y in zip(_random_rollout(good), want))
    monkeypatch.setattr(native, "_lib", lib)
    bad = ShoeLacingSim(seed=5)
    got = _random_rollout(bad)
    assert bad.m.native.lib is lib
    assert not all(np.array_equal(x, y) for x, y in zip(got, want))


def test_without_a_compiler_it_warns_once_and_runs_the_python_path(fresh_native, monkeypatch):
    monkeypatch.setattr(native, "find_compiler", lambda: None)
    with pytest.warns(RuntimeWarning, match="native control tick unavailable.*no C compiler"):
        a = ShoeLacingSim(seed=1)
    assert not a.use_native and native.status() == "python"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the second sim: no second warning
        b = ShoeLacingSim(seed=1)
        b.reset()
        obs, *_ = b.step(b.hold_action())
    assert not b.use_native and b.m.native is None
    assert np.isfinite(obs["state"]).all()


def test_native_1_without_a_compiler_raises(fresh_native, monkeypatch):
    monkeypatch.setattr(native, "find_compiler", lambda: None)
    monkeypatch.setenv("BYTEMINI_NATIVE", "1")
    with pytest.raises(native.NativeUnavailable, match="BYTEMINI_NATIVE=1.*no C compiler"):
        ShoeLacingSim(seed=1)


def test_native_0_is_the_python_path_without_a_build(fresh_native, monkeypatch):
    def no_build(*a, **k):
        raise AssertionError("BYTEMINI_NATIVE=0 must not build")

    monkeypatch.setattr(native, "build", no_build)
    monkeypatch.setenv("BYTEMINI_NATIVE", "0")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sim = ShoeLacingSim(seed=1)
    assert not sim.use_native
    sim.reset()
    sim.step(sim.hold_action())
    assert sim.m.native is None
    monkeypatch.setenv("BYTEMINI_NATIVE", "yes")
    with pytest.raises(ValueError, match="BYTEMINI_NATIVE"):
        native.load()


@needs_cc
def test_cache_write_is_atomic(fresh_native, monkeypatch):
    cache = fresh_native / "cache"
    renames = []
    real_replace = os.replace

    def replace(src, dst):
        renames.append((src, dst))
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    # two builds at once into an empty cache: both get the whole library
    paths, errors = [], []

    def build():
        try:
            paths.append(native.build(str(cache)))
        except Exception as e:  # pragma: no cover - reported below
            errors.append(e)

    threads = [threading.Thread(target=build) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(set(paths)) == 1
    final = paths[0]
    assert os.listdir(cache) == [os.path.basename(final)]  # no temporary left behind
    # written under a temporary name in the cache directory, then renamed
    assert renames and all(dst == final and os.path.dirname(src) == str(cache) and src != dst for src, dst in renames)
    native._load_lib(final)
    # cached: no second compile
    renames.clear()
    assert native.build(str(cache)) == final and not renames
    # a failing compile leaves neither the library nor a temporary
    bad_cache = fresh_native / "bad"
    monkeypatch.setenv("CC", "false")
    with pytest.raises(native.NativeUnavailable, match="failed"):
        native.build(str(bad_cache))
    assert os.listdir(bad_cache) == []


@needs_cc
def test_controller_parameter_changes_reach_the_native_tick(fresh_native):
    """The native tick copies the controller's parameters; a change (new value
    or new array) is picked up at the next policy step, like the Python path."""

    def run(use_native):
        sim = ShoeLacingSim(seed=4)
        sim.use_native = use_native
        out = _random_rollout(sim, steps=8)
        c = sim.m.ctrl
        c.max_joint_step = 0.05
        c.q_home = c.q_home + 0.02
        c.hi = np.minimum(c.hi, 1.0)
        out += _random_rollout(sim, steps=8, seed=6, reset=False)  # same episode, same model
        return out

    a, b = run(False), run(True)
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))


@needs_cc
@pytest.mark.parametrize("how", ["qvel", "qpos_nan", "qpos_inf", "warning", "fine"])
def test_bad_state_check_matches_the_python_path(fresh_native, how):
    """The native post-step check (bm_post) ends the episode as an instability
    exactly where the Python check does, and otherwise gives the same step."""

    def run(use_native):
        sim = ShoeLacingSim(seed=3)
        sim.use_native = use_native
        sim.reset()
        for _ in range(3):
            sim.step(sim.hold_action())
        sim.set_action(sim.hold_action())
        sim.advance(sim.substeps)
        d = sim.data
        if how == "qvel":
            d.qvel[5] = -200.5
        elif how == "qpos_nan":
            d.qpos[7] = np.nan
        elif how == "qpos_inf":
            d.qpos[2] = np.inf
        elif how == "warning":
            d.warning.number[int(mujoco.mjtWarning.mjWARN_BADQACC)] = 1
        else:
            d.qvel[5] = 200.0  # at the limit: fine
        obs, reward, term, trunc = sim._after_step()
        return sim.failure, term, trunc, obs["state"].copy(), obs["privileged"].copy(), sim.lace.kp.copy()

    a, b = run(False), run(True)
    assert a[:3] == b[:3] and (a[0] == 3) == (how != "fine")
    for x, y in zip(a[3:], b[3:]):
        assert np.array_equal(x, y)


def _bits(x):
    return np.ascontiguousarray(x, dtype=float).tobytes()  # -0.0 and +0.0 differ


def _numpy_cross(sim, kp, prev_total, prev_tip):
    """The numpy code of _after_step's crossing counts (the Python path)."""
    sigma = sim.lace.crossings(kp)
    total = sigma.sum(1)
    tip = sigma[:, 0] + sigma[:, -1]
    d_total, d_tip = total - prev_total, tip - prev_tip
    tunnel = bool(((d_total != 0) & (d_total != d_tip)).any())
    ends = sim.lace.count_ends(sigma)
    return sigma, total, tip, ends, list(sim.lace.lower_piece), tunnel


def _native_cross(sim, nt, kp, prev_total, prev_tip):
    rel, s = sim.lace.ring_sides(kp)
    R, P = s.shape[0], s.shape[1] - 1
    cb = np.empty(R * P + 4 * R)
    r = nt.cross(rel, s, sim.geom.num_eyelets, sim.geom.eyelet_radius, prev_total, prev_tip, cb)
    if r < 0:
        return None
    i = R * P
    return (cb[:i].reshape(R, P), cb[i : i + R], cb[i + R : i + 2 * R], cb[i + 2 * R :].reshape(2, R),
            nt.cross_lower.tolist(), bool(r))


def _cross_cases(sim, n, seed=0):
    """Lace polylines around the rings: the real one jittered, pieces through
    ring centres, near the rims, on the ring planes (sides exactly 0), every
    keypoint on a plane; previous counts in {-1, -0.0, 0, 1}."""
    rng = np.random.default_rng(seed)
    kp0, c, nrm = sim.lace.kp.copy(), sim.lace.ring_c, sim.lace.ring_n
    rad = sim.geom.eyelet_radius
    R = len(c)
    for k in range(n):
        kp = kp0 + rng.normal(0.0, [0.0, 0.002, 0.01, 0.03][k % 4], kp0.shape)
        for _ in range(rng.integers(0, 6)):  # pieces threaded through rings, at random radii
            j, i = int(rng.integers(R)), int(rng.integers(len(kp) - 1))
            u = rng.normal(size=3)
            u -= (u @ nrm[j]) * nrm[j]
            u /= np.linalg.norm(u)
            off = c[j] + u * rad * rng.choice([0.0, 0.5, 0.999999, 1.0, 1.000001, 2.0])
            h = rng.choice([1e-3, 1e-9, 0.0])
            kp[i], kp[i + 1] = off - h * nrm[j], off + rng.choice([-1.0, 1.0]) * h * nrm[j]
        if k % 7 == 3:  # everything on one ring's plane
            j = int(rng.integers(R))
            kp = kp - ((kp - c[j]) @ nrm[j])[:, None] * nrm[j]
        prev = rng.choice([-1.0, -0.0, 0.0, 1.0], size=(2, R))
        yield kp, prev[0].copy(), prev[1].copy()


@needs_cc
def test_native_crossing_counts_are_bitwise_the_numpy_ones(fresh_native):
    """bm_cross (tick.c) against LaceTopology.crossings / count_ends and the tunnelling
    check: the same sigma (-0.0 included), totals, tip pieces, end counts,
    lower pieces and tunnel flag over many polylines."""
    sim = ShoeLacingSim(seed=3)
    sim.reset()
    nt = sim._native_loop.tick()
    assert nt is not None
    done = crossing = minus_zero = 0
    for kp, pt, pp in _cross_cases(sim, 600):
        got = _native_cross(sim, nt, kp, pt, pp)
        want = _numpy_cross(sim, kp, pt, pp)
        if got is None:  # a rim entry for the numpy code: rare
            continue
        done += 1
        for g, w in zip(got[:4], want[:4]):
            assert _bits(g) == _bits(w)
        assert got[4:] == want[4:]
        crossing += bool(np.any(want[0]))
        minus_zero += bool(np.any(np.signbit(want[0]) & (want[0] == 0)))
    assert done > 550 and crossing > 300 and minus_zero > 100  # the cases exercise what they should


@needs_cc
def test_native_crossing_rim_entries_go_to_numpy(fresh_native, monkeypatch):
    """A crossing point whose in-ring test depends on the order of the 3-term
    sum is left to the numpy code (bm_cross returns -1), and _after_step's
    numpy branch gives the same steps as the C one."""
    sim = ShoeLacingSim(seed=3)
    sim.reset()
    nt = sim._native_loop.tick()
    rad = sim.geom.eyelet_radius
    rng = np.random.default_rng(0)
    for _ in range(100000):  # a point on the rim where the orders disagree
        x = rng.normal(size=3)
        x *= rad / np.linalg.norm(x) * (1.0 + float(rng.integers(-4, 5)) * 2.0 ** -52)
        q = [float(v) * float(v) for v in x]
        ins = {math.sqrt((q[0] + q[1]) + q[2]) < rad, math.sqrt(q[0] + (q[1] + q[2])) < rad,
               math.sqrt((q[0] + q[2]) + q[1]) < rad}
        if len(ins) == 2:
            break
    else:
        pytest.fail("no rim point found")
    R, P1 = len(sim.lace.ring_c), len(sim.lace.kp)
    rel = np.zeros((R, P1, 3))
    rel[:, :, 2] = 1.0
    rel[2, 4] = rel[2, 5] = x  # piece 4 crosses ring 2's plane at x
    s = np.ones((R, P1))
    s[2, :5] = -1.0
    out = np.empty(R * (P1 - 1) + 4 * R)
    assert nt.cross(rel, s, sim.geom.num_eyelets, rad, np.zeros(R), np.zeros(R), out) == -1
    s[2, 4] = -2.0  # the same point, but not a crossing of the rim: decided in C
    rel[2, 4] = 2 * x
    assert nt.cross(rel, s, sim.geom.num_eyelets, rad, np.zeros(R), np.zeros(R), out) >= 0

    calls = []
    real = native.NativeTick.cross

    def to_numpy(self, *args):
        calls.append(real(self, *args))
        return -1

    x = _random_rollout(ShoeLacingSim(seed=5), steps=25)
    monkeypatch.setattr(native.NativeTick, "cross", to_numpy)
    y = _random_rollout(ShoeLacingSim(seed=5), steps=25)
    assert len(calls) == len(y) - 1 > 20 and all(c >= 0 for c in calls)
    assert len(x) == len(y) and all(_bits(u) == _bits(v) for u, v in zip(x, y))


@needs_cc
def test_the_crossing_comparison_catches_a_lost_minus_zero(fresh_native, monkeypatch):
    """tick.c writing +0.0 where numpy's sign * inside is -0.0 fails the
    bitwise comparison above (the end counts and totals would not show it)."""
    lib = _mutated_lib(fresh_native, "      g[p] = sign * inside;\n", "      g[p] = inside != 0.0 ? sign : 0.0;\n")
    monkeypatch.setattr(native, "_lib", lib)
    sim = ShoeLacingSim(seed=3)
    sim.reset()
    nt = sim._native_loop.tick()
    assert nt.lib is lib
    differ = 0
    for kp, pt, pp in _cross_cases(sim, 60):
        got, want = _native_cross(sim, nt, kp, pt, pp), _numpy_cross(sim, kp, pt, pp)
        if got is not None:
            differ += _bits(got[0]) != _bits(want[0])
    assert differ > 0


@needs_cc
def test_post_gives_numpys_relative_keypoints(fresh_native):
    """bm_post's keypoints relative to the eyelet centres (the matmul input of
    LaceTopology.ring_sides) are numpy's kp[None] - ring_c[:, None], bitwise."""
    sim = ShoeLacingSim(seed=3)
    _random_rollout(sim, steps=10)
    nt = sim._native_loop.tick()
    buf, rel = np.empty(nt.post_size), np.empty(nt.rel_shape)
    assert nt.post(buf, sim.lace.prev_kp, rel) == 0
    nk = sim.m.nb + 1
    W = buf[: 3 * nt.post_rows].reshape(-1, 3)
    assert np.any(rel != 0) and _bits(rel) == _bits(W[:nk][None] - W[nk:-1][:, None])
