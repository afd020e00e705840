"""Task progress scoring and the δ-drop filter (paper Sec. 3.1).

* **Progress.** ``ρ_t = mean(Q_φ(o_t, l, s_t, a_t))``: the mean of the
  critic's categorical distribution for the dataset's own chunk ``a[t:t+H]``,
  read on the full-chunk head (index ``H-1``; near an episode end, where the
  chunk is padded, the last valid head, see :func:`progress_from_logits`). :class:`ProgressScorer` scores
  every transition of a :class:`~torchrl_grrl.data.dataset.TrajectoryDataset`
  block by block (one block in memory at a time) and stores ``ρ`` as a column
  next to the data. It also scores scalar critics and the regression
  baseline, so all progress models are filtered the same way.
* **Filter.** A sample is suboptimal when the progress sequence
  ``ρ[t:t+H]`` (cut at the episode end) drops by more than ``δ``, where the
  *drop* of a window is the largest decrease from a running maximum::

      drop_t = max_{t <= i <= j < t+H} (ρ_i - ρ_j)  (>= 0)

  i.e. the deepest fall below the best progress reached so far in the window
  (a dip that later recovers still counts; a steady rise gives 0).
* **Excluding them from BC.** :class:`FilteredChunkSampler` draws only steps
  whose mask is ``False`` and gathers their chunk ``a[t:t+H]`` from the
  storage's action column, so the dataset is never copied and only the
  sampled rows (plus ``H`` actions each) are read.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterator

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Storage, TensorStorage
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.vla import ACTION_CHUNK_KEY, ACTION_IS_PAD_KEY, ACTION_KEY
from torchrl.envs.transforms import ActionChunkTransform

from torchrl_grrl.data.dataset import EPISODE_KEY, TrajectoryDataset
from torchrl_grrl.modules.heads import full_chunk_head_only
from torchrl_grrl.value import CategoricalSupport

__all__ = [
    "progress_from_logits",
    "ProgressScorer",
    "progress_mc_error",
    "window_max_drop",
    "suboptimal_mask",
    "filter_dataset",
    "FilteredChunkSampler",
    "PROGRESS_KEY",
    "PROGRESS_READINGS",
    "DROP_KEY",
    "SUBOPTIMAL_KEY",
]

PROGRESS_KEY = "progress"
DROP_KEY = "progress_drop"
#: how ``ρ`` reads a categorical critic's distribution: its mean (the paper's progress) or its mean given that
#: the return is above the lowest atom (given success, :meth:`CategoricalSupport.mean_above_min`)
PROGRESS_READINGS = ("mean", "given_success")
SUBOPTIMAL_KEY = "suboptimal"


def progress_from_logits(
    logits: torch.Tensor, support: CategoricalSupport, action_is_pad: torch.Tensor | None = None,
    *, reading: str = "mean",
) -> torch.Tensor:
    """``ρ = support.mean(logits[..., j, :])`` on the full-chunk head ``j``.

    ``j = H - 1`` (the last head), or, given the pad mask, the last *valid*
    head: a chunk that runs past the episode end is the chunk of its valid
    prefix (the end is absorbing), and the padded heads get no training loss,
    so their outputs are not estimates of anything.

    Args:
        logits: ``[*B, H, num_atoms]`` per-head logits, or ``[*B, num_atoms]``
            for a single-head critic.
        action_is_pad (Tensor, optional): ``[*B, H]``, ``True`` = padded.

    Keyword Args:
        reading (str): ``"mean"`` (default, the paper's progress: the expected
            discounted success) or ``"given_success"``: the mean of the
            distribution above its lowest atom
            (:meth:`~torchrl_grrl.value.CategoricalSupport.mean_above_min`), the
            discounted success if the episode succeeds. The first mixes the
            chance of failing with the time still to go; the second measures
            the time alone, so a failed attempt that costs time is a drop even
            where the chance of failing hardly moves.

    Examples:
        >>> support = CategoricalSupport(num_atoms=3)
        >>> logits = torch.tensor([[0.0, 0.0, 0.0], [-1e4, -1e4, 0.0]])  # head 0, head 1
        >>> progress_from_logits(logits, support)
        tensor(1.)
    """
    if logits.shape[-1] != support.num_atoms:
        raise ValueError(
            f"progress_from_logits: expected a trailing dim of num_atoms={support.num_atoms}, "
            f"got {tuple(logits.shape)}."
        )
    if reading not in PROGRESS_READINGS:
        raise ValueError(f"progress_from_logits: reading must be one of {PROGRESS_READINGS}, got {reading!r}.")
    read = support.mean if reading == "mean" else support.mean_above_min
    if logits.ndim < 2:
        return read(logits)
    return read(_select_head(logits, action_is_pad))


def _select_head(values: torch.Tensor, action_is_pad: torch.Tensor | None) -> torch.Tensor:
    """``values[..., j, :]`` with ``j`` the last valid head (``H - 1`` without a mask)."""
    if action_is_pad is None:
        return values[..., -1, :]
    H = values.shape[-2]
    if action_is_pad.shape[-1] != H:
        raise ValueError(
            f"progress: action_is_pad has {action_is_pad.shape[-1]} heads, the values {H}."
        )
    valid = (~action_is_pad.bool()).long().sum(-1).clamp(min=1)  # the first action is always real
    index = (valid - 1).reshape(*valid.shape, 1, 1).expand(*valid.shape, 1, values.shape[-1])
    return values.gather(-2, index.to(values.device)).squeeze(-2)


class ProgressScorer:
    """Score every transition of a dataset with a progress model.

    The dataset's own chunk at every step is built with
    :class:`~torchrl.envs.transforms.ActionChunkTransform` on blocks of
    consecutive rows (plus ``H - 1`` rows of look-ahead), cut at episode ends
    (``("next", "done")``) exactly as in training, so each block costs one
    batched forward pass. That pass runs inside
    :func:`~torchrl_grrl.modules.full_chunk_head_only`: a critic that takes the
    hint computes only its full-chunk head (a per-head critic one MLP pass
    instead of ``H``), and with ``head="last_valid"`` the few chunks an episode
    end cuts are scored again with every head.

    Args:
        model (TensorDictModuleBase): reads observation keys (and usually the
            chunk and its pad mask), writes ``value`` (see ``support``).

    Keyword Args:
        chunk_size (int): ``H``.
        support (CategoricalSupport, optional): if given, ``value`` holds logits
            ``[*B, H, num_atoms]`` (or ``[*B, num_atoms]``) and
            ``ρ = support.mean`` of the full-chunk head; if ``None``, ``value``
            holds a scalar per step (``[*B]``, ``[*B, 1]``, or ``[*B, H, 1]``
            per head): a scalar critic or a regression model.
        head (str): which head is the full chunk when the chunk runs past the
            episode end: ``"last_valid"`` (default, see
            :func:`progress_from_logits`) or ``"last"`` (index ``H - 1``
            always).
        reading (str): how ``ρ`` reads the logits, ``"mean"`` (default) or
            ``"given_success"`` (see :func:`progress_from_logits`); only with
            ``support``.
        block_size (int): rows per forward pass. Defaults to 4096.
        device (torch.device, optional): where the model runs. Defaults to
            the device of its first parameter (CPU without parameters).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> support = CategoricalSupport(num_atoms=11)
        >>> critic = TensorDictModule(
        ...     lambda s, c: torch.zeros(*s.shape[:-1], c.shape[-2], 11),
        ...     in_keys=[("observation", "state"), ("vla_action", "chunk")],
        ...     out_keys=["state_action_value_logits"])
        >>> scorer = ProgressScorer(critic, chunk_size=4, support=support)
        >>> td = TensorDict({("observation", "state"): torch.randn(6, 3), "action": torch.randn(6, 2),
        ...                  ("next", "done"): torch.tensor([0, 0, 1, 0, 0, 1]).bool().unsqueeze(-1)}, [6])
        >>> scorer.score(td)  # uniform distributions on [0, 1]
        tensor([0.5000, 0.5000, 0.5000, 0.5000, 0.5000, 0.5000])
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read and written (``scorer.set_keys(name=key)``).

        Attributes:
            action (NestedKey): per-step action. Defaults to ``"action"``.
            chunk (NestedKey): chunk given to the model. Defaults to ``("vla_action", "chunk")``.
            action_is_pad (NestedKey): its pad mask. Defaults to ``"action_is_pad"``.
            done (NestedKey): episode end, under ``"next"``. Defaults to ``"done"``.
            value (NestedKey): the model's output. Defaults to ``"state_action_value_logits"``.
        """

        action: NestedKey = ACTION_KEY
        chunk: NestedKey = ACTION_CHUNK_KEY
        action_is_pad: NestedKey = ACTION_IS_PAD_KEY
        done: NestedKey = "done"
        value: NestedKey = "state_action_value_logits"

    default_keys = _AcceptedKeys

    def __init__(
        self,
        model: TensorDictModuleBase,
        *,
        chunk_size: int,
        support: CategoricalSupport | None = None,
        head: str = "last_valid",
        reading: str = "mean",
        block_size: int = 4096,
        device: torch.device | str | None = None,
    ):
        if chunk_size < 1 or block_size < 1:
            raise ValueError(
                f"ProgressScorer: chunk_size and block_size must be >= 1, got {chunk_size}, {block_size}."
            )
        if head not in ("last_valid", "last"):
            raise ValueError(f"ProgressScorer: head must be 'last_valid' or 'last', got {head!r}.")
        if reading not in PROGRESS_READINGS:
            raise ValueError(f"ProgressScorer: reading must be one of {PROGRESS_READINGS}, got {reading!r}.")
        if reading != "mean" and support is None:
            raise ValueError(f"ProgressScorer: reading={reading!r} reads a categorical distribution; pass support= "
                             "(a scalar model's value has only its mean).")
        self.head = head
        self.reading = reading
        self.model = model
        self.chunk_size = int(chunk_size)
        self.support = support
        self.block_size = int(block_size)
        if device is None:
            p = next(iter(model.parameters()), None) if hasattr(model, "parameters") else None
            device = p.device if p is not None else torch.device("cpu")
        self.device = torch.device(device)
        self.tensor_keys = self._AcceptedKeys()
        self._make_chunker()

    def set_keys(self, **kwargs) -> "ProgressScorer":
        for k, v in kwargs.items():
            if not hasattr(self.tensor_keys, k):
                raise ValueError(f"ProgressScorer.set_keys: unknown key {k!r}.")
            setattr(self.tensor_keys, k, unravel_key(v))
        self._make_chunker()
        return self

    def _make_chunker(self):
        k = self.tensor_keys
        self._chunker = ActionChunkTransform(
            self.chunk_size, action_key=k.action, chunk_key=k.chunk, pad_key=k.action_is_pad,
            done_key=k.done,
        )

    def _progress(self, out: torch.Tensor, n: int, pad: torch.Tensor) -> torch.Tensor:
        pad = pad if self.head == "last_valid" else None
        if self.support is not None:
            if out.shape[:1] != (n,):
                raise ValueError(
                    f"ProgressScorer: {self.tensor_keys.value!r} has shape {tuple(out.shape)}; "
                    f"expected [{n}, (H,) num_atoms]."
                )
            return progress_from_logits(out, self.support, pad if out.ndim == 3 else None, reading=self.reading)
        flat = out.reshape(n, -1)
        if out.ndim == 3 and out.shape[-1] == 1:  # [n, H, 1]: per-head scalars
            return _select_head(out, pad)[:, 0]
        if flat.shape[1] != 1:
            raise ValueError(
                f"ProgressScorer: with support=None the model must write one value per step at "
                f"{self.tensor_keys.value!r}, got shape {tuple(out.shape)} (pass support= for logits)."
            )
        return flat[:, 0]

    @torch.no_grad()
    def score(self, rows: TensorDictBase, *, num_scored: int | None = None) -> torch.Tensor:
        """ρ for the first ``num_scored`` of ``rows`` (consecutive TED rows, ``[N]``)."""
        n = rows.shape[0] if num_scored is None else int(num_scored)
        k = self.tensor_keys
        if ("next", k.done) not in rows.keys(True):
            raise KeyError(f"ProgressScorer: rows need ('next', {k.done!r}) to cut chunks at episode ends.")
        window = TensorDict(
            {k.action: rows.get(k.action), ("next", k.done): rows.get(("next", k.done))},
            batch_size=rows.batch_size,
        ).unsqueeze(0)
        window = self._chunker(window)[0]
        inputs = rows[:n].exclude(k.value).clone(False)
        inputs.set(k.chunk, window.get(k.chunk)[:n])
        inputs.set(k.action_is_pad, window.get(k.action_is_pad)[:n])
        inputs = inputs.to(self.device)
        was_training = getattr(self.model, "training", False)
        if hasattr(self.model, "eval"):
            self.model.eval()
        try:
            rho = self._score_inputs(inputs, n)
        finally:
            if was_training:
                self.model.train()
        return rho.float().cpu()

    def _output(self, inputs: TensorDictBase) -> torch.Tensor:
        out = self.model(inputs).get(self.tensor_keys.value, None)
        if out is None:
            raise KeyError(f"ProgressScorer: the model did not write {self.tensor_keys.value!r}.")
        return out

    def _score_inputs(self, inputs: TensorDictBase, n: int) -> torch.Tensor:
        """ρ of ``n`` chunked rows: the full-chunk head alone where the critic can skip the others."""
        pad = inputs.get(self.tensor_keys.action_is_pad)
        # most chunks read their last head; a per-head critic then makes one pass instead of H
        with full_chunk_head_only():
            out = self._output(inputs)
        single = out.ndim == 3 and out.shape[-2] == 1 < self.chunk_size  # the critic took the hint
        rho = self._progress(out, n, None if single else pad)
        if single and self.head == "last_valid":
            # chunks cut by an episode end read an earlier head: those rows again, with every head
            cut = pad.any(-1).nonzero().squeeze(-1)
            if cut.numel():
                rows = inputs.exclude(self.tensor_keys.value)[cut]
                rho[cut] = self._progress(self._output(rows), cut.numel(), pad[cut])
        return rho

    def iter_scores(self, dataset: TrajectoryDataset) -> Iterator[tuple[int, torch.Tensor]]:
        """``(start_row, ρ_block)`` over the dataset, one block in memory at a time."""
        n = len(dataset)
        for start, rows in dataset.iter_blocks(self.block_size, lookahead=self.chunk_size - 1):
            yield start, self.score(rows, num_scored=min(self.block_size, n - start))

    def __call__(self, dataset: TrajectoryDataset, *, key: NestedKey = PROGRESS_KEY) -> torch.Tensor:
        """Score the whole dataset and store ``ρ`` as the annotation ``key`` (atomically)."""
        return dataset.write_annotation(key, self.iter_scores(dataset), dtype=torch.float32)


def progress_mc_error(
    scorer: ProgressScorer,
    dataset: TrajectoryDataset,
    trajectories,
    *,
    gamma: float,
    reward_key: NestedKey = ("next", "reward"),
    done_key: NestedKey = ("next", "done"),
) -> dict[str, Any]:
    r"""How far ``ρ`` is from the discounted Monte-Carlo return on the given trajectories.

    Per step ``t`` of each trajectory the target is the Monte-Carlo return
    ``G_t = r_t + γ (1 - d_t) G_{t+1}``
    (:func:`~torchrl_grrl.data.hindsight.discounted_return`). With the
    paper's sparse reward (``r_{T-1} = I(τ)``, 0 elsewhere) that is the
    discounted success

    .. math::

        G_t = \gamma^{T-1-t}\, \mathbb{I}(\tau), \qquad t = 0..T-1,

    the success discounted from step ``t`` to the terminal step: what a
    chunk critic's full-chunk head should give for the data's own chunk
    ``a[t:t+H]`` (the chunk-level reward sums to the same value, so the
    target is the same whether the critic is step- or chunk-level).

    Args:
        scorer (ProgressScorer): the progress model (``ρ`` as in the filter).
        dataset (TrajectoryDataset): the data.
        trajectories (iterable of int): which trajectories (e.g. held-out
            successful demonstrations).

    Keyword Args:
        gamma (float): the critic's discount.

    Returns:
        ``{"mae": pooled mean |ρ_t - G_t| over every step, "per_trajectory":
        [mae of each], "max_abs": the largest |ρ_t - G_t|, "steps": n,
        "trajectories": [the indices]}``; ``mae`` is ``nan`` without steps.
    """
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"progress_mc_error: gamma must be in [0, 1], got {gamma}.")
    from torchrl_grrl.data.hindsight import discounted_return

    indices = [int(i) for i in trajectories]
    total, steps, worst, per = 0.0, 0, 0.0, []
    for i in indices:
        traj = dataset.trajectory(i)
        T = traj.shape[0]
        reward = traj.get(reward_key).reshape(T).float()
        done = traj.get(done_key).reshape(T).bool()
        target = discounted_return(reward, done, gamma)
        err = (scorer.score(traj) - target).abs()
        per.append(float(err.mean()))
        total += float(err.sum())
        steps += T
        worst = max(worst, float(err.max()))
    return {"mae": total / steps if steps else float("nan"), "per_trajectory": per, "max_abs": worst,
            "steps": steps, "trajectories": indices}


def window_max_drop(rho: torch.Tensor, episode: torch.Tensor, horizon: int) -> torch.Tensor:
    """``drop_t = max_{t <= i <= j < t+H, same episode} (ρ_i - ρ_j)`` for every ``t``.

    Args:
        rho (Tensor): ``[N]`` progress of consecutive rows.
        episode (Tensor): ``[N]`` episode id of each row (windows stop where it changes).
        horizon (int): window length ``H``.

    Examples:
        >>> rho = torch.tensor([0.1, 0.5, 0.2, 0.6, 0.7])
        >>> window_max_drop(rho, torch.zeros(5, dtype=torch.long), 3)
        tensor([0.3000, 0.3000, 0.0000, 0.0000, 0.0000])
    """
    if rho.shape != episode.shape or rho.ndim != 1:
        raise ValueError(
            f"window_max_drop: rho and episode must be [N] alike, got {tuple(rho.shape)}, {tuple(episode.shape)}."
        )
    if horizon < 1:
        raise ValueError(f"window_max_drop: horizon must be >= 1, got {horizon}.")
    n = rho.shape[0]
    running_max = rho.clone()
    drop = torch.zeros_like(rho)
    alive = torch.ones(n, dtype=torch.bool)
    for j in range(1, horizon):
        idx = torch.arange(n) + j
        inside = idx < n
        idx = idx.clamp(max=n - 1)
        alive = alive & inside & (episode[idx] == episode)
        r = rho[idx]
        running_max = torch.where(alive, torch.maximum(running_max, r), running_max)
        drop = torch.where(alive, torch.maximum(drop, running_max - r), drop)
    return drop


def suboptimal_mask(rho: torch.Tensor, episode: torch.Tensor, horizon: int, delta: float) -> torch.Tensor:
    """``drop_t > δ`` (see :func:`window_max_drop`): ``True`` = suboptimal, excluded from BC."""
    if delta < 0:
        raise ValueError(f"suboptimal_mask: delta must be >= 0, got {delta}.")
    return window_max_drop(rho, episode, horizon) > delta


def filter_dataset(
    dataset: TrajectoryDataset,
    *,
    horizon: int,
    delta: float,
    progress_key: NestedKey = PROGRESS_KEY,
    mask_key: NestedKey = SUBOPTIMAL_KEY,
    drop_key: NestedKey | None = DROP_KEY,
    block_size: int = 1 << 16,
) -> torch.Tensor:
    """Compute the δ-drop mask from a stored progress column and store it (and the drops).

    Streams over the dataset in blocks with ``H - 1`` rows of overlap.

    Returns:
        the stored mask (memory-mapped ``[N]`` bool, ``True`` = suboptimal).
    """
    rho_all = dataset.annotation(progress_key)
    episode_all = dataset.data.get(EPISODE_KEY)
    n = len(dataset)

    def drops():
        for start in range(0, n, block_size):
            stop = min(n, start + block_size)
            end = min(n, stop + horizon - 1)
            d = window_max_drop(rho_all[start:end].clone(), episode_all[start:end].clone(), horizon)
            yield start, d[: stop - start]

    if drop_key is not None:
        stored = dataset.write_annotation(drop_key, drops(), dtype=torch.float32)
        dataset.write_annotation(
            mask_key, ((s, stored[s : s + block_size] > delta) for s in range(0, n, block_size)),
            dtype=torch.bool,
        )
    else:
        dataset.write_annotation(mask_key, ((s, d > delta) for s, d in drops()), dtype=torch.bool)
    return dataset.annotation(mask_key)


class FilteredChunkSampler(Sampler):
    """Sample steps whose mask is ``False``, with their chunk gathered from storage.

    For filtered behaviour cloning: the sampled rows are the kept steps only
    (the mask column, e.g. ``"suboptimal"``, is read from the storage, or
    given); for each the chunk ``a[t:t+H]`` is gathered from the storage's
    action column, cut at the episode end and padded by repeating the last
    action (the :class:`~torchrl.envs.transforms.ActionChunkTransform`
    convention), and returned with its pad mask. Nothing is copied but the
    sampled rows. Episodes are contiguous runs of rows in write order: in a
    full ring storage whose writer has wrapped, that order starts after the
    last written row (TorchRL's ``_last_cursor_index``, as
    :class:`~torchrl.data.SliceSampler` reads it), so an episode written
    across the wrap point keeps its chunks whole.

    The chunk and the pad mask are sampler outputs, which
    :class:`~torchrl.data.TensorDictReplayBuffer` attaches to the batch *after*
    its transforms have run: a transform that must see the chunk (e.g.
    :class:`~torchrl_grrl.data.MirrorTransform`) goes on ``rb.sample()``'s output.

    Keyword Args:
        chunk_size (int): ``H``.
        mask_key (NestedKey or None): storage column, ``True`` = excluded.
            ``None``: every step is kept. Defaults to ``"suboptimal"``.
        mask (Tensor, optional): an explicit ``[N]`` mask instead of ``mask_key``.
        cut_at_excluded (bool): also end a kept step's chunk before the first
            excluded step after it (padded and masked as at an episode end), so
            that a kept start never teaches the actions of excluded steps (e.g.
            the aimed-off move that follows a line-up in a failed attempt).
            ``False``: chunks run on through excluded steps to the episode end.
            Defaults to ``False``.
        episode_key (NestedKey): storage column of episode ids. Defaults to ``"episode"``.
        action_key, chunk_key, pad_key (NestedKey): defaults to ``"action"``,
            ``("vla_action", "chunk")``, ``"action_is_pad"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> data = TensorDict({"action": torch.arange(6.0).unsqueeze(-1),
        ...                    "episode": torch.tensor([0, 0, 0, 1, 1, 1]),
        ...                    "suboptimal": torch.tensor([1, 1, 0, 1, 1, 1]).bool()}, [6])
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(6),
        ...                             sampler=FilteredChunkSampler(chunk_size=2), batch_size=3)
        >>> _ = rb.extend(data)
        >>> s = rb.sample()
        >>> s["index"].tolist(), s["vla_action", "chunk"][0].flatten().tolist(), s["action_is_pad"][0].tolist()
        ([2, 2, 2], [2.0, 2.0], [False, True])
    """

    requires_shared_state = False

    def __init__(
        self,
        *,
        chunk_size: int,
        mask_key: NestedKey | None = SUBOPTIMAL_KEY,
        mask: torch.Tensor | None = None,
        cut_at_excluded: bool = False,
        episode_key: NestedKey = EPISODE_KEY,
        action_key: NestedKey = ACTION_KEY,
        chunk_key: NestedKey = ACTION_CHUNK_KEY,
        pad_key: NestedKey = ACTION_IS_PAD_KEY,
    ):
        if chunk_size < 1:
            raise ValueError(f"FilteredChunkSampler: chunk_size must be >= 1, got {chunk_size}.")
        self.chunk_size = int(chunk_size)
        self.mask_key = None if mask_key is None else unravel_key(mask_key)
        self.mask = None if mask is None else torch.as_tensor(mask, dtype=torch.bool)
        self.cut_at_excluded = bool(cut_at_excluded)
        self.episode_key = unravel_key(episode_key)
        self.action_key = unravel_key(action_key)
        self.chunk_key = unravel_key(chunk_key)
        self.pad_key = unravel_key(pad_key)
        self._cache: dict[str, Any] = {}

    def _index(self, storage: Storage):
        n = len(storage)
        # a full ring storage keeps its length when rows are overwritten: the revision tells
        stamp = (getattr(storage, "_mutation_revision", None), n)
        cache = self._cache
        if cache and cache["storage"] is storage and cache["mask"] is self.mask and cache["stamp"] == stamp:
            return cache["valid"], cache["end"]
        if not isinstance(storage, TensorStorage):
            raise TypeError(f"FilteredChunkSampler needs a TensorStorage, got {type(storage)}.")
        data = storage[:n]
        episode = data.get(self.episode_key, None)
        if episode is None:
            raise KeyError(f"FilteredChunkSampler: storage has no {self.episode_key!r} column.")
        episode = episode.reshape(n).clone()
        if self.mask is not None:
            if self.mask.shape != (n,):
                raise ValueError(
                    f"FilteredChunkSampler: mask has shape {tuple(self.mask.shape)}, storage has {n} rows."
                )
            excluded = self.mask
        elif self.mask_key is not None:
            excluded = data.get(self.mask_key, None)
            if excluded is None:
                raise KeyError(
                    f"FilteredChunkSampler: storage has no {self.mask_key!r} column (run filter_dataset first, "
                    "or pass mask_key=None to keep every step)."
                )
            excluded = excluded.reshape(n).bool().clone()
        else:
            excluded = torch.zeros(n, dtype=torch.bool)
        order = self._write_order(storage, n)
        if order is not None:  # work in write order; map the rows back at the end
            episode, excluded = episode[order], excluded[order]
        valid = (~excluded).nonzero().flatten()
        # last row of each row's episode (episodes are contiguous runs)
        change = torch.ones(n, dtype=torch.bool)
        change[:-1] = episode[1:] != episode[:-1]
        last = change.nonzero().flatten()
        run = torch.cumsum(torch.cat([torch.zeros(1, dtype=torch.long), change[:-1].long()]), 0)
        end = last[run]
        if self.cut_at_excluded and excluded.any():
            # the first excluded row at or after each row (n: none); a kept row's chunk stops just before it
            at = torch.where(excluded, torch.arange(n), torch.full((n,), n))
            first_excluded = torch.flip(torch.cummin(torch.flip(at, [0]), 0).values, [0])
            end = torch.minimum(end, first_excluded - 1)
        self._cache = {"storage": storage, "mask": self.mask, "stamp": stamp, "valid": valid, "end": end,
                       "order": order}
        return valid, end

    @staticmethod
    def _write_order(storage: Storage, n: int) -> torch.Tensor | None:
        """Storage rows in write order (oldest first) where a full ring has wrapped; ``None``: storage order."""
        cursor = getattr(storage, "_last_cursor_index", None) if getattr(storage, "_is_full", False) else None
        if cursor is None or int(cursor) == n - 1:
            return None
        return (torch.arange(n) + int(cursor) + 1) % n

    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        valid, end = self._index(storage)
        order = self._cache["order"]
        if valid.numel() == 0:
            raise RuntimeError("FilteredChunkSampler: every step is masked out; nothing to sample.")
        t = valid[torch.randint(valid.numel(), (batch_size,), generator=self._rng)]
        offsets = t.unsqueeze(-1) + torch.arange(self.chunk_size)
        stop = end[t].unsqueeze(-1)
        pad = offsets > stop
        rows = torch.minimum(offsets, stop)
        if order is not None:  # positions in write order -> storage rows
            t, rows = order[t], order[rows]
        actions = storage[:len(storage)].get(self.action_key)
        chunk = actions[rows]
        return t, {self.chunk_key: chunk, self.pad_key: pad}

    def _sampleable_count(self, storage: Storage, batch_size: int) -> int:
        return int(self._index(storage)[0].numel()) if len(storage) else 0

    def _empty(self):
        self._cache = {}

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        return

    def dumps(self, path):
        return

    def loads(self, path):
        return

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(chunk_size={self.chunk_size}, mask_key={self.mask_key!r}, "
                f"cut_at_excluded={self.cut_at_excluded})")
