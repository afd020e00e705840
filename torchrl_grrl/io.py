"""Atomic file writes: a crash never leaves a half-written file behind.

Every writer goes through :func:`atomic_path`: the content is written to a
temporary file in the destination's folder (same file system), flushed to
disk, then renamed over the destination with :func:`os.replace`, which is
atomic on POSIX and Windows. Readers see either the old file or the new one.
"""
from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

__all__ = ["atomic_path", "save_atomic", "write_json_atomic", "write_text_atomic", "savefig_atomic"]


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on a clean exit it is synced and renamed to ``path``.

    The temporary name keeps the suffix (``.png`` stays ``.png``: writers that pick the format from
    the name still work). On an error the temporary file (or folder, if the writer made one) is removed,
    ``path`` is untouched and the writer's own exception propagates.

    Examples:
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> with atomic_path(f"{d}/x.txt") as tmp:
        ...     _ = tmp.write_text("hello")
        >>> open(f"{d}/x.txt").read()
        'hello'
    """
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp-{uuid.uuid4().hex[:8]}{path.suffix}")
    try:
        yield tmp
        _fsync(tmp)
        os.replace(tmp, path)
        if os.name == "posix":  # Windows cannot open a folder for fsync; its renames are journaled
            _fsync(path.parent)  # the rename itself survives a power loss only once its folder is synced
    except BaseException:
        # a cleanup failure must not replace the writer's exception
        if tmp.is_dir() and not tmp.is_symlink():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            try:
                tmp.unlink(missing_ok=True)
            except OSError:
                pass
        raise


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _json_value(obj: Any) -> Any:
    """JSON's ``default``: a numpy scalar or one-element tensor / array as the Python number it holds
    (a bool stays a bool, an int an int); anything else is refused, naming its type."""
    item = getattr(obj, "item", None)
    size = getattr(obj, "size", None)
    numel = obj.numel() if callable(getattr(obj, "numel", None)) else size if isinstance(size, int) else None
    if callable(item) and numel == 1:
        return item()
    shape = getattr(obj, "shape", None)
    raise TypeError(
        f"write_json_atomic: a {type(obj).__name__}" + (f" of shape {list(shape)}" if shape is not None else "")
        + " is not JSON serializable (convert it with .tolist() or pass default=...)."
    )


def save_atomic(obj: Any, path: str | Path) -> Path:
    """``torch.save(obj, path)``, atomically."""
    import torch

    with atomic_path(path) as tmp:
        torch.save(obj, tmp)
    return Path(path)


def write_json_atomic(path: str | Path, payload: Any, *, indent: int = 1, default=_json_value) -> Path:
    """``json.dump`` to ``path``, atomically.

    By default numpy scalars and one-element tensors / arrays become the Python value they hold
    (``np.bool_(True)`` -> ``true``, ``np.int64(3)`` -> ``3``, ``torch.tensor(0.5)`` -> ``0.5``); larger
    arrays and other objects raise ``TypeError`` (``default=None`` refuses every non-JSON type).
    """
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        json.dump(payload, f, indent=indent, default=default)
    return Path(path)


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path``, atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def savefig_atomic(fig, path: str | Path, **kwargs) -> Path:
    """``fig.savefig(path, **kwargs)``, atomically (the format follows ``path``'s suffix, PNG if none)."""
    path = Path(path)
    if not path.suffix:  # the temporary name has no suffix either: name the format (no detour via <path>.png)
        kwargs.setdefault("format", "png")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, **kwargs)
    return path
