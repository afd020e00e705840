"""TrajectoryDataset: round trips, appends, schema/spec checks, atomic writes under SIGKILL."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, SliceSampler, TensorDictReplayBuffer, Unbounded

from torchrl_grrl.data.dataset import (
    AttachInstruction,
    DatasetSpecError,
    TrajectoryDataset,
    TrajectoryMetadata,
    spec_signature,
)

STATE = ("observation", "state")


def make_traj(T, seed=0, state_dim=3, label=False):
    g = torch.Generator().manual_seed(seed)
    last = torch.arange(T).eq(T - 1).unsqueeze(-1)
    td = TensorDict({
        STATE: torch.randn(T, state_dim, generator=g),
        ("observation", "image", "head"): torch.randint(0, 255, (T, 3, 4, 4), generator=g, dtype=torch.uint8),
        "action": torch.randn(T, 2, generator=g),
        ("next", STATE): torch.randn(T, state_dim, generator=g),
        ("next", "observation", "image", "head"): torch.randint(0, 255, (T, 3, 4, 4), generator=g, dtype=torch.uint8),
        ("next", "reward"): torch.zeros(T, 1),
        ("next", "done"): last.clone(),
        ("next", "terminated"): last.clone(),
        ("next", "truncated"): torch.zeros(T, 1, dtype=torch.bool),
    }, [T])
    if label:
        td["suboptimal_label"] = torch.rand(T, generator=g) < 0.3
    return td


def env_spec(state_dim=3):
    return Composite(
        observation=Composite(state=Unbounded((state_dim,))),
        action=Bounded(-1.0, 1.0, (2,)),
    )


def test_create_open_round_trip(tmp_path):
    trajs = [make_traj(5, 0, label=True), make_traj(7, 1), make_traj(3, 2)]
    meta = [TrajectoryMetadata("lace the left eyelet", True, retry_keyframes=(2, 4)),
            TrajectoryMetadata("lace", False), TrajectoryMetadata("x", True, source="rollout", policy_version=3)]
    TrajectoryDataset.create(tmp_path / "d", trajs, meta, env_spec=env_spec(), env_id="toy")
    ds = TrajectoryDataset(tmp_path / "d", env_spec=env_spec())
    assert len(ds) == 15 and ds.num_trajectories == 3 and ds.env_id == "toy"
    assert ds.traj_start.tolist() == [0, 5, 12] and ds.traj_length.tolist() == [5, 7, 3]
    for i, traj in enumerate(trajs):
        got = ds.trajectory(i)
        for k in traj.keys(True, True):
            assert torch.equal(got[k], traj[k]), k
        assert torch.equal(got["episode"], torch.full((traj.shape[0],), i))
    assert [m.labels_known for m in ds.metadata] == [True, False, False]
    assert torch.equal(ds.trajectory(0)["suboptimal_label"], trajs[0]["suboptimal_label"])
    assert not ds.trajectory(1)["suboptimal_label"].any()
    assert ds.metadata[0].retry_keyframes == (2, 4) and ds.metadata[2].policy_version == 3
    # memory-mapped, not loaded
    assert type(ds.data[STATE]).__name__ == "MemoryMappedTensor"
    assert not list(tmp_path.glob("*.tmp-*"))


def test_append_in_place_and_with_growth(tmp_path):
    ds = TrajectoryDataset.create(tmp_path / "d", [make_traj(4)], [TrajectoryMetadata("a", True)], capacity=10)
    assert ds._manifest["data_dir"] == "data-0"
    ds.append([make_traj(5, 1)], [TrajectoryMetadata("b", False)])
    assert ds._manifest["data_dir"] == "data-0"  # fitted in the preallocated rows
    ds.append([make_traj(6, 2), make_traj(2, 3)], [TrajectoryMetadata("c", True), TrajectoryMetadata("d", True)])
    assert ds._manifest["data_dir"] == "data-1"  # grew: copied to a new generation
    assert not (tmp_path / "d" / "data-0").exists()
    ds = TrajectoryDataset(tmp_path / "d")
    assert len(ds) == 17 and ds.instructions() == ["a", "b", "c", "d"]
    for i, (T, seed) in enumerate([(4, 0), (5, 1), (6, 2), (2, 3)]):
        assert torch.equal(ds.trajectory(i)["action"], make_traj(T, seed)["action"])
    assert torch.equal(ds.data["episode"], torch.repeat_interleave(torch.arange(4), torch.tensor([4, 5, 6, 2])))


def test_a_growing_append_after_one_that_crashed_before_its_commit(tmp_path, monkeypatch):
    """A crash between renaming data-<gen+1> into place and the manifest's commit leaves that directory;
    the dataset is unchanged and the next growing append replaces it (renaming onto it failed)."""
    import torchrl_grrl.data.dataset as dataset_module

    ds = TrajectoryDataset.create(tmp_path / "d", [make_traj(4)], [TrajectoryMetadata("a", True)], capacity=4)
    commit = dataset_module._write_json_atomic

    def crash(path, payload):
        raise KeyboardInterrupt("killed before the commit")

    monkeypatch.setattr(dataset_module, "_write_json_atomic", crash)
    with pytest.raises(KeyboardInterrupt):
        ds.append([make_traj(5, 1)], [TrajectoryMetadata("b", False)])
    monkeypatch.setattr(dataset_module, "_write_json_atomic", commit)
    assert (tmp_path / "d" / "data-1").is_dir()
    ds = TrajectoryDataset(tmp_path / "d")
    assert len(ds) == 4 and ds._manifest["data_dir"] == "data-0"
    assert ds.append([make_traj(6, 2)], [TrajectoryMetadata("c", True)]) == range(1, 2)
    ds = TrajectoryDataset(tmp_path / "d")
    assert len(ds) == 10 and ds._manifest["data_dir"] == "data-1" and ds.instructions() == ["a", "c"]
    assert torch.equal(ds.trajectory(1)["action"], make_traj(6, 2)["action"])


def test_a_writer_that_read_the_dataset_before_another_wrote_is_refused(tmp_path):
    """Two objects on one dataset: after one appends, the other's append would have written its rows over
    the new ones (the same rows past its stale length) and committed a manifest without them; its
    annotation would have covered the old row count. Both are refused, and nothing is lost."""
    TrajectoryDataset.create(tmp_path / "d", [make_traj(4)], [TrajectoryMetadata("a", True)], capacity=40)
    first, stale = TrajectoryDataset(tmp_path / "d"), TrajectoryDataset(tmp_path / "d")
    first.append([make_traj(5, 1)], [TrajectoryMetadata("b", True)])
    with pytest.raises(RuntimeError, match=r"changed on disk since this object read it .*9 rows / 2 trajectories"):
        stale.append([make_traj(6, 2)], [TrajectoryMetadata("c", True)])
    with pytest.raises(RuntimeError, match="changed on disk"):
        stale.write_annotation("progress", torch.zeros(4))
    ds = TrajectoryDataset(tmp_path / "d")
    assert len(ds) == 9 and [m.instruction for m in ds.metadata] == ["a", "b"] and not ds.annotation_keys
    assert torch.equal(ds.trajectory(1)[STATE], make_traj(5, 1)[STATE])
    ds.append([make_traj(6, 2)], [TrajectoryMetadata("c", True)])  # a fresh object writes
    assert TrajectoryDataset(tmp_path / "d").num_trajectories == 3


@pytest.mark.skipif(sys.platform == "win32", reason="flock is POSIX")
def test_a_writer_waits_for_another_process_holding_the_lock(tmp_path, monkeypatch):
    import torchrl_grrl.data.dataset as dataset_module

    TrajectoryDataset.create(tmp_path / "d", [make_traj(4)], [TrajectoryMetadata("a", True)], capacity=40)
    # the holder reads the committed row count at the end of its hold, then releases: a writer that did not
    # wait would have committed its rows by then (the holder gives it a second to)
    seen = tmp_path / "seen_by_holder"
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import fcntl, json, os, time
        fd = os.open({str(tmp_path / "d" / ".lock")!r}, os.O_RDWR | os.O_CREAT)
        fcntl.flock(fd, fcntl.LOCK_EX)
        print("held", flush=True)
        time.sleep(1.0)
        steps = json.load(open({str(tmp_path / "d" / "manifest.json")!r}))["num_steps"]
        open({str(seen)!r}, "w").write(str(steps))
        fcntl.flock(fd, fcntl.LOCK_UN)
    """)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        TrajectoryDataset(tmp_path / "d").append([make_traj(5, 1)], [TrajectoryMetadata("b", True)])
        assert seen.read_text() == "4"  # the holder saw the dataset unchanged, and the append came after it
    finally:
        holder.kill()
        holder.wait()
    assert TrajectoryDataset(tmp_path / "d").num_trajectories == 2
    # a holder that keeps it: the writer gives up with a clear error and writes nothing
    keeper = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import fcntl, os, time
        fd = os.open({str(tmp_path / "d" / ".lock")!r}, os.O_RDWR | os.O_CREAT)
        fcntl.flock(fd, fcntl.LOCK_EX)
        print("held", flush=True)
        time.sleep(60)
    """)], stdout=subprocess.PIPE, text=True)
    try:
        assert keeper.stdout.readline().strip() == "held"
        monkeypatch.setattr(dataset_module, "LOCK_TIMEOUT_S", 0.3)
        with pytest.raises(TimeoutError, match=r"another writer has held .*\.lock' for over 0.3 s"):
            TrajectoryDataset(tmp_path / "d").write_annotation("progress", torch.zeros(9))
    finally:
        keeper.kill()
        keeper.wait()
    assert not TrajectoryDataset(tmp_path / "d").annotation_keys


def test_appending_nothing_changes_nothing(tmp_path):
    ds = TrajectoryDataset.create(tmp_path / "d", [make_traj(4)], [TrajectoryMetadata("a", True)])
    ds.write_annotation("progress", torch.arange(4.0))
    manifest = (tmp_path / "d" / "manifest.json").read_text()
    assert ds.append([], []) == range(1, 1)
    assert (tmp_path / "d" / "manifest.json").read_text() == manifest
    with pytest.raises(ValueError, match="1 trajectories but 0 metadata records"):
        ds.append([make_traj(3)], [])


def test_schema_and_spec_mismatch_are_refused(tmp_path):
    ds = TrajectoryDataset.create(tmp_path / "d", [make_traj(4)], [TrajectoryMetadata("a", True)], env_spec=env_spec())
    with pytest.raises(DatasetSpecError, match=r"observation/state.*\[4\].*expected.*\[3\]"):
        ds.append([make_traj(4, state_dim=4)], [TrajectoryMetadata("a", True)])
    with pytest.raises(DatasetSpecError, match="observation/state"):
        TrajectoryDataset(tmp_path / "d", env_spec=env_spec(state_dim=6))
    other = Composite(observation=Composite(state=Unbounded((3,))), action=Bounded(-1.0, 1.0, (2,)),
                      extra=Unbounded((1,)))
    with pytest.raises(DatasetSpecError, match="unexpected key 'extra'"):
        TrajectoryDataset(tmp_path / "d", env_spec=other)
    assert len(ds) == 4  # nothing was written
    with pytest.raises(DatasetSpecError, match="trajectory 1.*observation/state"):
        TrajectoryDataset.create(tmp_path / "mixed", [make_traj(4), make_traj(4, state_dim=5)],
                                 [TrajectoryMetadata("a", True)] * 2)
    assert not (tmp_path / "mixed").exists()
    plain = TrajectoryDataset.create(tmp_path / "p", [make_traj(4)], [TrajectoryMetadata("a", True)])
    with pytest.raises(DatasetSpecError, match="without an env spec"):
        plain.check_env_spec(env_spec())


def test_spec_signature_strips_batch_dims():
    spec = Composite(state=Unbounded((8, 3)), shape=(8,))
    assert spec_signature(spec) == {"state": {"shape": [3], "dtype": "torch.float32", "type": "UnboundedContinuous"}}


@pytest.mark.parametrize("bad, match", [
    (lambda t: t.set(("next", "done"), torch.zeros(4, 1, dtype=torch.bool)), "does not end"),
    (lambda t: t.set(("next", "done"), torch.ones(4, 1, dtype=torch.bool)), "done before its last step"),
    (lambda t: t.exclude("action"), "action"),
])
def test_bad_trajectories(tmp_path, bad, match):
    with pytest.raises((ValueError, KeyError), match=match):
        TrajectoryDataset.create(tmp_path / "d", [bad(make_traj(4))], [TrajectoryMetadata("a", True)])
    assert not (tmp_path / "d").exists()


def test_instruction_in_data_must_match_metadata(tmp_path):
    good, bad = make_traj(4), make_traj(4)
    good["language_instruction"] = "lace"
    bad["language_instruction"] = "tie"
    ds = TrajectoryDataset.create(tmp_path / "d", [good], [TrajectoryMetadata("lace", True)])
    assert "language_instruction" not in ds.data.keys() and ds.instructions() == ["lace"]
    with pytest.raises(ValueError, match="'tie'.*'lace'"):
        ds.append([bad], [TrajectoryMetadata("lace", True)])


def test_bad_metadata_and_paths(tmp_path):
    with pytest.raises(ValueError, match="retry keyframes"):
        TrajectoryDataset.create(tmp_path / "d", [make_traj(4)], [TrajectoryMetadata("a", True, retry_keyframes=(9,))])
    with pytest.raises(ValueError, match="strictly increasing"):
        TrajectoryMetadata("a", True, retry_keyframes=(3, 2))
    with pytest.raises(ValueError, match="source"):
        TrajectoryMetadata("a", True, source="human")
    with pytest.raises(KeyError, match="labels_known"):
        TrajectoryDataset.create(tmp_path / "d", [make_traj(4)], [TrajectoryMetadata("a", True, labels_known=True)])
    with pytest.raises(FileNotFoundError, match="no dataset"):
        TrajectoryDataset(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetSpecError, match="no manifest"):
        TrajectoryDataset(tmp_path / "empty")
    TrajectoryDataset.create(tmp_path / "ok", [make_traj(4)], [TrajectoryMetadata("a", True)])
    with pytest.raises(FileExistsError):
        TrajectoryDataset.create(tmp_path / "ok", [make_traj(4)], [TrajectoryMetadata("a", True)])


def test_annotations(tmp_path):
    ds = TrajectoryDataset.create(tmp_path / "d", [make_traj(5), make_traj(6, 1)], [TrajectoryMetadata("a", True)] * 2)
    rho = torch.linspace(0, 1, 11)
    ds.write_annotation("progress", rho)
    # streaming: blocks written one at a time
    ds.write_annotation("drop", ((s, torch.full((min(4, 11 - s),), float(s))) for s in range(0, 11, 4)),
                        dtype=torch.float32)
    ds = TrajectoryDataset(tmp_path / "d")
    assert torch.equal(ds.annotation("progress"), rho)
    assert ds.annotation("drop").tolist() == [0.0] * 4 + [4.0] * 4 + [8.0] * 3
    assert torch.equal(ds.trajectory(1)["progress"], rho[5:])
    ds.write_annotation("progress", rho * 2)  # overwrite replaces the old file
    assert torch.equal(TrajectoryDataset(tmp_path / "d").annotation("progress"), rho * 2)
    assert len(list((tmp_path / "d" / "annotations").iterdir())) == 2
    with pytest.raises(ValueError, match="never written"):
        ds.write_annotation("partial", iter([(0, torch.zeros(3))]), dtype=torch.float32)
    with pytest.raises(ValueError, match=r"block rows 2:11 overlap rows written before \(from row 2\)"):
        ds.write_annotation("twice", iter([(0, torch.zeros(4)), (2, torch.ones(9))]), dtype=torch.float32)
    assert "twice" not in ds.data.keys()
    with pytest.raises(ValueError, match="expected 11 rows"):
        ds.write_annotation("short", torch.zeros(3))
    with pytest.raises(ValueError, match="data key"):
        ds.write_annotation("action", torch.zeros(11))
    with pytest.raises(ValueError, match="drop_annotations"):
        ds.append([make_traj(3)], [TrajectoryMetadata("b", True)])
    ds.append([make_traj(3)], [TrajectoryMetadata("b", True)], drop_annotations=True)
    assert ds.annotation_keys == [] and len(ds) == 14
    assert not [p for p in (tmp_path / "d" / "annotations").iterdir()]


def test_storage_with_slice_sampler_and_instructions(tmp_path):
    ds = TrajectoryDataset.create(tmp_path / "d", [make_traj(6), make_traj(6, 1), make_traj(6, 2)],
                                  [TrajectoryMetadata(f"task {i}", True) for i in range(3)])
    rb = TensorDictReplayBuffer(
        storage=ds.storage(),
        sampler=SliceSampler(slice_len=3, traj_key="episode", output_layout="batch_time"),
        transform=AttachInstruction(ds.instructions()),
        batch_size=12,
    )
    s = rb.sample()
    assert s.batch_size == (4, 3)
    ep = s["episode"]
    assert (ep == ep[:, :1]).all()  # slices never cross an episode boundary
    assert s.get("language_instruction").tolist() == [[f"task {int(e)}"] * 3 for e in ep[:, 0]]


def test_storage_of_selected_columns_in_memory(tmp_path):
    import pytest

    ds = TrajectoryDataset.create(tmp_path / "d", [make_traj(6), make_traj(5, 1)],
                                  [TrajectoryMetadata(f"task {i}", True) for i in range(2)])
    st = ds.storage(["action", "episode"], in_memory=True)
    rows = st.get(torch.arange(len(st)))
    assert set(rows.keys(True, True)) == {"action", "episode"}
    assert (rows["action"] == ds.data["action"]).all() and not rows.is_memmap()
    with pytest.raises(KeyError, match="no column"):
        ds.storage(["action", "not_a_column"])


# ---------------------------------------------------------------- kill during write
CHILD = textwrap.dedent("""
    import os, sys, time, torch
    sys.path.insert(0, {repo!r})
    sys.path.insert(0, {tests!r})
    import torchrl_grrl.data.dataset as dsmod
    from test_data_dataset import make_traj
    mode, root = sys.argv[1], sys.argv[2]
    def hang(*args, **kwargs):
        print("WRITING", flush=True)
        time.sleep(600)
    if mode in ("create_flush", "append_flush", "grow_flush"):
        dsmod._flush_memmaps = hang        # data rows written, not yet committed
    elif mode == "append_commit":
        real = dsmod._write_json_atomic
        def hang_replace(path, payload):   # temp manifest written, before os.replace
            real_replace = os.replace
            os.replace = lambda *a: hang()
            real(path, payload)
        dsmod._write_json_atomic = hang_replace
    elif mode == "create_rename":
        os.rename = lambda *a: hang()
    elif mode == "create_commit":          # renamed into place, not yet committed
        real = dsmod._write_json_atomic
        calls = []
        def second_hangs(path, payload):
            calls.append(path)
            if len(calls) == 2:
                hang()
            real(path, payload)
        dsmod._write_json_atomic = second_hangs
    elif mode == "annotation":
        real_empty = dsmod.MemoryMappedTensor.empty
        def slow_iter():
            yield 0, torch.full((4,), 7.0)
            hang()
        ds = dsmod.TrajectoryDataset(root)
        ds.write_annotation("progress", slow_iter(), dtype=torch.float32)
    meta = [dsmod.TrajectoryMetadata("new", True)]
    if mode.startswith("create"):
        dsmod.TrajectoryDataset.create(root, [make_traj(50, 9)], meta)
    elif mode == "grow_flush":
        dsmod.TrajectoryDataset(root).append([make_traj(500, 9)], meta, drop_annotations=True)
    elif mode.startswith("append"):
        dsmod.TrajectoryDataset(root).append([make_traj(3, 9)], meta, drop_annotations=True)
""")


def run_and_kill(tmp_path, mode, root):
    repo = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    script = tmp_path / "child.py"
    script.write_text(CHILD.format(repo=repo, tests=os.path.dirname(os.path.abspath(__file__))))
    proc = subprocess.Popen([sys.executable, str(script), mode, str(root)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.strip() == "WRITING", proc.stderr.read()
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL


@pytest.mark.parametrize("mode", [
    pytest.param("create_flush", marks=pytest.mark.slow),
    pytest.param("create_rename", marks=pytest.mark.slow),
    "create_commit",
])
def test_kill_during_create_leaves_no_valid_dataset(tmp_path, mode):
    root = tmp_path / "d"
    run_and_kill(tmp_path, mode, root)
    with pytest.raises((FileNotFoundError, DatasetSpecError)):
        TrajectoryDataset(root)
    # the debris is a temp dir, which is not a dataset either, and a fresh create works
    for tmp in tmp_path.glob("d.tmp-*"):
        with pytest.raises(DatasetSpecError):
            TrajectoryDataset(tmp)
    if root.exists():  # renamed but uncommitted: refused by create until deleted
        with pytest.raises(FileExistsError, match="interrupted create"):
            TrajectoryDataset.create(root, [make_traj(4)], [TrajectoryMetadata("a", True)])
        shutil.rmtree(root)
    TrajectoryDataset.create(root, [make_traj(4)], [TrajectoryMetadata("a", True)])


@pytest.mark.parametrize("mode", [
    "append_flush",
    pytest.param("append_commit", marks=pytest.mark.slow),
    pytest.param("grow_flush", marks=pytest.mark.slow),
    "annotation",
])
def test_kill_during_append_keeps_previous_data(tmp_path, mode):
    root = tmp_path / "d"
    before = TrajectoryDataset.create(root, [make_traj(5), make_traj(4, 1)],
                                      [TrajectoryMetadata("a", True), TrajectoryMetadata("b", False)], capacity=12)
    before.write_annotation("progress", torch.arange(9.0))
    snapshot = before.data.clone()
    manifest = (root / "manifest.json").read_text()
    run_and_kill(tmp_path, mode, root)
    after = TrajectoryDataset(root)
    assert (root / "manifest.json").read_text() == manifest
    assert len(after) == 9 and after.num_trajectories == 2
    for k in snapshot.keys(True, True):
        assert torch.equal(after.data[k], snapshot[k]), k
    # and the dataset still accepts writes
    after.append([make_traj(3, 5)], [TrajectoryMetadata("c", True)], drop_annotations=True)
    assert len(TrajectoryDataset(root)) == 12
