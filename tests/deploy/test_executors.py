import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs import Compose, InitTracker, MultiAction, SerialEnv, TransformedEnv

from deploy_helpers import PointEnv, chunk_flow_policy
from torchrl_grrl.deploy import (
    ChunkPlanner,
    OpenLoopExecutor,
    RecedingHorizonExecutor,
    TemporalEnsembleExecutor,
    TrajectoryOptimizer,
)

H, A, O = 6, 2, 4
RAW, EXE, STEP = ("vla_action", "raw_chunk"), ("vla_action", "executed_chunk"), ("vla_action", "chunk_step")
HIST, HLEN = ("vla_action", "history"), ("vla_action", "history_length")


def batched_env(lengths=(5, 7)):
    # different episode lengths: envs reset (and re-plan) at different steps
    fns = [lambda n=n: PointEnv(dim=A, max_steps=n) for n in lengths]
    env = TransformedEnv(SerialEnv(len(fns), fns), InitTracker())
    env.set_seed(0)
    return env


def make_executor(kind, optimizer=True, **kwargs):
    policy = chunk_flow_policy(O, H, A)
    opt = TrajectoryOptimizer(H, A, jerk_weight=5.0, low=-0.8, high=0.8, max_joint_step=0.5) if optimizer else None
    if kind == "receding":
        return RecedingHorizonExecutor(policy, horizon=H, action_dim=A, execute_steps=4, optimizer=opt, **kwargs)
    if kind == "open_loop":
        return OpenLoopExecutor(policy, horizon=H, action_dim=A, optimizer=opt, **kwargs)
    return TemporalEnsembleExecutor(policy, horizon=H, action_dim=A, decay=0.3, optimizer=opt, **kwargs)


def collect(executor, frames=2 * 16):
    env = batched_env()
    collector = Collector(env, executor, frames_per_batch=frames, total_frames=2 * frames)
    batches = [b.clone() for b in collector]
    collector.shutdown()  # closes the env too
    return batches


def check_history(data):
    """history[t] = the last K actions up to t within the episode."""
    B, T = data.batch_size
    K = data[HIST].shape[-2]
    for b in range(B):
        past = None  # unknown until the first reset of this batch
        for t in range(T):
            if data["is_init"][b, t, 0]:
                past = []
            if past is None:
                torch.testing.assert_close(data[HIST][b, t, -1], data["action"][b, t])
                continue
            past.append(data["action"][b, t])
            n = int(data[HLEN][b, t, 0])
            assert n == min(len(past), K)
            torch.testing.assert_close(data[HIST][b, t, K - n:], torch.stack(past[len(past) - n:]))


@pytest.mark.parametrize("kind", ["receding", "open_loop"])
def test_receding_horizon_in_collector_records_aligned_data(kind):
    executor = make_executor(kind)
    h = executor.execute_steps
    for data in collect(executor):
        B, T = data.batch_size
        assert data[RAW].shape == data[EXE].shape == data["noise"].shape == (B, T, H, A)
        assert data["action"].shape == (B, T, A) and data[STEP].shape == (B, T, 1)
        assert data[STEP].dtype == torch.long
        # the action sent is the executed chunk at chunk_step
        step = data[STEP][..., 0]
        gathered = data[EXE].gather(2, step[..., None, None].expand(B, T, 1, A)).squeeze(2)
        torch.testing.assert_close(data["action"], gathered)
        assert (data["action"].abs() <= 0.8 + 1e-6).all()
        # re-plans exactly at resets and every h steps; the plan is constant in between
        for b in range(B):
            for t in range(T):
                if data["is_init"][b, t, 0]:
                    assert step[b, t] == 0
                elif t > 0:
                    expected = 0 if step[b, t - 1] + 1 >= h else step[b, t - 1] + 1
                    assert step[b, t] == expected
                    if expected:
                        for key in (RAW, EXE, "noise"):
                            torch.testing.assert_close(data[key][b, t], data[key][b, t - 1])
        # the recorded noise reproduces the raw chunk, and the executed chunk is
        # the optimizer's output on it given the history before the re-plan
        policy, opt = executor.policy, executor.optimizer
        rows = (step == 0).nonzero().tolist()
        for b, t in rows:
            td = TensorDict(observation=data["observation"][b, t], noise=data["noise"][b, t])
            torch.testing.assert_close(policy(td)["vla_action", "chunk"], data[RAW][b, t])
            if t == 0 or data["is_init"][b, t, 0]:
                if t == 0 and not data["is_init"][b, t, 0]:
                    continue  # history from the previous batch
                expected = opt(data[RAW][b, t])
            else:
                expected = opt(data[RAW][b, t], data[HIST][b, t - 1], data[HLEN][b, t - 1, 0])
            torch.testing.assert_close(data[EXE][b, t], expected)
        check_history(data)


def test_temporal_ensemble_in_collector():
    executor = make_executor("ensemble")
    m = executor.decay
    for data in collect(executor):
        B, T = data.batch_size
        assert data[RAW].shape == data[EXE].shape == data["noise"].shape == (B, T, H, A)
        assert (data[STEP] == 0).all()
        assert (data["action"].abs() <= 0.8 + 1e-6).all()
        for b in range(B):
            start = None
            for t in range(T):
                if data["is_init"][b, t, 0]:
                    start = t
                if start is None:
                    continue  # episode began in the previous batch
                # ACT: predictions for t from chunks planned at t-j, weight exp(m j)
                preds, weights = [], []
                for j in range(min(H, t - start + 1)):
                    preds.append(data[EXE][b, t - j, j])
                    weights.append(math.exp(m * j))
                w = torch.tensor(weights)[:, None]
                expected = (torch.stack(preds) * w).sum(0) / w.sum()
                torch.testing.assert_close(data["action"][b, t], expected)
        check_history(data)


def test_optimizer_reduces_executed_jerk():
    """Receding horizon with the optimizer: smoother executed actions than without."""
    jerks = []
    for optimizer in (False, True):
        torch.manual_seed(0)
        data = collect(make_executor("receding", optimizer=optimizer), frames=2 * 20)[0]
        a = data["action"]
        d3 = a[:, 3:] - 3 * a[:, 2:-1] + 3 * a[:, 1:-2] - a[:, :-3]
        valid = ~(data["is_init"][:, 1:-2] | data["is_init"][:, 2:-1] | data["is_init"][:, 3:])
        jerks.append((d3.pow(2) * valid).sum() / valid.sum())
    assert jerks[1] < 0.5 * jerks[0]


def test_unbatched_env_works():
    env = TransformedEnv(PointEnv(dim=A, max_steps=4), InitTracker())
    for kind in ("receding", "ensemble"):
        rollout = env.rollout(9, make_executor(kind), break_when_any_done=False)
        assert rollout.batch_size == (9,)
        assert rollout[RAW].shape == rollout["noise"].shape == (9, H, A)
        if kind == "receding":
            assert rollout[STEP][:, 0].tolist() == [0, 1, 2, 3, 0, 1, 2, 3, 0]


@pytest.mark.parametrize("kind", ["receding", "open_loop"])
def test_receding_horizon_on_2d_batch_matches_flat_batch(kind):
    """A [2, 2] env batch (e.g. a SerialEnv of batched envs) runs like the same envs as a flat [4]
    batch, partial resets included (the first call used to crash on the wrapper's flat plan)."""
    T = 9
    gen = torch.Generator().manual_seed(0)
    obs = torch.randn(T, 4, O, generator=gen)
    is_init = torch.zeros(T, 4, 1, dtype=torch.bool)
    is_init[0] = True
    is_init[2, 2] = is_init[5, 1] = is_init[5, 3] = True  # partial resets
    runs = []
    for shape in ((4,), (2, 2)):
        executor = make_executor(kind)
        torch.manual_seed(0)  # same noise draws: randn(2, 2, H, A) == randn(4, H, A) element-wise
        td, records = TensorDict(batch_size=shape), []
        for t in range(T):
            td["observation"] = obs[t].reshape(*shape, O)
            td["is_init"] = is_init[t].reshape(*shape, 1)
            td = executor(td)
            records.append(td.select(*executor.out_keys).reshape(-1).clone())
        runs.append(torch.stack(records))
    flat, nested = runs
    assert nested.batch_size == flat.batch_size == (T, 4)
    assert (nested[STEP][[2, 5], [2, 1], 0] == 0).all()  # re-planned at the partial resets
    for key in flat.keys(True, True):
        torch.testing.assert_close(nested[key], flat[key], rtol=0, atol=0, msg=lambda m: f"{key}: {m}")


def test_policy_that_writes_its_own_noise():
    flow = chunk_flow_policy(O, H, A)
    predictor = TensorDictModule(
        lambda obs: 0.5 * obs[..., None, :A].expand(*obs.shape[:-1], H, A).clone(),
        in_keys=["observation"], out_keys=["noise"],
    )
    executor = RecedingHorizonExecutor(TensorDictSequential(predictor, flow), horizon=H, action_dim=A, execute_steps=2)
    data = collect(executor)[0]
    step0 = data[STEP][..., 0] == 0
    expected = 0.5 * data["observation"][..., None, :A].expand(*data.batch_size, H, A)
    torch.testing.assert_close(data["noise"][step0], expected[step0])


def test_set_keys_remaps_records():
    executor = make_executor("receding").set_keys(raw_chunk=("record", "raw"), noise="noise")
    data = collect(executor, frames=2 * 4)[0]
    assert ("record", "raw") in data.keys(True) and RAW not in data.keys(True)
    with pytest.raises(ValueError, match="not a key"):
        executor.set_keys(bogus="x")


def test_bad_configuration_and_inputs():
    policy = chunk_flow_policy(O, H, A)
    with pytest.raises(ValueError, match="execute_steps"):
        RecedingHorizonExecutor(policy, horizon=H, action_dim=A, execute_steps=H + 1)
    with pytest.raises(ValueError, match="optimizer is built for"):
        OpenLoopExecutor(policy, horizon=H, action_dim=A, optimizer=TrajectoryOptimizer(H + 1, A))
    with pytest.raises(ValueError, match="shorter than the optimizer"):
        OpenLoopExecutor(policy, horizon=H, action_dim=A, optimizer=TrajectoryOptimizer(H, A), history_length=1)
    td = TensorDict(observation=torch.zeros(3, O), batch_size=[3])
    with pytest.raises(KeyError, match="InitTracker"):
        OpenLoopExecutor(policy, horizon=H, action_dim=A)(td)
    td["is_init"] = torch.zeros(3, 1, dtype=torch.bool)
    with pytest.raises(RuntimeError, match="carry the executor's outputs"):
        OpenLoopExecutor(policy, horizon=H, action_dim=A)(td)
    td["is_init"] = torch.ones(3, 1, dtype=torch.bool)
    no_noise = TensorDictModule(lambda o: o[..., None, :A].expand(3, H, A), in_keys=["observation"],
                                out_keys=[("vla_action", "chunk")])
    with pytest.raises(ValueError, match="neither reads nor writes the noise"):
        OpenLoopExecutor(no_noise, horizon=H, action_dim=A)(td)
    wrong = TensorDictModule(lambda o, n: n[..., :2, :], in_keys=["observation", "noise"],
                             out_keys=[("vla_action", "chunk")])
    with pytest.raises(ValueError, match="expected"):
        OpenLoopExecutor(wrong, horizon=H, action_dim=A)(td)
    with pytest.raises(ValueError, match="decay"):
        TemporalEnsembleExecutor(policy, horizon=H, action_dim=A, decay=math.inf)


def test_chunk_planner_with_multiaction_in_collector():
    """One transition per chunk: MultiAction executes the recorded optimized prefix."""
    h = 3
    fns = [lambda n=n: PointEnv(dim=A, max_steps=n) for n in (5, 7)]
    env = TransformedEnv(SerialEnv(2, fns), Compose(
        MultiAction(action_key="action", chunk_key=("vla_action", "execute"), reward_aggregation="sum"),
        InitTracker(),
    ))
    env.set_seed(0)
    opt = TrajectoryOptimizer(H, A, jerk_weight=5.0, low=-0.8, high=0.8)
    planner = ChunkPlanner(chunk_flow_policy(O, H, A), horizon=H, action_dim=A, execute_steps=h, optimizer=opt)
    collector = Collector(env, planner, frames_per_batch=2 * 6, total_frames=2 * 6)
    data = next(iter(collector)).clone()
    collector.shutdown()
    B, T = data.batch_size
    exe = data["vla_action", "execute"]
    assert exe.shape == (B, T, h, A)
    assert data[RAW].shape == data[EXE].shape == data["noise"].shape == (B, T, H, A)
    torch.testing.assert_close(exe, data[EXE][:, :, :h])
    checked = 0
    for b in range(B):
        for t in range(T):
            td = TensorDict(observation=data["observation"][b, t], noise=data["noise"][b, t])
            torch.testing.assert_close(planner.policy(td)["vla_action", "chunk"], data[RAW][b, t])
            if not data["is_init"][b, t, 0] and t > 0:
                expected = opt(data[RAW][b, t], data[HIST][b, t - 1], data[HLEN][b, t - 1, 0])
                torch.testing.assert_close(data[EXE][b, t], expected)
            if not data["next", "done"][b, t, 0]:
                # the env ran exactly the recorded prefix (pos <- (pos + a) / 2)
                pos = data["observation"][b, t, :A]
                for a in exe[b, t]:
                    pos = 0.5 * pos + 0.5 * a
                torch.testing.assert_close(data["next", "observation"][b, t, :A], pos)
                checked += 1
    assert checked > 0


@pytest.mark.slow
def test_receding_horizon_over_parallel_env():
    """Same recording contract over a ParallelEnv of gymnasium's Pendulum (subprocesses)."""
    from torchrl.envs import GymEnv, ParallelEnv

    horizon, act = 8, 1
    env = TransformedEnv(ParallelEnv(2, lambda: GymEnv("Pendulum-v1")), InitTracker())
    opt = TrajectoryOptimizer(horizon, act, jerk_weight=5.0, low=-1.0, high=1.0)
    executor = RecedingHorizonExecutor(chunk_flow_policy(3, horizon, act), horizon=horizon, action_dim=act,
                                       execute_steps=4, optimizer=opt)
    collector = Collector(env, executor, frames_per_batch=20, total_frames=20)
    data = next(iter(collector)).clone()
    collector.shutdown()
    assert data[RAW].shape == data[EXE].shape == data["noise"].shape == (2, 10, horizon, act)
    step = data[STEP][..., 0]
    assert step[:, :6].tolist() == [[0, 1, 2, 3, 0, 1]] * 2
    gathered = data[EXE].gather(2, step[..., None, None].expand(2, 10, 1, act)).squeeze(2)
    torch.testing.assert_close(data["action"], gathered)
