"""Flow-matching behaviour cloning over action chunks (the BC stage of GR-RL)."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import dispatch, TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.objectives.common import LossModule

from torchrl_grrl.objectives._utils import check_finite, check_reduction, get_entry, weighted_reduce

__all__ = ["FlowMatchingChunkLoss"]


class FlowMatchingChunkLoss(LossModule):
    r"""Conditional flow matching on action chunks, with padding and sample weights.

    With the convention of :class:`torchrl.modules.FlowMatchingModel` (noise at
    ``t = 0``, data at ``t = 1``, Euler from 0 to 1):

    .. math::

        x_t = (1 - t)\,\epsilon + t\, a_{t:t+H}, \qquad
        L = \mathbb{E}_{t, \epsilon}\, w \sum_{j \notin \text{pad}}
            \lVert v_\theta(s, x_t, t)_j - (a_j - \epsilon_j) \rVert^2

    averaged over the action coordinates and the valid steps. Padded chunk
    steps (``action_is_pad``) carry no loss: their values are repeats of the
    last real action. ``w`` is an optional per-sample weight (e.g. the keep
    mask or weight produced by the progress filter). TorchRL's
    :class:`~torchrl.objectives.FQLLoss` holds the same objective for single
    actions without padding or weights, which is why this is a separate loss.

    Args:
        velocity_network (TensorDictModuleBase): reads the observation keys, the
            noisy chunk and the time, writes the velocity (see keys). It shares its
            parameters with the flow policy that samples chunks.

    Keyword Args:
        time_sampling (str): ``"uniform"`` (default) or ``"beta"`` (π0's
            ``t = 0.999 (1 - b)``, ``b ~ Beta(1.5, 1)``: skewed towards the
            noise end, mean ``0.4``, in ``[0, 0.999]``).
        reduction (str): ``"none"`` gives the per-sample loss ``[*B]``
            (weighted); ``"mean"`` (default) the weighted mean over samples.

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_grrl.objectives import FlowMatchingChunkLoss
        >>> class Velocity(nn.Module):
        ...     def __init__(self, obs_dim, horizon, act_dim):
        ...         super().__init__()
        ...         self.shape = (horizon, act_dim)
        ...         self.net = nn.Linear(obs_dim + horizon * act_dim + 1, horizon * act_dim)
        ...     def forward(self, obs, noisy, time):
        ...         x = torch.cat([obs, noisy.flatten(-2), time], -1)
        ...         return self.net(x).unflatten(-1, self.shape)
        >>> velocity = TensorDictModule(Velocity(3, 4, 2),
        ...     in_keys=["observation", ("flow", "noisy_chunk"), ("flow", "time")],
        ...     out_keys=[("flow", "velocity")])
        >>> loss = FlowMatchingChunkLoss(velocity)
        >>> data = TensorDict({"observation": torch.randn(8, 3),
        ...     "vla_action": {"chunk": torch.randn(8, 4, 2)},
        ...     "action_is_pad": torch.zeros(8, 4, dtype=torch.bool)}, [8])
        >>> loss(data)["loss_flow"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            action (NestedKey): target chunk ``[*B, H, A]``. Defaults to
                ``("vla_action", "chunk")``.
            action_is_pad (NestedKey): ``[*B, H]`` padding mask; when the entry
                is absent every step is real (as in TorchRL's ``BCLoss``).
                Defaults to ``"action_is_pad"``.
            noisy_action (NestedKey): where ``x_t`` is written for the velocity
                network. Defaults to ``("flow", "noisy_chunk")``.
            time (NestedKey): where ``t`` ``[*B, 1]`` is written. Defaults to
                ``("flow", "time")``.
            velocity (NestedKey): the velocity network's output. Defaults to
                ``("flow", "velocity")``.
            sample_weight (NestedKey or None): optional per-sample weight
                ``[*B]`` (float or bool); when set, the entry must be present.
                Defaults to ``None``.
        """

        action: NestedKey = ("vla_action", "chunk")
        action_is_pad: NestedKey = "action_is_pad"
        noisy_action: NestedKey = ("flow", "noisy_chunk")
        time: NestedKey = ("flow", "time")
        velocity: NestedKey = ("flow", "velocity")
        sample_weight: NestedKey | None = None

    tensor_keys: _AcceptedKeys
    velocity_network: TensorDictModuleBase
    velocity_network_params: TensorDictParams
    target_velocity_network_params: TensorDictParams
    default_keys = _AcceptedKeys
    out_keys = ["loss_flow", "velocity_error"]

    def __init__(
        self,
        velocity_network: TensorDictModuleBase,
        *,
        time_sampling: str = "uniform",
        reduction: str | None = None,
    ) -> None:
        super().__init__()
        if time_sampling not in ("uniform", "beta"):
            raise ValueError(f"FlowMatchingChunkLoss: time_sampling must be 'uniform' or 'beta', got {time_sampling!r}.")
        self.time_sampling = time_sampling
        self.reduction = check_reduction(reduction)
        self.convert_to_functional(velocity_network, "velocity_network")

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        keys = self.tensor_keys
        generated = {unravel_key(keys.noisy_action), unravel_key(keys.time)}
        network = [k for k in self.velocity_network.in_keys if unravel_key(k) not in generated]
        extra = [k for k in (keys.action_is_pad, keys.sample_weight) if k is not None]
        return list(dict.fromkeys([keys.action, *extra, *network]))

    def _sample_time(self, like: torch.Tensor) -> torch.Tensor:
        shape = (*like.shape[:-2], 1)
        if self.time_sampling == "uniform":
            return torch.rand(shape, device=like.device, dtype=like.dtype)
        beta = torch.distributions.Beta(torch.tensor(1.5, device=like.device), torch.tensor(1.0, device=like.device))
        # pi0's tau = 0.999 (1 - b), b ~ Beta(1.5, 1): more samples near the noise end (t = 0 here)
        return ((1 - beta.sample(shape)) * 0.999).to(like.dtype)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        owner = type(self).__name__
        keys = self.tensor_keys
        chunk = get_entry(tensordict, keys.action, owner)
        if chunk.ndim < 2 or chunk.shape[:-2] != tensordict.batch_size:
            raise ValueError(
                f"{owner}: {keys.action!r} must have shape [*batch, H, A] with batch "
                f"{list(tensordict.batch_size)}, got {list(chunk.shape)}."
            )
        valid = None
        pad = tensordict.get(keys.action_is_pad, default=None)
        if pad is not None:
            if pad.shape != chunk.shape[:-1] or pad.dtype != torch.bool:
                raise ValueError(f"{owner}: {keys.action_is_pad!r} must be bool {list(chunk.shape[:-1])}, got {pad.dtype} {list(pad.shape)}.")
            valid = ~pad
        weight = None
        if keys.sample_weight is not None:
            weight = get_entry(tensordict, keys.sample_weight, owner).to(chunk.dtype)
            if weight.shape not in (tensordict.batch_size, (*tensordict.batch_size, 1)):
                raise ValueError(f"{owner}: {keys.sample_weight!r} must be per-sample {list(tensordict.batch_size)}, got {list(weight.shape)}.")
            weight = weight.reshape(tensordict.batch_size)
        check_finite(owner, chunk=chunk, sample_weight=weight)

        noise = torch.randn_like(chunk)
        time = self._sample_time(chunk)
        generated = {unravel_key(keys.noisy_action), unravel_key(keys.time)}
        inputs = tensordict.select(
            *[k for k in self.velocity_network.in_keys if unravel_key(k) not in generated], strict=False
        )
        inputs.set(keys.noisy_action, (1 - time.unsqueeze(-1)) * noise + time.unsqueeze(-1) * chunk)
        inputs.set(keys.time, time)
        with self.velocity_network_params.to_module(self.velocity_network, preserve_module_state=False):
            velocity = self.velocity_network(inputs).get(keys.velocity, default=None)
        if velocity is None or velocity.shape != chunk.shape:
            raise ValueError(
                f"{owner}: the velocity network must write {keys.velocity!r} of shape {list(chunk.shape)}, "
                f"got {None if velocity is None else list(velocity.shape)}."
            )
        error = (velocity - (chunk - noise)).pow(2).mean(-1)  # [*B, H]
        if valid is None:
            per_sample = error.mean(-1)
            has_steps = None
        else:
            per_sample = (error * valid).sum(-1) / valid.sum(-1).clamp_min(1)
            has_steps = valid.any(-1)
        loss = weighted_reduce(per_sample, has_steps, weight, self.reduction)
        out = TensorDict({"loss_flow": loss, "velocity_error": per_sample.detach()})
        self._clear_weakrefs(tensordict, out, "velocity_network_params")
        return out
