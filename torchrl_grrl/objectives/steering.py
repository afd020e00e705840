"""The steering actor loss for the noise predictor (paper Sec. 3.3, L(π_θ'))."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import dispatch, TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.objectives.common import LossModule

from torchrl_grrl.objectives._utils import check_reduction, check_trailing, get_entry, make_support, weighted_reduce
from torchrl_grrl.value import CategoricalSupport

__all__ = ["SteeringActorLoss"]


class SteeringActorLoss(LossModule):
    r"""Latent-noise policy improvement inside a noise-space trust region.

    .. math::

        L(\pi_{\theta'}) = \mathbb{E}_s\big[-\mathbb{E}[Q_{\phi'}(s, \epsilon)]
            + c\,P(\epsilon)\big],
        \qquad \epsilon = \pi_{\theta'}(s)

    with the trust-region penalty ``P`` (``trust_region``):

    * ``"norm"`` (the paper's): :math:`P = \max(\tfrac12\lVert\epsilon\rVert^2 - \beta, 0)`;
    * ``"box"`` (a per-dimension bound, as DSRL bounds its latent actions):
      :math:`P = \sum_i \max(|\epsilon_i| - b, 0)`, zero inside
      :math:`|\epsilon_i| \le b`; a linear hinge, so for ``c`` above the
      noise value's slope the bound holds exactly (an exact penalty).

    The noise critic ``Q_φ'`` is frozen here (gradients flow through ``ε``
    only), so only the noise predictor is trained; the flow policy is never
    differentiated through (that is what distilling ``Q_φ'`` buys).

    **Sizing the region.** The critics only know the noise the data were
    collected with. For exploration ``ε ~ N(0, s^2 I_d)`` (``d = H · A``, the
    whole chunk of noise), ``½‖ε‖²`` has mean ``d s² / 2``, so
    ``noise_scale=s`` sets ``β = d s² / 2`` (``"norm"``: the predictor may go as
    far as that exploration typically reached) or ``b = s`` (``"box"``). The
    default ``s = 1`` gives ``β = d/2``, the whole shell where ``N(0, I)``
    samples live: the flow saw that noise in training, but the critics may
    not have seen the actions it leads to. Pass the scale whose rollouts
    succeed (the warm-up's exploration scale). ``beta`` sets ``β`` directly
    (``"norm"`` only).

    Args:
        noise_predictor (TensorDictModuleBase): ``π_θ'``; reads observations,
            writes the noise ``[*B, H, A]``. Trained.
        noise_critic (TensorDictModuleBase): ``Q_φ'``; reads observations and the
            noise, writes ``[*B, num_atoms]`` logits. Frozen and not owned (pass
            the one trained by :class:`NoiseDistillationLoss`; its parameters are
            shared).

    Keyword Args:
        penalty_coef (float): ``c``. Defaults to 1.0.
        trust_region (str): ``"norm"`` or ``"box"``. Defaults to ``"norm"``.
        noise_scale (float): ``s`` above (``> 0``). Defaults to 1.0.
        beta (float or None): ``β`` of ``"norm"``; ``None``: ``d s² / 2``.
            Defaults to ``None``.
        v_min, v_max, num_atoms, support: the categorical support.
        reduction (str): ``"none"`` (``[*B]``), ``"mean"`` or ``"sum"``.

    The output holds ``loss_steering`` and the detached diagnostics
    ``noise_value``, ``noise_penalty``, ``half_sq_norm`` (mean ``½‖ε‖²``),
    ``abs_max_noise`` (mean over the batch of ``max_i |ε_i|``) and ``beta``,
    the active threshold (``β`` for ``"norm"``, ``b`` for ``"box"``).

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule as Mod
        >>> from torchrl_grrl.objectives import SteeringActorLoss
        >>> H, A, D, N = 4, 2, 3, 11
        >>> predictor = Mod(nn.Sequential(nn.Linear(D, H * A), nn.Unflatten(-1, (H, A))),
        ...     ["observation"], ["noise"])
        >>> class NoiseCritic(nn.Module):
        ...     def __init__(self):
        ...         super().__init__(); self.lin = nn.Linear(D + H * A, N)
        ...     def forward(self, obs, noise):
        ...         return self.lin(torch.cat([obs, noise.flatten(-2)], -1))
        >>> noise_critic = Mod(NoiseCritic(), ["observation", "noise"], ["noise_value_logits"])
        >>> loss = SteeringActorLoss(predictor, noise_critic, num_atoms=N)
        >>> out = loss(TensorDict({"observation": torch.randn(8, D)}, [8]))
        >>> out["loss_steering"].backward()
        >>> float(out["beta"])
        4.0
        >>> float(SteeringActorLoss(predictor, noise_critic, num_atoms=N, noise_scale=0.5).noise_beta(torch.zeros(H, A)))
        1.0
        >>> box = SteeringActorLoss(predictor, noise_critic, num_atoms=N, trust_region="box", noise_scale=0.5)
        >>> float(box(TensorDict({"observation": torch.randn(8, D)}, [8]))["beta"])
        0.5
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            noise (NestedKey): the predicted noise. Defaults to ``"noise"``.
            noise_value_logits (NestedKey): noise-critic logits. Defaults to
                ``"noise_value_logits"``.
            priority_weight (NestedKey): importance weights.
        """

        noise: NestedKey = "noise"
        noise_value_logits: NestedKey = "noise_value_logits"
        priority_weight: NestedKey = "priority_weight"

    tensor_keys: _AcceptedKeys
    noise_predictor: TensorDictModuleBase
    noise_predictor_params: TensorDictParams
    target_noise_predictor_params: TensorDictParams
    default_keys = _AcceptedKeys
    out_keys = ["loss_steering", "noise_value", "noise_penalty", "half_sq_norm", "abs_max_noise", "beta"]
    TRUST_REGIONS = ("norm", "box")

    def __init__(
        self,
        noise_predictor: TensorDictModuleBase,
        noise_critic: TensorDictModuleBase,
        *,
        penalty_coef: float = 1.0,
        trust_region: str = "norm",
        noise_scale: float = 1.0,
        beta: float | None = None,
        v_min: float = 0.0,
        v_max: float = 1.0,
        num_atoms: int = 51,
        support: CategoricalSupport | None = None,
        reduction: str | None = None,
        use_prioritized_weights: str | bool = "auto",
    ) -> None:
        super().__init__()
        if penalty_coef < 0:
            raise ValueError(f"SteeringActorLoss: penalty_coef must be >= 0, got {penalty_coef}.")
        if trust_region not in self.TRUST_REGIONS:
            raise ValueError(
                f"SteeringActorLoss: trust_region must be one of {', '.join(map(repr, self.TRUST_REGIONS))}, "
                f"got {trust_region!r}."
            )
        if not noise_scale > 0:
            raise ValueError(f"SteeringActorLoss: noise_scale must be > 0, got {noise_scale}.")
        if beta is not None and beta < 0:
            raise ValueError(f"SteeringActorLoss: beta must be >= 0 or None, got {beta}.")
        if beta is not None and trust_region != "norm":
            raise ValueError(
                f"SteeringActorLoss: beta is the threshold of trust_region='norm'; with {trust_region!r} "
                "the bound is noise_scale."
            )
        self.penalty_coef = float(penalty_coef)
        self.trust_region = trust_region
        self.noise_scale = float(noise_scale)
        self.beta = beta
        self.reduction = check_reduction(reduction)
        self.use_prioritized_weights = use_prioritized_weights
        self.support = make_support(support, v_min, v_max, num_atoms)
        self.convert_to_functional(noise_predictor, "noise_predictor")
        self.__dict__["noise_critic"] = noise_critic

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        noise = unravel_key(self.tensor_keys.noise)
        keys = [*self.noise_predictor.in_keys, *self.noise_critic.in_keys]
        return list(dict.fromkeys(unravel_key(k) for k in keys if unravel_key(k) != noise))

    def noise_beta(self, noise: torch.Tensor) -> float:
        """The trust region's threshold for noise of this shape: ``β`` (``"norm"``; ``d s² / 2`` with
        ``d = H · A`` unless ``beta`` was given) or ``b = s`` (``"box"``)."""
        if self.trust_region == "box":
            return self.noise_scale
        if self.beta is not None:
            return float(self.beta)
        return 0.5 * noise.shape[-2] * noise.shape[-1] * self.noise_scale**2

    def noise_penalty(self, noise: torch.Tensor) -> torch.Tensor:
        """``P(ε)`` per sample ``[*B]`` of noise ``[*B, H, A]`` (zero inside the trust region)."""
        bound = self.noise_beta(noise)
        if self.trust_region == "box":
            return (noise.abs() - bound).clamp_min(0).sum((-2, -1))
        return (0.5 * noise.pow(2).sum((-2, -1)) - bound).clamp_min(0)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        owner = type(self).__name__
        keys = self.tensor_keys
        inputs = tensordict.select(*self.noise_predictor.in_keys, strict=False)
        with self.noise_predictor_params.to_module(self.noise_predictor, preserve_module_state=False):
            noise = get_entry(self.noise_predictor(inputs), keys.noise, owner, "the noise predictor must write it")
        if noise.ndim != tensordict.batch_dims + 2 or noise.shape[: tensordict.batch_dims] != tensordict.batch_size:
            raise ValueError(f"{owner}: the predicted noise must be [*batch, H, A], got {list(noise.shape)}.")
        names = [k for k in self.noise_critic.in_keys if unravel_key(k) != unravel_key(keys.noise)]
        critic_in = tensordict.select(*names, strict=False).set(keys.noise, noise)
        # Frozen critic: gradients reach the noise only.
        with TensorDict.from_module(self.noise_critic).detach().to_module(self.noise_critic):
            logits = self.noise_critic(critic_in).get(keys.noise_value_logits, default=None)
        if logits is None:
            raise KeyError(f"{owner}: the noise critic did not write {keys.noise_value_logits!r}.")
        check_trailing(logits, (self.support.num_atoms,), owner, "the noise-critic logits")
        # extra dims (e.g. [B, 1, N]) would broadcast the value against the [B] penalty
        if logits.shape[:-1] != tensordict.batch_size:
            raise ValueError(f"{owner}: the noise-critic logits must be [*batch, num_atoms], got {list(logits.shape)}.")
        value = self.support.mean(logits)
        half_sq_norm = 0.5 * noise.pow(2).sum((-2, -1))
        beta = self.noise_beta(noise)
        penalty = self.noise_penalty(noise)
        loss = weighted_reduce(-value + self.penalty_coef * penalty, None, self._maybe_get_priority_weight(tensordict), self.reduction)
        out = TensorDict(
            {
                "loss_steering": loss,
                "noise_value": value.detach().mean(),
                "noise_penalty": penalty.detach().mean(),
                "half_sq_norm": half_sq_norm.detach().mean(),
                "abs_max_noise": noise.detach().abs().flatten(-2).max(-1).values.mean(),
                "beta": torch.tensor(beta),
            }
        )
        self._clear_weakrefs(tensordict, out, "noise_predictor_params")
        return out
