"""Categorical Q-chunking TD3+BC (paper Sec. 3.1) and TD3 (Sec. 3.3, ``alpha=None``)."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from torch import nn
from tensordict.nn import dispatch, TensorDictModule
from tensordict.utils import is_non_tensor, NestedKey, unravel_key
from torchrl.data.tensor_specs import Bounded, Composite, TensorSpec
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import _vmap_func

from torchrl_grrl.objectives._utils import (
    as_step,
    check_choice,
    check_finite,
    check_reduction,
    check_trailing,
    get_entry,
    ENSEMBLE_REDUCTIONS,
    make_support,
    reduce_ensemble,
    weighted_reduce,
)
from torchrl_grrl.modules.heads import full_chunk_head_only
from torchrl_grrl.value import CategoricalSupport

__all__ = ["CategoricalTD3BCLoss"]


class CategoricalTD3BCLoss(LossModule):
    r"""Distributional Q-chunking TD3+BC on a bounded support.

    The critic ``Q_φ(s, a[t:t+H])`` outputs one categorical distribution per
    chunk prefix: head ``j`` is the return of executing ``a[t..t+j]`` and then
    following the policy. With atoms on ``[0, 1]`` and a binary sparse reward
    its mean is the task progress ``ρ`` (GR-RL, Sec. 3.1). Per head the target
    is the C51 projection of

    .. math::

        Z_j = \sum_{i \le j} \gamma^i r_{t+i}
              + \gamma^{j+1} (1 - d_{t+j})\, Z'_{j+1},

    where ``d`` is *termination* (a truncated step bootstraps) and the
    bootstrap ``Z'_{j+1}`` of state ``s_{t+j+1}`` is chosen by ``bootstrap``:

    .. math::

        \text{"actor"}:\quad Z'_{j+1} = Z'_{H-1}(s_{t+j+1}, \tilde a),
            \qquad \tilde a = \mathrm{clip}(\pi'(s_{t+j+1}) + \epsilon),
            \quad \epsilon = \mathrm{clip}(\mathcal N(0, \sigma^2), -c, c)

        \text{"data"}:\quad Z'_{j+1} = Z'_{k}(s_{t+j+1}, a[t+j+1 : t+j+1+H]),
            \qquad k = \text{last valid head of that chunk}

    ``"actor"`` (the default, the paper's TD3+BC) evaluates the target actor
    ``π'``; ``"data"`` (SARSA-style) evaluates the behaviour in the data: it
    bootstraps on the dataset's own next chunk, i.e. the slice's step
    ``t+j+1`` (its observation and its recorded chunk), read at that chunk's
    last head that is not padded (a chunk padded past an episode end is thus
    read at the head that ends with the episode, never over the repeated pad
    actions). The data bootstrap exists only inside the slice and the
    episode, so with ``"data"`` a head gets **no loss** when its last step
    ``t+j`` is the last slice step, is done without being terminated
    (truncated), or is followed by a masked step — unless ``t+j`` is
    terminated, where the bootstrap has weight 0. It needs ``("next", "done")``
    (where episodes end), reads no actor, and by default keeps no target actor
    (``delay_actor``); the actor term below still trains the actor.

    ``Z'`` is the target critic; the ``num_qvalue_nets`` members are reduced
    by ``target_ensemble``: ``"min"`` (default, the paper's) takes, per next
    state, the member with the lowest mean (the distributional form of TD3's
    clipped double-Q); ``"mean"`` takes the members' equal-weight mixture
    :math:`\frac1E \sum_e Z'^{(e)}`, whose mean is the members' average mean.
    With a per-step reward ``r_T = 1`` at the last step of a successful
    trajectory (0 otherwise) this gives the paper's sparse chunk reward
    ``γ^{T-t} I(τ)`` for ``t > T - H``.

    .. note:: **A trained critic and the ensemble** (``ensemble_init``). When a
       *single* module is given, TorchRL's
       :meth:`~torchrl.objectives.LossModule.convert_to_functional` builds the
       ensemble by re-sampling every parameter tensor uniformly between its
       min and max, for *every* member (even with ``num_qvalue_nets=1``) and
       marks them all trainable: right for a fresh network (members start
       different), but **no member keeps the module's weights**. That is the
       default, ``ensemble_init="resample"``. Pass ``ensemble_init="copy"``
       for a trained critic: every member and its target get the module's
       own weights and ``requires_grad``. Copies start identical and, as they
       see the same inputs and targets, stay identical (the ensemble acts as
       one critic; ``"min"`` and ``"mean"`` then agree); for a diverse
       ensemble of trained critics pass a list. A **list** of
       ``num_qvalue_nets`` modules always keeps each member's own weights
       (``ensemble_init`` is ignored).
       :func:`~torchrl_grrl.deploy.make_steering_losses` copies.

    The actor term is TD3+BC (Fujimoto & Gu, 2021) on the full-chunk head:

    .. math::

        L_\pi = -\lambda\, \mathbb{E}[Q_{H-1}(s, \pi(s))]
                + c_{bc}\, \lVert \pi(s) - a_{t:t+H} \rVert^2,
        \qquad \lambda = \alpha / \overline{|Q|}

    (``λ`` detached and clamped to ``max_lmbd``: with ``Q ∈ [0, 1]`` and a
    sparse reward ``mean|Q|`` starts near 0). ``alpha=None`` drops the BC term
    and the scaling: the online TD3 critic/actor of Sec. 3.3, where the actor
    may be any module that writes a chunk (e.g. noise predictor → frozen flow).

    **Input layout.** Time-structured slices in TorchRL's TED layout whose
    *last batch dimension is time*: ``[*B, T]`` as produced by
    :class:`~torchrl.data.SliceSampler` (``output_layout="batch_time"``) followed
    by :class:`~torchrl.envs.transforms.ActionChunkTransform`. Every step ``t`` of
    a slice is a chunk start. Entries (default keys):

    * observation keys read by the actor and the critic, at the root and under
      ``"next"`` (non-tensor per-episode entries such as
      ``language_instruction`` missing under ``"next"`` are read from the root);
    * ``("vla_action", "chunk")`` ``[*B, T, H, A]``: ``a[t:t+H]``;
    * ``"action_is_pad"`` ``[*B, T, H]``: ``True`` where ``t+j`` lies past the
      slice or the episode end; those heads get no loss;
    * ``("next", "reward")``, ``("next", "terminated")`` ``[*B, T(, 1)]`` (an
      integer or bool reward is cast: the target is computed in at least
      float32);
    * optional ``("collector", "mask")`` ``[*B, T(, 1)]``: ``False`` on the
      repeated padding steps of short slices;
    * ``("next", "done")``: optional with ``bootstrap="actor"`` (if present,
      chunks that cross an episode end without being padded raise); required
      with ``"data"``, where a step that is not done must continue into the
      slice's next step (with ``check_inputs`` its next observation must equal
      the next step's observation wherever both steps are unmasked, which a
      flat batch of independent transitions fails).

    A flat batch ``[B]`` of independent transitions is valid with ``H = 1``
    and ``bootstrap="actor"``.
    The bootstrap value of every next state is computed once per slice step
    and shared by all the chunks and heads that need it. The actor bootstrap
    and the actor term read only the full-chunk head and ask the critic for it
    alone (:func:`~torchrl_grrl.modules.full_chunk_head_only`): a critic that
    pays one pass per head, such as
    :class:`~torchrl_grrl.modules.MLPChunkCritic`, then runs one.

    Args:
        actor_network (TensorDictModule): reads observations, writes the chunk
            at the ``action`` key.
        qvalue_network (TensorDictModule or list of them): reads observations
            and the chunk, writes logits ``[*B, T, H, num_atoms]`` at
            ``value_logits``. One module is expanded to ``num_qvalue_nets``
            members as ``ensemble_init`` says; a list of ``num_qvalue_nets``
            modules is stacked with each one's own weights (vmapped ensemble).
            The loss does not assume a causal network.

    Keyword Args:
        num_qvalue_nets (int): ensemble size. Defaults to 2.
        ensemble_init (str): how a single ``qvalue_network`` becomes the
            ensemble: ``"resample"`` (TorchRL's behaviour: every member's
            tensors re-drawn between their min and max, for an untrained
            network) or ``"copy"`` (every member and target get the module's
            weights, for a trained critic). Ignored for a list. See the note
            above. Defaults to ``"resample"``.
        v_min, v_max, num_atoms: the support, ``[0, 1]`` with 51 atoms by default.
        support (CategoricalSupport, optional): overrides the three above.
        gamma (float): discount. Defaults to 0.99.
        bootstrap (str): ``"actor"`` (target actor's smoothed chunk at the next
            state, the paper's) or ``"data"`` (the slice's own next chunk,
            SARSA-style; heads without one get no loss, see above). Defaults to
            ``"actor"``.
        target_ensemble (str): ``"min"`` (lowest-mean member, the paper's) or
            ``"mean"`` (mixture of the members) for the bootstrap. Defaults to
            ``"min"``.
        policy_noise (float): std of the target-policy smoothing noise
            (``"actor"`` bootstrap only), in the chunk's raw action units, as
            TD3 has it for actions in ``[-1, 1]`` (``action_scale`` does not
            scale it: with raw units, pass e.g. ``0.2 * scale`` if all
            dimensions share one scale). Defaults to 0.2.
        noise_clip (float): clip of that noise, in the same units. Defaults to 0.5.
        alpha (float or None): TD3+BC's α; ``None`` gives plain TD3. Defaults to 2.5.
        bc_coef (float): weight of the BC term. Defaults to 1.0.
        max_lmbd (float): upper clamp of ``λ``. Defaults to 100.
        action_scale (float or Tensor): per-dimension units ``[A]`` (or one float) in
            which the BC term measures ``‖π(s) − a‖²``, i.e. ``((π(s) − a) / scale)²``.
            TD3+BC assumes actions in ``[-1, 1]``: pass ``(high − low) / 2`` or the
            data's action std when actions are raw (metres, radians); with raw
            units of a few cm the BC term is ~1e-4 and ``λ Q`` dominates, driving
            the actor (and the bootstrap) out of the data. Defaults to ``1.0``.
        action_spec (TensorSpec, optional) / bounds (tuple, optional): clamp the
            smoothed target actions (per-step ``[A]`` or per-chunk ``[H, A]``).
            Neither: no clamp.
        delay_actor (bool, optional): keep target actor params. Defaults to
            ``True`` with ``bootstrap="actor"`` and ``False`` with ``"data"``
            (nothing reads them; ``True`` still keeps them, e.g. to switch later).
        delay_qvalue (bool): keep target critic params. Defaults to ``True``.
        separate_losses (bool): parameters shared by actor and critic are trained
            by the actor loss only. Defaults to ``False``.
        check_inputs (bool): validate shapes, values and chunk boundaries (one
            host sync). Defaults to ``True``.
        reduction (str): ``"none"`` (``loss_qvalue`` ``[*B, T, H]``, ``loss_actor``
            ``[*B, T]``, invalid entries 0), ``"mean"`` (over valid entries) or
            ``"sum"``. Defaults to ``"mean"``.
        deactivate_vmap (bool): loop over the ensemble instead of vmap.
        use_prioritized_weights (bool or "auto"): weight by ``priority_weight``.

    Reference: GR-RL, https://arxiv.org/abs/2512.01801 ; Q-chunking,
    https://arxiv.org/abs/2507.07969 ; TD3+BC, https://arxiv.org/abs/2106.06860 .

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_grrl.modules.mlp_chunk import MLPChunkActor, MLPChunkCritic
        >>> from torchrl_grrl.objectives import CategoricalTD3BCLoss
        >>> obs_dim, act_dim, H, B, T = 5, 2, 4, 3, 6
        >>> actor = TensorDictModule(MLPChunkActor(obs_dim, act_dim, H, hidden=(32,)),
        ...     in_keys=["observation"], out_keys=[("vla_action", "chunk")])
        >>> critic = TensorDictModule(MLPChunkCritic(obs_dim, act_dim, H, num_atoms=11, hidden=(32,)),
        ...     in_keys=["observation", ("vla_action", "chunk")], out_keys=["state_action_value_logits"])
        >>> loss = CategoricalTD3BCLoss(actor, critic, num_atoms=11, gamma=0.9)
        >>> data = TensorDict({
        ...     "observation": torch.randn(B, T, obs_dim),
        ...     "vla_action": {"chunk": torch.rand(B, T, H, act_dim) * 2 - 1},
        ...     "action_is_pad": torch.zeros(B, T, H, dtype=torch.bool),
        ...     "next": {"observation": torch.randn(B, T, obs_dim),
        ...              "reward": torch.zeros(B, T, 1),
        ...              "terminated": torch.zeros(B, T, 1, dtype=torch.bool)},
        ... }, batch_size=[B, T])
        >>> data["action_is_pad"][:, -H + 1:] = torch.ones(H, H, dtype=torch.bool).triu(1)[1:]
        >>> out = loss(data)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_qvalue']
        >>> (out["loss_actor"] + out["loss_qvalue"]).backward()

        A trained critic keeps its weights in every member with ``ensemble_init="copy"``:

        >>> trained = CategoricalTD3BCLoss(actor, critic, num_atoms=11, ensemble_init="copy")
        >>> weights = TensorDict.from_module(critic).expand(2)
        >>> bool((trained.qvalue_network_params == weights).all())
        True
        >>> bool((trained.target_qvalue_network_params == weights).all())
        True

        SARSA-style targets on the data's own next chunk, mixing the ensemble
        (contiguous slices: each next observation is the next step's):

        >>> states = torch.randn(B, T + 1, obs_dim)
        >>> data["observation"] = states[:, :-1]
        >>> data["next", "observation"] = states[:, 1:]
        >>> data["next", "done"] = data["next", "terminated"].clone()
        >>> sarsa = CategoricalTD3BCLoss(actor, critic, num_atoms=11, gamma=0.9,
        ...     bootstrap="data", target_ensemble="mean")
        >>> target, valid, _ = sarsa.target_distribution(data)
        >>> bool(valid[:, -1].any())  # the last step has no next chunk in the slice
        False
        >>> sarsa(data)["loss_qvalue"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (``loss.set_keys(name=key)``).

        Attributes:
            action (NestedKey): the action chunk ``[*B, T, H, A]`` the critic
                reads and the actor writes. Defaults to ``("vla_action", "chunk")``.
            action_is_pad (NestedKey): ``[*B, T, H]`` padding mask (``True`` =
                padded). Defaults to ``"action_is_pad"``.
            value_logits (NestedKey): the critic's output logits
                ``[*B, T, H, num_atoms]``. Defaults to ``"state_action_value_logits"``.
            reward (NestedKey): per-step reward, read under ``"next"``.
            done (NestedKey): per-step done, read under ``"next"`` (checks only).
            terminated (NestedKey): per-step termination, read under ``"next"``.
            mask (NestedKey): optional step validity of padded slices.
                Defaults to ``("collector", "mask")``.
            priority (NestedKey): output key of the per-sample TD error.
                Defaults to ``"td_error"``.
            priority_weight (NestedKey): importance weights. Defaults to
                ``"priority_weight"``.
            return_to_go (NestedKey): the data's discounted return from each
                step, ``[*B, T(, 1)]``, read by :meth:`return_loss` only.
                Defaults to ``"return_to_go"``.
        """

        action: NestedKey = ("vla_action", "chunk")
        action_is_pad: NestedKey = "action_is_pad"
        value_logits: NestedKey = "state_action_value_logits"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        mask: NestedKey = ("collector", "mask")
        priority: NestedKey = "td_error"
        priority_weight: NestedKey = "priority_weight"
        return_to_go: NestedKey = "return_to_go"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = [
        "loss_actor",
        "loss_qvalue",
        "bc_loss",
        "lmbd",
        "value_mean",
        "target_mean",
        "pred_value",
        "target_value",
        "next_state_value",
        "state_action_value_actor",
        "td_error",
    ]

    actor_network: TensorDictModule
    qvalue_network: TensorDictModule
    actor_network_params: TensorDictParams
    qvalue_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    target_qvalue_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: TensorDictModule,
        qvalue_network: TensorDictModule | list[TensorDictModule],
        *,
        num_qvalue_nets: int = 2,
        ensemble_init: str = "resample",
        v_min: float = 0.0,
        v_max: float = 1.0,
        num_atoms: int = 51,
        support: CategoricalSupport | None = None,
        gamma: float = 0.99,
        bootstrap: str = "actor",
        target_ensemble: str = "min",
        policy_noise: float = 0.2,
        noise_clip: float = 0.5,
        alpha: float | None = 2.5,
        bc_coef: float = 1.0,
        max_lmbd: float = 100.0,
        action_scale: float | torch.Tensor = 1.0,
        action_spec: TensorSpec | None = None,
        bounds: tuple | None = None,
        delay_actor: bool | None = None,
        delay_qvalue: bool = True,
        separate_losses: bool = False,
        check_inputs: bool = True,
        reduction: str | None = None,
        deactivate_vmap: bool = False,
        use_prioritized_weights: str | bool = "auto",
    ) -> None:
        super().__init__()
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"CategoricalTD3BCLoss: gamma must be in [0, 1], got {gamma}.")
        if num_qvalue_nets < 1:
            raise ValueError(f"CategoricalTD3BCLoss: num_qvalue_nets must be >= 1, got {num_qvalue_nets}.")
        if policy_noise < 0 or noise_clip < 0:
            raise ValueError("CategoricalTD3BCLoss: policy_noise and noise_clip must be >= 0.")
        if alpha is not None and alpha < 0:
            raise ValueError(f"CategoricalTD3BCLoss: alpha must be >= 0 or None, got {alpha}.")
        if bc_coef < 0 or max_lmbd <= 0:
            raise ValueError("CategoricalTD3BCLoss: bc_coef must be >= 0 and max_lmbd > 0.")
        owner = type(self).__name__
        self.ensemble_init = check_choice(owner, "ensemble_init", ensemble_init, self.ENSEMBLE_INITS)
        self.bootstrap = check_choice(owner, "bootstrap", bootstrap, self.BOOTSTRAPS)
        self.target_ensemble = check_choice(owner, "target_ensemble", target_ensemble, ENSEMBLE_REDUCTIONS)
        if delay_actor is None:
            # the target actor is read only by the actor bootstrap
            delay_actor = bootstrap == "actor"
        self.reduction = check_reduction(reduction)
        self.use_prioritized_weights = use_prioritized_weights
        self.support = make_support(support, v_min, v_max, num_atoms)
        self.gamma = float(gamma)
        self.policy_noise = float(policy_noise)
        self.noise_clip = float(noise_clip)
        self.alpha = alpha
        self.bc_coef = float(bc_coef)
        self.max_lmbd = float(max_lmbd)
        action_scale = torch.as_tensor(action_scale, dtype=torch.float32)
        if action_scale.dim() > 1 or not torch.isfinite(action_scale).all() or not (action_scale > 0).all():
            raise ValueError(
                "CategoricalTD3BCLoss: action_scale must be a positive finite float or a 1-D tensor [A], "
                f"got {action_scale.tolist()}."
            )
        self.register_buffer("action_scale", action_scale)
        self.num_qvalue_nets = int(num_qvalue_nets)
        self.delay_actor = bool(delay_actor)
        self.delay_qvalue = delay_qvalue
        self.deactivate_vmap = deactivate_vmap
        self.check_inputs = check_inputs

        self.convert_to_functional(actor_network, "actor_network", create_target_params=delay_actor)
        policy_params = list(actor_network.parameters()) if separate_losses else None
        copy_weights = self.ensemble_init == "copy" and not isinstance(qvalue_network, (list, tuple))
        # "copy" overwrites what TorchRL re-samples; it leaves the global RNG where it was
        devices = []
        if copy_weights:
            devices = sorted({p.device.index or 0 for p in qvalue_network.parameters() if p.device.type == "cuda"})
        with torch.random.fork_rng(devices=devices, enabled=copy_weights):
            self.convert_to_functional(
                qvalue_network,
                "qvalue_network",
                num_qvalue_nets,
                create_target_params=delay_qvalue,
                compare_against=policy_params,
            )
        if copy_weights:
            self._copy_into_ensemble(qvalue_network)
        self._set_bounds(action_spec, bounds)
        self._make_vmap()

    ENSEMBLE_INITS = ("resample", "copy")
    BOOTSTRAPS = ("actor", "data")

    # -- construction helpers -------------------------------------------------
    @torch.no_grad()
    def _copy_into_ensemble(self, module) -> None:
        """``ensemble_init="copy"``: every member (online and target) gets ``module``'s own weights.

        TorchRL's expansion re-sampled each parameter (and made it trainable);
        here each one is overwritten with the module's value and keeps the
        module's ``requires_grad`` (a frozen backbone stays frozen). Buffers are
        already copies, and parameters shared with the actor
        (``separate_losses``) already read the actor's values.
        """
        online = self.qvalue_network_params
        target = self._modules.get("target_qvalue_network_params")
        for key, value in TensorDict.from_module(module).items(True, True):
            member = online.get(key)
            if not isinstance(member, nn.Parameter):
                continue
            member.copy_(value.detach().expand_as(member))
            member.requires_grad_(value.requires_grad)
            if target is not None:
                target.get(key).copy_(member)

    def _set_bounds(self, action_spec, bounds) -> None:
        if action_spec is not None and bounds is not None:
            raise ValueError("CategoricalTD3BCLoss: pass action_spec or bounds, not both.")
        low = high = None
        if action_spec is not None:
            if isinstance(action_spec, Composite):
                action_spec = action_spec[self.tensor_keys.action]
            if not isinstance(action_spec, Bounded):
                raise ValueError(f"CategoricalTD3BCLoss: action_spec must be Bounded, got {type(action_spec)}.")
            low, high = action_spec.space.low, action_spec.space.high
        elif bounds is not None:
            low, high = (torch.as_tensor(b, dtype=torch.float32) for b in bounds)
        if low is not None:
            if (low > high).any():
                raise ValueError("CategoricalTD3BCLoss: a low bound is higher than its high bound.")
            self.register_buffer("min_action", low.clone())
            self.register_buffer("max_action", high.clone())
        else:
            self.min_action = self.max_action = None

    def _make_vmap(self) -> None:
        # The same input feeds every ensemble member: only the params are mapped.
        self._vmap_qvalue = _vmap_func(
            self.qvalue_network,
            in_dims=(None, 0),
            randomness=self.vmap_randomness,
            pseudo_vmap=self.deactivate_vmap,
        )

    def set_vmap_randomness(self, value) -> None:
        super().set_vmap_randomness(value)
        self._make_vmap()

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        # Targets are built here (per-head n-step); there is no value estimator.
        pass

    def make_value_estimator(self, value_type=None, **hyperparams):
        raise NotImplementedError(
            "CategoricalTD3BCLoss builds its own chunked distributional targets; "
            "set the discount with the `gamma` constructor argument."
        )

    @property
    def in_keys(self):
        keys = self.tensor_keys
        actor_in = list(self.actor_network.in_keys)
        qvalue_in = [k for k in self.qvalue_network.in_keys if unravel_key(k) != unravel_key(keys.action)]
        # the optional entries too (the collector mask, done), so that a selection of in_keys keeps them
        current = [keys.action, keys.action_is_pad, keys.mask, *actor_in, *qvalue_in]
        if self.bootstrap == "actor":
            following = [unravel_key(("next", k))
                         for k in [*actor_in, *qvalue_in, keys.reward, keys.terminated, keys.done]]
        else:  # the bootstrap reads the slice's own next step; next observations only for the input check
            following = [unravel_key(("next", k)) for k in [keys.reward, keys.terminated, keys.done]]
        return list(dict.fromkeys(unravel_key(k) for k in current + following))

    # -- shared pieces ------------------------------------------------------
    def _layout(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Validate the slice layout; return (chunk, valid [*B,T,H], gather index [T,H])."""
        owner = type(self).__name__
        keys = self.tensor_keys
        if tensordict.batch_dims < 1:
            raise ValueError(f"{owner}: the input needs a time batch dimension ([*B, T]); got batch_size {list(tensordict.batch_size)}.")
        batch = tensordict.batch_size
        chunk = get_entry(tensordict, keys.action, owner, "build chunks with ActionChunkTransform")
        if chunk.ndim != len(batch) + 2 or chunk.shape[: len(batch)] != batch:
            raise ValueError(
                f"{owner}: the action chunk {keys.action!r} must have shape [*batch, H, A] = "
                f"{[*batch, 'H', 'A']}, got {list(chunk.shape)}."
            )
        horizon = chunk.shape[-2]
        pad = get_entry(tensordict, keys.action_is_pad, owner, "ActionChunkTransform writes it")
        if pad.shape != (*batch, horizon) or pad.dtype != torch.bool:
            raise ValueError(
                f"{owner}: {keys.action_is_pad!r} must be a bool tensor of shape {[*batch, horizon]}, "
                f"got {pad.dtype} {list(pad.shape)}."
            )
        steps = batch[-1]
        offsets = torch.arange(horizon, device=chunk.device)
        index = (torch.arange(steps, device=chunk.device).unsqueeze(-1) + offsets).clamp_max(steps - 1)
        valid = ~pad
        mask = tensordict.get(keys.mask, default=None)
        if mask is not None:
            valid = valid & as_step(mask, batch, owner, repr(keys.mask)).bool()[..., index]
        # a head that would read past the slice must be padded
        valid = valid & (torch.arange(steps, device=chunk.device).unsqueeze(-1) + offsets < steps)
        return chunk, valid, index

    def _check_values(self, tensordict, chunk, reward, pad, index) -> None:
        owner = type(self).__name__
        done = tensordict.get(("next", self.tensor_keys.done), default=None)
        crossing = None
        if done is not None:
            done = as_step(done, tensordict.batch_size, owner, "('next', done)").bool()[..., index]
            # head j is past an episode end if any of steps t..t+j-1 is done
            ended = done.cumsum(-1).roll(1, -1)
            ended[..., 0] = 0
            crossing = (ended > 0) & ~pad
        check_finite(owner, **{f"{self.tensor_keys.action}": chunk, "('next', reward)": reward})
        if crossing is not None and bool(crossing.any()):
            raise ValueError(
                f"{owner}: some action chunks continue past an episode end without being padded in "
                f"{self.tensor_keys.action_is_pad!r}; build chunks with ActionChunkTransform on data "
                "that carries ('next', 'done')."
            )

    def _next_inputs(self, tensordict: TensorDictBase, keys) -> TensorDictBase:
        following = get_entry(tensordict, "next", type(self).__name__, "the TED layout keeps next states under 'next'")
        following = following.select(*keys, strict=False)
        for key in keys:
            if following.get(key, default=None) is None:
                value = tensordict.get(key, default=None)
                if value is not None and is_non_tensor(value):
                    following.update(tensordict.select(key))
        return following

    def _critic_input(self, source: TensorDictBase, chunk: torch.Tensor) -> TensorDictBase:
        key = self.tensor_keys.action
        names = [k for k in self.qvalue_network.in_keys if unravel_key(k) != unravel_key(key)]
        td = source.select(*names, strict=False)
        td.set(key, chunk)
        return td

    def _logits(self, td: TensorDictBase, params, horizon: int, last_only: bool = False) -> torch.Tensor:
        """The ensemble's logits ``[E, *B, T, H, N]``; with ``last_only`` the critic may return 1 head."""
        with full_chunk_head_only(last_only):
            out = self._vmap_qvalue(td, params)
        logits = out.get(self.tensor_keys.value_logits, default=None)
        if logits is None:
            raise KeyError(
                f"{type(self).__name__}: the qvalue_network did not write {self.tensor_keys.value_logits!r}; "
                "match its out_keys or call loss.set_keys(value_logits=...)."
            )
        self._check_heads(logits, horizon, last_only)
        return logits

    def _check_heads(self, logits: torch.Tensor, horizon: int, last_only: bool) -> None:
        heads = 1 if last_only and logits.ndim >= 2 and logits.shape[-2] == 1 else horizon
        check_trailing(logits, (heads, self.support.num_atoms), type(self).__name__, "the critic logits")

    def _actor_chunk(self, td: TensorDictBase, params) -> TensorDictBase:
        with params.to_module(self.actor_network, preserve_module_state=False):
            out = self.actor_network(td)
        if out.get(self.tensor_keys.action, default=None) is None:
            raise KeyError(
                f"{type(self).__name__}: the actor_network did not write the chunk at {self.tensor_keys.action!r}."
            )
        return out

    def _check_continuity(self, tensordict: TensorDictBase, done: torch.Tensor) -> None:
        """``bootstrap="data"``: where a step is not done, its next observation is the next step's (both unmasked)."""
        owner = type(self).__name__
        names = [k for k in self.qvalue_network.in_keys if unravel_key(k) != unravel_key(self.tensor_keys.action)]
        following = tensordict.get("next", default=None)
        continuing = ~done[..., :-1]
        mask = tensordict.get(self.tensor_keys.mask, default=None)
        if mask is not None:
            # padding steps of a short slice (whose last real step need not be done) continue nothing
            mask = as_step(mask, tensordict.batch_size, owner, repr(self.tensor_keys.mask)).bool()
            continuing = continuing & mask[..., :-1] & mask[..., 1:]
        for key in names:
            now = tensordict.get(key, default=None)
            then = following.get(key, default=None) if following is not None else None
            if not isinstance(now, torch.Tensor) or not isinstance(then, torch.Tensor) or is_non_tensor(now):
                continue
            if now.shape != then.shape or now.shape[: tensordict.batch_dims] != tensordict.batch_size:
                continue
            time, steps = tensordict.batch_dims - 1, tensordict.batch_size[-1]
            a, b = then.narrow(time, 0, steps - 1), now.narrow(time, 1, steps - 1)
            same = torch.isclose(a, b, rtol=1e-5, atol=1e-6) if a.is_floating_point() else a == b
            same = same.reshape(*continuing.shape, -1).all(-1)
            if not bool((same | ~continuing).all()):
                raise ValueError(
                    f"{owner}: bootstrap='data' bootstraps on the slice's next step, but ('next', {key!r}) at a "
                    f"step that is not done differs from {key!r} at the following step: the input is not made "
                    "of time-contiguous slices (a flat batch of independent transitions?) or ('next', "
                    f"{self.tensor_keys.done!r}) misses an episode end. Pass check_inputs=False if the "
                    "observations are augmented independently per step."
                )

    def _actor_bootstrap(self, tensordict: TensorDictBase, smoothing: torch.Tensor, horizon: int) -> torch.Tensor:
        """``[E, *B, T, N]``: the target critic's full-chunk head at ``(s_{t+1}, π'(s_{t+1}) + ε)``."""
        keys = self.tensor_keys
        following = self._next_inputs(tensordict, self.actor_network.in_keys)
        actor_params = self.target_actor_network_params if self.delay_actor else self.actor_network_params
        next_chunk = self._actor_chunk(following, actor_params).get(keys.action) + smoothing
        if self.min_action is not None:
            next_chunk = next_chunk.clamp(self.min_action, self.max_action)
        next_critic = self._critic_input(self._next_inputs(tensordict, self.qvalue_network.in_keys), next_chunk)
        critic_params = self.target_qvalue_network_params if self.delay_qvalue else self.qvalue_network_params
        # only the full-chunk head is read: a critic may skip the others
        return self._logits(next_critic, critic_params, horizon, last_only=True)[..., -1, :].softmax(-1)

    def _data_bootstrap(
        self, tensordict: TensorDictBase, chunk: torch.Tensor, valid: torch.Tensor, done: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``bootstrap="data"``: per step ``t``, the target critic on slice step ``t+1``'s own data.

        Returns ``(probs [E, *B, T, N], available [*B, T])``: ``probs[..., t, :]``
        is the target critic at ``(s_{t+1}, a[t+1:t+1+H])`` read at that
        chunk's last valid head; ``available`` is ``False`` where step ``t+1``
        lies past the slice, is masked, or starts another episode (``t`` done).
        There ``probs`` is uniform, a placeholder that only terminated steps
        read (with weight 0).
        """
        horizon, atoms = chunk.shape[-2], self.support.num_atoms
        critic_params = self.target_qvalue_network_params if self.delay_qvalue else self.qvalue_network_params
        logits = self._logits(self._critic_input(tensordict, chunk), critic_params, horizon)  # [E, *B, T, H, N]
        last = (valid.sum(-1) - 1).clamp_min(0)  # the last head of each step's own chunk that has data
        last = last.reshape(1, *last.shape, 1, 1).expand(logits.shape[0], *last.shape, 1, atoms)
        own = logits.gather(-2, last).squeeze(-2).softmax(-1)  # [E, *B, T, N]
        fill = torch.full_like(own[..., :1, :], 1.0 / atoms)
        probs = torch.cat([own[..., 1:, :], fill], -2)
        start = valid[..., 0]
        available = torch.cat([start[..., 1:], torch.zeros_like(start[..., :1])], -1) & ~done
        return probs, available

    # -- loss terms -------------------------------------------------------------
    def target_distribution(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The projected per-head targets, without gradient.

        Returns:
            ``(target, valid, next_probs)``: target probabilities
            ``[*B, T, H, num_atoms]``, the ``[*B, T, H]`` mask of heads that get
            a loss, and the bootstrap distribution ``[*B, T, num_atoms]`` of every
            step's next state (the target ensemble reduced by ``target_ensemble``;
            with ``bootstrap="data"``, uniform at steps with no next data chunk).
        """
        owner = type(self).__name__
        keys = self.tensor_keys
        chunk, valid, index = self._layout(tensordict)
        batch, horizon = tensordict.batch_size, chunk.shape[-2]
        reward = as_step(get_entry(tensordict, ("next", keys.reward), owner), batch, owner, "('next', reward)")
        terminated = as_step(get_entry(tensordict, ("next", keys.terminated), owner), batch, owner, "('next', terminated)")
        if self.check_inputs:
            self._check_values(tensordict, chunk, reward, tensordict.get(keys.action_is_pad), index)

        if self.bootstrap == "actor":
            smoothing = (torch.randn_like(chunk) * self.policy_noise).clamp(-self.noise_clip, self.noise_clip)
        else:
            done = get_entry(tensordict, ("next", keys.done), owner, "bootstrap='data' reads it to find episode ends")
            done = as_step(done, batch, owner, "('next', done)").bool()
            if self.check_inputs:
                self._check_continuity(tensordict, done)
        with torch.no_grad():
            # One bootstrap distribution per next state, shared by every chunk and head.
            if self.bootstrap == "actor":
                next_probs = self._actor_bootstrap(tensordict, smoothing, horizon)
                loss_valid = valid
            else:
                next_probs, available = self._data_bootstrap(tensordict, chunk, valid, done)
                # a head needs its bootstrap unless its last step terminates
                loss_valid = valid & (terminated.bool() | available)[..., index]
            next_probs = reduce_ensemble(self.support, next_probs, self.target_ensemble)

            # discounts in the reward's own dtype would round gamma (to 0 for an int reward, to
            # 0.898 for bf16 0.9): build the target in floating point, at least float32
            dtype = torch.promote_types(next_probs.dtype, torch.float32)
            reward = reward.to(torch.promote_types(dtype, reward.dtype) if reward.is_floating_point() else dtype)
            reward_j = torch.where(valid, reward[..., index], torch.zeros((), dtype=reward.dtype, device=reward.device))
            powers = torch.arange(horizon + 1, device=chunk.device, dtype=reward.dtype)
            discounts = torch.as_tensor(self.gamma, dtype=reward.dtype, device=chunk.device) ** powers
            shift = (reward_j * discounts[:-1]).cumsum(-1)
            scale = discounts[1:] * (~terminated.bool()[..., index]).to(reward.dtype)
            target = self.support.project(next_probs[..., index, :], shift, scale)
        return target, loss_valid, next_probs

    def qvalue_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """Cross-entropy of every critic head against its projected n-step target."""
        target, valid, next_probs = self.target_distribution(tensordict)
        chunk = tensordict.get(self.tensor_keys.action)
        horizon = chunk.shape[-2]
        logits = self._logits(self._critic_input(tensordict, chunk), self.qvalue_network_params, horizon)
        cross_entropy = self.support.cross_entropy(logits, target)  # [E, *B, T, H]
        loss = weighted_reduce(
            cross_entropy.sum(0), valid, self._maybe_get_priority_weight(tensordict), self.reduction
        )
        with torch.no_grad():
            pred_value = self.support.mean(logits.detach())
            target_value = self.support.probs_mean(target)
            errors = ((pred_value - target_value).abs() * valid).sum(-1) / valid.sum(-1).clamp_min(1)
            count = valid.sum().clamp_min(1)
            metadata = {
                "td_error": errors.max(0).values,
                "pred_value": pred_value,
                "target_value": target_value,
                "next_state_value": self.support.probs_mean(next_probs),
                "value_mean": (pred_value * valid).sum() / (count * pred_value.shape[0]),
                "target_mean": (target_value * valid).sum() / count,
            }
        return loss, metadata

    def return_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        r"""Monte-Carlo regression of every critic head on the data's own return (a warm start).

        Each valid head ``j`` of step ``t`` is fitted, by cross-entropy, to the
        support's two-hot encoding of the discounted return the data itself
        collected from ``t``,

        .. math:: G_t = \sum_{i \ge 0} \gamma^i r_{t+i} \quad (\text{to the episode end}),

        read from the ``return_to_go`` entry (e.g.
        :func:`~torchrl_grrl.data.discounted_return` over the dataset). That is
        the fixed point of the ``bootstrap="data"`` target on the data
        (executing ``a[t..t+j]`` and then following the data gives ``G_t`` for
        every ``j``), reached without waiting for the terminal reward to travel
        back one backup at a time: a warm start for the temporal-difference
        updates of :meth:`qvalue_loss`. No target network is read.

        Returns:
            ``(loss, metadata)`` like :meth:`qvalue_loss` (``pred_value``,
            ``target_value``, ``value_mean``, ``target_mean``).
        """
        owner = type(self).__name__
        keys = self.tensor_keys
        chunk, valid, _ = self._layout(tensordict)
        batch, horizon = tensordict.batch_size, chunk.shape[-2]
        ret = as_step(get_entry(tensordict, keys.return_to_go, owner, "the data's discounted return from each step"),
                      batch, owner, repr(keys.return_to_go))
        if self.check_inputs:
            check_finite(owner, **{repr(keys.return_to_go): ret})
        target_value = ret.unsqueeze(-1).expand(*batch, horizon).to(torch.get_default_dtype())
        target = self.support.two_hot(target_value.clamp(self.support.v_min, self.support.v_max))
        logits = self._logits(self._critic_input(tensordict, chunk), self.qvalue_network_params, horizon)
        cross_entropy = self.support.cross_entropy(logits, target.to(logits))  # [E, *B, T, H]
        loss = weighted_reduce(cross_entropy.sum(0), valid, self._maybe_get_priority_weight(tensordict), self.reduction)
        with torch.no_grad():
            pred_value = self.support.mean(logits.detach())
            count = valid.sum().clamp_min(1)
            metadata = {
                "pred_value": pred_value,
                "target_value": target_value,
                "value_mean": (pred_value * valid).sum() / (count * pred_value.shape[0]),
                "target_mean": (target_value * valid).sum() / count,
            }
        return loss, metadata

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """TD3+BC on the full-chunk head (plain TD3 when ``alpha is None``)."""
        chunk, valid, _ = self._layout(tensordict)
        start = valid[..., 0]
        actor_out = self._actor_chunk(tensordict.select(*self.actor_network.in_keys, strict=False), self.actor_network_params)
        policy_chunk = actor_out.get(self.tensor_keys.action)
        if policy_chunk.shape != chunk.shape:
            raise ValueError(
                f"{type(self).__name__}: the actor wrote a chunk of shape {list(policy_chunk.shape)}, "
                f"the data chunk has shape {list(chunk.shape)}."
            )
        critic_in = self._critic_input(tensordict, policy_chunk)
        # The critic is frozen here; gradients flow only through the actor's chunk.
        params = self.qvalue_network_params.detach()[0]
        with params.to_module(self.qvalue_network, preserve_module_state=False), full_chunk_head_only():
            logits = self.qvalue_network(critic_in).get(self.tensor_keys.value_logits)
        self._check_heads(logits, chunk.shape[-2], last_only=True)
        value = self.support.mean(logits[..., -1, :])  # [*B, T]
        if self.action_scale.dim() and self.action_scale.shape[-1] != chunk.shape[-1]:
            raise ValueError(
                f"{type(self).__name__}: action_scale has {self.action_scale.shape[-1]} entries, the chunk's "
                f"actions {chunk.shape[-1]}."
            )
        squared = ((policy_chunk - chunk) / self.action_scale).pow(2).mean(-1)
        bc = (squared * valid).sum(-1) / valid.sum(-1).clamp_min(1)
        if self.alpha is None:
            lmbd = torch.ones((), device=value.device, dtype=value.dtype)
            loss = -value
        else:
            scale = (value.detach().abs() * start).sum() / start.sum().clamp_min(1)
            lmbd = (self.alpha / scale).clamp(max=self.max_lmbd)
            loss = -lmbd * value + self.bc_coef * bc
        loss = weighted_reduce(loss, start, self._maybe_get_priority_weight(tensordict), self.reduction)
        metadata = {
            "state_action_value_actor": value.detach(),
            "bc_loss": ((bc * start).sum() / start.sum().clamp_min(1)).detach(),
            "lmbd": lmbd.detach(),
        }
        return loss, metadata

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Both terms and their detached diagnostics; the input is not modified."""
        loss_actor, metadata_actor = self.actor_loss(tensordict)
        loss_qvalue, metadata_value = self.qvalue_loss(tensordict)
        td_error = metadata_value.pop("td_error")
        out = TensorDict(
            {
                "loss_actor": loss_actor,
                "loss_qvalue": loss_qvalue,
                **metadata_actor,
                **metadata_value,
            }
        )
        out.set(self.tensor_keys.priority, td_error)
        self._clear_weakrefs(
            tensordict,
            out,
            "actor_network_params",
            "qvalue_network_params",
            "target_actor_network_params",
            "target_qvalue_network_params",
        )
        return out
