"""Chunk executors: receding horizon, open loop, temporal ensembling (paper Sec. 3.3).

A chunking policy predicts ``H`` actions at once; an executor decides which
action the robot receives at every control step, optionally after refining
each new chunk with :class:`~torchrl_grrl.deploy.TrajectoryOptimizer`. GR-RL's
point (Sec. 3.3) is that these system-level tricks make the *executed* actions
differ from the *raw* ones the policy predicted, so training must see both:
every executor records, at every step, the raw chunk, the optimized chunk, the
action sent and the noise that produced the chunk.

Executors are TorchRL policies (``TensorDictModuleBase``) that run one env
step per call, so they work with any env consuming ``"action"``, with batched
envs (``SerialEnv`` / ``ParallelEnv``), unbatched envs and TorchRL collectors.
:class:`ChunkPlanner` is the macro-step alternative: one call per chunk, the
optimized prefix executed by TorchRL's ``MultiAction`` env transform, one
collected transition per decision.
They run under ``torch.no_grad()``. Their state (current plan, executed history, ensemble) lives in the
tensordict, carried from step to step like a recurrent state, and is reset
per batch element by the ``"is_init"`` flag of
:class:`~torchrl.envs.transforms.InitTracker` (which the env must have).

Recorded keys (defaults; remap with :meth:`set_keys`), ``[*B]`` the env batch:

- ``"action"`` ``[*B, A]``: the action sent to the env at this step;
- ``("vla_action", "raw_chunk")`` ``[*B, H, A]``: the policy's raw chunk the
  action came from;
- ``("vla_action", "executed_chunk")`` ``[*B, H, A]``: that chunk after the
  optimizer (the raw chunk without one);
- ``"noise"`` ``[*B, H, A]``: the flow noise ε that produced the raw chunk;
- ``("vla_action", "chunk_step")`` long ``[*B, 1]``: index of ``"action"`` in
  the executed chunk (0 = re-planned at this step);
- ``("vla_action", "history")`` ``[*B, K, A]``: the last ``K`` executed
  actions, this step's included;
- ``("vla_action", "history_length")`` long ``[*B, 1]``: how many of them are
  valid (belong to the current episode).

For receding horizon, ``executed_chunk[chunk_step] == action``; rows with
``chunk_step == 0`` are the decision points (one per chunk, where the noise
was drawn). For temporal ensembling the policy re-plans at every step
(``chunk_step`` is always 0) and ``action`` is the ensemble of the overlapping
executed chunks. The policy's own output key ``("vla_action","chunk")`` is not
written back: the raw chunk lives at ``raw_chunk`` so that it cannot be
mistaken for the executed one.

Noise: if the policy writes ``"noise"`` itself (e.g. a noise predictor in
front of a frozen flow policy) that noise is recorded; if it only reads it
(e.g. :class:`~torchrl.modules.FlowMatchingPolicy`, which would otherwise
sample it internally and not report it), the executor draws ``ε ~ N(0, I)``
and passes it in.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torch import Tensor

from torchrl.modules.tensordict_module.actors import MultiStepActorWrapper
from torchrl_grrl.deploy.trajopt import TrajectoryOptimizer

__all__ = [
    "ChunkExecutorBase",
    "ChunkPlanner",
    "RecedingHorizonExecutor",
    "OpenLoopExecutor",
    "TemporalEnsembleExecutor",
]

_PACKED = ("_chunk_executor", "plan")
_PACKED_ACTION = ("_chunk_executor", "action")


class ChunkExecutorBase(TensorDictModuleBase):
    """Shared planning (policy -> noise -> optimizer) and history bookkeeping.

    Args:
        policy (TensorDictModuleBase): reads observation keys (and optionally
            ``"noise"`` ``[*B, H, A]``), writes the chunk ``[*B, H, A]`` at
            ``tensor_keys.chunk`` (default ``("vla_action", "chunk")``).

    Keyword Args:
        horizon (int): chunk length ``H``.
        action_dim (int): action size ``A``.
        optimizer (TrajectoryOptimizer, optional): refines every new chunk
            against the executed history. Defaults to none (executed = raw).
        history_length (int, optional): executed actions kept in the state
            (``K``). Defaults to ``optimizer.history_length`` (0 without one).
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read and written by the executors.

        Attributes:
            chunk (NestedKey): the policy's chunk output ``[*B, H, A]``.
                Defaults to ``("vla_action", "chunk")``.
            noise (NestedKey): the noise that produced the chunk ``[*B, H, A]``.
                Defaults to ``"noise"``.
            action (NestedKey): the env action ``[*B, A]``. Defaults to ``"action"``.
            raw_chunk (NestedKey): recorded raw chunk. Defaults to
                ``("vla_action", "raw_chunk")``.
            executed_chunk (NestedKey): recorded optimized chunk. Defaults to
                ``("vla_action", "executed_chunk")``.
            chunk_step (NestedKey): index of the action in the executed chunk,
                long ``[*B, 1]``. Defaults to ``("vla_action", "chunk_step")``.
            history (NestedKey): last executed actions ``[*B, K, A]``.
                Defaults to ``("vla_action", "history")``.
            history_length (NestedKey): valid history entries, long ``[*B, 1]``.
                Defaults to ``("vla_action", "history_length")``.
            is_init (NestedKey): reset flag from ``InitTracker``. Defaults to ``"is_init"``.
            ensemble_sum (NestedKey): temporal ensembling's weighted sum of the
                predictions for the next ``H`` steps ``[*B, H, A]``.
                Defaults to ``("vla_action", "ensemble_sum")``.
            ensemble_weight (NestedKey): their total weight ``[*B, H, 1]``.
                Defaults to ``("vla_action", "ensemble_weight")``.
            execute (NestedKey): :class:`ChunkPlanner`'s executed prefix
                ``[*B, h, A]``, the env action of a ``MultiAction`` env.
                Defaults to ``("vla_action", "execute")``.
        """

        chunk: NestedKey = ("vla_action", "chunk")
        noise: NestedKey = "noise"
        action: NestedKey = "action"
        raw_chunk: NestedKey = ("vla_action", "raw_chunk")
        executed_chunk: NestedKey = ("vla_action", "executed_chunk")
        chunk_step: NestedKey = ("vla_action", "chunk_step")
        history: NestedKey = ("vla_action", "history")
        history_length: NestedKey = ("vla_action", "history_length")
        is_init: NestedKey = "is_init"
        ensemble_sum: NestedKey = ("vla_action", "ensemble_sum")
        ensemble_weight: NestedKey = ("vla_action", "ensemble_weight")
        execute: NestedKey = ("vla_action", "execute")

    default_keys = _AcceptedKeys

    def __init__(
        self,
        policy: TensorDictModuleBase,
        *,
        horizon: int,
        action_dim: int,
        optimizer: TrajectoryOptimizer | None = None,
        history_length: int | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(policy, TensorDictModuleBase):
            raise TypeError(f"policy must be a TensorDictModuleBase, got {type(policy).__name__}.")
        if not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon must be a positive int, got {horizon!r}.")
        if not isinstance(action_dim, int) or action_dim < 1:
            raise ValueError(f"action_dim must be a positive int, got {action_dim!r}.")
        if optimizer is not None:
            if not isinstance(optimizer, TrajectoryOptimizer):
                raise TypeError("optimizer must be a TrajectoryOptimizer.")
            if (optimizer.horizon, optimizer.action_dim) != (horizon, action_dim):
                raise ValueError(
                    f"optimizer is built for (horizon, action_dim)=({optimizer.horizon}, "
                    f"{optimizer.action_dim}), the executor for ({horizon}, {action_dim})."
                )
        need = optimizer.history_length if optimizer is not None else 0
        if history_length is None:
            history_length = need
        if history_length < need:
            raise ValueError(
                f"history_length={history_length} is shorter than the optimizer needs ({need})."
            )
        self.policy = policy
        self.optimizer = optimizer
        self.horizon = horizon
        self.action_dim = action_dim
        self.history_length = int(history_length)
        self._tensor_keys = self._AcceptedKeys()

    # ------------------------------------------------------------------ keys
    @property
    def tensor_keys(self) -> _AcceptedKeys:
        return self._tensor_keys

    def set_keys(self, **kwargs) -> "ChunkExecutorBase":
        """Remap keys, e.g. ``set_keys(raw_chunk=("policy", "chunk"))``."""
        for name, key in kwargs.items():
            if not hasattr(self._tensor_keys, name):
                raise ValueError(
                    f"{name!r} is not a key of {type(self).__name__}; valid: "
                    f"{list(self._AcceptedKeys.__dataclass_fields__)}."
                )
            setattr(self._tensor_keys, name, unravel_key(key))
        return self

    @property
    def _policy_writes_noise(self) -> bool:
        return self.tensor_keys.noise in [unravel_key(k) for k in self.policy.out_keys]

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = [k for k in self.policy.in_keys if unravel_key(k) != self.tensor_keys.noise]
        return keys + [self.tensor_keys.is_init]

    @property
    def out_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        return [k.action, k.raw_chunk, k.executed_chunk, k.noise, k.chunk_step,
                k.history, k.history_length]

    # -------------------------------------------------------------- planning
    def _check_noise_source(self) -> None:
        k = self.tensor_keys
        in_keys = [unravel_key(key) for key in self.policy.in_keys]
        if not self._policy_writes_noise and k.noise not in in_keys:
            raise ValueError(
                f"the policy neither reads nor writes the noise key {k.noise!r} "
                f"(in_keys={self.policy.in_keys}, out_keys={self.policy.out_keys}); "
                "the executor must record the noise that produced each chunk "
                "(remap it with set_keys(noise=...))."
            )

    def plan(self, td: TensorDictBase) -> tuple[Tensor, Tensor, Tensor]:
        """Run the policy on ``td`` (batch ``[*b]``) and optimize its chunk.

        Reads the history from ``td`` (missing = none). Returns ``(raw,
        executed, noise)``, each ``[*b, H, A]``. ``td`` is not modified.
        """
        self._check_noise_source()
        k, H, A = self.tensor_keys, self.horizon, self.action_dim
        sub = td.select(*self.policy.in_keys, strict=False).copy()
        if not self._policy_writes_noise:
            ref = next(iter(sub.values(True, True)), None)
            device = td.device if td.device is not None else (ref.device if ref is not None else None)
            dtype = ref.dtype if ref is not None and ref.is_floating_point() else torch.get_default_dtype()
            sub.set(k.noise, torch.randn(*td.batch_size, H, A, device=device, dtype=dtype))
        out = self.policy(sub)
        raw = out.get(k.chunk, None)
        if raw is None:
            raise KeyError(f"the policy did not write the chunk key {k.chunk!r}.")
        noise = out.get(k.noise)
        for name, value in (("chunk", raw), ("noise", noise)):
            if tuple(value.shape) != (*td.batch_size, H, A):
                raise ValueError(
                    f"the policy's {name} has shape {tuple(value.shape)}, expected "
                    f"[*B, H, A]={(*td.batch_size, H, A)}."
                )
        executed = raw
        if self.optimizer is not None:
            hist = td.get(k.history, None) if self.history_length else None
            hist_len = td.get(k.history_length, None) if hist is not None else None
            executed = self.optimizer(raw, hist, hist_len).to(raw.dtype)
        return raw, executed, noise

    # --------------------------------------------------------------- state
    def _is_init(self, td: TensorDictBase) -> Tensor:
        is_init = td.get(self.tensor_keys.is_init, None)
        if is_init is None:
            raise KeyError(
                f"{type(self).__name__} needs the reset flag {self.tensor_keys.is_init!r}: "
                "append torchrl.envs.InitTracker() to the env."
            )
        return is_init.reshape(td.batch_size)

    def _reset_history(self, td: TensorDictBase, is_init: Tensor, like: Tensor | None) -> None:
        """Start an empty history where ``is_init`` (and where none exists yet)."""
        k, K, A = self.tensor_keys, self.history_length, self.action_dim
        hist_len = td.get(k.history_length, None)
        if hist_len is None:
            if not is_init.all():
                raise RuntimeError(
                    f"{type(self).__name__}: the executor state {k.history_length!r} is "
                    "missing but not every env is at a reset (is_init); the tensordict "
                    "must carry the executor's outputs from step to step."
                )
            device = is_init.device
            dtype = like.dtype if like is not None else torch.get_default_dtype()
            td.set(k.history, torch.zeros(*td.batch_size, K, A, device=device, dtype=dtype))
            td.set(k.history_length, torch.zeros(*td.batch_size, 1, dtype=torch.long, device=device))
        else:
            td.set(k.history_length, hist_len.masked_fill(is_init.unsqueeze(-1), 0))

    def _push_history(self, td: TensorDictBase, action: Tensor) -> None:
        """Append executed actions ``[*B, A]`` (one step) or ``[*B, n, A]``."""
        k, K = self.tensor_keys, self.history_length
        hist, hist_len = td.get(k.history), td.get(k.history_length)
        actions = action.unsqueeze(-2) if action.ndim == hist.ndim - 1 else action
        if K:
            hist = torch.cat((hist, actions.to(hist.dtype)), -2)[..., -K:, :]
        td.set(k.history, hist)
        td.set(k.history_length, (hist_len + actions.shape[-2]).clamp_max(K))

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        # executors act, they are not trained through: without no_grad the
        # carried plan would chain autograd graphs across env steps
        if tensordict.batch_dims == 0:
            # unbatched env: run batched on [1] (MultiStepActorWrapper fails on
            # an empty batch size) and write the results back
            work = tensordict.unsqueeze(0).copy()
            out = self._step(work).squeeze(0)
            for key in self.out_keys + self._state_keys():
                if out.get(key, None) is not None:
                    tensordict.set(key, out.get(key))
            return tensordict
        return self._step(tensordict)

    def _state_keys(self) -> list[NestedKey]:
        return []

    def _step(self, td: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError


class _PackedPlanner(TensorDictModuleBase):
    """The actor seen by ``MultiStepActorWrapper``: one packed plan tensor.

    ``MultiStepActorWrapper`` refreshes only its cache entry on a partial
    re-plan, so the executed chunk, the raw chunk and the noise travel as one
    tensor ``[*b, H, 3A]`` and are unpacked by the executor.
    """

    def __init__(self, executor: "RecedingHorizonExecutor"):
        super().__init__()
        # a plain attribute would register the executor as a submodule (a cycle)
        self.__dict__["_executor"] = executor
        self.in_keys = list(executor.in_keys)
        self.out_keys = [_PACKED]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        raw, executed, noise = self._executor.plan(td)
        td.set(_PACKED, torch.cat((executed, raw, noise.to(raw.dtype)), -1))
        return td


class RecedingHorizonExecutor(ChunkExecutorBase):
    """Execute the first ``execute_steps`` actions of each chunk, then re-plan.

    Dispatching reuses :class:`~torchrl.modules.MultiStepActorWrapper` (with
    ``replan_interval=execute_steps``); this class adds what it lacks for
    GR-RL: unbatched envs, the optimizer with the executed history, and
    recording of the raw chunk and noise alongside the executed plan, all
    refreshed together when only some envs re-plan. See the module docstring
    for the recorded keys.

    Args:
        policy (TensorDictModuleBase): chunk policy (see :class:`ChunkExecutorBase`).

    Keyword Args:
        horizon (int): chunk length ``H``.
        action_dim (int): action size ``A``.
        execute_steps (int): actions executed per chunk, ``1 <= h <= H``.
        optimizer (TrajectoryOptimizer, optional): chunk refinement.
        history_length (int, optional): executed actions kept (``K``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_grrl.deploy import RecedingHorizonExecutor, TrajectoryOptimizer
        >>> H, A = 8, 2
        >>> net = lambda obs, noise: obs[..., None, :A] + 0.1 * noise
        >>> policy = TensorDictModule(net, in_keys=["observation", "noise"],
        ...                           out_keys=[("vla_action", "chunk")])
        >>> executor = RecedingHorizonExecutor(
        ...     policy, horizon=H, action_dim=A, execute_steps=4,
        ...     optimizer=TrajectoryOptimizer(H, A, jerk_weight=10.0, low=-1.0, high=1.0))
        >>> td = TensorDict(observation=torch.zeros(3, 4),
        ...                 is_init=torch.ones(3, 1, dtype=torch.bool), batch_size=[3])
        >>> td = executor(td)
        >>> td["action"].shape, td["vla_action", "raw_chunk"].shape, td["noise"].shape
        (torch.Size([3, 2]), torch.Size([3, 8, 2]), torch.Size([3, 8, 2]))
        >>> td["vla_action", "chunk_step"].flatten().tolist()
        [0, 0, 0]
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        *,
        horizon: int,
        action_dim: int,
        execute_steps: int,
        optimizer: TrajectoryOptimizer | None = None,
        history_length: int | None = None,
    ) -> None:
        super().__init__(
            policy, horizon=horizon, action_dim=action_dim, optimizer=optimizer,
            history_length=history_length,
        )
        if not isinstance(execute_steps, int) or not 1 <= execute_steps <= horizon:
            raise ValueError(f"execute_steps must be an int in [1, horizon={horizon}], got {execute_steps!r}.")
        self.execute_steps = execute_steps
        self._wrapper = None

    def _get_wrapper(self) -> MultiStepActorWrapper:
        if self._wrapper is None:
            self._wrapper = MultiStepActorWrapper(
                _PackedPlanner(self),
                n_steps=self.horizon,
                chunk_keys=[_PACKED],
                action_keys=[_PACKED_ACTION],
                init_key=self.tensor_keys.is_init,
                replan_interval=self.execute_steps,
            )
        return self._wrapper

    def set_keys(self, **kwargs) -> "RecedingHorizonExecutor":
        super().set_keys(**kwargs)
        self._wrapper = None  # its planner's in_keys / init key may have changed
        return self

    @property
    def _counter_key(self) -> NestedKey:
        return self._get_wrapper().counter_key

    def _state_keys(self) -> list[NestedKey]:
        return [self._counter_key]

    @property
    def out_keys(self) -> list[NestedKey]:
        return super().out_keys + [self._counter_key]

    def _step(self, td: TensorDictBase) -> TensorDictBase:
        k, A = self.tensor_keys, self.action_dim
        wrapper = self._get_wrapper()
        is_init = self._is_init(td)
        raw = td.get(k.raw_chunk, None)
        self._reset_history(td, is_init, raw)
        if raw is not None:
            td.set(_PACKED, torch.cat(
                (td.get(k.executed_chunk), raw, td.get(k.noise).to(raw.dtype)), -1
            ))
        elif not is_init.all():
            raise RuntimeError(
                f"{type(self).__name__}: no current plan at {k.raw_chunk!r} but not every "
                "env is at a reset; the tensordict must carry the executor's outputs."
            )
        if raw is None and td.batch_dims > 1:
            # the wrapper plans on td[is_init], flattened to [prod(B)], and with no
            # cache to scatter into writes that flat plan back into the [*B] td
            # (a shape error); every env is at a reset, so plan on a flat view
            td.update(wrapper(td.reshape(-1)).reshape(td.batch_size))
        else:
            wrapper(td)
        plan = td.get(_PACKED)
        action = td.get(_PACKED_ACTION)[..., :A]
        td.set(k.executed_chunk, plan[..., :A])
        td.set(k.raw_chunk, plan[..., A:2 * A])
        td.set(k.noise, plan[..., 2 * A:])
        td.set(k.action, action)
        td.set(k.chunk_step, (td.get(wrapper.counter_key) - 1).long())
        td.exclude(_PACKED[0], inplace=True)
        self._push_history(td, action)
        return td


class OpenLoopExecutor(RecedingHorizonExecutor):
    """Execute whole chunks (``execute_steps = horizon``), then re-plan.

    Args:
        policy (TensorDictModuleBase): chunk policy (see :class:`ChunkExecutorBase`).

    Keyword Args:
        horizon (int): chunk length ``H``.
        action_dim (int): action size ``A``.
        optimizer (TrajectoryOptimizer, optional): chunk refinement.
        history_length (int, optional): executed actions kept (``K``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_grrl.deploy import OpenLoopExecutor
        >>> policy = TensorDictModule(lambda o, n: n, in_keys=["observation", "noise"],
        ...                           out_keys=[("vla_action", "chunk")])
        >>> executor = OpenLoopExecutor(policy, horizon=4, action_dim=2)
        >>> td = TensorDict(observation=torch.zeros(4),
        ...                 is_init=torch.ones(1, dtype=torch.bool), batch_size=[])
        >>> bool((executor(td)["action"] == td["noise"][0]).all())
        True
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        *,
        horizon: int,
        action_dim: int,
        optimizer: TrajectoryOptimizer | None = None,
        history_length: int | None = None,
    ) -> None:
        super().__init__(
            policy, horizon=horizon, action_dim=action_dim, execute_steps=horizon,
            optimizer=optimizer, history_length=history_length,
        )


class TemporalEnsembleExecutor(ChunkExecutorBase):
    """ACT-style temporal ensembling (Zhao et al. 2023) over overlapping chunks.

    The policy re-plans at every step; the action for step ``t`` averages the
    predictions for ``t`` of every chunk planned at ``t - j`` (``0 <= j < H``)
    with weights ``exp(-m · i)``, ``i`` counting from the *oldest* prediction
    (ACT's convention; ``m > 0`` favours older chunks, ``m = 0`` is uniform,
    ``m < 0`` favours newer ones). Since ``i = (oldest age) - j`` the
    normalised weights equal ``exp(m · j) / Σ exp(m · j')``, so the executor
    keeps only the running weighted sum and weight of the predictions for the
    next ``H`` steps (``ensemble_sum`` ``[*B, H, A]``, ``ensemble_weight``
    ``[*B, H, 1]``): each step they shift by one and scale by ``exp(m)``, and
    the new chunk is added with weight 1. With an optimizer each new chunk is
    refined against the executed history before it enters the ensemble; the
    ensembled action then satisfies the box bounds (a convex combination of
    feasible points) but the joint-continuity bounds only hold for each chunk
    at its own planning step.

    Args:
        policy (TensorDictModuleBase): chunk policy (see :class:`ChunkExecutorBase`).

    Keyword Args:
        horizon (int): chunk length ``H``.
        action_dim (int): action size ``A``.
        decay (float): ACT's ``m``. Defaults to ``0.01`` (ACT's value).
        optimizer (TrajectoryOptimizer, optional): chunk refinement.
        history_length (int, optional): executed actions kept (``K``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_grrl.deploy import TemporalEnsembleExecutor
        >>> policy = TensorDictModule(lambda o, n: o[..., None, :2].expand(-1, 4, 2) + 0 * n,
        ...     in_keys=["observation", "noise"], out_keys=[("vla_action", "chunk")])
        >>> executor = TemporalEnsembleExecutor(policy, horizon=4, action_dim=2, decay=0.0)
        >>> td = TensorDict(observation=torch.ones(3, 2), is_init=torch.ones(3, 1, dtype=torch.bool),
        ...                 batch_size=[3])
        >>> td = executor(td)
        >>> td["action"].tolist()[0]
        [1.0, 1.0]
        >>> td["observation"] = torch.full((3, 2), 3.0); td["is_init"] = torch.zeros(3, 1, dtype=torch.bool)
        >>> executor(td)["action"].tolist()[0]  # uniform average of the two chunks' predictions
        [2.0, 2.0]
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        *,
        horizon: int,
        action_dim: int,
        decay: float = 0.01,
        optimizer: TrajectoryOptimizer | None = None,
        history_length: int | None = None,
    ) -> None:
        super().__init__(
            policy, horizon=horizon, action_dim=action_dim, optimizer=optimizer,
            history_length=history_length,
        )
        if not math.isfinite(decay):
            raise ValueError(f"decay must be finite, got {decay}.")
        if abs(decay) * (horizon - 1) > 80:
            raise ValueError(
                f"|decay| * (horizon - 1) = {abs(decay) * (horizon - 1):.3g} would overflow the weights."
            )
        self.decay = float(decay)

    def _state_keys(self) -> list[NestedKey]:
        return [self.tensor_keys.ensemble_sum, self.tensor_keys.ensemble_weight]

    @property
    def out_keys(self) -> list[NestedKey]:
        return super().out_keys + self._state_keys()

    def _step(self, td: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        is_init = self._is_init(td)
        total, weight = td.get(k.ensemble_sum, None), td.get(k.ensemble_weight, None)
        if total is None and not is_init.all():
            raise RuntimeError(
                f"{type(self).__name__}: no ensemble state at {k.ensemble_sum!r} but not every "
                "env is at a reset; the tensordict must carry the executor's outputs."
            )
        self._reset_history(td, is_init, total)
        raw, executed, noise = self.plan(td)
        if total is None:
            total = torch.zeros_like(executed)
            weight = executed.new_zeros(*executed.shape[:-1], 1)
        keep = (~is_init).reshape(*is_init.shape, 1, 1)
        scale = math.exp(self.decay)

        def shift(v):  # predictions for t+1.. become those for t..
            v = torch.where(keep, v, torch.zeros_like(v)) * scale
            return torch.cat((v[..., 1:, :], torch.zeros_like(v[..., :1, :])), -2)

        total = shift(total.to(executed.dtype)) + executed
        weight = shift(weight.to(executed.dtype)) + 1.0
        action = total[..., 0, :] / weight[..., 0, :]
        td.set(k.ensemble_sum, total)
        td.set(k.ensemble_weight, weight)
        td.set(k.raw_chunk, raw)
        td.set(k.executed_chunk, executed)
        td.set(k.noise, noise)
        td.set(k.action, action)
        td.set(k.chunk_step, torch.zeros(*td.batch_size, 1, dtype=torch.long, device=action.device))
        self._push_history(td, action)
        return td


class ChunkPlanner(ChunkExecutorBase):
    """One decision per macro step, for an env wrapped in ``MultiAction``.

    Where the per-step executors above dispatch one action per env step,
    this module plans once and hands the first ``execute_steps`` optimized
    actions to :class:`~torchrl.envs.transforms.MultiAction`, which executes
    them in the base env inside a single ``env.step`` (stopping at a done).
    Each collected transition is then one chunk decision -- the transition of
    the noise-space MDP that latent steering learns on (Wagenmaker et al.
    2025) -- and carries the raw chunk, the executed chunk, its executed
    prefix and the noise. Receding horizon with ``h = execute_steps``; open
    loop with ``h = H``.

    Build the env with the prefix key as its chunk key, and ``InitTracker``
    after ``MultiAction`` so that it marks macro steps::

        env = TransformedEnv(base_env, Compose(
            MultiAction(action_key="action", chunk_key=("vla_action", "execute")),
            InitTracker()))

    Recorded keys: those of the module docstring except ``"action"`` and
    ``chunk_step``, plus ``("vla_action", "execute")`` ``[*B, h, A]``. The
    history assumes the whole prefix was executed; when ``MultiAction`` stops
    early at a done the next step is a reset, which clears it.

    Args:
        policy (TensorDictModuleBase): chunk policy (see :class:`ChunkExecutorBase`).

    Keyword Args:
        horizon (int): chunk length ``H``.
        action_dim (int): action size ``A``.
        execute_steps (int): actions executed per decision, ``1 <= h <= H``.
        optimizer (TrajectoryOptimizer, optional): chunk refinement.
        history_length (int, optional): executed actions kept (``K``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_grrl.deploy import ChunkPlanner
        >>> policy = TensorDictModule(lambda o, n: 0.1 * n, in_keys=["observation", "noise"],
        ...                           out_keys=[("vla_action", "chunk")])
        >>> planner = ChunkPlanner(policy, horizon=8, action_dim=2, execute_steps=3)
        >>> td = planner(TensorDict(observation=torch.zeros(4, 5),
        ...                         is_init=torch.ones(4, 1, dtype=torch.bool), batch_size=[4]))
        >>> td["vla_action", "execute"].shape, td["noise"].shape
        (torch.Size([4, 3, 2]), torch.Size([4, 8, 2]))
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        *,
        horizon: int,
        action_dim: int,
        execute_steps: int,
        optimizer: TrajectoryOptimizer | None = None,
        history_length: int | None = None,
    ) -> None:
        super().__init__(
            policy, horizon=horizon, action_dim=action_dim, optimizer=optimizer,
            history_length=history_length,
        )
        if not isinstance(execute_steps, int) or not 1 <= execute_steps <= horizon:
            raise ValueError(f"execute_steps must be an int in [1, horizon={horizon}], got {execute_steps!r}.")
        self.execute_steps = execute_steps

    @property
    def out_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        return [k.execute, k.raw_chunk, k.executed_chunk, k.noise, k.history, k.history_length]

    def _step(self, td: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        is_init = self._is_init(td)
        self._reset_history(td, is_init, td.get(k.raw_chunk, None))
        raw, executed, noise = self.plan(td)
        prefix = executed[..., : self.execute_steps, :]
        td.set(k.raw_chunk, raw)
        td.set(k.executed_chunk, executed)
        td.set(k.noise, noise)
        td.set(k.execute, prefix)
        self._push_history(td, prefix)
        return td
