"""Off-policy + on-policy replay for online steering (paper Sec. 3.3).

"We maintain an off-policy buffer and an on-policy buffer, and sample batches
from them evenly. Before training starts, we warm up the off-policy buffer
with online rollouts of offline-trained checkpoints. We intentionally choose
not to mix teleoperated trajectories into the buffer. The on-policy buffer
only stores trajectories generated from the two most recent checkpoints, and
the stale data is pushed into the off-policy buffer."

:class:`DualReplayBuffer` holds two TorchRL
:class:`~torchrl.data.TensorDictReplayBuffer` s, each with a
:class:`~torchrl.data.SliceSampler` (``traj_key="episode"``,
``output_layout="batch_time"``, ``span=True``), so every sample is a
``[B, T]`` batch of slices that never cross an episode boundary and cover
every step equally often; :class:`MarkSliceEnds` marks each row's last real
step done/truncated so that
:class:`~torchrl.envs.transforms.ActionChunkTransform` chunk targets stop at
the slice end and never read the padding. Half of the slices come from each
buffer.

Why not :class:`~torchrl.data.ReplayBufferEnsemble`: in torchrl 0.15 its
``_sample`` cannot merge the sampler infos of ``output_layout="batch_time"``
slice samplers (``RuntimeError: the Tensor mask has shape [2, B, T] which is
incompatible with the batch-size [2, B, T, 1]``), and its stacked ``[2, B/2,
T]`` output would need a reshape anyway; two member buffers and one
``torch.cat`` are the same thing without the extra bookkeeping. A sample calls the members' samplers and
storages directly (what their own ``sample`` does, without its per-call locking and info handling), the
samplers keep their episode boundaries until their storage changes, and both members' slices are indexed
in one pass straight into the output: the same slices as the members' own ``sample`` calls concatenated,
at about one single buffer's cost.
"""
from __future__ import annotations

from typing import Callable

import torch
from tensordict import is_leaf_nontensor, is_non_tensor, NonTensorStack, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import LazyTensorStorage, SliceSampler, Storage, TensorDictReplayBuffer, TensorStorage
from torchrl.data.vla import INSTRUCTION_KEY
from torchrl.envs.transforms import Transform

from torchrl_grrl.data.dataset import EPISODE_KEY, LABEL_KEY, TrajectoryDataset

__all__ = ["DualReplayBuffer", "MarkSliceEnds", "VERSION_KEY", "ON_POLICY_KEY"]

#: per-step version of the policy that produced the data
VERSION_KEY = "policy_version"
#: per-sample flag: the slice came from the on-policy buffer
ON_POLICY_KEY = "on_policy"


class MarkSliceEnds(Transform):
    """Mark the end of every sampled slice as done (and truncated), like the flat ``SliceSampler``.

    With ``output_layout="batch_time"`` a row shorter than ``slice_len`` (a
    short episode, or a slice overhanging an episode with ``span=True``) is
    padded by repeating its last real transition, which may not be done; a
    done-aware :class:`~torchrl.envs.transforms.ActionChunkTransform` would
    then read the repeats as real future actions. Setting
    ``("next", "done")`` and ``("next", "truncated")`` at
    ``("collector", "slice_end")`` (the last real step of each row) cuts the
    chunks there. ``truncated`` (not ``terminated``) keeps bootstrapping right.

    Apply it to the output of ``rb.sample()``, not as a replay-buffer
    transform: ``TensorDictReplayBuffer`` attaches the sampler's
    ``("collector", ...)`` entries after its transforms have run.

    Keyword Args:
        slice_end_key (NestedKey): defaults to ``("collector", "slice_end")``.
        done_keys (sequence of NestedKey): set to ``True`` at the slice end.
            Defaults to ``(("next", "done"), ("next", "truncated"))``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("next", "done"): torch.zeros(1, 3, 1, dtype=torch.bool),
        ...                  ("collector", "slice_end"): torch.tensor([[False, True, False]])}, [1, 3])
        >>> MarkSliceEnds()(td)["next", "truncated"].flatten().tolist()
        [False, True, False]
    """

    def __init__(self, *, slice_end_key: NestedKey = ("collector", "slice_end"),
                 done_keys=(("next", "done"), ("next", "truncated"))):
        super().__init__()
        self.slice_end_key = slice_end_key
        self.done_keys = list(done_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        end = tensordict.get(self.slice_end_key, None)
        if end is None:
            raise KeyError(
                f"MarkSliceEnds: samples have no {self.slice_end_key!r}; use "
                "SliceSampler(output_layout='batch_time')."
            )
        end = end.reshape(tensordict.batch_size).bool()
        for key in self.done_keys:
            old = tensordict.get(key, None)
            if old is None:
                tensordict.set(key, end.unsqueeze(-1).clone())
            else:
                tensordict.set(key, old | end.reshape(old.shape))
        return tensordict

    _call = forward


class _BoundaryCachingSliceSampler(SliceSampler):
    """A :class:`~torchrl.data.SliceSampler` that keeps its trajectory boundaries until the storage changes.

    With ``traj_key`` the stock sampler re-reads the whole episode column (``storage[:][traj_key]``, a
    tensordict pass over every key) on each call before it finds its boundaries in TorchRL's cache; here
    the boundaries are reused for as long as the storage's mutation revision and length are those they
    were computed at (every write, ``empty`` and ``loads`` bump the revision), so a sample costs the slice
    draw alone.
    """

    def _get_stop_and_length(self, storage, fallback=True):
        stamp = (id(storage), storage._mutation_revision, len(storage))
        cached = self._cache.get("grrl-boundaries")
        if cached is not None and cached[0] == stamp:
            return cached[1]
        vals = super()._get_stop_and_length(storage, fallback)
        self._cache["grrl-boundaries"] = (stamp, vals)
        return vals


class DualReplayBuffer:
    """An off-policy and an on-policy buffer of trajectory slices, sampled evenly.

    Data are tagged with the policy version that produced them
    (``"policy_version"``). The on-policy buffer keeps only the
    ``num_recent_versions`` most recent versions; when a newer version
    arrives, the older data move to the off-policy buffer (also when the
    on-policy buffer runs out of room: whole episodes, oldest first). The
    off-policy buffer is a FIFO ring of fixed capacity and can be
    warm-started from rollouts of the offline policy
    (:meth:`warm_start`). Teleoperated demonstrations are refused unless
    ``allow_teleop=True``.

    Keyword Args:
        slice_len (int): steps per slice ``T`` (e.g. chunk size + 1 for a
            chunk target and its bootstrap observation).
        off_policy_capacity (int): transitions in the off-policy buffer.
        on_policy_capacity (int): transitions in the on-policy buffer.
        num_recent_versions (int): versions kept on-policy. Defaults to ``2``.
        transform (Transform, optional): applied to the concatenated ``[B, T]``
            batch, e.g. ``Compose(MirrorTransform(sym, p=0.5),
            ActionChunkTransform(H))``.
        storage_factory (callable): ``capacity -> Storage``, a one-dimensional
            :class:`~torchrl.data.TensorStorage` (the buffer stores steps in a flat
            row order; :class:`~torchrl.data.SliceSampler` needs tensordict storage).
            Defaults to :class:`~torchrl.data.LazyTensorStorage`; pass
            ``lambda n: LazyMemmapStorage(n, scratch_dir=...)`` for disk.
        strict_length (bool): passed to :class:`~torchrl.data.SliceSampler`;
            ``False`` (default) keeps episodes shorter than ``slice_len``,
            padded and flagged in ``("collector", "mask")``.
        span (bool): passed to :class:`~torchrl.data.SliceSampler`. ``True``
            (default) lets slices overhang the episode start and end (the
            overhang is padded and flagged), so every step is sampled equally
            often; without it a step ``k`` steps from an episode end is covered
            by only ``k + 1`` of the slice starts, and the terminal transition,
            which carries the sparse success reward, is sampled about
            ``slice_len`` times less often than a middle step.
        allow_teleop (bool): accept ``source="teleop"`` data. Defaults to ``False``.
        generator (torch.Generator, optional): seeds both samplers.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.envs.transforms import ActionChunkTransform
        >>> def episode(T):
        ...     return TensorDict({
        ...         "observation": torch.randn(T, 3), "action": torch.randn(T, 2),
        ...         ("next", "done"): torch.arange(T).eq(T - 1).unsqueeze(-1),
        ...     }, [T])
        >>> rb = DualReplayBuffer(slice_len=4, off_policy_capacity=1000, on_policy_capacity=100,
        ...                       transform=ActionChunkTransform(3))
        >>> rb.warm_start(torch.cat([episode(10) for _ in range(5)]), policy_version=0)
        50
        >>> for version in (1, 2, 3):
        ...     rb.extend(torch.cat([episode(10), episode(10)]), policy_version=version)
        >>> rb.on_policy_versions
        [2, 3]
        >>> sample = rb.sample(8)  # 8 slices of 4 steps
        >>> sample.batch_size, sample["vla_action", "chunk"].shape, int(sample["on_policy"][:, 0].sum())
        (torch.Size([8, 4]), torch.Size([8, 4, 3, 2]), 4)
    """

    def __init__(
        self,
        *,
        slice_len: int,
        off_policy_capacity: int,
        on_policy_capacity: int,
        num_recent_versions: int = 2,
        transform: Transform | None = None,
        storage_factory: Callable[[int], Storage] | None = None,
        strict_length: bool = False,
        span: bool = True,
        allow_teleop: bool = False,
        done_key: NestedKey = ("next", "done"),
        generator: torch.Generator | None = None,
    ):
        if slice_len < 1:
            raise ValueError(f"DualReplayBuffer: slice_len must be >= 1, got {slice_len}.")
        if num_recent_versions < 1:
            raise ValueError(
                f"DualReplayBuffer: num_recent_versions must be >= 1, got {num_recent_versions}."
            )
        if min(off_policy_capacity, on_policy_capacity) < slice_len:
            raise ValueError(
                "DualReplayBuffer: capacities must hold at least one slice, got "
                f"off={off_policy_capacity}, on={on_policy_capacity}, slice_len={slice_len}."
            )
        storage_factory = storage_factory or (lambda n: LazyTensorStorage(n))
        self.slice_len = int(slice_len)
        self.num_recent_versions = int(num_recent_versions)
        self.allow_teleop = bool(allow_teleop)
        self.done_key = done_key
        self.transform = transform
        self.on_policy_capacity = int(on_policy_capacity)

        def member(capacity):
            storage = storage_factory(int(capacity))
            if not isinstance(storage, TensorStorage) or getattr(storage, "ndim", 1) != 1:
                raise ValueError(
                    "DualReplayBuffer: storage_factory must return a one-dimensional TensorStorage (e.g. "
                    f"LazyTensorStorage(n) or LazyMemmapStorage(n)), got {type(storage).__name__}"
                    + (f" with ndim={storage.ndim}" if isinstance(storage, TensorStorage) else "") + "."
                )
            return TensorDictReplayBuffer(
                storage=storage,
                sampler=_BoundaryCachingSliceSampler(
                    slice_len=self.slice_len, traj_key=EPISODE_KEY, cache_values=True,
                    output_layout="batch_time", strict_length=strict_length, span=span,
                ),
                generator=generator,
            )

        self.off_policy = member(off_policy_capacity)
        self.on_policy = member(on_policy_capacity)
        self._next_episode = 0
        self._newest_versions: list[int] = []  # the num_recent_versions newest versions extended
        self._mark_ends = MarkSliceEnds()

    # ----------------------------------------------------------------- writing
    def _tag(self, data: TensorDictBase, policy_version: int) -> TensorDictBase:
        if data.ndim == 2:  # [num_envs, T] collector batches: rows are separate streams
            data = data.clone(False)
            last = torch.zeros(data.shape, dtype=torch.bool)
            last[:, -1] = True
            row_end = last.reshape(-1)
            data = data.reshape(-1)
        elif data.ndim == 1:
            data = data.clone(False)
            row_end = torch.zeros(data.shape, dtype=torch.bool)
            row_end[-1] = True
        else:
            raise ValueError(
                f"DualReplayBuffer: expected [N] or [num_envs, T] data, got {tuple(data.batch_size)}."
            )
        n = data.shape[0]
        done = data.get(self.done_key, None)
        given = data.get(EPISODE_KEY, None)
        if done is None and given is None:
            raise KeyError(
                f"DualReplayBuffer: data need {self.done_key!r} (or an {EPISODE_KEY!r} "
                "entry) to delimit episodes."
            )
        ends = row_end.clone()
        if done is not None:
            ends |= done.reshape(n, -1).any(-1)
        if given is not None:
            # a caller's ids only delimit episodes: they are renumbered, so that two batches that
            # each count from 0 do not become one episode in storage
            given = given.reshape(n)
            ends[:-1] |= given[1:] != given[:-1]
        # episode id of step i = number of ends strictly before i
        starts = torch.cat([torch.zeros(1, dtype=torch.long), ends[:-1].long().cumsum(0)])
        data.set(EPISODE_KEY, starts + self._next_episode)
        self._next_episode += int(starts[-1]) + 1
        data.set(VERSION_KEY, torch.full((n,), int(policy_version), dtype=torch.long))
        return data

    def _check_source(self, source: str) -> None:
        if source == "teleop" and not self.allow_teleop:
            raise ValueError(
                "DualReplayBuffer: teleoperated demonstrations are kept out of online "
                "replay (paper Sec. 3.3); build the buffer with allow_teleop=True to mix them in."
            )

    def extend(self, data: TensorDictBase, *, policy_version: int, source: str = "rollout") -> None:
        """Add rollouts of policy ``policy_version``.

        Data of one of the ``num_recent_versions`` newest versions extended so
        far go on-policy (pushing older versions off-policy); data of an older
        version go straight off-policy, whatever their size.

        Args:
            data (TensorDict): ``[N]`` consecutive steps (episodes delimited by
                ``("next", "done")`` and / or an ``"episode"`` entry, whose ids are
                renumbered: only where they change matters) or a
                ``[num_envs, T]`` collector batch.

        Keyword Args:
            policy_version (int): the version that produced ``data``.
            source (str): ``"rollout"`` or ``"teleop"``.
        """
        self._check_source(source)
        data = self._tag(data, policy_version)
        version = int(policy_version)
        # the newest versions extended so far, not those left on-policy: once overflow has moved a
        # version off-policy, a late batch of an older one must not count as recent
        recent = sorted({*self._newest_versions, version})[-self.num_recent_versions:]
        if version not in recent:
            self.off_policy.extend(data)
            return
        if data.shape[0] > self.on_policy_capacity:
            raise ValueError(
                f"DualReplayBuffer.extend: {data.shape[0]} transitions of policy version {version} exceed "
                f"the on-policy capacity {self.on_policy_capacity}."
            )
        self._newest_versions = recent
        self._rebalance(data, recent)

    def _on_policy_data(self) -> TensorDictBase:
        return self.on_policy.storage[: len(self.on_policy)]

    def _rebalance(self, new: TensorDictBase, recent: list[int]) -> None:
        old = self._on_policy_data().clone() if len(self.on_policy) else None
        if old is not None:
            keep = torch.isin(old[VERSION_KEY], torch.tensor(recent))
            stale = old[~keep]
            old = old[keep]
            # oldest first: by version, then by arrival (storage order is arrival order)
            order = torch.sort(old[VERSION_KEY], stable=True).indices
            old = old[order]
            overflow = len(old) + new.shape[0] - self.on_policy_capacity
            if overflow > 0:
                ep = old[EPISODE_KEY]
                # move whole episodes: cut after the episode holding row overflow-1
                cut = int((ep == ep[overflow - 1]).nonzero().max()) + 1
                stale = torch.cat([stale, old[:cut]]) if len(stale) else old[:cut]
                old = old[cut:]
            if len(stale):
                self.off_policy.extend(stale)
            self.on_policy.empty()
            if len(old):
                self.on_policy.extend(old)
        self.on_policy.extend(new)

    def warm_start(
        self,
        data: TensorDictBase | TrajectoryDataset,
        *,
        policy_version: int = 0,
        include_teleop: bool = False,
        instruction: bool = True,
    ) -> int:
        """Fill the off-policy buffer with rollouts of the offline policy.

        Args:
            data: rollouts (as for :meth:`extend`) or a
                :class:`~torchrl_grrl.data.dataset.TrajectoryDataset`, whose
                ``"teleop"`` trajectories are skipped unless ``include_teleop``.
                A dataset's trajectories come in as recorded: without its
                annotations (e.g. progress), its ``"suboptimal_label"`` and its
                episode ids, so that they hold the same entries as the online
                rollouts they are sampled with.

        Keyword Args:
            policy_version (int): version tag (a dataset trajectory's own
                ``policy_version`` takes precedence).
            include_teleop (bool): see above; also requires ``allow_teleop``.
            instruction (bool): with a dataset, store each trajectory's
                instruction (kept in its metadata) as a per-step
                ``"language_instruction"``, as a language-conditioned env's
                rollouts carry it. ``False`` for rollouts without one.
                Defaults to ``True``.

        Returns:
            the number of transitions added.
        """
        if include_teleop:
            self._check_source("teleop")
        if isinstance(data, TrajectoryDataset):
            added = 0
            for i, meta in enumerate(data.metadata):
                if meta.source == "teleop" and not include_teleop:
                    continue
                traj = data.trajectory(i, annotations=False).exclude(EPISODE_KEY, LABEL_KEY).clone()
                if instruction:
                    traj.set(INSTRUCTION_KEY, NonTensorStack.from_list([meta.instruction] * traj.shape[0]))
                version = meta.policy_version if meta.policy_version is not None else policy_version
                self.off_policy.extend(self._tag(traj, version))
                added += traj.shape[0]
            return added
        data = self._tag(data, policy_version)
        self.off_policy.extend(data)
        return data.shape[0]

    # ---------------------------------------------------------------- reading
    @property
    def on_policy_versions(self) -> list[int]:
        if not len(self.on_policy):
            return []
        return sorted(self._on_policy_data()[VERSION_KEY].unique().tolist())

    def __len__(self) -> int:
        return len(self.off_policy) + len(self.on_policy)

    def sample(self, num_slices: int, *, require_both: bool = False) -> TensorDictBase:
        """``num_slices`` slices ``[num_slices, slice_len]``: half off-policy, half on-policy.

        While one buffer is empty, all slices come from the other one (unless
        ``require_both=True``, which raises instead).
        """
        if num_slices < 1:
            raise ValueError(f"DualReplayBuffer.sample: num_slices must be >= 1, got {num_slices}.")
        T = self.slice_len
        ready = [len(rb) > 0 for rb in (self.off_policy, self.on_policy)]
        if not any(ready):
            raise RuntimeError("DualReplayBuffer.sample: both buffers are empty.")
        if all(ready):
            if num_slices % 2:
                raise ValueError(
                    f"DualReplayBuffer.sample: num_slices must be even to split evenly, got {num_slices}."
                )
            half = num_slices // 2
            out = self._draw_both(half * T)
            # the first half of the rows came off-policy
            on_policy = (torch.arange(out.shape[0]) >= out.shape[0] // 2)[:, None].expand(out.shape)
        else:
            if require_both:
                raise RuntimeError(
                    "DualReplayBuffer.sample: the "
                    f"{'off' if not ready[0] else 'on'}-policy buffer is empty (require_both=True)."
                )
            out = self._draw(self.off_policy if ready[0] else self.on_policy, num_slices * T)
            on_policy = torch.full(out.shape, not ready[0], dtype=torch.bool)
        out.set(ON_POLICY_KEY, on_policy)
        out = self._mark_ends(out)
        if self.transform is not None:
            out = self.transform(out)
        return out

    @staticmethod
    def _draw(member: TensorDictReplayBuffer, num_steps: int) -> TensorDictBase:
        """``member.sample(num_steps)`` without the buffer's per-call bookkeeping: its sampler draws the slices
        (the same call and random stream), its storage gathers them, and the sampler's infos (the slice mask
        and ends) and the index are set as the buffer sets them; the members have no transforms."""
        return DualReplayBuffer._assemble(member, *member.sampler.sample(member.storage, num_steps))

    def _draw_both(self, num_steps: int) -> TensorDictBase:
        """Half the steps from each member, gathered in one pass over their storages.

        The same slices as two :meth:`_draw` calls followed by ``torch.cat`` (the samplers draw in the same
        order from the same random stream), but each stored tensor is indexed straight into its place in the
        output: no per-member tensordict, no slicing of the storages to their length first (the sampled
        indices lie below it), no second copy by the concatenation. Non-tensor entries (an instruction per
        step) are gathered per member and concatenated. The storages are flat tensordicts
        (``__init__`` admits one-dimensional tensor storages only).
        """
        members = (self.off_policy, self.on_policy)
        drawn = [m.sampler.sample(m.storage, num_steps) for m in members]
        stores = [m.storage._storage for m in members]
        # a flat storage's slice index is a 1-tuple (one index per storage dimension)
        indices = [index[0] if isinstance(index, tuple) else index for index, _ in drawn]
        # non-tensor leaves (a per-step instruction) count: a stack of strings is no leaf by default
        keys = [set(st.keys(True, True, is_leaf=is_leaf_nontensor)) for st in stores]
        if keys[0] != keys[1]:
            raise KeyError(
                "DualReplayBuffer.sample: the off- and on-policy data hold different entries "
                f"(only off-policy: {sorted(map(str, keys[0] - keys[1]))}, only on-policy: "
                f"{sorted(map(str, keys[1] - keys[0]))}); extend both with the same keys."
            )
        i0, i1 = indices
        shape = (i0.shape[0] + i1.shape[0], *i0.shape[1:])

        def gather(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
            out = x.new_empty((*shape, *x.shape[1:]))
            torch.index_select(x, 0, i0.reshape(-1), out=out[: i0.shape[0]].view(-1, *x.shape[1:]))
            torch.index_select(y, 0, i1.reshape(-1), out=out[i0.shape[0]:].view(-1, *x.shape[1:]))
            return out

        out = stores[0].apply(gather, stores[1], batch_size=shape)  # tensors only: apply skips non-tensor data
        text = [key for key in keys[0] if is_non_tensor(stores[0].get(key))]
        if text:
            out.update(torch.cat([stores[0].select(*text)[i0], stores[1].select(*text)[i1]]))
        for key in drawn[0][1]:
            out.set(key, torch.cat((drawn[0][1][key], drawn[1][1][key])))
        out.set("index", torch.cat([torch.stack(index, -1) for index, _ in drawn]))
        return out

    @staticmethod
    def _assemble(member: TensorDictReplayBuffer, index, info) -> TensorDictBase:
        data = member.storage.get(index)
        for key, val in info.items():
            data.set(key, val)
        data.set("index", torch.stack(index, -1) if isinstance(index, tuple) else index)
        return data

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(off_policy={len(self.off_policy)}, on_policy="
                f"{len(self.on_policy)}, versions={self.on_policy_versions}, slice_len={self.slice_len})")
