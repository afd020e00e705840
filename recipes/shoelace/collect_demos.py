"""Stage 1: scripted-teleoperator demonstrations (with hesitations, misses, retries, drops) to a dataset.

    python -m recipes.shoelace.collect_demos [key=value ...]

Outputs ``<run>/collect_demos/demos``: a :class:`torchrl_grrl.data.TrajectoryDataset` (TED layout,
memory-mapped) of the teleoperated episodes with their metadata (instruction, success, retry
keyframes, ground-truth labels: every suboptimal step, and the failed attempts alone) followed by the hindsight failures of every
successful episode with retries (:func:`torchrl_grrl.data.add_hindsight_failures`).

With ``data.source=lerobot:<path>`` the demos are imported from a LeRobot v3 dataset on disk instead
(:func:`torchrl_grrl.data.import_lerobot`; e.g. one written by :func:`torchrl_grrl.data.export_lerobot`
from another run): it must carry the keys the later stages read, with this env's shapes.

The scripted operator plans on privileged simulator facts and drives the env step by step, so it
cannot be a TorchRL collector policy; ``collect_demos.workers`` processes each run a simulator and an
operator (``collector.backend=ray``: each demo is one Ray task, the same call; docs/ray.md). Episodes are appended in groups of ``checkpoint_every`` (atomic appends): an interrupted
run resumes after the last group written.
"""
from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import multiprocessing as mp

import torch

from recipes.shoelace.config import lerobot_source
from recipes.shoelace.demos import dataset_path, teleop_rows
from recipes.shoelace.rollouts import add_last_action, env_kwargs, last_action_transform, teleop_noise
from recipes.shoelace.rundir import stage_dir, stage_main
from recipes.shoelace.training import progress_bar

_WORKER = {}


def _init_worker(kwargs, noise):
    torch.set_num_threads(1)
    from bytemini import make_env

    _WORKER["env"], _WORKER["noise"] = make_env(**kwargs), noise


def _episode(seed: int):
    from bytemini.teleop import collect_episode

    td, meta = collect_episode(_WORKER["env"], seed=seed, noise=_WORKER["noise"])
    return seed, td, {k: meta[k] for k in ("success", "retry_keyframes", "instruction", "failure",
                                           "stage_reached", "num_steps")}


def _demo_episode(kwargs, noise, seed: int):
    """:func:`_episode` in a process that may not have been initialised for these kwargs (a Ray worker:
    its env is made on its first demo and kept for the next ones, as a pool process keeps its own)."""
    key = repr(sorted(kwargs.items()))
    if _WORKER.get("key") != key:
        if "env" in _WORKER:
            _WORKER["env"].close()
        _init_worker(kwargs, noise)
        _WORKER["key"] = key
    _WORKER["noise"] = noise
    return _episode(seed)


def _episodes(cfg, seeds: list[int], workers: int):
    """``(seed, td, meta)`` of every operator episode, in order of completion: ``workers`` spawned
    processes, or one Ray task per episode (``collector.backend=ray``)."""
    from recipes.shoelace.ray_backend import map_tasks, use_ray

    kwargs, noise = demo_env_kwargs(cfg), teleop_noise(cfg)
    if use_ray(cfg):
        calls = [(kwargs, noise, s) for s in seeds]
        for _, result in map_tasks(cfg, _demo_episode, calls, what=f"collect_demos ({len(seeds)} demos)"):
            yield result
        return
    with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                                initargs=(kwargs, noise)) as pool:
        for fut in cf.as_completed([pool.submit(_episode, s) for s in seeds]):
            yield fut.result()


def to_dataset_record(td, meta):
    """An operator episode -> (TED trajectory, TrajectoryMetadata) for the dataset.

    The trajectory carries both ground-truth columns as bool ``[T]``: ``"suboptimal_label"``
    (every non-optimal step) and ``"failed_attempt_label"`` (the failed attempts alone,
    :data:`bytemini.teleop.FAILED_ATTEMPT_KEY`).

    The episode's last step becomes terminal with the paper's sparse reward
    (:func:`terminal_success_reward`): success and failures are both absorbing.
    """
    from bytemini.teleop import FAILED_ATTEMPT_KEY

    from torchrl_grrl.data import LABEL_KEY, TrajectoryMetadata, terminal_success_reward

    T = td.shape[0]
    # success and failure (fumble, give-up, time-out) are both absorbing for the progress critic
    traj = terminal_success_reward(td.exclude("language_instruction"), meta["success"], terminated=True)
    label = td.get(LABEL_KEY) if LABEL_KEY in td.keys() else td.get(("label", "suboptimal"))
    traj.set(LABEL_KEY, label.reshape(T).bool())
    # the failed attempts alone (not the back-off, not the retry): a per-step column the
    # dataset and its hindsight prefixes carry as they carry any other
    traj.set(FAILED_ATTEMPT_KEY, td.get(FAILED_ATTEMPT_KEY).reshape(T).bool())
    add_last_action(traj)
    keyframes = [int(k) for k in meta["retry_keyframes"] if 1 <= int(k) < T]
    info = TrajectoryMetadata(
        meta["instruction"], bool(meta["success"]), retry_keyframes=sorted(set(keyframes)), source="teleop",
        extra={"seed": int(meta["seed"]), "failure": meta["failure"], "stage_reached": meta["stage_reached"],
               "num_steps": T},
    )
    return traj, info


def demo_max_steps(cfg) -> int:
    """The operator's time budget per demo: ``collect_demos.max_steps``, or the task's own limit."""
    m = cfg.collect_demos.get("max_steps")
    return int(cfg.task.max_steps) if m is None else int(m)


def demo_env_kwargs(cfg) -> dict:
    """The env the operator records in: the task's, with the operator's time budget as its step limit
    (a teleoperator is not cut off at the policy's evaluation limit; the policies still are)."""
    kw = env_kwargs(cfg)
    kw["config"] = dataclasses.replace(kw["config"], max_steps=demo_max_steps(cfg))
    return kw


def _env_spec(cfg):
    from bytemini import make_env
    from torchrl.envs import TransformedEnv

    probe = TransformedEnv(make_env(**demo_env_kwargs(cfg)), last_action_transform())
    spec, action = probe.observation_spec, probe.full_action_spec
    probe.close()
    return spec, action


def import_demos(cfg, source) -> None:
    """``data.source=lerobot:<path>``: the demos come from a LeRobot v3 dataset on disk.

    Every trajectory is checked against this env's spec (the observation and action keys the later
    stages read, with their per-step shapes and dtypes) before anything is written; the previous
    action is derived from the actions when the dataset has none (as the teleop path does), and a failed
    demo without the operator's failure name gets ``extra["failure"] = "imported"`` (the filter's
    plots name it)."""
    from torchrl_grrl.data import DatasetSpecError, import_lerobot, spec_signature
    from recipes.shoelace.rollouts import LAST_ACTION_KEY

    spec, action = _env_spec(cfg)
    want = {**spec_signature(spec), **spec_signature(action)}
    needed = ["observation/state", "observation/privileged", "observation/last_action", "action"]
    if cfg.env.pixels:
        needed += [f"observation/image/{c}" for c in cfg.env.cameras]

    def check(td, meta):
        if meta.source == "teleop" and not meta.success and "failure" not in meta.extra:
            meta = dataclasses.replace(meta, extra={**meta.extra, "failure": "imported"})
        if LAST_ACTION_KEY not in td.keys(True):
            add_last_action(td)
        for name in needed:
            key = tuple(name.split("/"))
            key = key[0] if len(key) == 1 else key
            if key not in td.keys(True, True):
                raise DatasetSpecError(f"collect_demos: data.source={cfg.data.source}: the dataset has no {name!r} "
                                       f"(needed by the later stages; env shape {want[name]['shape']}).")
            v = td.get(key)
            got = {"shape": list(v.shape[1:]), "dtype": str(v.dtype)}
            if got != {k: want[name][k] for k in ("shape", "dtype")}:
                raise DatasetSpecError(f"collect_demos: data.source={cfg.data.source}: {name!r} is {got}, this env's "
                                       f"spec says {want[name]['shape']} {want[name]['dtype']}.")
        return td, meta

    import_lerobot(source, dataset_path(cfg), transform=check, env_id="ByteMini-v2/ShoeLacing")


def summary(ds, root) -> dict:
    """What collect_demos reports about the dataset (teleop rows: recorded or imported demos)."""
    teleop = [m for m in ds.metadata if m.source == "teleop"]
    hind = sum(m.source == "hindsight" for m in ds.metadata)
    success = sum(m.success for m in teleop) / len(teleop)
    rows = teleop_rows(ds)
    steps = int(rows.sum())
    labels = ds.data["suboptimal_label"][rows].float().mean().item()
    has_failed = "failed_attempt_label" in ds.data.keys()
    failed = ds.data["failed_attempt_label"][rows].float().mean().item() if has_failed else None
    retries = sum(len(m.retry_keyframes) for m in teleop)
    known = all("stage_reached" in m.extra for m in teleop)  # recorded by the operator, not by LeRobot
    stage = {k: (sum(bool(m.extra["stage_reached"].get(k)) for m in teleop) / len(teleop) if known else None)
             for k in ("picked", "threaded", "handed_over", "pulled_tight", "put_down")}
    return {
        "line": f"{len(teleop)} demos ({success:.0%} successful, {steps} steps, {retries} retries, "
                f"{labels:.0%} steps labelled suboptimal, "
                f"{f'{failed:.0%}' if failed is not None else 'no'} failed attempts) + {hind} hindsight failures",
        "demos": len(teleop), "demo_success": success, "demo_steps": steps, "hindsight_failures": hind,
        "retry_keyframes": retries, "suboptimal_fraction": labels,
        "failed_attempt_fraction": failed, "demo_stage_rates": stage,
        "dataset": str(root),
    }


def run(cfg) -> dict:
    from bytemini import make_env

    from torchrl_grrl.data import TrajectoryDataset, add_hindsight_failures

    stage_dir(cfg, "collect_demos")
    root = dataset_path(cfg)
    source = lerobot_source(cfg)
    if source is not None:
        if not root.exists():
            import_demos(cfg, source)
        add_hindsight_failures(TrajectoryDataset(root))  # (a dataset exported from a run has them already)
        return summary(TrajectoryDataset(root), root)
    n = int(cfg.collect_demos.num_demos)
    ds = TrajectoryDataset(root) if root.exists() else None
    have = sum(m.source == "teleop" for m in ds.metadata) if ds is not None else 0
    from torchrl.envs import TransformedEnv

    probe = TransformedEnv(make_env(**demo_env_kwargs(cfg)), last_action_transform())
    spec = probe.observation_spec
    probe.close()
    seeds = [int(cfg.seed) * 100_000 + i for i in range(have, n)]
    bar = progress_bar(n, "collect_demos", initial=have)
    group = int(cfg.collect_demos.checkpoint_every)
    workers = min(int(cfg.collect_demos.workers), max(len(seeds), 1))
    pending: dict[int, tuple] = {}
    if seeds:
        buffered = []
        next_seed = 0  # write in seed order so a resume continues where the dataset stops
        for seed, td, meta in _episodes(cfg, seeds, workers):
            meta["seed"] = seed
            pending[seed] = to_dataset_record(td, meta)
            bar.update(1)
            ready = []
            while next_seed < len(seeds) and seeds[next_seed] in pending:
                ready.append(pending.pop(seeds[next_seed]))
                next_seed += 1
            buffered.extend(ready)
            while len(buffered) >= group or (buffered and next_seed == len(seeds)):
                part, buffered = buffered[:group], buffered[group:]
                trajs, metas = zip(*part)
                if ds is None:
                    ds = TrajectoryDataset.create(root, list(trajs), list(metas), env_spec=spec,
                                                  env_id="ByteMini-v2/ShoeLacing", capacity=2 * n * demo_max_steps(cfg))
                else:
                    ds.append(list(trajs), list(metas))
    bar.close()
    ds = TrajectoryDataset(root, env_spec=spec)
    add_hindsight_failures(ds)
    return summary(TrajectoryDataset(root), root)


def main(argv=None):
    return stage_main("collect_demos", run, argv)


if __name__ == "__main__":
    main()
