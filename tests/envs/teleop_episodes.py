"""Seeded teleoperated episodes for tests that need a successful one.

Which seed of the scripted operator succeeds is the simulator's chaos (a
MuJoCo release moves it), so a test that needs *a* successful episode takes
the first of a few seeds that succeeds and fails only when none does: "at
least one of n", not "this trajectory".
"""
from bytemini.teleop import collect_episode


def first_success(env, seeds, *, noise, options=None):
    """``(td, meta)`` of the first of ``seeds`` whose episode succeeds; fails the test if none does."""
    tried = []
    for seed in seeds:
        td, meta = collect_episode(env, seed=seed, noise=noise, options=options)
        if meta["success"]:
            return td, meta
        tried.append((seed, [k for k, v in meta["stage_reached"].items() if v], meta["failure"]))
    raise AssertionError(f"no successful episode among seeds {list(seeds)}: {tried}")
