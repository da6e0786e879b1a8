"""neuralpuppet.data.split: the deterministic 70/30 split and the manifest."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from neuralpuppet.data.frames import load_frames
from neuralpuppet.data.split import read_manifest, split_indices, write_manifest
from neuralpuppet.errors import InputError

GOLDEN_TEST_10 = [0, 1, 5]  # split_indices(10, seed=0) test frames


@pytest.mark.parametrize("n", [2, 3, 10, 43, 100])
def test_split_partition(n):
    train, test = split_indices(n, seed=1)
    assert len(train) and len(test)
    assert sorted(np.concatenate([train, test]).tolist()) == list(range(n))
    assert len(train) == min(max(round(0.7 * n), 1), n - 1)


def test_split_deterministic_and_seeded():
    a = split_indices(50, seed=3)
    b = split_indices(50, seed=3)
    c = split_indices(50, seed=4)
    np.testing.assert_array_equal(a[0], b[0])
    assert not np.array_equal(a[0], c[0])


def test_split_is_stable_forever():
    # a golden value: the split must never change across versions (it is a hash, not an RNG)
    train, test = split_indices(10, seed=0)
    assert test.tolist() == GOLDEN_TEST_10


def test_split_single_and_bad():
    train, test = split_indices(1)
    assert train.tolist() == [0] and test.tolist() == []
    with pytest.raises(InputError):
        split_indices(0)
    with pytest.raises(InputError):
        split_indices(10, train_fraction=1.0)


def test_manifest_round_trip(tmp_path):
    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(5):
        img = np.zeros((20, 30, 4), np.uint8)
        img[5:15, 5 + i:15 + i] = (200, 50, 50, 255)
        Image.fromarray(img).save(frames / f"f{i}.png")
    fs = load_frames(frames, canvas_size=16)
    split = split_indices(len(fs), seed=7)
    run = tmp_path / "run"
    path = write_manifest(run, fs, split, frames, seed=7, train_fraction=0.7,
                          load={"canvas_size": 16, "background": [255, 255, 255]})
    assert path == run / "manifest.json"
    m = read_manifest(run)
    np.testing.assert_array_equal(m.train, split[0])
    np.testing.assert_array_equal(m.test, split[1])
    assert m.transform == fs.transform and m.names == fs.names and m.seed == 7
    again = m.load_frames()
    np.testing.assert_array_equal(again.images, fs.images)


def test_manifest_bad(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"format": "something else"}))
    with pytest.raises(InputError, match="not a neuralpuppet frames manifest"):
        read_manifest(tmp_path)

