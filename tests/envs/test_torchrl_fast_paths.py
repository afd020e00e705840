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


def test_generic_step_plumbing_is_torchrls():
    # step and _step_and_maybe_reset are EnvBase's own (their overrides did not pay, see
    # torchrl_env.py); a new override needs a test like the two above
    assert ShoeLacingEnv.step is EnvBase.step
    assert ShoeLacingEnv._step_and_maybe_reset is EnvBase._step_and_maybe_reset


def test_private_torchrl_names_do_what_the_fast_paths_assume():
    """The TensorDict / TorchRL private names that _LeanStepMDP, _place and _pack use,
    and what they are assumed to do: a TorchRL or TensorDict upgrade that changes
    one fails here by name (the comparisons above would only show a difference)."""
    from tensordict.base import _is_tensor_collection
    from torchrl.envs.utils import _StepMDP

    # TensorDict._tensordict: the entries in order, the very objects get returns
    t, sub = torch.zeros(2), TensorDict({"a": torch.ones(1)}, batch_size=[])
    td = TensorDict({"x": t, "sub": sub}, batch_size=[])
    assert list(td._tensordict) == list(td.keys()) == ["x", "sub"]
    assert td._tensordict["x"] is td.get("x") is t and td._tensordict["sub"] is td.get("sub")
    # _set_str(validated=True, inplace=False): stores the object as it is, at the end
    y = torch.ones(3)
    td._set_str("y", y, validated=True, inplace=False, non_blocking=False)
    assert td.get("y") is y and list(td.keys()) == ["x", "sub", "y"]
    # _is_tensor_collection: TensorDicts and non-tensor data, not tensors
    assert _is_tensor_collection(TensorDict) and _is_tensor_collection(NonTensorData)
    assert not _is_tensor_collection(torch.Tensor)
    # TensorDict._new_unsafe: TensorDict(...) without checks, entries shared
    u = TensorDict._new_unsafe({"x": t}, batch_size=torch.Size([]), device=torch.device("cpu"))
    assert type(u) is TensorDict and u.get("x") is t and u.batch_size == () and u.device == torch.device("cpu")
    # EnvBase._step_mdp: a cached _StepMDP whose key trees _LeanStepMDP reads
    env = ShoeLacingEnv(seed=0)
    gen = env._step_mdp.generic
    assert type(gen) is _StepMDP and gen is EnvBase._step_mdp.fget(env)
    assert gen.keep_other is True
    assert set(gen.exclude_from_root) >= {"next", "reward", "done", "terminated", "truncated"}
    assert all(v is None for v in gen.exclude_from_root.values())
    tree = gen.keys_from_next
    assert tree["observation"] == {"state": None, "privileged": None} and tree["stage_flags"] is None
    assert {"done", "terminated", "truncated", "language_instruction", "failure_code"} <= set(tree)
    # EnvBase.step stores _step_proc_data's return value under "next"
    td = env.reset().set("action", env.action_spec.rand())
    calls = []
    real = type(env)._step_proc_data

    def spy(self, out):
        calls.append(out)
        return real(self, out)

    type(env)._step_proc_data = spy
    try:
        out = env.step(td)
    finally:
        type(env)._step_proc_data = real
    assert len(calls) == 1 and out.get("next") is calls[0]
