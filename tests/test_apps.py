"""Applications (issue 8): in-betweening, exports, constrained deformation, correspondence, high-res, CLI."""

import json

import numpy as np
import pytest
import torch

from neuralpuppet.apps import export
from neuralpuppet.apps.constrain import (constrained_deformation, control_positions, deform_energy, locate_controls,
                                         vertex_space_deformation)
from neuralpuppet.apps.correspond import correspond_frames
from neuralpuppet.apps.highres import render_high_res
from neuralpuppet.apps.inbetween import inbetween, interpolate_latents, sequence_rgba
from neuralpuppet.cli import main
from neuralpuppet.data.frames import load_frames, to_tensor
from neuralpuppet.deform.fit import fit_frames
from neuralpuppet.errors import InputError
from neuralpuppet.pipeline import Pipeline

S = 32


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def run(tiny_run):
    """The shared tiny trained run (tests/conftest.py), with its pipeline and frames loaded."""
    pipe = Pipeline(tiny_run["dir"])
    frames = load_frames(tiny_run["frames"], canvas_size=S)
    x, _ = to_tensor(frames)
    return {"dir": tiny_run["dir"], "pipe": pipe, "model": pipe.model, "x": x, "frames": tiny_run["frames"],
            "root": tiny_run["root"]}


def _inside_point(model, vertices, part=None):
    """A point inside a face of the top-most part (canvas px) and that face: the centroid of its
    largest triangle in this pose, so that a slightly different pose (another fit of the same
    frame) still has the point inside the drawing."""
    faces = model.puppet.faces
    fp = model.puppet.face_part
    k = int(fp.max()) if part is None else part
    v = vertices.reshape(-1, 2).detach().numpy()
    cand = np.nonzero(fp == k)[0]
    a, b, c = (v[faces[cand][:, i]] for i in range(3))
    area = np.abs((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))
    f = int(cand[np.argmax(area)])
    return (vertices.reshape(-1, 2)[faces[f]].mean(0) * model.canvas_size).detach().numpy(), f


# ---- in-betweening -------------------------------------------------------------------------
def test_interpolate_latents_endpoints_and_uniform_spacing():
    z = torch.tensor([[0.0, 0.0], [3.0, 6.0], [3.0, 0.0]])
    out = interpolate_latents(z, steps=2)
    assert out.shape == (7, 2)
    torch.testing.assert_close(out[[0, 3, 6]], z)
    d = out[1:] - out[:-1]
    torch.testing.assert_close(d[:3], torch.tensor([[1.0, 2.0]]).expand(3, 2))
    torch.testing.assert_close(d[3:], torch.tensor([[0.0, -2.0]]).expand(3, 2))
    assert interpolate_latents(z[:2], 0).shape == (2, 2)
    with pytest.raises(InputError, match="2 keyframes"):
        interpolate_latents(z[:1], 3)


def test_inbetween_ends_are_the_keyframe_fits_and_nearest_neighbours(run):
    model, x = run["model"], run["x"]
    keys = x[[0, 5]]
    train = torch.arange(0, 16, 2)
    res = inbetween(run["pipe"], keys, steps=3, train_images=x[train], train_indices=train)
    assert res.vertices.shape[0] == 5 and res.generated is None
    fit = fit_frames(model, keys)
    torch.testing.assert_close(res.vertices[[0, -1]], fit.vertices, atol=1e-5, rtol=0)
    # in between: the latents' decoding plus the keyframes' residuals, blended linearly
    with torch.no_grad():
        r = fit.vertices - model.network.decode(fit.z)
        mid = model.network.decode(0.5 * (fit.z[:1] + fit.z[1:]))[0] + 0.5 * (r[0] + r[1])
    torch.testing.assert_close(inbetween(run["pipe"], keys, steps=1).vertices[1], mid, atol=1e-5, rtol=0)
    # with the network alone (the paper) the ends are D(E(x)) exactly
    from neuralpuppet.deform.fit_settings import FitSettings

    net = inbetween(run["pipe"], keys, steps=3, fit=FitSettings("none", 0))
    torch.testing.assert_close(net.vertices[[0, -1]], fit_frames(model, keys, fit_mode="none").vertices, atol=1e-5, rtol=0)
    assert res.key_index.tolist() == [0, -1, -1, -1, 1]
    assert set(res.nearest_train_index.tolist()) <= set(train.tolist())
    # the distance is the true minimum over the candidates
    d = (res.rendered[2:3].flatten(1) - x[train].flatten(1)).norm(dim=1)
    assert float(res.nearest_distance[2]) == pytest.approx(float(d.min()), rel=1e-4)
    rgba = sequence_rgba(model, res, size=48)
    assert rgba.shape == (5, 48, 48, 4) and rgba[..., 3].max() == 255 and rgba[..., 3].min() == 0


# ---- exports -------------------------------------------------------------------------------
@pytest.fixture
def clip():
    rng = np.random.default_rng(0)
    f = rng.integers(0, 256, (4, 15, 17, 4), dtype=np.uint8)
    f[:, :3, :, 3] = 0  # a transparent band
    return f


def test_png_sequence_keeps_alpha(tmp_path, clip):
    from PIL import Image

    paths = export.write_png_sequence(tmp_path / "seq", clip)
    assert [p.name for p in paths] == [f"frame_{i:04d}.png" for i in range(4)]
    im = Image.open(paths[1])
    assert im.mode == "RGBA"
    np.testing.assert_array_equal(np.asarray(im), clip[1])


def test_gif_frame_count_and_loops(tmp_path, clip):
    import imageio.v3 as iio

    export.write_gif(tmp_path / "a.gif", clip, fps=10, loop="repeat")
    export.write_gif(tmp_path / "b.gif", clip, fps=10, loop="pingpong")
    assert iio.imread(tmp_path / "a.gif", index=None).shape[0] == 4
    assert iio.imread(tmp_path / "b.gif", index=None).shape[0] == 6  # 0 1 2 3 2 1
    with pytest.raises(InputError, match="loop"):
        export.write_gif(tmp_path / "c.gif", clip, loop="bounce")


def test_sprite_sheet_layout_and_json(tmp_path, clip):
    from PIL import Image

    png, js = export.write_sprite_sheet(tmp_path / "s.png", clip, columns=3, fps=8)
    sheet = np.asarray(Image.open(png))
    assert sheet.shape == (2 * 15, 3 * 17, 4)
    doc = json.loads(js.read_text())
    assert doc["meta"]["cell"] == {"w": 17, "h": 15} and doc["meta"]["count"] == 4
    assert doc["meta"]["columns"] == 3 and doc["meta"]["rows"] == 2 and doc["meta"]["fps"] == 8
    fr = doc["frames"][3]["frame"]
    assert (fr["x"], fr["y"]) == (0, 15)
    np.testing.assert_array_equal(sheet[fr["y"]:fr["y"] + 15, fr["x"]:fr["x"] + 17], clip[3])


def test_mp4_reads_back(tmp_path, clip):
    if not export.ffmpeg_available():
        pytest.skip("ffmpeg not available")
    import imageio.v3 as iio

    export.write_mp4(tmp_path / "a.mp4", clip, fps=12)
    back = iio.imread(tmp_path / "a.mp4")
    assert back.shape == (4, 16, 18, 3)  # padded to even sizes for yuv420p


# ---- constrained deformation -------------------------------------------------------------
def test_locate_controls_inside_and_outside(run):
    model = run["model"]
    with torch.no_grad():
        v = model.network(run["x"][:1])[0]
    p, f = _inside_point(model, v)
    c = locate_controls(model, v, p[None])
    assert int(c.face[0]) == f
    torch.testing.assert_close(c.bary.sum(1), torch.ones(1))
    torch.testing.assert_close(control_positions(model.renderer.faces, c, v[None])[0, 0] * S,
                               torch.as_tensor(p, dtype=torch.float32), atol=1e-4, rtol=0)
    with pytest.raises(InputError, match="control point 2 .*outside the character"):
        locate_controls(model, v, np.array([p, [0.5, 0.5]]))


def _fit_and_drag(model, x, shifts_px, parts):
    with torch.no_grad():
        z0 = model.network.encode(x)
        v0 = model.network.decode(z0)
    pts = np.array([_inside_point(model, v0, part)[0] for part in parts])
    c = locate_controls(model, v0[0], pts)
    target = torch.as_tensor((pts + np.asarray(shifts_px, float)) / S, dtype=torch.float32)
    start = (control_positions(model.renderer.faces, c, v0)[0] - target).norm(dim=-1) * S
    return z0, v0, c, target, start


def test_constrained_deformation_moves_every_point_half_way_and_vertex_space_meets_it(run):
    model = run["model"]
    top = int(model.puppet.face_part.max())
    # two parts (the top-most and the back-most), dragged apart from each other
    z0, v0, c, target, start = _fit_and_drag(model, run["x"][:1], [[3.0, -2.0], [-2.0, 2.0]], [top, 0])
    ours = constrained_deformation(model, z0, c, target)  # the paper's alphas 25, 50; Gauss-Newton
    assert bool((ours.distance_px <= 0.5 * start).all()), (ours.distance_px, start)
    assert ours.z.shape == z0.shape and ours.vertices.shape == v0.shape
    e0 = deform_energy(model, v0, c, target)["total"].item()
    assert ours.energy["total"] < e0
    adam = constrained_deformation(model, z0, c, target, optimizer="adam", steps=20)
    assert adam.energy["total"] <= e0 + 1e-6
    flat = vertex_space_deformation(model, v0, c, target)
    assert bool((flat.distance_px < 1.0).all())
    assert flat.energy["total"] < e0
    with pytest.raises(InputError, match="targets"):
        constrained_deformation(model, z0, c, torch.zeros(3, 2))
    with pytest.raises(InputError, match="optimizer"):
        constrained_deformation(model, z0, c, target, optimizer="newton")


def test_eq8_quadratic_form_equals_deform_energy(run):
    # the Gauss-Newton and local-global solvers minimise _Eq8; it must be Eq. 8 itself
    from neuralpuppet.apps.constrain import _Eq8, arap_terms
    from neuralpuppet.deform.losses import nmr_coordinates

    model = run["model"]
    z0, v0, c, target, _ = _fit_and_drag(model, run["x"][:1], [[3.0, -2.0]], [int(model.puppet.face_part.max())])
    g = torch.Generator().manual_seed(0)
    for rest in ("rest", "start"):
        arap = arap_terms(model, rest, v0)
        eq = _Eq8(model, c, target, arap, 25.0, 50.0)
        for scale in (0.0, 0.01, 0.05):
            v = v0 + scale * torch.randn(v0.shape, generator=g)
            want = deform_energy(model, v.double(), c, target.double(),
                                 arap=arap.to("cpu", torch.float64))["total"].item()
            got, _ = eq.energy(nmr_coordinates(v[0].double()))
            assert got == pytest.approx(want, rel=1e-6, abs=1e-9)


def test_decoder_jacobian_matches_autodiff():
    from neuralpuppet.deform.model import DeformConfig, Decoder

    rng = np.random.default_rng(0)
    rest = rng.uniform(0.2, 0.8, (30, 2))
    part = np.repeat(np.arange(3), 10)
    for rigid in (True, False):
        dec = Decoder(DeformConfig(latent_dim=8, decoder_hidden=(16, 12), part_rigid=rigid), rest, part, 3).double()
        torch.manual_seed(0)
        for prm in dec.parameters():  # the last layers start at zero: give them values
            prm.data.normal_(0, 0.3)
        z = torch.randn(8, dtype=torch.float64)
        want = torch.func.jacfwd(lambda zz: dec(zz[None])[0])(z)
        torch.testing.assert_close(dec.jacobian(z), want)


# ---- correspondence / high-res -------------------------------------------------------------
def test_correspondence_of_identical_frames_is_identity(run):
    model, x = run["model"], run["x"]
    with torch.no_grad():
        v = model.network(x[:1])[0]
    p, _ = _inside_point(model, v)
    pts = np.array([p, [0.5, 0.5]])
    from neuralpuppet.deform.fit_settings import FitSettings

    pb, inside = correspond_frames(model, x[0], x[0], pts, fit=FitSettings("none", 0))  # p is on this fit
    assert inside.tolist() == [True, False]
    np.testing.assert_allclose(pb[0], p, atol=1e-4)
    assert np.isnan(pb[1]).all()


def test_high_res_render_matches_canvas_render(run):
    model = run["model"]
    with torch.no_grad():
        v = model.network(run["x"][:1])
    big = render_high_res(model, v, 128)
    small = render_high_res(model, v, S)
    assert big.shape == (1, 128, 128, 4)
    cov_big = (big[0, ..., 3] > 127).mean()
    cov_small = (small[0, ..., 3] > 127).mean()
    assert abs(cov_big - cov_small) < 0.05
    with pytest.raises(InputError, match="size"):
        render_high_res(model, v, 4096)


# ---- command line --------------------------------------------------------------------------
def _err_lines(capsys):
    return [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]


def test_cli_inbetween(run, tmp_path, capsys):
    f = run["frames"]
    out = tmp_path / "ib"
    rc = main(["inbetween", str(run["dir"]), str(f / "frame_0000.png"), str(f / "frame_0007.png"), "--steps", "2",
               "--out", str(out), "--format", "png,gif,sheet", "--size", "48"])
    assert rc == 0
    assert len(list((out / "frames").glob("*.png"))) == 4
    for name in ("inbetween.gif", "sprites.png", "sprites.json", "contact.png", "inbetween.json"):
        assert (out / name).exists(), name
    doc = json.loads((out / "inbetween.json").read_text())
    assert len(doc["frames"]) == 4 and "nearest_train_name" in doc["frames"][1]
    capsys.readouterr()
    assert main(["inbetween", str(run["dir"]), str(f / "frame_0000.png"), str(f / "frame_0001.png"),
                 "--out", str(out), "--format", "avi"]) == 2
    assert len(_err_lines(capsys)) == 1


def test_cli_deform(run, tmp_path, capsys):
    model = run["model"]
    img = run["frames"] / "frame_0000.png"
    from neuralpuppet.apps.images import load_run_image

    ri = load_run_image(model, img)
    # deform places its controls on the default fit (as `fit` draws it), so the point is taken there
    v = fit_frames(model, ri.image, ri.mask).vertices[0]
    p, _ = _inside_point(model, v)
    q = ri.to_original(p[None])[0]
    out = tmp_path / "df"
    rc = main(["deform", str(run["dir"]), str(img), "--drag", f"{q[0]:.3f},{q[1]:.3f}:{q[0] + 2:.3f},{q[1]:.3f}",
               "--out", str(out), "--steps", "10"])
    assert rc == 0
    for name in ("result.png", "vertex_space.png", "compare.png", "deform.json"):
        assert (out / name).exists(), name
    doc = json.loads((out / "deform.json").read_text())
    assert doc["vertex_space"]["mean_distance_canvas_px"] < 1.0
    capsys.readouterr()
    for i, bad in enumerate(("1,2:3", "1,2", "999,999:1,1", "0.2,0.2:1,1")):
        assert main(["deform", str(run["dir"]), str(img), "--drag", bad, "--out", str(tmp_path / f"bad{i}")]) == 2, bad
        err = _err_lines(capsys)
        assert len(err) == 1 and "exists" not in err[0], (bad, err)  # the drag's own error
    assert main(["deform", str(tmp_path), str(img), "--drag", "1,1:2,2", "--out", str(tmp_path / "bad_run")]) == 2
    assert "not a training run" in _err_lines(capsys)[0]
    assert main(["deform", str(run["dir"]), str(img), "--drag", "1,1:2,2", "--out", str(out)]) == 2
    assert "exists (use --force" in _err_lines(capsys)[0]


def test_cli_correspond_and_render(run, tmp_path, capsys):
    model = run["model"]
    f = run["frames"]
    from neuralpuppet.apps.images import load_run_image

    ri = load_run_image(model, f / "frame_0000.png")
    v = fit_frames(model, ri.image, ri.mask).vertices[0]  # the default fit, as the command fits
    p, _ = _inside_point(model, v)
    q = ri.to_original(p[None])[0]
    capsys.readouterr()
    rc = main(["correspond", str(run["dir"]), str(f / "frame_0000.png"), str(f / "frame_0000.png"),
               "--points", f"{q[0]:.4f},{q[1]:.4f}", "0.2,0.2", "--out", str(tmp_path / "co"), "--json"])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert [r["inside"] for r in doc["points"]] == [True, False]
    np.testing.assert_allclose(doc["points"][0]["b_image_px"], q, atol=1e-2)
    assert (tmp_path / "co" / "correspond.png").exists()
    assert main(["correspond", str(run["dir"]), str(f / "frame_0000.png"), str(f / "frame_0001.png"),
                 "--points", "x,1", "--out", str(tmp_path / "co")]) == 2
    assert len(_err_lines(capsys)) == 1
    rc = main(["render", str(run["dir"]), str(f / "frame_0000.png"), "--size", "64", "--out", str(tmp_path / "hr")])
    assert rc == 0
    from PIL import Image

    pngs = list((tmp_path / "hr").glob("*.png"))
    assert len(pngs) == 1 and Image.open(pngs[0]).size == (64, 64) and Image.open(pngs[0]).mode == "RGBA"
    capsys.readouterr()
    assert main(["render", str(run["dir"]), str(f / "frame_0000.png"), "--size", "4096", "--out", str(tmp_path / "hr")]) == 2
    assert len(_err_lines(capsys)) == 1


def test_the_latent_nearest_to_a_fit(run):
    """project_to_latent recovers a pose the decoder can make, from another latent."""
    from neuralpuppet.deform.fit import project_to_latent

    model = run["model"]
    with torch.no_grad():
        z = model.network.encode(run["x"][[1, 7]])
        target = model.network.decode(z)
        start = torch.zeros_like(z)
        before = (model.network.decode(start) - target).norm(dim=-1).mean()
    found = project_to_latent(model, target, start, steps=200)
    with torch.no_grad():
        after = (model.network.decode(found) - target).norm(dim=-1).mean()
    assert float(after) < 0.2 * float(before) and float(after) * model.canvas_size < 0.5


def test_eq7_and_eq9_against_a_hand_written_loop(run):
    """user_loss is Eq. 7 summed point by point; optimizer="gd" is Eq. 9 step by step."""
    from neuralpuppet.apps.constrain import USER_UNIT, user_loss

    model = run["model"]
    z0 = model.network.encode(run["x"][:1]).detach()
    with torch.no_grad():
        v = model.network.decode(z0)
    p, _ = _inside_point(model, v)
    controls = locate_controls(model, v[0], [p])
    targets = torch.tensor([[p[0] + 3.0, p[1] - 2.0]]) / model.canvas_size
    pos = torch.tensor([[[0.1, 0.2], [0.5, 0.4]]])
    trg = torch.tensor([[0.15, 0.1], [0.5, 0.5]])
    hand = sum(((pos[0, i, k] - trg[i, k]) * USER_UNIT) ** 2 for i in range(2) for k in range(2))
    torch.testing.assert_close(user_loss(pos, trg), hand.reshape(1))
    eta, steps = 3e-4, 3
    z = z0.clone()
    for _ in range(steps):  # z <- z - eta * grad_z L_deform, by autograd of Eq. 8
        z.requires_grad_(True)
        e = deform_energy(model, model.network.decode(z), controls, targets)["total"].sum()
        (g,) = torch.autograd.grad(e, z)
        z = (z - eta * g).detach()
    r = constrained_deformation(model, z0, controls, targets, optimizer="gd", lr=eta, steps=steps, tolerance_px=0.0,
                                min_improvement=0.0)
    assert r.iterations == steps
    torch.testing.assert_close(r.z, z, rtol=1e-5, atol=1e-6)
