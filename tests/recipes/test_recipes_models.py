"""The quick preset's MLP model: relative pose targets, chunk statistics, raw chunks in and out."""
import torch
from tensordict import TensorDict

from recipes.shoelace.models import CHUNK, NORM_CHUNK, StateMLPModel, episode_chunks, fit_model_normalizers


def _model(pairs):
    torch.manual_seed(0)
    return StateMLPModel(state_dim=5, privileged_dim=2, action_dim=3, chunk_len=4, hidden=(16,), relative_pairs=pairs)


def _data(n=40):
    g = torch.Generator().manual_seed(1)
    state = torch.randn(n, 5, generator=g) * 3 + 10
    state[:, 2] = 0.05 * torch.randn(n, generator=g).cumsum(0) + 3.0 * (torch.arange(n) // 10)  # a slow pose
    action = torch.randn(n, 3, generator=g)
    action[:, 0] += state[:, 2]  # entry 0 tracks state entry 2 (a pose target near the measured pose)
    episode = torch.arange(n) // 10
    return TensorDict({"observation": {"state": state, "privileged": torch.randn(n, 2, generator=g)},
                       "action": action, "episode": episode}, [n])


def test_episode_chunks_cut_at_episode_ends_and_repeat_the_last_action():
    a = torch.arange(7.0).unsqueeze(-1)
    chunks, pad = episode_chunks(a, torch.tensor([0, 0, 0, 1, 1, 1, 1]), 3)
    assert chunks[1].flatten().tolist() == [1, 2, 2] and pad[1].tolist() == [False, False, True]
    assert chunks[3].flatten().tolist() == [3, 4, 5] and not pad[3].any()
    assert chunks[6].flatten().tolist() == [6, 6, 6] and pad[6].tolist() == [False, True, True]


def test_relative_entries_are_normalised_around_the_measured_pose():
    data = _data()
    model = _model([(0, 2)])
    fit_model_normalizers(model, data)
    chunks, pad = episode_chunks(data["action"], data["episode"], 4)
    rel = chunks[..., 0] - data["observation", "state"][:, 2:3]
    torch.testing.assert_close(model.action_normalizer.mean[0], rel[~pad].mean())
    # the absolute entries keep their own statistics
    torch.testing.assert_close(model.action_normalizer.mean[1], chunks[..., 1][~pad].mean())
    assert model.action_normalizer.std[0] < 2.0 < _stats_absolute(data)


def _stats_absolute(data):
    m = _model([])
    fit_model_normalizers(m, data)
    return float(m.action_normalizer.std[0])


def test_policy_writes_raw_chunks_that_the_chunk_normaliser_inverts():
    data = _data(8)
    model = _model([(0, 2), (1, 4)])
    fit_model_normalizers(model, _data())
    td = data.select("observation").set("noise", torch.randn(8, 4, 3))
    out = model.policy()(td.clone())
    # the flow's own sample in normalised relative units, mapped back by the chunk normaliser
    flat = model.flow.flow(model.flow.obs(td["observation", "state"], td["observation", "privileged"]), td["noise"])
    back = model.chunk_normalizer_module()(out)[NORM_CHUNK]
    torch.testing.assert_close(back, flat, atol=1e-4, rtol=1e-4)
    # moving the measured pose moves the relative entries' targets with it, not the absolute ones
    shifted = td.clone()
    shifted["observation", "state"][:, 2] += 0.5
    flat2 = model.flow.flow(model.flow.obs(shifted["observation", "state"], shifted["observation", "privileged"]),
                            shifted["noise"])
    out2 = model.policy()(shifted)[CHUNK]
    expected = model.action_normalizer.denormalize(flat2)
    expected[..., 0] += shifted["observation", "state"][:, 2:3]
    expected[..., 1] += shifted["observation", "state"][:, 4:5]
    torch.testing.assert_close(out2, expected)


def test_critics_see_the_same_relative_chunk_under_vmap():
    from tensordict import TensorDict as TD
    from tensordict.nn import TensorDictModule  # noqa: F401

    data = _data(6)
    model = _model([(0, 2)])
    fit_model_normalizers(model, _data())
    nets = model.qvalue_networks()
    td = data.select("observation").set(CHUNK, torch.randn(6, 4, 3))
    direct = torch.stack([net(td.clone())["state_action_value_logits"] for net in nets])
    params = TD.from_modules(*nets, as_module=True)

    def call(p, x):
        with p.to_module(nets[0]):
            return nets[0](x)["state_action_value_logits"]

    vmapped = torch.vmap(call, (0, None))(params, td.clone())
    torch.testing.assert_close(vmapped, direct)
