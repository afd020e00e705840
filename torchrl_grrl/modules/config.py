"""Configuration of the GR-RL model family (paper Sec. 2), robot-agnostic.

Every size that depends on the robot (camera names, image size, state and
action sizes, chunk length) is a field here, so the same code builds a model
for any robot; :meth:`GRRLConfig.from_specs` reads them from TorchRL specs.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from tensordict.utils import NestedKey

__all__ = ["GRRLConfig"]


@dataclass(frozen=True)
class GRRLConfig:
    """Sizes of the backbone and its experts.

    Keyword Args:
        state_dim (int): size of ``("observation", "state")``.
        action_dim (int): size of one action ``a_t``.
        chunk_len (int): action-chunk length ``H`` (the paper's ``k``). Defaults to 16.
        cameras (tuple of str): camera names under ``("observation", "image")``,
            in token order. Empty: the state-only mode (no image tokens). Defaults
            to ``()``.
        image_size (tuple of int): ``(height, width)`` of every camera image. Defaults to ``(64, 64)``.
        image_grid (int): image tokens per side per camera (the conv features are
            pooled to ``image_grid x image_grid``). Defaults to 4.
        max_instruction_len (int): language tokens kept per instruction (longer
            instructions raise); 0 disables language tokens. Defaults to 16.
        d_model (int): width of every transformer. Defaults to 64.
        num_heads (int): attention heads; must divide ``d_model``. Defaults to 4.
        backbone_layers (int): backbone depth; the experts attend to the keys and
            values of its latter ``backbone_layers - backbone_layers // 2``
            layers and have that many layers themselves. Defaults to 4.
        mlp_ratio (int): hidden width of the MLPs over ``d_model``. Defaults to 2.
        num_atoms (int): atoms of the categorical critics. Defaults to 51.
        v_min (float): lowest atom. Defaults to 0.0.
        v_max (float): highest atom. Defaults to 1.0.
        flow_steps (int): Euler steps of the flow policy. Defaults to 10.
        flow_space (str): where the flow interpolates between noise and actions.
            ``"raw"`` (default): raw action units, so ``("flow", "noisy_chunk")``
            is built from ``("vla_action", "chunk")`` directly (the BC loss's
            default); the fitted action normaliser only preconditions the network.
            ``"normalized"``: normalised action units, the better choice when actions
            are far from unit scale (``N(0, I)`` noise then matches every
            dimension); the policy still writes raw chunks, but the BC loss must
            read the normalised chunk (see :meth:`GRRLModel.chunk_normalizer_module`).
        noise_bound (float or None): if set (finite, > 0), the noise predictor's output
            is squashed to ``(-noise_bound, noise_bound)`` with a scaled tanh.
            Defaults to ``None`` (unbounded; the steering loss penalises large norms).
        num_critics (int): chunk critics in the ensemble (2 for TD3's twin critics). Defaults to 2.
        min_std (float): lower clamp (finite, > 0) of the fitted standard deviations. Defaults to 1e-3.

    Examples:
        >>> cfg = GRRLConfig(state_dim=10, action_dim=7, cameras=("head",))
        >>> cfg.num_kv_layers
        2
        >>> cfg.replace(chunk_len=8).chunk_len
        8
    """

    state_dim: int
    action_dim: int
    chunk_len: int = 16
    cameras: tuple[str, ...] = ()
    image_size: tuple[int, int] = (64, 64)
    image_grid: int = 4
    max_instruction_len: int = 16
    d_model: int = 64
    num_heads: int = 4
    backbone_layers: int = 4
    mlp_ratio: int = 2
    num_atoms: int = 51
    v_min: float = 0.0
    v_max: float = 1.0
    flow_steps: int = 10
    flow_space: str = "raw"
    noise_bound: float | None = None
    num_critics: int = 2
    min_std: float = 1e-3

    def __post_init__(self):
        if isinstance(self.cameras, str):  # tuple("head") would be four cameras h, e, a, d
            raise ValueError(f"GRRLConfig: cameras must be a sequence of names, got the string {self.cameras!r}.")
        object.__setattr__(self, "cameras", tuple(str(c) for c in self.cameras))
        if isinstance(self.image_size, (str, bytes)) or any(
                isinstance(s, bool) or not float(s).is_integer() for s in self.image_size):
            raise ValueError(f"GRRLConfig: image_size must be two integers (height, width), got {self.image_size!r}.")
        object.__setattr__(self, "image_size", tuple(int(s) for s in self.image_size))
        positive = {
            "state_dim": self.state_dim,
            "action_dim": self.action_dim,
            "chunk_len": self.chunk_len,
            "image_grid": self.image_grid,
            "d_model": self.d_model,
            "num_heads": self.num_heads,
            "backbone_layers": self.backbone_layers,
            "mlp_ratio": self.mlp_ratio,
            "flow_steps": self.flow_steps,
            "num_critics": self.num_critics,
        }
        for name, value in positive.items():
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"GRRLConfig: {name} must be a positive integer, got {value!r}.")
        if self.backbone_layers < 2:
            raise ValueError(
                f"GRRLConfig: backbone_layers must be >= 2 (the experts read its latter half), got {self.backbone_layers}."
            )
        if self.d_model % self.num_heads:
            raise ValueError(f"GRRLConfig: num_heads ({self.num_heads}) must divide d_model ({self.d_model}).")
        if not isinstance(self.max_instruction_len, int) or self.max_instruction_len < 0:
            raise ValueError(f"GRRLConfig: max_instruction_len must be an integer >= 0, got {self.max_instruction_len!r}.")
        if len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"GRRLConfig: camera names must be unique, got {self.cameras}.")
        if len(self.image_size) != 2 or min(self.image_size) < 8:
            raise ValueError(f"GRRLConfig: image_size must be (height, width) with both >= 8, got {self.image_size}.")
        if not isinstance(self.num_atoms, int) or isinstance(self.num_atoms, bool) or self.num_atoms < 2:
            raise ValueError(f"GRRLConfig: num_atoms must be an integer >= 2, got {self.num_atoms!r}.")
        for name in ("v_min", "v_max"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"GRRLConfig: {name} must be a finite number, got {value!r}.")
        if not self.v_min < self.v_max:
            raise ValueError(f"GRRLConfig: v_min ({self.v_min}) must be < v_max ({self.v_max}).")
        if self.flow_space not in ("raw", "normalized"):
            raise ValueError(f"GRRLConfig: flow_space must be 'raw' or 'normalized', got {self.flow_space!r}.")
        # an infinite bound gives inf * tanh(y / inf) = NaN noise; an infinite min_std zeroes every input
        if self.noise_bound is not None and not (math.isfinite(self.noise_bound) and self.noise_bound > 0):
            raise ValueError(
                f"GRRLConfig: noise_bound must be finite and > 0, or None (unbounded), got {self.noise_bound}."
            )
        if not (math.isfinite(self.min_std) and self.min_std > 0):
            raise ValueError(f"GRRLConfig: min_std must be finite and > 0, got {self.min_std}.")

    @property
    def num_kv_layers(self) -> int:
        """Backbone layers whose keys/values the experts read (the latter half)."""
        return self.backbone_layers - self.backbone_layers // 2

    @property
    def state_only(self) -> bool:
        return not self.cameras

    def replace(self, **changes: Any) -> GRRLConfig:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """Plain-Python form, stored in checkpoints."""
        out = dataclasses.asdict(self)
        out["cameras"] = list(self.cameras)
        out["image_size"] = list(self.image_size)
        return out

    @classmethod
    def from_dict(cls, data: dict) -> GRRLConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"GRRLConfig: unknown fields {unknown}; known fields are {sorted(names)}.")
        return cls(**data)

    def diff(self, other: GRRLConfig) -> dict[str, tuple]:
        """``{field: (self_value, other_value)}`` for every field that differs."""
        mine, theirs = self.to_dict(), other.to_dict()
        return {k: (mine[k], theirs[k]) for k in mine if mine[k] != theirs[k]}

    @classmethod
    def from_specs(
        cls,
        observation_spec,
        action_spec,
        *,
        image_key: NestedKey = ("observation", "image"),
        state_key: NestedKey = ("observation", "state"),
        chunk_len: int | None = None,
        **overrides: Any,
    ) -> GRRLConfig:
        """Read camera names, image size, state and action sizes from TorchRL specs.

        Args:
            observation_spec (Composite): the env's observation spec (or its full
                spec). Cameras are the entries under ``image_key`` (none: state-only).
            action_spec (TensorSpec): per-step ``[A]`` or per-chunk ``[H, A]``
                action spec; a chunk spec also sets ``chunk_len``.

        Keyword Args:
            image_key, state_key (NestedKey): where cameras and state live.
            chunk_len (int, optional): chunk length; required when the action spec
                is per-step and the default 16 is not wanted.
            **overrides: any other :class:`GRRLConfig` field.

        Examples:
            >>> import torch
            >>> from torchrl.data import Bounded, Composite, Unbounded
            >>> obs = Composite(observation=Composite(
            ...     state=Unbounded(shape=(9,)),
            ...     image=Composite(front=Unbounded(shape=(3, 32, 32), dtype=torch.uint8))))
            >>> cfg = GRRLConfig.from_specs(obs, Bounded(-1, 1, shape=(4,)), chunk_len=8)
            >>> cfg.cameras, cfg.image_size, cfg.state_dim, cfg.action_dim
            (('front',), (32, 32), 9, 4)
        """
        state = observation_spec.get(state_key, None)
        if state is None:
            raise KeyError(f"GRRLConfig.from_specs: the observation spec has no {state_key!r} entry.")
        images = observation_spec.get(image_key, None)
        cameras: tuple[str, ...] = ()
        image_size = overrides.pop("image_size", (64, 64))
        if images is not None:
            cameras = tuple(images.keys())
            sizes = {tuple(images[c].shape[-2:]) for c in cameras}
            channels = {images[c].shape[-3] for c in cameras}
            if len(sizes) > 1:
                raise ValueError(f"GRRLConfig.from_specs: all cameras must share one image size, got {sizes}.")
            if channels != {3}:
                raise ValueError(f"GRRLConfig.from_specs: camera images must be [3, H, W], got channels {channels}.")
            if cameras:
                image_size = sizes.pop()
        shape = tuple(action_spec.shape)
        if len(shape) >= 2 and chunk_len is None:
            chunk_len = shape[-2]
        elif len(shape) >= 2 and chunk_len != shape[-2]:
            raise ValueError(f"GRRLConfig.from_specs: chunk_len={chunk_len} but the action spec is a chunk of {shape[-2]}.")
        kwargs = dict(
            state_dim=int(state.shape[-1]),
            action_dim=int(shape[-1]),
            cameras=cameras,
            image_size=tuple(int(s) for s in image_size),
        )
        if chunk_len is not None:
            kwargs["chunk_len"] = int(chunk_len)
        kwargs.update(overrides)
        return cls(**kwargs)
