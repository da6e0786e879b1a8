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



# ---- the honest split ------------------------------------------------------------------------------
def _distinct_images(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, 6, 6, 3)).astype(np.uint8)


def test_honest_split_without_duplicates_is_the_hash_split():
    from neuralpuppet.data.split import split_frames

    for n, seed in ((10, 0), (37, 5)):
        s = split_frames(_distinct_images(n), seed=seed)
        train, test = split_indices(n, seed=seed)
        np.testing.assert_array_equal(s.train, train)
        np.testing.assert_array_equal(s.test, test)
        assert s.duplicates == {} and s.reference_frames == ()


def test_honest_split_keeps_copies_on_one_side_and_the_reference_in_training():
    from neuralpuppet.data.split import duplicate_groups, split_frames

    ims = _distinct_images(30, seed=1)
    for copy, of in ((3, 0), (17, 0), (9, 4), (22, 4), (25, 4)):
        ims[copy] = ims[of]
    ims[12] = np.clip(ims[8].astype(int) + 1, 0, 255).astype(np.uint8)  # off by one level: the same drawing
    groups = duplicate_groups(ims)
    assert groups[3] == groups[17] == 0 and groups[9] == groups[22] == groups[25] == 4 and groups[12] == 8
    assert len(set(groups.tolist())) == 30 - 6
    for seed in range(6):
        s = split_frames(ims, seed=seed, reference=ims[4])
        assert {4, 9, 22, 25} <= set(s.train.tolist())  # the reference and its copies train
        assert s.reference_frames == (4, 9, 22, 25)
        for g in set(groups.tolist()):
            members = set(np.nonzero(groups == g)[0].tolist())
            assert members <= set(s.train.tolist()) or members <= set(s.test.tolist())
        assert set(s.train.tolist()) | set(s.test.tolist()) == set(range(30))
        # only the first of a tested group counts
        for t, o in s.duplicates.items():
            assert groups[t] == groups[o] and o < t and o in s.test
        assert len(s.distinct_test) == len({int(groups[t]) for t in s.test})


def test_chosen_test_frames_report_their_copies():
    from neuralpuppet.data.split import split_frames

    ims = _distinct_images(8, seed=2)
    ims[6] = ims[1]
    s = split_frames(ims, test=np.array([5, 6, 7]), reference=ims[0])
    np.testing.assert_array_equal(s.test, [5, 6, 7])
    assert s.method == "chosen" and s.duplicates == {6: 1}
    with pytest.raises(InputError, match="always a training frame"):
        split_frames(ims, test=np.array([0]), reference=ims[0])
    with pytest.raises(InputError, match="leave no training frame"):
        split_frames(ims, test=np.arange(8))


def test_manifest_records_the_honest_split(tmp_path):
    from neuralpuppet.data.split import split_frames

    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(6):
        img = np.zeros((20, 30, 4), np.uint8)
        img[5:15, 5 + 2 * (i % 4):15 + 2 * (i % 4)] = (200, 50, 50, 255)  # frames 4, 5 copy 0, 1
        Image.fromarray(img).save(frames / f"f{i}.png")
    fs = load_frames(frames, canvas_size=16)
    s = split_frames(fs.images, seed=0, test=np.array([4, 5]))
    write_manifest(tmp_path / "run", fs, s, frames)
    m = read_manifest(tmp_path / "run")
    assert m.split_method == "chosen" and m.duplicates == {4: 0, 5: 1}


# ---- one split: train, the studio and evaluate -----------------------------------------------------
def _frames_with_copies(tmp_path):
    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(9):
        img = np.zeros((20, 30, 4), np.uint8)
        img[5:15, 3 + 2 * (i % 6):13 + 2 * (i % 6)] = (200, 50, 50, 255)  # frames 6, 7, 8 copy 0, 1, 2
        Image.fromarray(img).save(frames / f"f{i}.png")
    return load_frames(frames, canvas_size=16)


def test_run_split_is_split_frames_with_the_chosen_test_frames(tmp_path):
    from neuralpuppet.data.split import run_split, select_frames, split_frames

    fs = _frames_with_copies(tmp_path)
    ref = fs.images[3]
    for seed in range(3):
        a, b = run_split(fs, ref, seed=seed), split_frames(fs.images, seed=seed, reference=ref)
        assert (a.train.tolist(), a.test.tolist(), a.duplicates) == (b.train.tolist(), b.test.tolist(), b.duplicates)
    chosen = run_split(fs, ref, test_frames="f4,f5*")
    assert chosen.method == "chosen" and chosen.test.tolist() == select_frames(fs.names, "f4,f5*").tolist() == [4, 5]


def test_the_studio_labels_its_frames_by_the_run_split(tmp_path):
    from types import SimpleNamespace

    from neuralpuppet.data.split import run_split
    from neuralpuppet.deform.config import TrainConfig
    from neuralpuppet.serve.studio import Studio

    fs = _frames_with_copies(tmp_path)
    studio = Studio(tmp_path / "ws", tmp_path / "tmp", local_paths=False)
    for ref in (None, "f3.png", "f1.png"):
        labels = studio.split(SimpleNamespace(doc={"reference": ref}), fs)
        s = run_split(fs, None if ref is None else fs.images[fs.names.index(ref)], seed=TrainConfig().seed)
        assert labels == ["train" if i in set(s.train.tolist()) else "test" for i in range(len(fs))]


def test_evaluate_leaves_out_the_copies_the_split_found(tmp_path):
    from types import SimpleNamespace

    from neuralpuppet.data.split import run_split
    from neuralpuppet.eval.evaluate import excluded_test_frames

    fs = _frames_with_copies(tmp_path)
    s = run_split(fs, fs.images[3], test_frames="f5,f6,f7,f8")
    excluded = excluded_test_frames(SimpleNamespace(train=s.train, test=s.test), fs, fs.images[3])
    assert set(excluded) == set(s.duplicates) == {6, 7, 8}
    assert excluded[6] == "copies training frame f0.png"
