"""The run's demonstration dataset: where it is, which rows are teleoperated, which rows the filter keeps."""
from __future__ import annotations

from pathlib import Path

import torch

from recipes.shoelace.rundir import run_dir


def dataset_path(cfg) -> Path:
    """The dataset ``collect_demos`` writes (and every later stage reads)."""
    return run_dir(cfg) / "collect_demos" / "demos"


def teleop_rows(ds) -> torch.Tensor:
    """``[N]`` bool: rows of teleoperated trajectories (not hindsight copies)."""
    src = torch.tensor([m.source == "teleop" for m in ds.metadata])
    return src[ds.data["episode"].clone()]


def keep_mask(ds, model: str = "distributional") -> torch.Tensor:
    """``[N]`` bool: teleop rows the filter of progress model ``model`` keeps (the filtered BC data;
    ``filter.model``)."""
    return teleop_rows(ds) & ~ds.annotation(f"suboptimal_{model}").clone()
