"""benchmarks.dmc: experts, demonstrator labels, mirror maps on the real simulator, CLI errors, the JSON schema."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("dm_control")

from benchmarks.dmc.__main__ import main as cli_main  # noqa: E402
from benchmarks.dmc.demos import demonstrate, NoiseConfig  # noqa: E402
from benchmarks.dmc.tasks import flat_obs, make_env, mirror_physics, symmetry, TASKS  # noqa: E402

from torchrl_grrl.data import LABEL_KEY, MirrorTransform  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
MIRRORED = [name for name, spec in TASKS.items() if spec.has_mirror]


@pytest.mark.parametrize("name", list(TASKS))
def test_clean_expert_succeeds(name):
    spec = TASKS[name]
    wins = [demonstrate(spec, 7 + i, NoiseConfig.clean())[1].success for i in range(4)]
    assert all(wins), f"{name}: the clean expert failed on seeds {[7 + i for i, w in enumerate(wins) if not w]}"


@pytest.mark.parametrize("name", ["point_mass-easy", "reacher-easy", "cartpole-swingup_sparse"])
def test_demonstrator_labels_and_keyframes(name):
    spec = TASKS[name]
    noise = NoiseConfig(mean_fumbles=2.0, p_give_up=0.0)
    seen_retry = False
    for seed in range(6):
        traj, meta = demonstrate(spec, seed, noise)
        T = traj.shape[0]
        label = traj[LABEL_KEY]
        reward = traj["next", "reward"].flatten()
        # sparse terminal success: one reward, on the last step, iff the demo succeeded
        assert reward[:-1].eq(0).all() and reward[-1].item() == float(meta.success)
        assert traj["next", "terminated"][-1].item() and not traj["next", "done"][:-1].any()
        assert meta.labels_known and meta.source == "teleop"
        for k in meta.retry_keyframes:
            seen_retry = True
            assert 0 < k < T
            # a retry keyframe is the first step after a labelled failed attempt
            assert label[k - 1] and not label[k]
        # every labelled stretch that ends before the episode does ends at a keyframe
        ends = [t + 1 for t in range(T - 1) if label[t] and not label[t + 1]]
        assert ends == list(meta.retry_keyframes)
        # consecutive observations chain up (TED layout)
        assert torch.equal(traj["observation", "state"][1:], traj["next", "observation", "state"][:-1])
        assert torch.equal(traj["observation", "last_action"][1:], traj["action"][:-1])
    assert seen_retry


def test_gave_up_says_whether_the_operator_gave_up():
    """A planned give-up step inside a fumble passes without a give-up (reacher-easy seeds 5, 52, 79:
    those episodes succeed); the metadata said gave_up for them. Seed 7 gives up and wanders to the end."""
    spec = TASKS["reacher-easy"]
    for seed in (5, 52, 79):
        traj, meta = demonstrate(spec, seed, NoiseConfig())
        assert meta.success and not meta.extra["gave_up"]
    traj, meta = demonstrate(spec, 7, NoiseConfig())
    assert meta.extra["gave_up"] and not meta.success and traj.shape[0] == spec.max_steps
    assert bool(traj["suboptimal_label"][-20:].all())


def test_demonstrations_are_deterministic():
    a, ma = demonstrate(TASKS["reacher-easy"], 3)
    b, mb = demonstrate(TASKS["reacher-easy"], 3)
    assert torch.equal(a["action"], b["action"]) and ma == mb


@pytest.mark.parametrize("name", MIRRORED)
def test_mirror_is_a_symmetry_of_the_simulator(name):
    """mirror(step(s, a)) == step(mirror(s), mirror(a)) on the suite's physics, for 30 steps."""
    spec = TASKS[name]
    sym = symmetry(spec)
    obs_map, act_map = sym.vectors[("observation", "state")], sym.vectors["action"]
    rng = np.random.default_rng(0)
    env, twin = make_env(spec, 11), make_env(spec, 11)
    env.reset(), twin.reset()
    mirror_physics(spec, twin.physics)
    o = flat_obs(env.task.get_observation(env.physics))
    o_twin = flat_obs(twin.task.get_observation(twin.physics))
    np.testing.assert_allclose(obs_map(torch.from_numpy(o)).numpy(), o_twin, atol=1e-6)
    for _ in range(30):
        a = rng.uniform(-1, 1, env.action_spec().shape)
        o = flat_obs(env.step(a).observation)
        o_twin = flat_obs(twin.step(act_map(torch.from_numpy(a)).numpy()).observation)
        np.testing.assert_allclose(obs_map(torch.from_numpy(o)).numpy(), o_twin, atol=1e-5)


def test_a_wrong_mirror_map_is_caught():
    """The symmetry check can fail: flipping the cart but not the pole is no symmetry."""
    spec = TASKS["cartpole-swingup_sparse"]
    env, twin = make_env(spec, 2), make_env(spec, 2)
    env.reset(), twin.reset()
    twin.physics.named.data.qpos["slider"] *= -1
    twin.physics.named.data.qvel["slider"] *= -1
    twin.physics.forward()
    signs = np.array(spec.obs_signs)
    for _ in range(20):
        o = flat_obs(env.step([0.5]).observation)
        o_twin = flat_obs(twin.step([-0.5]).observation)
    assert not np.allclose(signs * o, o_twin, atol=1e-3)


@pytest.mark.parametrize("name", MIRRORED)
def test_mirror_transform_on_demos_is_an_involution(name):
    traj, _ = demonstrate(TASKS[name], 1)
    t = MirrorTransform(symmetry(TASKS[name]))
    twice = t(t(traj.clone()))
    assert torch.equal(twice["action"], traj["action"])
    assert not torch.equal(t(traj.clone())["action"], traj["action"])


@pytest.mark.parametrize("argv, message", [
    (["--budget", "huge"], "unknown budget 'huge'"),
    (["--budget", "small", "--tasks", "walker-walk"], "unknown task 'walker-walk'"),
    (["--budget", "small", "--seeds", "0"], "--seeds must be at least 1, got 0"),
    (["--budget", "small", "--tasks", "point_mass-hard", "--rows", "mirror"], "does not publish"),
    (["--budget", "small", "--rows", "steering"], "unknown row 'steering'"),
    (["--budget", "small", "--critic", "sarsa"], "unknown critic setting 'sarsa'"),
    (["--budget", "small", "--jobs", "0"], "--jobs must be at least 1, got 0"),
])
def test_cli_rejects_bad_input_in_one_line(argv, message, capsys, tmp_path):
    assert cli_main([*argv, "--results", str(tmp_path / "r"), "--cache", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err
    assert not (tmp_path / "r").exists() and not (tmp_path / "c").exists()  # stopped before any work


def test_tiny_end_to_end_writes_the_schema_and_resumes(tmp_path):
    # every row but steering (its own test below)
    cmd = [sys.executable, "-m", "benchmarks.dmc", "--budget", "tiny", "--tasks", "reacher-easy",
           "--rows", "filter,bc,mirror,dropin,qchunk",
           "--results", str(tmp_path / "r"), "--cache", str(tmp_path / "c"), "--no-progress"]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    line = json.loads(out.stdout.strip().splitlines()[-1])
    assert set(line) == {"tasks", "filter_auroc", "filtered_minus_bc", "mirror_gain_25pct", "steer_success",
                         "bc_success", "seeds", "budget"}
    assert line["tasks"] == ["reacher-easy"] and line["seeds"] == 1 and line["budget"] == "tiny"
    assert set(line["filter_auroc"]["reacher-easy"]) == {"distributional", "scalar", "regression"}
    assert all(0.0 <= v <= 1.0 for v in line["filter_auroc"]["reacher-easy"].values())
    assert 0.0 <= line["bc_success"]["reacher-easy"] <= 1.0
    assert line["steer_success"] == {"reacher-easy": None}
    md = (tmp_path / "r" / "results.md").read_text()
    assert "| reacher-easy | - | not run | not run | not run | not run | not run |" in md  # row 4 not asked
    files = sorted(p.relative_to(tmp_path / "r").as_posix() for p in (tmp_path / "r").rglob("seed*.json"))
    assert files == ["reacher-easy/bc/seed0.json", "reacher-easy/dropin/seed0.json", "reacher-easy/filter/seed0.json",
                     "reacher-easy/mirror/seed0.json", "reacher-easy/qchunk/seed0.json"]
    # a rerun reuses every per-seed result (resumable) and reports the same numbers
    stamp = {f: (tmp_path / "r" / f).stat().st_mtime_ns for f in files}
    again = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0
    assert json.loads(again.stdout.strip().splitlines()[-1]) == line
    assert stamp == {f: (tmp_path / "r" / f).stat().st_mtime_ns for f in files}


def test_a_cached_dataset_of_another_size_is_refused(tmp_path):
    from benchmarks.dmc.demos import build_dataset

    spec = TASKS["reacher-easy"]
    ds = build_dataset(spec, tmp_path / "d", num_demos=2, seed=0)
    assert ds.num_trajectories == 2 and all(m.labels_known for m in ds.metadata)
    assert build_dataset(spec, tmp_path / "d", num_demos=2, seed=0).num_trajectories == 2  # reopened
    with pytest.raises(ValueError, match="holds 2 demonstrations"):
        build_dataset(spec, tmp_path / "d", num_demos=3, seed=0)


@pytest.mark.slow
def test_parallel_jobs_reproduce_the_sequential_run(tmp_path):
    def run(name, jobs):
        cmd = [sys.executable, "-m", "benchmarks.dmc", "--budget", "tiny", "--tasks", "reacher-easy,point_mass-hard",
               "--rows", "filter", "--jobs", str(jobs), "--results", str(tmp_path / name),
               "--cache", str(tmp_path / f"cache-{name}"), "--no-progress"]
        out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
        assert out.returncode == 0, out.stderr[-2000:]
        return json.loads(out.stdout.strip().splitlines()[-1])

    sequential, parallel = run("seq", 1), run("par", 2)
    assert parallel == sequential
    assert sequential["bc_success"] == {"reacher-easy": None, "point_mass-hard": None}  # row 2 not asked: null


def test_mirror_row_over_the_default_tasks_skips_those_without_a_map():
    from benchmarks.dmc.__main__ import parse, validate

    tasks, rows, seeds = validate(parse(["--budget", "small", "--rows", "mirror"]))
    assert rows == ["filter", "mirror"] and seeds == 3 and "point_mass-hard" in tasks


def test_jobs_default_to_the_cpus_this_process_may_use(monkeypatch):
    import os

    from benchmarks.dmc.__main__ import available_cpus, parse, validate

    args = parse(["--budget", "small"])
    assert args.jobs is None  # resolved by validate, so "--budget small" alone uses both of two cores
    validate(args)
    assert args.jobs == available_cpus() >= 1
    if hasattr(os, "sched_getaffinity"):
        monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 3, 5})
        args = parse(["--budget", "small"])
        validate(args)
        assert args.jobs == 3
    args = parse(["--budget", "small", "--jobs", "1"])
    validate(args)
    assert args.jobs == 1


def test_the_full_budget_defaults_to_its_four_tasks_and_only_its_whole_run_is_complete():
    from benchmarks.dmc.__main__ import complete_run, DEFAULT_TASKS, parse, ROWS, validate

    tasks, rows, seeds = validate(parse(["--budget", "full"]))
    assert tasks == ["point_mass-easy", "reacher-easy", "cartpole-swingup_sparse", "reacher-hard"]
    assert set(tasks) == set(DEFAULT_TASKS["full"]) and rows == list(ROWS) and seeds == 5
    assert complete_run(parse(["--budget", "full"]), tasks, rows, seeds)
    assert validate(parse(["--budget", "small"]))[0] == list(TASKS)  # the small budget runs every task
    assert validate(parse(["--budget", "full", "--tasks", "point_mass-hard"]))[0] == ["point_mass-hard"]
    # one task of it, fewer seeds, fewer rows or another critic: not the full benchmark (no full.json)
    assert not complete_run(parse(["--budget", "full"]), tasks[:1], rows, seeds)
    assert not complete_run(parse(["--budget", "full"]), tasks, rows, 2)
    assert not complete_run(parse(["--budget", "full"]), tasks, rows[:3], seeds)
    assert not complete_run(parse(["--budget", "full", "--critic", "mc"]), tasks, rows, seeds)


def test_the_benchmark_imports_only_the_library_and_public_packages():
    import ast

    allowed = {"torchrl_grrl", "torchrl", "tensordict", "dm_control", "mujoco", "gymnasium", "numpy", "torch",
               "scipy", "matplotlib", "tqdm", "benchmarks", "__future__"}
    stdlib = set(sys.stdlib_module_names)
    for path in (ROOT / "benchmarks" / "dmc").glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 else [])
            for name in names:
                top = name.split(".")[0]
                assert top in allowed or top in stdlib, f"{path.name} imports {name}"


def test_suite_env_is_a_torchrl_env_with_the_sparse_success_reward():
    from torchrl.envs.utils import check_env_specs

    from benchmarks.dmc.steer import SuiteEnv

    env = SuiteEnv(TASKS["reacher-easy"], seed=3)
    check_env_specs(env)
    # random actions drawn from torch's global stream: seeded, or a lucky draw of the suite's order of tests
    # touches the target (it did once: terminated at step 168)
    torch.manual_seed(0)
    td = env.rollout(TASKS["reacher-easy"].max_steps + 5, break_when_any_done=True)
    assert td.shape[0] == TASKS["reacher-easy"].max_steps  # these random actions: truncated at the task's limit
    assert bool(td["next", "truncated"][-1]) and not bool(td["next", "terminated"].any())
    assert float(td["next", "reward"].sum()) == 0.0
    assert torch.equal(td["next", "observation", "last_action"], td["action"])  # the flow model's last command


def _steering_losses(agent):
    from benchmarks.dmc.rows import _model, BUDGETS
    from benchmarks.dmc.steer import make_steering_agent

    spec = TASKS["point_mass-easy"]
    budget = BUDGETS["tiny"]

    class _DS:  # the two schema entries _model reads, and the rows it normalises on
        schema = {"observation/state": {"shape": [4]}, "action": {"shape": [2]}}

    from tensordict import TensorDict

    n = 40
    rows = TensorDict({"observation": {"state": torch.randn(n, 4), "privileged": torch.zeros(n, 1),
                                       "last_action": torch.zeros(n, 2)},
                       "action": torch.rand(n, 2) * 2 - 1, "episode": torch.arange(n) // 10}, [n])
    model = _model(spec, _DS(), budget, keep=torch.ones(n, dtype=torch.bool), rows=rows)
    return make_steering_agent(spec, budget, model, model.qvalue_network(0), agent), rows, model


@pytest.mark.parametrize("agent, prob", [("grrl", 0.5), ("dsrl", 1.0)])
def test_dsrl_distils_from_gaussian_noise_only_and_grrl_from_the_50_50_mix(agent, prob):
    (steered, losses, updater, executor), rows, model = _steering_losses(agent)
    distillation = losses[1]
    assert distillation.gaussian_prob == prob
    with torch.no_grad():  # the predictor writes 5 everywhere: its noise is told apart from N(0, I) draws
        model.noise_predictor.net[-1].bias.fill_(5.0)
    seen = []
    hook = model.flow.register_forward_pre_hook(lambda mod, args: seen.append(args[-1].detach().clone()))
    torch.manual_seed(0)
    states = rows.exclude("action", "episode").expand(64, 40).reshape(-1)
    out = distillation(states)
    hook.remove()
    (noise,) = seen  # the noise the flow turned into the chunks the critic scored
    from_predictor = (noise == 5.0).flatten(1).all(-1).float().mean()
    assert float(from_predictor) == pytest.approx(1.0 - float(out["gaussian_fraction"]))
    if prob == 1.0:
        assert float(from_predictor) == 0.0
    else:
        assert 0.4 < float(from_predictor) < 0.6


@pytest.mark.slow
def test_tiny_steering_row_fills_the_schema(tmp_path):
    cmd = [sys.executable, "-m", "benchmarks.dmc", "--budget", "tiny", "--tasks", "point_mass-easy", "--rows", "steer",
           "--results", str(tmp_path / "r"), "--cache", str(tmp_path / "c"), "--no-progress"]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    line = json.loads(out.stdout.strip().splitlines()[-1])
    assert set(line["steer_success"]["point_mass-easy"]) == {"grrl", "dsrl", "td3", "sac"}
    assert all(0.0 <= v <= 1.0 for v in line["steer_success"]["point_mass-easy"].values())
    record = json.loads((tmp_path / "r" / "point_mass-easy" / "steer" / "seed0.json").read_text())["result"]
    from benchmarks.dmc.rows import BUDGETS

    frames = BUDGETS["tiny"].steer_frames
    for agent, curve in record["curves"].items():  # equal env-step budgets, from step 0
        assert curve[0][0] == 0 and curve[-1][0] == frames, agent
    assert (tmp_path / "r" / "row_4_steering.png").is_file()


@pytest.mark.parametrize("critic, warm, demos_only", [("sarsa_mean_mc", 0.25, False), ("mc", 1.0, True)])
def test_monte_carlo_critic_settings_regress_on_the_datas_return_through_the_library(critic, warm, demos_only,
                                                                                      monkeypatch, tmp_path):
    from torchrl_grrl.data import discounted_return
    from torchrl_grrl.objectives import CategoricalTD3BCLoss
    from benchmarks.dmc.rows import _train_distributional, BUDGETS, dataset_for

    budget, spec = BUDGETS["tiny"], TASKS["reacher-easy"]
    ds = dataset_for(spec, budget, 0, tmp_path)
    hindsight = {i for i, m in enumerate(ds.metadata) if m.source == "hindsight"}
    assert hindsight
    data = ds.data
    ret = discounted_return(data["next", "reward"].reshape(1, -1), data["next", "done"].reshape(1, -1),
                            spec.gamma).reshape(-1)
    if demos_only:  # the critic's storage holds the demonstration rows only: its indices are into those
        ret = ret[~torch.isin(data["episode"], torch.tensor(sorted(hindsight)))]
    seen = []
    original = CategoricalTD3BCLoss.return_loss

    def spy(self, batch):
        seen.append(batch)
        return original(self, batch)

    monkeypatch.setattr(CategoricalTD3BCLoss, "return_loss", spy)
    _train_distributional(spec, ds, budget, critic=critic)
    assert len(seen) == round(warm * budget.critic_steps)  # the warm-start share of the steps, then TD
    for batch in seen:
        real = batch["collector", "mask"]
        # every real step's target is the data's discounted return from that step
        torch.testing.assert_close(batch["return_to_go"][real].reshape(-1), ret[batch["index"].reshape(real.shape)[real]].float())
        episodes = set(batch["episode"][real].tolist())
        assert not (episodes & hindsight) if demos_only else True
    if not demos_only:  # the hindsight copies are regressed on too
        assert any(set(b["episode"][b["collector", "mask"]].tolist()) & hindsight for b in seen)


@pytest.mark.parametrize("name", list(TASKS))
def test_a_reseeded_env_replays_a_freshly_loaded_one(name):
    from benchmarks.dmc.tasks import reseed_env

    spec = TASKS[name]
    rng = np.random.default_rng(0)
    used = make_env(spec, 5)
    for seed in (11, 12):
        used.reset()
        for _ in range(25):  # leave the reused env mid-episode, its model randomised by another seed
            used.step(rng.uniform(-1, 1, used.action_spec().shape))
        fresh = make_env(spec, seed)
        reseed_env(used, seed)
        if seed == 11:  # make_env skips the suite's reward only: the stock env steps the same
            from dm_control import suite

            stock, twin = suite.load(spec.domain, spec.task, task_kwargs={"random": seed}), make_env(spec, seed)
            np.testing.assert_array_equal(flat_obs(stock.reset().observation), flat_obs(twin.reset().observation))
            for _ in range(40):
                act = rng.uniform(-1, 1, stock.action_spec().shape)
                a, b = stock.step(act), twin.step(act)
                np.testing.assert_array_equal(flat_obs(a.observation), flat_obs(b.observation))
                assert np.isnan(b.reward) and np.isfinite(a.reward)
        for episode in range(2):  # the second reset draws on from the same stream
            a, b = fresh.reset(), used.reset()
            np.testing.assert_array_equal(flat_obs(a.observation), flat_obs(b.observation))
            np.testing.assert_array_equal(fresh.physics.model.wrap_prm, used.physics.model.wrap_prm)
            np.testing.assert_array_equal(fresh.physics.model.geom_pos, used.physics.model.geom_pos)
            np.testing.assert_array_equal(fresh.physics.model.geom_size, used.physics.model.geom_size)
            for _ in range(40):
                act = rng.uniform(-1, 1, fresh.action_spec().shape)
                a, b = fresh.step(act), used.step(act)
                np.testing.assert_array_equal(flat_obs(a.observation), flat_obs(b.observation))
                assert spec.success(fresh.physics) == spec.success(used.physics)


def test_rows_share_one_trained_critic_per_task_seed_and_setting(monkeypatch, tmp_path):
    from benchmarks.dmc import rows as R

    budget, spec = R.BUDGETS["tiny"], TASKS["reacher-easy"]
    ds = R.dataset_for(spec, budget, 0, tmp_path)
    trained = []
    original = R._train_distributional
    monkeypatch.setattr(R, "_train_distributional", lambda *a, **k: trained.append(k) or original(*a, **k))
    loss, model = R.distributional_critic(spec, ds, budget, 0, tmp_path)
    again, model2 = R.distributional_critic(spec, ds, budget, 0, tmp_path)  # read back, not retrained
    assert len(trained) == 1
    batch = ds.data[:64].select(*R.OBS_KEYS, "action").to_tensordict()
    with loss.actor_network_params.to_module(loss.actor_network), \
            again.actor_network_params.to_module(again.actor_network):
        chunk = loss.actor_network(batch.clone())["vla_action", "chunk"]
        torch.testing.assert_close(again.actor_network(batch.clone())["vla_action", "chunk"], chunk, rtol=0, atol=0)
    batch["vla_action", "chunk"] = chunk
    q1 = R.load_trained_qvalue(loss, model.qvalue_network(0))(batch.clone())["state_action_value_logits"]
    q2 = R.load_trained_qvalue(again, model2.qvalue_network(0))(batch.clone())["state_action_value_logits"]
    torch.testing.assert_close(q2, q1, rtol=0, atol=0)
    assert not torch.equal(q1, R.MLPChunkModel.from_checkpoint_init(model.checkpoint_init())
                           .qvalue_network(0)(batch.clone())["state_action_value_logits"])  # trained, not fresh
    R.distributional_critic(spec, ds, budget, 0, tmp_path, critic="mc")  # another setting: its own critic
    R.distributional_critic(spec, ds, budget, 1, tmp_path)  # another seed too
    assert len(trained) == 3


def test_an_unupdated_steering_agent_is_the_bc_flow_at_zero_noise(tmp_path):
    # row 4 reuses the BC policy's success as the steering agents' step-0 point: check that it is theirs
    from tensordict.nn import TensorDictSequential

    from torchrl_grrl.modules.family import flow_policy
    from benchmarks.dmc import rows as R
    from benchmarks.dmc.steer import make_steering_agent

    budget, spec = R.BUDGETS["tiny"], TASKS["point_mass-easy"]
    ds = R.dataset_for(spec, budget, 0, tmp_path)
    bc = R._train_bc(spec, ds, budget, R._teleop_rows(ds), mirror=False, seed=0)
    steered, losses, _, _ = make_steering_agent(spec, budget, bc, bc.qvalue_network(0), "grrl")
    predictor, flow = steered.module[-3], steered.module[-1]
    with losses[2].noise_predictor_params.to_module(predictor):
        policy = TensorDictSequential(predictor, flow)
        batch = ds.data[:200].select(*R.OBS_KEYS).to_tensordict()
        torch.testing.assert_close(policy(batch.clone())["vla_action", "chunk"],
                                   flow_policy(bc, noise="zero")(batch.clone())["vla_action", "chunk"], rtol=0, atol=0)
        assert R.evaluate(spec, bc, episodes=3, execute=budget.execute, seed=0, policy=policy) == \
            R.evaluate(spec, bc, episodes=3, execute=budget.execute, seed=0)
