"""A human-like demonstrator on top of each task's scripted expert, with labelled mistakes.

The layer imitates the shoe-lacing teleoperator: the expert's action plus

* **jitter**: Gaussian noise on every action;
* **pauses**: the operator holds still (zero action) for a few steps; not a mistake, not labelled;
* **aimed-off attempts**: the expert aimed at a wrong goal (:attr:`TaskSpec.aim_off`) for a
  stretch of steps, which fails, after which the operator retries from wherever that left the
  system. Those steps are labelled suboptimal (``"suboptimal_label"``) and the first step of the
  retry is a **retry keyframe** (:attr:`TrajectoryMetadata.retry_keyframes`);
* **giving up**: in a fraction of episodes the operator stops trying partway and wanders until the
  time limit (labelled; the episode fails).

Everything is drawn from one ``numpy`` generator seeded by ``(task seed, episode)``, and the suite
env is seeded the same way, so a dataset is a pure function of its seed. Episodes end at the
first success (sparse reward 1 there, terminal) or at the task's ``max_steps`` (reward 0,
terminal: failures are absorbing as in :func:`torchrl_grrl.data.terminal_success_reward`).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_grrl.data import LABEL_KEY, terminal_success_reward, TrajectoryDataset, TrajectoryMetadata

from benchmarks.dmc.tasks import flat_obs, make_env, TaskSpec

__all__ = ["NoiseConfig", "demonstrate", "build_dataset", "PRIVILEGED"]

#: the MLP model family reads a privileged vector; suite tasks have none, so one constant entry
PRIVILEGED = ("observation", "privileged")


@dataclass(frozen=True)
class NoiseConfig:
    """The demonstrator's human-like noise.

    Attributes:
        jitter: std of the Gaussian noise added to every action (action units, range [-1, 1]).
        p_pause: per-step probability of starting a pause.
        mean_fumbles: expected aimed-off attempts per episode (Poisson, at most 3).
        p_give_up: probability that the operator plans to give up at a random step (the episode then
            fails); a planned step that falls inside a fumble or a pause passes without a give-up, so
            fewer episodes give up than this (the metadata's ``gave_up`` says which did).
    """

    jitter: float = 0.1
    p_pause: float = 0.01
    mean_fumbles: float = 1.0
    p_give_up: float = 0.1

    @classmethod
    def clean(cls) -> "NoiseConfig":
        return cls(jitter=0.0, p_pause=0.0, mean_fumbles=0.0, p_give_up=0.0)


def demonstrate(spec: TaskSpec, seed: int, noise: NoiseConfig = NoiseConfig()) -> tuple[TensorDict, TrajectoryMetadata]:
    """One demonstration: a ``[T]`` TED trajectory with labels, and its metadata."""
    env = make_env(spec, seed)
    rng = np.random.default_rng(seed)
    ts = env.reset()
    while spec.success(env.physics):  # an initial state that already succeeds teaches nothing
        ts = env.reset()
    physics = env.physics
    act_dim = int(env.action_spec().shape[0])
    horizon = int(0.7 * spec.typical_steps)
    n_fumbles = min(3, int(rng.poisson(noise.mean_fumbles)))
    fumble_starts = sorted(set(int(t) for t in rng.integers(1, max(2, horizon), n_fumbles)))
    give_up_at = int(rng.integers(1, max(2, spec.typical_steps))) if rng.random() < noise.p_give_up else -1

    obs, nxt, acts, last_acts, labels = [], [], [], [], []
    keyframes: list[int] = []
    mode, left, aim = "expert", 0, None
    next_fumble = 0  # a retry gets some steps of its own before the next aimed-off attempt
    wander = np.zeros(act_dim)
    last = np.zeros(act_dim)
    success = gave_up = False
    o = flat_obs(ts.observation)
    for t in range(spec.max_steps):
        if mode == "expert":
            if t == give_up_at:
                mode = "wander"
                gave_up = True
            elif fumble_starts and t >= max(fumble_starts[0], next_fumble):
                fumble_starts.pop(0)
                mode, left, aim = "fumble", int(rng.integers(*spec.fumble_steps)), spec.aim_off(physics, rng)
            elif rng.random() < noise.p_pause:
                mode, left = "pause", int(rng.integers(2, spec.pause_max + 1))
        if mode == "wander":
            if t % 10 == 0:
                wander = rng.uniform(-1, 1, act_dim)
            a = wander
        elif mode == "pause":
            a = np.zeros(act_dim)
        elif mode == "fumble":
            a = spec.expert(physics, aim, rng)
        else:
            a = spec.expert(physics, None, rng)
        a = np.clip(np.asarray(a, dtype=np.float64) + noise.jitter * rng.standard_normal(act_dim), -1.0, 1.0)
        bad = mode in ("fumble", "wander")
        ts = env.step(a)
        o_next = flat_obs(ts.observation)
        obs.append(o), nxt.append(o_next), acts.append(a.astype(np.float32)), last_acts.append(last.astype(np.float32))
        labels.append(bad)
        o, last = o_next, a
        if spec.success(physics):
            success = True
            break
        if mode in ("fumble", "pause"):
            left -= 1
            if left <= 0:
                if mode == "fumble":
                    keyframes.append(t + 1)  # the retry starts at the next step
                    next_fumble = t + 1 + spec.fumble_steps[0]
                mode, aim = "expert", None
    T = len(acts)
    A = torch.from_numpy(np.stack(acts))
    last_a = torch.from_numpy(np.stack(last_acts))
    traj = TensorDict({
        ("observation", "state"): torch.from_numpy(np.stack(obs)),
        PRIVILEGED: torch.zeros(T, 1),
        ("observation", "last_action"): last_a,
        "action": A,
        ("next", "observation", "state"): torch.from_numpy(np.stack(nxt)),
        ("next", *PRIVILEGED): torch.zeros(T, 1),
        ("next", "observation", "last_action"): A.clone(),
        LABEL_KEY: torch.tensor(labels),
    }, [T])
    traj = terminal_success_reward(traj, success)
    meta = TrajectoryMetadata(
        spec.instruction, success, retry_keyframes=tuple(k for k in keyframes if k < T), labels_known=True,
        source="teleop", extra={"seed": int(seed), "gave_up": gave_up},
    )
    return traj, meta


def build_dataset(spec: TaskSpec, root: str | Path, *, num_demos: int, seed: int,
                  noise: NoiseConfig = NoiseConfig()) -> TrajectoryDataset:
    """Generate ``num_demos`` demonstrations (episode seeds ``seed * 100003 + i``) into a new dataset;
    an existing complete dataset at ``root`` is reopened instead (the data are a function of the seed)."""
    root = Path(root)
    if (root / "manifest.json").is_file():
        ds = TrajectoryDataset(root)
        have = sum(m.source == "teleop" for m in ds.metadata)
        if have != num_demos or ds.env_id != f"dm_control/{spec.name}":
            raise ValueError(f"{root} holds {have} demonstrations of {ds.env_id!r}, not {num_demos} of "
                             f"'dm_control/{spec.name}'; delete it or use another directory")
        return ds
    trajs, metas = zip(*(demonstrate(spec, seed * 100003 + i, noise) for i in range(num_demos)))
    return TrajectoryDataset.create(root, list(trajs), list(metas), env_id=f"dm_control/{spec.name}")
