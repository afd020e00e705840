"""Small MLP chunk models for state-only experiments, tests and benchmarks.

Tensor-only: wrap them in a :class:`~tensordict.nn.TensorDictModule` to use
them with the losses (:class:`~torchrl_grrl.modules.mlp_model.MLPChunkModel`
wires them into one model family). The transformer family of the paper lives in
the other files of this package; these are the cheap baselines, plus the two
progress baselines of the filtering ablation (:class:`RegressionProgressModel`,
:class:`ScalarChunkCritic`; trained by :mod:`torchrl_grrl.data.progress_baselines`).
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn, Tensor
from torchrl.modules import MLP

from torchrl_grrl.modules.heads import only_full_chunk_head_requested

__all__ = ["MaskedChunkCritic", "MLPChunkActor", "MLPChunkCritic", "MLPChunkFlow", "RegressionProgressModel",
           "ScalarChunkCritic"]


def _check_chunk(owner: nn.Module, chunk: Tensor) -> None:
    """A chunk critic's input must be ``[..., H, A]``: a clear error naming the critic otherwise."""
    if chunk.shape[-2:] != (owner.horizon, owner.action_dim):
        raise ValueError(
            f"{type(owner).__name__}: chunk must be [..., {owner.horizon}, {owner.action_dim}], got {list(chunk.shape)}."
        )


class MLPChunkCritic(nn.Module):
    """Causal chunk critic: head ``j`` reads the state and actions ``0..j`` only.

    Every head is the same MLP applied to ``[s, a_0..a_j, 0.., onehot(j)]``:
    later actions are zeroed, so head ``j`` cannot depend on them.
    Each head is one MLP pass; inside
    :func:`~torchrl_grrl.modules.full_chunk_head_only` only the last head is
    computed and the output is ``[..., 1, num_atoms]``.

    Args:
        obs_dim (int): observation size.
        action_dim (int): per-step action size.
        horizon (int): chunk length ``H``.

    Keyword Args:
        num_atoms (int): logits per head. Defaults to 51.
        hidden (sequence of int): hidden sizes. Defaults to ``(256, 256)``.
        activation (type): activation class. Defaults to ``nn.ReLU``.
        init_value (float, optional): start every head's distribution near this
            value of the ``[0, 1]`` support (see
            :meth:`~torchrl_grrl.value.CategoricalSupport.init_head`); ``0`` suits a
            sparse success reward. Defaults to ``None`` (PyTorch's default init).

    Examples:
        >>> import torch
        >>> critic = MLPChunkCritic(5, 2, 4, num_atoms=11, hidden=(16,))
        >>> critic(torch.randn(3, 5), torch.randn(3, 4, 2)).shape
        torch.Size([3, 4, 11])
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        horizon: int,
        *,
        num_atoms: int = 51,
        hidden: Sequence[int] = (256, 256),
        activation: type[nn.Module] = nn.ReLU,
        init_value: float | None = None,
    ) -> None:
        super().__init__()
        self.obs_dim, self.action_dim, self.horizon = obs_dim, action_dim, horizon
        self.net = MLP(
            in_features=obs_dim + horizon * action_dim + horizon,
            out_features=num_atoms,
            num_cells=list(hidden),
            activation_class=activation,
        )
        if init_value is not None:
            from torchrl_grrl.value import CategoricalSupport

            CategoricalSupport(num_atoms=num_atoms).init_head(self.net[-1], init_value)
        causal = torch.ones(horizon, horizon).tril()  # [head j, action i]: i <= j
        self.register_buffer("causal", causal.unsqueeze(-1), persistent=False)
        self.register_buffer("head_code", torch.eye(horizon), persistent=False)

    def forward(self, observation: Tensor, chunk: Tensor) -> Tensor:
        _check_chunk(self, chunk)
        batch = torch.broadcast_shapes(observation.shape[:-1], chunk.shape[:-2])
        if only_full_chunk_head_requested():
            # the last head alone (its causal mask is all ones): one MLP pass instead of H
            x = torch.cat(
                [
                    observation.expand(*batch, self.obs_dim),
                    chunk.flatten(-2).expand(*batch, self.horizon * self.action_dim),
                    self.head_code[-1].expand(*batch, self.horizon),
                ],
                -1,
            )
            return self.net(x).unsqueeze(-2)
        actions = (chunk.unsqueeze(-3) * self.causal).flatten(-2)  # [..., H, H*A]
        x = torch.cat(
            [
                observation.unsqueeze(-2).expand(*batch, self.horizon, self.obs_dim),
                actions.expand(*batch, self.horizon, self.horizon * self.action_dim),
                self.head_code.expand(*batch, self.horizon, self.horizon),
            ],
            -1,
        )
        return self.net(x)


class MaskedChunkCritic(nn.Module):
    """Causal chunk critic in one pass: head ``j`` reads the state and actions ``0..j`` only.

    The same causal structure as :class:`MLPChunkCritic`, but every head comes
    out of one MLP pass instead of one pass each: a masked MLP in the manner of
    MADE (Germain et al., 2015, "Masked Autoencoder for Distribution
    Estimation"). Every hidden unit has a *degree* ``d`` in ``0..H-1`` (the
    units of a layer in ``H`` contiguous, equal blocks); a unit of degree ``d``
    is connected to the observation, to the actions ``0..d`` and to the units of
    the layer below of degree ``<= d``, and head ``j``'s logits to the last
    layer's units of degree ``<= j``. So head ``j`` depends on actions ``0..j``
    only, exactly, and the full-chunk head reads every unit. Inside
    :func:`~torchrl_grrl.modules.full_chunk_head_only` only that head's output
    rows are computed (``[..., 1, num_atoms]``).

    A pass costs about one :class:`MLPChunkCritic` head plus the wider output
    layer (``H * num_atoms`` logits) and the masks: in ``benchmarks/bench_losses.py`` an H=8
    TD3+BC update costs 1.5-1.8x the H=1 one, against 3.2-3.6x with the
    per-head critic (idle 2-core machines, 2026-12-25; the ratio depends on the CPU, see the
    benchmark's ``cpu`` line). In exchange head ``j`` has ``(j + 1) / H`` of each hidden layer
    (the early heads are the smaller networks).

    Args:
        obs_dim (int): observation size.
        action_dim (int): per-step action size.
        horizon (int): chunk length ``H``.

    Keyword Args:
        num_atoms (int): logits per head. Defaults to 51.
        hidden (sequence of int): hidden sizes, each at least ``H``. Defaults to ``(256, 256)``.
        activation (type): activation class. Defaults to ``nn.ReLU``.
        init_value (float, optional): start every head's distribution near this
            value of the ``[0, 1]`` support (see
            :meth:`~torchrl_grrl.value.CategoricalSupport.init_head`). Defaults to
            ``None`` (PyTorch's default init).

    Examples:
        >>> import torch
        >>> critic = MaskedChunkCritic(5, 2, 4, num_atoms=11, hidden=(16,))
        >>> obs, chunk = torch.randn(3, 5), torch.randn(3, 4, 2)
        >>> critic(obs, chunk).shape
        torch.Size([3, 4, 11])
        >>> later = chunk.clone()
        >>> later[:, 2:] = 0.0  # actions 2 and 3 change: heads 0 and 1 do not
        >>> torch.equal(critic(obs, chunk)[:, :2], critic(obs, later)[:, :2])
        True
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        horizon: int,
        *,
        num_atoms: int = 51,
        hidden: Sequence[int] = (256, 256),
        activation: type[nn.Module] = nn.ReLU,
        init_value: float | None = None,
    ) -> None:
        super().__init__()
        hidden = [int(h) for h in hidden]
        if not hidden or min(hidden) < horizon:
            raise ValueError(
                f"MaskedChunkCritic: every hidden layer needs at least horizon={horizon} units (one per degree), "
                f"got hidden={hidden}."
            )
        self.obs_dim, self.action_dim, self.horizon, self.num_atoms = obs_dim, action_dim, horizon, num_atoms
        sizes = [obs_dim + horizon * action_dim, *hidden]
        self.layers = nn.ModuleList(nn.Linear(i, o) for i, o in zip(sizes[:-1], sizes[1:]))
        self.out = nn.Linear(hidden[-1], horizon * num_atoms)
        self.activation = activation()
        # degrees: the observation 0, action i i; the units of a layer in H contiguous blocks
        degree = torch.cat([torch.zeros(obs_dim, dtype=torch.long),
                            torch.arange(horizon).repeat_interleave(action_dim)])
        for k, n in enumerate(hidden):
            unit = torch.arange(n) * horizon // n
            self.register_buffer(f"mask_{k}", (degree[None, :] <= unit[:, None]).float(), persistent=False)
            degree = unit
        head = torch.arange(horizon).repeat_interleave(num_atoms)
        self.register_buffer("mask_out", (degree[None, :] <= head[:, None]).float(), persistent=False)
        if init_value is not None:
            from torchrl_grrl.value import CategoricalSupport

            support = CategoricalSupport(num_atoms=num_atoms)
            with torch.no_grad():
                for j in range(horizon):  # each head's block as its own logits layer
                    block = nn.Linear(hidden[-1], num_atoms)
                    rows = slice(j * num_atoms, (j + 1) * num_atoms)
                    block.weight.copy_(self.out.weight[rows])
                    support.init_head(block, init_value)
                    self.out.weight[rows] = block.weight
                    self.out.bias[rows] = block.bias

    def forward(self, observation: Tensor, chunk: Tensor) -> Tensor:
        _check_chunk(self, chunk)
        batch = torch.broadcast_shapes(observation.shape[:-1], chunk.shape[:-2])
        x = torch.cat([observation.expand(*batch, self.obs_dim),
                       chunk.flatten(-2).expand(*batch, self.horizon * self.action_dim)], -1)
        masked = self.horizon > 1  # one head: every mask is all ones (a plain MLP)
        for k, layer in enumerate(self.layers):
            weight = layer.weight * getattr(self, f"mask_{k}") if masked else layer.weight
            x = self.activation(nn.functional.linear(x, weight, layer.bias))
        if only_full_chunk_head_requested() or not masked:
            # the full-chunk head reads every unit (its mask rows are all ones): compute its rows alone
            last = slice((self.horizon - 1) * self.num_atoms, None)
            return nn.functional.linear(x, self.out.weight[last], self.out.bias[last]).unsqueeze(-2)
        logits = nn.functional.linear(x, self.out.weight * self.mask_out, self.out.bias)
        return logits.unflatten(-1, (self.horizon, self.num_atoms))


class MLPChunkActor(nn.Module):
    """Deterministic chunk actor ``s -> tanh(MLP(s))`` reshaped to ``[H, A]``.

    Args:
        obs_dim (int): observation size.
        action_dim (int): per-step action size.
        horizon (int): chunk length ``H``.

    Keyword Args:
        hidden (sequence of int): hidden sizes. Defaults to ``(256, 256)``.
        activation (type): activation class. Defaults to ``nn.ReLU``.
        bounded (bool): squash to ``[-1, 1]`` with tanh. Defaults to ``True``.

    Examples:
        >>> import torch
        >>> MLPChunkActor(5, 2, 4, hidden=(16,))(torch.randn(3, 5)).shape
        torch.Size([3, 4, 2])
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        horizon: int,
        *,
        hidden: Sequence[int] = (256, 256),
        activation: type[nn.Module] = nn.ReLU,
        bounded: bool = True,
    ) -> None:
        super().__init__()
        self.action_dim, self.horizon, self.bounded = action_dim, horizon, bounded
        self.net = MLP(
            in_features=obs_dim, out_features=horizon * action_dim, num_cells=list(hidden), activation_class=activation
        )

    def forward(self, observation: Tensor) -> Tensor:
        out = self.net(observation).unflatten(-1, (self.horizon, self.action_dim))
        return out.tanh() if self.bounded else out


class MLPChunkFlow(nn.Module):
    """Flow-matching chunk sampler: TorchRL's :class:`~torchrl.modules.FlowMatchingModel` on flattened chunks.

    ``forward(observation, noise)`` integrates from the explicit noise
    ``[..., H, A]`` (sampled from ``N(0, I)`` when ``None``) to a chunk clipped
    to ``[low, high]``; ``velocity(observation, noisy_chunk, time)`` is the
    field the flow-matching loss regresses. Wrap ``forward`` as the policy
    (in-keys observation + ``"noise"``) and ``velocity`` as the BC operator
    (``TensorDictModule(..., method="velocity")``).

    Args:
        obs_dim (int): observation size.
        action_dim (int): per-step action size.
        horizon (int): chunk length ``H``.

    Keyword Args:
        hidden (sequence of int): hidden sizes of the velocity MLP. Defaults to ``(256, 256)``.
        num_steps (int): Euler steps. Defaults to 10.
        low, high (float): action bounds. Default to ``-1`` and ``1``.

    Examples:
        >>> import torch
        >>> flow = MLPChunkFlow(3, 2, 4, hidden=(16,))
        >>> flow(torch.randn(5, 3), torch.zeros(5, 4, 2)).shape
        torch.Size([5, 4, 2])
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        horizon: int,
        *,
        hidden: Sequence[int] = (256, 256),
        num_steps: int = 10,
        low: float = -1.0,
        high: float = 1.0,
    ) -> None:
        super().__init__()
        from torchrl.modules.models.flow import FlowMatchingModel

        self.action_dim, self.horizon = action_dim, horizon
        size = horizon * action_dim
        velocity = MLP(in_features=obs_dim + size + 1, out_features=size, num_cells=list(hidden), activation_class=nn.SiLU)
        self.model = FlowMatchingModel(velocity, size, num_steps, low=low, high=high)

    def forward(self, observation: Tensor, noise: Tensor | None = None) -> Tensor:
        flat = None if noise is None else noise.flatten(-2)
        return self.model(observation, flat).unflatten(-1, (self.horizon, self.action_dim))

    def velocity(self, observation: Tensor, noisy_chunk: Tensor, time: Tensor) -> Tensor:
        out = self.model.velocity(observation, noisy_chunk.flatten(-2), time)
        return out.unflatten(-1, (self.horizon, self.action_dim))


class RegressionProgressModel(nn.Module):
    """``observation -> sigmoid(MLP(observation))``, a progress estimate in ``[0, 1]``.

    Args:
        obs_dim (int): observation size.

    Keyword Args:
        hidden (sequence of int): hidden sizes. Defaults to ``(256, 256)``.

    Examples:
        >>> RegressionProgressModel(4, hidden=(8,))(torch.zeros(3, 4)).shape
        torch.Size([3, 1])
    """

    def __init__(self, obs_dim: int, *, hidden: Sequence[int] = (256, 256)):
        super().__init__()
        self.net = MLP(in_features=obs_dim, out_features=1, num_cells=list(hidden))

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net(observation))


class ScalarChunkCritic(nn.Module):
    """Non-distributional chunk critic ``(s, a[t:t+H]) -> Q`` (``[*B, 1]``).

    Args:
        obs_dim (int), action_dim (int), horizon (int): sizes.

    Keyword Args:
        hidden (sequence of int): hidden sizes. Defaults to ``(256, 256)``.

    Examples:
        >>> ScalarChunkCritic(5, 2, 4, hidden=(8,))(torch.zeros(3, 5), torch.zeros(3, 4, 2)).shape
        torch.Size([3, 1])
    """

    def __init__(self, obs_dim: int, action_dim: int, horizon: int, *, hidden: Sequence[int] = (256, 256)):
        super().__init__()
        self.horizon, self.action_dim = horizon, action_dim
        self.net = MLP(in_features=obs_dim + horizon * action_dim, out_features=1, num_cells=list(hidden))

    def forward(self, observation: torch.Tensor, chunk: torch.Tensor) -> torch.Tensor:
        _check_chunk(self, chunk)
        return self.net(torch.cat([observation, chunk.flatten(-2)], -1))
