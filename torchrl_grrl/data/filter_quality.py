"""How well a progress filter finds the labelled mistakes (paper Sec. 3.1, Fig. "progress").

Per step, "suboptimal" as flagged by the δ-drop filter is compared with the
ground-truth labels of the trajectories whose labels are known: precision,
recall and F1 of the mask, AUROC of the drop score (threshold-free). Labels
mark mistake *actions*; a chunk-level filter flags the steps whose chunk
``a[t:t+H]`` contains one, so :func:`dilate_labels` optionally extends every
label ``H - 1`` steps back before comparing. :func:`plot_progress` draws
``ρ`` along one trajectory with its retry keyframes and labelled mistakes.
"""
from __future__ import annotations

import os

import torch
from tensordict.utils import NestedKey

from torchrl_grrl.data.dataset import EPISODE_KEY, LABEL_KEY, TrajectoryDataset

__all__ = ["binary_metrics", "auroc", "dilate_labels", "filter_report", "plot_progress"]


def binary_metrics(pred: torch.Tensor, label: torch.Tensor) -> dict[str, float]:
    """Precision, recall and F1 of boolean predictions (0 where undefined).

    Examples:
        >>> binary_metrics(torch.tensor([1, 1, 0, 0]).bool(), torch.tensor([1, 0, 1, 0]).bool())
        {'precision': 0.5, 'recall': 0.5, 'f1': 0.5}
    """
    pred, label = pred.bool().flatten(), label.bool().flatten()
    if pred.shape != label.shape:
        raise ValueError(f"binary_metrics: {tuple(pred.shape)} predictions vs {tuple(label.shape)} labels.")
    tp = int((pred & label).sum())
    fp = int((pred & ~label).sum())
    fn = int((~pred & label).sum())
    precision = tp / (tp + fp) if tp + fp else 0.0
    recall = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return {"precision": precision, "recall": recall, "f1": f1}


def auroc(score: torch.Tensor, label: torch.Tensor) -> float:
    """Area under the ROC curve = P(score of a positive > score of a negative), ties count 1/2.

    Computed from average ranks (the Mann-Whitney U statistic). ``nan`` if a
    class is empty.

    Examples:
        >>> auroc(torch.tensor([0.1, 0.4, 0.35, 0.8]), torch.tensor([0, 0, 1, 1]).bool())
        0.75
    """
    score, label = score.double().flatten(), label.bool().flatten()
    if score.shape != label.shape:
        raise ValueError(f"auroc: {tuple(score.shape)} scores vs {tuple(label.shape)} labels.")
    n_pos, n_neg = int(label.sum()), int((~label).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    order = torch.argsort(score)
    sorted_score = score[order]
    ranks = torch.empty_like(score)
    # average rank over ties
    uniq, inverse, counts = torch.unique_consecutive(sorted_score, return_inverse=True, return_counts=True)
    ends = torch.cumsum(counts, 0).double()
    avg = ends - (counts.double() - 1) / 2
    ranks[order] = avg[inverse]
    u = ranks[label].sum() - n_pos * (n_pos + 1) / 2
    return float(u / (n_pos * n_neg))


def dilate_labels(label: torch.Tensor, episode: torch.Tensor, horizon: int) -> torch.Tensor:
    """``out_t = any(label[t : t+H])`` within the episode."""
    n = label.shape[0]
    out = label.bool().clone()
    for j in range(1, horizon):
        idx = (torch.arange(n) + j).clamp(max=n - 1)
        same = (episode[idx] == episode) & (torch.arange(n) + j < n)
        out |= label.bool()[idx] & same
    return out


def filter_report(
    dataset: TrajectoryDataset,
    *,
    drop_key: NestedKey = "progress_drop",
    mask_key: NestedKey = "suboptimal",
    label_key: NestedKey = LABEL_KEY,
    label_horizon: int = 1,
    exclude_sources: tuple[str, ...] = ("hindsight",),
) -> dict[str, float]:
    """Filter quality on the trajectories whose labels are known.

    Args:
        dataset (TrajectoryDataset): with the ``drop_key`` and ``mask_key``
            annotations of :func:`~torchrl_grrl.data.progress.filter_dataset`.

    Keyword Args:
        label_key (NestedKey): the per-step bool ground-truth column the filter
            is compared with (a data column or an annotation), e.g. every
            suboptimal step (the default, ``"suboptimal_label"``) or only some
            kind of mistake. Which trajectories count is still decided by
            their metadata's ``labels_known``.
        label_horizon (int): dilate the labels by ``H`` (see
            :func:`dilate_labels`); ``1`` compares step to step.
        exclude_sources (tuple of str): trajectory sources left out; by
            default the hindsight failures, which repeat prefixes of other
            trajectories.

    Returns:
        ``precision``, ``recall``, ``f1``, ``auroc``, ``steps``,
        ``positives``, ``flagged``.
    """
    known = torch.tensor([bool(m.labels_known) and m.source not in exclude_sources
                          for m in dataset.metadata])
    if not bool(known.any()):
        raise ValueError("filter_report: no trajectory of the dataset has ground-truth labels.")
    data = dataset.data
    episode = data.get(EPISODE_KEY).clone()
    label = data.get(label_key, None)
    if label is None:
        raise KeyError(
            f"filter_report: the dataset at {str(dataset.root)!r} has no label column {label_key!r} "
            "(neither a data column nor an annotation)."
        )
    label = label.clone().reshape(episode.shape[0], -1)
    if label.shape[1] != 1:
        raise ValueError(f"filter_report: {label_key!r} must hold one label per step, got shape "
                         f"{tuple(data.get(label_key).shape)}.")
    label = label[:, 0].bool()
    if label_horizon > 1:
        label = dilate_labels(label, episode, label_horizon)
    rows = known[episode]
    pred = dataset.annotation(mask_key).clone()[rows]
    score = dataset.annotation(drop_key).clone()[rows]
    label = label[rows]
    out = binary_metrics(pred, label)
    out["auroc"] = auroc(score, label)
    out["steps"] = int(rows.sum())
    out["positives"] = int(label.sum())
    out["flagged"] = int(pred.sum())
    return out


def plot_progress(
    path: str | os.PathLike,
    rho: torch.Tensor,
    *,
    retry_keyframes=(),
    labels: torch.Tensor | None = None,
    flagged: torch.Tensor | None = None,
    others: dict[str, torch.Tensor] | None = None,
    main_label: str = "progress ρ",
    title: str = "",
) -> str:
    """Plot ``ρ_t`` along one trajectory (the paper's progress figure) and save it.

    Retry keyframes are vertical dashed lines, labelled mistakes red spans,
    steps the filter flags black ticks at the bottom; ``others`` adds curves of
    other progress models. The file is written to a temporary name, then
    renamed. Requires ``matplotlib``.
    """
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as err:  # pragma: no cover
        raise ImportError("plot_progress needs matplotlib (pip install matplotlib).") from err
    rho = torch.as_tensor(rho).float().flatten()
    t = torch.arange(rho.numel())
    fig, ax = plt.subplots(figsize=(8, 3))
    if labels is not None:
        lab = torch.as_tensor(labels).bool().flatten()
        for i in lab.nonzero().flatten().tolist():
            ax.axvspan(i - 0.5, i + 0.5, color="tab:red", alpha=0.2, lw=0)
    for k, m in enumerate(retry_keyframes):
        ax.axvline(m, color="tab:orange", ls="--", lw=1, label="retry keyframe" if k == 0 else None)
    ax.plot(t, rho, color="tab:blue", lw=1.5, label=main_label)
    for name, curve in (others or {}).items():
        ax.plot(t, torch.as_tensor(curve).float().flatten(), lw=1, alpha=0.8, label=name)
    if flagged is not None:
        f = torch.as_tensor(flagged).bool().flatten().nonzero().flatten()
        ax.plot(f, torch.full((f.numel(),), -0.04), "|", color="k", label="flagged suboptimal")
    ax.set_ylim(-0.08, 1.05)
    ax.set_xlabel("step")
    ax.set_ylabel("progress")
    if labels is not None:
        ax.plot([], [], color="tab:red", alpha=0.3, lw=6, label="labelled mistake")
    ax.legend(loc="upper left", fontsize=7)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    from torchrl_grrl.io import savefig_atomic

    path = str(path)
    savefig_atomic(fig, path, dpi=120)
    plt.close(fig)
    return path
