"""What every stage shares: config loading and validation, the run directory, loggers, envs, rollouts.

Run directory layout (one folder per stage, ``<run.root>/<run.name>/<stage>/``); a
stage is *done* when its ``done.json`` exists. ``done.json`` is written
atomically after every other output of the stage, and records the stage's
summary and the fingerprint of the config sections it depends on (a later run
with different values for them is refused instead of silently reusing stale
outputs; pass ``force=[stage]`` to redo it).
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
import uuid
from functools import partial
from pathlib import Path
from typing import Any, Callable

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("RL_WARNINGS", "False")

import torch
from omegaconf import DictConfig, ListConfig, OmegaConf

CONF_DIR = str(Path(__file__).resolve().parent.parent / "conf")
STAGES = ("collect_demos", "train_progress", "filter", "train_policy", "evaluate", "warmup", "steer", "report")
VARIANTS = ("all", "filtered", "filtered_mirror")
LOGGERS = ("csv", "tensorboard", "wandb")
STAGE_FLAG_NAMES = ("picked", "threaded", "handed_over", "pulled_tight", "success")

# config sections each stage's outputs depend on (upstream sections are added)
_OWN_SECTIONS = {
    "collect_demos": ["env", "task", "teleop", "collect_demos", "seed"],
    "train_progress": ["model", "chunk_len", "num_atoms", "gamma", "train_progress"],
    "filter": ["filter"],
    "train_policy": ["train_policy"],
    "evaluate": ["executor", "evaluate"],
    "warmup": ["warmup"],
    "steer": ["steer"],
    "report": [],
}
# settings that change how fast a stage runs, not what it produces
_NEUTRAL = {"workers", "checkpoint_every", "device", "torch_threads"}


class ConfigError(ValueError):
    """A config value is invalid; the message names the field."""


# ----------------------------------------------------------------------------- config
def load_config(overrides: list[str] | None = None) -> DictConfig:
    """Compose ``recipes/conf/config.yaml`` with Hydra and the given ``key=value`` overrides."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        cfg = compose(config_name="config", overrides=list(overrides or []))
    return cfg


def _check(cond: bool, field: str, msg: str, value: Any) -> None:
    if not cond:
        raise ConfigError(f"config field '{field}' {msg}, got {value!r}.")


def _get(cfg, field):
    node = cfg
    for part in field.split("."):
        if not isinstance(node, DictConfig) or part not in node:
            raise ConfigError(f"config field '{field}' is missing.")
        node = node[part]
    return node


def _int(cfg, field, lo=None, hi=None):
    v = _get(cfg, field)
    _check(isinstance(v, int) and not isinstance(v, bool), field, "must be an integer", v)
    if lo is not None:
        _check(v >= lo, field, f"must be >= {lo}", v)
    if hi is not None:
        _check(v <= hi, field, f"must be <= {hi}", v)
    return v


def _float(cfg, field, lo=None, hi=None, lo_open=False, hi_open=False):
    v = _get(cfg, field)
    _check(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v), field, "must be a number", v)
    if lo is not None:
        _check(v > lo if lo_open else v >= lo, field, f"must be {'>' if lo_open else '>='} {lo}", v)
    if hi is not None:
        _check(v < hi if hi_open else v <= hi, field, f"must be {'<' if hi_open else '<='} {hi}", v)
    return v


def _choice(cfg, field, options):
    v = _get(cfg, field)
    _check(v in options, field, f"must be one of {list(options)}", v)
    return v


def _list(cfg, field, min_len=0):
    v = _get(cfg, field)
    _check(isinstance(v, ListConfig) and len(v) >= min_len, field, f"must be a list of at least {min_len} items", v)
    return list(v)


def forced_stages(cfg) -> set[str]:
    f = cfg.force
    if f is True or f == "all" or f == "true":
        return set(STAGES)
    if f is False or f is None or f == "none":
        return set()
    if isinstance(f, str):
        f = [f]
    return set(f)


def validate(cfg: DictConfig) -> DictConfig:
    """Check every field before any work starts; raise :class:`ConfigError` naming the bad field."""
    _check(isinstance(cfg.run.name, str) and cfg.run.name and "/" not in cfg.run.name, "run.name",
           "must be a non-empty folder name", cfg.run.name)
    _check(isinstance(cfg.run.root, str) and cfg.run.root, "run.root", "must be a path", cfg.run.root)
    try:
        device = torch.device(cfg.device)
    except (RuntimeError, TypeError) as err:
        raise ConfigError(f"config field 'device' is not a torch device ({err}), got {cfg.device!r}.") from None
    if device.type == "cuda":
        _check(torch.cuda.is_available(), "device", "asks for CUDA but no CUDA device is available", cfg.device)
    _int(cfg, "seed", 0)
    f = cfg.force
    if isinstance(f, (ListConfig, list)):
        bad = [s for s in f if s not in STAGES]
        _check(not bad, "force", f"lists unknown stages {bad}; stages are {list(STAGES)}", list(f))
    else:
        _check(f in (True, False, None, "all", "none", "true") or f in STAGES, "force",
               f"must be true, false, a stage or a list of stages {list(STAGES)}", f)
    stages = _list(cfg, "stages", 1)
    bad = [s for s in stages if s not in STAGES]
    _check(not bad, "stages", f"lists unknown stages {bad}; stages are {list(STAGES)}", stages)
    _check(stages == [s for s in STAGES if s in stages], "stages", f"must keep the pipeline order {list(STAGES)}",
           stages)
    logger = _choice(cfg, "logger", LOGGERS)
    if logger != "csv":
        import importlib.util

        _check(importlib.util.find_spec(logger) is not None, "logger",
               f"needs the '{logger}' package, which is not installed (pip install {logger})", logger)
    _int(cfg, "torch_threads", 1)
    H = _int(cfg, "chunk_len", 1)
    _int(cfg, "num_atoms", 2)
    _float(cfg, "gamma", 0.0, 1.0, lo_open=True)
    # env
    _check(isinstance(cfg.env.pixels, bool), "env.pixels", "must be true or false", cfg.env.pixels)
    cams = _list(cfg, "env.cameras")
    from bytemini import CAMERAS

    bad = [c for c in cams if c not in CAMERAS]
    _check(not bad, "env.cameras", f"lists unknown cameras {bad}; available {list(CAMERAS)}", cams)
    _check(not cfg.env.pixels or cams, "env.cameras", "must name at least one camera when env.pixels=true", cams)
    _int(cfg, "env.image_size", 8)
    # task
    _float(cfg, "task.difficulty", 0.0, 1.0)
    eyelets = _list(cfg, "task.target_eyelets", 1)
    _check(all(isinstance(k, int) and 1 <= k <= 4 for k in eyelets), "task.target_eyelets",
           "must hold eyelet indices in 1..4", eyelets)
    ends = _list(cfg, "task.target_ends", 1)
    _check(all(e in ("left", "right") for e in ends), "task.target_ends", "must hold 'left' and/or 'right'", ends)
    _int(cfg, "task.max_steps", 1)
    radius = _float(cfg, "task.eyelet_radius", 0.0, lo_open=True)
    pitch = _float(cfg, "task.eyelet_pitch", 0.0, lo_open=True)
    _float(cfg, "task.grasp_capture", 0.0, 0.03)  # TaskConfig's range
    from bytemini.scene import SceneGeometry

    try:  # the scene knows which rings fit (lace through them, no overlap)
        SceneGeometry(eyelet_radius=radius, eyelet_pitch=pitch)
    except ValueError as err:
        _check(False, "task.eyelet_radius", f"with task.eyelet_pitch={pitch}: {err}", radius)
    # teleop
    for k in ("hesitation_prob", "miss_prob", "drop_prob", "fail_prob"):
        _float(cfg, f"teleop.{k}", 0.0, 1.0)
    for k in ("jitter", "miss_offset"):
        _float(cfg, f"teleop.{k}", 0.0)
    hs = _list(cfg, "teleop.hesitation_steps", 2)
    _check(len(hs) == 2 and all(isinstance(x, int) for x in hs) and 1 <= hs[0] < hs[1], "teleop.hesitation_steps",
           "must be [low, high] integers with 1 <= low < high", hs)
    sr = _list(cfg, "teleop.speed_range", 2)
    _check(len(sr) == 2 and 0 < sr[0] <= sr[1], "teleop.speed_range", "must be [low, high] with 0 < low <= high", sr)
    # model
    kind = _choice(cfg, "model.kind", ("mlp", "grrl"))
    _int(cfg, "model.flow_steps", 1)
    nb = cfg.model.noise_bound
    _check(nb is None or (isinstance(nb, (int, float)) and nb > 0), "model.noise_bound", "must be > 0 or null", nb)
    if kind == "mlp":
        hidden = _list(cfg, "model.hidden", 1)
        _check(all(isinstance(h, int) and h >= 1 for h in hidden), "model.hidden", "must hold positive integers",
               hidden)
        _float(cfg, "model.actor_scale", 0.0, lo_open=True)
        _choice(cfg, "model.relative_actions", ("command", "measured", "none"))
        civ = cfg.model.get("critic_init_value")
        _check(civ is None or (isinstance(civ, (int, float)) and 0.0 <= civ <= 1.0), "model.critic_init_value",
               "must be in [0, 1] or null", civ)
        cf = cfg.model.get("command_features")
        _check(isinstance(cf, bool), "model.command_features", "must be true or false", cf)
        _check(not cfg.env.pixels, "model.kind",
               "is 'mlp', which reads state + privileged only; use model=grrl with env=pixels", kind)
    else:
        d = _int(cfg, "model.d_model", 1)
        h = _int(cfg, "model.num_heads", 1)
        _check(d % h == 0, "model.num_heads", f"must divide model.d_model={d}", h)
        _int(cfg, "model.backbone_layers", 2)
        _int(cfg, "model.mlp_ratio", 1)
        _int(cfg, "model.max_instruction_len", 1)
    # stages
    _int(cfg, "collect_demos.num_demos", 2)
    _int(cfg, "collect_demos.workers", 1)
    _int(cfg, "collect_demos.checkpoint_every", 1)
    _int(cfg, "train_progress.steps", 1)
    _int(cfg, "train_progress.batch_slices", 1)
    sl = _int(cfg, "train_progress.slice_len", 1)
    _float(cfg, "train_progress.lr", 0.0, lo_open=True)
    _float(cfg, "train_progress.tau", 0.0, 1.0, lo_open=True)
    _float(cfg, "train_progress.alpha", 0.0, lo_open=True)
    _float(cfg, "train_progress.policy_noise", 0.0)
    _float(cfg, "train_progress.noise_clip", 0.0)
    _int(cfg, "train_progress.baseline_steps", 0)
    _int(cfg, "train_progress.checkpoint_every", 1)
    _check(sl >= 1, "train_progress.slice_len", "must be >= 1", sl)
    _float(cfg, "filter.delta", 0.0)
    _int(cfg, "filter.label_horizon", 1)
    variants = _list(cfg, "train_policy.variants", 1)
    bad = [v for v in variants if v not in VARIANTS]
    _check(not bad, "train_policy.variants", f"lists unknown variants {bad}; variants are {list(VARIANTS)}", variants)
    _check(variants == [v for v in VARIANTS if v in variants] and len(set(variants)) == len(variants),
           "train_policy.variants", f"must be distinct and in the order {list(VARIANTS)}", variants)
    _int(cfg, "train_policy.steps", 1)
    _int(cfg, "train_policy.batch_size", 1)
    _float(cfg, "train_policy.lr", 0.0, lo_open=True)
    _float(cfg, "train_policy.mirror_p", 0.0, 1.0)
    _choice(cfg, "train_policy.lr_schedule", ("constant", "cosine"))
    _float(cfg, "train_policy.ema_decay", 0.0, 1.0, hi_open=True)
    _int(cfg, "train_policy.checkpoint_every", 1)
    _choice(cfg, "executor.kind", ("receding", "temporal_ensemble"))
    _int(cfg, "executor.execute_steps", 1, H)
    _float(cfg, "executor.ensemble_decay")
    _float(cfg, "executor.jerk_weight", 0.0)
    _int(cfg, "evaluate.episodes", 1)
    _int(cfg, "evaluate.workers", 1)
    _int(cfg, "evaluate.seed", 0)
    _choice(cfg, "evaluate.noise", ("zero", "sample"))
    _int(cfg, "warmup.episodes", 1)
    _int(cfg, "warmup.realign_updates", 0)
    _int(cfg, "warmup.workers", 1)
    _float(cfg, "warmup.sigma", 0.0, lo_open=True)
    _int(cfg, "steer.rounds", 1)
    _int(cfg, "steer.episodes_per_round", 1)
    _int(cfg, "steer.updates_per_round", 1)
    bs = _int(cfg, "steer.batch_slices", 2)
    _check(bs % 2 == 0, "steer.batch_slices", "must be even (half off-policy, half on-policy)", bs)
    _int(cfg, "steer.slice_len", 1)
    _int(cfg, "steer.steps_per_batch", 1)
    _float(cfg, "steer.lr", 0.0, lo_open=True)
    _float(cfg, "steer.tau", 0.0, 1.0, lo_open=True)
    _float(cfg, "steer.sigma_init", 0.0)
    _float(cfg, "steer.sigma_end", 0.0)
    _float(cfg, "steer.penalty_coef", 0.0)
    _int(cfg, "steer.workers", 1)
    _int(cfg, "steer.on_policy_capacity", 1)
    _int(cfg, "steer.off_policy_capacity", 1)
    _int(cfg, "steer.eval_every", 0)
    _int(cfg, "steer.eval_episodes", 1)
    return cfg


# ----------------------------------------------------------------------------- run directory
def run_dir(cfg) -> Path:
    return Path(cfg.run.root) / cfg.run.name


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
    return {k: _strip(container[k]) for k in sections if k in container}


def _flat(d, prefix=""):
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_mismatch(cfg, stage: str, info: dict) -> list[str]:
    old, new = _flat(info.get("config", {})), _flat(fingerprint(cfg, stage))
    return [f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]


def write_json_atomic(path: Path, payload: Any) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    with open(tmp, "w") as f:
        json.dump(payload, f, indent=1, default=float)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_text_atomic(path: Path, text: str) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def save_atomic(obj: Any, path: Path) -> None:
    """``torch.save`` to a temp name, then rename (a crash never leaves a half-written file)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_if_exists(path: Path):
    path = Path(path)
    return torch.load(path, weights_only=False) if path.is_file() else None


# ----------------------------------------------------------------------------- logging
def make_logger(cfg, stage: str, name: str | None = None):
    """A TorchRL logger (``cfg.logger``) writing under the stage directory."""
    from torchrl.record.loggers import get_logger

    exp = name or stage
    log_dir = str(stage_dir(cfg, stage) / "logs")
    kind = cfg.logger
    kwargs = {}
    if kind == "wandb":
        kwargs = dict(project="torchrl-grrl", group=cfg.run.name)
    return get_logger(kind, logger_name=log_dir, experiment_name=exp, **kwargs)


def log_scalars(logger, values: dict, step: int) -> None:
    for k, v in values.items():
        logger.log_scalar(k, float(v), step=step)


def progress_bar(total: int, desc: str, initial: int = 0):
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=desc, dynamic_ncols=True, leave=False,
                disable=os.environ.get("GRRL_NO_TQDM") == "1")


# ----------------------------------------------------------------------------- envs and rollouts
def task_config(cfg):
    from bytemini import TaskConfig
    from bytemini.scene import SceneGeometry

    t = cfg.task
    geometry = SceneGeometry(eyelet_radius=float(t.eyelet_radius), eyelet_pitch=float(t.eyelet_pitch))
    return TaskConfig(difficulty=float(t.difficulty), target_eyelets=tuple(t.target_eyelets),
                      target_ends=tuple(t.target_ends), max_steps=int(t.max_steps), geometry=geometry,
                      grasp_capture=float(t.grasp_capture))


def teleop_noise(cfg):
    from bytemini.teleop import TeleopNoise

    n = cfg.teleop
    return TeleopNoise(hesitation_prob=n.hesitation_prob, hesitation_steps=tuple(n.hesitation_steps),
                       speed_range=tuple(n.speed_range), jitter=n.jitter, miss_prob=n.miss_prob,
                       miss_offset=n.miss_offset, drop_prob=n.drop_prob, fail_prob=n.fail_prob)


def env_kwargs(cfg) -> dict:
    kw = dict(config=task_config(cfg), pixels=bool(cfg.env.pixels))
    if cfg.env.pixels:
        kw.update(cameras=tuple(cfg.env.cameras), image_size=int(cfg.env.image_size))
    return kw


def _make_worker_env(threads: int, **kwargs):
    torch.set_num_threads(threads)
    from bytemini import make_env

    return make_env(**kwargs)


#: the previous step's action as an observation (NaN on the first step): what the robot was commanded
LAST_ACTION_KEY = ("observation", "last_action")


def last_action_transform():
    """TorchRL's ``LastAction`` writing :data:`LAST_ACTION_KEY` (NaN after a reset)."""
    from torchrl.envs.transforms import LastAction

    return LastAction(out_keys=[LAST_ACTION_KEY], default="nan")


def add_last_action(td):
    """The :data:`LAST_ACTION_KEY` columns an env with :func:`last_action_transform` would have written,
    for one recorded episode ``[T]`` (root: the previous action, NaN at ``t=0``; ``"next"``: the action)."""
    action = td.get("action")
    prev = torch.cat([torch.full_like(action[:1], float("nan")), action[:-1]])
    return td.set(LAST_ACTION_KEY, prev).set(("next", *LAST_ACTION_KEY), action.clone())


def robot_symmetry():
    """The robot's published mirror symmetry plus :data:`LAST_ACTION_KEY` (mirrored like the action)."""
    from bytemini.symmetry import make_symmetry

    from torchrl_grrl.data import Symmetry

    sym = make_symmetry()
    return Symmetry(vectors={**sym.vectors, LAST_ACTION_KEY: sym.vectors["action"]},
                    camera_pairs=sym.camera_pairs, word_pairs=sym.word_pairs)


def make_batched_env(cfg, workers: int, seed: int):
    """``workers`` simulator processes (``ParallelEnv``; ``SerialEnv`` for 1) with ``InitTracker`` and the
    last action in the observation."""
    from torchrl.envs import Compose, EnvCreator, InitTracker, ParallelEnv, SerialEnv, TransformedEnv

    fn = partial(_make_worker_env, 1, **env_kwargs(cfg))
    base = ParallelEnv(workers, EnvCreator(fn), mp_start_method="spawn") if workers > 1 else SerialEnv(1, fn)
    env = TransformedEnv(base, Compose(InitTracker(), last_action_transform()))
    env.set_seed(seed)
    return env


def env_facts(cfg) -> dict:
    """Sizes, bounds and instruction vocabulary of the configured env (one throw-away instance)."""
    from bytemini import make_env

    env = make_env(**env_kwargs(cfg))
    try:
        facts = dict(
            state_dim=env.sim.state_dim,
            privileged_dim=env.sim.privileged_dim,
            action_dim=env.sim.action_dim,
            low=env.action_spec.low.clone(),
            high=env.action_spec.high.clone(),
            cameras=tuple(cfg.env.cameras) if cfg.env.pixels else (),
            image_size=(int(cfg.env.image_size),) * 2,
            instructions=[env.sim.instruction_text(e, k) for e in cfg.task.target_ends for k in cfg.task.target_eyelets],
        )
    finally:
        env.close()
    return facts


def on_device(module, device):
    """``module`` run on ``device`` for CPU envs: inputs moved there, outputs moved back."""
    from tensordict.nn import TensorDictModuleBase

    device = torch.device(device)
    if device.type == "cpu":
        return module

    class OnDevice(TensorDictModuleBase):
        def __init__(self):
            super().__init__()
            self.module = module
            self.in_keys, self.out_keys = list(module.in_keys), list(module.out_keys)

        def forward(self, td):
            present = [k for k in self.in_keys if k in td.keys(True)]
            out = self.module(td.select(*present).to(device))
            for k in self.out_keys:
                if k in out.keys(True):
                    td.set(k, out.get(k).to(td.device or "cpu"))
            return td

    return OnDevice()


def make_executor(cfg, policy, facts, kind: str | None = None):
    """Receding-horizon execution of the policy's chunks, or ACT-style temporal ensembling
    (``kind``, default ``executor.kind``), plus the trajectory optimiser when ``jerk_weight > 0``."""
    from torchrl_grrl.deploy import RecedingHorizonExecutor, TrajectoryOptimizer

    H, A = int(cfg.chunk_len), facts["action_dim"]
    optimizer = None
    if cfg.executor.jerk_weight > 0:
        # rotation-vector blocks of both wrists (see bytemini.task's action layout)
        optimizer = TrajectoryOptimizer(H, A, jerk_weight=float(cfg.executor.jerk_weight), low=facts["low"],
                                        high=facts["high"], rotation_vectors=[[3, 4, 5], [10, 11, 12]])
    if (kind or cfg.executor.kind) == "temporal_ensemble":
        from torchrl_grrl.deploy import TemporalEnsembleExecutor

        return TemporalEnsembleExecutor(on_device(policy, cfg.device), horizon=H, action_dim=A,
                                        decay=float(cfg.executor.ensemble_decay), optimizer=optimizer)
    return RecedingHorizonExecutor(on_device(policy, cfg.device), horizon=H, action_dim=A, execute_steps=int(cfg.executor.execute_steps),
                                   optimizer=optimizer)


def episode_records(rollout) -> list[dict]:
    """Per-env first-episode outcome of a ``[num_envs, T]`` rollout: stage flags, success, length, failure."""
    from bytemini import FAILURE_CODES

    done = rollout["next", "done"].squeeze(-1)  # [N, T]
    out = []
    for i in range(done.shape[0]):
        idx = torch.nonzero(done[i]).flatten()
        end = int(idx[0]) if len(idx) else done.shape[1] - 1
        flags = rollout["next", "stage_flags"][i, end].tolist()
        success = bool(rollout["next", "reward"][i, : end + 1].sum() > 0)
        rec = {n: bool(f) for n, f in zip(STAGE_FLAG_NAMES[:4], flags[:4])}
        rec.update(success=success, length=end + 1, finished=bool(len(idx)),
                   failure=FAILURE_CODES.get(int(rollout["next", "failure_code"][i, end].item()), "?"))
        out.append(rec)
    return out


@torch.no_grad()
def run_episodes(cfg, executor, *, episodes: int, seed: int, workers: int, desc: str, keep_frames: bool = False):
    """``episodes`` episodes of ``executor`` on ``workers`` parallel envs seeded from ``seed``.

    Rounds of ``workers`` episodes; round ``r`` seeds its envs with ``seed + r * workers`` so the
    same ``seed`` gives the same layouts for every policy. Deterministic exploration mode.
    Returns ``(records, frames)``; ``frames`` holds the head-camera images of the first episode
    (pixel mode and ``keep_frames`` only).
    """
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    workers = min(workers, episodes)
    env = make_batched_env(cfg, workers, seed)
    records, frames = [], None
    bar = progress_bar(episodes, desc)
    try:
        r = 0
        while len(records) < episodes:
            env.set_seed(seed + r * workers)
            with set_exploration_type(ExplorationType.DETERMINISTIC):
                ro = env.rollout(int(cfg.task.max_steps), executor, break_when_any_done=False,
                                 break_when_all_done=True)
            recs = episode_records(ro)[: episodes - len(records)]
            if keep_frames and frames is None and cfg.env.pixels:
                cam = cfg.env.cameras[0]
                frames = ro["next", "observation", "image", cam][0, : recs[0]["length"]].clone()
            records += recs
            bar.update(len(recs))
            r += 1
    finally:
        bar.close()
        env.close()
        restore_threads(cfg)
    return records, frames


def restore_threads(cfg) -> None:
    """Set ``torch_threads`` again after a ParallelEnv or collector closed.

    TorchRL's batched envs give their workers' threads back to the main process when they close
    (``torch.set_num_threads(min(initial, current + num_workers))``): training after that ran
    with two threads on a loaded 2-core machine, and the critic re-alignment slowed from ~0.2 s
    to ~4 s per update."""
    torch.set_num_threads(int(cfg.torch_threads))


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ``k / n`` (95% by default)."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def summarize_records(records: list[dict]) -> dict:
    """Per-stage rates with Wilson 95% intervals."""
    n = len(records)
    out = {"episodes": n}
    for name in STAGE_FLAG_NAMES:
        k = sum(bool(r[name]) for r in records)
        lo, hi = wilson(k, n)
        out[name] = {"rate": k / n if n else 0.0, "count": k, "ci95": [lo, hi]}
    return out


# ----------------------------------------------------------------------------- stage runner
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
    summary = fn(cfg)
    wall = time.perf_counter() - t0
    line = summary.pop("line", "")
    command = f"python -m recipes.shoelace.{Path(sys.argv[0]).stem} " + " ".join(sys.argv[1:])
    info = {"stage": stage, "line": line, "wall_s": round(wall, 1), "summary": summary, "command": command.strip(),
            "versions": package_versions(), "config": fingerprint(cfg, stage),
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S")}
    write_json_atomic(done_path(cfg, stage), info)
    print(f"[{stage}] {line} ({wall:.0f}s)", flush=True)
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
    return run_stage(cfg, stage, fn)


@torch.no_grad()
def _load_state(obj, sd) -> None:
    """``load_state_dict``, tolerating the expanded (stride-0) views TorchRL losses keep of shared buffers."""
    if not isinstance(obj, torch.nn.Module):
        obj.load_state_dict(sd)
        return
    own = obj.state_dict(keep_vars=True)
    missing = sorted(set(own) - set(sd))
    if missing:
        raise KeyError(f"checkpoint lacks {missing[:5]} (saved by a different model config?)")
    for k, t in own.items():
        if any(st == 0 for st in t.stride()) and t.numel() > 1:
            continue  # a shared buffer (e.g. a normaliser) expanded over the ensemble: constant
        t.data.copy_(sd[k])


def train_loop(*, desc: str, steps: int, step_fn: Callable[[int], dict], state: dict, ckpt_path: Path,
               checkpoint_every: int, logger, log_every: int = 50, prefix: str = "") -> dict:
    """Run ``step_fn(step)`` for ``steps`` steps with resumable checkpoints, logging and a progress bar.

    ``state`` maps names to objects with ``state_dict`` / ``load_state_dict`` (modules, losses,
    optimisers); they are saved together with the step counter and the RNG state every
    ``checkpoint_every`` steps (atomically) and restored from ``ckpt_path`` when it exists.
    """
    start, last = 0, {}
    ck = load_if_exists(ckpt_path)
    if ck is not None:
        for k, obj in state.items():
            _load_state(obj, ck[k])
        start, last = int(ck["step"]), ck.get("metrics", {})
        torch.set_rng_state(ck["rng"])
    bar = progress_bar(steps, desc, initial=start)
    try:
        for step in range(start, steps):
            metrics = step_fn(step)
            if step % log_every == 0 or step + 1 == steps:
                last = {k: float(v) for k, v in metrics.items()}
                log_scalars(logger, {f"{prefix}{k}": v for k, v in last.items()}, step)
                bar.set_postfix({k: f"{v:.3g}" for k, v in list(last.items())[:3]}, refresh=False)
            if (step + 1) % checkpoint_every == 0 or step + 1 == steps:
                save_atomic({**{k: obj.state_dict() for k, obj in state.items()}, "step": step + 1,
                             "metrics": last, "rng": torch.get_rng_state()}, ckpt_path)
            bar.update(1)
    finally:
        bar.close()
    return last
