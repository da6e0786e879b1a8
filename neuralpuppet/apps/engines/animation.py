"""The animations a user exports, as poses of a trained run, and the export itself.

Three sources of poses, each (K, V, 2) vertices in normalised canvas coordinates:

- fitted frames (:func:`fitted_poses`): the run's own frames or the user's, one key per frame,
  fitted by the test-time fit the other commands use (held keys: STEP interpolation);
- an in-between (:func:`inbetween_poses`): latent interpolation between keyframes (paper
  section 4.1), one key per generated frame (LINEAR);
- poses saved by the other commands and the posing page (:func:`poses_from_json`):
  ``fit.json``, ``deform.json``, ``inbetween.json`` and the page's ``pose.json``, whose
  vertices are stored in canvas pixels (``vertices_canvas_px``).

:func:`export_scene` writes an :class:`~.scene.EngineScene` in one of :data:`FORMATS`, into a
staging folder first, so that a failed export never leaves half its files.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import torch

from neuralpuppet.errors import InputError
from neuralpuppet.utils.io import OUTPUT_KINDS, atomic_dir, write_output_marker

#: export formats and what ``--out`` names for each
FORMATS = {"gltf": "a .glb or .gltf file, or a folder", "spine": "a folder", "godot": "a folder"}
#: the file that marks a folder as written by an export (``--force`` replaces only those): the
#: export kind's marker of :data:`neuralpuppet.utils.io.OUTPUT_KINDS`, under the name it always had
MARKER = OUTPUT_KINDS["export"].marker


def fitted_poses(pipe, images: torch.Tensor, masks: torch.Tensor | None, fit=None, batch_size: int = 16,
                 progress=None) -> np.ndarray:
    """Fit frames and return their vertices.

    Args:
        pipe: a :class:`~neuralpuppet.pipeline.Pipeline`.
        images: (N, 3, S, S) float in [0, 1]; masks: (N, 1, S, S) or None.
        fit: :class:`~neuralpuppet.deform.fit.FitSettings` (default the test-time fit).
        progress: called with (done, total) after each batch.

    Returns:
        (N, V, 2) float64 normalised canvas vertices.
    """
    from neuralpuppet.deform.fit import fit_frames

    model = pipe.model
    out = []
    for i in range(0, len(images), batch_size):
        x = images[i:i + batch_size].to(model.device)
        m = masks[i:i + batch_size].to(model.device) if masks is not None else None
        out.append(fit_frames(model, x, m, settings=fit).vertices.detach().cpu().double())
        if progress is not None:
            progress(min(i + batch_size, len(images)), len(images))
    return torch.cat(out).numpy()


def inbetween_poses(pipe, keyframes: torch.Tensor, masks: torch.Tensor | None, steps: int, fit=None) -> np.ndarray:
    """(T, V, 2) float64 normalised vertices of the in-between of ``keyframes`` (K, 3, S, S),
    ``steps`` frames between each pair (:func:`~neuralpuppet.apps.inbetween.inbetween`)."""
    from neuralpuppet.apps.inbetween import inbetween

    res = inbetween(pipe, keyframes, steps, None, None, masks=masks, fit=fit)
    return res.vertices.detach().cpu().double().numpy()


def poses_from_json(path, canvas_size: int, num_vertices: int) -> tuple[np.ndarray, list[str]]:
    """The poses stored in a JSON file of ``fit``, ``deform``, ``inbetween`` or the posing page.

    Returns:
        (K, V, 2) float64 normalised vertices, and a name per pose.

    Raises:
        InputError: unreadable file, no poses in it, or poses of another puppet or canvas.
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: poses file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not a JSON poses file ({exc.__class__.__name__}: {exc})") from None
    records: list[tuple[str, object]] = []
    if isinstance(doc, dict) and isinstance(doc.get("frames"), list):  # fit.json, inbetween.json
        for i, r in enumerate(doc["frames"]):
            if isinstance(r, dict):
                label = Path(str(r.get("image", ""))).stem or f"pose_{i:04d}"
                records.append((label, r.get("vertices_canvas_px")))
    elif isinstance(doc, dict) and isinstance(doc.get("latent"), dict):  # deform.json
        records.append((Path(str(doc.get("image", "pose"))).stem + "_dragged", doc["latent"].get("vertices_canvas_px")))
    elif isinstance(doc, dict) and "vertices_canvas_px" in doc:  # the posing page's pose.json
        records.append((str(doc.get("name", "pose")), doc["vertices_canvas_px"]))
    if not records:
        raise InputError(f"{path}: holds no poses (expected the fit.json, deform.json or inbetween.json of a "
                         "command, or a pose.json of the posing page)")
    if isinstance(doc, dict) and doc.get("canvas_size") not in (None, canvas_size):
        raise InputError(f"{path}: poses on a {doc['canvas_size']} px canvas, the run's is {canvas_size} px")
    poses = []
    for label, v in records:
        try:
            a = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            a = np.zeros((0,))
        if a.shape != (num_vertices, 2) or not np.isfinite(a).all():
            raise InputError(f"{path}: pose {label!r} has {a.shape[0] if a.ndim else 0} vertices; this run's "
                             f"puppet has {num_vertices} (a pose of another puppet?)")
        poses.append(a / canvas_size)
    return np.stack(poses), [r[0] for r in records]


# ---------------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------------
def output_target(fmt: str, out: Path, name: str) -> tuple[Path, Path]:
    """(folder written atomically, main file) of an export to ``out``.

    glTF to a path ending in ``.glb`` / ``.gltf`` writes that file (and, for ``.gltf``, its
    ``.bin`` and ``.png`` beside it) into a folder of its own only when ``out`` is a folder.
    """
    if fmt not in FORMATS:
        raise InputError(f"unknown export format {fmt!r}: choose one of {', '.join(FORMATS)}")
    if fmt == "gltf" and out.suffix.lower() in (".glb", ".gltf"):
        return out.parent, out
    if out.suffix.lower() in (".glb", ".gltf", ".json", ".tscn", ".atlas", ".png"):
        raise InputError(f"{out}: --out for {fmt} is {FORMATS[fmt]}, not a {out.suffix} file")
    main = {"gltf": f"{name}.glb", "spine": f"{name}.json", "godot": f"{name}.tscn"}[fmt]
    return out, out / main


def _written_by_export(path: Path) -> bool:
    if path.is_dir():
        return (path / MARKER).exists()
    if path.suffix.lower() == ".gltf":
        try:
            return str(json.loads(path.read_text())["asset"].get("generator", "")).startswith("neuralpuppet")
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return False
    if path.suffix.lower() == ".glb":
        try:
            with open(path, "rb") as f:
                head = f.read(4096)
            return head[:4] == b"glTF" and b'"generator":"neuralpuppet' in head.replace(b" ", b"")
        except OSError:
            return False
    return False


def claim_output(fmt: str, out: Path, name: str, force: bool, protected: list[Path] = ()) -> tuple[Path, Path]:
    """Check where an export goes before any work (see :func:`output_target`).

    A folder follows the rule of every output folder
    (:func:`~neuralpuppet.utils.io.check_output_folder`): new or empty, or with ``force`` an
    earlier export (a folder with :data:`MARKER`), never one that holds anything else, nor
    one of ``protected`` (the run, its frames) or a folder above them. A ``.glb`` / ``.gltf``
    file is replaced only with ``force`` and only when its generator is neuralpuppet.
    """
    from neuralpuppet.utils.io import check_output_folder, refuse_inputs

    folder, main = output_target(fmt, Path(out), name)
    single_file = folder != Path(out)
    if not single_file:
        check_output_folder(folder, "export", force, protected)
        return folder, main
    refuse_inputs(main, protected, "export")
    if main.is_dir():
        raise InputError(f"{main}: is a folder; --out for a .glb / .gltf file names the file")
    if main.exists():
        if not force:
            raise InputError(f"{main}: exists (use --force to replace an earlier export)")
        if not _written_by_export(main):
            raise InputError(f"{main}: exists and was not written by `neuralpuppet export`; "
                             "--force replaces only an earlier export: choose another --out")
    return folder, main


def export_scene(scene, fmt: str, out: Path, name: str, force: bool = False) -> list[Path]:
    """Write ``scene`` as ``fmt`` to ``out`` (see :func:`output_target`); returns the files.

    The files are written into a staging folder beside the output and moved into place when
    all are written.
    """
    folder, main = output_target(fmt, Path(out), name)
    writer = _writer(fmt)
    if folder == Path(out):  # a folder of its own: built beside it, moved into place when all is written
        with atomic_dir(folder, force=True) as stage:  # claim_output checked what --force may replace
            staged = writer(scene, stage / main.name if fmt == "gltf" else stage, name)
            write_output_marker(stage, "export", format=fmt, name=name)  # MARKER, with the format and name
        return [folder / Path(p).name for p in staged]
    # a .glb / .gltf among other files: it and its companions go beside them, one by one (each
    # replace is atomic)
    folder.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{main.stem}.export.", dir=folder))
    try:
        written = []
        for p in writer(scene, stage / main.name, name):
            dst = folder / Path(p).name
            os.replace(p, dst)
            written.append(dst)
        return written
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def _writer(fmt: str):
    """``writer(scene, target, name) -> [paths]`` of a format (imported only when used)."""
    if fmt == "gltf":
        from neuralpuppet.apps.engines.gltf import write_gltf

        return lambda scene, path, name: write_gltf(scene, path)
    if fmt == "spine":
        from neuralpuppet.apps.engines.spine import write_spine

        return lambda scene, folder, name: write_spine(scene, folder, name=name)
    if fmt == "godot":
        from neuralpuppet.apps.engines.godot import write_godot

        return lambda scene, folder, name: write_godot(scene, folder, name=name)
    raise InputError(f"unknown export format {fmt!r}: choose one of {', '.join(FORMATS)}")


def export_archive(scene, fmt: str, name: str, work: Path) -> tuple[bytes, str, str]:
    """One downloadable file of an export (the posing page's): ``(data, media type, file name)``.

    glTF is one ``.glb``; Spine and Godot, whose exports are several files, are zipped.
    ``work`` is an empty scratch folder.
    """
    import zipfile

    if fmt == "gltf":
        path = Path(export_scene(scene, fmt, work / f"{name}.glb", name)[0])
        return path.read_bytes(), "model/gltf-binary", path.name
    files = export_scene(scene, fmt, work / name, name)
    archive = work / f"{name}-{fmt}.zip"
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_DEFLATED) as zf:
        for p in files:
            zf.write(p, f"{name}/{Path(p).name}")
    return archive.read_bytes(), "application/zip", archive.name
