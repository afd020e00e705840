"""Distilling the action critic into noise space (paper Sec. 3.3, L(Q_φ'))."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import dispatch, TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import _vmap_func

from torchrl_grrl.modules.heads import full_chunk_head_only
from torchrl_grrl.objectives._utils import (
    check_choice,
    check_reduction,
    check_trailing,
    ENSEMBLE_REDUCTIONS,
    get_entry,
    make_support,
    reduce_ensemble,
    weighted_reduce,
)
from torchrl_grrl.value import CategoricalSupport

__all__ = ["NoiseDistillationLoss"]


class NoiseDistillationLoss(LossModule):
    r"""Cross-entropy from the action critic to a critic over the flow's initial noise.

    .. math::

        L(Q_{\phi'}) = \mathrm{CE}\big(Q_{\phi'}(s, \epsilon),\;
            Q_\phi(s, \pi_\theta(s \mid \epsilon))\big),\qquad
        \epsilon \sim \begin{cases} \mathcal N(0, I) & \text{w.p. } p \\
            \pi_{\theta'}(s) & \text{otherwise} \end{cases}

    ``Q_φ`` is read at its full-chunk head (index ``H-1``); when it is an
    ensemble (``qvalue_params`` stacked), ``target_ensemble`` reduces it the
    way :class:`~torchrl_grrl.objectives.CategoricalTD3BCLoss` reduces its
    bootstrap: the member with the lowest mean (``"min"``, the default) or the
    members' mixture (``"mean"``). Use the same choice as the loss that trains
    ``Q_φ`` (:func:`~torchrl_grrl.deploy.make_steering_losses` does). Sampling half of the noise from ``N(0, I)`` keeps the
    distilled critic accurate over the whole noise space, not only where the
    predictor currently points (GR-RL's change to DSRL). Only ``Q_φ'`` is
    trained: the flow policy ``π_θ``, the action critic and the noise
    predictor ``π_θ'`` run without gradient and are not owned by this loss
    (they are not in its ``parameters()`` nor its ``state_dict``).

    Args:
        noise_critic (TensorDictModuleBase): ``Q_φ'``; reads observations and
            the noise, writes logits ``[*B, num_atoms]`` at ``noise_value_logits``.
        qvalue_network (TensorDictModuleBase): the action critic ``Q_φ``; reads
            observations and the chunk, writes ``[*B, H, num_atoms]``.
        flow_policy (TensorDictModuleBase): ``π_θ``; reads observations and the
            noise (explicit noise, TorchRL's ``noise`` in-key convention), writes
            the chunk.
        noise_predictor (TensorDictModuleBase): ``π_θ'``; reads observations,
            writes the noise ``[*B, H, A]``.

    Keyword Args:
        qvalue_params (TensorDictBase, optional): parameters to run
            ``qvalue_network`` with, e.g. ``td3_loss.qvalue_network_params``
            (stacked ensemble, leading dim = members). Read at every call, so
            they track training. Defaults to the network's own parameters.
        target_ensemble (str): how an ensemble ``qvalue_params`` is reduced to
            one target distribution: ``"min"``, per state the member whose mean
            is lowest, or ``"mean"``, the equal-weight mixture of the members
            (its mean is the average of their means). No effect without
            ``qvalue_params``. Defaults to ``"min"``.
        gaussian_prob (float): ``p``, the probability of a ``N(0, I)`` sample.
            Defaults to 0.5.
        v_min, v_max, num_atoms, support: the categorical support (must match
            both critics).
        reduction (str): ``"none"`` (``[*B]``), ``"mean"`` or ``"sum"``.

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule as Mod
        >>> from torchrl_grrl.modules.mlp_chunk import MLPChunkCritic
        >>> from torchrl_grrl.objectives import NoiseDistillationLoss
        >>> H, A, D, N = 4, 2, 3, 11
        >>> class Flow(nn.Module):  # any chunk sampler with explicit noise
        ...     def __init__(self):
        ...         super().__init__(); self.lin = nn.Linear(D, H * A)
        ...     def forward(self, obs, noise):
        ...         return (self.lin(obs).unflatten(-1, (H, A)) + noise).tanh()
        >>> flow = Mod(Flow(), ["observation", "noise"], [("vla_action", "chunk")])
        >>> critic = Mod(MLPChunkCritic(D, A, H, num_atoms=N, hidden=(16,)),
        ...     ["observation", ("vla_action", "chunk")], ["state_action_value_logits"])
        >>> predictor = Mod(nn.Sequential(nn.Linear(D, H * A), nn.Unflatten(-1, (H, A))),
        ...     ["observation"], ["noise"])
        >>> class NoiseCritic(nn.Module):
        ...     def __init__(self):
        ...         super().__init__(); self.lin = nn.Linear(D + H * A, N)
        ...     def forward(self, obs, noise):
        ...         return self.lin(torch.cat([obs, noise.flatten(-2)], -1))
        >>> noise_critic = Mod(NoiseCritic(), ["observation", "noise"], ["noise_value_logits"])
        >>> loss = NoiseDistillationLoss(noise_critic, critic, flow, predictor, num_atoms=N)
        >>> out = loss(TensorDict({"observation": torch.randn(8, D)}, [8]))
        >>> out["loss_noise_qvalue"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            noise (NestedKey): the flow's initial noise ``[*B, H, A]``. Defaults
                to ``"noise"``.
            action (NestedKey): the chunk the flow writes and the critic reads.
                Defaults to ``("vla_action", "chunk")``.
            value_logits (NestedKey): action-critic logits. Defaults to
                ``"state_action_value_logits"``.
            noise_value_logits (NestedKey): noise-critic logits. Defaults to
                ``"noise_value_logits"``.
            priority_weight (NestedKey): importance weights.
        """

        noise: NestedKey = "noise"
        action: NestedKey = ("vla_action", "chunk")
        value_logits: NestedKey = "state_action_value_logits"
        noise_value_logits: NestedKey = "noise_value_logits"
        priority_weight: NestedKey = "priority_weight"

    tensor_keys: _AcceptedKeys
    noise_critic: TensorDictModuleBase
    noise_critic_params: TensorDictParams
    target_noise_critic_params: TensorDictParams
    default_keys = _AcceptedKeys
    out_keys = ["loss_noise_qvalue", "noise_value_mean", "distill_target_mean", "gaussian_fraction"]

    def __init__(
        self,
        noise_critic: TensorDictModuleBase,
        qvalue_network: TensorDictModuleBase,
        flow_policy: TensorDictModuleBase,
        noise_predictor: TensorDictModuleBase,
        *,
        qvalue_params: TensorDictBase | None = None,
        target_ensemble: str = "min",
        gaussian_prob: float = 0.5,
        v_min: float = 0.0,
        v_max: float = 1.0,
        num_atoms: int = 51,
        support: CategoricalSupport | None = None,
        reduction: str | None = None,
        use_prioritized_weights: str | bool = "auto",
    ) -> None:
        super().__init__()
        if not 0.0 <= gaussian_prob <= 1.0:
            raise ValueError(f"NoiseDistillationLoss: gaussian_prob must be in [0, 1], got {gaussian_prob}.")
        self.gaussian_prob = float(gaussian_prob)
        self.target_ensemble = check_choice(type(self).__name__, "target_ensemble", target_ensemble, ENSEMBLE_REDUCTIONS)
        self.reduction = check_reduction(reduction)
        self.use_prioritized_weights = use_prioritized_weights
        self.support = make_support(support, v_min, v_max, num_atoms)
        self.convert_to_functional(noise_critic, "noise_critic")
        # Frozen collaborators: referenced, not owned.
        self.__dict__["qvalue_network"] = qvalue_network
        self.__dict__["flow_policy"] = flow_policy
        self.__dict__["noise_predictor"] = noise_predictor
        self.__dict__["qvalue_params"] = qvalue_params
        if qvalue_params is not None:
            self.__dict__["_vmap_qvalue"] = _vmap_func(qvalue_network, in_dims=(None, 0), randomness="different")

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        keys = self.tensor_keys
        made = {unravel_key(keys.noise), unravel_key(keys.action)}
        modules = (self.noise_critic, self.qvalue_network, self.flow_policy, self.noise_predictor)
        return list(dict.fromkeys(unravel_key(k) for m in modules for k in m.in_keys if unravel_key(k) not in made))

    def _target_probs(self, inputs: TensorDictBase, horizon: int) -> torch.Tensor:
        owner = type(self).__name__
        key = self.tensor_keys.value_logits
        # only the full-chunk head is read: a critic may return just that one (full_chunk_head_only)
        with full_chunk_head_only():
            if self.qvalue_params is None:
                logits = get_entry(self.qvalue_network(inputs), key, owner, "the action critic must write it")
            else:
                logits = get_entry(self._vmap_qvalue(inputs, self.qvalue_params.detach()), key, owner)
        heads = 1 if logits.ndim >= 2 and logits.shape[-2] == 1 else horizon
        check_trailing(logits, (heads, self.support.num_atoms), owner, "the action-critic logits")
        if self.qvalue_params is None:
            return logits[..., -1, :].softmax(-1)
        probs = logits[..., -1, :].softmax(-1)  # [E, *B, N]
        return reduce_ensemble(self.support, probs, self.target_ensemble)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        owner = type(self).__name__
        keys = self.tensor_keys
        with torch.no_grad():
            predicted = self.noise_predictor(tensordict.select(*self.noise_predictor.in_keys, strict=False))
            predicted = get_entry(predicted, keys.noise, owner, "the noise predictor must write it")
            if predicted.shape[: tensordict.batch_dims] != tensordict.batch_size or predicted.ndim != tensordict.batch_dims + 2:
                raise ValueError(f"{owner}: the predicted noise must be [*batch, H, A], got {list(predicted.shape)}.")
            gaussian = torch.rand(tensordict.batch_size, device=predicted.device) < self.gaussian_prob
            noise = torch.where(gaussian.reshape(*gaussian.shape, 1, 1), torch.randn_like(predicted), predicted)

            flow_in = tensordict.select(*self.flow_policy.in_keys, strict=False).set(keys.noise, noise)
            chunk = get_entry(self.flow_policy(flow_in), keys.action, owner, "the flow policy must write the chunk")
            critic_names = [k for k in self.qvalue_network.in_keys if unravel_key(k) != unravel_key(keys.action)]
            critic_in = tensordict.select(*critic_names, strict=False).set(keys.action, chunk)
            target = self._target_probs(critic_in, noise.shape[-2])

        noise_names = [k for k in self.noise_critic.in_keys if unravel_key(k) != unravel_key(keys.noise)]
        critic_in = tensordict.select(*noise_names, strict=False).set(keys.noise, noise)
        with self.noise_critic_params.to_module(self.noise_critic, preserve_module_state=False):
            logits = get_entry(self.noise_critic(critic_in), keys.noise_value_logits, owner, "the noise critic must write it")
        check_trailing(logits, (self.support.num_atoms,), owner, "the noise-critic logits")
        if logits.shape[:-1] != tensordict.batch_size:
            raise ValueError(f"{owner}: the noise-critic logits must be [*batch, num_atoms], got {list(logits.shape)}.")
        loss = self.support.cross_entropy(logits, target)
        loss = weighted_reduce(loss, None, self._maybe_get_priority_weight(tensordict), self.reduction)
        out = TensorDict(
            {
                "loss_noise_qvalue": loss,
                "noise_value_mean": self.support.mean(logits.detach()).mean(),
                "distill_target_mean": self.support.probs_mean(target).mean(),
                "gaussian_fraction": gaussian.float().mean(),
            }
        )
        self._clear_weakrefs(tensordict, out, "noise_critic_params")
        return out
