"""Morphological mirror augmentation (paper Sec. 3.2).

"For image observations we flip all the images horizontally, then swap the
images from the left wrist with those from the right wrist. All
transformations in proprioception states and actions are converted via
mirror symmetry in the world frame, and then transformed back to local wrist
frames. We also flip the spatial description in the language instructions."

The robot facts (which entries of which vector swap or change sign, which
cameras pair up, which words swap) come from the robot's
:class:`~torchrl_grrl.data.symmetry.Symmetry`; for vectors expressed in
mirror-image local frames the world-frame reflection followed by the change
back to the local frames is a signed permutation, which is what the robot
publishes. :class:`MirrorTransform` applies it to samples (each sample mirrored
with probability ``p``) and :func:`append_mirrored` materialises a mirrored
copy of a dataset. Mirroring twice is exactly the identity.
"""
from __future__ import annotations

from typing import Mapping

import torch
from tensordict import NonTensorData, NonTensorStack, TensorDictBase
from tensordict.utils import NestedKey, is_non_tensor, unravel_key
from torchrl.data.vla import ACTION_CHUNK_KEY, ACTION_KEY, IMAGE_KEY, INSTRUCTION_KEY
from torchrl.envs.transforms import Transform

from torchrl_grrl.data.dataset import TrajectoryDataset, TrajectoryMetadata
from torchrl_grrl.data.symmetry import Symmetry

__all__ = ["MirrorTransform", "append_mirrored"]


def _map_text(values, mask, fn):
    if isinstance(values, str):
        return fn(values) if bool(mask) else values
    return [_map_text(v, m, fn) for v, m in zip(values, mask)]


class MirrorTransform(Transform):
    """Mirror samples through the robot's sagittal plane, each with probability ``p``.

    Works on any batch shape; the mirror decision is drawn per sample over
    the first ``sample_dims`` batch dims and shared by the dims after them, so
    a ``[B, T]`` slice (``SliceSampler(output_layout="batch_time")``) is
    mirrored as a whole and its chunk targets stay consistent.

    What is mirrored, for every key and its ``("next", key)`` twin:

    * every vector in ``symmetry.vectors`` (signed permutation of the last dim);
    * every action chunk in ``chunk_keys`` with its per-step action's map;
    * every camera under ``image_key``: flipped along the width (last) dim,
      then swapped with its partner from ``symmetry.camera_pairs``;
    * the instruction at ``instruction_key`` (``symmetry.mirror_text``).

    Everything else is kept.

    Args:
        symmetry (Symmetry): the robot's mirror map.

    Keyword Args:
        p (float): probability that a sample is mirrored. Defaults to ``1.0``.
        sample_dims (int): leading batch dims that index independent samples.
            Defaults to ``1``.
        image_key (NestedKey): a ``[..., C, H, W]`` image or a sub-tensordict
            of cameras. Defaults to ``("observation", "image")``.
        instruction_key (NestedKey): defaults to ``"language_instruction"``.
        chunk_keys (mapping): chunk key -> the per-step action key whose map
            it uses. Defaults to ``{("vla_action", "chunk"): "action"}``.
        strict (bool): if ``True`` (default) a vector key of the symmetry that
            is absent from the sample raises :class:`KeyError` (chunks, images
            and the instruction are optional).
        generator (torch.Generator, optional): for the per-sample draws.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_grrl.data.symmetry import SignedPermutation, Symmetry
        >>> sym = Symmetry(
        ...     vectors={"action": SignedPermutation((1, 0, 2), (1.0, 1.0, -1.0))},
        ...     camera_pairs=(("left_wrist", "right_wrist"),),
        ...     word_pairs=(("left", "right"),),
        ... )
        >>> td = TensorDict({
        ...     "action": torch.tensor([[1.0, 2.0, 3.0]]),
        ...     ("observation", "image", "left_wrist"): torch.arange(4, dtype=torch.uint8).view(1, 1, 1, 4),
        ...     ("observation", "image", "right_wrist"): torch.zeros(1, 1, 1, 4, dtype=torch.uint8),
        ... }, [1])
        >>> td["language_instruction"] = "thread the left eyelet"
        >>> out = MirrorTransform(sym)(td.clone())
        >>> out["action"], out["observation", "image", "right_wrist"].flatten()
        (tensor([[ 2.,  1., -3.]]), tensor([3, 2, 1, 0], dtype=torch.uint8))
        >>> out["language_instruction"]
        'thread the right eyelet'
    """

    def __init__(
        self,
        symmetry: Symmetry,
        *,
        p: float = 1.0,
        sample_dims: int = 1,
        image_key: NestedKey = IMAGE_KEY,
        instruction_key: NestedKey = INSTRUCTION_KEY,
        chunk_keys: Mapping[NestedKey, NestedKey] | None = None,
        strict: bool = True,
        generator: torch.Generator | None = None,
    ):
        if not isinstance(symmetry, Symmetry):
            raise TypeError(f"MirrorTransform: symmetry must be a Symmetry, got {type(symmetry)}.")
        if not 0.0 <= float(p) <= 1.0:
            raise ValueError(f"MirrorTransform: p must be in [0, 1], got {p}.")
        if sample_dims < 0:
            raise ValueError(f"MirrorTransform: sample_dims must be >= 0, got {sample_dims}.")
        if chunk_keys is None:
            chunk_keys = {ACTION_CHUNK_KEY: ACTION_KEY}
        chunk_keys = {unravel_key(k): unravel_key(v) for k, v in dict(chunk_keys).items()}
        for ck, ak in chunk_keys.items():
            if ak not in symmetry.vectors:
                raise KeyError(
                    f"MirrorTransform: chunk key {ck!r} uses the map of {ak!r}, which the "
                    f"symmetry does not define (it has {sorted(map(str, symmetry.vectors))})."
                )
        super().__init__()
        self.symmetry = symmetry
        self.p = float(p)
        self.sample_dims = int(sample_dims)
        self.image_key = unravel_key(image_key)
        self.instruction_key = unravel_key(instruction_key)
        self.chunk_keys = chunk_keys
        self.strict = bool(strict)
        self.generator = generator

    @staticmethod
    def _with_next(key: NestedKey) -> list[NestedKey]:
        key = unravel_key(key)
        return [key, unravel_key(("next", key))]

    def _draw(self, td: TensorDictBase) -> torch.Tensor:
        shape = td.batch_size[: min(self.sample_dims, td.ndim)]
        if self.p >= 1.0:
            return torch.ones(shape, dtype=torch.bool)
        return torch.rand(shape, generator=self.generator) < self.p

    @staticmethod
    def _select(mask: torch.Tensor, new: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
        if bool(mask.all()):
            return new
        m = mask.to(old.device).reshape(*mask.shape, *([1] * (old.ndim - mask.ndim)))
        return torch.where(m, new, old)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        mask = self._draw(tensordict)
        if not bool(mask.any()):
            return tensordict
        keys = set(tensordict.keys(include_nested=True))
        # vectors (state, action, privileged observations)
        for key, perm in self.symmetry.vectors.items():
            present = [k for k in self._with_next(key) if k in keys]
            if not present and self.strict:
                raise KeyError(
                    f"MirrorTransform: the symmetry mirrors {key!r} but the sample has no such "
                    "entry; pass strict=False to mirror only what is present."
                )
            for k in present:
                x = tensordict.get(k)
                tensordict.set(k, self._select(mask, perm(x), x))
        # action chunks [..., H, A]
        for ck, ak in self.chunk_keys.items():
            perm = self.symmetry.vectors[ak]
            for k in self._with_next(ck):
                if k in keys:
                    x = tensordict.get(k)
                    tensordict.set(k, self._select(mask, perm(x), x))
        # images: flip along the width, then swap paired cameras
        for ik in self._with_next(self.image_key):
            if ik not in keys:
                continue
            images = tensordict.get(ik)
            if isinstance(images, torch.Tensor):
                tensordict.set(ik, self._select(mask, images.flip(-1), images))
                continue
            cams = list(images.keys())
            old = {c: images.get(c) for c in cams}
            for cam in cams:
                partner = self.symmetry.camera_partner(cam)
                if partner not in old:
                    raise KeyError(
                        f"MirrorTransform: camera {cam!r} pairs with {partner!r}, which is "
                        f"missing from {ik!r} (cameras: {cams})."
                    )
                images.set(cam, self._select(mask, old[partner].flip(-1), old[cam]))
        # instruction text
        for tk in self._with_next(self.instruction_key):
            if tk not in keys:
                continue
            value = tensordict.get(tk)
            if not is_non_tensor(value):
                raise TypeError(
                    f"MirrorTransform: {tk!r} must hold text (NonTensorData/Stack), got {type(value)}."
                )
            if isinstance(value, NonTensorData) and bool(mask.all()):
                tensordict.set(tk, NonTensorData(
                    self.symmetry.mirror_text(value.data), batch_size=value.batch_size))
                continue
            texts = value.tolist()
            full_mask = mask.reshape(*mask.shape, *([1] * (len(value.batch_size) - mask.ndim)))
            full_mask = full_mask.expand(value.batch_size).tolist()
            tensordict.set(tk, NonTensorStack.from_list(
                _map_text(texts, full_mask, self.symmetry.mirror_text)))
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError(
            "MirrorTransform is a data augmentation for replay-buffer samples and datasets; "
            "it cannot be attached to an environment."
        )

    def mirror(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Mirror every sample of a copy of ``tensordict`` (ignores ``p``)."""
        p, self.p = self.p, 1.0
        try:
            return self.forward(tensordict.clone())
        finally:
            self.p = p

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(p={self.p}, vectors={len(self.symmetry.vectors)}, "
                f"camera_pairs={self.symmetry.camera_pairs}, sample_dims={self.sample_dims})")


def _hindsight_failures(metadata) -> dict[tuple, int]:
    """``(parent, retry keyframe) -> index`` of the dataset's hindsight failures."""
    return {(m.parent, m.extra.get("retry_keyframe")): j for j, m in enumerate(metadata) if m.source == "hindsight"}


def _mirror_twins(metadata) -> dict[int, int]:
    """Trajectory index -> the index of its mirror image, for the images the dataset holds.

    A mirrored copy and its parent are each other's image; a hindsight failure
    ``H(p, k)`` has the image ``H(M(p), k)`` (mirroring and cutting a prefix
    commute), whichever of the two was made first.
    """
    twin: dict[int, int] = {}
    for j, m in enumerate(metadata):
        if m.source == "mirror" and m.parent is not None:
            twin[j], twin[m.parent] = m.parent, j
    failures = _hindsight_failures(metadata)
    for (p, k), j in failures.items():
        if j not in twin and p in twin and (twin[p], k) in failures:
            twin[j] = failures[twin[p], k]
    return twin


def append_mirrored(dataset: TrajectoryDataset, transform: MirrorTransform, *,
                    drop_annotations: bool = False) -> range:
    """Append a mirrored copy of every trajectory not yet mirrored (offline augmentation).

    The copies carry ``source="mirror"``, ``parent=<index>``, the mirrored
    instruction and the original success flag, retry keyframes and labels.
    A trajectory whose mirror image the dataset holds is skipped: one that has
    a mirrored copy or is one, and a hindsight failure whose mirror image is the
    failure of its parent's mirrored copy at the same keyframe
    (:func:`~torchrl_grrl.data.hindsight.add_hindsight_failures` after a first
    mirroring).

    Returns:
        the indices of the appended trajectories.
    """
    meta = dataset.metadata
    twins = _mirror_twins(meta)
    trajs, metas = [], []
    for i, m in enumerate(meta):
        if i in twins:
            continue
        traj = dataset.trajectory(i, annotations=False).clone()
        trajs.append(transform.mirror(traj))
        metas.append(TrajectoryMetadata(
            transform.symmetry.mirror_text(m.instruction), m.success,
            retry_keyframes=m.retry_keyframes, labels_known=m.labels_known, source="mirror",
            parent=i, policy_version=m.policy_version, extra=dict(m.extra),
        ))
    if not trajs:
        return range(dataset.num_trajectories, dataset.num_trajectories)
    return dataset.append(trajs, metas, drop_annotations=drop_annotations)
