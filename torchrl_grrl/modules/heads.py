"""A hint to chunk critics that only their full-chunk head will be read.

A Q-chunking critic writes one head per chunk prefix, ``[..., H, num_atoms]``,
but several readers use only the last one, ``H - 1``: the actor bootstrap at
the next state and the actor term of
:class:`~torchrl_grrl.objectives.CategoricalTD3BCLoss`, the target of
:class:`~torchrl_grrl.objectives.NoiseDistillationLoss`, and
:class:`~torchrl_grrl.data.ProgressScorer` on every chunk that no episode end cuts. A
critic whose heads cost one forward pass each (e.g.
:class:`~torchrl_grrl.modules.MLPChunkCritic`) can then skip the other
``H - 1``. Inside :func:`full_chunk_head_only` such a critic *may* return
``[..., 1, num_atoms]`` (just that head); a critic that ignores the hint keeps
returning every head. Readers therefore take ``[..., -1, :]`` either way, which
is the same head.

Examples:
    >>> import torch
    >>> from torchrl_grrl.modules import MLPChunkCritic, full_chunk_head_only
    >>> critic = MLPChunkCritic(5, 2, 4, num_atoms=11, hidden=(16,))
    >>> obs, chunk = torch.randn(3, 5), torch.randn(3, 4, 2)
    >>> with full_chunk_head_only():
    ...     last = critic(obs, chunk)
    >>> last.shape
    torch.Size([3, 1, 11])
    >>> torch.allclose(last[..., -1, :], critic(obs, chunk)[..., -1, :], atol=1e-6)
    True
"""
from __future__ import annotations

from contextlib import contextmanager
from contextvars import ContextVar
from typing import Iterator

__all__ = ["full_chunk_head_only", "only_full_chunk_head_requested"]

# a context variable, not a global: each thread (e.g. a collector's) keeps its own setting
_REQUESTED: ContextVar[bool] = ContextVar("full_chunk_head_only", default=False)


@contextmanager
def full_chunk_head_only(enabled: bool = True) -> Iterator[None]:
    """Within this block, chunk critics may compute and return only their last head.

    Args:
        enabled (bool): the setting inside the block: ``False`` asks for every
            head again (a reader that needs them all, called inside a caller's
            ``full_chunk_head_only()`` block). Defaults to ``True``.
    """
    token = _REQUESTED.set(bool(enabled))
    try:
        yield
    finally:
        _REQUESTED.reset(token)


def only_full_chunk_head_requested() -> bool:
    """Whether the caller reads only the full-chunk head (see :func:`full_chunk_head_only`)."""
    return _REQUESTED.get()
