"""Atomic writers: a failed write leaves the destination as it was and nothing beside it."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pytest  # noqa: E402

from torchrl_grrl.io import atomic_path, savefig_atomic, write_text_atomic  # noqa: E402


def test_a_writer_that_fails_after_making_a_folder_leaves_nothing_and_its_error_propagates(tmp_path):
    write_text_atomic(tmp_path / "out", "old")
    with pytest.raises(RuntimeError, match="writer failed"):
        with atomic_path(tmp_path / "out") as tmp:
            tmp.mkdir()
            (tmp / "part").write_text("half")
            raise RuntimeError("writer failed")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert (tmp_path / "out").read_text() == "old"


def test_a_figure_saved_without_suffix_is_a_png_and_leaves_a_neighbouring_png_alone(tmp_path):
    (tmp_path / "fig.png").write_text("another file")
    fig = plt.figure()
    savefig_atomic(fig, tmp_path / "fig")
    plt.close(fig)
    assert (tmp_path / "fig").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "fig.png").read_text() == "another file"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fig", "fig.png"]


def test_json_keeps_numpy_and_tensor_scalars_types_and_refuses_arrays(tmp_path):
    import json

    import numpy as np
    import torch

    from torchrl_grrl.io import write_json_atomic

    payload = {"ok": np.bool_(True), "n": np.int64(3), "x": np.float32(0.5), "t": torch.tensor(0.25),
               "flag": torch.tensor(False), "k": torch.tensor([7]), "plain": [1, 2.5, None]}
    back = json.loads(write_json_atomic(tmp_path / "a.json", payload).read_text())
    assert back == {"ok": True, "n": 3, "x": 0.5, "t": 0.25, "flag": False, "k": 7, "plain": [1, 2.5, None]}
    assert type(back["ok"]) is bool and type(back["n"]) is int and type(back["k"]) is int
    for bad in (torch.zeros(2, 3), np.zeros(4), object()):
        with pytest.raises(TypeError, match="not JSON serializable"):
            write_json_atomic(tmp_path / "b.json", {"v": bad})
    assert not (tmp_path / "b.json").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]
