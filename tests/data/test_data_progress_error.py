"""ρ against the discounted Monte-Carlo return (the held-out progress check), and the quality table per label."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_grrl.data import progress_mc_error, ProgressScorer, TrajectoryDataset, TrajectoryMetadata
from torchrl_grrl.data.filter_quality import filter_report
from torchrl_grrl.data.hindsight import terminal_success_reward

STEP = ("observation", "step")


def make_dataset(root, lengths=(6, 4, 5), success=(True, False, True)):
    trajs, meta = [], []
    for T, ok in zip(lengths, success):
        td = TensorDict({STEP: torch.arange(T).float().unsqueeze(-1), "remaining": (T - 1 - torch.arange(T)).float(),
                         "action": torch.zeros(T, 1), "suboptimal_label": torch.arange(T) % 2 == 0,
                         "mistake": torch.arange(T) == 1}, [T])
        trajs.append(terminal_success_reward(td, ok))
        meta.append(TrajectoryMetadata("t", ok))
    return TrajectoryDataset.create(root, trajs, meta)


class Oracle(nn.Module):
    """ρ_t = gamma^(steps remaining) + bias: the discounted success of a successful trajectory, shifted."""

    def __init__(self, gamma, bias=0.0):
        super().__init__()
        self.gamma, self.bias = gamma, bias

    def forward(self, remaining):
        return self.gamma ** remaining + self.bias


def scorer(gamma, bias=0.0):
    return ProgressScorer(TensorDictModule(Oracle(gamma, bias), in_keys=["remaining"], out_keys=["v"]),
                          chunk_size=3).set_keys(value="v")


def test_progress_mc_error_is_zero_for_the_discounted_success_and_the_offset_otherwise(tmp_path):
    ds = make_dataset(tmp_path / "d")
    gamma = 0.9
    out = progress_mc_error(scorer(gamma), ds, [0, 2], gamma=gamma)
    assert out["mae"] == pytest.approx(0.0, abs=1e-6) and out["steps"] == 11 and out["trajectories"] == [0, 2]
    out = progress_mc_error(scorer(gamma, bias=0.1), ds, [0, 2], gamma=gamma)
    assert out["mae"] == pytest.approx(0.1, abs=1e-6) and out["per_trajectory"] == pytest.approx([0.1, 0.1])
    # a failed trajectory's Monte-Carlo return is 0 everywhere: the error is the oracle's own value
    out = progress_mc_error(scorer(gamma), ds, [1], gamma=gamma)
    assert out["mae"] == pytest.approx(float((gamma ** torch.arange(4.0)).mean()), abs=1e-6)
    assert out["max_abs"] == pytest.approx(1.0)
    # with a wrong discount the error is measured against the critic's own gamma
    assert progress_mc_error(scorer(gamma), ds, [0], gamma=0.5)["mae"] > 0.1
    assert progress_mc_error(scorer(gamma), ds, [], gamma=gamma)["steps"] == 0
    with pytest.raises(ValueError, match="gamma"):
        progress_mc_error(scorer(gamma), ds, [0], gamma=1.5)


def test_filter_report_compares_with_the_label_column_it_is_given(tmp_path):
    ds = make_dataset(tmp_path / "d")
    mistake = ds.data["mistake"].clone()
    ds.write_annotation("drop", mistake.float())  # a score that finds exactly the "mistake" steps
    ds.write_annotation("flag", mistake)
    against_mistakes = filter_report(ds, drop_key="drop", mask_key="flag", label_key="mistake")
    assert (against_mistakes["auroc"], against_mistakes["f1"]) == (1.0, 1.0)
    assert against_mistakes["positives"] == 3
    against_all = filter_report(ds, drop_key="drop", mask_key="flag")  # "suboptimal_label" by default
    assert against_all["positives"] == int(ds.data["suboptimal_label"].sum())
    assert against_all["f1"] == 0.0 and against_all["auroc"] < 0.5
    ds.write_annotation("mistake_annotation", mistake)  # a label column may also be an annotation
    assert filter_report(ds, drop_key="drop", mask_key="flag", label_key="mistake_annotation") == against_mistakes
    with pytest.raises(KeyError, match="no label column 'failed_attempt_label'"):
        filter_report(ds, drop_key="drop", mask_key="flag", label_key="failed_attempt_label")
