"""Shared fixtures: one tiny trained run (32 px procedural character, 40 steps) for every
test module that needs a run folder on disk; it is trained once per test session and must
be treated as read-only."""


import numpy as np
import pytest
import torch

from neuralpuppet.data.frames import load_frames
from neuralpuppet.data.synth import SynthConfig, synthesize, write_character
from neuralpuppet.deform.model import DeformConfig
from neuralpuppet.deform.train import TrainConfig, train_deformation
from neuralpuppet.puppet.build import BuildSettings

TINY_SIZE = 32


@pytest.fixture(scope="module")
def one_thread():
    """Run a module's tests on one torch thread (steadier on a shared 2-core machine), then restore."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """{"dir": run folder, "frames": frames folder, "root": parent folder}; the manifest
    points at the frames on disk, so commands that reload them work."""
    root = tmp_path_factory.mktemp("tiny_run")
    char = synthesize(SynthConfig(frames=16, size=TINY_SIZE, seed=3))
    folder = write_character(char, root / "char")
    puppet = char.build_puppet(BuildSettings(target_edge_px=4.0))
    frames = load_frames(folder / "frames", canvas_size=TINY_SIZE)
    mc = DeformConfig(canvas_size=TINY_SIZE, latent_dim=16, encoder_base_channels=8, decoder_hidden=(64,))
    # every joint kept: 40 steps are too few for the frames to review them (test_deform_joints does)
    tc = TrainConfig(steps=40, batch_size=8, lr=3e-3, warmup_steps=5, preview_every=40, checkpoint_every=40, seed=1,
                     release_at=None)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        train_deformation(puppet, frames, root / "run", mc, tc, frames_source=str(folder / "frames"),
                          frames_load={"canvas_size": TINY_SIZE}, progress=False)
    finally:
        torch.set_num_threads(threads)
    return {"dir": root / "run", "frames": folder / "frames", "root": root}


@pytest.fixture(scope="module")
def tiny_model(tiny_run):
    """The deformation model of ``tiny_run``, loaded once per module."""
    from neuralpuppet.deform.stage import load_deformation_model

    return load_deformation_model(tiny_run["dir"])


@pytest.fixture(scope="module")
def free_hand_model():
    """An untrained deformation model of a 64 px puppet: a body, an arm hinged to it and a hand
    that floats free (no overlap, so no joint), in flat colours."""
    import warnings

    from neuralpuppet.data.frames import CanvasTransform
    from neuralpuppet.deform.losses import LossWeights
    from neuralpuppet.deform.model import DeformConfig
    from neuralpuppet.deform.stage import build_model
    from neuralpuppet.puppet.build import BuildSettings, build_puppet_from_masks

    S = 64
    ref = np.zeros((S, S, 4), np.uint8)
    masks = {}
    for name, (y0, y1, x0, x1), colour in (("body", (14, 44, 18, 36), (200, 60, 60)),
                                           ("arm", (20, 26, 34, 50), (60, 160, 60)),
                                           ("hand", (30, 38, 50, 58), (60, 60, 200))):
        m = np.zeros((S, S), bool)
        m[y0:y1, x0:x1] = True
        ref[m] = (*colour, 255)
        masks[name] = m
    ref[20:24, 22:26, :3] = 255  # some texture inside the body
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        puppet = build_puppet_from_masks(ref, list(masks.items()), BuildSettings(target_edge_px=4.0))
    model = build_model(puppet, CanvasTransform(1.0, (0.0, 0.0), S), (S, S),
                        DeformConfig(canvas_size=S, latent_dim=8, encoder_base_channels=8, decoder_hidden=(32,)),
                        LossWeights(pyramid_levels=0))
    return model


SHARED = __import__("pathlib").Path(__file__).resolve().parents[2] / "shared" / "datasets"


def _real_run(root, dataset: str, pattern: str, steps: int = 12):
    """A tiny run of a shared character, made with the command line as a user would: the puppet
    from ``rest_000`` and its label map (64 px canvas), a few deformation steps on the frames
    matching ``pattern``. The fits are poor; what uses it needs real
    puppets (layers, joints, atlas), not good poses."""
    import json
    import shutil

    from neuralpuppet.cli import main

    src = SHARED / dataset
    if not src.is_dir():
        pytest.skip(f"{src}: the shared datasets are not beside the repository")
    frames = root / "frames"
    frames.mkdir(parents=True)
    for f in sorted(src.glob(f"frames/{pattern}")):
        shutil.copy(f, frames / f.name)
    gt = json.loads((src / "ground_truth.json").read_text())
    order = ",".join(p["name"] for p in sorted(gt["parts"], key=lambda p: int(p["label"])))
    assert main(["puppet", "build", "--image", str(src / "frames" / "rest_000.png"), "--parts",
                 str(src / "masks" / "rest_000.png"), "--order", order, "--canvas-size", "64",
                 "--out", str(root / "puppet")]) == 0
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        assert main(["train", "--puppet", str(root / "puppet"), "--frames", str(frames), "--out", str(root / "run"),
                     "--size", "64", "--steps", str(steps), "--batch-size", "4", "--search-at", "none",
                     "--pose-augment", "0", "--keep-joints", "--preview-every", str(steps), "--quiet"]) == 0
    finally:
        torch.set_num_threads(threads)
    return {"dir": root / "run", "frames": frames, "root": root, "puppet": root / "puppet"}


@pytest.fixture(scope="session")
def gbot_run(tmp_path_factory):
    """A tiny run of gbot (``run_*`` frames), see :func:`_real_run`."""
    return _real_run(tmp_path_factory.mktemp("gbot_run"), "gbot", "run_*")


@pytest.fixture(scope="session")
def brawler_run(tmp_path_factory):
    """A tiny run of brawler (``dance_*`` frames: its whole-body turns), see :func:`_real_run`."""
    return _real_run(tmp_path_factory.mktemp("brawler_run"), "brawler", "dance_*")
