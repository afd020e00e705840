"""LeRobot v3 export / import: the layout, round trips (our importer and TorchRL's reader), bad input."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from tensordict import TensorDict

from torchrl_grrl.data import TrajectoryDataset, TrajectoryMetadata, add_hindsight_failures
from torchrl_grrl.data.lerobot import (
    LeRobotFormatError,
    canonical_key,
    export_lerobot,
    import_lerobot,
    lerobot_feature_name,
)
from torchrl_grrl.data.synthetic import waypoint_demonstrations

T_LENS = (6, 9, 4)


def make_traj(T, seed):
    """A TED trajectory with every kind of column the recipes write (bytemini's layout, tiny)."""
    g = torch.Generator().manual_seed(seed)
    last = torch.arange(T).eq(T - 1).unsqueeze(-1)
    img = lambda: torch.randint(0, 256, (T, 3, 5, 4), generator=g, dtype=torch.uint8)  # noqa: E731
    prev = torch.randn(T, 2, generator=g)
    prev[0] = float("nan")  # the recipes' "previous action" is NaN at t=0
    state = torch.randn(T + 1, 3, generator=g)
    return TensorDict({
        ("observation", "state"): state[:-1],
        ("observation", "privileged"): torch.randn(T, 4, generator=g, dtype=torch.float64),
        ("observation", "last_action"): prev,
        ("observation", "image", "head"): img(),
        ("observation", "image", "left_wrist"): img(),
        "action": torch.rand(T, 2, generator=g) * 2 - 1,
        "suboptimal_label": torch.rand(T, generator=g) < 0.3,
        "failed_attempt_label": torch.rand(T, generator=g) < 0.2,
        "stage_flags": torch.rand(T, 5, generator=g) < 0.5,
        "failure_code": torch.randint(0, 4, (T, 1), generator=g),
        ("next", "observation", "state"): state[1:],
        ("next", "observation", "privileged"): torch.randn(T, 4, generator=g, dtype=torch.float64),
        ("next", "observation", "last_action"): torch.randn(T, 2, generator=g),
        ("next", "observation", "image", "head"): img(),
        ("next", "observation", "image", "left_wrist"): img(),
        ("next", "reward"): last.float() * (seed % 2),
        ("next", "done"): last.clone(),
        ("next", "terminated"): last.clone(),
        ("next", "truncated"): torch.zeros(T, 1, dtype=torch.bool),
    }, [T])


@pytest.fixture
def ted(tmp_path):
    """Demos with retries, their hindsight failures, a rollout, and an annotation."""
    trajs = [make_traj(T, s) for s, T in enumerate(T_LENS)]
    meta = [TrajectoryMetadata("lace the shoe", True, retry_keyframes=(2, 4), extra={"seed": 7}),
            TrajectoryMetadata("lace the shoe", False),
            TrajectoryMetadata("thread the left eyelet", True, source="rollout", policy_version=3)]
    ds = TrajectoryDataset.create(tmp_path / "ted", trajs, meta, env_id="toy")
    add_hindsight_failures(ds)
    ds = TrajectoryDataset(tmp_path / "ted")
    ds.write_annotation("progress", torch.linspace(0, 1, len(ds)))
    return ds


def assert_same_dataset(a: TrajectoryDataset, b: TrajectoryDataset):
    assert (a.num_trajectories, len(a)) == (b.num_trajectories, len(b))
    assert a.metadata == b.metadata
    assert a.traj_length.tolist() == b.traj_length.tolist()
    assert sorted(map(str, a.annotation_keys)) == sorted(map(str, b.annotation_keys))
    da, db = a.data, b.data
    assert set(da.keys(True, True)) == set(db.keys(True, True))
    for k in da.keys(True, True):
        x, y = da.get(k), db.get(k)
        assert (x.dtype, x.shape) == (y.dtype, y.shape), k
        torch.testing.assert_close(x.as_subclass(torch.Tensor), y.as_subclass(torch.Tensor),
                                   rtol=0, atol=0, equal_nan=True, msg=str(k))


def test_layout_info_tasks_episodes(ted, tmp_path):
    root = export_lerobot(ted, tmp_path / "lr", fps=25, robot_type="bytemini",
                          feature_names={"action": ["vx", "vy"]})
    files = sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())
    assert files == ["data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet",
                     "meta/grrl.json", "meta/info.json", "meta/stats.json", "meta/tasks.parquet"]
    assert not list(tmp_path.glob("*.tmp-*"))
    info = json.loads((root / "meta/info.json").read_text())
    n_ep = ted.num_trajectories  # 3 recorded + 2 hindsight failures of the first
    assert n_ep == 5
    assert (info["codebase_version"], info["fps"], info["robot_type"]) == ("v3.0", 25, "bytemini")
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (n_ep, len(ted), 2)
    assert info["splits"] == {"train": f"0:{n_ep}"} and info["video_path"] is None
    f = info["features"]
    assert f["observation.images.head"] == {"dtype": "image", "shape": [5, 4, 3],
                                            "names": ["height", "width", "channels"]}
    assert f["action"] == {"dtype": "float32", "shape": [2], "names": ["vx", "vy"]}
    assert f["observation.state"]["shape"] == [3] and f["observation.privileged"]["dtype"] == "float64"
    assert f["suboptimal_label"] == {"dtype": "bool", "shape": [1], "names": None}
    assert f["stage_flags"]["shape"] == [5] and f["failure_code"]["dtype"] == "int64"
    assert f["next.reward"]["shape"] == [1] and f["next.observation.images.left_wrist"]["dtype"] == "image"
    assert f["progress"]["dtype"] == "float32"
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert f[k]["shape"] == [1]
    # tasks: the string is the (pandas) index, as LeRobot reads it
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks.column("task").to_pylist() == ["lace the shoe", "thread the left eyelet"]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    lengths = ted.traj_length.tolist()
    assert [e["length"] for e in eps] == lengths
    assert [e["dataset_from_index"] for e in eps] == ted.traj_start.tolist()
    assert [e["dataset_to_index"] - e["dataset_from_index"] for e in eps] == lengths
    assert [e["tasks"] for e in eps][:3] == [["lace the shoe"], ["lace the shoe"], ["thread the left eyelet"]]
    assert [e["grrl/source"] for e in eps] == ["teleop", "teleop", "rollout", "hindsight", "hindsight"]
    assert eps[0]["grrl/retry_keyframes"] == [2, 4] and eps[3]["grrl/parent"] == 0
    # frames: bookkeeping columns and PNG images
    data = pq.read_table(root / "data/chunk-000/file-000.parquet")
    assert data.column("index").to_pylist() == list(range(len(ted)))
    assert data.column("frame_index").to_pylist()[:7] == [0, 1, 2, 3, 4, 5, 0]
    np.testing.assert_allclose(data.column("timestamp").to_numpy()[:3], [0, 0.04, 0.08], rtol=1e-6)
    assert data.column("observation.images.head")[0].as_py()["bytes"][:8] == b"\x89PNG\r\n\x1a\n"
    hf = json.loads(data.schema.metadata[b"huggingface"])["info"]["features"]
    assert hf["observation.images.head"] == {"_type": "Image"}
    assert hf["action"] == {"feature": {"dtype": "float32", "_type": "Value"}, "length": 2, "_type": "Sequence"}
    # stats: per channel in [0, 1] for images, NaN-free for the "previous action" with NaN at t=0
    stats = json.loads((root / "meta/stats.json").read_text())
    img = ted.data["observation", "image", "head"].double() / 255
    np.testing.assert_allclose(np.array(stats["observation.images.head"]["mean"]).reshape(3),
                               img.mean((0, 2, 3)).numpy(), rtol=1e-9)
    assert np.array(stats["observation.images.head"]["max"]).shape == (3, 1, 1)
    la = ted.data["observation", "last_action"]
    np.testing.assert_allclose(stats["observation.last_action"]["mean"], la.nanmean(0).numpy(), rtol=1e-5)
    assert stats["action"]["count"] == [len(ted)]


def test_round_trip_through_our_importer_is_exact(ted, tmp_path):
    back = import_lerobot(export_lerobot(ted, tmp_path / "lr", fps=25), tmp_path / "back")
    assert_same_dataset(ted, back)
    assert back.env_id == "toy"
    assert not list(tmp_path.glob("*.tmp-*"))


def test_round_trip_over_several_data_files(ted, tmp_path):
    # a tiny file budget: one episode per data file, two files per chunk folder
    root = export_lerobot(ted, tmp_path / "lr", fps=10, data_file_size_mb=1e-6, chunks_size=2)
    files = sorted(p.relative_to(root).as_posix() for p in (root / "data").rglob("*.parquet"))
    assert files == ["data/chunk-000/file-000.parquet", "data/chunk-000/file-001.parquet",
                     "data/chunk-001/file-000.parquet", "data/chunk-001/file-001.parquet",
                     "data/chunk-002/file-000.parquet"]
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [(e["data/chunk_index"], e["data/file_index"]) for e in eps] == [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0)]
    assert_same_dataset(ted, import_lerobot(root, tmp_path / "back"))


def test_without_next_observations_they_are_rebuilt_from_the_next_frame(tmp_path):
    trajs, meta = waypoint_demonstrations(3, seed=2, max_steps=40)
    ds = TrajectoryDataset.create(tmp_path / "ted", trajs, meta)
    root = export_lerobot(ds, tmp_path / "lr", fps=25, next_observations=False)
    info = json.loads((root / "meta/info.json").read_text())
    assert "next.observation.state" not in info["features"] and "next.reward" in info["features"]
    back = import_lerobot(root, tmp_path / "back")
    for i in range(ds.num_trajectories):
        a, b = ds.trajectory(i), back.trajectory(i)
        # the synthetic demonstrator's next state is the following state, except at the end
        assert torch.equal(b["next", "observation", "state"][:-1], a["next", "observation", "state"][:-1])
        assert torch.equal(b["next", "observation", "state"][-1], a["observation", "state"][-1])
        assert torch.equal(b["action"], a["action"]) and torch.equal(b["next", "reward"], a["next", "reward"])
    assert back.metadata == ds.metadata


def _local_hub_snapshot(tmp_path, repo_id="local/grrl-demos"):
    """An HF hub cache in which ``repo_id``'s snapshot is a folder we write (no download)."""
    org, name = repo_id.split("/")
    repo_dir = tmp_path / "hf" / "hub" / f"datasets--{org}--{name}"
    commit = "0" * 40
    (repo_dir / "refs").mkdir(parents=True)
    (repo_dir / "refs" / "main").write_text(commit)
    (repo_dir / "snapshots").mkdir()
    return repo_dir / "snapshots" / commit


_TORCHRL_READ = textwrap.dedent("""
    import socket, sys
    def _no_network(*args, **kwargs):
        raise OSError("the network is off in this test")
    socket.socket.connect = socket.socket.connect_ex = _no_network
    import torch
    from torchrl.data.datasets import LeRobotExperienceReplay
    repo_id, cache, out = sys.argv[1:4]
    rb = LeRobotExperienceReplay(repo_id, root=cache, download=True, batch_size=4, key_map={
        "next.observation.images.head": ("next", "observation", "image", "head"),
        "next.observation.images.left_wrist": ("next", "observation", "image", "left_wrist")})
    data = rb[:]
    torch.save({"tensors": {k: v for k, v in data.items(True, True) if isinstance(v, torch.Tensor)},
                "instruction": list(data.get("language_instruction").tolist()),
                "sample": rb.sample().batch_size[0]}, out)
""")


def test_torchrl_lerobot_reader_reads_the_export_from_disk(ted, tmp_path):
    pytest.importorskip("datasets")
    snapshot = _local_hub_snapshot(tmp_path)
    export_lerobot(ted, snapshot, fps=25)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "HF_HOME": str(tmp_path / "hf"),
           "HF_HUB_CACHE": str(tmp_path / "hf" / "hub"), "HF_DATASETS_CACHE": str(tmp_path / "hf" / "datasets")}
    out = tmp_path / "read.pt"
    proc = subprocess.run([sys.executable, "-c", _TORCHRL_READ, "local/grrl-demos", str(tmp_path / "trl"), str(out)],
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = torch.load(out, weights_only=False)
    assert got["sample"] == 4
    tensors = got["tensors"]
    data = ted.data
    # every TED field, under the same key, with the same values and dtype (but `datasets`' torch format
    # hands float64 columns out as float32); LeRobot keeps one value per frame: [N, 1] columns come as [N]
    for k in data.keys(True, True):
        ref = data.get(k).as_subclass(torch.Tensor)
        assert k in tensors, k
        want = torch.float32 if ref.dtype == torch.float64 else ref.dtype
        assert tensors[k].dtype == want, k
        torch.testing.assert_close(tensors[k].reshape(ref.shape), ref.to(want), rtol=0, atol=0, equal_nan=True,
                                   msg=str(k))
    assert torch.equal(tensors["frame"], torch.cat([torch.arange(n) for n in ted.traj_length.tolist()]))
    expected = [ted.metadata[int(e)].instruction for e in data["episode"]]
    assert got["instruction"] == expected


# ----------------------------------------------------------------------------- bad input
@pytest.fixture
def exported(tmp_path):
    trajs, meta = waypoint_demonstrations(2, seed=0, max_steps=30)
    for t in trajs:
        t["observation", "image", "head"] = torch.zeros(t.shape[0], 3, 4, 4, dtype=torch.uint8)
    ds = TrajectoryDataset.create(tmp_path / "ted", trajs, meta)
    return export_lerobot(ds, tmp_path / "lr", fps=25)


def _edit_info(root, fn):
    p = root / "meta/info.json"
    info = json.loads(p.read_text())
    fn(info)
    p.write_text(json.dumps(info))


def _edit_data(root, fn):
    p = root / "data/chunk-000/file-000.parquet"
    table = pq.read_table(p)
    pq.write_table(fn(table), p)


def _rename_column(table, old, new):
    return table.rename_columns([new if c == old else c for c in table.column_names])


def _short_state(table):
    col = table.column("observation.state").combine_chunks()
    short = pa.FixedSizeListArray.from_arrays(col.flatten().to_numpy().reshape(len(col), -1)[:, :4].reshape(-1), 4)
    return table.set_column(table.column_names.index("observation.state"), "observation.state", short)


def _big_image(table):
    from PIL import Image
    import io

    buf = io.BytesIO()
    Image.fromarray(np.zeros((6, 4, 3), np.uint8)).save(buf, format="PNG")
    col = table.column("observation.images.head").combine_chunks()
    blobs = col.field("bytes").to_pylist()
    blobs[3] = buf.getvalue()
    new = pa.StructArray.from_arrays([pa.array(blobs, pa.binary()), col.field("path")], names=["bytes", "path"])
    return table.set_column(table.column_names.index("observation.images.head"), "observation.images.head", new)


@pytest.mark.parametrize("corrupt, match", [
    # a feature declared in info.json but absent from the data file (misnamed column there)
    (lambda r: _edit_data(r, lambda t: _rename_column(t, "action", "actions")),
     r"feature 'action' declared in meta/info.json is missing from data/chunk-000/file-000.parquet"),
    # a data column no feature declares
    (lambda r: _edit_data(r, lambda t: t.append_column("gripper", pa.array(np.zeros(len(t), np.float32)))),
     r"\['gripper'\] of data/chunk-000/file-000.parquet are not features of meta/info.json"),
    # a required feature missing from info.json
    (lambda r: _edit_info(r, lambda i: i["features"].pop("observation.state")),
     r"required feature 'observation.state' is missing from meta/info.json"),
    # mis-shaped: declared 5 values, stored 4
    (lambda r: _edit_data(r, _short_state),
     r"feature 'observation.state' in data/chunk-000/file-000.parquet is stored as fixed_size_list.*\[4\].*"
     r"declares float32 of shape \[5\]"),
    # mis-typed
    (lambda r: _edit_info(r, lambda i: i["features"]["action"].update(dtype="float64")),
     r"feature 'action'.*meta/info.json declares float64"),
    # an image whose pixels do not have the declared shape
    (lambda r: _edit_data(r, _big_image),
     r"feature 'observation.images.head' in data/chunk-000/file-000.parquet, row 3: image of shape \[6, 4, 3\]"),
    # videos are not decoded
    (lambda r: _edit_info(r, lambda i: i["features"]["observation.images.head"].update(dtype="video")),
     r"feature 'observation.images.head' in meta/info.json is stored as video.*ignore_features"),
    # info.json and our meta/grrl.json disagree about an image's size
    (lambda r: _edit_info(r, lambda i: i["features"]["observation.images.head"].update(shape=[4, 5, 3])),
     r"feature 'observation.images.head': meta/info.json declares image \[4, 5, 3\] but meta/grrl.json says"),
    (lambda r: _edit_info(r, lambda i: i.update(codebase_version="v2.1")), r"meta/info.json.*'v2.1'.*v3"),
    (lambda r: (r / "meta/tasks.parquet").unlink(), r"meta/tasks.parquet is missing"),
    (lambda r: (r / "data/chunk-000/file-000.parquet").unlink(),
     r"data file data/chunk-000/file-000.parquet .* is missing"),
    (lambda r: (r / "meta/info.json").write_text("{"), r"meta/info.json is not valid JSON"),
])
def test_bad_input_names_the_feature_and_file_and_writes_nothing(exported, tmp_path, corrupt, match):
    corrupt(exported)
    with pytest.raises(LeRobotFormatError, match=match):
        import_lerobot(exported, tmp_path / "dest")
    assert not (tmp_path / "dest").exists() and not list(tmp_path.glob("dest*"))


def test_a_users_recording_is_completed_to_ted(tmp_path):
    """A foreign dataset: no grrl metadata, no rewards, no next observations, LeRobot's names."""
    root = tmp_path / "user"
    T = [5, 3]
    n = sum(T)
    rng = np.random.default_rng(0)
    state, env_state = rng.normal(size=(n, 6)).astype(np.float32), rng.normal(size=(n, 2)).astype(np.float32)
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    ep = np.repeat([0, 1], T)
    frame = np.concatenate([np.arange(t) for t in T])
    pq.write_table(pa.table({
        "observation.state": pa.FixedSizeListArray.from_arrays(state.reshape(-1), 6),
        "observation.environment_state": pa.FixedSizeListArray.from_arrays(env_state.reshape(-1), 2),
        "action": pa.FixedSizeListArray.from_arrays(state[:, :2].reshape(-1) * 2, 2),
        "timestamp": pa.array(frame / 10.0, pa.float32()), "frame_index": pa.array(frame),
        "episode_index": pa.array(ep), "index": pa.array(np.arange(n)), "task_index": pa.array(1 - ep),
    }), root / "data/chunk-000/file-000.parquet")
    pq.write_table(pa.table({"episode_index": [0, 1], "tasks": [["push the T"], ["stack"]], "length": T,
                             "data/chunk_index": [0, 0], "data/file_index": [0, 0],
                             "dataset_from_index": [0, 5], "dataset_to_index": [5, 8]}),
                   root / "meta/episodes/chunk-000/file-000.parquet")
    pq.write_table(pa.table({"task_index": [0, 1], "__index_level_0__": ["stack", "push the T"]}),
                   root / "meta/tasks.parquet")
    feats = {"observation.state": {"dtype": "float32", "shape": [6], "names": None},
             "observation.environment_state": {"dtype": "float32", "shape": [2], "names": None},
             "action": {"dtype": "float32", "shape": [2], "names": None},
             "timestamp": {"dtype": "float32", "shape": [1], "names": None},
             **{k: {"dtype": "int64", "shape": [1], "names": None}
                for k in ("frame_index", "episode_index", "index", "task_index")}}
    (root / "meta/info.json").write_text(json.dumps({"codebase_version": "v3.0", "fps": 10, "total_frames": n,
                                                     "features": feats}))
    ds = import_lerobot(root, tmp_path / "ted", key_map={"observation.environment_state": ("observation", "privileged")})
    assert ds.num_trajectories == 2 and ds.traj_length.tolist() == T
    assert ds.instructions() == ["push the T", "stack"]
    assert [m.success for m in ds.metadata] == [True, True] and ds.metadata[1].extra == {"lerobot_episode_index": 1}
    t0 = ds.trajectory(0)
    assert torch.equal(t0["observation", "state"], torch.from_numpy(state[:5]))
    assert torch.equal(t0["observation", "privileged"], torch.from_numpy(env_state[:5]))
    assert torch.equal(t0["next", "observation", "state"][:-1], t0["observation", "state"][1:])
    assert torch.equal(t0["next", "observation", "state"][-1], t0["observation", "state"][-1])
    assert t0["next", "reward"].flatten().tolist() == [0, 0, 0, 0, 1]
    assert t0["next", "done"].flatten().tolist() == [False] * 4 + [True]
    assert t0["next", "terminated"].flatten().tolist() == [False] * 4 + [True]
    # failures when the user says so
    fails = import_lerobot(root, tmp_path / "ted2", success=False, require=("action",),
                           ignore_features=["observation.environment_state"])
    assert fails.trajectory(1)["next", "reward"].sum() == 0 and ("observation", "privileged") not in fails.data.keys(True)


def test_export_refuses_bad_arguments_and_leaves_nothing(ted, tmp_path):
    with pytest.raises(ValueError, match="fps"):
        export_lerobot(ted, tmp_path / "a", fps=0)
    with pytest.raises(ValueError, match="one non-empty task string per trajectory"):
        export_lerobot(ted, tmp_path / "a", fps=10, instructions=["x"])
    with pytest.raises(ValueError, match="feature_names for unknown features"):
        export_lerobot(ted, tmp_path / "a", fps=10, feature_names={"nope": ["a"]})
    with pytest.raises(ValueError, match=r"feature_names\['action'\] has 3 names for a feature of shape \[2\]"):
        export_lerobot(ted, tmp_path / "a", fps=10, feature_names={"action": ["x", "y", "z"]})
    twins = TrajectoryDataset.create(tmp_path / "twins", [make_traj(3, 0).set(("observation", "images", "head"),
                                                                              torch.zeros(3, 2))],
                                     [TrajectoryMetadata("x", True)])
    with pytest.raises(LeRobotFormatError, match="both become the LeRobot feature 'observation.images.head'"):
        export_lerobot(twins, tmp_path / "a", fps=10)
    (tmp_path / "exists").mkdir()
    with pytest.raises(FileExistsError):
        export_lerobot(ted, tmp_path / "exists", fps=10)
    bad = TrajectoryDataset.create(tmp_path / "bad", [make_traj(3, 0).set("grid", torch.zeros(3, 2, 2))],
                                   [TrajectoryMetadata("x", True)])
    with pytest.raises(LeRobotFormatError, match=r"feature 'grid'.*per-step shape \[2, 2\]"):
        export_lerobot(bad, tmp_path / "a", fps=10)
    assert not (tmp_path / "a").exists() and not list(tmp_path.glob("a.tmp-*"))


def test_an_interrupted_export_leaves_no_dataset(ted, tmp_path, monkeypatch):
    import torchrl_grrl.data.lerobot as lr

    def boom(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(lr, "write_json_atomic", boom)  # the data files are written, the metadata is not
    with pytest.raises(KeyboardInterrupt):
        export_lerobot(ted, tmp_path / "lr", fps=25)
    assert not (tmp_path / "lr").exists() and not list(tmp_path.glob("lr*"))


def test_names_map_both_ways():
    for key in ["action", ("observation", "state"), ("observation", "image", "head"), ("next", "reward"),
                ("next", "observation", "image", "wrist"), "suboptimal_label", ("observation", "privileged")]:
        assert canonical_key(lerobot_feature_name(key)) == key
    assert lerobot_feature_name(("next", "observation", "image", "wrist")) == "next.observation.images.wrist"
    with pytest.raises(LeRobotFormatError, match="'a.b'"):
        lerobot_feature_name(("a.b", "c"))


def test_command_line_export_then_import(ted, tmp_path, capsys):
    from torchrl_grrl.data.lerobot import main

    main(["export", str(ted.root), str(tmp_path / "lr"), "--fps", "25", "--robot-type", "toy"])
    assert json.loads((tmp_path / "lr/meta/info.json").read_text())["fps"] == 25
    main(["import", str(tmp_path / "lr"), str(tmp_path / "back"), "--map", "stage_flags=flags/stage"])
    back = TrajectoryDataset(tmp_path / "back")
    assert torch.equal(back.data["flags", "stage"], ted.data["stage_flags"])
    assert "[lerobot] wrote" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["import", str(tmp_path / "lr"), str(tmp_path / "x"), "--map", "nonsense"])
