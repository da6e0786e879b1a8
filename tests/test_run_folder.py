"""The run folder's checkpoints and RNG states (utils.run_folder), shared by both trainers."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch

from neuralpuppet.errors import CheckpointError
from neuralpuppet.utils import run_folder


def _draws(gen: torch.Generator):
    return (torch.rand(3).tolist(), torch.rand(3, generator=gen).tolist(), np.random.rand(3).tolist(),
            [random.random() for _ in range(3)])


def test_rng_state_restores_every_generator_through_a_checkpoint(tmp_path):
    gen = torch.Generator().manual_seed(5)
    torch.manual_seed(1), np.random.seed(2), random.seed(3)
    _draws(gen)
    run_folder.save_checkpoint(tmp_path / "c.pt", "deform", 1, {"rng": run_folder.rng_state(gen)})
    expected = _draws(gen)
    _draws(gen)  # move every generator on
    state = run_folder.load_checkpoint(tmp_path / "c.pt", "deform", 1)
    run_folder.set_rng_state(state["rng"], gen)
    assert _draws(gen) == expected


def test_the_refinement_stage_older_encoding_is_still_read():
    """Refinement checkpoints of the release before kept numpy's state as tensors, the sampler as "data"."""
    gen = torch.Generator().manual_seed(7)
    keys, pos, has_gauss, cached = np.random.get_state()[1:]
    py = random.getstate()
    old = {"torch": torch.get_rng_state(), "data": gen.get_state(),
           "numpy": {"keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)), "pos": int(pos),
                     "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
           "python": [py[0], list(py[1]), py[2]]}
    expected = _draws(gen)
    run_folder.set_rng_state(old, gen)
    assert _draws(gen) == expected


def test_checkpoint_checks_are_one_line(tmp_path):
    with pytest.raises(CheckpointError, match="no refinement checkpoint here"):
        run_folder.load_checkpoint(tmp_path / "none.pt", "refine", 1)
    run_folder.save_checkpoint(tmp_path / "d.pt", "deform", 1, {"x": torch.zeros(1)})
    with pytest.raises(CheckpointError, match="not a neuralpuppet refinement checkpoint"):
        run_folder.load_checkpoint(tmp_path / "d.pt", "refine", 1)
    with pytest.raises(CheckpointError, match="version 1, expected 2"):
        run_folder.load_checkpoint(tmp_path / "d.pt", "deform", 2)
    torch.save({"format": "neuralpuppet-refine", "version": 1}, tmp_path / "old.pt")  # the older tag
    assert run_folder.load_checkpoint(tmp_path / "old.pt", "refine", 1, aliases=("neuralpuppet-refine",))["version"] == 1
    with pytest.raises(CheckpointError):
        run_folder.load_checkpoint(tmp_path / "old.pt", "refine", 1)
    assert not list(tmp_path.glob(".*"))  # atomic writes leave no temporaries


def test_progress_keeps_at_most_its_points_with_the_latest(tmp_path):
    import json

    from neuralpuppet.utils.run_folder import PROGRESS, PROGRESS_POINTS, write_progress

    history = [{"step": i + 1, "total": float(i), "rec": float(2 * i)} for i in range(1000)]
    write_progress(tmp_path, "deform", "running", 1000, 4000, 250.0, history)
    doc = json.loads((tmp_path / PROGRESS).read_text())
    assert len(doc["losses"]) == PROGRESS_POINTS
    assert doc["losses"][0] == [1, 0.0, 0.0] and doc["losses"][-1] == [1000, 999.0, 1998.0]
    assert doc["eta_seconds"] == 750.0  # 0.25 s a step, 3000 to go
    write_progress(tmp_path, "deform", "running", 0, 10, 0.0, [])
    assert json.loads((tmp_path / PROGRESS).read_text())["eta_seconds"] is None
