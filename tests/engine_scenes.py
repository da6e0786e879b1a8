"""Scenes of trained runs for the Spine and Godot writers' tests: the rest pose, the network on a
few frames and a wave, with a draw order that changes (``scenes["step"]``) and one that does not
(``scenes["linear"]``), on each run of :data:`RUNS` (session fixtures of ``conftest.py``)."""

import numpy as np
import pytest

from neuralpuppet.apps.engines.scene import scene_from_model

#: the trained runs the scene tests run on: the procedural character and tiny runs of gbot and brawler
RUNS = ["tiny_run", "gbot_run", "brawler_run"]


@pytest.fixture(scope="module", params=RUNS)
def run_model(request):
    """(run fixture dict, its deformation model) for each run in RUNS."""
    from neuralpuppet.deform.stage import load_deformation_model

    run = request.getfixturevalue(request.param)
    return run, load_deformation_model(run["dir"])


def run_keys(run, model, frames: int = 3) -> np.ndarray:
    """(frames + 2, V, 2) normalised keys: rest, the network on the first frames, rest + a wave."""
    import torch

    from neuralpuppet.data.frames import load_frames, to_tensor

    fs = load_frames(run["frames"], canvas_size=model.canvas_size, transform=model.transform, max_frames=frames)
    with torch.no_grad():
        net = model.network(to_tensor(fs)[0]).double().numpy()
    rest = model.rest_pose(1).double().numpy()
    wave = rest + 0.02 * np.sin(np.arange(rest.shape[1]))[None, :, None]
    return np.concatenate([rest, net, wave])


def orders(P: int, K: int) -> np.ndarray:
    """(K, P): rest, front part sent to the back, reversed, reversed again (no change), rest."""
    base = list(range(P))
    seq = [base, [P - 1] + base[:-1], base[::-1], base[::-1], base]
    return np.asarray([seq[min(k, len(seq) - 1)] for k in range(K)], np.int64)


@pytest.fixture(scope="module")
def scenes(run_model):
    """{"step": a scene whose draw order changes, "linear": one whose order never changes}."""
    run, model = run_model
    keys = run_keys(run, model)
    K, P = len(keys), len(model.puppet.part_names)
    names = [f"key_{k}" for k in range(K)]
    return {"step": scene_from_model(model, keys, fps=12, interpolation="step", key_names=names,
                                     draw_order=orders(P, K)),
            "linear": scene_from_model(model, keys, fps=10, interpolation="linear", key_names=names)}
