import os

import pytest
import torch
from grrl_helpers import make_model, observations

from torchrl_grrl.modules import CheckpointError, GRRLModel, load_checkpoint


def trained_like(model):
    """Fitted normalisers and non-initial weights, so a round trip has something to lose."""
    cfg = model.config
    g = torch.Generator().manual_seed(3)
    model.fit_normalizers(
        state=torch.randn(64, cfg.state_dim, generator=g) * 3 + 1,
        action=torch.randn(64, cfg.chunk_len, cfg.action_dim, generator=g) * 0.2 - 0.5,
    )
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.1)
    return model


def all_outputs(model, td):
    cfg = model.config
    td = td.clone()
    td["noise"] = torch.randn(*td.batch_size, cfg.chunk_len, cfg.action_dim, generator=torch.Generator().manual_seed(1))
    td = model.policy()(td)
    td = model.qvalue_network(1)(td)
    td = model.noise_critic_network()(model.noise_predictor_network()(td))
    return td.select(("vla_action", "chunk"), "state_action_value_logits", "noise", "noise_value_logits")


class TestCheckpoint:
    def test_round_trip_reproduces_outputs_exactly(self, tmp_path):
        model = trained_like(make_model(noise_bound=2.0))
        td = observations(model.config, (3,))
        path = model.save(tmp_path / "sub" / "model.pt")
        again = GRRLModel.load(path, expected_config=model.config)
        assert again.config == model.config and again.tokenizer == model.tokenizer
        assert bool(again.action_normalizer.fitted)
        torch.testing.assert_close(again.action_normalizer.std, model.action_normalizer.std, rtol=0, atol=0)
        expected, got = all_outputs(model, td), all_outputs(again, td)
        for key in expected.keys(True, True):
            assert torch.equal(expected[key], got[key]), key
        assert os.listdir(tmp_path / "sub") == ["model.pt"]  # the temporary file was renamed

    def test_mismatched_config_names_the_fields(self, tmp_path):
        model = make_model()
        path = model.save(tmp_path / "model.pt")
        with pytest.raises(CheckpointError, match="chunk_len: expected 8, checkpoint has 4"):
            load_checkpoint(path, expected_config=model.config.replace(chunk_len=8))

    def test_flipped_bytes_are_rejected(self, tmp_path):
        model = make_model()
        path = model.save(tmp_path / "model.pt")
        data = bytearray(path.read_bytes())
        # flip bytes inside the largest tensor record (the middle of the file)
        for i in range(len(data) // 2, len(data) // 2 + 64):
            data[i] ^= 0xFF
        path.write_bytes(bytes(data))
        with pytest.raises(CheckpointError):
            load_checkpoint(path)

    def test_truncated_and_foreign_files_are_rejected(self, tmp_path):
        path = make_model().save(tmp_path / "model.pt")
        path.write_bytes(path.read_bytes()[: 1000])
        with pytest.raises(CheckpointError, match="not a readable checkpoint"):
            load_checkpoint(path)
        other = tmp_path / "other.pt"
        torch.save({"weights": torch.zeros(3)}, other)
        with pytest.raises(CheckpointError, match="not a torchrl_grrl checkpoint"):
            load_checkpoint(other)
        with pytest.raises(FileNotFoundError):
            load_checkpoint(tmp_path / "missing.pt")

    def test_weights_that_do_not_fit_the_config(self, tmp_path):
        model = make_model()
        path = model.save(tmp_path / "model.pt")
        payload = torch.load(path, weights_only=True)
        payload["init"]["config"]["d_model"] = 64
        torch.save(payload, path)
        with pytest.raises(CheckpointError, match="do not fit its config"):
            load_checkpoint(path)

    def test_failed_save_keeps_the_previous_file(self, tmp_path, monkeypatch):
        model = make_model()
        path = model.save(tmp_path / "model.pt")
        before = path.read_bytes()

        def broken(*args, **kwargs):
            raise OSError("disk full")

        monkeypatch.setattr(torch, "save", broken)
        with pytest.raises(OSError, match="disk full"):
            model.save(path)
        assert path.read_bytes() == before
        assert os.listdir(tmp_path) == ["model.pt"]
