"""End-to-end training of the deformation network on a tiny procedural character."""


import numpy as np
import pytest
import torch

from neuralpuppet.data.frames import to_tensor
from neuralpuppet.data.synth import SynthConfig, synth_frameset, synthesize
from neuralpuppet.deform.fit import fit_frames
from neuralpuppet.deform.losses import LossWeights
from neuralpuppet.deform.model import DeformConfig
from neuralpuppet.deform.stage import load_deformation_model
from neuralpuppet.deform.train import TrainConfig, train_deformation
from neuralpuppet.errors import CheckpointError, InputError, TrainingError
from neuralpuppet.eval.template import gt_vertices
from neuralpuppet.puppet.build import BuildSettings

S = 32


@pytest.fixture(scope="module")
def character():
    char = synthesize(SynthConfig(frames=16, size=S, seed=3))
    puppet = char.build_puppet(BuildSettings(target_edge_px=4.0))
    return char, puppet, synth_frameset(char)


def small_model():
    return DeformConfig(canvas_size=S, latent_dim=16, encoder_base_channels=8, decoder_hidden=(64,))


def vertex_error(model, char, puppet, frames):
    x, m = to_tensor(frames)
    v = fit_frames(model, x, m, fit_mode="none").vertices.numpy() * S
    truth = gt_vertices(puppet.vertices, puppet.vertex_part, char.affines)
    return float(np.linalg.norm(v - truth, axis=-1).mean())


def test_tiny_training_lowers_loss_and_vertex_error(character, tmp_path):
    char, puppet, frames = character
    tc = TrainConfig(steps=60, batch_size=8, lr=3e-3, warmup_steps=5, preview_every=60, checkpoint_every=60, seed=1)
    res = train_deformation(puppet, frames, tmp_path / "run", small_model(), tc,
                            LossWeights(coarse_fraction=0.3), progress=False)
    model = res.model
    rest = model.rest_pose(len(frames))
    x, m = to_tensor(frames)
    with torch.no_grad():
        rest_loss = model.loss(rest, x, m).rec.item()
        fit = fit_frames(model, x, m, fit_mode="none")  # the network itself
        fit_loss = model.loss(fit.vertices, x, m).rec.item()
    truth = gt_vertices(puppet.vertices, puppet.vertex_part, char.affines)
    rest_err = np.linalg.norm(rest.numpy() * S - truth, axis=-1).mean()
    fit_err = np.linalg.norm(fit.vertices.numpy() * S - truth, axis=-1).mean()
    assert fit_loss < 0.8 * rest_loss, (fit_loss, rest_loss)
    assert fit_err < 0.85 * rest_err, (fit_err, rest_err)
    # the run folder holds what later commands need, and pictures
    for name in ("config.json", "manifest.json", "checkpoint.pt", "losses.png", "preview_latest.png", "puppet/puppet.json",
                 "pose_augment.png"):
        assert (tmp_path / "run" / name).exists(), name
    loaded = load_deformation_model(tmp_path / "run")
    with torch.no_grad():
        np.testing.assert_allclose(loaded.network(x).numpy(), model.network(x).numpy(), atol=1e-6)
    # test-time refinement of z starts from the prediction and lowers the loss further
    refined = fit_frames(model, x, m, fit_steps=10, fit_mode="z")
    with torch.no_grad():
        assert model.loss(refined.vertices, x, m).total.item() < model.loss(fit.vertices, x, m).total.item()


def test_resume_after_kill_matches_uninterrupted_run(character, tmp_path):
    char, puppet, frames = character
    tc = TrainConfig(steps=8, batch_size=4, preview_every=100, checkpoint_every=2, seed=5, search_min_steps=1)
    full = train_deformation(puppet, frames, tmp_path / "a", small_model(), tc, progress=False)
    train_deformation(puppet, frames, tmp_path / "b", small_model(), tc, progress=False, stop_after=3)
    ckpt = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)
    assert ckpt["step"] == 3
    resumed = train_deformation(puppet, frames, tmp_path / "b", small_model(), tc, progress=False, resume=True)
    assert resumed.steps == 8
    for (k, a), (_, b) in zip(full.model.network.state_dict().items(), resumed.model.network.state_dict().items()):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=k)
    assert [h["total"] for h in full.history] == [h["total"] for h in resumed.history]
    # the limb search ran at 30 / 50 / 70 % (steps 2, 4, 6) in both, and its pseudo-targets,
    # found before the kill at step 3, came back from the checkpoint
    assert [h["search_step"] for h in full.history if "search_step" in h] == [2, 4, 6]
    assert [h["search_step"] for h in resumed.history if "search_step" in h] == [2, 4, 6]
    assert ckpt["pseudo_targets"].shape == (len(ckpt["pseudo_active"]), puppet.num_vertices, 2)
    # pose augmentation (on by default) drew its random poses from the checkpointed generator
    assert all(h["pose"] > 0 for h in full.history)


def test_bad_runs_give_clear_errors(character, tmp_path):
    char, puppet, frames = character
    tc = TrainConfig(steps=2, batch_size=4, preview_every=100, checkpoint_every=1)
    train_deformation(puppet, frames, tmp_path / "run", small_model(), tc, progress=False)
    with pytest.raises(TrainingError, match="exists"):
        train_deformation(puppet, frames, tmp_path / "run", small_model(), tc, progress=False)
    other = char.build_puppet(BuildSettings(target_edge_px=6.0))
    with pytest.raises(CheckpointError, match="another puppet"):
        train_deformation(other, frames, tmp_path / "run", small_model(), tc, progress=False, resume=True)
    with pytest.raises(InputError, match="size"):
        train_deformation(puppet, frames, tmp_path / "r2", DeformConfig(canvas_size=64), tc, progress=False)


def test_nan_loss_stops_with_step_and_last_good_checkpoint(character, tmp_path, monkeypatch):
    char, puppet, frames = character
    import neuralpuppet.deform.stage as stage_mod  # DeformationModel.loss calls it there

    real = stage_mod.deformation_loss
    calls = {"n": 0}

    def poisoned(*args, **kwargs):  # the 4th batch's loss turns NaN, as a diverging run would
        calls["n"] += 1
        terms = real(*args, **kwargs)
        if calls["n"] == 4:
            terms.total = terms.total * float("nan")
        return terms

    monkeypatch.setattr(stage_mod, "deformation_loss", poisoned)
    tc = TrainConfig(steps=10, batch_size=4, preview_every=100, checkpoint_every=2, search_at=(),
                     release_at=None)  # training loss calls only
    with pytest.raises(TrainingError, match=r"at step 4 .*last good checkpoint: .*checkpoint.pt"):
        train_deformation(puppet, frames, tmp_path / "run", small_model(), tc, progress=False)
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert state["step"] == 2  # the last good one stays; nothing was written for the NaN step
    assert all(torch.isfinite(t).all() for t in state["network"].values() if t.is_floating_point())


def test_live_previews_by_time_do_not_change_the_run(character, tmp_path):
    """preview_seconds (serve's training page) writes previews and RUN/progress.json as it goes;
    previews read the network in eval mode and draw no random numbers, so the run is the same."""
    import json

    from neuralpuppet.utils.run_folder import PROGRESS

    char, puppet, frames = character
    base = dict(steps=6, batch_size=4, preview_every=100, checkpoint_every=100, seed=2, search_at=())
    plain = train_deformation(puppet, frames, tmp_path / "a", small_model(), TrainConfig(**base), progress=False)
    live = train_deformation(puppet, frames, tmp_path / "b", small_model(),
                             TrainConfig(**base, preview_seconds=1e-6), progress=False)
    assert [h["total"] for h in plain.history] == [h["total"] for h in live.history]
    doc = json.loads((tmp_path / "b" / PROGRESS).read_text())
    assert doc["state"] == "done" and doc["step"] == doc["steps"] == 6 and doc["stage"] == "deform"
    assert [r[0] for r in doc["losses"]] == [1, 2, 3, 4, 5, 6]
    assert doc["losses"][-1][1] == pytest.approx(live.history[-1]["total"], rel=1e-5)
    assert (tmp_path / "b" / "preview_latest.png").is_file()
    with pytest.raises(InputError, match="preview-seconds"):
        TrainConfig(preview_seconds=0)
