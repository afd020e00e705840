"""TensorDict wrappers of the GR-RL models (keys in, keys out).

The backbone is its own module: it writes its cache under ``"backbone"``
(``keys``, ``values``, ``mask``) and every expert reads that cache, so

* ``TensorDictSequential(backbone, expert)`` is a self-contained network for a
  loss (it reads only observation keys, plus the expert's own inputs), and
* a caller can run the backbone once and feed several experts.

Default keys follow the TorchRL VLA schema (:mod:`torchrl.data.vla`) and the
project's loss contracts (each expert also reads the cache):

* :class:`BackboneModule`: ``("observation", "image", <camera>)`` uint8
  ``[*B, 3, H, W]``, ``("observation", "state")``, ``"language_instruction"``
  -> ``("backbone", "keys" | "values" | "mask")``.
* :class:`ExpertModule`: one class for every expert -- the cache plus the expert's own
  inputs -> its output (the table in its docstring: chunk sampler, velocity, chunk critic,
  chunk actor, noise predictor, noise critic).

The backbone is pluggable at this level: any module that writes the three
cache entries (``[*B, L, N, d_model]`` keys and values of ``L =
config.num_kv_layers`` layers, ``[*B, N]`` bool mask) feeds the experts.

Remap keys with ``set_keys`` *before* composing modules into a
:class:`~tensordict.nn.TensorDictSequential` (which reads ``in_keys`` once).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import is_non_tensor, NestedKey, unravel_key

from torchrl_grrl.modules.backbone import BackboneContext, ObservationBackbone
from torchrl_grrl.modules.tokenizer import WordTokenizer

__all__ = ["BackboneModule", "ExpertModule"]


def _require(tensordict: TensorDictBase, key: NestedKey, owner: str, hint: str = ""):
    value = tensordict.get(key, default=None)
    if value is None:
        present = sorted(str(k) for k in tensordict.keys(include_nested=True, leaves_only=True))
        raise KeyError(f"{owner}: the input has no entry {key!r}{'; ' + hint if hint else ''}. Present entries: {present}.")
    return value


class _KeyedModule(TensorDictModuleBase):
    """Shared ``_AcceptedKeys`` / ``set_keys`` plumbing."""

    _AcceptedKeys: type
    tensor_keys: object

    def _init_keys(self) -> None:
        self.tensor_keys = self._AcceptedKeys()
        self._update_io()

    def set_keys(self, **kwargs: NestedKey) -> _KeyedModule:
        """Remap keys by field name of ``_AcceptedKeys``; unknown names raise."""
        names = {f.name for f in dataclasses.fields(self._AcceptedKeys)}
        unknown = sorted(set(kwargs) - names)
        if unknown:
            raise ValueError(f"{type(self).__name__}.set_keys: unknown keys {unknown}; accepted: {sorted(names)}.")
        self.tensor_keys = dataclasses.replace(self.tensor_keys, **{k: unravel_key(v) for k, v in kwargs.items()})
        self._update_io()
        return self

    def _update_io(self) -> None:
        raise NotImplementedError


@dataclass
class _ContextKeys:
    """Keys of the backbone cache, shared by the backbone (writes) and the experts (read).

    Attributes:
        context_keys (NestedKey): ``[*B, L, N, D]`` keys of the latter-half layers.
        context_values (NestedKey): ``[*B, L, N, D]`` their values.
        context_mask (NestedKey): ``[*B, N]`` bool token validity.
    """

    context_keys: NestedKey = ("backbone", "keys")
    context_values: NestedKey = ("backbone", "values")
    context_mask: NestedKey = ("backbone", "mask")


class BackboneModule(_KeyedModule):
    """Reads cameras, state and instruction; writes the backbone cache.

    Args:
        backbone (ObservationBackbone): the tensor-only backbone.
        tokenizer (WordTokenizer): turns ``language_instruction`` strings into ids
            (inside the module, so every network reads plain VLA observations).

    Examples:
        >>> import torch
        >>> from tensordict import NonTensorStack, TensorDict
        >>> from torchrl_grrl.modules import GRRLConfig
        >>> cfg = GRRLConfig(state_dim=4, action_dim=2, cameras=("front",), image_size=(32, 32), d_model=32)
        >>> tok = WordTokenizer.build(["pick it", "place it"])
        >>> module = BackboneModule(ObservationBackbone(cfg, len(tok)), tok)
        >>> td = TensorDict({"observation": {"state": torch.zeros(2, 4),
        ...                                  "image": {"front": torch.zeros(2, 3, 32, 32, dtype=torch.uint8)}},
        ...                  "language_instruction": NonTensorStack("pick it", "place it")}, batch_size=[2])
        >>> module(td)["backbone", "keys"].shape
        torch.Size([2, 2, 33, 32])
    """

    @dataclass
    class _AcceptedKeys(_ContextKeys):
        """Attributes:
        image (NestedKey): root of the camera images; camera ``c`` is at ``(*image, c)``.
            Defaults to ``("observation", "image")``.
        state (NestedKey): proprioceptive state. Defaults to ``("observation", "state")``.
        instruction (NestedKey): instruction strings. Defaults to ``"language_instruction"``.
        """

        image: NestedKey = ("observation", "image")
        state: NestedKey = ("observation", "state")
        instruction: NestedKey = "language_instruction"

    def __init__(self, backbone: ObservationBackbone, tokenizer: WordTokenizer) -> None:
        super().__init__()
        if backbone.config.max_instruction_len and tokenizer.max_len != backbone.config.max_instruction_len:
            raise ValueError(
                f"BackboneModule: tokenizer.max_len={tokenizer.max_len} but the backbone expects "
                f"max_instruction_len={backbone.config.max_instruction_len}."
            )
        if backbone.config.max_instruction_len and len(tokenizer) != backbone.vocab_size:
            raise ValueError(f"BackboneModule: the tokenizer has {len(tokenizer)} ids, the backbone embeds {backbone.vocab_size}.")
        self.backbone = backbone
        self.tokenizer = tokenizer
        self._init_keys()

    def _update_io(self) -> None:
        k = self.tensor_keys
        cfg = self.backbone.config
        image = (k.image,) if isinstance(k.image, str) else tuple(k.image)
        self.camera_keys = [unravel_key((*image, cam)) for cam in cfg.cameras]
        self.in_keys = [*self.camera_keys, k.state] + ([k.instruction] if cfg.max_instruction_len else [])
        self.out_keys = [k.context_keys, k.context_values, k.context_mask]

    def _tokens(self, tensordict: TensorDictBase, batch: torch.Size, device) -> torch.Tensor:
        value = _require(tensordict, self.tensor_keys.instruction, type(self).__name__)
        if isinstance(value, torch.Tensor) and not is_non_tensor(value):
            raise TypeError(
                f"BackboneModule: {self.tensor_keys.instruction!r} must hold instruction strings, got a tensor."
            )
        data = value.tolist() if hasattr(value, "tolist") else value
        tokens = self.tokenizer.encode(data, device=device)
        if tokens.ndim == 1:  # one instruction for the whole batch
            return tokens.expand(*batch, -1)
        if tokens.shape[:-1] != batch:
            raise ValueError(
                f"BackboneModule: the instructions at {self.tensor_keys.instruction!r} have batch shape "
                f"{list(tokens.shape[:-1])}, the state has {list(batch)}."
            )
        return tokens

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        owner = type(self).__name__
        cfg = self.backbone.config
        state = _require(tensordict, self.tensor_keys.state, owner)
        images = [_require(tensordict, key, owner, f"the config lists cameras {cfg.cameras}") for key in self.camera_keys]
        batch = state.shape[:-1]
        tokens = self._tokens(tensordict, batch, state.device) if cfg.max_instruction_len else None
        context = self.backbone(images, state, tokens)
        k = self.tensor_keys
        tensordict.set(k.context_keys, context.keys)
        tensordict.set(k.context_values, context.values)
        tensordict.set(k.context_mask, context.mask)
        return tensordict


class ExpertModule(TensorDictModuleBase):
    """An expert of the mixture: reads the backbone cache and its own inputs, writes its one output.

    ``forward`` calls ``expert(context, *inputs)`` with the
    :class:`~torchrl_grrl.modules.backbone.BackboneContext` read from the cache keys and the entries
    named by ``inputs`` (in order; an ``optional`` one is passed as ``None`` when missing), and writes
    the result at the ``output`` key. Every key has a name (``context_keys``, ``context_values``,
    ``context_mask``, the names of ``inputs`` and of ``output``) that :meth:`set_keys` remaps.
    :class:`~torchrl_grrl.modules.GRRLModel` builds one per expert (``critic_module()``,
    ``flow_policy_module()``, ...):

    ===================  ==========================================  ===============================
    expert               inputs                                      output
    ===================  ==========================================  ===============================
    ChunkFlowSampler     ``noise`` (optional: ``N(0, I)``)           ``action``: ``("vla_action", "chunk")``
    FlowActionExpert     ``noisy_chunk``, ``time`` (``("flow", *)``)  ``velocity``: ``("flow", "velocity")``
    ChunkCritic          ``action``: ``("vla_action", "chunk")``     ``value_logits``: ``"state_action_value_logits"``
    ChunkActor           --                                          ``action``: ``("vla_action", "chunk")``
    NoisePredictor       --                                          ``noise``: ``"noise"``
    NoiseCritic          ``noise``: ``"noise"``                      ``value_logits``: ``"noise_value_logits"``
    ===================  ==========================================  ===============================

    Args:
        expert (nn.Module): the tensor-only expert, called as ``expert(context, *inputs)``.

    Keyword Args:
        inputs (dict): name -> key of the expert's own inputs, in call order.
        output (tuple): ``(name, key)`` of the output.
        optional (sequence of str): input names that may be missing (passed as ``None``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_grrl.modules import GRRLConfig, GRRLModel, WordTokenizer
        >>> cfg = GRRLConfig(state_dim=4, action_dim=2, chunk_len=3, d_model=32, max_instruction_len=0, num_atoms=11)
        >>> model = GRRLModel(cfg, WordTokenizer([], max_len=0))
        >>> td = model.backbone_module()(TensorDict({"observation": {"state": torch.zeros(5, 4)}}, [5]))
        >>> td["vla_action", "chunk"] = torch.zeros(5, 3, 2)
        >>> critic = ExpertModule(model.critics[0], inputs={"action": ("vla_action", "chunk")},
        ...                       output=("value_logits", "state_action_value_logits"))
        >>> critic(td)["state_action_value_logits"].shape
        torch.Size([5, 3, 11])
    """

    def __init__(self, expert: torch.nn.Module, *, inputs: dict[str, NestedKey] | None = None,
                 output: tuple[str, NestedKey], optional=()) -> None:
        super().__init__()
        self.expert = expert
        inputs = dict(inputs or {})
        self._input_names = list(inputs)
        self._output_name = output[0]
        self._optional = set(optional)
        unknown = sorted(self._optional - set(inputs))
        if unknown:
            raise ValueError(f"ExpertModule: optional inputs {unknown} are not among the inputs {list(inputs)}.")
        context = {f.name: f.default for f in dataclasses.fields(_ContextKeys)}
        self._keys = {**context, **{k: unravel_key(v) for k, v in inputs.items()}, output[0]: unravel_key(output[1])}
        self._update_io()

    @property
    def owner(self) -> str:
        return f"ExpertModule({type(self.expert).__name__})"

    def set_keys(self, **kwargs: NestedKey) -> ExpertModule:
        """Remap keys by name (the cache names, the input names, the output name); unknown names raise."""
        unknown = sorted(set(kwargs) - set(self._keys))
        if unknown:
            raise ValueError(f"{self.owner}.set_keys: unknown keys {unknown}; accepted: {sorted(self._keys)}.")
        self._keys.update({k: unravel_key(v) for k, v in kwargs.items()})
        self._update_io()
        return self

    def _update_io(self) -> None:
        k = self._keys
        self.in_keys = [k["context_keys"], k["context_values"], k["context_mask"], *(k[n] for n in self._input_names)]
        self.out_keys = [k[self._output_name]]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k, owner = self._keys, self.owner
        hint = "run the BackboneModule first (or compose them in a TensorDictSequential)"
        context = BackboneContext(
            _require(tensordict, k["context_keys"], owner, hint),
            _require(tensordict, k["context_values"], owner, hint),
            _require(tensordict, k["context_mask"], owner, hint),
        )
        args = [tensordict.get(k[n], default=None) if n in self._optional else _require(tensordict, k[n], owner)
                for n in self._input_names]
        tensordict.set(k[self._output_name], self.expert(context, *args))
        return tensordict
