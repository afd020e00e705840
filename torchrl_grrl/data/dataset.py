"""On-disk demonstration datasets in TorchRL's TED layout (paper Sec. 3.1).

A :class:`TrajectoryDataset` is a directory::

    root/
      manifest.json          the only file a reader trusts (replaced atomically)
      data-<generation>/     a memory-mapped TensorDict (``TensorDict.memmap``)
                             of capacity >= num_steps: all trajectories, end to
                             end, one row per transition (TED layout)
      annotations/<name>/    per-step columns added later (progress, filter mask)

Every write goes to a temporary name first and becomes visible through an
atomic ``os.replace`` of ``manifest.json`` (or an ``os.rename`` of the whole
directory for a new dataset):

* a new dataset is built in ``<root>.tmp-<id>`` with an uncommitted
  manifest, renamed to ``root``, and only then committed (manifest replaced),
  so a crash leaves nothing that loads;
* an append writes rows past the committed length (rows a reader never looks
  at) or, when the capacity is exhausted, into a fresh ``data-<generation+1>``
  directory, and only then replaces the manifest, so a crash leaves the
  previous dataset exactly as it was (plus, at worst, an unreferenced
  ``data-<generation+1>``, which the next growing append replaces);
* an annotation is filled in a temporary file and renamed, then the manifest
  is replaced.

Writers take an exclusive lock (``root/.lock``, ``fcntl.flock``; POSIX only,
and only where the file system supports it) and, holding it, check that the
manifest on disk is still the one the object read: a second writer, or an
object opened before another one wrote, raises instead of overwriting rows or
dropping the other's trajectories.

Per-trajectory metadata (instruction, success flag, retry keyframes, source,
whether ground-truth labels of suboptimal steps are known) lives in the
manifest; per-step ground-truth labels live in the ``"suboptimal_label"``
column. The language instruction is per trajectory (as in
:mod:`torchrl.data.vla`) and is attached to samples by
:class:`AttachInstruction`.
"""
from __future__ import annotations

import errno
import json
import os
import shutil
import time
import uuid
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import torch
from tensordict import MemoryMappedTensor, NonTensorStack, TensorDict, TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Composite, TensorStorage
from torchrl.data.vla import INSTRUCTION_KEY
from torchrl.envs.transforms import Transform

from torchrl_grrl.io import write_json_atomic

__all__ = [
    "DatasetSpecError",
    "TrajectoryMetadata",
    "TrajectoryDataset",
    "AttachInstruction",
    "spec_signature",
    "EPISODE_KEY",
    "LABEL_KEY",
]

FORMAT_VERSION = 1
#: per-step trajectory index (SliceSampler's default ``traj_key``)
EPISODE_KEY = "episode"
#: per-step ground-truth "this step is suboptimal" (False where unknown)
LABEL_KEY = "suboptimal_label"
_SOURCES = ("teleop", "rollout", "hindsight", "mirror", "synthetic")
#: how long a writer waits for another one's lock before it gives up (seconds)
LOCK_TIMEOUT_S = 60.0


class DatasetSpecError(ValueError):
    """A dataset does not match the env spec or data schema it is used with."""


@dataclass
class TrajectoryMetadata:
    """What a dataset knows about one trajectory.

    Args:
        instruction (str): the language instruction.
        success (bool): whether the trajectory completed the task.

    Keyword Args:
        retry_keyframes (sequence of int): steps ``m_i`` where the operator
            starts a retry (paper Sec. 3.1), ``0 < m_i <= T``.
        labels_known (bool, optional): whether ``"suboptimal_label"`` holds
            ground truth for this trajectory. ``None`` (default): inferred when
            the trajectory is written, ``True`` iff it has a
            ``"suboptimal_label"`` entry.
        source (str): one of ``"teleop"``, ``"rollout"``, ``"hindsight"``,
            ``"mirror"``, ``"synthetic"``. Defaults to ``"teleop"``.
        parent (int, optional): index of the trajectory this one was derived
            from (hindsight failure, mirrored copy).
        policy_version (int, optional): policy version that produced a rollout.
        extra (dict): free-form JSON-serialisable fields.
    """

    instruction: str
    success: bool
    retry_keyframes: tuple[int, ...] = ()
    labels_known: bool | None = None
    source: str = "teleop"
    parent: int | None = None
    policy_version: int | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.instruction, str):
            raise TypeError(
                f"TrajectoryMetadata.instruction must be a str, got {type(self.instruction)}."
            )
        self.success = bool(self.success)
        self.retry_keyframes = tuple(int(m) for m in self.retry_keyframes)
        if list(self.retry_keyframes) != sorted(set(self.retry_keyframes)):
            raise ValueError(
                f"TrajectoryMetadata.retry_keyframes must be strictly increasing, "
                f"got {self.retry_keyframes}."
            )
        if self.source not in _SOURCES:
            raise ValueError(
                f"TrajectoryMetadata.source must be one of {_SOURCES}, got {self.source!r}."
            )

    def to_json(self) -> dict:
        out = asdict(self)
        out["retry_keyframes"] = list(self.retry_keyframes)
        return out

    @classmethod
    def from_json(cls, data: Mapping) -> "TrajectoryMetadata":
        return cls(**dict(data))


def _key_str(key: NestedKey) -> str:
    key = unravel_key(key)
    return key if isinstance(key, str) else "/".join(key)


def _str_key(s: str) -> NestedKey:
    parts = tuple(s.split("/"))
    return parts[0] if len(parts) == 1 else parts


def spec_signature(spec: Composite) -> dict[str, dict]:
    """A JSON-able fingerprint of a (composite) env spec.

    One entry per leaf: its per-step shape (the composite's batch dims
    removed), dtype and spec class. Two envs whose datasets can be mixed have
    equal signatures.

    Examples:
        >>> import torch
        >>> from torchrl.data import Composite, Unbounded
        >>> spec = Composite(observation=Composite(state=Unbounded((4,))))
        >>> spec_signature(spec)
        {'observation/state': {'shape': [4], 'dtype': 'torch.float32', 'type': 'UnboundedContinuous'}}
    """
    if not isinstance(spec, Composite):
        raise TypeError(f"spec_signature expects a Composite spec, got {type(spec)}.")
    nbatch = len(spec.shape)
    out = {}
    for key in spec.keys(include_nested=True, leaves_only=True):
        leaf = spec[key]
        out[_key_str(key)] = {
            "shape": list(leaf.shape[nbatch:]),
            "dtype": str(leaf.dtype),
            "type": type(leaf).__name__,
        }
    return dict(sorted(out.items()))


def _schema(td: TensorDictBase, nbatch: int) -> dict[str, dict]:
    out = {}
    for key, value in td.items(include_nested=True, leaves_only=True):
        if not isinstance(value, torch.Tensor):
            continue
        out[_key_str(key)] = {"shape": list(value.shape[nbatch:]), "dtype": str(value.dtype)}
    return dict(sorted(out.items()))


def _diff(expected: Mapping, got: Mapping, what: str) -> list[str]:
    issues = []
    for k in sorted(set(expected) | set(got)):
        if k not in got:
            issues.append(f"{what}: key {k!r} missing (expected {expected[k]})")
        elif k not in expected:
            issues.append(f"{what}: unexpected key {k!r} ({got[k]})")
        elif expected[k] != got[k]:
            issues.append(f"{what}: key {k!r} is {got[k]}, expected {expected[k]}")
    return issues


def _write_json_atomic(path: Path, payload: Any) -> None:
    write_json_atomic(path, payload, indent=1, default=None)


@contextmanager
def _exclusive_lock(path: Path, owner: str) -> Iterator[None]:
    """Hold ``flock(LOCK_EX)`` on ``path`` (waiting up to ``LOCK_TIMEOUT_S``); a no-op without ``fcntl`` or
    where the file system has no locks (the manifest check still guards the stale writer)."""
    timeout = LOCK_TIMEOUT_S
    try:
        import fcntl
    except ImportError:  # Windows
        yield
        return
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        deadline = time.monotonic() + timeout
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise TimeoutError(
                        f"{owner}: another writer has held {str(path)!r} for over {timeout:g} s; nothing was written."
                    ) from None
                time.sleep(0.05)
            except OSError as err:
                if err.errno in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS):
                    break  # no locks on this file system
                raise
        yield
    finally:
        os.close(fd)  # releases the lock


def _flush_memmaps(td: TensorDictBase) -> None:
    # The data are written through shared mmaps: the page cache survives a
    # killed process; fsync makes them survive a power loss too.
    seen = set()
    for value in td.values(include_nested=True, leaves_only=True):
        fname = getattr(value, "filename", None)
        if fname and fname not in seen:
            seen.add(fname)
            fd = os.open(fname, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)


class TrajectoryDataset:
    """A memory-mapped, append-only dataset of trajectories in TED layout.

    Open an existing dataset with the constructor; create one with
    :meth:`create`; add trajectories with :meth:`append`. Rows are the
    transitions of all trajectories end to end; ``"episode"`` holds the
    trajectory index of every row and ``"suboptimal_label"`` the ground-truth
    label (``False`` where unknown, see
    :attr:`TrajectoryMetadata.labels_known`).

    Args:
        root (path): the dataset directory.

    Keyword Args:
        env_spec (Composite, optional): when given, the dataset must have been
            written for an env with the same :func:`spec_signature`, otherwise
            :class:`DatasetSpecError` is raised naming the differing keys.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> T = 5
        >>> traj = TensorDict({
        ...     ("observation", "state"): torch.randn(T, 3),
        ...     "action": torch.randn(T, 2),
        ...     ("next", "observation", "state"): torch.randn(T, 3),
        ...     ("next", "reward"): torch.zeros(T, 1),
        ...     ("next", "done"): torch.arange(T).eq(T - 1).unsqueeze(-1),
        ...     ("next", "terminated"): torch.arange(T).eq(T - 1).unsqueeze(-1),
        ...     ("next", "truncated"): torch.zeros(T, 1, dtype=torch.bool),
        ... }, [T])
        >>> root = tempfile.mkdtemp() + "/demos"
        >>> ds = TrajectoryDataset.create(root, [traj], [TrajectoryMetadata("lace the shoe", True)])
        >>> ds.append([traj], [TrajectoryMetadata("lace the shoe", False)])
        range(1, 2)
        >>> len(ds), ds.num_trajectories
        (10, 2)
        >>> TrajectoryDataset(root).trajectory(1)["action"].shape
        torch.Size([5, 2])
    """

    def __init__(self, root: str | os.PathLike, *, env_spec: Composite | None = None):
        self.root = Path(root)
        manifest_path = self.root / "manifest.json"
        if not self.root.is_dir():
            raise FileNotFoundError(
                f"TrajectoryDataset: no dataset at {str(self.root)!r} (an interrupted "
                "create leaves only a '<root>.tmp-*' directory, which is not a dataset)."
            )
        if not manifest_path.is_file():
            raise DatasetSpecError(
                f"TrajectoryDataset: {str(self.root)!r} has no manifest.json; it is not "
                "a (complete) dataset."
            )
        with open(manifest_path) as f:
            try:
                manifest = json.load(f)
            except json.JSONDecodeError as err:
                raise DatasetSpecError(
                    f"TrajectoryDataset: corrupt manifest in {str(self.root)!r}: {err}"
                ) from err
        if manifest.get("format_version") != FORMAT_VERSION or not manifest.get("committed"):
            raise DatasetSpecError(
                f"TrajectoryDataset: {str(self.root)!r} has format "
                f"{manifest.get('format_version')!r} (expected {FORMAT_VERSION}) or is "
                "not committed."
            )
        self._manifest = manifest
        if env_spec is not None:
            self.check_env_spec(env_spec)
        self._data = TensorDict.load_memmap(self.root / manifest["data_dir"])
        if self._data.shape[0] < manifest["num_steps"]:
            raise DatasetSpecError(
                f"TrajectoryDataset: {str(self.root)!r}: data holds {self._data.shape[0]} "
                f"rows but the manifest commits {manifest['num_steps']}."
            )
        self._annotations = {}
        for name, info in manifest["annotations"].items():
            self._annotations[name] = MemoryMappedTensor.from_filename(
                self.root / "annotations" / info["file"],
                dtype=getattr(torch, info["dtype"].split(".")[-1]),
                shape=torch.Size([manifest["num_steps"], *info["shape"]]),
            )
        self._metadata = [TrajectoryMetadata.from_json(m) for m in manifest["trajectories"]]

    @contextmanager
    def _writing(self, owner: str) -> Iterator[None]:
        """The writer's lock, and the check that the committed dataset is still the one this object read."""
        with _exclusive_lock(self.root / ".lock", owner):
            with open(self.root / "manifest.json") as f:
                on_disk = json.load(f)
            if on_disk != self._manifest:
                raise RuntimeError(
                    f"{owner}: {str(self.root)!r} changed on disk since this object read it (another "
                    f"writer committed {on_disk.get('num_steps')} rows / {len(on_disk.get('trajectories', []))} "
                    f"trajectories / annotations {sorted(on_disk.get('annotations', {}))}; this object has "
                    f"{self._manifest['num_steps']} / {len(self._manifest['trajectories'])} / "
                    f"{sorted(self._manifest['annotations'])}): open it again with TrajectoryDataset(root) and "
                    "retry; nothing was written."
                )
            yield

    # ------------------------------------------------------------------ create
    @classmethod
    def create(
        cls,
        root: str | os.PathLike,
        trajectories: Sequence[TensorDictBase],
        metadata: Sequence[TrajectoryMetadata],
        *,
        env_spec: Composite | None = None,
        env_id: str | None = None,
        capacity: int | None = None,
    ) -> "TrajectoryDataset":
        """Write a new dataset atomically (built in a temp dir, then renamed).

        Args:
            root (path): where the dataset goes; must not exist.
            trajectories (sequence of TensorDict): one ``[T]`` TED tensordict
                per trajectory; its last step must be done.
            metadata (sequence of TrajectoryMetadata): one per trajectory.

        Keyword Args:
            env_spec (Composite, optional): the env spec the data come from;
                its :func:`spec_signature` is stored and checked on open.
            env_id (str, optional): a human-readable env name stored alongside.
            capacity (int, optional): rows to preallocate (appends within the
                capacity do not copy). Defaults to twice the data.
        """
        root = Path(root)
        if root.exists():
            raise FileExistsError(
                f"TrajectoryDataset.create: {str(root)!r} already exists (if it does not load, "
                "it is the debris of an interrupted create: delete it)."
            )
        if not trajectories:
            raise ValueError("TrajectoryDataset.create: at least one trajectory is needed.")
        rows, labels = cls._prepare(trajectories, metadata, first_episode=0)
        schema = _schema(rows, 1)
        n = rows.shape[0]
        capacity = max(int(capacity or 2 * n), n)
        tmp = root.with_name(f"{root.name}.tmp-{uuid.uuid4().hex}")
        tmp.mkdir(parents=True)
        try:
            data = rows[:1].expand(capacity).memmap_like(tmp / "data-0")
            data[:n] = rows
            _flush_memmaps(data)
            manifest = {
                "format_version": FORMAT_VERSION,
                # the temp dir is complete but not a dataset until renamed and committed
                "committed": False,
                "env_id": env_id,
                "env_spec": spec_signature(env_spec) if env_spec is not None else None,
                "schema": schema,
                "data_dir": "data-0",
                "generation": 0,
                "num_steps": n,
                "annotations": {},
                "trajectories": [m.to_json() for m in labels],
                "traj_start": [],
                "traj_length": [],
            }
            cls._add_offsets(manifest, trajectories, 0)
            (tmp / "annotations").mkdir()
            _write_json_atomic(tmp / "manifest.json", manifest)
            os.rename(tmp, root)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        manifest["committed"] = True
        _write_json_atomic(root / "manifest.json", manifest)
        return cls(root)

    @staticmethod
    def _add_offsets(manifest: dict, trajectories, start: int) -> None:
        for traj in trajectories:
            manifest["traj_start"].append(start)
            manifest["traj_length"].append(int(traj.shape[0]))
            start += int(traj.shape[0])

    @staticmethod
    def _prepare(trajectories, metadata, first_episode: int):
        if len(trajectories) != len(metadata):
            raise ValueError(
                f"TrajectoryDataset: {len(trajectories)} trajectories but "
                f"{len(metadata)} metadata records."
            )
        rows, metas = [], []
        for i, (traj, meta) in enumerate(zip(trajectories, metadata)):
            if not isinstance(meta, TrajectoryMetadata):
                raise TypeError(
                    f"TrajectoryDataset: metadata[{i}] must be a TrajectoryMetadata, got {type(meta)}."
                )
            if traj.ndim != 1 or traj.shape[0] == 0:
                raise ValueError(
                    f"TrajectoryDataset: trajectory {i} must have batch size [T>0], "
                    f"got {tuple(traj.batch_size)}."
                )
            T = traj.shape[0]
            for key in ("action", ("next", "reward"), ("next", "done")):
                if key not in traj.keys(True):
                    raise KeyError(f"TrajectoryDataset: trajectory {i} has no {key!r} entry (TED layout).")
            done = traj["next", "done"].reshape(T, -1)
            if not bool(done[-1].all()):
                raise ValueError(
                    f"TrajectoryDataset: trajectory {i} does not end with ('next','done')=True."
                )
            if bool(done[:-1].any()):
                raise ValueError(
                    f"TrajectoryDataset: trajectory {i} is done before its last step "
                    f"(at {done[:-1].any(-1).nonzero().flatten().tolist()}); split it first."
                )
            if any(m < 1 or m > T for m in meta.retry_keyframes):
                raise ValueError(
                    f"TrajectoryDataset: trajectory {i} (T={T}) has retry keyframes "
                    f"{meta.retry_keyframes} outside 1..T."
                )
            if INSTRUCTION_KEY in traj.keys():
                # the per-trajectory text is kept in the metadata: it must agree
                values = traj.get(INSTRUCTION_KEY).tolist()  # [T] strings
                texts = set(values) if isinstance(values, list) else {values}
                if texts != {meta.instruction}:
                    raise ValueError(
                        f"TrajectoryDataset: trajectory {i} carries the instruction(s) {sorted(texts)} "
                        f"but its metadata says {meta.instruction!r}."
                    )
            traj = traj.exclude(INSTRUCTION_KEY, EPISODE_KEY)
            # non-tensor leaves (per-trajectory text) belong in the metadata
            for key, value in list(traj.items(True, True)):
                if not isinstance(value, torch.Tensor):
                    raise TypeError(
                        f"TrajectoryDataset: trajectory {i} has a non-tensor entry {key!r}; "
                        "per-trajectory facts go in TrajectoryMetadata."
                    )
            has_label = LABEL_KEY in traj.keys()
            if meta.labels_known and not has_label:
                raise KeyError(
                    f"TrajectoryDataset: trajectory {i} claims labels_known=True but has no "
                    f"{LABEL_KEY!r} entry."
                )
            label = (traj[LABEL_KEY].reshape(T).bool() if has_label
                     else torch.zeros(T, dtype=torch.bool))
            if meta.labels_known is None:
                meta = TrajectoryMetadata(**{**meta.__dict__, "labels_known": has_label})
            traj = traj.clone(False)
            traj.set(LABEL_KEY, label)
            traj.set(EPISODE_KEY, torch.full((T,), first_episode + i, dtype=torch.long))
            rows.append(traj)
            metas.append(meta)
        try:
            cat = torch.cat(rows, 0)
        except Exception as err:
            raise DatasetSpecError(
                "TrajectoryDataset: the trajectories do not share one schema: "
                + "; ".join(_diff(_schema(rows[0], 1), _schema(r, 1), f"trajectory {j}")[0]
                            for j, r in enumerate(rows) if _schema(r, 1) != _schema(rows[0], 1))
            ) from err
        return cat, metas

    # ------------------------------------------------------------------ append
    def append(
        self,
        trajectories: Sequence[TensorDictBase],
        metadata: Sequence[TrajectoryMetadata],
        *,
        drop_annotations: bool = False,
    ) -> range:
        """Append trajectories atomically; returns their trajectory indices.

        The data schema (keys, per-step shapes, dtypes) must equal the
        dataset's. Annotations cover a fixed number of rows, so appending to
        an annotated dataset requires ``drop_annotations=True``. Appending no
        trajectories changes nothing (the annotations stay) and returns an
        empty range.
        """
        if len(trajectories) != len(metadata):
            raise ValueError(
                f"TrajectoryDataset.append: {len(trajectories)} trajectories but {len(metadata)} metadata records."
            )
        if not len(trajectories):
            return range(self.num_trajectories, self.num_trajectories)
        if self._annotations and not drop_annotations:
            raise ValueError(
                f"TrajectoryDataset.append: the dataset has annotations "
                f"{sorted(self._annotations)} that would not cover the new rows; pass "
                "drop_annotations=True (and recompute them)."
            )
        with self._writing("TrajectoryDataset.append"):
            first = self.num_trajectories
            rows, metas = self._prepare(trajectories, metadata, first_episode=first)
            issues = _diff(self._manifest["schema"], _schema(rows, 1), "appended data")
            if issues:
                raise DatasetSpecError(
                    f"TrajectoryDataset.append: schema mismatch with {str(self.root)!r}:\n  - "
                    + "\n  - ".join(issues)
                )
            manifest = json.loads(json.dumps(self._manifest))
            n0, n = manifest["num_steps"], rows.shape[0]
            data = self._data
            if n0 + n <= data.shape[0]:
                # rows past the committed length: invisible until the manifest says so
                data[n0 : n0 + n] = rows
                _flush_memmaps(data[n0 : n0 + n])
            else:
                gen = manifest["generation"] + 1
                name = f"data-{gen}"
                tmp = self.root / f"{name}.tmp-{uuid.uuid4().hex}"
                try:
                    new = rows[:1].expand(max(2 * (n0 + n), 16)).memmap_like(tmp)
                    new[:n0] = data[:n0]
                    new[n0 : n0 + n] = rows
                    _flush_memmaps(new)
                    if (self.root / name).exists():
                        # left by an append that crashed before its commit: never the committed data_dir
                        # (whose generation is lower), and renaming onto it would fail (ENOTEMPTY)
                        shutil.rmtree(self.root / name)
                    os.rename(tmp, self.root / name)
                except BaseException:
                    shutil.rmtree(tmp, ignore_errors=True)
                    raise
                manifest["data_dir"], manifest["generation"] = name, gen
            manifest["num_steps"] = n0 + n
            manifest["trajectories"] += [m.to_json() for m in metas]
            self._add_offsets(manifest, trajectories, n0)
            old_annotations = manifest["annotations"]
            manifest["annotations"] = {}
            _write_json_atomic(self.root / "manifest.json", manifest)
            # garbage after the commit: a crash here only leaves unreferenced files
            if manifest["data_dir"] != self._manifest["data_dir"]:
                shutil.rmtree(self.root / self._manifest["data_dir"], ignore_errors=True)
            for info in old_annotations.values():
                (self.root / "annotations" / info["file"]).unlink(missing_ok=True)
            self.__init__(self.root)
        return range(first, self.num_trajectories)

    # ------------------------------------------------------------- annotations
    def write_annotation(
        self,
        key: NestedKey,
        values: torch.Tensor | Iterator[tuple[int, torch.Tensor]],
        *,
        dtype: torch.dtype | None = None,
        shape: Sequence[int] = (),
        overwrite: bool = True,
    ) -> MemoryMappedTensor:
        """Store a per-step column next to the data, atomically.

        Args:
            key (NestedKey): the column's key in samples, e.g. ``"progress"``.
            values: a ``[num_steps, *shape]`` tensor, or an iterator of
                ``(start_row, block)`` pairs covering every row once (the
                streaming path: only one block is in memory at a time).

        Keyword Args:
            dtype (torch.dtype): required with an iterator.
            shape (sequence of int): per-step shape, with an iterator.
            overwrite (bool): replace an existing column of that name.
        """
        key = unravel_key(key)
        name = _key_str(key)
        if key in self._data.keys(True):
            raise ValueError(f"TrajectoryDataset: {key!r} is a data key, not an annotation.")
        if name in self._annotations and not overwrite:
            raise ValueError(f"TrajectoryDataset: annotation {key!r} exists (overwrite=False).")
        n = len(self)
        if isinstance(values, torch.Tensor):
            if values.shape[:1] != (n,):
                raise ValueError(
                    f"TrajectoryDataset.write_annotation({key!r}): expected {n} rows, "
                    f"got shape {tuple(values.shape)}."
                )
            dtype, shape = values.dtype, tuple(values.shape[1:])
            values = iter([(0, values)])
        elif dtype is None:
            raise ValueError("TrajectoryDataset.write_annotation: pass dtype= with an iterator.")
        with self._writing("TrajectoryDataset.write_annotation"):
            fname = f"{name.replace('/', '.')}-{uuid.uuid4().hex[:8]}.memmap"
            final = self.root / "annotations" / fname
            tmp = final.with_name(fname + ".tmp")
            try:
                mm = MemoryMappedTensor.empty((n, *shape), dtype=dtype, filename=tmp)
                covered = torch.zeros(n, dtype=torch.bool)
                for start, block in values:
                    stop = start + block.shape[0]
                    if start < 0 or stop > n or tuple(block.shape[1:]) != tuple(shape):
                        raise ValueError(
                            f"TrajectoryDataset.write_annotation({key!r}): block rows "
                            f"{start}:{stop} / shape {tuple(block.shape)} do not fit "
                            f"{n} rows of shape {tuple(shape)}."
                        )
                    if bool(covered[start:stop].any()):
                        twice = start + int(covered[start:stop].nonzero()[0])
                        raise ValueError(
                            f"TrajectoryDataset.write_annotation({key!r}): block rows {start}:{stop} overlap rows "
                            f"written before (from row {twice}); each row is written once."
                        )
                    mm[start:stop] = block.to(dtype)
                    covered[start:stop] = True
                if not bool(covered.all()):
                    missing = (~covered).nonzero().flatten()
                    raise ValueError(
                        f"TrajectoryDataset.write_annotation({key!r}): rows "
                        f"{missing[:5].tolist()}... were never written."
                    )
                fd = os.open(tmp, os.O_RDONLY)
                os.fsync(fd)
                os.close(fd)
                del mm
                os.rename(tmp, final)
            except BaseException:
                tmp.unlink(missing_ok=True)
                raise
            manifest = json.loads(json.dumps(self._manifest))
            old = manifest["annotations"].get(name)
            manifest["annotations"][name] = {"file": fname, "dtype": str(dtype), "shape": list(shape)}
            _write_json_atomic(self.root / "manifest.json", manifest)
            if old is not None:
                (self.root / "annotations" / old["file"]).unlink(missing_ok=True)
            self.__init__(self.root)
        return self._annotations[name]

    def annotation(self, key: NestedKey) -> MemoryMappedTensor:
        name = _key_str(key)
        if name not in self._annotations:
            raise KeyError(
                f"TrajectoryDataset: no annotation {key!r}; have {sorted(self._annotations)}."
            )
        return self._annotations[name]

    @property
    def annotation_keys(self) -> list[NestedKey]:
        return [_str_key(k) for k in self._annotations]

    # -------------------------------------------------------------------- read
    def check_env_spec(self, env_spec: Composite) -> None:
        """Raise :class:`DatasetSpecError` unless ``env_spec`` matches the stored one."""
        stored = self._manifest.get("env_spec")
        if stored is None:
            raise DatasetSpecError(
                f"TrajectoryDataset: {str(self.root)!r} was written without an env spec; "
                "cannot check it against the given one."
            )
        issues = _diff(stored, spec_signature(env_spec), "env spec")
        if issues:
            raise DatasetSpecError(
                f"TrajectoryDataset: {str(self.root)!r} (env_id={self._manifest.get('env_id')!r}) "
                "was recorded with a different env spec:\n  - " + "\n  - ".join(issues)
            )

    def __len__(self) -> int:
        return int(self._manifest["num_steps"])

    @property
    def num_trajectories(self) -> int:
        return len(self._metadata)

    @property
    def metadata(self) -> list[TrajectoryMetadata]:
        return list(self._metadata)

    @property
    def env_id(self) -> str | None:
        return self._manifest.get("env_id")

    @property
    def schema(self) -> dict:
        return dict(self._manifest["schema"])

    @property
    def traj_start(self) -> torch.Tensor:
        return torch.tensor(self._manifest["traj_start"], dtype=torch.long)

    @property
    def traj_length(self) -> torch.Tensor:
        return torch.tensor(self._manifest["traj_length"], dtype=torch.long)

    @property
    def data(self) -> TensorDict:
        """All committed rows plus annotations, as a memory-mapped ``[N]`` TensorDict (no copy)."""
        n = len(self)
        td = self._data[:n]
        if self._annotations:
            td = td.clone(False)
            for name, mm in self._annotations.items():
                td.set(_str_key(name), mm)
        return td

    def trajectory(self, index: int, *, annotations: bool = True) -> TensorDict:
        """Trajectory ``index`` as a ``[T]`` TensorDict (memory-mapped view).

        With ``annotations=False`` only the recorded data (what
        :meth:`append` accepts back) is returned.
        """
        if not -self.num_trajectories <= index < self.num_trajectories:
            raise IndexError(
                f"TrajectoryDataset: trajectory {index} out of range ({self.num_trajectories})."
            )
        index = index % self.num_trajectories
        s = self._manifest["traj_start"][index]
        data = self.data if annotations else self._data
        return data[s : s + self._manifest["traj_length"][index]]

    def instructions(self) -> list[str]:
        return [m.instruction for m in self._metadata]

    def storage(self, keys=None, *, in_memory: bool = False) -> TensorStorage:
        """A TorchRL :class:`~torchrl.data.TensorStorage` over the rows.

        Use it with any TorchRL sampler, e.g. ``TensorDictReplayBuffer(
        storage=ds.storage(), sampler=SliceSampler(..., traj_key="episode"))``.

        Args:
            keys (list of NestedKey, optional): only these columns (a sample then
                gathers nothing else; much faster with many columns). All by default.

        Keyword Args:
            in_memory (bool): copy the (selected) columns into RAM instead of
                reading the memory-mapped files on every sample. Defaults to ``False``.
        """
        data = self.data
        if keys is not None:
            missing = [k for k in keys if k not in data.keys(True, True) and k not in data.keys(True)]
            if missing:
                raise KeyError(f"TrajectoryDataset.storage: no column(s) {missing} in {str(self.root)!r}.")
            data = data.select(*keys)
        if in_memory:
            data = data.to_tensordict()
        return TensorStorage(data)

    def iter_blocks(self, block_size: int, *, lookahead: int = 0) -> Iterator[tuple[int, TensorDict]]:
        """Yield ``(start, rows[start : start + block_size + lookahead])`` over the dataset.

        Only one block is read into memory at a time (the streaming path for
        datasets larger than RAM).
        """
        if block_size < 1 or lookahead < 0:
            raise ValueError(
                f"iter_blocks: block_size must be >= 1 and lookahead >= 0, got {block_size}, {lookahead}."
            )
        n = len(self)
        data = self.data
        for start in range(0, n, block_size):
            yield start, data[start : min(n, start + block_size + lookahead)].clone()

    def __repr__(self) -> str:
        return (
            f"TrajectoryDataset(root={str(self.root)!r}, steps={len(self)}, "
            f"trajectories={self.num_trajectories}, env_id={self.env_id!r}, "
            f"annotations={sorted(self._annotations)})"
        )


class AttachInstruction(Transform):
    """Attach the per-trajectory instruction to samples, looked up by ``"episode"``.

    Args:
        instructions (sequence of str): instruction of every trajectory, as
            in :meth:`TrajectoryDataset.instructions`.

    Keyword Args:
        episode_key (NestedKey): per-step trajectory index. Defaults to ``"episode"``.
        instruction_key (NestedKey): where to write the text. Defaults to
            ``"language_instruction"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> t = AttachInstruction(["go left", "go right"])
        >>> td = t(TensorDict({"episode": torch.tensor([1, 0])}, [2]))
        >>> list(td["language_instruction"])
        ['go right', 'go left']
    """

    def __init__(
        self,
        instructions: Sequence[str],
        *,
        episode_key: NestedKey = EPISODE_KEY,
        instruction_key: NestedKey = INSTRUCTION_KEY,
    ):
        super().__init__(in_keys=[episode_key], out_keys=[instruction_key])
        self.instructions = list(instructions)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        ep = tensordict.get(self.in_keys[0], None)
        if ep is None:
            raise KeyError(f"AttachInstruction: samples have no {self.in_keys[0]!r} entry.")
        flat = ep.reshape(-1).tolist()
        if flat and (min(flat) < 0 or max(flat) >= len(self.instructions)):
            raise IndexError(
                f"AttachInstruction: episode ids {min(flat)}..{max(flat)} outside 0..{len(self.instructions) - 1}."
            )
        text = NonTensorStack.from_list([self.instructions[i] for i in flat])
        if ep.ndim > 1:
            text = text.reshape(ep.shape)
        tensordict.set(self.out_keys[0], text)
        return tensordict

    _call = forward
