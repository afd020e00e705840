"""Action-space data transforms: pose targets relative to a reference pose, chunks of stored rows.

* :class:`RelativeActions` -- openpi's delta actions: the entries of an action chunk that command
  a pose are expressed relative to the current pose (measured, or the previous command), so their
  spread, and so the regression error in raw units, is far smaller than the absolute pose's. The
  robot supplies the ``(action index, state index)`` pairs (which state entry measures which
  commanded entry); the library knows no robot.
* :func:`episode_chunks` -- ``a[t:t+H]`` of rows stored episode by episode, padded at the end.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn, Tensor

__all__ = ["RELATIVE_TO", "RelativeActions", "episode_chunks"]

#: reference poses :class:`RelativeActions` can measure from
RELATIVE_TO = ("command", "measured", "none")


class RelativeActions(nn.Module):
    """``offset(state, last_action) -> [..., 1, A]``: the pose each relative action entry is measured from.

    ``to_relative(state, last_action, chunk) = chunk - offset`` and ``to_absolute`` its inverse map
    a chunk ``[..., H, A]`` between absolute and relative targets. ``relative_to="command"``: the
    previous commanded pose (the last action; the measured pose after a reset, where it is NaN);
    ``"measured"``: the measured pose; ``"none"``: absolute (offset 0). Relative to the *command*,
    holding still is exactly 0; relative to the measured pose it is the controller's tracking error
    (several mm), which closed-loop replanning integrates into a drift.

    Args:
        state_dim (int): size of the state that measures the pose.
        action_dim (int): per-step action size.
        pairs (sequence of (int, int)): ``(action index, state index)`` of the pose entries, supplied
            by the robot (e.g. ``bytemini.ACTION_STATE_PAIRS``); other entries stay absolute.
        relative_to (str): one of :data:`RELATIVE_TO`.

    Examples:
        >>> import torch
        >>> rel = RelativeActions(3, 2, pairs=[(0, 2)], relative_to="measured")
        >>> state, chunk = torch.tensor([[0.0, 0.0, 1.0]]), torch.tensor([[[1.5, 7.0]]])
        >>> rel.to_relative(state, torch.zeros(1, 2), chunk)
        tensor([[[0.5000, 7.0000]]])
    """

    def __init__(self, state_dim: int, action_dim: int, pairs: Sequence[Sequence[int]] = (),
                 relative_to: str = "command"):
        super().__init__()
        if relative_to not in RELATIVE_TO:
            raise ValueError(f"relative_to must be one of {RELATIVE_TO}, got {relative_to!r}.")
        select = torch.zeros(state_dim, action_dim)
        for a, s in pairs:
            if not (0 <= int(a) < action_dim and 0 <= int(s) < state_dim):
                raise ValueError(f"relative_pairs: ({a}, {s}) is out of range for action_dim {action_dim}, "
                                 f"state_dim {state_dim}.")
            select[int(s), int(a)] = 1.0
        # a 0/1 selection matrix (not index writes): works under vmap (critic ensembles)
        self.register_buffer("select", select, persistent=False)
        self.register_buffer("mask", select.sum(0).clamp_max(1.0), persistent=False)
        self.relative_to = relative_to

    def measured(self, state: Tensor) -> Tensor:
        """``[..., A]``: the measured pose on the pair entries, 0 elsewhere."""
        return state @ self.select

    def forward(self, state: Tensor, last_action: Tensor) -> Tensor:
        measured = self.measured(state)
        if self.relative_to == "none":
            return torch.zeros_like(measured).unsqueeze(-2)
        if self.relative_to == "measured":
            return measured.unsqueeze(-2)
        command = torch.where(torch.isnan(last_action), measured, last_action) * self.mask
        return command.unsqueeze(-2)

    def to_relative(self, state: Tensor, last_action: Tensor, chunk: Tensor) -> Tensor:
        """Absolute chunk ``[..., H, A]`` -> relative."""
        return chunk - self(state, last_action)

    def to_absolute(self, state: Tensor, last_action: Tensor, chunk: Tensor) -> Tensor:
        """Relative chunk ``[..., H, A]`` -> absolute."""
        return chunk + self(state, last_action)


def episode_chunks(action: Tensor, episode: Tensor, horizon: int) -> tuple[Tensor, Tensor]:
    """``(chunks [N, H, A], pad [N, H])`` of rows stored episode by episode: ``a[t:t+H]`` cut at the
    episode end and padded by repeating its last action (the samplers' convention).

    Examples:
        >>> import torch
        >>> chunks, pad = episode_chunks(torch.arange(4.0).unsqueeze(-1), torch.tensor([0, 0, 1, 1]), 3)
        >>> chunks[1].flatten().tolist(), pad[1].tolist()
        ([1.0, 1.0, 1.0], [False, True, True])
    """
    n = action.shape[0]
    idx = torch.arange(n).unsqueeze(-1) + torch.arange(horizon)
    # last row of each row's episode: episodes are contiguous runs of equal ids
    change = torch.ones(n, dtype=torch.bool)
    change[:-1] = episode[1:] != episode[:-1]
    last = torch.flip(torch.cummin(torch.flip(torch.where(change, torch.arange(n), n), [0]), 0).values, [0])
    pad = idx > last.unsqueeze(-1)
    return action[torch.minimum(idx, last.unsqueeze(-1))], pad
