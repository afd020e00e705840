"""A short seeded rollout pinned against a stored reference.

Guards the hot-path optimisations of the simulator (controller, task logic,
observations, TorchRL wrapper): they must not change trajectories. The
reference was recorded with the unoptimised code; regenerate it only for an
intended behaviour change, with ``python tests/envs/test_reference_rollout.py
--record``.

A rollout is pinned per MuJoCo version: a solver release may move a chaotic
trajectory, which is no regression of ours. Each reference file names the
version it was recorded with (in its name and inside); the test checks the
running version against its own file and skips where none was recorded, and
the locked version (``requirements/lock.txt``) must always have one.
"""
import os
import re
import sys
import tempfile

import mujoco
import numpy as np
import pytest
import torch

from bytemini import ShoeLacingEnv

DATA = os.path.join(os.path.dirname(__file__), "data")
LOCK = os.path.join(os.path.dirname(__file__), "..", "..", "requirements", "lock.txt")


def reference_path(version: str) -> str:
    return os.path.join(DATA, f"reference_rollout-mujoco-{version}.npz")


REFERENCE = reference_path(mujoco.__version__)
STEPS = 30
SEED = 5


def _rollout() -> dict:
    """Seeded reset, then uniform random actions (numpy generator) until done or ``STEPS``."""
    env = ShoeLacingEnv(seed=SEED)
    rng = np.random.default_rng(SEED)
    lo, hi = env.sim.action_low, env.sim.action_high
    td = env.reset()
    rows = {k: [] for k in ("state", "privileged", "reward", "done", "stage_flags", "failure_code")}
    first = {k: td["observation", k].numpy().copy() for k in ("state", "privileged")}
    for _ in range(STEPS):
        # half-way points keep the arms near the workspace so that the IK, the
        # grasp checks and the lace all get exercised, not just the joint limits
        a = 0.5 * (env.sim.hold_action() + rng.uniform(lo, hi))
        a[[6, 13]] = rng.uniform(0.0, 1.0, 2)
        out, td = env.step_and_maybe_reset(td.set("action", torch.as_tensor(a, dtype=torch.float32)))
        nxt = out["next"]
        rows["state"].append(nxt["observation", "state"].numpy())
        rows["privileged"].append(nxt["observation", "privileged"].numpy())
        rows["reward"].append(nxt["reward"].numpy())
        rows["done"].append(nxt["done"].numpy())
        rows["stage_flags"].append(nxt["stage_flags"].numpy())
        rows["failure_code"].append(nxt["failure_code"].numpy())
        if nxt["done"].item():
            break
    out = {k: np.stack(v) for k, v in rows.items()}
    out["initial_state"], out["initial_privileged"] = first["state"], first["privileged"]
    out["instruction"] = np.array(env.sim.instruction)
    return out


def test_the_locked_mujoco_has_a_reference():
    with open(LOCK) as f:
        locked = re.search(r"^mujoco==(\S+)$", f.read(), re.M)
    assert locked, f"{LOCK} pins no mujoco"
    assert os.path.exists(reference_path(locked.group(1))), (
        f"no reference rollout for the locked mujoco {locked.group(1)}: record one with "
        "`python tests/envs/test_reference_rollout.py --record` in the locked venv"
    )


def test_seeded_rollout_matches_the_stored_reference():
    if not os.path.exists(REFERENCE):
        have = sorted(f for f in os.listdir(DATA) if f.startswith("reference_rollout-"))
        pytest.skip(f"no reference rollout recorded with mujoco {mujoco.__version__} (have: {have}); "
                    "record one with `python tests/envs/test_reference_rollout.py --record`")
    ref = np.load(REFERENCE)
    assert str(ref["mujoco_version"]) == mujoco.__version__, "reference file recorded with another mujoco"
    got = _rollout()
    got["mujoco_version"] = np.array(mujoco.__version__)
    assert set(ref.files) == set(got), (sorted(ref.files), sorted(got))
    assert got["state"].shape == ref["state"].shape, "episode length changed"
    assert str(got["instruction"]) == str(ref["instruction"])
    for k in ("reward", "done", "stage_flags", "failure_code"):
        np.testing.assert_array_equal(got[k], ref[k], err_msg=k)
    # float32 observations: bitwise on the machine that recorded them; a loose
    # tolerance leaves room for another CPU's libm / BLAS rounding
    for k in ("initial_state", "initial_privileged", "state", "privileged"):
        np.testing.assert_allclose(got[k], ref[k], rtol=0, atol=1e-4, err_msg=k)


def _record() -> None:
    data = _rollout()
    data["mujoco_version"] = np.array(mujoco.__version__)
    os.makedirs(DATA, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=DATA, suffix=".npz")
    os.close(fd)
    np.savez_compressed(tmp, **data)
    os.replace(tmp, REFERENCE)
    print(f"wrote {REFERENCE}: {len(data['state'])} steps")


if __name__ == "__main__":
    if sys.argv[1:] != ["--record"]:
        raise SystemExit("usage: python tests/envs/test_reference_rollout.py --record")
    _record()
