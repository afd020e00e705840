"""The run directory: one folder per stage, ``<run.root>/<run.name>/<stage>/``, and the stage runner.

A stage is *done* when its ``done.json`` exists. ``done.json`` is written atomically after every
other output of the stage, and records the stage's summary and the fingerprint of the config
sections it depends on (a later run with different values for them is refused instead of silently
reusing stale outputs; pass ``force=[stage]`` to redo it), plus the worker counts that set its episodes
(:data:`_RESULT_WORKERS`). A stage records the same when it starts (``started.json``), so that an
unfinished stage is not resumed under another config either, and a stage is run only on finished
upstream stages made with its config. Every file goes through the library's atomic writers
(:mod:`torchrl_grrl.io`).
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
#: the ``workers`` that do change what a stage produces: ``evaluate.workers`` sets the evaluation layouts' env
#: seeds (``rollouts.episode_layouts``; steer's evaluations run on them too), ``warmup.workers`` /
#: ``steer.workers`` the envs of every rollout batch (their seeds, and how the episodes are cut). They stay out
#: of the fingerprint (records.json's ``settings`` and collate compare it, and the runs made before must still
#: match it) and are recorded beside it, as ``"workers"`` in ``done.json`` / ``started.json`` (:func:`result_workers`):
#: a stage whose record holds other counts is refused as a changed config is. A record without them (made
#: before they were recorded) has none to compare.
_RESULT_WORKERS = {"evaluate": "evaluate.workers", "warmup": "warmup.workers", "steer": "steer.workers"}
#: ``<run>/<stage>/<this>``: the fingerprint and worker counts a stage started with (compared when an unfinished
#: stage is run again)
STARTED = "started.json"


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


def stage_sections(stage: str) -> list[str]:
    """The config sections (a section, or one ``section.field``) that ``stage``'s fingerprint holds: its own and
    every upstream stage's."""
    sections: list[str] = []
    for s in STAGES[: STAGES.index(stage) + 1]:
        sections += _OWN_SECTIONS[s]
    return sections


def fingerprint(cfg, stage: str) -> dict:
    """The config sections ``stage``'s outputs depend on (its own and every upstream stage's)."""
    sections = stage_sections(stage)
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


def recorded_value(flat: dict, key: str, missing=None):
    """``key``'s value in a flat fingerprint (:func:`flat_keys`); for a key it leaves out, the value fingerprints
    leave out (a field added later, at the value the runs made before had: ``_ADDED_AT_DEFAULT``), else
    ``missing``."""
    return flat[key] if key in flat else _ADDED_AT_DEFAULT.get(key, missing)


def result_workers(cfg, stage: str) -> dict:
    """``{"section.workers": n}``: the worker counts that set ``stage``'s episodes or its upstream stages'
    (:data:`_RESULT_WORKERS`), recorded beside its fingerprint."""
    out = {}
    for s in STAGES[: STAGES.index(stage) + 1]:
        if s in _RESULT_WORKERS:
            out[_RESULT_WORKERS[s]] = OmegaConf.select(cfg, _RESULT_WORKERS[s])
    return out


def config_mismatch(cfg, stage: str, info: dict) -> list[str]:
    """``"key: old -> new"`` for every fingerprint key, and every recorded worker count (:func:`result_workers`), in which
    ``info`` (a ``done.json`` or ``started.json``) differs from ``cfg``."""
    old, new = flat_keys(info.get("config", {})), flat_keys(fingerprint(cfg, stage))
    diff = [f"{k}: {recorded_value(old, k)!r} -> {recorded_value(new, k)!r}" for k in sorted(set(old) | set(new))
            if recorded_value(old, k) != recorded_value(new, k)]
    if "workers" in info:  # a record made before the worker counts were recorded has none to compare
        old, new = info["workers"], result_workers(cfg, stage)
        diff += [f"{k}: {old.get(k)!r} -> {new.get(k)!r} (a worker count sets the episodes' env seeds)"
                 for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]
    return diff


def check_upstream(cfg, stage: str) -> None:
    """Refuse to run ``stage`` on a finished upstream stage made with another config (its fingerprint and worker
    counts), naming the stage and the keys; an upstream stage not done is ``stage``'s own ``require_done``'s."""
    for s in STAGES[: STAGES.index(stage)]:
        info = read_done(cfg, s)
        diff = config_mismatch(cfg, s, info) if info is not None else []
        if diff:
            raise ConfigError(
                f"'{stage}' needs stage '{s}', which was made in {run_dir(cfg)} with a different config "
                f"({'; '.join(diff[:6])}); pass force=[{s}] to redo it (and the stages after it), run with the "
                f"config it was made with, or choose another run.name."
            )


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
        here = read_done(cfg, stage)
        if here is not None:  # done here already (a resumed job): with this config, or refused
            diff = config_mismatch(cfg, stage, here)
            if diff:
                raise ConfigError(f"stage '{stage}' in {run_dir(cfg)} (done here already) was made with a different "
                                  f"config ({'; '.join(diff[:6])}); '{first}' needs it: a resumed job keeps the config "
                                  f"it was made with.")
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


def stage_command() -> str:
    """The command line of this invocation, as a stage records it (``invocations.json``, ``done.json``)."""
    return (f"python -m recipes.shoelace.{Path(sys.argv[0]).stem} " + " ".join(sys.argv[1:])).strip()


def _read_json(path: Path):
    return json.loads(path.read_text()) if path.is_file() else None


def paused_by(cfg, stage: str, command: str) -> bool:
    """Whether an invocation of ``command`` paused ``stage`` (:class:`StagePaused`) and it has not finished since."""
    if read_done(cfg, stage) is not None:
        return False
    earlier = _read_json(run_dir(cfg) / stage / INVOCATIONS) or []
    return any(i.get("paused") and i.get("command") == command for i in earlier)


def _has_outputs(d: Path) -> bool:
    """Whether the stage folder ``d`` holds any file besides its ``started.json`` (work an unfinished stage resumes)."""
    return d.is_dir() and any(p.is_file() and p.name != STARTED for p in d.rglob("*"))


def _continued(cfg, stage: str, info: dict | None, command: str) -> str | None:
    """Why ``stage``, which ``cfg.force`` names, is not started over: this same command redid or started it in an
    invocation that paused (:class:`StagePaused`), and "the same command continues". ``None``: it is redone.

    * ``stage`` itself paused under this command (and started with this config): it resumes;
    * ``stage`` is done by this command, with this config, and a later stage of ``cfg.stages`` paused under it:
      it is kept (the command redid it before it paused), and the paused stage continues.

    Once the command has finished every stage, it redoes the forced ones again."""
    d = run_dir(cfg) / stage
    if info is None:
        started = _read_json(d / STARTED)
        if paused_by(cfg, stage, command) and (started is None or not config_mismatch(cfg, stage, started)):
            return "resumed: this command paused it"
        return None
    stages = list(cfg.stages)
    later = [s for s in stages[stages.index(stage) + 1:] if paused_by(cfg, s, command)] if stage in stages else []
    if later and info.get("command") == command and not config_mismatch(cfg, stage, info):
        return f"kept: this command redid it, then paused in {later[0]}"
    return None


def run_stage(cfg, stage: str, fn: Callable[[DictConfig], dict], *, skip_done: bool = False,
              force: bool = False) -> dict:
    """Run ``fn(cfg) -> summary`` for ``stage`` and mark it done (atomically, after its outputs).

    With ``skip_done`` a finished stage is not rerun (the pipeline), unless forced (``force=True`` or
    listed in ``cfg.force``); a finished stage
    whose config sections changed is refused. A stage run on its own always reruns (it resumes from
    its checkpoints when they exist, or starts over when forced).

    Before it runs, every finished upstream stage must have been made with this config (:func:`check_upstream`),
    and an unfinished one (no ``done.json``) resumes only under the config it started with (its
    ``started.json``): otherwise it is refused, or started over when forced. A stage that ``cfg.force`` names and
    that an invocation of the same command paused continues (:func:`_continued`); ``force=True`` (the pipeline,
    after an upstream stage was redone: its inputs changed) always starts it over.
    """
    info = read_done(cfg, stage)
    command = stage_command()
    forced = force or stage in forced_stages(cfg)
    if forced and not force and (why := _continued(cfg, stage, info, command)) is not None:
        forced = False
        print(f"[{stage}] forced, but {why}: the same command continues", flush=True)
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
    check_upstream(cfg, stage)
    d = run_dir(cfg) / stage
    started_path = d / STARTED
    started = _read_json(started_path)
    if info is None and not forced and started is not None and _has_outputs(d):
        diff = config_mismatch(cfg, stage, started)
        if diff:
            raise ConfigError(
                f"stage '{stage}' in {run_dir(cfg)} has not finished and was started with a different config "
                f"({'; '.join(diff[:6])}); run it with the config it started with to continue it, or pass "
                f"force=[{stage}] to start it over (and the stages after it)."
            )
    if forced or info is not None:
        # redo from scratch: outputs and checkpoints of this stage go
        import shutil

        if d.exists():
            shutil.rmtree(d)
        started = None
    if started is None or config_mismatch(cfg, stage, started):  # (a mismatch here: nothing was made under it)
        d.mkdir(parents=True, exist_ok=True)
        write_json_atomic(started_path, {"stage": stage, "config": fingerprint(cfg, stage),
                                         "workers": result_workers(cfg, stage), "command": command,
                                         "started": time.strftime("%Y-%m-%dT%H:%M:%S")})
    torch.set_num_threads(int(cfg.torch_threads))
    torch.manual_seed(int(cfg.seed) + STAGES.index(stage))
    t0 = time.perf_counter()
    # the invocations that paused this stage before (their wall time is part of the stage's)
    earlier_path = d / INVOCATIONS
    earlier = _read_json(earlier_path) or []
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
            "workers": result_workers(cfg, stage), "finished": time.strftime("%Y-%m-%dT%H:%M:%S")}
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


