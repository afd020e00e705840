import pytest
import torch
from grrl_helpers import observations
from tensordict.nn import TensorDictSequential



def _obs_keys(cfg):
    keys = [("observation", "image", c) for c in cfg.cameras]
    return [*keys, ("observation", "state"), "language_instruction"]


class TestKeyContracts:
    def test_networks_read_and_write_the_contract_keys(self, model):
        cfg = model.config
        obs = _obs_keys(cfg)
        cases = {
            "policy": (model.policy(), [*obs, "noise"], ("vla_action", "chunk")),
            "velocity": (model.velocity_network(), [*obs, ("flow", "noisy_chunk"), ("flow", "time")], ("flow", "velocity")),
            "qvalue": (model.qvalue_network(), [*obs, ("vla_action", "chunk")], "state_action_value_logits"),
            "actor": (model.actor_network(), obs, ("vla_action", "chunk")),
            "noise_predictor": (model.noise_predictor_network(), obs, "noise"),
            "noise_critic": (model.noise_critic_network(), [*obs, "noise"], "noise_value_logits"),
        }
        for name, (net, in_keys, out_key) in cases.items():
            assert sorted(map(str, net.in_keys)) == sorted(map(str, in_keys)), name
            assert out_key in net.out_keys, name

    def test_outputs_have_contract_shapes_on_batch_time_data(self, model):
        cfg = model.config
        H, A, N = cfg.chunk_len, cfg.action_dim, cfg.num_atoms
        td = observations(cfg, (2, 3))
        td["noise"] = torch.randn(2, 3, H, A)
        td["flow", "noisy_chunk"] = torch.randn(2, 3, H, A)
        td["flow", "time"] = torch.rand(2, 3, 1)
        td = model.policy()(td)
        assert td["vla_action", "chunk"].shape == (2, 3, H, A)
        assert "backbone" not in td.keys()  # the cache does not leak into rollouts
        assert model.qvalue_network()(td)["state_action_value_logits"].shape == (2, 3, H, N)
        assert model.velocity_network()(td)["flow", "velocity"].shape == (2, 3, H, A)
        assert model.noise_predictor_network()(td)["noise"].shape == (2, 3, H, A)
        assert model.noise_critic_network()(td)["noise_value_logits"].shape == (2, 3, N)

    def test_backbone_once_feeds_several_experts(self, model):
        cfg = model.config
        td = observations(cfg, (2,))
        td["noise"] = torch.randn(2, cfg.chunk_len, cfg.action_dim)
        reference = model.qvalue_network(1)(model.policy()(td.clone()))
        shared = model.backbone_module()(td.clone())
        shared = model.flow_policy_module()(shared)
        shared = model.critic_module(1)(shared)
        torch.testing.assert_close(shared["vla_action", "chunk"], reference["vla_action", "chunk"])
        torch.testing.assert_close(shared["state_action_value_logits"], reference["state_action_value_logits"])

    def test_set_keys_remaps(self, model):
        critic = model.critic_module().set_keys(action="chunk", value_logits=("out", "q"))
        assert "chunk" in critic.in_keys and ("out", "q") in critic.out_keys
        net = TensorDictSequential(model.backbone_module().set_keys(state=("observation", "proprio")), critic)
        td = observations(model.config, (2,))
        td["observation", "proprio"] = td["observation"].pop("state")
        td["chunk"] = torch.randn(2, model.config.chunk_len, model.config.action_dim)
        assert net(td)["out", "q"].shape == (2, model.config.chunk_len, model.config.num_atoms)
        with pytest.raises(ValueError, match="unknown keys"):
            critic.set_keys(bogus="x")


class TestWrapperErrors:
    def test_expert_without_backbone_cache(self, model):
        td = observations(model.config, (2,))
        td["vla_action", "chunk"] = torch.randn(2, model.config.chunk_len, model.config.action_dim)
        with pytest.raises(KeyError, match="run the BackboneModule first"):
            model.critic_module(0)(td)

    def test_missing_chunk_and_wrong_chunk_shape(self, model):
        td = observations(model.config, (2,))
        with pytest.raises(KeyError, match="vla_action"):
            model.qvalue_network()(td.clone())
        td["vla_action", "chunk"] = torch.randn(2, model.config.chunk_len + 1, model.config.action_dim)
        with pytest.raises(ValueError, match="chunk must be"):
            model.qvalue_network()(td)

    def test_instruction_must_be_text(self, model):
        td = observations(model.config, (2, 3))
        td["language_instruction"] = torch.zeros(2, 3, 4, dtype=torch.long)
        with pytest.raises(TypeError, match="instruction strings"):
            model.backbone_module()(td)
