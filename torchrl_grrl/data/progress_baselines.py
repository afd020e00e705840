"""Baseline progress models for the filtering ablation (paper Sec. 3.1).

Both are scored by :class:`~torchrl_grrl.data.progress.ProgressScorer` with
``support=None`` and filtered by the same δ-drop rule as the distributional
critic:

* **Regression progress**: regress ``(t+1)/T`` (the paper's 1-based ``t/T``)
  from the observation on successful trajectories only
  (:class:`~torchrl_grrl.modules.mlp_chunk.RegressionProgressModel`, :func:`regression_targets`,
  :func:`fit_regression_progress`).
* **Scalar TD3+BC critic**: a non-distributional chunk critic
  (:class:`~torchrl_grrl.modules.mlp_chunk.ScalarChunkCritic`) trained with TorchRL's own
  :class:`~torchrl.objectives.TD3BCLoss` on chunk-level transitions
  (:func:`chunk_transitions`): from ``s_t`` the chunk ``a[t:t+H]`` earns
  ``R = sum_j γ^j r[t+j]`` and lands in ``s_{t+H}`` with discount ``γ^H``
  (:func:`make_scalar_td3bc_loss`), the Q-chunking backup with a scalar value.
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey, unravel_key
from torchrl.envs.transforms import ActionChunkTransform
from torchrl.objectives import TD3BCLoss, ValueEstimators

from torchrl_grrl.data.dataset import EPISODE_KEY, TrajectoryDataset

__all__ = [
    "regression_targets",
    "fit_regression_progress",
    "chunk_transitions",
    "make_scalar_td3bc_loss",
]


def regression_targets(dataset: TrajectoryDataset) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-row target ``(t+1)/T`` and the rows to train on (successful trajectories).

    Returns:
        ``(target [N] float, use [N] bool)``.
    """
    episode = dataset.data.get(EPISODE_KEY).clone()
    start, length = dataset.traj_start, dataset.traj_length
    t = torch.arange(len(dataset)) - start[episode]
    target = (t + 1).float() / length[episode].float()
    success = torch.tensor([m.success for m in dataset.metadata], dtype=torch.bool)
    return target, success[episode]


def fit_regression_progress(
    model: TensorDictModule,
    dataset: TrajectoryDataset,
    *,
    steps: int,
    batch_size: int = 256,
    lr: float = 1e-3,
    value_key: NestedKey | None = None,
    rows: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> list[float]:
    """Fit a regression progress model by MSE to ``(t+1)/T`` on successful trajectories.

    Args:
        model (TensorDictModule): reads observation keys, writes ``value_key``
            (default: its only out key).
        dataset (TrajectoryDataset): rows are gathered from the memory map.

    Keyword Args:
        steps, batch_size, lr: the optimisation.
        rows (Tensor, optional): ``[N]`` bool, the rows that may be trained on
            (e.g. all but held-out trajectories); intersected with the rows of
            successful trajectories. All by default.
        generator (torch.Generator, optional): for the row draws.

    Returns:
        the loss of every step.
    """
    value_key = unravel_key(value_key) if value_key is not None else model.out_keys[0]
    target, use = regression_targets(dataset)
    if rows is not None:
        if rows.shape != use.shape or rows.dtype != torch.bool:
            raise ValueError(
                f"fit_regression_progress: rows must be a bool mask of shape {tuple(use.shape)}, "
                f"got {rows.dtype} {tuple(rows.shape)}."
            )
        use = use & rows
    rows = use.nonzero().flatten()
    if rows.numel() == 0:
        raise ValueError("fit_regression_progress: the dataset has no successful trajectory to train on.")
    data = dataset.data
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    device = next(model.parameters()).device
    losses = []
    model.train()
    for _ in range(steps):
        idx = rows[torch.randint(rows.numel(), (batch_size,), generator=generator)]
        batch = data[idx].select(*model.in_keys).clone().to(device)
        pred = model(batch).get(value_key).reshape(batch_size)
        loss = torch.nn.functional.mse_loss(pred, target[idx].to(device))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return losses


def chunk_transitions(
    rows: TensorDictBase,
    *,
    chunk_size: int,
    gamma: float,
    obs_keys: Sequence[NestedKey],
    action_key: NestedKey = "action",
    chunk_key: NestedKey = ("vla_action", "chunk"),
) -> TensorDict:
    """Chunk-level TED transitions ``(s_t, a[t:t+H], R_t, s_{t+H}, d_t)`` of consecutive rows.

    ``R_t = sum_{j<H} γ^j r[t+j]`` over the steps inside the episode;
    ``s_{t+H}`` is ``("next", obs)`` of step ``min(t+H-1, end)``; ``d_t`` is
    the episode's termination if it ends within the chunk. Use with discount
    ``γ^H``. (An episode *truncated* inside a chunk bootstraps with ``γ^H``
    instead of ``γ^{steps}``: a small bias; the datasets here terminate.)

    Args:
        rows (TensorDict): ``[N]`` consecutive TED rows with ``"episode"``.
    """
    n = rows.shape[0]
    reward = rows.get(("next", "reward")).reshape(n).float()
    done = rows.get(("next", "done")).reshape(n).bool()
    term = rows.get(("next", "terminated"), rows.get(("next", "done"))).reshape(n).bool()
    chunker = ActionChunkTransform(chunk_size, action_key=action_key, chunk_key=chunk_key)
    window = chunker(TensorDict({action_key: rows.get(action_key), ("next", "done"): done.unsqueeze(-1)},
                                [n]).unsqueeze(0))[0]
    pad = window.get("action_is_pad")
    idx = torch.arange(n).unsqueeze(-1) + torch.arange(chunk_size)
    inside = ~pad
    idx_c = idx.clamp(max=n - 1)
    discounts = gamma ** torch.arange(chunk_size, dtype=torch.float32)
    R = (reward[idx_c] * discounts * inside).sum(-1)
    last = torch.where(inside, idx_c, torch.zeros_like(idx_c)).max(-1).values
    terminated = (term[idx_c] & inside).any(-1)
    out = TensorDict({chunk_key: window.get(chunk_key), "action_is_pad": pad}, [n])
    for key in obs_keys:
        out.set(key, rows.get(key))
        out.set(("next", key), rows.get(("next", key))[last])
    out.set(("next", "reward"), R.unsqueeze(-1))
    out.set(("next", "terminated"), terminated.unsqueeze(-1))
    out.set(("next", "done"), (done[idx_c] & inside).any(-1).unsqueeze(-1))
    return out


def make_scalar_td3bc_loss(
    actor: TensorDictModule,
    critic: TensorDictModule,
    *,
    chunk_size: int,
    gamma: float,
    bounds: tuple[float, float] = (-1.0, 1.0),
    alpha: float = 2.5,
    policy_noise: float = 0.2,
    noise_clip: float = 0.5,
    chunk_key: NestedKey = ("vla_action", "chunk"),
) -> TD3BCLoss:
    """TorchRL's :class:`~torchrl.objectives.TD3BCLoss` on chunk transitions (discount ``γ^H``).

    The paper's scalar comparison: TD3+BC's own target, i.e. it bootstraps on
    the *target actor's* smoothed chunk at ``s_{t+H}`` and takes the minimum
    of the two target critics (clipped double-Q). ``policy_noise`` /
    ``noise_clip`` are that smoothing noise, in the chunk's units (TorchRL's
    defaults 0.2 / 0.5 assume actions in ``[-1, 1]``).

    Args:
        actor (TensorDictModule): writes the chunk at ``chunk_key``.
        critic (TensorDictModule): reads observations and the chunk, writes
            ``"state_action_value"`` ``[*B, 1]``.
    """
    loss = TD3BCLoss(actor, critic, bounds=bounds, alpha=alpha, policy_noise=policy_noise, noise_clip=noise_clip)
    loss.set_keys(action=chunk_key)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma ** chunk_size)
    return loss
