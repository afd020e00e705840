"""LeRobot v3.0 datasets in and out of :class:`~torchrl_grrl.data.TrajectoryDataset` (pyarrow only).

A LeRobot v3.0 dataset is a directory::

    root/
      meta/info.json                              format, fps, features (dtype, shape, names)
      meta/stats.json                             per-feature min / max / mean / std / count
      meta/tasks.parquet                          task string (index column ``task``) -> ``task_index``
      meta/episodes/chunk-000/file-000.parquet    one row per episode: length, tasks, row span, file
      data/chunk-000/file-000.parquet             one row per frame, episodes back to back
      meta/grrl.json                              (ours) exact TED keys, shapes, dtypes, annotations

:func:`export_lerobot` writes that layout from a TED dataset with pyarrow and
Pillow, without the ``lerobot`` package; :func:`import_lerobot` reads one back
(ours or a user's) into a TrajectoryDataset. Cameras are written as **image
columns** (``dtype: "image"``, one PNG per frame inside the parquet, as LeRobot
does with ``use_videos=False``), not as MP4 videos: lossless, so a round trip is
exact, and no video encoder or decoder is needed.

Key mapping (TED key -> LeRobot feature name; the importer inverts it):

======================================== ==========================================
TED key                                  LeRobot feature
======================================== ==========================================
``"action"``                             ``action``
``("observation", "state")``             ``observation.state``
``("observation", "image", cam)``        ``observation.images.<cam>`` (image, HWC)
``"episode"``                            ``episode_index`` (per-frame bookkeeping)
trajectory instruction                   ``task_index`` -> ``meta/tasks.parquet``
``("next", *key)``                       ``next.<name of key>`` (e.g. ``next.reward``,
                                         ``next.done``, ``next.observation.state``,
                                         ``next.observation.images.<cam>``)
any other key ``(a, b, ...)``            ``a.b...`` (e.g. ``suboptimal_label``,
                                         ``failed_attempt_label``, ``stage_flags``,
                                         ``observation.privileged``, annotations such
                                         as ``progress``)
======================================== ==========================================

Per-trajectory metadata that has no LeRobot equivalent (success, retry
keyframes, source, parent, policy version, whether labels are known, extra)
goes to extra columns of the episodes table (``grrl/success``,
``grrl/retry_keyframes``, ...). LeRobot stores a per-step scalar as shape
``(1,)``; ``meta/grrl.json`` keeps the TED shape (``[T]`` or ``[T, 1]``) and
dtype of every feature so our importer restores them exactly.

Reading our exports with TorchRL: ``torchrl.data.datasets.LeRobotExperienceReplay``
reads the same files (see ``docs/lerobot.md``); its default key map gives the
canonical keys above except ``next.observation.images.<cam>``, which it nests
as ``("next", "observation", "images", cam)`` unless given a ``key_map``.
"""
from __future__ import annotations

import io
import json
import math
import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey, unravel_key

from torchrl_grrl.data.dataset import EPISODE_KEY, TrajectoryDataset, TrajectoryMetadata
from torchrl_grrl.data.hindsight import terminal_success_reward
from torchrl_grrl.io import write_json_atomic

__all__ = [
    "LeRobotFormatError",
    "export_lerobot",
    "import_lerobot",
    "lerobot_feature_name",
    "canonical_key",
    "CODEBASE_VERSION",
]

CODEBASE_VERSION = "v3.0"
GRRL_FORMAT_VERSION = 1
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
GRRL_PATH = "meta/grrl.json"
#: per-frame columns every LeRobot dataset has (LeRobot's DEFAULT_FEATURES)
BOOKKEEPING = ("timestamp", "frame_index", "episode_index", "index", "task_index")
_IMAGE_PREFIX = "observation.images."
_TORCH_TO_LEROBOT = {
    torch.float32: "float32", torch.float64: "float64", torch.float16: "float16",
    torch.int64: "int64", torch.int32: "int32", torch.int16: "int16", torch.int8: "int8",
    torch.uint8: "uint8", torch.bool: "bool",
}
_LEROBOT_TO_TORCH = {v: k for k, v in _TORCH_TO_LEROBOT.items()}
# the TED end-of-step signals: never rebuilt by shifting the observation
_SIGNALS = {("next", "reward"), ("next", "done"), ("next", "terminated"), ("next", "truncated")}


class LeRobotFormatError(ValueError):
    """A LeRobot dataset (or a dataset to export) breaks the format; the message names the feature and the file."""


def _pa():
    import pyarrow as pa
    import pyarrow.parquet as pq

    return pa, pq


def _parts(key: NestedKey) -> tuple[str, ...]:
    key = unravel_key(key)
    return (key,) if isinstance(key, str) else tuple(key)


def lerobot_feature_name(key: NestedKey) -> str:
    """The LeRobot feature name of a TED key (the table in the module docstring).

    Examples:
        >>> lerobot_feature_name(("observation", "image", "head"))
        'observation.images.head'
        >>> lerobot_feature_name(("next", "observation", "state"))
        'next.observation.state'
    """
    parts = _parts(key)
    for p in parts:
        if "." in p or "/" in p or not p:
            raise LeRobotFormatError(
                f"export_lerobot: the key {key!r} has a part {p!r} with '.' or '/' (or empty): LeRobot "
                "feature names are the key parts joined by '.', so it cannot be written unambiguously."
            )
    prefix = ()
    if parts[0] == "next" and len(parts) > 1:
        prefix, parts = ("next",), parts[1:]
    if len(parts) == 3 and parts[:2] == ("observation", "image"):
        parts = ("observation", "images", parts[2])
    return ".".join(prefix + parts)


def canonical_key(name: str, key_map: Mapping[str, NestedKey] | None = None) -> NestedKey:
    """The TED key of a LeRobot feature name (inverse of :func:`lerobot_feature_name`).

    Examples:
        >>> canonical_key("observation.images.top")
        ('observation', 'image', 'top')
        >>> canonical_key("observation.environment_state", {"observation.environment_state": ("observation", "privileged")})
        ('observation', 'privileged')
    """
    if key_map and name in key_map:
        return unravel_key(key_map[name])
    prefix, rest = (), name
    if name.startswith("next."):
        prefix, rest = ("next",), name[len("next."):]
    if rest.startswith(_IMAGE_PREFIX):
        parts = ("observation", "image", rest[len(_IMAGE_PREFIX):])
    else:
        parts = tuple(rest.split("."))
    return unravel_key(prefix + parts)


def _key_str(key: NestedKey) -> str:
    return "/".join(_parts(key))


@dataclass
class _Feature:
    key: NestedKey
    name: str
    image: bool
    dtype: torch.dtype
    ted_shape: tuple  # per-step shape in the TED dataset
    annotation: bool = False

    @property
    def lerobot_shape(self) -> list[int]:
        if self.image:
            c, h, w = self.ted_shape
            return [h, w, c]
        return [int(math.prod(self.ted_shape))] if len(self.ted_shape) <= 1 else list(self.ted_shape)

    def info(self, names=None) -> dict:
        if self.image:
            return {"dtype": "image", "shape": self.lerobot_shape, "names": ["height", "width", "channels"]}
        return {"dtype": _TORCH_TO_LEROBOT[self.dtype], "shape": self.lerobot_shape, "names": names}

    def hf(self) -> dict:
        # the `datasets` feature spec LeRobot's loader (datasets.Dataset.from_parquet) reads from the
        # schema metadata; "Sequence" with a length is understood by old and new `datasets` releases
        if self.image:
            return {"_type": "Image"}
        value = {"dtype": _TORCH_TO_LEROBOT[self.dtype], "_type": "Value"}
        if self.lerobot_shape == [1]:
            return value
        return {"feature": value, "length": self.lerobot_shape[0], "_type": "Sequence"}


def _features_of(td: TensorDictBase, annotation_keys: set, *, next_observations: bool) -> tuple[list[_Feature], list[str]]:
    leaves = [unravel_key(k) for k in td.keys(True, True)]
    root_leaves = set(leaves)
    features, dropped = [], []
    for key in leaves:
        if key == EPISODE_KEY:
            continue
        parts = _parts(key)
        if not next_observations and parts[0] == "next" and key not in _SIGNALS:
            twin = unravel_key(parts[1:])
            if twin in root_leaves:
                dropped.append(_key_str(key))  # rebuilt from the next row on import
                continue
        value = td.get(key)
        name = lerobot_feature_name(key)
        if name in BOOKKEEPING:
            raise LeRobotFormatError(
                f"export_lerobot: the key {key!r} would become the LeRobot column {name!r}, which is "
                "reserved for LeRobot's per-frame bookkeeping; rename it first."
            )
        if value.dtype not in _TORCH_TO_LEROBOT:
            raise LeRobotFormatError(
                f"export_lerobot: feature {name!r} (key {key!r}) has dtype {value.dtype}, which LeRobot "
                f"features cannot hold (supported: {sorted(_TORCH_TO_LEROBOT.values())})."
            )
        shape = tuple(value.shape[1:])
        is_image = len(parts) >= 3 and parts[-3:-1] == ("observation", "image")
        if is_image:
            if value.dtype != torch.uint8 or len(shape) != 3 or shape[0] not in (1, 3, 4):
                raise LeRobotFormatError(
                    f"export_lerobot: camera feature {name!r} must be uint8 [T, C, H, W] with C in 1, 3, "
                    f"4 (a PNG per frame), got {value.dtype} {list(value.shape)}."
                )
        elif len(shape) > 1:
            raise LeRobotFormatError(
                f"export_lerobot: feature {name!r} (key {key!r}) has per-step shape {list(shape)}; only "
                "scalars, vectors and images are written (flatten it first)."
            )
        clash = next((f.key for f in features if f.name == name), None)
        if clash is not None:
            raise LeRobotFormatError(f"export_lerobot: the keys {clash!r} and {key!r} both become the LeRobot "
                                     f"feature {name!r}; rename one of them.")
        features.append(_Feature(key, name, is_image, value.dtype, shape, _key_str(key) in annotation_keys))
    return features, dropped


def _png(frames: torch.Tensor) -> list[bytes]:
    from PIL import Image

    out = []
    for frame in frames.permute(0, 2, 3, 1).contiguous().numpy():  # CHW -> HWC
        buf = io.BytesIO()
        # fast zlib level (LeRobot writes its PNGs at 1 too): a few % larger, several times faster
        Image.fromarray(frame[..., 0] if frame.shape[-1] == 1 else frame).save(buf, format="PNG", compress_level=1)
        out.append(buf.getvalue())
    return out


def _arrow_column(feature: _Feature, values: torch.Tensor):
    pa, _ = _pa()
    if feature.image:
        data = _png(values)
        return pa.StructArray.from_arrays(
            [pa.array(data, pa.binary()), pa.array([None] * len(data), pa.string())], names=["bytes", "path"])
    flat = values.reshape(values.shape[0], -1).numpy()
    if feature.lerobot_shape == [1]:
        return pa.array(flat[:, 0])
    return pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1)), flat.shape[1])


class _Stats:
    """Running min / max / mean / std / count per feature (LeRobot's stats.json entries).

    Images are scaled to [0, 1] and reduced per channel (shape ``(C, 1, 1)``), as LeRobot does;
    NaN entries (e.g. a "previous action" at t=0) are left out.
    """

    def __init__(self):
        self.acc: dict[str, list] = {}

    def update(self, feature: _Feature, values: torch.Tensor) -> None:
        v = values.as_subclass(torch.Tensor).numpy()  # numpy: torch ops on memory-mapped subclasses dispatch slowly
        if feature.image:  # uint8, per channel, exact integer sums, scaled to [0, 1]
            x = np.moveaxis(v, 1, 0).reshape(v.shape[1], -1).astype(np.int64)
            stat = [np.full(x.shape[0], x.shape[1]), x.sum(1) / 255.0, (x * x).sum(1) / 255.0**2,
                    x.min(1) / 255.0, x.max(1) / 255.0, v.shape[0]]
        else:
            x = v.reshape(v.shape[0], -1).astype(np.float64)
            ok = ~np.isnan(x)
            z = np.where(ok, x, 0.0)
            stat = [ok.sum(0), z.sum(0), (z * z).sum(0), np.where(ok, x, np.inf).min(0),
                    np.where(ok, x, -np.inf).max(0), v.shape[0]]
        a = self.acc.get(feature.name)
        self.acc[feature.name] = stat if a is None else [
            a[0] + stat[0], a[1] + stat[1], a[2] + stat[2], np.minimum(a[3], stat[3]), np.maximum(a[4], stat[4]),
            a[5] + stat[5]]

    def to_json(self, features: Sequence[_Feature]) -> dict:
        out = {}
        for f in features:
            n, s, ss, mn, mx, count = self.acc[f.name]
            mean = s / np.maximum(n, 1)
            std = np.sqrt(np.maximum(ss / np.maximum(n, 1) - mean * mean, 0.0))

            def shaped(t):
                t = np.where(n > 0, t, np.nan)
                return t.reshape(-1, 1, 1).tolist() if f.image else t.tolist()

            out[f.name] = {"min": shaped(mn), "max": shaped(mx), "mean": shaped(mean), "std": shaped(std),
                           "count": [int(count)]}
        return out


def _bookkeeping_stats(columns: dict[str, np.ndarray]) -> dict:
    out = {}
    for name, x in columns.items():
        x = x.astype(np.float64)
        out[name] = {"min": [float(x.min())], "max": [float(x.max())], "mean": [float(x.mean())],
                     "std": [float(x.std())], "count": [int(x.size)]}
    return out


def _write_parquet(table, path: Path) -> None:
    _, pq = _pa()
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)
    fd = os.open(path, os.O_RDONLY)  # on disk before the directory is renamed into place
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def export_lerobot(
    dataset: TrajectoryDataset,
    root: str | os.PathLike,
    *,
    fps: float,
    robot_type: str | None = None,
    instructions: Sequence[str] | None = None,
    next_observations: bool = True,
    annotations: bool = True,
    feature_names: Mapping[str, Sequence[str]] | None = None,
    data_file_size_mb: float = 100.0,
    chunks_size: int = 1000,
) -> Path:
    """Write a TED :class:`~torchrl_grrl.data.TrajectoryDataset` as a LeRobot v3.0 dataset, atomically.

    Every trajectory (demos, hindsight failures, rollouts) becomes one episode;
    every per-step column one feature (names in the module docstring), cameras
    image columns (PNG), the trajectory instruction its task. The dataset is
    built in ``<root>.tmp-<id>`` and renamed to ``root``: an interrupted export
    leaves no ``root``.

    Args:
        dataset (TrajectoryDataset): the data.
        root (path): the LeRobot dataset directory; must not exist.

    Keyword Args:
        fps (float): frames per second (``timestamp = frame_index / fps``).
        robot_type (str, optional): LeRobot's ``robot_type``.
        instructions (sequence of str, optional): one task string per
            trajectory instead of the dataset's instructions.
        next_observations (bool): write the ``("next", ...)`` observation
            columns (``next.observation.*``; exact round trip). With ``False``
            only the ``next`` signals (reward, done, terminated, truncated) and
            ``next`` columns without a current-step twin are written; the
            importer rebuilds the rest from the following frame (the last
            frame's ``next`` observation then repeats the last observation).
            Defaults to ``True``.
        annotations (bool): also write the dataset's annotations (progress,
            filter mask) as features. Defaults to ``True``.
        feature_names (dict, optional): LeRobot feature name -> names of the
            vector entries (``info.json``'s ``names``), e.g. joint names.
        data_file_size_mb (float): start a new data file once one holds this
            many MB (episodes never span files). Defaults to 100 (LeRobot's).
        chunks_size (int): files per ``chunk-XXX`` folder. Defaults to 1000.

    Returns:
        ``Path(root)``.

    Examples:
        >>> import tempfile
        >>> from torchrl_grrl.data import TrajectoryDataset
        >>> from torchrl_grrl.data.synthetic import waypoint_demonstrations
        >>> d = tempfile.mkdtemp()
        >>> ds = TrajectoryDataset.create(f"{d}/ted", *waypoint_demonstrations(2, seed=0))
        >>> root = export_lerobot(ds, f"{d}/lerobot", fps=25)
        >>> sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())[:3]
        ['data/chunk-000/file-000.parquet', 'meta/episodes/chunk-000/file-000.parquet', 'meta/grrl.json']
    """
    pa, _ = _pa()
    root = Path(root)
    if not isinstance(dataset, TrajectoryDataset):
        raise TypeError(f"export_lerobot: expected a TrajectoryDataset, got {type(dataset)}.")
    if not (isinstance(fps, (int, float)) and fps > 0 and math.isfinite(fps)):
        raise ValueError(f"export_lerobot: fps must be a positive number, got {fps!r}.")
    if data_file_size_mb <= 0 or chunks_size < 1:
        raise ValueError(f"export_lerobot: data_file_size_mb must be > 0 and chunks_size >= 1, got "
                         f"{data_file_size_mb}, {chunks_size}.")
    if root.exists():
        raise FileExistsError(f"export_lerobot: {str(root)!r} already exists.")
    n_traj = dataset.num_trajectories
    metadata = dataset.metadata
    texts = list(instructions) if instructions is not None else [m.instruction for m in metadata]
    if len(texts) != n_traj or not all(isinstance(t, str) and t for t in texts):
        raise ValueError(f"export_lerobot: need one non-empty task string per trajectory ({n_traj}), got "
                         f"{len(texts)}.")
    annotation_keys = {_key_str(k) for k in dataset.annotation_keys} if annotations else set()
    first = dataset.trajectory(0, annotations=annotations)
    features, dropped = _features_of(first, annotation_keys, next_observations=next_observations)
    names = dict(feature_names or {})
    unknown = set(names) - {f.name for f in features}
    if unknown:
        raise ValueError(f"export_lerobot: feature_names for unknown features {sorted(unknown)}.")
    for f in features:
        if f.name in names and (f.image or len(names[f.name]) != f.lerobot_shape[0]):
            raise ValueError(f"export_lerobot: feature_names[{f.name!r}] has {len(names[f.name])} names for a "
                             f"feature of shape {f.lerobot_shape}.")
    tasks = list(dict.fromkeys(texts))
    task_index = {t: i for i, t in enumerate(tasks)}

    tmp = root.with_name(f"{root.name}.tmp-{uuid.uuid4().hex}")
    tmp.mkdir(parents=True)
    try:
        stats = _Stats()
        book = {k: [] for k in ("timestamp", "frame_index", "episode_index", "index", "task_index")}
        episodes = {k: [] for k in ("episode_index", "tasks", "length", "data/chunk_index", "data/file_index",
                                    "dataset_from_index", "dataset_to_index", "meta/episodes/chunk_index",
                                    "meta/episodes/file_index", "grrl/success", "grrl/labels_known",
                                    "grrl/source", "grrl/parent", "grrl/policy_version",
                                    "grrl/retry_keyframes", "grrl/extra")}
        hf_meta = {b"huggingface": json.dumps({"info": {"features": {
            **{f.name: f.hf() for f in features},
            "timestamp": {"dtype": "float32", "_type": "Value"},
            **{k: {"dtype": "int64", "_type": "Value"} for k in BOOKKEEPING[1:]},
        }}}).encode()}
        file_no, buffered, nbytes, row = 0, [], 0, 0

        def flush():
            nonlocal file_no, buffered, nbytes
            if not buffered:
                return
            cols = {f.name: pa.concat_arrays([b[0][f.name] for b in buffered]) for f in features}
            for k in BOOKKEEPING:
                cols[k] = pa.array(np.concatenate([b[1][k] for b in buffered]))
            table = pa.table(cols).replace_schema_metadata(hf_meta)
            chunk, fidx = divmod(file_no, chunks_size)
            _write_parquet(table, tmp / DATA_PATH.format(chunk_index=chunk, file_index=fidx))
            file_no, buffered, nbytes = file_no + 1, [], 0

        for i in range(n_traj):
            traj = first if i == 0 else dataset.trajectory(i, annotations=annotations)
            T = traj.shape[0]
            cols = {}
            for f in features:
                value = traj.get(f.key)  # one schema for all trajectories (TrajectoryDataset checks it)
                cols[f.name] = _arrow_column(f, value)
                stats.update(f, value)
            frame = np.arange(T, dtype=np.int64)
            bk = {"timestamp": (frame / float(fps)).astype(np.float32), "frame_index": frame,
                  "episode_index": np.full(T, i, dtype=np.int64), "index": row + frame,
                  "task_index": np.full(T, task_index[texts[i]], dtype=np.int64)}
            for k in book:
                book[k].append(bk[k])
            chunk, fidx = divmod(file_no, chunks_size)
            m = metadata[i]
            for k, v in (("episode_index", i), ("tasks", [texts[i]]), ("length", T),
                         ("data/chunk_index", chunk), ("data/file_index", fidx), ("dataset_from_index", row),
                         ("dataset_to_index", row + T), ("meta/episodes/chunk_index", 0),
                         ("meta/episodes/file_index", 0), ("grrl/success", m.success),
                         ("grrl/labels_known", m.labels_known), ("grrl/source", m.source),
                         ("grrl/parent", m.parent), ("grrl/policy_version", m.policy_version),
                         ("grrl/retry_keyframes", list(m.retry_keyframes)), ("grrl/extra", json.dumps(m.extra))):
                episodes[k].append(v)
            buffered.append((cols, bk))
            nbytes += sum(c.nbytes for c in cols.values())
            row += T
            if nbytes >= data_file_size_mb * 2**20:
                flush()
        flush()

        ep_types = {"episode_index": pa.int64(), "tasks": pa.list_(pa.string()), "length": pa.int64(),
                    "grrl/success": pa.bool_(), "grrl/labels_known": pa.bool_(), "grrl/source": pa.string(),
                    "grrl/parent": pa.int64(), "grrl/policy_version": pa.int64(),
                    "grrl/retry_keyframes": pa.list_(pa.int64()), "grrl/extra": pa.string()}
        _write_parquet(pa.table({k: pa.array(v, ep_types.get(k, pa.int64())) for k, v in episodes.items()}),
                       tmp / EPISODES_PATH.format(chunk_index=0, file_index=0))
        # pandas metadata makes `task` the index, as LeRobot's `pd.read_parquet(tasks.parquet)` expects
        pandas_meta = {"index_columns": ["task"], "column_indexes": [], "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
             "metadata": None}], "creator": {"library": "pyarrow", "version": pa.__version__},
            "pandas_version": "2.2.0"}
        _write_parquet(pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                                 "task": pa.array(tasks, pa.string())}).replace_schema_metadata(
            {b"pandas": json.dumps(pandas_meta).encode()}), tmp / TASKS_PATH)

        all_book = {k: np.concatenate(v) for k, v in book.items()}
        stats_json = {**stats.to_json(features), **_bookkeeping_stats(all_book)}
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": robot_type,
            "total_episodes": n_traj,
            "total_frames": row,
            "total_tasks": len(tasks),
            "chunks_size": int(chunks_size),
            "data_files_size_in_mb": data_file_size_mb,
            "video_files_size_in_mb": 200,
            "fps": fps,
            "splits": {"train": f"0:{n_traj}"},
            "data_path": DATA_PATH,
            "video_path": None,
            "features": {
                **{f.name: f.info(list(names[f.name]) if f.name in names else None) for f in features},
                "timestamp": {"dtype": "float32", "shape": [1], "names": None},
                **{k: {"dtype": "int64", "shape": [1], "names": None} for k in BOOKKEEPING[1:]},
            },
        }
        grrl = {
            "format_version": GRRL_FORMAT_VERSION,
            "env_id": dataset.env_id,
            "features": {f.name: {"key": _key_str(f.key), "shape": list(f.ted_shape), "dtype": str(f.dtype),
                                  "annotation": f.annotation} for f in features},
            "rebuilt_next": dropped,
        }
        for rel, payload in ((INFO_PATH, info), (STATS_PATH, stats_json), (GRRL_PATH, grrl)):
            write_json_atomic(tmp / rel, payload, indent=4, default=None)
        os.rename(tmp, root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return root


# ----------------------------------------------------------------------------- import
def _read_json(path: Path, rel: str) -> Any:
    if not path.is_file():
        raise LeRobotFormatError(f"import_lerobot: {rel} is missing under {str(path.parents[1])!r}.")
    try:
        with open(path) as f:
            return json.load(f)
    except json.JSONDecodeError as err:
        raise LeRobotFormatError(f"import_lerobot: {rel} is not valid JSON: {err}") from err


def _read_table(path: Path, rel: str):
    _, pq = _pa()
    if not path.is_file():
        raise LeRobotFormatError(f"import_lerobot: {rel} is missing under {str(path.parents[len(Path(rel).parts) - 1])!r}.")
    try:
        return pq.read_table(path)
    except Exception as err:  # pyarrow raises ArrowInvalid / OSError on a corrupt file
        raise LeRobotFormatError(f"import_lerobot: {rel} is not a readable parquet file: {err}") from err


@dataclass
class _InFeature:
    name: str
    key: NestedKey
    image: bool
    dtype: str  # LeRobot dtype of the stored values ("uint8" for images)
    shape: tuple  # as declared in info.json
    ted_shape: tuple
    annotation: bool = False

    @property
    def hwc(self) -> tuple:
        c, h, w = self.ted_shape
        return (h, w, c)


def _in_features(info: dict, grrl: dict | None, *, key_map, ignore: set, info_rel: str) -> list[_InFeature]:
    declared = info.get("features")
    if not isinstance(declared, dict) or not declared:
        raise LeRobotFormatError(f"import_lerobot: {info_rel} has no 'features' table.")
    exact = (grrl or {}).get("features", {})
    out, seen = [], {}
    for name, ft in declared.items():
        if name in BOOKKEEPING or name in ignore:
            continue
        if not isinstance(ft, dict) or "dtype" not in ft or "shape" not in ft:
            raise LeRobotFormatError(f"import_lerobot: feature {name!r} in {info_rel} has no dtype/shape.")
        dtype, shape = ft["dtype"], tuple(int(s) for s in ft["shape"])
        if dtype in ("video", "audio"):
            raise LeRobotFormatError(
                f"import_lerobot: feature {name!r} in {info_rel} is stored as {dtype}; only image columns "
                f"are read (no {dtype} decoder here). Pass ignore_features=[{name!r}] to drop it, or "
                "record the dataset with image columns (LeRobot's use_videos=False)."
            )
        image = dtype == "image"
        if not image and dtype not in _LEROBOT_TO_TORCH:
            raise LeRobotFormatError(
                f"import_lerobot: feature {name!r} in {info_rel} has dtype {dtype!r}, which has no tensor "
                f"equivalent here (supported: image, {', '.join(sorted(_LEROBOT_TO_TORCH))}); pass "
                f"ignore_features=[{name!r}] to drop it."
            )
        if image:
            if len(shape) != 3:
                raise LeRobotFormatError(f"import_lerobot: image feature {name!r} in {info_rel} has shape "
                                         f"{list(shape)}; expected (height, width, channels).")
            names = ft.get("names") or []
            chw = bool(names) and names[0] in ("channel", "channels")
            c, h, w = shape if chw else (shape[2], shape[0], shape[1])
            ted_shape = (c, h, w)
        elif len(shape) != 1 or shape[0] < 1:
            raise LeRobotFormatError(f"import_lerobot: feature {name!r} in {info_rel} has shape {list(shape)}; "
                                     "only scalars (1,), vectors (n,) and images are read.")
        else:
            ted_shape = shape
        key = canonical_key(name, key_map)
        annotation = False
        if name in exact:  # our own export: the exact TED key, shape and dtype
            e = exact[name]
            key = unravel_key(tuple(e["key"].split("/"))) if not (key_map and name in key_map) else key
            exact_shape, annotation = tuple(e["shape"]), bool(e.get("annotation", False))
            want = e["dtype"].split(".")[-1]
            fits = exact_shape == ted_shape if image else math.prod(exact_shape) == shape[0]
            if want != ("uint8" if image else dtype) or not fits:
                raise LeRobotFormatError(
                    f"import_lerobot: feature {name!r}: {info_rel} declares {dtype} {list(shape)} but "
                    f"{GRRL_PATH} says {e['dtype']} {e['shape']}.")
            ted_shape = exact_shape
        if key in seen:
            raise LeRobotFormatError(f"import_lerobot: features {seen[key]!r} and {name!r} of {info_rel} both "
                                     f"map to the key {key!r}; pass a key_map.")
        seen[key] = name
        out.append(_InFeature(name, key, image, "uint8" if image else dtype, shape, ted_shape, annotation))
    return out


def _arrow_dtype_name(t) -> str | None:
    try:
        return np.dtype(t.to_pandas_dtype()).name
    except (NotImplementedError, TypeError):
        return None


def _check_schema(schema, rel: str, features: list[_InFeature], declared: set, info_rel: str) -> None:
    pa, _ = _pa()
    cols = set(schema.names)
    for f in features:
        if f.name not in cols:
            raise LeRobotFormatError(
                f"import_lerobot: feature {f.name!r} declared in {info_rel} is missing from {rel} "
                f"(its columns: {sorted(cols)}).")
    for b in ("index", "episode_index", "frame_index"):
        if b not in cols:
            raise LeRobotFormatError(f"import_lerobot: {rel} has no {b!r} column (LeRobot bookkeeping).")
    extra = cols - declared - {"__index_level_0__"}
    if extra:
        raise LeRobotFormatError(
            f"import_lerobot: column(s) {sorted(extra)} of {rel} are not features of {info_rel} "
            f"(misnamed? declared: {sorted(declared)}).")
    for f in features:
        t = schema.field(f.name).type
        if f.image:
            ok = pa.types.is_struct(t) and t.get_field_index("bytes") >= 0
            got = str(t)
        elif f.shape == (1,):
            ok = not pa.types.is_nested(t) and _arrow_dtype_name(t) == f.dtype
            got = str(t)
        else:
            listy = pa.types.is_fixed_size_list(t) or pa.types.is_list(t) or pa.types.is_large_list(t)
            ok = (listy and _arrow_dtype_name(t.value_type) == f.dtype
                  and (not pa.types.is_fixed_size_list(t) or t.list_size == f.shape[0]))
            got = str(t)
        if not ok:
            raise LeRobotFormatError(
                f"import_lerobot: feature {f.name!r} in {rel} is stored as {got}, but {info_rel} declares "
                f"{'image' if f.image else f.dtype} of shape {list(f.shape)}.")


def _decode(f: _InFeature, column, rel: str, info_rel: str) -> torch.Tensor:
    pa, _ = _pa()
    col = column.combine_chunks() if hasattr(column, "combine_chunks") else column
    n = len(col)
    if col.null_count:
        raise LeRobotFormatError(f"import_lerobot: feature {f.name!r} in {rel} has {col.null_count} null values.")
    if f.image:
        from PIL import Image

        out = np.empty((n, *f.ted_shape), dtype=np.uint8)
        blobs = col.field("bytes").to_pylist()
        for r, blob in enumerate(blobs):
            if blob is None:
                raise LeRobotFormatError(f"import_lerobot: feature {f.name!r} in {rel}, row {r}: no image "
                                         "bytes (images stored as separate files are not read).")
            arr = np.asarray(Image.open(io.BytesIO(blob)))
            arr = arr[..., None] if arr.ndim == 2 else arr
            if arr.shape != f.hwc or arr.dtype != np.uint8:
                raise LeRobotFormatError(
                    f"import_lerobot: feature {f.name!r} in {rel}, row {r}: image of shape {list(arr.shape)} "
                    f"(height, width, channels) {arr.dtype}, but {info_rel} declares {list(f.hwc)} uint8.")
            out[r] = arr.transpose(2, 0, 1)
        return torch.from_numpy(out)
    if f.shape == (1,):
        arr = col.to_numpy(zero_copy_only=False).reshape(n, 1)
    else:
        if not pa.types.is_fixed_size_list(col.type):
            lengths = col.value_lengths().to_numpy(zero_copy_only=False)
            bad = np.nonzero(lengths != f.shape[0])[0]
            if bad.size:
                raise LeRobotFormatError(
                    f"import_lerobot: feature {f.name!r} in {rel}, row {int(bad[0])}: {int(lengths[bad[0]])} "
                    f"values, but {info_rel} declares shape {list(f.shape)}.")
        arr = col.flatten().to_numpy(zero_copy_only=False).reshape(n, f.shape[0])
    return torch.from_numpy(np.array(arr)).reshape(n, *f.ted_shape)  # a writable copy


def _episode_rows(table, rel: str) -> list[dict]:
    need = ("episode_index", "length", "dataset_from_index", "dataset_to_index", "data/chunk_index",
            "data/file_index")
    for c in need:
        if c not in table.column_names:
            raise LeRobotFormatError(f"import_lerobot: {rel} has no {c!r} column (LeRobot v3 episode table).")
    return table.select([c for c in table.column_names if not c.startswith("stats/")]).to_pylist()


def import_lerobot(
    root: str | os.PathLike,
    dest: str | os.PathLike,
    *,
    key_map: Mapping[str, NestedKey] | None = None,
    ignore_features: Sequence[str] = (),
    require: Sequence[str] = ("action", "observation.state"),
    success: bool = True,
    source: str = "teleop",
    env_spec=None,
    env_id: str | None = None,
    transform: Callable[[TensorDictBase, TrajectoryMetadata], tuple[TensorDictBase, TrajectoryMetadata]]
    | None = None,
) -> TrajectoryDataset:
    """Read a LeRobot v3 dataset from disk into a new :class:`~torchrl_grrl.data.TrajectoryDataset`.

    Episodes come from ``meta/episodes`` (row spans ``dataset_from_index`` ..
    ``dataset_to_index`` of the data files), features are mapped to the
    canonical keys (:func:`canonical_key`: ``action``, ``("observation",
    "state")``, ``("observation", "image", cam)`` as uint8 ``[T, C, H, W]``,
    ...), the task string of each episode becomes its instruction. What TED
    needs and a LeRobot recording lacks is completed: the paper's sparse
    terminal reward (:func:`~torchrl_grrl.data.terminal_success_reward`) when
    there is no ``next.reward``, ``("next", "done" / "terminated" /
    "truncated")`` at the last frame, and each ``("next", "observation", ...)``
    from the following frame (the last frame repeats its own). A dataset
    written by :func:`export_lerobot` comes back exactly (keys, shapes, dtypes,
    trajectory metadata, annotations).

    Everything is checked before ``dest`` appears: a missing, misnamed,
    mis-typed or mis-shaped feature raises :class:`LeRobotFormatError` naming
    the feature and the file; the dataset is built in ``<dest>.tmp-<id>`` and
    renamed at the end.

    Args:
        root (path): the LeRobot dataset directory (``meta/info.json`` inside).
        dest (path): the TrajectoryDataset to create; must not exist.

    Keyword Args:
        key_map (dict, optional): LeRobot feature name -> TED key, overriding
            the default mapping (e.g. ``{"observation.environment_state":
            ("observation", "privileged")}``).
        ignore_features (sequence of str): features not to read (e.g. video
            features, which are not decoded here).
        require (sequence of str): features that must be there. Defaults to
            ``("action", "observation.state")``.
        success (bool): success flag of episodes whose data says nothing about
            it (no ``grrl/success`` column, no ``next.success`` feature):
            LeRobot recordings are demonstrations. Defaults to ``True``.
        source (str): :attr:`TrajectoryMetadata.source` of such episodes.
            Defaults to ``"teleop"``.
        env_spec (Composite, optional), env_id (str, optional): passed to
            :meth:`TrajectoryDataset.create`.
        transform (callable, optional): ``(trajectory, metadata) ->
            (trajectory, metadata)``, applied to every completed ``[T]``
            trajectory and its :class:`TrajectoryMetadata` before they are
            written (derived columns, facts a consumer reads, checks of the
            keys it needs); an error it raises leaves nothing written.

    Examples:
        >>> import tempfile
        >>> from torchrl_grrl.data import TrajectoryDataset
        >>> from torchrl_grrl.data.synthetic import waypoint_demonstrations
        >>> d = tempfile.mkdtemp()
        >>> ds = TrajectoryDataset.create(f"{d}/ted", *waypoint_demonstrations(2, seed=0))
        >>> back = import_lerobot(export_lerobot(ds, f"{d}/lerobot", fps=25), f"{d}/back")
        >>> back.num_trajectories, len(back) == len(ds)
        (2, True)
    """
    root, dest = Path(root), Path(dest)
    if dest.exists():
        raise FileExistsError(f"import_lerobot: {str(dest)!r} already exists.")
    if not root.is_dir():
        raise FileNotFoundError(f"import_lerobot: no LeRobot dataset at {str(root)!r}.")
    info_rel = INFO_PATH
    info = _read_json(root / INFO_PATH, INFO_PATH)
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3."):
        raise LeRobotFormatError(
            f"import_lerobot: {info_rel} has codebase_version {version!r}; only LeRobot v3.x datasets are "
            "read (convert a v2.1 dataset with LeRobot's convert_dataset_v21_to_v30 first).")
    fps = info.get("fps")
    if not isinstance(fps, (int, float)) or fps <= 0:
        raise LeRobotFormatError(f"import_lerobot: {info_rel} has no positive 'fps' (got {fps!r}).")
    data_path = info.get("data_path") or DATA_PATH
    grrl = _read_json(root / GRRL_PATH, GRRL_PATH) if (root / GRRL_PATH).is_file() else None
    declared_all = set(info.get("features") or {})
    for name in require:
        if name not in declared_all and name not in ignore_features:
            raise LeRobotFormatError(
                f"import_lerobot: required feature {name!r} is missing from {info_rel} (features there: "
                f"{sorted(declared_all)}); pass key_map / require to use another name.")
    unknown = set(ignore_features) - declared_all
    if unknown:
        raise LeRobotFormatError(f"import_lerobot: ignore_features {sorted(unknown)} are not features of {info_rel}.")
    features = _in_features(info, grrl, key_map=dict(key_map or {}), ignore=set(ignore_features), info_rel=info_rel)

    # tasks: task_index -> string (the string is the pandas index: column "task" or "__index_level_0__")
    tasks_table = _read_table(root / TASKS_PATH, TASKS_PATH)
    text_col = next((c for c in ("task", "__index_level_0__") if c in tasks_table.column_names), None)
    if text_col is None or "task_index" not in tasks_table.column_names:
        raise LeRobotFormatError(f"import_lerobot: {TASKS_PATH} needs 'task_index' and 'task' columns, has "
                                 f"{tasks_table.column_names}.")
    tasks = dict(zip(tasks_table.column("task_index").to_pylist(), tasks_table.column(text_col).to_pylist()))

    ep_files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not ep_files:
        raise LeRobotFormatError("import_lerobot: meta/episodes/chunk-*/file-*.parquet is missing "
                                 f"under {str(root)!r}.")
    rows: list[dict] = []
    for p in ep_files:
        rel = p.relative_to(root).as_posix()
        rows.extend(_episode_rows(_read_table(p, rel), rel))
    rows.sort(key=lambda r: int(r["episode_index"]))
    total = sum(int(r["length"]) for r in rows)
    if info.get("total_frames") is not None and int(info["total_frames"]) != total:
        raise LeRobotFormatError(f"import_lerobot: {info_rel} says total_frames={info['total_frames']} but the "
                                 f"episode table sums to {total} frames.")

    def file_of(r):
        return data_path.format(chunk_index=int(r["data/chunk_index"]), file_index=int(r["data/file_index"]))

    # every data file's schema is checked before anything is written
    _, pq = _pa()
    groups: list[tuple[str, list[dict]]] = []
    for r in rows:
        rel = file_of(r)
        if groups and groups[-1][0] == rel:
            groups[-1][1].append(r)
        else:
            groups.append((rel, [r]))
    for rel in dict.fromkeys(g[0] for g in groups):
        if not (root / rel).is_file():
            raise LeRobotFormatError(f"import_lerobot: data file {rel} (named by meta/episodes) is missing "
                                     f"under {str(root)!r}.")
        try:
            schema = pq.read_schema(root / rel)
        except Exception as err:
            raise LeRobotFormatError(f"import_lerobot: {rel} is not a readable parquet file: {err}") from err
        _check_schema(schema, rel, features, declared_all, info_rel)

    rebuilt = [unravel_key(tuple(k.split("/"))) for k in (grrl or {}).get("rebuilt_next", [])]
    by_key = {f.key: f for f in features}
    if grrl is None:  # a user's recording: every observation without a next twin is rebuilt
        rebuilt = [("next", *_parts(f.key)) for f in features
                   if _parts(f.key)[0] == "observation" and ("next", *_parts(f.key)) not in by_key]

    tmp = dest.with_name(f"{dest.name}.tmp-{uuid.uuid4().hex}")
    ds = None
    annotations: dict[NestedKey, list[torch.Tensor]] = {f.key: [] for f in features if f.annotation}
    try:
        for rel, js in groups:
            table = _read_table(root / rel, rel)
            cols = {f.key: _decode(f, table.column(f.name), rel, info_rel) for f in features}
            index = table.column("index").to_numpy()
            ep_col = table.column("episode_index").to_numpy()
            frame_col = table.column("frame_index").to_numpy()
            task_col = table.column("task_index").to_numpy() if "task_index" in table.column_names else None
            pos_of = {int(v): p for p, v in enumerate(index)}
            trajs, metas = [], []
            for r in js:
                ep, L = int(r["episode_index"]), int(r["length"])
                lo, hi = int(r["dataset_from_index"]), int(r["dataset_to_index"])
                start = pos_of.get(lo)
                if hi - lo != L or L < 1 or start is None or start + L > len(index) or not np.array_equal(
                        index[start:start + L], np.arange(lo, hi)):
                    raise LeRobotFormatError(
                        f"import_lerobot: episode {ep} (meta/episodes: rows {lo}..{hi}, length {L}) is not a "
                        f"contiguous run of 'index' in {rel}.")
                sl = slice(start, start + L)
                if not (np.all(ep_col[sl] == ep) and np.array_equal(frame_col[sl], np.arange(L))):
                    raise LeRobotFormatError(f"import_lerobot: episode {ep} in {rel}: 'episode_index' / "
                                             "'frame_index' do not match meta/episodes.")
                if task_col is None:
                    listed = r.get("tasks") or []
                    if len(listed) != 1:
                        raise LeRobotFormatError(f"import_lerobot: {rel} has no 'task_index' and episode {ep} "
                                                 f"lists tasks {listed} in meta/episodes.")
                    text = listed[0]
                else:
                    ids = set(task_col[sl].tolist())
                    if len(ids) != 1 or next(iter(ids)) not in tasks:
                        raise LeRobotFormatError(
                            f"import_lerobot: episode {ep} in {rel} has task_index {sorted(ids)}; one task per "
                            f"episode, listed in {TASKS_PATH}, is needed (its instruction).")
                    text = tasks[next(iter(ids))]
                td = TensorDict({k: v[sl] for k, v in cols.items() if k not in annotations}, [L])
                for k in annotations:
                    annotations[k].append(cols[k][sl])
                meta, td = _complete(td, r, ep, rel, text, rebuilt, success=success, source=source)
                if transform is not None:
                    td, meta = transform(td, meta)
                trajs.append(td)
                metas.append(meta)
            if ds is None:
                ds = TrajectoryDataset.create(tmp, trajs, metas, env_spec=env_spec,
                                              env_id=env_id or (grrl or {}).get("env_id"), capacity=total)
            else:
                ds.append(trajs, metas)
        for k, parts in annotations.items():
            ds.write_annotation(k, torch.cat(parts))
        os.rename(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return TrajectoryDataset(dest)


def _complete(td, row, ep, rel, text, rebuilt, *, success, source):
    """TED completion of one episode and its TrajectoryMetadata."""
    L = td.shape[0]
    last = torch.arange(L).eq(L - 1).unsqueeze(-1)
    has = set(unravel_key(k) for k in td.keys(True, True))
    col = row.get
    ok = col("grrl/success")
    if ok is None and ("next", "success") in has:
        ok = bool(td.get(("next", "success")).reshape(L, -1)[-1].all())
    ok = success if ok is None else bool(ok)
    if ("next", "done") in has:
        done = td.get(("next", "done")).reshape(L, -1).bool().any(-1)
        if not torch.equal(done, last.squeeze(-1)):
            raise LeRobotFormatError(
                f"import_lerobot: feature 'next.done' in {rel}, episode {ep}: done at frames "
                f"{done.nonzero().flatten().tolist()}; an episode must be done at its last frame ({L - 1}) only.")
    for key in rebuilt:
        obs = td.get(unravel_key(key[1:]))
        td.set(key, torch.cat([obs[1:], obs[-1:]]))  # the last frame has no successor: it repeats itself
    if ("next", "reward") not in has:
        kept = {k: td.get(k) for k in (("next", "terminated"), ("next", "truncated")) if k in has}
        td = terminal_success_reward(td, ok, terminated=True)
        for k, v in kept.items():
            td.set(k, v)
    else:
        if ("next", "done") not in has:
            td.set(("next", "done"), last.clone())
        if ("next", "terminated") not in has:
            td.set(("next", "terminated"), last.clone())
        if ("next", "truncated") not in has:
            td.set(("next", "truncated"), torch.zeros_like(last))
    if col("grrl/source") is not None:
        extra = col("grrl/extra")
        meta = TrajectoryMetadata(
            text, ok, retry_keyframes=tuple(col("grrl/retry_keyframes") or ()), labels_known=col("grrl/labels_known"),
            source=col("grrl/source"), parent=col("grrl/parent"), policy_version=col("grrl/policy_version"),
            extra=json.loads(extra) if extra else {})
    else:
        meta = TrajectoryMetadata(text, ok, source=source, extra={"lerobot_episode_index": ep})
    return meta, td


# ----------------------------------------------------------------------------- command line
def main(argv: Sequence[str] | None = None) -> Path:
    """``python -m torchrl_grrl.data.lerobot export|import SRC DEST [...]`` (see ``docs/lerobot.md``)."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m torchrl_grrl.data.lerobot",
                                     description="LeRobot v3 datasets in and out of a TrajectoryDataset.")
    sub = parser.add_subparsers(dest="command", required=True)
    ex = sub.add_parser("export", help="TrajectoryDataset SRC -> LeRobot v3 dataset DEST")
    ex.add_argument("src")
    ex.add_argument("dest")
    ex.add_argument("--fps", type=float, required=True, help="frames per second of the data")
    ex.add_argument("--robot-type", default=None)
    ex.add_argument("--no-next-observations", action="store_true",
                    help="leave out next.observation.* (the importer rebuilds them from the next frame)")
    ex.add_argument("--no-annotations", action="store_true", help="leave out progress / filter annotations")
    im = sub.add_parser("import", help="LeRobot v3 dataset SRC -> TrajectoryDataset DEST")
    im.add_argument("src")
    im.add_argument("dest")
    im.add_argument("--map", action="append", default=[], metavar="NAME=KEY",
                    help="feature NAME -> TED key KEY (parts joined by '/'), e.g. "
                         "observation.environment_state=observation/privileged")
    im.add_argument("--ignore", action="append", default=[], metavar="NAME", help="a feature not to read")
    im.add_argument("--require", action="append", default=None, metavar="NAME",
                    help="a feature that must be there (default: action and observation.state)")
    im.add_argument("--failures", action="store_true",
                    help="episodes without success information are failures (default: successes)")
    args = parser.parse_args(argv)
    if args.command == "export":
        fps = int(args.fps) if float(args.fps).is_integer() else args.fps
        out = export_lerobot(TrajectoryDataset(args.src), args.dest, fps=fps, robot_type=args.robot_type,
                             next_observations=not args.no_next_observations,
                             annotations=not args.no_annotations)
        print(f"[lerobot] wrote {out}")
        return out
    key_map = {}
    for item in args.map:
        name, sep, key = item.partition("=")
        if not sep or not name or not key:
            parser.error(f"--map expects NAME=KEY, got {item!r}")
        key_map[name] = unravel_key(tuple(key.split("/")))
    ds = import_lerobot(args.src, args.dest, key_map=key_map, ignore_features=args.ignore,
                        require=tuple(args.require) if args.require is not None else ("action", "observation.state"),
                        success=not args.failures)
    print(f"[lerobot] wrote {ds}")
    return ds.root


if __name__ == "__main__":
    main()
