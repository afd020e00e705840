"""Robot-agnostic data pipeline (paper Secs. 3.1-3.3).

* :mod:`.dataset`: on-disk TED datasets with trajectory metadata, atomic writes.
* :mod:`.hindsight`: sparse terminal-success rewards, hindsight failures.
* :mod:`.progress`: progress scoring, the δ-drop filter, the filtered sampler.
* :mod:`.progress_baselines`: training of the regression and scalar TD3+BC progress baselines
  (their networks: :mod:`torchrl_grrl.modules.mlp_chunk`).
* :mod:`.actions`: relative actions (index pairs from the robot), chunks of stored rows.
* :mod:`.filter_quality`: precision / recall / F1 / AUROC, the progress plot.
* :mod:`.symmetry` / :mod:`.mirror`: the mirror interface and MirrorTransform.
* :mod:`.replay`: off-/on-policy replay with policy-version tags.
* :mod:`.synthetic`: a state-only demonstrator with labelled mistakes.
* :mod:`.lerobot`: LeRobot v3.0 datasets in and out (pyarrow, no ``lerobot`` package).
"""
from torchrl_grrl.data.actions import episode_chunks, RelativeActions
from torchrl_grrl.data.dataset import (
    AttachInstruction,
    DatasetSpecError,
    EPISODE_KEY,
    LABEL_KEY,
    spec_signature,
    TrajectoryDataset,
    TrajectoryMetadata,
)
from torchrl_grrl.data.hindsight import (
    add_hindsight_failures,
    discounted_return,
    hindsight_failures,
    terminal_success_reward,
)
from torchrl_grrl.data.mirror import append_mirrored, MirrorTransform
from torchrl_grrl.data.progress import (
    DROP_KEY,
    filter_dataset,
    FilteredChunkSampler,
    progress_from_logits,
    PROGRESS_KEY,
    PROGRESS_READINGS,
    progress_mc_error,
    ProgressScorer,
    SUBOPTIMAL_KEY,
    suboptimal_mask,
    window_max_drop,
)
from torchrl_grrl.data.replay import DualReplayBuffer, MarkSliceEnds, ON_POLICY_KEY, VERSION_KEY
from torchrl_grrl.data.symmetry import SignedPermutation, Symmetry

__all__ = [
    "RelativeActions",
    "episode_chunks",
    "AttachInstruction",
    "DatasetSpecError",
    "EPISODE_KEY",
    "LABEL_KEY",
    "spec_signature",
    "TrajectoryDataset",
    "TrajectoryMetadata",
    "add_hindsight_failures",
    "discounted_return",
    "hindsight_failures",
    "terminal_success_reward",
    "export_lerobot",
    "import_lerobot",
    "LeRobotFormatError",
    "append_mirrored",
    "MirrorTransform",
    "DROP_KEY",
    "filter_dataset",
    "FilteredChunkSampler",
    "progress_from_logits",
    "PROGRESS_KEY",
    "PROGRESS_READINGS",
    "ProgressScorer",
    "progress_mc_error",
    "SUBOPTIMAL_KEY",
    "suboptimal_mask",
    "window_max_drop",
    "DualReplayBuffer",
    "MarkSliceEnds",
    "ON_POLICY_KEY",
    "VERSION_KEY",
    "SignedPermutation",
    "Symmetry",
]


_LAZY = {"export_lerobot", "import_lerobot", "LeRobotFormatError"}


def __getattr__(name):
    # imported on first use: `python -m torchrl_grrl.data.lerobot` then runs a module not yet imported
    if name in _LAZY:
        from torchrl_grrl.data import lerobot

        return getattr(lerobot, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
