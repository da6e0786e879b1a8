"""Memory bombs and silently accepted bad input (issue 34, items 8 and 11).

Every case here failed on the main of that issue: a bomb decoded or read in full (its
measured peak far over the bound stated here), or a malformed file loaded without a word.
Bombs are built so that the new code refuses them from their headers; none is ever inflated
here to its full size. Peaks are Python allocations measured with tracemalloc (numpy reports
its buffers to it).
"""

from __future__ import annotations

import json
import struct
import subprocess
import tracemalloc
import warnings
import zipfile
import zlib

import numpy as np
import pytest
from PIL import Image

from neuralpuppet.data import readers
from neuralpuppet.data.frames import FrameWarning, load_frames
from neuralpuppet.data.split import DUPLICATE_RMS, duplicate_groups, matching_frames, split_frames
from neuralpuppet.data.truth import load_truth
from neuralpuppet.errors import InputError, NeuralPuppetError, PuppetError
from neuralpuppet.puppet.model import Puppet, load_puppet, save_puppet
from neuralpuppet.puppet.sources import read_ora, write_ora

MB = 2 ** 20


def _peak(fn, *args, **kwargs):
    """(result or the exception raised, peak bytes traced while ``fn`` ran)."""
    tracemalloc.start()
    try:
        try:
            out = fn(*args, **kwargs)
        except Exception as exc:  # noqa: BLE001 - returned, the test checks its type
            out = exc
        return out, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def _one_line(exc: BaseException) -> str:
    text = str(exc)
    assert text and "\n" not in text, f"not one line: {text!r}"
    return text


# =============================================================================== item 8: bombs
# ---------------------------------------------------------------------------------- sprite sheet
def _noise_sheet(path, side: int) -> None:
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 256, (side, side, 3), dtype=np.uint8)).save(path)


def test_sheet_of_tiny_cells_is_refused_before_decoding(tmp_path):
    """A 197 KB noise PNG cut into 2 x 2 cells: 16 384 frames (then an N x N duplicate matrix:
    8.8 GB). Refused from the PNG header and the grid, under 2 MB."""
    sheet = tmp_path / "noise.png"
    _noise_sheet(sheet, 256)
    assert sheet.stat().st_size < 256 * 1024
    out, peak = _peak(load_frames, sheet, canvas_size=8, sheet_grid="cell:2")
    assert isinstance(out, InputError), out
    msg = _one_line(out)
    assert str(sheet) in msg and "16384 frames" in msg and f"{readers.MAX_FRAMES} frames" in msg
    assert peak < 2 * MB, peak


def test_sheet_under_the_frame_limit_still_loads(tmp_path):
    sheet = tmp_path / "noise.png"
    _noise_sheet(sheet, 64)
    fs = load_frames(sheet, canvas_size=8, sheet_grid="cell:2", max_frames=50)
    assert len(fs) == 50


def test_folder_over_the_frame_limit_is_refused_from_headers(tmp_path, monkeypatch):
    monkeypatch.setattr(readers, "MAX_FRAMES", 5)
    for i in range(8):
        Image.fromarray(np.full((6, 6, 3), 30 * i, np.uint8)).save(tmp_path / f"f{i}.png")
    with pytest.raises(InputError, match=r"8 frames, more than the 5 frames") as exc:
        load_frames(tmp_path, canvas_size=8)
    _one_line(exc.value)
    assert len(load_frames(tmp_path, canvas_size=8, max_frames=5)) == 5  # the frames read are what counts


def test_folder_over_the_pixel_budget_is_refused_from_headers(tmp_path, monkeypatch):
    monkeypatch.setattr(readers, "MAX_SOURCE_PIXELS", 3 * 40 * 40)
    for i in range(4):
        Image.fromarray(np.full((40, 40, 3), 50 * i, np.uint8)).save(tmp_path / f"f{i}.png")
    with pytest.raises(InputError, match=r"4 frames decode to .* megapixels") as exc:
        load_frames(tmp_path, canvas_size=8)
    assert str(tmp_path) in _one_line(exc.value)


# ----------------------------------------------------------------------------------------- video
@pytest.fixture(scope="module")
def long_video(tmp_path_factory):
    """About 12 KB of MP4: 300 frames of 1024 x 1024 (one colour), encoded by ffmpeg itself."""
    import imageio_ffmpeg

    path = tmp_path_factory.mktemp("video") / "long.mp4"
    subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-loglevel", "error", "-f", "lavfi", "-i",
                    "color=c=0x3366cc:s=1024x1024:r=30:d=10", "-c:v", "libx264", "-preset", "ultrafast",
                    "-pix_fmt", "yuv420p", str(path)], check=True, timeout=120)
    return path


def test_long_video_is_refused_from_its_header(long_video):
    """300 x 1024 x 1024 = 315 megapixels: refused before a frame is decoded (one frame is
    3 MB; the bound, 2 MB, is less than one frame)."""
    assert long_video.stat().st_size < 100 * 1024
    out, peak = _peak(load_frames, long_video, canvas_size=16)
    assert isinstance(out, InputError), out
    msg = _one_line(out)
    assert str(long_video) in msg and "1024 x 1024" in msg and "megapixels" in msg and "--max-frames" in msg
    assert peak < 2 * MB, peak


def test_long_video_is_refused_while_decoding_when_its_header_does_not_tell(long_video, monkeypatch):
    """A source whose header gives no frame count is cut off as soon as the frames decoded
    pass the budget: at most one frame over it is decoded, and none is kept."""
    monkeypatch.setattr(readers, "_video_header", lambda path: None)
    peaks = []
    for frames in (4, 40):
        monkeypatch.setattr(readers, "MAX_SOURCE_PIXELS", frames * 1024 * 1024)
        out, peak = _peak(load_frames, long_video, canvas_size=16)
        assert isinstance(out, InputError) and f"{frames + 1} frames decode to" in _one_line(out), out
        peaks.append(peak)
    # one 3 MB frame and its working arrays in flight (about 25 MB), not growing with the frames
    # read: the 300 frames decode to 943 MB
    assert peaks[1] < 48 * MB and peaks[1] < 1.5 * peaks[0], peaks


def test_a_few_frames_of_a_long_video_still_load(long_video):
    fs = load_frames(long_video, canvas_size=16, max_frames=4)
    assert len(fs) == 4


# ----------------------------------------------------------------------------------------- canvas
def test_canvas_over_the_budget_is_refused_before_it_is_allocated(tmp_path, monkeypatch):
    from neuralpuppet.data import frames as frames_module

    monkeypatch.setattr(frames_module, "MAX_CANVAS_PIXELS", 3 * 32 * 32, raising=False)
    for i in range(4):
        Image.fromarray(np.full((10, 10, 3), 50 * i, np.uint8)).save(tmp_path / f"f{i}.png")
    with pytest.raises(InputError, match=r"4 frame\(s\) on a 32 x 32 canvas") as exc:
        load_frames(tmp_path, canvas_size=32)
    _one_line(exc.value)
    assert len(load_frames(tmp_path, canvas_size=32, max_frames=3)) == 3


# ----------------------------------------------------------------------------- duplicate check
def _reference_groups(images, threshold=DUPLICATE_RMS):
    """The duplicate check as it was: the full N x N RMS matrix, then connected components
    (a slow, obviously correct reference for the chunked one)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    a = np.asarray(images, np.float64).reshape(len(images), -1)
    d2 = (a * a).sum(1)[:, None] + (a * a).sum(1)[None, :] - 2.0 * a @ a.T
    d = np.sqrt(np.maximum(d2, 0.0) / a.shape[1])
    _, comp = connected_components(csr_matrix(d <= threshold), directed=False)
    first = {}
    for i, c in enumerate(comp):
        first.setdefault(int(c), i)
    return np.asarray([first[int(c)] for c in comp], np.int64)


def _reference_matching(images, image, threshold=DUPLICATE_RMS):
    a = np.asarray(images, np.float64).reshape(len(images), -1)
    d = np.sqrt(((a - np.asarray(image, np.float64).reshape(-1)) ** 2).mean(1))
    return np.nonzero(d <= threshold)[0]


def _near_duplicates(S: int = 16, seed: int = 0) -> np.ndarray:
    """Frames with every kind of near-duplicate: exact copies, copies changed just under and
    just over the threshold (RMS 1 exactly, a hair above), chains (A ~ B ~ C, A !~ C), smooth
    drawings that differ by one pixel, and unrelated frames."""
    rng = np.random.default_rng(seed)
    D = S * S * 3
    base = [rng.integers(0, 256, (S, S, 3), dtype=np.uint8) for _ in range(6)]
    yy, xx = np.mgrid[0:S, 0:S]
    for k in range(3):  # smooth drawings: a disc on a flat background
        img = np.full((S, S, 3), 240, np.uint8)
        img[(xx - S / 2) ** 2 + (yy - S / 2) ** 2 < (S / (3 + k)) ** 2] = (200, 40, 40)
        base.append(img)
    out = []
    for b in base:
        out.append(b)
        out.append(b.copy())  # exact copy
        for changed in (D // 4, D, D + 1, D // 2 + 3):  # +-2 on `changed` values: RMS 2 sqrt(changed / D)
            c = b.astype(np.int16).reshape(-1)
            idx = rng.choice(D, size=min(changed // 4, D), replace=False)
            c[idx] += np.where(c[idx] > 127, -2, 2)
            out.append(c.reshape(S, S, 3).clip(0, 255).astype(np.uint8))
        c = b.astype(np.int16).reshape(-1)  # RMS exactly 1: D values changed by 1
        out.append(np.where(c > 127, c - 1, c + 1).reshape(S, S, 3).astype(np.uint8))
        step = b.astype(np.int16).reshape(-1)  # a chain of three, each step RMS 0.9
        for _ in range(3):
            idx = rng.choice(D, size=int(0.81 * D / 4), replace=False)
            step = step.copy()
            step[idx] += np.where(step[idx] > 127, -2, 2)
            out.append(step.reshape(S, S, 3).clip(0, 255).astype(np.uint8))
    one = base[-1].copy()
    one[0, 0] = (0, 0, 0)  # one pixel: RMS well under 1 at 16 x 16
    out.append(one)
    order = rng.permutation(len(out))
    return np.stack([out[i] for i in order])


@pytest.mark.parametrize("threshold", [0.0, 0.5, DUPLICATE_RMS, 1.5, 4.0, 40.0])
def test_new_duplicate_check_gives_the_old_groups(threshold):
    images = _near_duplicates()
    ref = _reference_groups(images, threshold)
    assert len(set(ref.tolist())) < len(images)  # the set does hold duplicates
    np.testing.assert_array_equal(duplicate_groups(images, threshold), ref)
    for k in (0, 7, 33):
        np.testing.assert_array_equal(matching_frames(images, images[k], threshold),
                                      _reference_matching(images, images[k], threshold))


def test_new_duplicate_check_gives_the_old_groups_on_real_frames():
    from neuralpuppet.data.synth import SynthConfig, synthesize

    frames = np.asarray(synthesize(SynthConfig(frames=24, size=32, seed=5)).frames)[..., :3]  # (N, S, S, 3)
    images = np.concatenate([frames, frames[:5], np.clip(frames[5:9].astype(np.int16) + 1, 0, 255).astype(np.uint8)])
    np.testing.assert_array_equal(duplicate_groups(images), _reference_groups(images))


def test_duplicate_check_memory_is_linear_in_the_frames():
    """2000 frames of 8 x 8: the old N x N matrices took over 96 MB; the new check stays under
    12 MB (its chunks are 2 MB; the rest, 1.5 KB a frame, grows with N), and doubling the
    frames less than doubles it (quadratic would be four times)."""
    rng = np.random.default_rng(1)
    peaks = []
    for n in (2000, 4000):
        images = rng.integers(0, 256, (n, 8, 8, 3), dtype=np.uint8)
        images[n // 2:n // 2 + 50] = images[:50]  # a few copies
        groups, peak = _peak(duplicate_groups, images)
        assert not isinstance(groups, Exception), groups
        assert (groups[n // 2:n // 2 + 50] == np.arange(50)).all()
        assert peak < 12 * MB * n / 2000, (n, peak)
        peaks.append(peak)
    assert peaks[1] < 2 * peaks[0], peaks
    split, peak = _peak(split_frames, images, reference=images[3])
    assert not isinstance(split, Exception), split
    assert peak < 24 * MB, peak


# -------------------------------------------------------------------------------------------- ORA
def _tiny_ora(path, W=8, H=8):
    layer = np.zeros((H, W, 4), np.uint8)
    layer[2:6, 2:6] = (200, 30, 30, 255)
    write_ora(path, [("body", layer)])
    return path


def _ora_with(path, stack_xml: str, members: dict[str, bytes]):
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("mimetype", "image/openraster")
        zf.writestr("stack.xml", stack_xml)
        for name, data in members.items():
            zf.writestr(name, data)
    return path


def _png_bytes(arr) -> bytes:
    import io

    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="PNG")
    return buf.getvalue()


def _declare_size(path, member: str, size: int) -> None:
    """Rewrite the uncompressed size the central directory gives ``member`` (a forged header)."""
    data = bytearray(path.read_bytes())
    name = member.encode()
    at = 0
    while True:
        at = data.find(b"PK\x01\x02", at)
        assert at >= 0, "member not in the central directory"
        n = struct.unpack("<H", data[at + 28:at + 30])[0]
        if bytes(data[at + 46:at + 46 + n]) == name:
            data[at + 24:at + 28] = struct.pack("<I", size)
            break
        at += 4
    path.write_bytes(bytes(data))


def test_ora_member_declaring_400_mb_is_refused_before_it_is_read(tmp_path):
    path = _tiny_ora(tmp_path / "forged.ora")
    _declare_size(path, "data/layer0.png", 400 * MB)
    out, peak = _peak(read_ora, path)
    assert isinstance(out, InputError), out
    msg = _one_line(out)
    assert str(path) in msg and "data/layer0.png" in msg and "400 MB" in msg
    assert peak < 2 * MB, peak


def test_ora_with_a_real_deflate_bomb_is_refused_under_2_mb(tmp_path):
    """A 400 KB ORA whose layer inflates to 400 MB (the old reader held 800 MB)."""
    path = tmp_path / "bomb.ora"
    stack = '<image w="8" h="8"><stack><layer name="body" src="data/layer0.png"/></stack></image>'
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        zf.writestr("mimetype", "image/openraster")
        zf.writestr("stack.xml", stack)
        with zf.open("data/layer0.png", "w", force_zip64=True) as f:
            chunk = bytes(4 * MB)
            for _ in range(100):
                f.write(chunk)
    assert path.stat().st_size < 4 * MB
    out, peak = _peak(read_ora, path)
    assert isinstance(out, InputError), out
    assert _one_line(out).startswith(f"{path}: data/layer0.png inside is 400 MB uncompressed, more than the 128 MB")
    assert peak < 2 * MB, peak


def test_ora_canvas_over_the_image_limit_is_refused(tmp_path):
    stack = '<image w="100000" h="100000"><stack><layer name="a" src="a.png"/></stack></image>'
    path = _ora_with(tmp_path / "wide.ora", stack, {"a.png": _png_bytes(np.zeros((4, 4, 4), np.uint8))})
    out, peak = _peak(read_ora, path)
    assert isinstance(out, InputError) and "100000 x 100000" in _one_line(out), out
    assert peak < 2 * MB, peak


def test_ora_with_too_many_full_canvas_layers_is_refused_before_decoding(tmp_path):
    """20 layers of 4096 x 4096 (one 4 x 4 PNG, shared): 335 megapixels, 1.7 GB unpacked."""
    layers = "".join(f'<layer name="l{i}" src="a.png"/>' for i in range(20))
    stack = f'<image w="4096" h="4096"><stack>{layers}</stack></image>'
    path = _ora_with(tmp_path / "many.ora", stack, {"a.png": _png_bytes(np.full((4, 4, 4), 255, np.uint8))})
    out, peak = _peak(read_ora, path)
    assert isinstance(out, InputError) and "20 visible layers of 4096 x 4096" in _one_line(out), out
    assert peak < 2 * MB, peak


@pytest.mark.parametrize("x", ["nan", "abc", "1e300"])
def test_ora_layer_offset_that_is_no_number_is_one_line(tmp_path, x):
    stack = f'<image w="8" h="8"><stack><layer name="a" src="a.png" x="{x}"/></stack></image>'
    path = _ora_with(tmp_path / "x.ora", stack, {"a.png": _png_bytes(np.full((4, 4, 4), 255, np.uint8))})
    with pytest.raises(InputError, match="bad x offset") as exc:
        read_ora(path)
    assert str(path) in _one_line(exc.value)


def test_ora_nested_too_deeply_is_one_line(tmp_path):
    stack = '<image w="8" h="8">' + "<stack>" * 5000 + "</stack>" * 5000 + "</image>"
    path = _ora_with(tmp_path / "deep.ora", stack, {})
    with pytest.raises(InputError, match="too deeply") as exc:
        read_ora(path)
    _one_line(exc.value)


def test_psd_with_too_many_full_canvas_layers_is_refused_before_decoding(tmp_path, monkeypatch):
    """The same budget for PSD files (scaled down: the limit set to two 16 x 16 layers)."""
    from psd_tools import PSDImage
    from psd_tools.api.layers import PixelLayer

    from neuralpuppet.puppet import sources

    psd = PSDImage.new("RGBA", (16, 16))
    for i in range(3):
        psd.append(PixelLayer.frompil(Image.fromarray(np.full((4, 4, 4), 255, np.uint8)), psd, f"l{i}"))
    psd.save(tmp_path / "many.psd")
    assert len(sources.read_psd(tmp_path / "many.psd").parts) == 3
    monkeypatch.setattr(sources, "MAX_LAYER_PIXELS", 2 * 16 * 16, raising=False)
    with pytest.raises(InputError, match="3 visible layers of 16 x 16 pixels") as exc:
        sources.read_psd(tmp_path / "many.psd")
    _one_line(exc.value)


def test_normal_ora_still_reads(tmp_path):
    src = read_ora(_tiny_ora(tmp_path / "ok.ora"))
    assert [p.name for p in src.parts] == ["body"] and src.reference.shape == (8, 8, 4)


# ==================================================================== item 11: silent acceptance
def _coco(keypoints=("head", "tail"), kp=(10, 10, 2, 20, 20, 1), width=64, height=48):
    return {"images": [{"id": 1, "file_name": "f0.png", "width": width, "height": height}],
            "categories": [{"id": 1, "name": "char", "keypoints": keypoints}],
            "annotations": [{"id": 7, "image_id": 1, "category_id": 1, "keypoints": list(kp)}]}


def _write(tmp_path, doc, name="gt.json"):
    p = tmp_path / name
    p.write_text(json.dumps(doc))
    return p


def test_good_coco_still_loads(tmp_path):
    tk = load_truth(_write(tmp_path, _coco())).tracks
    assert tk.names == ("head", "tail") and tk.visible.tolist() == [[True, False]]


@pytest.mark.parametrize("case, doc, match", [
    ("keypoints a string", _coco(keypoints="head", kp=(1, 1, 2) * 4), "list of point names"),
    ("keypoint name a number", _coco(keypoints=["head", 3]), "list of point names"),
    ("NaN x", _coco(kp=(float("nan"), 10, 2, 20, 20, 1)), "finite numbers"),
    ("inf y", _coco(kp=(10, float("inf"), 2, 20, 20, 1)), "finite numbers"),
    ("string x", _coco(kp=("10", 10, 2, 20, 20, 1)), "finite numbers"),
    ("visibility 3", _coco(kp=(10, 10, 3, 20, 20, 1)), "visibility must be 0"),
    ("visibility -1", _coco(kp=(10, 10, -1, 20, 20, 1)), "visibility must be 0"),
    ("visibility 0.5", _coco(kp=(10, 10, 0.5, 20, 20, 1)), "visibility must be 0"),
    ("visibility NaN", _coco(kp=(10, 10, float("nan"), 20, 20, 1)), "visibility must be 0"),
    ("far outside the image", _coco(kp=(10, 10, 2, 500, 20, 2)), r"\(500, 20\) lies far outside the 64 x 48 image"),
])
def test_bad_coco_is_one_line(tmp_path, case, doc, match):
    path = _write(tmp_path, doc)
    with pytest.raises(InputError, match=match) as exc:
        load_truth(path)
    assert str(path) in _one_line(exc.value)


def _tracks(points=("nose", {"name": "hand", "part": "arm"}), frames=None, **extra):
    frames = {"f0.png": {"nose": [10.0, 12.0], "hand": [20.0, 30.0, 0]}} if frames is None else frames
    return {"format": "neuralpuppet.point_tracks", "version": 1, "points": list(points), "frames": frames, **extra}


@pytest.mark.parametrize("case, doc, match", [
    ("NaN template", _tracks(template={"nose": [float("nan"), 1.0]}), "template point 'nose'"),
    ("inf template", _tracks(template={"nose": [1.0, float("inf")]}), "template point 'nose'"),
    ("template of an unknown point", _tracks(template={"ear": [1.0, 1.0]}), "'ear', which is not in 'points'"),
    ("template a list", _tracks(template=[[1.0, 1.0]]), "'template' must map"),
    ("part a number", _tracks(points=["nose", {"name": "hand", "part": 3}]), "'part' must be a part name"),
])
def test_bad_point_tracks_are_one_line(tmp_path, case, doc, match):
    path = _write(tmp_path, doc)
    with pytest.raises(InputError, match=match) as exc:
        load_truth(path)
    assert str(path) in _one_line(exc.value)


@pytest.mark.parametrize("case, doc", [
    ("NaN x", _tracks(frames={"f0.png": {"nose": [float("nan"), 1.0]}})),
    ("inf y", _tracks(frames={"f0.png": {"nose": [1.0, float("-inf")]}})),
    ("integer too large for a float", _tracks(frames={"f0.png": {"nose": [10 ** 400, 1]}})),
    ("visibility 2", _tracks(frames={"f0.png": {"nose": [1.0, 1.0, 2]}})),
    ("visibility a string", _tracks(frames={"f0.png": {"nose": [1.0, 1.0, "0"]}})),
])
def test_bad_track_points_stay_refused(tmp_path, case, doc):
    """Refused before issue 34 already (a regression guard): now the message says what a point must be."""
    path = _write(tmp_path, doc)
    with pytest.raises(InputError, match=r"expected \[x, y\] or \[x, y, visible\]") as exc:
        load_truth(path)
    assert str(path) in _one_line(exc.value)


def test_point_tracks_naming_a_part_the_puppet_lacks(tmp_path):
    from neuralpuppet.data.truth import check_tracks

    tk = load_truth(_write(tmp_path, _tracks())).tracks
    check_tracks(tk, part_names=["body", "arm"])  # the puppet has the part: fine
    with pytest.raises(InputError, match=r"point 'hand' belongs to part 'arm', which the puppet does not have") as exc:
        check_tracks(tk, part_names=["body", "leg"])
    _one_line(exc.value)


def test_point_tracks_far_outside_the_frame(tmp_path):
    from neuralpuppet.data.truth import check_tracks

    tk = load_truth(_write(tmp_path, _tracks(frames={"f0.png": {"nose": [10.0, 12.0], "hand": [-60.0, 30.0]}}))).tracks
    check_tracks(tk, frame_sizes={"f0.png": (64, 48)})  # 60 px left of a 64 px frame: past the edge, kept
    with pytest.raises(InputError, match=r"frame f0.png: point 'hand' at \(-60, 30\) lies far outside the 32 x 32") as exc:
        check_tracks(tk, frame_sizes={"frames/f0.png": (32, 32)})
    _one_line(exc.value)


# ------------------------------------------------------------------------------------ puppet.json
def _tiny_puppet() -> Puppet:
    atlas = np.zeros((4, 4, 4), np.uint8)
    atlas[..., 3] = 255
    return Puppet(part_names=("body",), vertices=np.array([[1.0, 1.0], [7.0, 1.0], [1.0, 7.0]]),
                  faces=np.array([[0, 2, 1]]), uvs=np.array([[0.1, 0.1], [0.9, 0.1], [0.1, 0.9]]),
                  vertex_part=np.zeros(3, np.int64), joints=np.zeros((0, 2), np.int64), atlas=atlas,
                  reference=np.zeros((8, 8, 4), np.uint8), image_size=(8, 8))


@pytest.mark.parametrize("uv", [[1.5, 0.5], [0.5, -0.25], [3.0, 4.0]])
def test_uvs_outside_the_atlas_are_refused(tmp_path, uv):
    folder = save_puppet(_tiny_puppet(), tmp_path / "p")
    doc = json.loads((folder / "puppet.json").read_text())
    doc["uvs"][1] = uv
    (folder / "puppet.json").write_text(json.dumps(doc))
    with pytest.raises(PuppetError, match=r"uvs must lie in \[0, 1\]") as exc:
        load_puppet(folder)
    assert str(folder / "puppet.json") in _one_line(exc.value)


def test_uvs_on_the_atlas_edges_are_fine(tmp_path):
    p = _tiny_puppet()
    edge = Puppet(**{**p.__dict__, "uvs": np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])})
    assert load_puppet(save_puppet(edge, tmp_path / "p")).uvs.max() == 1.0


# ------------------------------------------------------------------------------------ FrameWarning
def _header_only_png(path, width, height):
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64))
                     + chunk(b"IEND", b""))


def test_frame_warnings_are_one_line_starting_with_the_file(tmp_path):
    for i in range(2):
        Image.fromarray(np.full((10, 10, 3), 90 * i, np.uint8)).save(tmp_path / f"f{i}.png")
    _header_only_png(tmp_path / "f0b.png", 14000, 14000)
    (tmp_path / "notes.txt").write_text("not a frame\nsecond line\n")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fs = load_frames(tmp_path, canvas_size=8)
    assert len(fs) == 2
    got = sorted(str(w.message) for w in caught if issubclass(w.category, FrameWarning))
    assert len(got) == 2, got
    for msg, name in zip(got, ("f0b.png", "notes.txt")):
        assert "\n" not in msg and msg.startswith(f"{tmp_path / name}: skipped, "), msg
    assert "too large" in got[0] and "not a readable image" in got[1]


# ====================================================================================== fuzzing
hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

FUZZ = settings(max_examples=150, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
#: values that are never a coordinate, a flag or an index (booleans are, for point tracks' flags)
BAD_SCALAR = st.one_of(st.just(float("nan")), st.just(float("inf")), st.just(-float("inf")), st.just(10 ** 400),
                       st.text(max_size=3), st.none(), st.booleans(),
                       st.dictionaries(st.text(max_size=2), st.integers(), max_size=1))
BAD_NUMBER = st.one_of(BAD_SCALAR, st.lists(st.integers(), max_size=2))
ANY = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(), st.floats(allow_nan=True), st.text(max_size=4)),
                   lambda inner: st.one_of(st.lists(inner, max_size=3), st.dictionaries(st.text(max_size=3), inner,
                                                                                        max_size=3)), max_leaves=6)


def _assert_refused_in_one_line(fn, path):
    try:
        fn(path)
    except NeuralPuppetError as exc:
        _one_line(exc)
        return
    shown = (path / "puppet.json" if path.is_dir() else path).read_text()[:300]
    raise AssertionError(f"{shown} was accepted")


def _mutate_tracks(draw_case, value):
    doc = _tracks(template={"nose": [1.0, 2.0]})
    case = draw_case
    if case == "x":
        doc["frames"]["f0.png"]["nose"] = [value, 1.0]
    elif case == "y":
        doc["frames"]["f0.png"]["hand"] = [1.0, value, 0]
    elif case == "visible":
        doc["frames"]["f0.png"]["nose"] = [1.0, 1.0, value]
    elif case == "template":
        doc["template"]["nose"] = [value, 1.0]
    elif case == "point":
        doc["frames"]["f0.png"]["nose"] = value if value is not None else 5
    elif case == "points":
        doc["points"] = value if not isinstance(value, list) or not value else [value]
    elif case == "frames":
        doc["frames"] = value if not isinstance(value, dict) or not value else {"f0.png": 3}
    return doc


@FUZZ
@given(case=st.sampled_from(["x", "y", "visible", "template", "point", "points", "frames"]), value=BAD_NUMBER)
def test_fuzz_malformed_point_tracks(tmp_path_factory, case, value):
    doc = _mutate_tracks(case, value)
    if case == "visible" and isinstance(value, bool):
        return  # a boolean flag is the format's own spelling
    if case == "point" and isinstance(value, list) and len(value) == 2 and all(isinstance(v, int) for v in value):
        return  # [x, y] of integers: a valid point
    path = tmp_path_factory.mktemp("fuzz") / "tracks.json"
    path.write_text(json.dumps(doc))
    _assert_refused_in_one_line(load_truth, path)


def _mutate_coco(case, value):
    doc = _coco()
    ann = doc["annotations"][0]
    if case == "x":
        ann["keypoints"][0] = value
    elif case == "visible":
        ann["keypoints"][2] = value
    elif case == "keypoints names":
        doc["categories"][0]["keypoints"] = value if not isinstance(value, list) else [value]
    elif case == "keypoints numbers":
        ann["keypoints"] = value if not isinstance(value, list) else value[:5]
    elif case == "image id":
        ann["image_id"] = value if value != 1 else 2
    return doc


@FUZZ
@given(case=st.sampled_from(["x", "visible", "keypoints names", "keypoints numbers", "image id"]), value=BAD_NUMBER)
def test_fuzz_malformed_coco(tmp_path_factory, case, value):
    if case == "image id" and isinstance(value, bool):
        return  # True == 1 in JSON-from-Python terms: the same id
    path = tmp_path_factory.mktemp("fuzz") / "coco.json"
    path.write_text(json.dumps(_mutate_coco(case, value)))
    _assert_refused_in_one_line(load_truth, path)


@FUZZ
@given(doc=ANY)
def test_fuzz_arbitrary_json_as_ground_truth_never_raises_another_type(tmp_path_factory, doc):
    """Any JSON at all, shaped or not: it loads, or it is a one-line NeuralPuppetError."""
    for wrap in (lambda d: d, lambda d: {"format": "neuralpuppet.point_tracks", "version": 1, "points": d, "frames": d},
                 lambda d: {"annotations": d, "categories": [{"id": 1, "keypoints": ["a"]}], "images": d}):
        path = tmp_path_factory.mktemp("fuzz") / "any.json"
        path.write_text(json.dumps(wrap(doc)))
        try:
            load_truth(path)
        except NeuralPuppetError as exc:
            _one_line(exc)


PUPPET_FIELDS = ["image_size", "parts", "vertices", "faces", "uvs", "vertex_part", "joints"]


@pytest.fixture(scope="module")
def puppet_json(tmp_path_factory):
    folder = save_puppet(_tiny_puppet(), tmp_path_factory.mktemp("fuzz_puppet") / "p")
    return folder, json.loads((folder / "puppet.json").read_text())


@FUZZ
@given(field=st.sampled_from(PUPPET_FIELDS), where=st.sampled_from(["whole", "entry", "value"]), value=BAD_SCALAR)
def test_fuzz_malformed_puppet_json(puppet_json, tmp_path_factory, field, where, value):
    import shutil

    folder, good = puppet_json
    doc = json.loads(json.dumps(good))
    if where == "whole" or not isinstance(doc[field], list) or field == "joints":
        doc[field] = value
    elif where == "entry":
        doc[field][0] = value
    elif isinstance(doc[field][0], list):
        doc[field][0][0] = value
    else:
        doc[field][0] = value
    if field == "parts" and where != "whole" and isinstance(value, str):
        return  # another part name: still a valid puppet
    d = tmp_path_factory.mktemp("fuzz") / "p"
    shutil.copytree(folder, d)
    (d / "puppet.json").write_text(json.dumps(doc))
    _assert_refused_in_one_line(load_puppet, d)


@FUZZ
@given(uv=st.tuples(st.floats(-5, 5), st.floats(-5, 5)))
def test_fuzz_uvs(puppet_json, tmp_path_factory, uv):
    import shutil

    folder, good = puppet_json
    doc = json.loads(json.dumps(good))
    doc["uvs"][2] = list(uv)
    d = tmp_path_factory.mktemp("fuzz") / "p"
    shutil.copytree(folder, d)
    (d / "puppet.json").write_text(json.dumps(doc))
    if all(0.0 <= c <= 1.0 for c in uv):
        assert load_puppet(d).uvs[2].tolist() == list(uv)
    else:
        _assert_refused_in_one_line(load_puppet, d)

