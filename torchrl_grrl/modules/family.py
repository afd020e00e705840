"""The interface every model family implements, so recipes are written once for all of them.

A *model family* owns every network of GR-RL on one observation layout: the flow policy
``π_θ`` and its velocity operator, the chunk critics ``Q_φ`` (TD3's twins), the TD3+BC chunk
actor, the noise predictor ``π_θ'`` and the noise critic ``Q_φ'``, plus the fitted
normalisers. Its methods build TensorDict networks that share the family's weights and plug
straight into the losses of :mod:`torchrl_grrl.objectives`. Implemented by
:class:`~torchrl_grrl.modules.GRRLModel` (the paper's mixture-of-transformers on cameras,
state and instruction) and :class:`~torchrl_grrl.modules.MLPChunkModel` (MLPs on state +
privileged facts). A checkpoint of either is one tagged format
(:mod:`torchrl_grrl.modules.checkpoint`); :func:`~torchrl_grrl.modules.load_checkpoint`
rebuilds whichever family wrote it. The trained critic comes out of a loss one way:
:func:`torchrl_grrl.objectives.load_trained_qvalue` (``load_trained_qvalue(loss, model.qvalue_networks())``).
"""
from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn

from torchrl_grrl.modules.normalizer import Normalizer

__all__ = ["ChunkModelFamily", "flow_policy"]


@runtime_checkable
class ChunkModelFamily(Protocol):
    """What a recipe may rely on in a model (see the module docstring)."""

    #: tag of the family's checkpoints (e.g. ``"torchrl_grrl.GRRLModel"``)
    checkpoint_tag: str
    #: whether the networks read ``"language_instruction"`` (datasets then attach it per row)
    reads_instruction: bool
    #: the action normaliser (its ``std`` is the natural action scale of the data)
    action_normalizer: Normalizer

    @property
    def chunk_len(self) -> int:
        """``H``, the action-chunk length."""

    @property
    def action_dim(self) -> int:
        """Per-step action size ``A``."""

    def fit_normalizers_to_rows(self, rows: TensorDictBase, keep: torch.Tensor | None = None) -> ChunkModelFamily:
        """Fit every normaliser on dataset rows ``[N]`` (stored episode by episode, ``"episode"`` ids)."""

    def freeze_backbone(self, frozen: bool = True) -> ChunkModelFamily:
        """Freeze (or unfreeze) what the experts share; a family without a shared backbone does nothing."""

    def critic_shared_parameters(self) -> list[nn.Parameter]:
        """Parameters the critics read but share with other networks: they train with the critics,
        and are not leaves of a loss's stacked critic parameters."""

    def policy(self) -> TensorDictModuleBase:
        """``π_θ``: observations + ``"noise"`` -> ``("vla_action", "chunk")``."""

    def velocity_network(self) -> TensorDictModuleBase:
        """The flow velocity operator for :class:`~torchrl_grrl.objectives.FlowMatchingChunkLoss`."""

    def chunk_normalizer_module(self, in_key=..., out_key=...) -> TensorDictModule:
        """Writes the normalised chunk the velocity operator regresses."""

    def qvalue_network(self, index: int = 0) -> TensorDictModuleBase:
        """Critic ``index``: observations + chunk -> ``"state_action_value_logits"`` ``[*B, H, atoms]``."""

    def qvalue_networks(self) -> list[TensorDictModuleBase]:
        """Every critic, to hand to a loss as a list (its ensemble then stacks their actual weights)."""

    def actor_network(self) -> TensorDictModuleBase:
        """The deterministic TD3+BC chunk actor."""

    def noise_predictor_network(self) -> TensorDictModuleBase:
        """``π_θ'``: observations -> ``"noise"``."""

    def noise_critic_network(self) -> TensorDictModuleBase:
        """``Q_φ'``: observations + ``"noise"`` -> ``"noise_value_logits"``."""

    def steered_policy(self) -> TensorDictSequential:
        """``π_θ(· | ε = π_θ'(s))``."""

    def progress_baselines(self):
        """``(regression, scalar critic, scalar actor)`` ablation baselines of the progress model,
        or ``None`` when the family has none."""

    def checkpoint_init(self) -> dict:
        """What ``from_checkpoint_init`` needs to rebuild the model."""

    def save(self, path: str | Path) -> Path:
        """Write a self-contained checkpoint (:func:`~torchrl_grrl.modules.checkpoint.save_checkpoint`)."""


class _ZeroNoise(nn.Module):
    def __init__(self, horizon: int, action_dim: int):
        super().__init__()
        self.shape = (horizon, action_dim)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return state.new_zeros(*state.shape[:-1], *self.shape)


def flow_policy(model: ChunkModelFamily, *, noise: str = "sample", state_key=("observation", "state")):
    """The family's flow policy for rollouts: ``noise="zero"`` integrates from ε = 0 (the prior's mode,
    where a steering agent starts), ``"sample"`` leaves ``"noise"`` unset (the executor or the policy
    draws ε ~ N(0, I) per chunk)."""
    if noise not in ("zero", "sample"):
        raise ValueError(f"flow_policy: noise must be 'zero' or 'sample', got {noise!r}.")
    policy = model.policy()
    if noise == "sample":
        return policy
    zero = TensorDictModule(_ZeroNoise(model.chunk_len, model.action_dim), [state_key], ["noise"])
    return TensorDictSequential(zero, policy)
