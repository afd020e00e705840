"""The run's config: composed by Hydra from ``recipes/conf/``, checked against a structured schema.

:func:`load_config` composes ``config.yaml`` with its groups (``env/``, ``model/``, ``task/``,
``preset/``) and the ``key=value`` overrides. :func:`validate` checks the result before any work
starts, and raises :class:`ConfigError` naming the bad field:

* types and unknown keys: the composed config is merged into the dataclass schema below
  (OmegaConf structured configs; the model section's schema is the one of ``model.kind``);
* ranges and choices: each field's ``metadata`` (:func:`num`, :func:`choice`, :func:`items`);
* the few rules that tie fields together (:data:`RULES`), e.g. ``executor.execute_steps <= chunk_len``.

The schema describes the fields; ``recipes/conf/*.yaml`` holds their values and a one-line
comment each.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any, Callable, List, Optional

from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

CONF_DIR = str(Path(__file__).resolve().parent.parent / "conf")
STAGES = ("collect_demos", "train_progress", "filter", "train_policy", "evaluate", "warmup", "steer", "report")
#: the offline rows, in the report's order; ``oracle_filtered`` is BC on the demos with the ground-truth
#: failed-attempt steps removed (what filtering can give at all), read against ``filtered``
VARIANTS = ("all", "filtered", "oracle_filtered", "filtered_mirror")
#: the progress models the filter scores with (train_progress trains all three at equal budget)
FILTER_MODELS = ("distributional", "scalar", "regression")
#: flow noise of an evaluation pass: ε = 0 (the prior's mode) or ε ~ N(0, I)
NOISE_MODES = ("zero", "sample")
LOGGERS = ("csv", "tensorboard", "wandb")
#: ``CategoricalTD3BCLoss``'s choices (kept here so that validating a config imports no torch)
BOOTSTRAPS = ("actor", "data")
TARGET_ENSEMBLES = ("min", "mean")
#: how ρ reads the progress critic's distribution (``torchrl_grrl.data.PROGRESS_READINGS``)
PROGRESS_READINGS = ("mean", "given_success")
#: where the rollout stages (collect_demos, evaluate, warmup, steer) run their simulators
COLLECTOR_BACKENDS = ("local", "ray")


class ConfigError(ValueError):
    """A config value is invalid; the message names the field."""


def load_config(overrides: list[str] | None = None) -> DictConfig:
    """Compose ``recipes/conf/config.yaml`` with Hydra and the given ``key=value`` overrides."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        cfg = compose(config_name="config", overrides=list(overrides or []))
    return cfg


def forced_stages(cfg) -> set[str]:
    """The stages ``force`` names (``true``/``all``: every stage)."""
    f = cfg.force
    if f is True or f == "all" or f == "true":
        return set(STAGES)
    if f is False or f is None or f == "none":
        return set()
    if isinstance(f, str):
        f = [f]
    return set(f)


# ----------------------------------------------------------------------------- field constraints
def num(default, lo=None, hi=None, *, lo_open: bool = False, hi_open: bool = False):
    """A number in ``[lo, hi]`` (``lo_open`` / ``hi_open``: the bound excluded; ``None``: unbounded)."""
    return field(default=default, metadata={"range": (lo, hi, lo_open, hi_open)})


def choice(default, options):
    """One of ``options``."""
    return field(default=default, metadata={"choices": tuple(options)})


def items(default, min_len: int = 0, **each):
    """A list of at least ``min_len`` items; ``each``: ``range=(lo, hi)`` or ``choices=(...)`` per item."""
    return field(default_factory=lambda: list(default), metadata={"min_len": min_len, **each})


def _fail(name: str, msg: str, value: Any):
    raise ConfigError(f"config field '{name}' {msg}, got {value!r}.")


def _check_range(name, v, rng):
    lo, hi, lo_open, hi_open = rng
    if v is None:
        return
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        _fail(name, "must be a number", v)
    if lo is not None and not (v > lo if lo_open else v >= lo):
        _fail(name, f"must be {'>' if lo_open else '>='} {lo}", v)
    if hi is not None and not (v < hi if hi_open else v <= hi):
        _fail(name, f"must be {'<' if hi_open else '<='} {hi}", v)


def _check_fields(schema, node, prefix: str = "") -> None:
    """The metadata constraints of every field of ``schema`` on the (typed) ``node``."""
    for f in fields(schema):
        name, v = f"{prefix}{f.name}", node[f.name]
        if is_dataclass(f.type if not isinstance(f.type, str) else None) or isinstance(v, DictConfig):
            sub = _SECTIONS.get(name)
            if sub is not None:
                _check_fields(sub, v, f"{name}.")
            continue
        meta = f.metadata
        if "range" in meta:
            _check_range(name, v, meta["range"])
        if "choices" in meta and v not in meta["choices"]:
            _fail(name, f"must be one of {list(meta['choices'])}", v)
        if "min_len" in meta:
            if not isinstance(v, ListConfig) or len(v) < meta["min_len"]:
                _fail(name, f"must be a list of at least {meta['min_len']} items", v)
            for x in v:
                if "each_range" in meta:
                    try:
                        _check_range(name, x, meta["each_range"])
                    except ConfigError:
                        lo, hi = meta["each_range"][:2]
                        _fail(name, f"must hold numbers in [{lo}, {hi}]" if hi is not None else
                              f"must hold numbers >= {lo}", list(v))
                if "each_choices" in meta and x not in meta["each_choices"]:
                    _fail(name, f"must hold items of {list(meta['each_choices'])}", list(v))


# ----------------------------------------------------------------------------- the schema
@dataclass
class RunSchema:
    name: str = "quick"
    root: str = "runs"
    upstream: Optional[str] = None


@dataclass
class EnvSchema:
    pixels: bool = False
    cameras: List[str] = field(default_factory=list)
    image_size: int = num(64, 8)


@dataclass
class TaskSchema:
    difficulty: float = num(0.0, 0.0, 1.0)
    target_eyelets: List[int] = items([2], 1, each_range=(1, 4, False, False))
    target_ends: List[str] = items(["left", "right"], 1, each_choices=("left", "right"))
    max_steps: int = num(500, 1)
    eyelet_radius: float = num(0.011, 0.0, lo_open=True)
    eyelet_pitch: float = num(0.03, 0.0, lo_open=True)
    grasp_capture: float = num(0.015, 0.0, 0.03)  # TaskConfig's range


@dataclass
class TeleopSchema:
    hesitation_prob: float = num(0.05, 0.0, 1.0)
    hesitation_steps: List[int] = items([4, 14], 2)
    speed_range: List[float] = items([0.85, 1.15], 2)
    jitter: float = num(0.0008, 0.0)
    miss_prob: float = num(0.25, 0.0, 1.0)
    miss_offset: float = num(0.012, 0.0)
    drop_prob: float = num(0.02, 0.0, 1.0)
    fail_prob: float = num(0.02, 0.0, 1.0)
    dart_std: float = num(0.003, 0.0, 0.05)
    dart_corr: float = num(0.95, 0.0, 1.0, hi_open=True)
    lineup_error: float = num(0.0, 0.0, 0.05)
    lineup_servo: bool = False
    servo_gain: float = num(0.15, 0.0, 1.0, lo_open=True)
    servo_tol: float = num(0.0015, 0.0, lo_open=True)
    miss_first_attempt: bool = False


@dataclass
class MLPModelSchema:
    kind: str = "mlp"
    hidden: List[int] = items([256, 256], 1, each_range=(1, None, False, False))
    flow_steps: int = num(10, 1)
    noise_bound: Optional[float] = num(3.0, 0.0, lo_open=True)
    actor_scale: float = num(3.0, 0.0, lo_open=True)
    relative_actions: str = choice("measured", ("command", "measured", "none"))
    command_features: bool = False
    egocentric: bool = True
    egocentric_readers: str = choice("policy", ("all", "policy"))
    goal_features: bool = True
    critic_init_value: Optional[float] = num(0.0, 0.0, 1.0)
    critic_arch: str = choice("per_head", ("per_head", "masked"))


@dataclass
class GRRLModelSchema:
    kind: str = "grrl"
    d_model: int = num(256, 1)
    num_heads: int = num(8, 1)
    backbone_layers: int = num(6, 2)
    mlp_ratio: int = num(4, 1)
    flow_steps: int = num(10, 1)
    noise_bound: Optional[float] = num(3.0, 0.0, lo_open=True)
    max_instruction_len: int = num(16, 1)


MODEL_SCHEMAS = {"mlp": MLPModelSchema, "grrl": GRRLModelSchema}


@dataclass
class CollectDemosSchema:
    num_demos: int = num(150, 2)
    workers: int = num(2, 1)
    checkpoint_every: int = num(4, 1)
    max_steps: Optional[int] = num(700, 1)


@dataclass
class CollectorSchema:
    backend: str = choice("local", COLLECTOR_BACKENDS)
    ray_address: str = "auto"  # auto | local | <host>:<port> (checked by _collector)
    ray_num_cpus_per_worker: float = num(1.0, 0.0, lo_open=True)
    ray_connect_timeout_s: float = num(10.0, 0.0, lo_open=True)


@dataclass
class DataSchema:
    source: str = "teleop"  # teleop | lerobot:<path> (checked by _data)


@dataclass
class TrainProgressSchema:
    steps: int = num(1500, 1)
    batch_slices: int = num(8, 1)
    slice_len: int = num(16, 1)
    lr: float = num(1e-3, 0.0, lo_open=True)
    tau: float = num(0.05, 0.0, 1.0, lo_open=True)
    alpha: float = num(0.05, 0.0, lo_open=True)
    policy_noise: float = num(0.01, 0.0)
    noise_clip: float = num(0.02, 0.0)
    bootstrap: str = choice("data", BOOTSTRAPS)
    target_ensemble: str = choice("mean", TARGET_ENSEMBLES)
    hindsight_weight: float = num(0.0, 0.0)
    reading: str = choice("given_success", PROGRESS_READINGS)
    mc_warmstart: int = num(1500, 0)
    baseline_steps: Optional[int] = num(None, 0)
    heldout_demos: int = num(10, 0)
    mae_threshold: float = num(0.05, 0.0, 1.0, lo_open=True)
    checkpoint_every: int = num(500, 1)


@dataclass
class FilterSchema:
    delta: float = num(0.05, 0.0)
    label_horizon: int = num(10, 1)
    require_progress_check: bool = True
    model: str = choice("distributional", FILTER_MODELS)
    window: Optional[int] = num(None, 1)


@dataclass
class TrainPolicySchema:
    variants: List[str] = items(list(VARIANTS), 1, each_choices=VARIANTS)
    seeds: List[int] = items([0], 1, each_range=(0, None, False, False))
    steps: int = num(8000, 1)
    batch_size: int = num(256, 1)
    lr: float = num(1e-3, 0.0, lo_open=True)
    lr_schedule: str = choice("cosine", ("constant", "cosine"))
    ema_decay: float = num(0.999, 0.0, 1.0, hi_open=True)
    mirror_p: float = num(0.5, 0.0, 1.0)
    cut_chunks: bool = False
    checkpoint_every: int = num(500, 1)
    workers: int = num(1, 1)


@dataclass
class ExecutorSchema:
    kind: str = choice("receding", ("receding", "temporal_ensemble"))
    execute_steps: int = num(10, 1)
    ensemble_decay: float = num(0.01)
    jerk_weight: float = num(0.0, 0.0)


@dataclass
class EvaluateSchema:
    episodes: int = num(20, 1)
    workers: int = num(2, 1)
    seed: int = num(1000, 0)
    noise: List[str] = items(["zero"], 1, each_choices=NOISE_MODES)
    time_limit_min: Optional[float] = num(None, 0.0, lo_open=True)


@dataclass
class WarmupSchema:
    episodes: int = num(8, 1)
    source: str = choice("offline", ("start", "offline"))
    realign_updates: int = num(200, 0)
    realign_target: str = choice("td", ("td", "return"))
    workers: int = num(2, 1)
    sigma: float = num(1.0, 0.0, lo_open=True)
    heldout_every: int = num(5, 0)
    heldout_batches: int = num(8, 1)


#: what ``steer.start_from`` may name besides a variant: the best-evaluated offline policy
START_BEST = "best"


@dataclass
class SteerSchema:
    start_from: str = choice("filtered_mirror", (*VARIANTS, START_BEST))
    start_seed: int = num(0, 0)
    trust_region: str = choice("norm", ("norm", "box"))
    trust_scale: float = num(0.5, 0.0, lo_open=True)
    rounds: int = num(6, 1)
    episodes_per_round: int = num(4, 1)
    updates_per_round: int = num(50, 1)
    batch_slices: int = num(16, 2)
    slice_len: int = num(20, 1)
    steps_per_batch: int = num(50, 1)
    lr: float = num(3e-4, 0.0, lo_open=True)
    tau: float = num(0.005, 0.0, 1.0, lo_open=True)
    sigma_init: float = num(0.6, 0.0)
    sigma_end: float = num(0.3, 0.0)
    penalty_coef: float = num(1.0, 0.0)
    workers: int = num(2, 1)
    on_policy_capacity: int = num(20_000, 1)
    off_policy_capacity: int = num(100_000, 1)
    eval_every: int = num(0, 0)
    eval_episodes: int = num(4, 1)


@dataclass
class ConfigSchema:
    """Every field of a run (the model section is checked against ``MODEL_SCHEMAS[model.kind]``)."""

    run: RunSchema = field(default_factory=RunSchema)
    preset_name: str = "quick"
    device: str = "cpu"
    seed: int = num(0, 0)
    force: Any = field(default_factory=list)
    stages: List[str] = items(list(STAGES), 1)
    logger: str = choice("csv", LOGGERS)
    torch_threads: int = num(1, 1)
    chunk_len: int = num(10, 1)
    num_atoms: int = num(51, 2)
    gamma: float = num(0.998, 0.0, 1.0, lo_open=True)
    env: EnvSchema = field(default_factory=EnvSchema)
    model: Any = None
    task: TaskSchema = field(default_factory=TaskSchema)
    teleop: TeleopSchema = field(default_factory=TeleopSchema)
    collect_demos: CollectDemosSchema = field(default_factory=CollectDemosSchema)
    collector: CollectorSchema = field(default_factory=CollectorSchema)
    data: DataSchema = field(default_factory=DataSchema)
    train_progress: TrainProgressSchema = field(default_factory=TrainProgressSchema)
    filter: FilterSchema = field(default_factory=FilterSchema)
    train_policy: TrainPolicySchema = field(default_factory=TrainPolicySchema)
    executor: ExecutorSchema = field(default_factory=ExecutorSchema)
    evaluate: EvaluateSchema = field(default_factory=EvaluateSchema)
    warmup: WarmupSchema = field(default_factory=WarmupSchema)
    steer: SteerSchema = field(default_factory=SteerSchema)


_SECTIONS = {f.name: f.default_factory for f in fields(ConfigSchema) if is_dataclass(f.default_factory)}


# ----------------------------------------------------------------------------- rules across fields
def _rule(cond: bool, name: str, msg: str, value: Any) -> None:
    if not cond:
        _fail(name, msg, value)


def _device(cfg) -> None:
    import torch

    try:
        device = torch.device(cfg.device)
    except (RuntimeError, TypeError) as err:
        raise ConfigError(f"config field 'device' is not a torch device ({err}), got {cfg.device!r}.") from None
    if device.type == "cuda":
        _rule(torch.cuda.is_available(), "device", "asks for CUDA but no CUDA device is available", cfg.device)


def _run(cfg) -> None:
    name = cfg.run.name
    seps = {"/", os.sep, os.altsep} - {None}
    # '.' and '..' are no folder of their own: the run dir would be run.root itself or its parent
    _rule(bool(name) and not any(c in name for c in seps) and name not in (".", ".."), "run.name",
          "must be a non-empty folder name (no path separator, not '.' or '..')", name)
    _rule(bool(cfg.run.root), "run.root", "must be a path", cfg.run.root)
    up = cfg.run.upstream
    if up is not None:
        _rule(Path(up).is_dir(), "run.upstream", "names no run directory", up)
        _rule(Path(up).resolve() != (Path(cfg.run.root) / cfg.run.name).resolve(), "run.upstream",
              "is this run's own directory", up)


def _stages(cfg) -> None:
    f = cfg.force
    if isinstance(f, (ListConfig, list)):
        bad = [s for s in f if not isinstance(s, str) or s not in STAGES]
        _rule(not bad, "force", f"lists unknown stages {bad}; stages are {list(STAGES)}", list(f))
        named = list(f)
    else:  # the type checked exactly: 1 == True and 0 == False, but force=1 is no stage list
        _rule(isinstance(f, bool) or f is None or (isinstance(f, str) and (f in ("all", "none", "true")
                                                                         or f in STAGES)), "force",
              f"must be true, false, a stage or a list of stages {list(STAGES)}", f)
        named = [f] if isinstance(f, str) and f in STAGES else []
    stages = list(cfg.stages)
    # a forced stage that does not run would be silently ignored (its done.json kept, later stages skipped)
    idle = [s for s in named if s not in stages]
    _rule(not idle, "force", f"names {idle}, not in stages={stages}: a stage that does not run is not redone; "
          f"add it to `stages` (or drop it from `force`)", named if isinstance(f, (ListConfig, list)) else f)
    bad = [s for s in stages if s not in STAGES]
    _rule(not bad, "stages", f"lists unknown stages {bad}; stages are {list(STAGES)}", stages)
    _rule(stages == [s for s in STAGES if s in stages], "stages", f"must keep the pipeline order {list(STAGES)}",
          stages)
    # upstream supplies only the stages before the first one run: with collect_demos first it would be ignored
    _rule(cfg.run.upstream is None or not stages or stages[0] != STAGES[0], "run.upstream",
          f"has nothing to supply when `stages` starts at '{STAGES[0]}' (it copies the finished stages before the "
          f"first one run); list the stages to run after the adopted ones, e.g. stages=[train_policy,evaluate]",
          cfg.run.upstream)
    variants = list(cfg.train_policy.variants)
    _rule(variants == [v for v in VARIANTS if v in variants] and len(set(variants)) == len(variants),
          "train_policy.variants", f"must be distinct and in the order {list(VARIANTS)}", variants)
    seeds = list(cfg.train_policy.seeds)
    _rule(len(set(seeds)) == len(seeds), "train_policy.seeds", "must be distinct", seeds)
    noise = list(cfg.evaluate.noise)
    _rule(noise == [m for m in NOISE_MODES if m in noise] and len(set(noise)) == len(noise), "evaluate.noise",
          f"must be distinct and in the order {list(NOISE_MODES)} (the first is the headline pass)", noise)


def _logger(cfg) -> None:
    if cfg.logger != "csv":
        import importlib.util

        _rule(importlib.util.find_spec(cfg.logger) is not None, "logger",
              f"needs the '{cfg.logger}' package, which is not installed (pip install {cfg.logger})", cfg.logger)


def _env(cfg) -> None:
    from bytemini import CAMERAS

    cams = list(cfg.env.cameras)
    bad = [c for c in cams if c not in CAMERAS]
    _rule(not bad, "env.cameras", f"lists unknown cameras {bad}; available {list(CAMERAS)}", cams)
    _rule(not cfg.env.pixels or cams, "env.cameras", "must name at least one camera when env.pixels=true", cams)


def _scene(cfg) -> None:
    from bytemini.scene import SceneGeometry

    radius, pitch = cfg.task.eyelet_radius, cfg.task.eyelet_pitch
    try:  # the scene knows which rings fit (lace through them, no overlap)
        SceneGeometry(eyelet_radius=radius, eyelet_pitch=pitch)
    except ValueError as err:
        _fail("task.eyelet_radius", f"with task.eyelet_pitch={pitch}: {err}", radius)


def _teleop(cfg) -> None:
    hs = list(cfg.teleop.hesitation_steps)
    _rule(len(hs) == 2 and 1 <= hs[0] < hs[1], "teleop.hesitation_steps",
          "must be [low, high] integers with 1 <= low < high", hs)
    sr = list(cfg.teleop.speed_range)
    _rule(len(sr) == 2 and 0 < sr[0] <= sr[1], "teleop.speed_range", "must be [low, high] with 0 < low <= high", sr)


def _model(cfg) -> None:
    m = cfg.model
    if m.kind == "mlp":
        _rule(not cfg.env.pixels, "model.kind",
              "is 'mlp', which reads state + privileged only; use model=grrl with env=pixels", m.kind)
    else:
        _rule(m.d_model % m.num_heads == 0, "model.num_heads", f"must divide model.d_model={m.d_model}", m.num_heads)


def _executor(cfg) -> None:
    _rule(cfg.executor.execute_steps <= cfg.chunk_len, "executor.execute_steps", f"must be <= {cfg.chunk_len}",
          cfg.executor.execute_steps)


def _warmup(cfg) -> None:
    every = cfg.warmup.heldout_every
    _rule(every != 1, "warmup.heldout_every",
          "must be 0 (no held-out check) or >= 2 (1 holds out every warm-up episode, leaving none to re-align on)",
          every)


def _steer(cfg) -> None:
    bs = cfg.steer.batch_slices
    _rule(bs % 2 == 0, "steer.batch_slices", "must be even (half off-policy, half on-policy)", bs)
    start, variants = cfg.steer.start_from, list(cfg.train_policy.variants)
    _rule(start == START_BEST or start in variants, "steer.start_from",
          f"names a variant that train_policy.variants={variants} does not train; name one of them or "
          f"'{START_BEST}'", start)


#: ``data.source`` prefix of a LeRobot v3 dataset on disk
LEROBOT_PREFIX = "lerobot:"


def lerobot_source(cfg) -> Path | None:
    """The LeRobot dataset ``data.source`` names (``lerobot:<path>``), or ``None`` for ``teleop``."""
    source = cfg.data.source
    return Path(source[len(LEROBOT_PREFIX):]).expanduser() if source.startswith(LEROBOT_PREFIX) else None


def _data(cfg) -> None:
    source = cfg.data.source
    _rule(source == "teleop" or source.startswith(LEROBOT_PREFIX), "data.source",
          f"must be 'teleop' or '{LEROBOT_PREFIX}<path>'", source)
    path = lerobot_source(cfg)
    if path is not None:
        _rule((path / "meta" / "info.json").is_file(), "data.source",
              f"names no LeRobot dataset (no {path / 'meta' / 'info.json'})", source)


#: ``collector.ray_address`` values that are not a ``<host>:<port>``: an existing cluster found the way
#: ``ray.init(address="auto")`` finds it (``RAY_ADDRESS``, else the last ``ray start`` on this machine), or
#: a new single-machine cluster started by the driver
RAY_ADDRESS_WORDS = ("auto", "local")


def ray_host_port(address: str) -> tuple[str, int] | None:
    """``(host, port)`` of a ``collector.ray_address`` that names one (``host:port``, the head node's GCS),
    ``None`` for ``auto`` / ``local``; raises :class:`ConfigError` for anything else."""
    if address in RAY_ADDRESS_WORDS:
        return None
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536 or "/" in host:
        _fail("collector.ray_address", f"must be one of {list(RAY_ADDRESS_WORDS)} or <host>:<port> "
              "(e.g. 10.0.0.1:6379, the head node's `ray start --head` address)", address)
    return host.strip("[]"), int(port)


def _collector(cfg) -> None:
    c = cfg.collector
    ray_host_port(str(c.ray_address))  # the form is checked whatever the backend (a typo is a typo)
    if c.backend == "ray":
        import importlib.util

        _rule(importlib.util.find_spec("ray") is not None, "collector.backend",
              "is 'ray', which needs the 'ray' package, not installed here (pip install 'torchrl-grrl[ray]')",
              c.backend)


#: checks that tie fields together, run after the schema's (types, ranges, choices)
RULES: tuple[Callable[[DictConfig], None], ...] = (
    _run, _device, _stages, _logger, _env, _scene, _teleop, _model, _executor, _warmup, _steer, _data, _collector,
)


def _typed(schema, node, prefix: str) -> DictConfig:
    """``node`` merged into ``schema`` (types converted and checked; unknown keys refused)."""
    try:
        return OmegaConf.merge(OmegaConf.structured(schema), node)
    except OmegaConfBaseException as err:
        key = str(getattr(err, "full_key", "") or "").split("[")[0]
        name = f"{prefix}{key}" if key else prefix.rstrip(".") or "config"
        reason = str(err).splitlines()[0]
        raise ConfigError(f"config field '{name}' is invalid: {reason}.") from None


def validate(cfg: DictConfig) -> DictConfig:
    """Check every field before any work starts; raise :class:`ConfigError` naming the bad field.

    Returns ``cfg`` itself (unchanged: the stages read the composed values as they are)."""
    model = cfg.get("model")
    kind = model.get("kind") if isinstance(model, DictConfig) else None
    if kind not in MODEL_SCHEMAS:
        _fail("model.kind", f"must be one of {list(MODEL_SCHEMAS)}", kind)
    typed = _typed(ConfigSchema, OmegaConf.masked_copy(cfg, [k for k in cfg if k != "model"]), "")
    typed.model = _typed(MODEL_SCHEMAS[kind], cfg.model, "model.")
    _check_fields(ConfigSchema, typed)
    _check_fields(MODEL_SCHEMAS[kind], typed.model, "model.")
    for rule in RULES:
        rule(typed)
    return cfg
