"""Categorical value distributions on a bounded support (paper Sec. 2, "Critic").

GR-RL's critic predicts a *distribution* over returns on a fixed support
``[v_min, v_max]`` (``[0, 1]`` by default). With a binary sparse reward the
mean of that distribution is the task progress ``ρ``. This module holds the
support and the three ways of building a target distribution on it:

* :meth:`CategoricalSupport.project`: the C51 projection (Bellemare et al.,
  2017) of a shifted and scaled distribution ``r + γ^n (1 - d) z`` back onto
  the support; used for distributional TD targets.
* :meth:`CategoricalSupport.hl_gauss`: the HL-Gauss histogram of a Gaussian
  centred on a scalar target (Imani & White, 2018; Farebrother et al., 2024).
* :meth:`CategoricalSupport.two_hot`: the two-hot encoding of a scalar
  target (TorchRL's :func:`~torchrl.objectives.two_hot_encode`).
"""
from __future__ import annotations

import math

import torch
from torch import nn, Tensor
from torchrl.objectives import two_hot_encode

__all__ = ["CategoricalSupport"]


class CategoricalSupport(nn.Module):
    """Evenly spaced atoms ``z_i = v_min + i Δz`` on ``[v_min, v_max]``.

    Keyword Args:
        v_min (float): lowest atom. Defaults to ``0.0``.
        v_max (float): highest atom. Defaults to ``1.0``.
        num_atoms (int): number of atoms, at least 2. Defaults to ``51``.

    The atoms are a buffer, so the support follows the module across devices
    and is saved in ``state_dict``.

    Examples:
        >>> import torch
        >>> support = CategoricalSupport(num_atoms=5)
        >>> support.atoms
        tensor([0.0000, 0.2500, 0.5000, 0.7500, 1.0000])
        >>> support.mean(torch.zeros(5))  # uniform distribution
        tensor(0.5000)
        >>> support.project(torch.eye(5)[4], shift=torch.tensor(0.0), scale=torch.tensor(0.9))
        tensor([0.0000, 0.0000, 0.0000, 0.4000, 0.6000])
    """

    atoms: Tensor

    def __init__(self, *, v_min: float = 0.0, v_max: float = 1.0, num_atoms: int = 51) -> None:
        super().__init__()
        if not (math.isfinite(v_min) and math.isfinite(v_max)):
            raise ValueError(f"CategoricalSupport: v_min and v_max must be finite, got {v_min}, {v_max}.")
        if v_min >= v_max:
            raise ValueError(f"CategoricalSupport: v_min ({v_min}) must be < v_max ({v_max}).")
        if int(num_atoms) != num_atoms or num_atoms < 2:
            raise ValueError(f"CategoricalSupport: num_atoms must be an integer >= 2, got {num_atoms}.")
        self.v_min = float(v_min)
        self.v_max = float(v_max)
        self.num_atoms = int(num_atoms)
        self.delta = (self.v_max - self.v_min) / (self.num_atoms - 1)
        self.register_buffer("atoms", torch.linspace(self.v_min, self.v_max, self.num_atoms))

    def extra_repr(self) -> str:
        return f"v_min={self.v_min}, v_max={self.v_max}, num_atoms={self.num_atoms}"

    def atoms_like(self, x: Tensor) -> Tensor:
        """The atoms in ``x``'s dtype and device (recomputed, not cast, for float64)."""
        if x.dtype == self.atoms.dtype:
            return self.atoms.to(x.device)
        return torch.linspace(self.v_min, self.v_max, self.num_atoms, dtype=x.dtype, device=x.device)

    def _check_atoms(self, x: Tensor, name: str) -> None:
        if x.shape[-1] != self.num_atoms:
            raise ValueError(
                f"CategoricalSupport: {name} must have a trailing dimension of "
                f"num_atoms={self.num_atoms}, got shape {tuple(x.shape)}."
            )

    # -- reading a distribution ---------------------------------------------
    def mean(self, logits: Tensor) -> Tensor:
        """Expected value of ``softmax(logits)``; the progress ``ρ`` on ``[0, 1]``."""
        self._check_atoms(logits, "logits")
        return logits.softmax(-1) @ self.atoms_like(logits)

    def mean_above_min(self, logits: Tensor) -> Tensor:
        """Expected value of ``softmax(logits)`` given that the value is above ``v_min``.

        The distribution restricted to the atoms ``z_1 .. z_{N-1}`` and renormalised
        (a softmax over their logits, so it stays defined however little mass they
        hold). With the paper's sparse success reward on ``[0, 1]`` the lowest atom
        holds the failures, and this is the discounted success *given* that the
        episode succeeds: progress measured as the time still to go, apart from the
        chance of failing. Where failure is all but certain it is the shape of a
        vanishing tail, so read it together with :meth:`mean`.

        Examples:
            >>> support = CategoricalSupport(num_atoms=3)  # atoms 0, 0.5, 1
            >>> logits = torch.tensor([0.5, 0.25, 0.25]).log()
            >>> support.mean(logits), support.mean_above_min(logits)
            (tensor(0.3750), tensor(0.7500))
        """
        self._check_atoms(logits, "logits")
        return logits[..., 1:].softmax(-1) @ self.atoms_like(logits)[1:]

    def probs_mean(self, probs: Tensor) -> Tensor:
        """Expected value of a probability vector over the atoms."""
        self._check_atoms(probs, "probs")
        return probs @ self.atoms_like(probs)

    @staticmethod
    def cross_entropy(logits: Tensor, target_probs: Tensor) -> Tensor:
        """``-Σ_i p_i log softmax(logits)_i`` over the last dimension."""
        if logits.shape[-1] != target_probs.shape[-1]:
            raise ValueError(
                "CategoricalSupport.cross_entropy: logits and target_probs differ in "
                f"their atom dimension: {tuple(logits.shape)} vs {tuple(target_probs.shape)}."
            )
        return -(target_probs * torch.log_softmax(logits, dim=-1)).sum(-1)

    # -- building targets ---------------------------------------------------
    def project(self, probs: Tensor, shift: Tensor, scale: Tensor) -> Tensor:
        """C51 projection of the distribution of ``shift + scale · Z`` onto the atoms.

        ``Z`` takes value ``z_k`` with probability ``probs[..., k]``. Each moved
        atom ``clamp(shift + scale z_k, v_min, v_max)`` lands at fractional index
        ``b = (· - v_min) / Δz`` and splits its mass between ``l = ⌊b⌋`` and
        ``u = ⌈b⌉`` in proportion ``(u - b, b - l)``; when ``b`` is an integer
        (``l = u``) the whole mass goes to that atom. Fully batched and free of
        host synchronisation.

        Args:
            probs (Tensor): ``[..., num_atoms]`` probabilities of ``Z``.
            shift (Tensor): broadcastable to ``probs.shape[:-1]``, e.g. the
                discounted n-step reward.
            scale (Tensor): broadcastable to ``probs.shape[:-1]``, e.g.
                ``γ^n (1 - terminated)``.

        Returns:
            ``[..., num_atoms]`` probabilities on the support (each row sums to
            the row sum of ``probs``).
        """
        self._check_atoms(probs, "probs")
        batch = torch.broadcast_shapes(probs.shape[:-1], shift.shape, scale.shape)
        probs = probs.expand(*batch, self.num_atoms)
        atoms = self.atoms_like(probs)
        moved = shift.unsqueeze(-1).to(probs) + scale.unsqueeze(-1).to(probs) * atoms
        # in place on the one fresh tensor: these run on every (step, head) of a chunk update
        b = moved.sub_(self.v_min).div_(self.delta).clamp_(0, self.num_atoms - 1).expand(*batch, self.num_atoms)
        lower = b.floor()
        # upper = lower + 1 also where b is integral: there b - lower = 0 puts all the mass on lower
        w_lower = probs * (lower + 1 - b)
        w_upper = probs * (b - lower)
        index = lower.long()
        out = torch.zeros_like(probs)
        out.scatter_add_(-1, index, w_lower)
        # at the top atom b = num_atoms - 1 is integral, so w_upper is 0 there: clamp the index, not the mass
        out.scatter_add_(-1, index.add_(1).clamp_max_(self.num_atoms - 1), w_upper)
        return out

    def hl_gauss(self, target: Tensor, sigma_ratio: float = 0.75) -> Tensor:
        """HL-Gauss histogram of ``N(target, σ²)`` with ``σ = sigma_ratio · Δz``.

        Atom ``i`` owns the bin ``[z_i - Δz/2, z_i + Δz/2]``; its probability is
        the Gaussian mass of that bin, renormalised by the mass of all bins
        (``[v_min - Δz/2, v_max + Δz/2]``).

        Args:
            target (Tensor): scalar targets, any shape; clamped to the support.
            sigma_ratio (float): σ in units of the atom spacing. Defaults to
                ``0.75`` (Farebrother et al., 2024).
        """
        if not sigma_ratio > 0:
            raise ValueError(f"CategoricalSupport.hl_gauss: sigma_ratio must be > 0, got {sigma_ratio}.")
        sigma = sigma_ratio * self.delta
        atoms = self.atoms_like(target) if target.is_floating_point() else self.atoms
        # Targets outside the support would put no mass on any bin.
        target = target.to(atoms.dtype).clamp(self.v_min, self.v_max)
        edges = torch.cat([atoms - self.delta / 2, atoms[-1:] + self.delta / 2])
        cdf = torch.special.erf((edges - target.unsqueeze(-1)) / (sigma * math.sqrt(2.0)))
        mass = cdf[..., 1:] - cdf[..., :-1]
        return mass / (cdf[..., -1:] - cdf[..., :1]).clamp_min(torch.finfo(mass.dtype).tiny)

    def two_hot(self, target: Tensor) -> Tensor:
        """Two-hot encoding of scalar targets (saturating outside the support)."""
        return two_hot_encode(target, self.atoms)

    @torch.no_grad()
    def init_head(self, layer: nn.Linear, value: float, *, sigma_ratio: float = 2.0,
                  weight_scale: float = 0.1) -> nn.Linear:
        """Initialise a logits layer so that its distribution starts near ``value``.

        The bias becomes the log of the HL-Gauss histogram of ``value`` and the
        weights are scaled by ``weight_scale``. A sparse-reward critic started
        at ``value=0`` only has to raise values toward the reward: from a default
        init (mean ≈ the support's middle) the bias decays by only ``γ^H`` per
        target generation, which takes about ``T / H`` generations to wash out
        over ``T``-step episodes.

        Examples:
            >>> import torch
            >>> from torch import nn
            >>> support = CategoricalSupport(num_atoms=51)
            >>> head = support.init_head(nn.Linear(8, 51), 0.0)
            >>> bool(support.mean(head(torch.randn(4, 8))).max() < 0.1)
            True
        """
        if layer.out_features != self.num_atoms:
            raise ValueError(
                f"CategoricalSupport.init_head: the layer has {layer.out_features} outputs, the support "
                f"{self.num_atoms} atoms."
            )
        if not self.v_min <= float(value) <= self.v_max:
            raise ValueError(f"CategoricalSupport.init_head: value {value} is outside [{self.v_min}, {self.v_max}].")
        if layer.bias is None:
            raise ValueError("CategoricalSupport.init_head: the layer has no bias.")
        # every check (hl_gauss checks sigma_ratio) comes before the layer is touched
        probs = self.hl_gauss(torch.tensor(float(value), dtype=torch.float64), sigma_ratio)
        layer.weight.mul_(weight_scale)
        layer.bias.copy_(probs.clamp_min(1e-4).log().to(layer.bias))
        return layer
