"""The online stages' pieces: which policy is steered, the warm-up's held-out split, the online curve."""
import json

import pytest
import torch
from tensordict import TensorDict

from recipes.shoelace.config import ConfigError, load_config, validate
from recipes.shoelace.steer import online_curve, plot_online_curve
from recipes.shoelace.steering_setup import start_policy, start_success
from recipes.shoelace.warmup import quotas, split_heldout, warmup_episodes, warmup_sources

from recipes_helpers import tiny


def test_steering_starts_from_filtered_mirror_by_default():
    cfg = validate(load_config([]))
    assert cfg.steer.start_from == "filtered_mirror" and cfg.steer.start_seed == 0


@pytest.mark.parametrize("overrides, message", [
    (["steer.start_from=mirror"], "steer.start_from"),
    (["steer.start_from=all", "train_policy.variants=[filtered,filtered_mirror]"], "does not train"),
    (["steer.trust_region=ball"], "steer.trust_region"),
    (["steer.trust_scale=0"], "steer.trust_scale"),
    (["warmup.heldout_every=-1"], "warmup.heldout_every"),
    (["warmup.source=demos"], "warmup.source"),
])
def test_bad_steering_config_is_refused_naming_the_field(overrides, message):
    with pytest.raises(ConfigError, match=message):
        validate(load_config(overrides))


def fake_run(tmp_path, variants, *, seeds=None, best="filtered", results=True):
    """A run directory with policy checkpoints (empty files) and, optionally, evaluate/results.json."""
    run = tmp_path / "tiny"
    policies = {}
    for v in variants:
        if seeds is None:  # one seed, today's layout
            (run / "train_policy" / v).mkdir(parents=True)
            (run / "train_policy" / v / "policy_model.pt").write_bytes(b"")
            policies[v] = {"summary": {"success": {"rate": 0.25}}}
        else:
            entry = {}
            for s in seeds:
                (run / "train_policy" / v / f"seed_{s}").mkdir(parents=True)
                (run / "train_policy" / v / f"seed_{s}" / "policy_model.pt").write_bytes(b"")
                entry[str(s)] = {"policy": f"train_policy/{v}/seed_{s}/policy_model.pt",
                                 "noise": {"zero": {"success": 0.1 * (s + 1)}, "sample": {"success": 0.0}}}
            policies[v] = {"summary": {"success": {"rate": 0.5}}, "seeds": entry, "steer_seed": seeds[0]}
    if results:
        (run / "evaluate").mkdir(parents=True)
        (run / "evaluate" / "results.json").write_text(json.dumps({"best": best, "policies": policies}))
    return run


def test_start_policy_reads_the_one_seed_layout(tmp_path):
    run = fake_run(tmp_path, ["all", "filtered", "filtered_mirror"])
    cfg = load_config(tiny(tmp_path))
    assert start_policy(cfg) == ("filtered_mirror", 0, run / "train_policy" / "filtered_mirror" / "policy_model.pt")
    cfg.steer.start_from = "best"
    assert start_policy(cfg)[0] == "filtered"
    assert start_success(cfg, "filtered", 0) == 0.25
    cfg.steer.start_seed = 1  # one seed trained: there is no seed 1
    with pytest.raises(FileNotFoundError, match="seed_1/policy_model.pt"):
        start_policy(cfg)


def test_start_policy_reads_the_seeds_that_evaluate_names(tmp_path):
    run = fake_run(tmp_path, ["filtered", "filtered_mirror"], seeds=[0, 1, 2])
    cfg = load_config(tiny(tmp_path, "steer.start_seed=2"))
    assert start_policy(cfg) == ("filtered_mirror", 2, run / "train_policy" / "filtered_mirror" / "seed_2" / "policy_model.pt")
    assert start_success(cfg, "filtered_mirror", 2) == pytest.approx(0.3)  # that seed's ε = 0 evaluation
    cfg.steer.start_seed = 5
    with pytest.raises(FileNotFoundError, match=r"no seed 5 of variant 'filtered_mirror' \(trained seeds: \['0', '1', '2'\]\)"):
        start_policy(cfg)


def test_start_policy_names_what_is_missing_when_the_variant_was_not_trained(tmp_path):
    fake_run(tmp_path, ["all", "filtered"])
    cfg = load_config(tiny(tmp_path))
    with pytest.raises(FileNotFoundError, match=r"variant 'filtered_mirror'.*trained variants: \['all', 'filtered'\]"):
        start_policy(cfg)
    # without evaluate/results.json the layout alone is read
    run = fake_run(tmp_path / "b", ["filtered_mirror"], seeds=[0], results=False)
    cfg = load_config(tiny(tmp_path / "b"))
    assert start_policy(cfg)[2] == run / "train_policy" / "filtered_mirror" / "seed_0" / "policy_model.pt"
    assert start_success(cfg, "filtered_mirror", 0) is None


def batch(num_envs, steps, done_at=(), init_at=(), reward_at=()):
    done = torch.zeros(num_envs, steps, 1, dtype=torch.bool)
    init = torch.zeros(num_envs, steps, 1, dtype=torch.bool)
    reward = torch.zeros(num_envs, steps, 1)
    for e, t in done_at:
        done[e, t] = True
    for e, t in init_at:
        init[e, t] = True
    for e, t in reward_at:
        reward[e, t] = 1.0
    step = torch.arange(steps).expand(num_envs, steps).unsqueeze(-1).float()
    return {"data": TensorDict({"observation": step.clone(), "is_init": init,
                                "next": {"done": done, "reward": reward}}, [num_envs, steps])}


def test_warmup_sources_are_the_start_alone_or_every_offline_checkpoint_start_first(tmp_path):
    run = fake_run(tmp_path, ["all", "filtered", "filtered_mirror"], seeds=[0, 1])
    cfg = load_config(tiny(tmp_path, "warmup.source=start"))
    start = start_policy(cfg)
    assert warmup_sources(cfg, start) == [start]
    cfg = load_config(tiny(tmp_path, "warmup.source=offline"))
    sources = warmup_sources(cfg, start)
    assert sources[0] == start and len(sources) == 6 and len(set((v, s) for v, s, _ in sources)) == 6
    assert ("all", 1, run / "train_policy" / "all" / "seed_1" / "policy_model.pt") in sources
    assert quotas(16, 6) == [3, 3, 3, 3, 2, 2] and sum(quotas(5, 6)) == 5
    (run / "train_policy" / "filtered" / "seed_1" / "policy_model.pt").unlink()
    with pytest.raises(FileNotFoundError, match="filtered seed 1's checkpoint"):
        warmup_sources(cfg, start)


def test_warmup_episodes_join_batches_per_env_and_split_deterministically():
    # env 0: an episode over both batches (0..5 + 0..3), a second one; env 1: restarted (is_init) mid-batch
    batches = [batch(2, 6, init_at=[(0, 0), (1, 0), (1, 4)]),
               batch(2, 6, done_at=[(0, 3), (1, 1)], init_at=[(1, 2)], reward_at=[(0, 3)])]
    eps = warmup_episodes(batches)
    assert [ep.shape[0] for ep in eps] == [10, 2, 4, 4, 4]
    assert eps[0]["next", "reward"].sum() == 1 and eps[0]["next", "done"][-1].all()
    train, heldout = split_heldout(eps, 2)
    assert [ep.shape[0] for ep in heldout] == [2, 4] and len(train) == 3
    again = split_heldout(warmup_episodes(batches), 2)[1]
    assert all((a == b).all() for a, b in zip(heldout, again))
    assert split_heldout(eps, 0) == (eps, [])
    assert [ep.shape[0] for ep in split_heldout(eps[:3], 5)[1]] == [4]  # fewer than `every`: the last one


def test_warmup_episodes_read_every_env_of_a_run_resumed_with_other_workers():
    # warmup.workers=1, then resumed with workers=2 (and the other way round): a new collector, fresh resets;
    # every batch's envs are read and the streams are cut where the env count changes
    def two_per_env(num_envs):  # 2 episodes of 3 steps in every env, the first one started by a reset
        return batch(num_envs, 6, done_at=[(e, t) for e in range(num_envs) for t in (2, 5)],
                     init_at=[(e, 0) for e in range(num_envs)])

    for counts in ([1, 2], [2, 1], [1, 2, 2, 1]):
        eps = warmup_episodes([two_per_env(n) for n in counts])
        assert [ep.shape[0] for ep in eps] == [3] * 2 * sum(counts), counts
        assert all(ep["next", "done"][-1].all() and ep["next", "done"].sum() == 1 for ep in eps)
    # the env count changes mid-episode: the unfinished piece is its own (truncated) episode, not joined
    eps = warmup_episodes([batch(1, 4, done_at=[(0, 1)]), batch(2, 3, done_at=[(0, 2), (1, 2)])])
    assert [ep.shape[0] for ep in eps] == [2, 2, 3, 3]


def test_online_curve_per_policy_version_and_its_plot(tmp_path):
    episodes = [{"round": 0, "success": False}, {"round": 0, "success": True}, {"round": 1, "success": True},
                {"round": 1, "success": True}, {"round": 2, "success": False}]
    evals = [{"round": 1, "summary": {"success": {"rate": 0.75}}}, {"round": 4, "summary": {"success": {"rate": 0.5}}}]
    curve = online_curve(episodes, evals, {"0": 100, "1": 120, "2": 80}, rounds=4)
    # policy 3 collected nothing and was not evaluated: left out; policy 4 (after the last round): its evaluation
    assert curve == {"round": [0, 1, 2, 4], "env_steps": [100, 220, 300, 300], "episodes": [2, 4, 5, 5],
                     "success": [0.5, 1.0, 0.0, None], "eval_success": [None, 0.75, None, 0.5]}
    plot_online_curve(curve, tmp_path / "curve.png", start_rate=0.3, start_name="filtered_mirror", final_rate=0.5)
    from matplotlib.image import imread

    assert imread(tmp_path / "curve.png").ndim == 3


def test_steering_starts_from_the_warmup_agent_without_its_exploration_frames(tmp_path):
    """The warm-up's agent counts its frames (sigma_steps); loaded as is, steering's exploration began annealed
    by them (to sigma_end before its first round in the quick preset)."""
    from recipes.shoelace.rundir import run_dir
    from recipes.shoelace.steer import warmup_agent_state
    from recipes.shoelace.steering_setup import SteeringAgent

    cfg = validate(load_config(tiny(tmp_path)))
    (run_dir(cfg) / "warmup").mkdir(parents=True)
    torch.save({"losses": [], "optim": [], "num_updates": 3, "sigma_steps": 8000}, run_dir(cfg) / "warmup" / "agent.pt")
    sd = warmup_agent_state(cfg)
    assert "sigma_steps" not in sd and sd["num_updates"] == 3

    class Recorder(SteeringAgent):
        def __init__(self):
            self.steps, self.updater = [], type("U", (), {"load_state_dict": lambda s, sd: None})()
            self.steered = type("S", (), {"step": lambda s, n: self.steps.append(n)})()

    fresh = Recorder()
    fresh.load_state_dict(sd)
    assert fresh.steps == [] and fresh.steered_exploration_step() == 0
    resumed = Recorder()  # steer's own checkpoint keeps its count
    resumed.load_state_dict({"sigma_steps": 120})
    assert resumed.steps == [120]
