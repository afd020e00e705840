"""Speed of the ByteMini-v2 shoe-lacing env against the simulator's limit.

Baseline, measured in the same run: the raw ``mujoco.mj_step`` cost of the same
20 physics steps per policy step on the same model, replayed from the very
state the env step started from (``mj_setState`` then a timed
``mj_step(m, d, 20)``), right after each env step so that load from other
processes hits both alike. The ratio ``env_over_raw_mjstep_state`` (sum over
steps) is the TorchRL env step as a rollout pays it
(``env.step_and_maybe_reset``: wrapper, 100 Hz IK controller, grasp logic,
task logic, observations, ``step_mdp``) over that raw cost; the goal is
<= 1.2. Steps that end an episode (they also pay a reset) are left out.

Usage::

    python benchmarks/bench_env.py [--steps 400] [--image-size 64] [--profile] [--clock wall|cpu]
                                   [--tick auto|native|python|both] [--repeats 1]
                                   [--plumbing fast|generic|both]

``--tick``: the controller loop of the env step: ``native`` (compiled,
:mod:`bytemini.native`), ``python`` (the reference implementation), ``auto``
(what the env picks, see ``BYTEMINI_NATIVE``) or ``both`` (alternating
python / native runs, ``--repeats`` of each, same actions; the JSON line
reports the native runs, plus each run's ratio). Trajectories are bitwise the
same either way. The printout and the JSON say which ran (``tick``).

``--plumbing``: the TorchRL step plumbing around ``_step``: ``fast`` (the
env's own, :class:`bytemini.torchrl_env.ShoeLacingEnv`), ``generic`` (EnvBase's:
``step``, ``_step_and_maybe_reset``, ``_step_proc_data`` and ``_step_mdp`` of
``torchrl.envs.EnvBase``) or ``both`` (alternating generic / fast runs,
``--repeats`` of each, same actions, on the env's tick; each run's ratio is
printed and reported under ``plumbing_runs``, the figures below are a fast run).

``--profile`` adds a breakdown of the state-only env step (a second, timed
rollout with wrapped methods, so its total is a little above the figures of
the main run): TorchRL around ``_step``, the TorchRL ``_step`` wrapper, action
latching, controller ticks (IK + grasp logic), task checks + observation, and
the env's own ``mj_step`` calls against the raw replay. With the native tick
the controller ticks and ``mj_step`` calls of a policy step run in one C call:
they show together as ``advance``.

Ends with one JSON line: ``steps_per_s_state``, ``steps_per_s_pixels``,
``env_over_raw_mjstep_state`` (+ details).
"""
from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from torchrl.envs import EnvBase  # noqa: E402

from bytemini import ShoeLacingEnv  # noqa: E402


class GenericPlumbingEnv(ShoeLacingEnv):
    """ShoeLacingEnv with EnvBase's own step plumbing (``--plumbing generic``)."""

    step = EnvBase.step
    _step_and_maybe_reset = EnvBase._step_and_maybe_reset
    _step_proc_data = EnvBase._step_proc_data
    _step_mdp = EnvBase._step_mdp


def _actions(env, n, seed):
    g = torch.Generator().manual_seed(seed)
    lo, hi = env.action_spec.low, env.action_spec.high
    # slowly varying random targets (a random walk), like a policy would send
    walk = torch.cumsum(0.05 * torch.randn(n, lo.numel(), generator=g), 0)
    mid = 0.5 * (lo + hi)
    return torch.minimum(torch.maximum(mid + walk * (hi - lo) / 4, lo), hi)


#: the clock of the timings: wall time (default) or this thread's CPU time
#: (``--clock cpu``: time the process was descheduled by other load is not
#: counted, so ratios on a busy machine are steadier; cache effects remain)
CLOCKS = {"wall": time.perf_counter, "cpu": time.thread_time}
_clock = CLOCKS["wall"]


def run_paired(env, actions):
    """Per step: the env step, then the raw ``mj_step`` x substeps replayed from
    the same start state on a scratch ``MjData`` (pairs share the machine load).

    The env step is ``env.step_and_maybe_reset``, what ``env.rollout`` and the
    collectors call per step (step, then the cached ``step_mdp``). A step that
    ends the episode also pays the reset (150 settling physics steps); those
    pairs are left out of the timings.

    Returns arrays of env and raw seconds per step (non-final steps).
    """
    sig = mujoco.mjtState.mjSTATE_INTEGRATION
    td = env.reset()
    t_env, t_raw = [], []
    scratch = {}
    for a in actions:
        m, d = env.sim.model, env.sim.data
        s = np.empty(mujoco.mj_stateSize(m, sig))
        mujoco.mj_getState(m, d, s, sig)
        t0 = _clock()
        out, td = env.step_and_maybe_reset(td.set("action", a))
        t2 = _clock()
        d2 = scratch.get(id(m))
        if d2 is None:
            d2 = scratch[id(m)] = mujoco.MjData(m)
        mujoco.mj_setState(m, d2, s, sig)
        t3 = _clock()
        mujoco.mj_step(m, d2, env.sim.substeps)
        t4 = _clock()
        if out["next", "done"].item():
            continue  # this step's time includes a reset
        t_env.append(t2 - t0)
        t_raw.append(t4 - t3)
    return np.array(t_env), np.array(t_raw)


def profile_breakdown(env, actions):
    """Mean microseconds per step of the parts of a state-only env step (see the module doc)."""
    import bytemini.loop as loop_mod
    import bytemini.native.loop as native_loop_mod

    sim = env.sim
    acc = dict(total=0.0, env_step=0.0, sim_step=0.0, set_action=0.0, advance=0.0, ticks=0.0, task_obs=0.0, mj_step=0.0)
    pc = _clock
    saved = []

    def wrap(obj, name, key):
        f = getattr(obj, name)
        saved.append((obj, name, obj.__dict__.get(name)))

        def timed(*a):
            t = pc()
            r = f(*a)
            acc[key] += pc() - t
            return r

        setattr(obj, name, timed)

    wrap(env, "_step", "env_step")
    wrap(sim, "step", "sim_step")
    wrap(sim, "set_action", "set_action")
    wrap(sim, "advance", "advance")
    wrap(sim._python_loop, "control_tick", "ticks")  # the Python path only
    wrap(sim, "_after_step", "task_obs")

    class _TimedMujoco:  # the loop modules' mujoco, with mj_step timed
        def __getattr__(self, n):
            return getattr(mujoco, n)

        @staticmethod
        def mj_step(m, d, n=1):
            t = pc()
            mujoco.mj_step(m, d, n)
            acc["mj_step"] += pc() - t

    loop_mod.mujoco = native_loop_mod.mujoco = _TimedMujoco()
    try:
        r_t, scratch = [], {}
        sig = mujoco.mjtState.mjSTATE_INTEGRATION
        td = env.reset()
        acc.update({k: 0.0 for k in acc})  # not the reset's settling steps
        for a in actions:
            before = dict(acc)
            m, d = sim.model, sim.data
            s = np.empty(mujoco.mj_stateSize(m, sig))
            mujoco.mj_getState(m, d, s, sig)
            t0 = pc()
            out, td = env.step_and_maybe_reset(td.set("action", a))
            t1 = pc()
            if out["next", "done"].item():
                acc.update(before)  # this step paid a reset: left out
                continue
            acc["total"] += t1 - t0
            d2 = scratch.get(id(m))
            if d2 is None:
                d2 = scratch[id(m)] = mujoco.MjData(m)
            mujoco.mj_setState(m, d2, s, sig)
            t2 = pc()
            mujoco.mj_step(m, d2, sim.substeps)
            r_t.append(pc() - t2)
    finally:
        loop_mod.mujoco = native_loop_mod.mujoco = mujoco
        for obj, name, old in saved:
            if old is None:
                del obj.__dict__[name]
            else:
                setattr(obj, name, old)
    n = len(r_t)
    us = {k: v / n * 1e6 for k, v in acc.items()}
    raw = float(np.mean(r_t)) * 1e6
    out = {
        "total": us["total"],
        "torchrl_outside_step": us["total"] - us["env_step"],
        "env_step_wrapper": us["env_step"] - us["sim_step"],
        "set_action": us["set_action"],
    }
    if sim.use_native:
        # controller ticks + mj_step in C (and the Python grasp ticks, if any)
        out["advance_native"] = us["advance"]
        out["advance_over_raw_replay"] = us["advance"] - raw
    else:
        out["controller_ticks"] = us["ticks"]
        out["mj_step_in_env"] = us["mj_step"]
    out.update({
        "task_checks_and_observation": us["task_obs"],
        "mj_step_raw_replay": raw,
        "other_sim": us["sim_step"] - us["set_action"] - us["advance"] - us["task_obs"]
        + (0.0 if sim.use_native else us["advance"] - us["ticks"] - us["mj_step"]),
    })
    return out


def _set_tick(env, tick):
    """Pick the env's controller loop (``auto`` leaves the env's choice); returns its name."""
    from bytemini import native

    if tick == "native":
        if native.load() is None:
            raise SystemExit("--tick native: the native tick is unavailable (see the warning above)")
        env.sim.use_native = True
    elif tick == "python":
        env.sim.use_native = False
    return "native" if env.sim.use_native else "python"


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--block", type=int, default=25)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--profile", action="store_true", help="print a breakdown of the state-only step")
    p.add_argument("--clock", choices=sorted(CLOCKS), default="wall", help="wall time or this thread's CPU time")
    p.add_argument("--tick", choices=("auto", "native", "python", "both"), default="auto",
                   help="controller loop: compiled, Python, the env's choice, or alternating python/native runs")
    p.add_argument("--repeats", type=int, default=1, help="with --tick both / --plumbing both: runs of each")
    p.add_argument("--plumbing", choices=("fast", "generic", "both"), default="fast",
                   help="TorchRL step plumbing: the env's fast path, EnvBase's generic one, or alternating runs")
    args = p.parse_args()
    global _clock
    _clock = CLOCKS[args.clock]
    torch.set_num_threads(1)

    env_cls = GenericPlumbingEnv if args.plumbing == "generic" else ShoeLacingEnv
    env = env_cls(seed=args.seed)
    actions = _actions(env, args.steps, args.seed)

    def fresh():  # every run from the same seeded start: the episode the timed rollout resets to
        env.set_seed(args.seed)
        env.rollout(5)  # warm-up

    runs = []
    if args.tick == "both":
        for r in range(args.repeats):
            for tick in ("python", "native"):
                _set_tick(env, tick)
                fresh()
                e_t, r_t = run_paired(env, actions)
                runs.append({"tick": tick, "env_over_raw_mjstep_state": round(float(e_t.sum() / r_t.sum()), 4),
                             "steps_per_s_state": round(float(1.0 / e_t.mean()), 2)})
                print(f"run {r} {tick:6s}: env/raw = {runs[-1]['env_over_raw_mjstep_state']:.3f}, "
                      f"{runs[-1]['steps_per_s_state']:.1f} steps/s", flush=True)
        tick = "native"  # the figures below: a last native run
    else:
        tick = args.tick
    plumbing_runs = []
    if args.plumbing == "both":
        envs = {"generic": GenericPlumbingEnv(seed=args.seed), "fast": env}
        for r in range(args.repeats):
            for name, e in envs.items():
                _set_tick(e, tick)
                e.set_seed(args.seed)
                e.rollout(5)
                e_t, r_t = run_paired(e, actions)
                plumbing_runs.append({"plumbing": name, "env_over_raw_mjstep_state": round(float(e_t.sum() / r_t.sum()), 4),
                                      "steps_per_s_state": round(float(1.0 / e_t.mean()), 2),
                                      "us_per_step": round(float(e_t.mean() * 1e6), 1),
                                      "raw_us_per_step": round(float(r_t.mean() * 1e6), 1)})
                pr = plumbing_runs[-1]
                print(f"run {r} {name:7s}: env/raw = {pr['env_over_raw_mjstep_state']:.3f}, "
                      f"{pr['us_per_step']:.0f} us/step (raw {pr['raw_us_per_step']:.0f})", flush=True)
    tick = _set_tick(env, tick)
    fresh()
    e_t, r_t = run_paired(env, actions)
    ratio = float(e_t.sum() / r_t.sum())
    ratio_median = float(np.median(e_t / r_t))
    penv = env_cls(seed=args.seed, pixels=True, image_size=args.image_size)
    _set_tick(penv, tick)
    penv.rollout(3)
    pix_steps = args.steps  # same actions as the state-only run
    p_t, pr_t = run_paired(penv, actions[:pix_steps])
    sps_state = 1.0 / e_t.mean()
    sps_raw = 1.0 / r_t.mean()
    sps_pix = 1.0 / p_t.mean()
    # camera cost: pixel-env overhead over raw minus state-env overhead over raw
    per_cam_ms = (p_t.sum() / pr_t.sum() - ratio) * r_t.mean() / len(penv.cameras) * 1e3
    env_s, raw_s = e_t.sum(), r_t.sum()
    print(f"raw mj_step x{env.sim.substeps}:   {sps_raw:8.1f} policy steps/s  (baseline, 1.00)")
    print(f"env state-only:      {sps_state:8.1f} steps/s  env/raw = {ratio:.3f} (per-step median {ratio_median:.3f}), tick: {tick}")
    print(f"env 3 cameras {args.image_size}px: {sps_pix:8.1f} steps/s  = {sps_pix / sps_state:.3f} x state-only, "
          f"~{per_cam_ms:.2f} ms per camera")
    breakdown = None
    if args.profile:
        breakdown = profile_breakdown(env, actions)
        print("state-only step breakdown (us per step, wrapped methods):")
        for k, v in breakdown.items():
            print(f"  {k:30s} {v:8.1f}")
    print(json.dumps({
        "steps_per_s_state": round(sps_state, 2),
        "steps_per_s_pixels": round(sps_pix, 2),
        "env_over_raw_mjstep_state": round(ratio, 4),
        "env_over_raw_mjstep_state_median": round(ratio_median, 4),
        "raw_mjstep_policy_steps_per_s": round(sps_raw, 2),
        "ms_per_camera": round(per_cam_ms, 3),
        "image_size": args.image_size,
        "steps": args.steps,
        "clock": args.clock,
        "tick": tick,
        "plumbing": "generic" if args.plumbing == "generic" else "fast",
        **({"runs": runs} if runs else {}),
        **({"plumbing_runs": plumbing_runs} if plumbing_runs else {}),
        "timed_steps_state": int(len(e_t)),
        **({"breakdown_us": {k: round(v, 1) for k, v in breakdown.items()}} if breakdown else {}),
    }))


if __name__ == "__main__":
    main()
