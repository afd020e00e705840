"""``collector.backend=ray`` on a local Ray cluster started here: the same episodes as the local backend,
weights reaching the remote collectors, and the errors for an unreachable address or too few CPUs."""
import json
import socket
import time

import pytest
import torch

ray = pytest.importorskip("ray")

from recipes.shoelace.config import load_config, validate  # noqa: E402

from recipes_helpers import tiny  # noqa: E402


@pytest.fixture(scope="module")
def _cluster():
    started = not ray.is_initialized()
    if started:  # the local cluster the stages find initialised and use as it is (two CPUs, as CI has)
        ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)  # not a `ray start` one
    yield
    if started:
        ray.shutdown()


@pytest.fixture
def cluster(_cluster):
    assert ray.is_initialized() and ray.cluster_resources()["CPU"] == 2
    yield


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("address, timeout", [
    (lambda: f"127.0.0.1:{_free_port()}", 10),  # nothing listens: refused at once
    (lambda: "10.255.255.1:6379", 1.5),  # a host that never answers (or an unreachable network)
])
def test_an_unreachable_address_is_an_error_naming_it_within_seconds(address, timeout):
    from recipes.shoelace.ray_backend import RayBackendError, connect

    if ray.is_initialized():  # connect() uses an initialised runtime as it is; this checks a fresh driver
        pytest.skip("a Ray runtime is already up in this process")
    address = address()
    cfg = validate(load_config(["collector.backend=ray", f"collector.ray_address={address}",
                                f"collector.ray_connect_timeout_s={timeout}"]))
    t0 = time.monotonic()
    with pytest.raises(RayBackendError, match=f"collector.ray_address={address}"):
        connect(cfg, cpus=1, what="evaluate")
    assert time.monotonic() - t0 < timeout + 3
    assert not ray.is_initialized()


def test_auto_probes_the_address_it_finds(monkeypatch):
    """``auto`` takes ``RAY_ADDRESS`` (or the last ``ray start`` here): a dead one is named at once, not
    retried for minutes."""
    from recipes.shoelace.ray_backend import RayBackendError, connect

    if ray.is_initialized():
        pytest.skip("a Ray runtime is already up in this process")
    port = _free_port()
    monkeypatch.setenv("RAY_ADDRESS", f"127.0.0.1:{port}")
    cfg = validate(load_config(["collector.backend=ray", "collector.ray_address=auto"]))
    t0 = time.monotonic()
    with pytest.raises(RayBackendError, match=rf"collector.ray_address=auto: nothing answers at \S+:{port} \(found by auto"):
        connect(cfg, cpus=1, what="evaluate")
    assert time.monotonic() - t0 < 5 and not ray.is_initialized()


def test_a_cluster_without_the_cpus_asked_for_fails_before_any_work(cluster, tmp_path):
    from recipes.shoelace.ray_backend import RayBackendError, map_tasks, make_ray_collector

    cfg = validate(load_config(["collector.backend=ray", "collector.ray_num_cpus_per_worker=3"]))
    ran = []
    with pytest.raises(RayBackendError, match=r"evaluate .* asks for 3 CPUs, the Ray cluster at .* has 2 CPUs on 1 node"):
        next(map_tasks(cfg, ran.append, [(1,)], what="evaluate"))
    cfg = validate(load_config(["collector.backend=ray"]))
    with pytest.raises(RayBackendError, match=r"steer \(3 collector workers, x .*=1\) asks for 3 CPUs, .* has 2 CPUs"):
        make_ray_collector(cfg, None, workers=3, seed=0, steps_per_env=5, what="steer")
    # the collector's actors hold their CPUs: a periodic evaluation beside them needs one more
    with pytest.raises(RayBackendError, match=r"2 collector workers \+ 1 evaluation task.* asks for 3 CPUs"):
        make_ray_collector(cfg, None, workers=2, seed=0, steps_per_env=5, what="steer", tasks_alongside=1)
    assert not ran
    # the pipeline checks every stage it will run before the first: nothing is written
    from recipes.shoelace import pipeline

    cfg = validate(load_config(tiny(tmp_path, "collector.backend=ray", "collector.ray_num_cpus_per_worker=0.75")))
    with pytest.raises(RayBackendError, match=r"steer \(2 collector workers \+ 1 evaluation task.* asks for 2.25 CPUs"):
        pipeline.run_pipeline(cfg)
    assert not list(tmp_path.iterdir())


def test_episode_tasks_return_by_index_and_an_error_in_one_reaches_the_driver(cluster):
    from recipes.shoelace.ray_backend import map_tasks

    cfg = validate(load_config(["collector.backend=ray"]))
    shared = {"a": [1, 2]}  # one object in every call: put in the object store once
    got = dict(map_tasks(cfg, json.dumps, [(shared,), ([3],), (shared,)], what="test"))
    assert got == {0: '{"a": [1, 2]}', 1: "[3]", 2: '{"a": [1, 2]}'}
    with pytest.raises(json.JSONDecodeError):  # Ray re-raises the task's own exception type
        dict(map_tasks(cfg, json.loads, [("1",), ("{",)], what="test"))


def noisy_mid(facts):
    """The middle of the action box plus a little of the chunk's noise (the evaluation pool test's policy,
    from torch modules alone: Ray's workers import what they unpickle, and this test file is not on their path)."""
    A = facts["action_dim"]
    layer = torch.nn.Linear(A, A)
    with torch.no_grad():
        layer.weight.copy_(0.05 * torch.eye(A))
        layer.bias.copy_(0.5 * (facts["low"] + facts["high"]))
    return layer


def test_a_seeded_evaluation_over_ray_gives_the_local_outcomes_and_actions(cluster):
    from tensordict.nn import TensorDictModule

    from recipes.shoelace.rollouts import env_facts, episode_layouts, make_executor, run_episodes

    base = ["task.max_steps=15"]
    local, remote = (validate(load_config(base + extra)) for extra in ([], ["collector.backend=ray"]))
    facts = env_facts(local)
    policy = TensorDictModule(noisy_mid(facts), in_keys=["noise"], out_keys=[("vla_action", "chunk")])
    executor = make_executor(local, policy, facts)
    runs = {}
    for name, cfg in (("local", local), ("ray", remote)):
        actions = []
        records, _ = run_episodes(cfg, executor, episodes=3, seed=1000, workers=2, desc=name, actions_out=actions)
        runs[name] = records, actions
    (rec_l, act_l), (rec_r, act_r) = runs["local"], runs["ray"]
    assert [r["env_seed"] for r in rec_r] == episode_layouts(1000, 3, 2)  # the layouts of the local backend
    assert rec_r == rec_l  # per layout: stage flags, success, length, failure, situation
    for a, b in zip(act_l, act_r):
        torch.testing.assert_close(b, a, rtol=0, atol=0)
    assert not torch.equal(act_r[0], act_r[1])


def test_demos_over_ray_are_the_local_demos(cluster):
    from recipes.shoelace import collect_demos

    local, remote = (validate(load_config(["task.max_steps=30", "collect_demos.max_steps=null", *extra]))
                     for extra in ([], ["collector.backend=ray"]))
    seeds = [5, 6, 7]
    by_backend = {}
    for name, cfg in (("local", local), ("ray", remote)):
        by_backend[name] = {s: (td, meta) for s, td, meta in collect_demos._episodes(cfg, seeds, workers=2)}
    assert sorted(by_backend["ray"]) == seeds
    for s in seeds:
        (td_l, meta_l), (td_r, meta_r) = by_backend["local"][s], by_backend["ray"][s]
        assert meta_r == meta_l
        assert set(td_r.keys(True, True)) == set(td_l.keys(True, True)) and td_r.shape == td_l.shape
        for key in td_l.keys(True, True):
            a, b = td_l.get(key), td_r.get(key)
            if isinstance(a, torch.Tensor):
                torch.testing.assert_close(b, a, rtol=0, atol=0, equal_nan=True, msg=str(key))
            else:
                assert b == a, key


def constant_action(state_dim, action):
    """An action read from the bias alone: what the remote workers execute shows which weights they hold."""
    layer = torch.nn.Linear(state_dim, action.shape[0])
    with torch.no_grad():
        layer.weight.zero_()
        layer.bias.copy_(action)
    return layer


# slow: TorchRL 0.15's RayWeightSyncScheme gives the remote workers a hard-coded 60 s
# (torchrl.weight_update._ray._DIST_TIMEOUT) to join its TCPStore; on the loaded 2-core machine (a study
# beside the suite) their start took longer and the test failed with DistStoreError, not on its assertions
@pytest.mark.slow
def test_the_ray_collector_rolls_out_the_weights_the_driver_holds_after_an_update(cluster):
    """Two remote collector workers (TorchRL's RayCollector), the policy changed on the driver between
    batches: the next batch is collected with the new weights (the steer rounds' weight sync)."""
    from tensordict.nn import TensorDictModule

    from recipes.shoelace.ray_backend import make_ray_collector
    from recipes.shoelace.rollouts import env_facts

    cfg = validate(load_config(["collector.backend=ray", "task.max_steps=40"]))
    facts = env_facts(cfg)
    mid = 0.5 * (facts["low"] + facts["high"])
    layer = constant_action(facts["state_dim"], mid)
    policy = TensorDictModule(layer, in_keys=[("observation", "state")], out_keys=["action"])
    collector = make_ray_collector(cfg, policy, workers=2, seed=3, steps_per_env=6, what="test")
    try:
        batches = []
        for i, batch in enumerate(collector):
            batches.append(batch)
            if i == 1:
                break
            with torch.no_grad():  # the driver's update between two batches
                layer.bias.copy_(mid + 0.1 * (facts["high"] - facts["low"]))
    finally:
        collector.shutdown()
    first, second = batches
    assert first.shape == second.shape == (2, 6)  # [workers, steps per worker], as the local batched env's
    assert torch.equal(first["action"], mid.expand(2, 6, -1))
    assert torch.equal(second["action"], layer.bias.detach().expand(2, 6, -1))
    assert bool(first["is_init"][:, 0].all())  # each worker's own simulator, transforms as the local ones


@pytest.mark.slow
def test_the_tiny_pipeline_runs_over_ray_with_the_local_evaluation_outcomes(cluster, tmp_path):
    """Acceptance (issue 16): every stage of the tiny pipeline with ``collector.backend=ray``; the demos and
    every evaluation's per-layout outcomes equal a local run's."""
    from recipes.shoelace import pipeline
    from recipes.shoelace.config import STAGES

    extra = ["evaluate.workers=2", "collect_demos.workers=2"]
    # half a CPU per worker: steer's two collector actors and its periodic evaluation's tasks fit in two CPUs
    remote = validate(load_config(tiny(tmp_path / "ray", "collector.backend=ray", "collector.ray_num_cpus_per_worker=0.5",
                                       *extra)))
    pipeline.run_pipeline(remote)
    run = tmp_path / "ray" / "tiny"
    for stage in STAGES:
        assert (run / stage / "done.json").is_file(), stage
    online = json.loads((run / "steer" / "online.json").read_text())
    assert len(online["episodes"]) >= remote.steer.rounds * remote.steer.episodes_per_round
    local = validate(load_config(tiny(tmp_path / "local", *extra, "stages=[collect_demos,train_progress,filter,"
                                      "train_policy,evaluate]")))
    pipeline.run_pipeline(local)
    base = tmp_path / "local" / "tiny"
    def demos(root):
        summary = json.loads((root / "collect_demos" / "done.json").read_text())["summary"]
        return {k: v for k, v in summary.items() if k != "dataset"}

    assert demos(run) == demos(base)
    results = json.loads((run / "evaluate" / "results.json").read_text())
    for v, pol in results["policies"].items():
        for seed, entry in pol["seeds"].items():
            for noise, ev in entry["noise"].items():
                got = json.loads((run / ev["file"]).read_text())["episodes"]
                want = json.loads((base / ev["file"]).read_text())["episodes"]
                assert got == want, (v, seed, noise)
