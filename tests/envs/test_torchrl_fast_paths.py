"""ShoeLacingEnv's TorchRL fast paths give what EnvBase's generic code gives."""
import pytest
import torch
from tensordict import NonTensorData, TensorDict
from tensordict.utils import is_non_tensor
from torchrl.envs import EnvBase

from bytemini import ShoeLacingEnv


def _leaves(td, prefix=()):
    """(key path, leaf) in iteration order, containers included as markers."""
    out = []
    for k, v in td._tensordict.items():
        path = prefix + (k,)
        if isinstance(v, TensorDict):
            out.append((path, "td", v.batch_size, v.device))
            out += _leaves(v, path)
        else:
            out.append((path, v))
    return out


def _containers(td):
    out = [td]
    for v in td._tensordict.values():
        if isinstance(v, TensorDict):
            out += _containers(v)
        elif is_non_tensor(v):
            out.append(v)
    return out


def _assert_same_step_mdp(env, td):
    generic = env._step_mdp.generic
    fast, ref = env._step_mdp(td.copy()), generic(td.copy())
    fl, rl = _leaves(fast), _leaves(ref)
    assert [x[0] for x in fl] == [x[0] for x in rl]  # same keys, same order
    for f, r in zip(fl, rl):
        if len(f) == 4:
            assert f[1:] == r[1:]
        elif isinstance(r[1], torch.Tensor):
            assert f[1] is r[1], f[0]  # tensors are shared, never copied
        else:
            assert is_non_tensor(f[1]) and f[1].data == r[1].data and f[1].batch_size == r[1].batch_size
    assert fast.batch_size == ref.batch_size and fast.device == ref.device
    # containers and non-tensor entries are fresh copies, as in the generic version
    sources = {id(c) for c in _containers(td)}
    assert not any(id(c) in sources for c in _containers(fast))


@pytest.mark.parametrize("pixels", [False, True])
def test_lean_step_mdp_matches_torchrl(pixels):
    env = ShoeLacingEnv(seed=0, pixels=pixels, image_size=16)
    td = env.reset()
    td = env.step(td.set("action", env.action_spec.rand()))
    _assert_same_step_mdp(env, td)
    # extra entries of a policy (tensor, nested, non-tensor) ride along
    extra = td.copy()
    extra["logits"] = torch.zeros(3)
    extra["policy"] = TensorDict({"h": torch.ones(2)}, batch_size=[])
    extra["note"] = NonTensorData("x", batch_size=[])
    extra["observation", "extra"] = torch.ones(1)  # kept: next's entries go on top of the root copy
    _assert_same_step_mdp(env, extra)
    # an input the lean path does not handle (an entry missing) goes to the generic one
    _assert_same_step_mdp(env, td.exclude(("next", "stage_flags")))


def test_step_proc_data_is_a_no_op_on_the_step_output():
    env = ShoeLacingEnv(seed=0)
    env.reset()
    out = env._step(TensorDict({"action": env.action_spec.rand()}, batch_size=[]))
    ref = EnvBase._step_proc_data(env, out.copy())
    assert _leaves(ref) == _leaves(out)


def test_lean_step_matches_torchrl():
    # ShoeLacingEnv.step's plain-case path gives what EnvBase.step gives
    outs = []
    for generic in (False, True):
        env = ShoeLacingEnv(seed=3)
        td = env.reset()
        torch.manual_seed(0)
        a = env.action_spec.rand()
        td = td.set("action", a)
        outs.append(EnvBase.step(env, td) if generic else env.step(td))
    fast, ref = outs
    assert sorted(map(str, fast.keys(True, True))) == sorted(map(str, ref.keys(True, True)))
    for k in ref.keys(True, True):
        f, r = fast.get(k), ref.get(k)
        if isinstance(r, torch.Tensor):
            assert torch.equal(f, r) and f.dtype == r.dtype, k
        else:
            assert f == r, k
    assert fast["next"].batch_size == ref["next"].batch_size and fast["next"].device == ref["next"].device
    # inputs the lean path does not handle go to the generic one
    env = ShoeLacingEnv(seed=3)
    td = env.reset().set("action", a)
    td["next"] = TensorDict({"extra": torch.ones(1)}, batch_size=[])
    out = env.step(td)
    assert out["next", "extra"].item() == 1.0 and "reward" in out["next"].keys()


def test_step_and_maybe_reset_matches_torchrl_across_episode_ends():
    # the override resets exactly where EnvBase's any-done check would: a 3-step episode limit
    # makes steps 3 and 6 end episodes; both paths see the same actions and seeds
    from bytemini import TaskConfig

    runs = []
    for generic in (False, True):
        env = ShoeLacingEnv(seed=5, config=TaskConfig(difficulty=0.0, max_steps=3))
        td = env.reset()
        g = torch.Generator().manual_seed(0)
        lo, hi = env.action_spec.low, env.action_spec.high
        outs = []
        for _ in range(7):
            a = lo + (hi - lo) * torch.rand(lo.shape, generator=g)
            step = EnvBase._step_and_maybe_reset if generic else type(env).step_and_maybe_reset
            out, td = step(env, td.set("action", a))
            outs.append((out["next", "done"].clone(), out["next", "observation", "state"].clone(),
                         td["observation", "state"].clone()))
        runs.append(outs)
    fast, ref = runs
    assert [bool(d) for d, _, _ in ref] == [False, False, True, False, False, True, False]
    for (d1, s1, n1), (d2, s2, n2) in zip(fast, ref):
        assert torch.equal(d1, d2) and torch.equal(s1, s2) and torch.equal(n1, n2)
