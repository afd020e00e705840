"""Small helpers shared by the GR-RL losses."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_grrl.value import CategoricalSupport


def make_support(support: CategoricalSupport | None, v_min: float, v_max: float, num_atoms: int) -> CategoricalSupport:
    if support is not None:
        if not isinstance(support, CategoricalSupport):
            raise TypeError(f"support must be a CategoricalSupport, got {type(support)}.")
        return support
    return CategoricalSupport(v_min=v_min, v_max=v_max, num_atoms=num_atoms)


def get_entry(tensordict: TensorDictBase, key: NestedKey, owner: str, hint: str = "") -> torch.Tensor:
    """``tensordict.get(key)`` with an error that names the loss, the key and what is there."""
    value = tensordict.get(key, default=None)
    if value is None:
        keys = sorted(str(k) for k in tensordict.keys(include_nested=True, leaves_only=True))
        raise KeyError(
            f"{owner}: the input has no entry {key!r}{'; ' + hint if hint else ''}. "
            f"Available entries: {keys}. Remap keys with `loss.set_keys(...)`."
        )
    return value


def check_trailing(value: torch.Tensor, expected: tuple, owner: str, name: str) -> None:
    """Raise if ``value``'s shape does not end with ``expected`` (``None`` = any size)."""
    shape = tuple(value.shape)
    ok = len(shape) >= len(expected) and all(
        e is None or s == e for s, e in zip(shape[len(shape) - len(expected):], expected)
    )
    if not ok:
        pretty = ", ".join("*" if e is None else str(e) for e in expected)
        raise ValueError(f"{owner}: {name} must have shape [..., {pretty}], got {list(shape)}.")


def as_step(value: torch.Tensor, batch: torch.Size, owner: str, name: str) -> torch.Tensor:
    """Per-step entries are ``[*batch]`` or ``[*batch, 1]``; return ``[*batch]``."""
    if value.shape == batch:
        return value
    if value.shape == (*batch, 1):
        return value.squeeze(-1)
    raise ValueError(f"{owner}: {name} must have shape {list(batch)} or {[*batch, 1]}, got {list(value.shape)}.")


def check_finite(owner: str, **tensors: torch.Tensor) -> None:
    """One host sync for all the tensors; names the first non-finite one."""
    floats = {k: v for k, v in tensors.items() if v is not None and v.is_floating_point()}
    if not floats:
        return
    flags = torch.stack([torch.isfinite(v).all() for v in floats.values()])
    if not bool(flags.all()):
        bad = [k for k, f in zip(floats, flags.tolist()) if not f]
        raise ValueError(f"{owner}: non-finite values (NaN or inf) in {', '.join(bad)}.")


def weighted_reduce(loss: torch.Tensor, valid: torch.Tensor | None, weights: torch.Tensor | None, reduction: str) -> torch.Tensor:
    """Reduce ``loss`` over its valid entries, optionally importance-weighted.

    ``"none"`` keeps the shape (invalid entries are 0); ``"mean"`` is
    ``Σ w l / Σ w`` over valid entries; ``"sum"`` is ``Σ w l``. ``weights`` of
    fewer dimensions broadcast from the left (a per-slice weight ``[B]``
    applies to every step of the slice).
    """
    w = torch.ones_like(loss) if weights is None else _expand_left(weights.to(loss), loss)
    if valid is not None:
        w = torch.where(_expand_left(valid, loss), w, torch.zeros_like(w))
        # where, not multiply: masked entries may hold non-finite garbage
        loss = torch.where(w != 0, loss, torch.zeros_like(loss))
    if reduction == "none":
        return loss * w
    if reduction == "sum":
        return (loss * w).sum()
    if reduction == "mean":
        return (loss * w).sum() / w.sum().clamp_min(torch.finfo(loss.dtype).tiny)
    raise ValueError(f"reduction must be 'none', 'mean' or 'sum', got {reduction!r}.")


def _expand_left(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    while x.ndim > like.ndim and x.shape[-1] == 1:
        x = x.squeeze(-1)
    if x.ndim > like.ndim:
        raise ValueError(f"cannot apply a mask/weight of shape {list(x.shape)} to a loss of shape {list(like.shape)}.")
    return x.reshape(*x.shape, *(1,) * (like.ndim - x.ndim)).expand_as(like)


def check_reduction(reduction: str | None) -> str:
    reduction = "mean" if reduction is None else reduction
    if reduction not in ("none", "mean", "sum"):
        raise ValueError(f"reduction must be 'none', 'mean' or 'sum', got {reduction!r}.")
    return reduction


def check_choice(owner: str, name: str, value, allowed: tuple) -> str:
    """Raise a ``ValueError`` naming the argument and its allowed values unless ``value in allowed``."""
    if value not in allowed:
        pretty = ", ".join(repr(a) for a in allowed)
        raise ValueError(f"{owner}: {name} must be one of {pretty}, got {value!r}.")
    return value


ENSEMBLE_REDUCTIONS = ("min", "mean")


def reduce_ensemble(support: CategoricalSupport, probs: torch.Tensor, how: str) -> torch.Tensor:
    """Reduce an ensemble of categorical distributions ``[E, *B, N]`` to ``[*B, N]``.

    ``"min"``: per entry, the member with the lowest mean (the distributional
    form of TD3's clipped double-Q). ``"mean"``: the equal-weight mixture of the
    members, whose mean is the average of the members' means.
    """
    if how == "mean":
        return probs.mean(0)
    if how != "min":
        raise ValueError(f"ensemble reduction must be one of {ENSEMBLE_REDUCTIONS}, got {how!r}.")
    member = support.probs_mean(probs).argmin(0, keepdim=True)  # [1, *B]
    return probs.gather(0, member.unsqueeze(-1).expand(1, *probs.shape[1:])).squeeze(0)
