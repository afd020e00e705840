"""The run directory: one folder per stage, ``<run.root>/<run.name>/<stage>/``, and the stage runner.

A stage is *done* when its ``done.json`` exists. ``done.json`` is written atomically after every
other output of the stage, and records the stage's summary and the fingerprint of the config
sections it depends on (a later run with different values for them is refused instead of silently
reusing stale outputs; pass ``force=[stage]`` to redo it). Every file goes through the library's
atomic writers (:mod:`torchrl_grrl.io`).
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Callable

import torch
from omegaconf import DictConfig, OmegaConf

from recipes.shoelace.config import ConfigError, forced_stages, load_config, STAGES, validate
from torchrl_grrl.io import write_json_atomic

#: train_progress's held-out progress check (``<run>/train_progress/<this>``), read by filter and report
PROGRESS_CHECK = "progress_check.json"
#: ``<run>/<stage>/<this>``: the invocations that paused a stage (:class:`StagePaused`), whose wall time and
#: commands its ``done.json`` adds up when it finishes
INVOCATIONS = "invocations.json"

# config sections each stage's outputs depend on (upstream sections are added)
_OWN_SECTIONS = {
    "collect_demos": ["env", "task", "teleop", "collect_demos", "seed", "data.source"],
    "train_progress": ["model", "chunk_len", "num_atoms", "gamma", "train_progress"],
    "filter": ["filter"],
    "train_policy": ["train_policy"],
    "evaluate": ["executor", "evaluate"],
    # the warm-up rolls out and re-aligns with the policy, replay and updater steer will use
    "warmup": ["warmup", "steer.start_from", "steer.start_seed", "steer.batch_slices", "steer.slice_len",
               "steer.steps_per_batch", "steer.lr", "steer.tau"],
    "steer": ["steer"],
    "report": [],
}
# fields added after runs were made, at the value those runs had: left out of the fingerprint at that
# value, so that such runs still resume
_ADDED_AT_DEFAULT = {"data.source": "teleop", "filter.model": "distributional", "filter.window": None,
                     "model.goal_features": False, "teleop.lineup_error": 0.0,
                     "teleop.lineup_servo": False, "train_policy.cut_chunks": False, "teleop.servo_gain": 0.15, "teleop.servo_tol": 0.0015,
                     "warmup.realign_target": "td", "train_progress.reading": "mean",
                     "model.critic_arch": "per_head", "teleop.miss_first_attempt": False}
# settings that change how fast a stage runs (or how much of it one invocation does), not what it produces
_NEUTRAL = {"workers", "checkpoint_every", "device", "torch_threads", "time_limit_min"}


class StagePaused(Exception):
    """A stage stopped at a resumable point before it was done (e.g. ``evaluate.time_limit_min``): no
    ``done.json`` is written; the same command continues it. The pipeline stops there without an error."""


def run_dir(cfg) -> Path:
    return Path(str(cfg.run.root)) / str(cfg.run.name)  # str: `run.name=0` composes to an int


def stage_dir(cfg, stage: str) -> Path:
    d = run_dir(cfg) / stage
    d.mkdir(parents=True, exist_ok=True)
    return d


def done_path(cfg, stage: str) -> Path:
    return run_dir(cfg) / stage / "done.json"


def read_done(cfg, stage: str) -> dict | None:
    p = done_path(cfg, stage)
    if not p.is_file():
        return None
    with open(p) as f:
        return json.load(f)


def require_done(cfg, stage: str, needed_by: str) -> dict:
    info = read_done(cfg, stage)
    if info is None:
        raise FileNotFoundError(
            f"{needed_by}: stage '{stage}' has not finished in {run_dir(cfg)} "
            f"(run `python -m recipes.shoelace.{stage}` or the pipeline first)."
        )
    return info


def _strip(node):
    if isinstance(node, dict):
        return {k: _strip(v) for k, v in node.items() if k not in _NEUTRAL}
    return node


def fingerprint(cfg, stage: str) -> dict:
    """The config sections ``stage``'s outputs depend on (its own and every upstream stage's)."""
    sections: list[str] = []
    for s in STAGES[: STAGES.index(stage) + 1]:
        sections += _OWN_SECTIONS[s]
    container = OmegaConf.to_container(cfg, resolve=True)
    out = {}
    for k in sections:  # a section, or one field of a section ("steer.start_from")
        head, _, field = k.partition(".")
        if head in container and (not field or field in container[head]):
            value = _strip(container[head] if not field else container[head][field])
            if k in _ADDED_AT_DEFAULT and value == _ADDED_AT_DEFAULT[k]:
                continue
            if isinstance(value, dict):  # a whole section: its fields added later, at their default, left out
                value = {f: v for f, v in value.items()
                         if not (f"{k}.{f}" in _ADDED_AT_DEFAULT and v == _ADDED_AT_DEFAULT[f"{k}.{f}"])}
            out[k] = value
    return out


def flat_keys(d: dict, prefix: str = "") -> dict:
    """A nested config dict as ``{"section.field": value}`` (how fingerprints are compared)."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flat_keys(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_mismatch(cfg, stage: str, info: dict) -> list[str]:
    old, new = flat_keys(info.get("config", {})), flat_keys(fingerprint(cfg, stage))
    return [f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]


def load_if_exists(path: Path):
    path = Path(path)
    return torch.load(path, weights_only=False) if path.is_file() else None



def load_batches(folder: Path) -> list:
    """The rollout batches ``batch_*.pt`` saved in ``folder``, in order (warm-up and steering rollouts)."""
    return [torch.load(p, weights_only=False) for p in sorted(folder.glob("batch_*.pt"))]


def adopt_upstream(cfg, first: str) -> list[str]:
    """Copy ``run.upstream``'s finished stages before ``first`` into this run directory (``run.upstream`` set).

    The stages that feed ``first`` and are not done here yet are copied whole (not linked: this run stays
    self-contained, and a later redo in the upstream run cannot change its inputs). Each must be done there
    with this run's values of its config sections: a sweep job may vary only what ``first`` and later stages
    read (e.g. ``train_policy.seeds``, not ``seed``, which the demos depend on). Returns the stages copied.
    """
    up = cfg.run.get("upstream")
    if up is None:
        return []
    import shutil

    up = Path(up)
    copied = []
    for stage in STAGES[: STAGES.index(first)]:
        if read_done(cfg, stage) is not None:  # done here already (a resumed job)
            continue
        done = up / stage / "done.json"
        if not done.is_file():
            raise FileNotFoundError(f"run.upstream={up}: stage '{stage}' has not finished there ({done} is missing); "
                                    f"'{first}' needs it.")
        info = json.loads(done.read_text())
        diff = config_mismatch(cfg, stage, info)
        if diff:
            raise ConfigError(f"run.upstream={up}: stage '{stage}' there was made with a different config "
                              f"({'; '.join(diff[:6])}); a run that reuses it may change only what '{first}' and "
                              f"later stages read.")
        dest = run_dir(cfg) / stage
        tmp = run_dir(cfg) / f".{stage}.upstream-tmp"
        for d in (tmp, dest):  # a half-made copy, or an unfinished stage of this run (not done: no outputs)
            if d.exists():
                shutil.rmtree(d)
        shutil.copytree(up / stage, tmp)
        tmp.rename(dest)  # whole or not at all: done.json arrives with the rest
        copied.append(stage)
    if copied:
        print(f"[upstream] copied {', '.join(copied)} from {up}", flush=True)
    return copied


def run_stage(cfg, stage: str, fn: Callable[[DictConfig], dict], *, skip_done: bool = False,
              force: bool = False) -> dict:
    """Run ``fn(cfg) -> summary`` for ``stage`` and mark it done (atomically, after its outputs).

    With ``skip_done`` a finished stage is not rerun (the pipeline), unless forced (``force=True`` or
    listed in ``cfg.force``); a finished stage
    whose config sections changed is refused. A stage run on its own always reruns (it resumes from
    its checkpoints when they exist, or starts over when forced).
    """
    info = read_done(cfg, stage)
    forced = force or stage in forced_stages(cfg)
    if info is not None and not forced:
        diff = config_mismatch(cfg, stage, info)
        if diff:
            raise ConfigError(
                f"stage '{stage}' in {run_dir(cfg)} was made with a different config ({'; '.join(diff[:6])}); "
                f"pass force=[{stage}] to redo it (and the stages after it), or choose another run.name."
            )
        if skip_done:
            print(f"[{stage}] skipped: done ({info.get('line', '')})", flush=True)
            return {**info, "skipped": True}
    if forced or info is not None:
        # redo from scratch: outputs and checkpoints of this stage go
        import shutil

        d = run_dir(cfg) / stage
        if d.exists():
            shutil.rmtree(d)
    torch.set_num_threads(int(cfg.torch_threads))
    torch.manual_seed(int(cfg.seed) + STAGES.index(stage))
    t0 = time.perf_counter()
    command = (f"python -m recipes.shoelace.{Path(sys.argv[0]).stem} " + " ".join(sys.argv[1:])).strip()
    # the invocations that paused this stage before (their wall time is part of the stage's)
    earlier_path = run_dir(cfg) / stage / INVOCATIONS
    earlier = json.loads(earlier_path.read_text()) if earlier_path.is_file() else []
    try:
        summary = fn(cfg)
    except StagePaused as paused:
        wall = time.perf_counter() - t0
        write_json_atomic(earlier_path, earlier + [{"command": command, "wall_s": round(wall, 1), "paused": True}])
        print(f"[{stage}] paused after {wall:.0f}s: {paused} -- run the same command again to continue", flush=True)
        raise
    wall = time.perf_counter() - t0
    line = summary.pop("line", "")
    invocations = earlier + [{"command": command, "wall_s": round(wall, 1)}]
    total = sum(i["wall_s"] for i in invocations)
    info = {"stage": stage, "line": line, "wall_s": round(total, 1), "summary": summary, "command": command,
            "invocations": invocations, "versions": package_versions(), "config": fingerprint(cfg, stage),
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S")}
    write_json_atomic(done_path(cfg, stage), info)
    more = f"; {total:.0f}s over {len(invocations)} invocations" if len(invocations) > 1 else ""
    print(f"[{stage}] {line} ({wall:.0f}s{more})", flush=True)
    return info


#: the packages whose versions a stage records (and the report states)
VERSIONED = ("torch", "torchrl", "tensordict", "mujoco", "dm-control", "numpy")


def package_versions() -> dict:
    """The installed versions of :data:`VERSIONED` (what this process computes with)."""
    from importlib.metadata import version

    return {name: version(name) for name in VERSIONED}


def stage_main(stage: str, fn: Callable[[DictConfig], dict], argv=None) -> dict:
    """``python -m recipes.shoelace.<stage> [key=value ...]``: compose, validate, run one stage."""
    cfg = validate(load_config(list(sys.argv[1:] if argv is None else argv)))
    adopt_upstream(cfg, stage)
    from recipes.shoelace.ray_backend import preflight

    preflight(cfg, [stage])  # collector.backend=ray: the cluster reached and big enough, before anything goes
    try:
        return run_stage(cfg, stage, fn)
    except StagePaused as paused:
        return {"stage": stage, "paused": str(paused)}


