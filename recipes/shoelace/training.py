"""What every training stage shares: loggers, progress bars and the resumable train loop."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

import torch

from recipes.shoelace.rundir import load_if_exists, stage_dir
from torchrl_grrl.objectives import load_loss_state
from torchrl_grrl.io import save_atomic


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


def train_loop(*, desc: str, steps: int, step_fn: Callable[[int], dict], state: dict, ckpt_path: Path,
               checkpoint_every: int, logger, log_every: int = 50, prefix: str = "") -> dict:
    """Run ``step_fn(step)`` for ``steps`` steps with resumable checkpoints, logging and a progress bar.

    ``state`` maps names to objects with ``state_dict`` / ``load_state_dict`` (modules, losses,
    optimisers); they are saved together with the step counter and the RNG states (CPU, and CUDA once used) every
    ``checkpoint_every`` steps (atomically) and restored from ``ckpt_path`` when it exists.
    """
    start, last = 0, {}
    ck = load_if_exists(ckpt_path)
    if ck is not None:
        for k, obj in state.items():
            load_loss_state(obj, ck[k])
        start, last = int(ck["step"]), ck.get("metrics", {})
        torch.set_rng_state(ck["rng"])
        if ck.get("cuda_rng") and torch.cuda.is_available():  # the noise of batches on the GPU is drawn there
            torch.cuda.set_rng_state_all(ck["cuda_rng"])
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
                             "metrics": last, "rng": torch.get_rng_state(),
                             "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_initialized() else []},
                            ckpt_path)
            bar.update(1)
    finally:
        bar.close()
    return last
