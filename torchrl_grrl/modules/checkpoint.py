"""One self-contained, verified, atomically written checkpoint format for every model family.

A checkpoint is tagged with its family (``"format": "torchrl_grrl.GRRLModel"``,
``"torchrl_grrl.MLPChunkModel"``, ...) and holds what the family's constructor
needs (``"init"``: sizes, the tokenizer vocabulary, ...), every weight and buffer
(the fitted normalisers included), and a SHA-256 digest of the tensors so a
damaged file is rejected instead of loading garbage weights. A family (see
:class:`~torchrl_grrl.modules.family.ChunkModelFamily`) provides
``checkpoint_tag``, ``checkpoint_init()`` and ``from_checkpoint_init(init)``.
"""
from __future__ import annotations

import hashlib
import importlib
from pathlib import Path

import torch

from torchrl_grrl.io import atomic_path

__all__ = ["CheckpointError", "FAMILIES", "save_checkpoint", "load_checkpoint"]

FORMAT_VERSION = 2
#: checkpoint tag -> ``module:Class`` of the family that reads it
FAMILIES = {
    "torchrl_grrl.GRRLModel": "torchrl_grrl.modules.model:GRRLModel",
    "torchrl_grrl.MLPChunkModel": "torchrl_grrl.modules.mlp_model:MLPChunkModel",
}


class CheckpointError(ValueError):
    """A checkpoint that cannot be read, is damaged, or does not match what was expected."""


def _digest(state_dict: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for name in sorted(state_dict):
        t = state_dict[name].detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def save_checkpoint(model, path: str | Path) -> Path:
    """Write ``model`` to ``path`` via a temporary file in the same folder, then rename.

    Args:
        model (ChunkModelFamily): a model of a registered family (:data:`FAMILIES`).
        path (str or Path): destination; parent folders are created.

    Returns:
        the path written.

    Examples:
        >>> import tempfile, torch
        >>> from torchrl_grrl.modules import GRRLConfig, GRRLModel, WordTokenizer
        >>> cfg = GRRLConfig(state_dim=3, action_dim=2, chunk_len=4, d_model=32, max_instruction_len=4)
        >>> model = GRRLModel(cfg, WordTokenizer.build(["go"], max_len=4))
        >>> with tempfile.TemporaryDirectory() as d:
        ...     path = save_checkpoint(model, f"{d}/model.pt")
        ...     again = load_checkpoint(path, expected_config=cfg)
        >>> again.config == cfg
        True
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    payload = {
        "format": model.checkpoint_tag,
        "format_version": FORMAT_VERSION,
        "init": model.checkpoint_init(),
        "state_dict": state,
        "digest": _digest(state),
    }
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return path


def _family(tag: str):
    module, name = FAMILIES[tag].split(":")
    return getattr(importlib.import_module(module), name)


def load_checkpoint(path: str | Path, *, family: type | None = None, expected_config=None, map_location=None):
    """Rebuild the model saved at ``path`` (of whichever registered family wrote it).

    Args:
        path (str or Path): a file written by :func:`save_checkpoint`.

    Keyword Args:
        family (type, optional): the class the checkpoint must be of (e.g. ``GRRLModel``); a
            checkpoint of another family raises.
        expected_config: if given, the family's ``checkpoint_diff(expected_config, init)`` must be
            empty (a :class:`GRRLConfig` for ``GRRLModel``, the constructor kwargs for ``MLPChunkModel``).
        map_location: passed to :func:`torch.load`; the model comes back on the device the weights
            are loaded to (the CPU by default) and in the dtype they were saved in.

    Raises:
        FileNotFoundError: no file at ``path``.
        CheckpointError: unreadable or truncated file, foreign format or another family than
            ``family``, digest mismatch (damaged weights), config mismatch, or weights that do not
            fit the config.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"load_checkpoint: no checkpoint at {path}.")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # torch raises several types for damaged zips/pickles
        raise CheckpointError(f"load_checkpoint: {path} is not a readable checkpoint ({type(err).__name__}: {err}).") from err
    tag = payload.get("format") if isinstance(payload, dict) else None
    if tag not in FAMILIES:
        raise CheckpointError(f"load_checkpoint: {path} is not a torchrl_grrl checkpoint (format {tag!r}; "
                              f"known: {sorted(FAMILIES)}).")
    if family is not None and tag != family.checkpoint_tag:
        raise CheckpointError(f"load_checkpoint: {path} is a {tag} checkpoint, not a {family.checkpoint_tag} one.")
    if payload.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"load_checkpoint: {path} has format version {payload.get('format_version')}, this code reads {FORMAT_VERSION}."
        )
    state = payload["state_dict"]
    if _digest(state) != payload.get("digest"):
        raise CheckpointError(f"load_checkpoint: the weights in {path} do not match their digest; the file is damaged.")
    cls = _family(tag)
    init = payload.get("init")
    if expected_config is not None:
        diff = cls.checkpoint_diff(expected_config, init)
        if diff:
            pretty = ", ".join(f"{k}: expected {a!r}, checkpoint has {b!r}" for k, (a, b) in diff.items())
            raise CheckpointError(f"load_checkpoint: {path} was saved with a different config ({pretty}).")
    try:
        model = cls.from_checkpoint_init(init)
    except (TypeError, ValueError, KeyError) as err:
        raise CheckpointError(f"load_checkpoint: {path} has an invalid config or vocabulary: {err}") from err
    # the fresh model is in the default dtype on the CPU: move it (non-persistent buffers included) to the saved
    # dtype and the map_location device, and assign the saved tensors instead of copying them into it
    ref = next((t for t in state.values() if t.is_floating_point()), None)
    if ref is not None:
        model.to(device=ref.device, dtype=ref.dtype)
    try:
        model.load_state_dict(state, strict=True, assign=True)
    except RuntimeError as err:
        raise CheckpointError(f"load_checkpoint: the weights in {path} do not fit its config: {err}") from err
    return model
