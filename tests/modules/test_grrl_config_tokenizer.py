import math

import pytest
import torch
from torchrl.data import Bounded, Composite, Unbounded

from torchrl_grrl.modules import GRRLConfig, Normalizer, WordTokenizer


class TestConfig:
    def test_num_kv_layers_is_latter_half(self):
        assert GRRLConfig(state_dim=1, action_dim=1, backbone_layers=4).num_kv_layers == 2
        assert GRRLConfig(state_dim=1, action_dim=1, backbone_layers=5).num_kv_layers == 3

    @pytest.mark.parametrize(
        "field, value, match",
        [
            ("d_model", 30, "num_heads"),
            ("chunk_len", 0, "chunk_len"),
            ("backbone_layers", 1, "backbone_layers"),
            ("cameras", ("a", "a"), "unique"),
            ("v_max", -1.0, "v_min"),
            ("noise_bound", 0.0, "noise_bound"),
            # an infinite bound makes inf * tanh(y / inf) = NaN noise; an infinite min_std zeroes every input
            ("noise_bound", math.inf, r"noise_bound must be finite and > 0, or None \(unbounded\), got inf"),
            ("noise_bound", math.nan, "noise_bound must be finite"),
            ("min_std", math.inf, "min_std must be finite and > 0, got inf"),
            ("min_std", 0.0, "min_std must be finite and > 0, got 0.0"),
            ("max_instruction_len", -1, "max_instruction_len"),
            ("flow_space", "latent", "flow_space"),
            # silently truncated or misread before: 2.5 atoms, an infinite support, a camera string split in letters
            ("num_atoms", 2.5, r"num_atoms must be an integer >= 2, got 2.5"),
            ("num_atoms", True, "num_atoms must be an integer"),
            ("v_min", -math.inf, "v_min must be a finite number, got -inf"),
            ("v_max", math.nan, "v_max must be a finite number"),
            ("cameras", "head", "cameras must be a sequence of names, got the string 'head'"),
            ("image_size", (64.5, 64), r"image_size must be two integers \(height, width\)"),
        ],
    )
    def test_invalid_values_name_the_field(self, field, value, match):
        with pytest.raises(ValueError, match=match):
            GRRLConfig(state_dim=3, action_dim=2, **{field: value})

    def test_dict_round_trip_and_diff(self):
        cfg = GRRLConfig(state_dim=3, action_dim=2, cameras=("a", "b"), noise_bound=2.0)
        assert GRRLConfig.from_dict(cfg.to_dict()) == cfg
        assert cfg.diff(cfg.replace(chunk_len=8)) == {"chunk_len": (16, 8)}
        with pytest.raises(ValueError, match="unknown fields"):
            GRRLConfig.from_dict({**cfg.to_dict(), "bogus": 1})

    def test_from_specs_reads_cameras_sizes_and_chunk(self):
        obs = Composite(
            observation=Composite(
                state=Unbounded(shape=(11,)),
                image=Composite(
                    top=Unbounded(shape=(3, 48, 40), dtype=torch.uint8),
                    side=Unbounded(shape=(3, 48, 40), dtype=torch.uint8),
                ),
            )
        )
        cfg = GRRLConfig.from_specs(obs, Bounded(-1, 1, shape=(6, 7)), d_model=32)
        assert cfg.cameras == ("top", "side")
        assert cfg.image_size == (48, 40)
        assert (cfg.state_dim, cfg.action_dim, cfg.chunk_len, cfg.d_model) == (11, 7, 6, 32)

    def test_from_specs_state_only_and_errors(self):
        obs = Composite(observation=Composite(state=Unbounded(shape=(4,))))
        cfg = GRRLConfig.from_specs(obs, Bounded(-1, 1, shape=(2,)), chunk_len=5)
        assert cfg.state_only and cfg.chunk_len == 5
        with pytest.raises(KeyError, match="state"):
            GRRLConfig.from_specs(Composite(observation=Composite()), Bounded(-1, 1, shape=(2,)))
        with pytest.raises(ValueError, match="chunk"):
            GRRLConfig.from_specs(obs, Bounded(-1, 1, shape=(6, 2)), chunk_len=5)
        mixed = Composite(
            observation=Composite(
                state=Unbounded(shape=(4,)),
                image=Composite(a=Unbounded(shape=(3, 8, 8)), b=Unbounded(shape=(3, 16, 16))),
            )
        )
        with pytest.raises(ValueError, match="one image size"):
            GRRLConfig.from_specs(mixed, Bounded(-1, 1, shape=(2,)))


class TestWordTokenizer:
    def test_vocabulary_and_encoding(self):
        tok = WordTokenizer.build(["Lace the LEFT eyelet.", "lace the right eyelet"], extra_words=["mirror"], max_len=6)
        assert tok.words == (".", "eyelet", "lace", "left", "mirror", "right", "the")
        ids = tok.encode(["lace the left eyelet.", "lace a shoe"])
        assert ids.tolist() == [[4, 8, 5, 3, 2, 0], [4, 1, 1, 0, 0, 0]]
        assert tok.decode(ids[0]) == "lace the left eyelet ."
        assert len(tok) == 9

    def test_nested_batches_keep_their_shape(self):
        tok = WordTokenizer.build(["a b", "c"], max_len=3)
        assert tok.encode([["a", "b"], ["c", "a b"], ["c", "c"]]).shape == (3, 2, 3)
        assert tok.encode("a b").tolist() == [2, 3, 0]

    def test_too_long_and_bad_input_raise(self):
        tok = WordTokenizer.build(["a b c"], max_len=2)
        with pytest.raises(ValueError, match="max_len=2"):
            tok.encode(["a b c"])
        with pytest.raises(TypeError, match="strings"):
            tok.encode([1, 2])
        with pytest.raises(ValueError, match="repeated"):
            WordTokenizer(["a", "a"])
        with pytest.raises(ValueError, match="single"):
            WordTokenizer(["two words"])

    def test_state_round_trip(self):
        tok = WordTokenizer.build(["pull the lace"], max_len=5)
        again = WordTokenizer.from_state_dict(tok.state_dict())
        assert again == tok
        assert torch.equal(again.encode(["pull lace"]), tok.encode(["pull lace"]))


class TestNormalizer:
    def test_fit_matches_numpy_statistics_and_inverts(self):
        data = torch.randn(200, 3) * torch.tensor([0.1, 2.0, 5.0]) + torch.tensor([1.0, -3.0, 0.0])
        norm = Normalizer(3).fit(data)
        torch.testing.assert_close(norm.mean, torch.from_numpy(data.numpy().mean(0)))
        torch.testing.assert_close(norm.std, torch.from_numpy(data.numpy().std(0)))
        x = torch.randn(4, 7, 3)
        torch.testing.assert_close(norm.denormalize(norm.normalize(x)), x)
        assert bool(norm.fitted)

    def test_mask_drops_padded_rows(self):
        chunks = torch.zeros(10, 4, 2)
        chunks[:, :2] = torch.randn(10, 2, 2)
        chunks[:, 2:] = 100.0  # padded steps
        mask = torch.zeros(10, 4, dtype=torch.bool)
        mask[:, :2] = True
        norm = Normalizer(2).fit(chunks, mask)
        torch.testing.assert_close(norm.mean, chunks[:, :2].reshape(-1, 2).mean(0))

    def test_constant_dimension_uses_min_std_and_errors(self):
        norm = Normalizer(2, min_std=0.01).fit(torch.tensor([[0.0, 1.0], [1.0, 1.0], [2.0, 1.0]]))
        assert norm.std[1].item() == pytest.approx(0.01)
        with pytest.raises(ValueError, match="size 2"):
            norm.fit(torch.zeros(5, 3))
        with pytest.raises(ValueError, match="non-finite"):
            norm.fit(torch.tensor([[0.0, float("nan")], [1.0, 1.0]]))
        with pytest.raises(ValueError, match="trailing dimension"):
            norm.normalize(torch.zeros(3))
