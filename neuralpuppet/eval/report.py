"""Evaluate a trained run against the paper's baselines (Tables 1 and 2) and write a report.

``evaluate_run`` gathers everything on the run's test split: the reconstructions of every
method (ours rendered / generated, the unwarped reference frame, the reference warped with
DIS and TV-L1 flow, a deforming autoencoder trained on the same training frames), their
errors (:mod:`neuralpuppet.eval.tables`), and, when ground truth is known, correspondence
PCK between pairs of test frames. ``write_report`` turns the result into::

    REPORT/report.md      tables, definitions, notes; pictures as the PNGs beside it
    REPORT/report.html    the same, self-contained (PNGs inline as base64)
    REPORT/results.json   every number, per-frame errors included
    REPORT/sheet_*.png    one contact sheet per method (the same test frames), a side-by-side
                          comparison, and ours' five worst frames
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import sys
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from neuralpuppet.errors import InputError
from neuralpuppet.eval import tables as T

RESULTS_FORMAT = "neuralpuppet.evaluation"
RESULTS_VERSION = 1

# Table 1 rows, in display order: key -> label
METHOD_LABELS = {
    "reference": "Unwarped reference frame",
    "dis": "Reference + OpenCV DIS flow",
    "tvl1": "Reference + TV-L1 flow",
    "dae": "Deforming autoencoder (DAE)",
    "rendered": "Ours, rendered",
    "generated": "Ours, generated",
}
# Table 2 rows: key -> label
CORR_LABELS = {
    "identity": "No motion (point stays put)",
    "dis": "OpenCV DIS flow A -> B",
    "tvl1": "TV-L1 flow A -> B",
    "dae": "DAE, through its template space",
    "ours": "Ours, through the template",
}
PWC_NOTE = ("PWC-Net (the paper's flow baseline) is not run here: its trained weights cannot be "
            "obtained on this machine. OpenCV's DIS and TV-L1 flow stand in for it.")


@dataclass(frozen=True)
class EvalSettings:
    """How ``evaluate_run`` runs.

    Attributes:
        flow_methods: subset of ("dis", "tvl1").
        dae: train and evaluate the DAE baseline.
        dae_steps: DAE training steps; None = the run's deformation steps (same budget).
        dae_seconds: optional wall-clock cap on DAE training.
        dae_batch_size: None = the run's batch size.
        pair_limit: at most this many ordered test-frame pairs for Table 2.
        pair_seed: which pairs, when there are more.
        refine_steps: test-time refinement steps for ours (0: the network's prediction).
        sheet_frames: test frames shown on the contact sheets.
        seed: DAE seed.
        device: "cpu" or "cuda".
    """

    flow_methods: tuple[str, ...] = ("dis", "tvl1")
    dae: bool = True
    dae_steps: int | None = None
    dae_seconds: float | None = None
    dae_batch_size: int | None = None
    pair_limit: int = 100
    pair_seed: int = 0
    refine_steps: int = 0
    sheet_frames: int = 8
    seed: int = 0
    device: str = "cpu"

    def __post_init__(self) -> None:
        from neuralpuppet.eval.baselines.flow import METHODS

        bad = [m for m in self.flow_methods if m not in METHODS]
        if bad:
            raise InputError(f"unknown flow method(s) {', '.join(bad)} (choose from {', '.join(METHODS)})")
        if self.dae_steps is not None and self.dae_steps < 1:
            raise InputError(f"--dae-steps must be at least 1, got {self.dae_steps}")
        if self.pair_limit < 1:
            raise InputError(f"--pair-limit must be at least 1, got {self.pair_limit}")
        if self.sheet_frames < 1:
            raise InputError(f"sheet_frames must be at least 1, got {self.sheet_frames}")


@dataclass
class Evaluation:
    """What ``evaluate_run`` found: ``results`` (JSON-ready) and the images for the report.

    Attributes:
        results: every number (see results.json).
        truth: (n, S, S, 3) uint8 test frames.
        recon: method key -> (n, S, S, 3) uint8 reconstructions of the test frames.
        names: (n,) test-frame names.
        in_frame: runs in the wild only: test frames in the original footage, with our
            rendering composited back through each crop's transform.
    """

    results: dict
    truth: np.ndarray
    recon: dict[str, np.ndarray]
    names: list[str]
    overlays: np.ndarray | None = field(default=None, repr=False)
    #: runs in the wild: [(name, original frame, ours composited into it)] for the sheet frames
    in_frame: list | None = field(default=None, repr=False)


# ---------------------------------------------------------------------------------------------
# inputs
# ---------------------------------------------------------------------------------------------
_LOAD_KEYS = ("canvas_size", "background", "sheet_grid", "margin", "fit", "max_frames")


def load_run_frames(manifest, frames: str | Path | None = None):
    """The run's frames on its canvas, checked against its manifest.

    Args:
        manifest: the run's :class:`~neuralpuppet.data.split.Manifest`.
        frames: where the frames are now (default: the source recorded in the manifest).

    Raises:
        InputError: the frames are missing, or are not the frames the run was trained on
            (other names, count or sizes).
    """
    from neuralpuppet.data.frames import FrameWarning, load_frames

    src = Path(frames) if frames is not None else Path(manifest.source)
    if not src.exists():
        hint = "" if frames is not None else " (the run's recorded frames source; pass --frames where they are now)"
        raise InputError(f"{src}: frames not found{hint}")
    load = {k: v for k, v in manifest.load.items() if k in _LOAD_KEYS}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FrameWarning)
        fs = load_frames(src, **{**load, "transform": manifest.transform})
    if fs.names != manifest.names:
        extra = sorted(set(fs.names) - set(manifest.names))[:3]
        missing = sorted(set(manifest.names) - set(fs.names))[:3]
        raise InputError(
            f"{src}: these are not the run's frames ({len(fs.names)} frames, the manifest records "
            f"{len(manifest.names)}" + (f"; missing {', '.join(missing)}" if missing else "")
            + (f"; not in the run {', '.join(extra)}" if extra else "") + ")")
    bad = [n for n, a, b in zip(fs.names, fs.source_sizes, manifest.source_sizes) if tuple(a) != tuple(b)]
    if bad:
        raise InputError(f"{src}: {len(bad)} frame(s) differ in size from the run's (first: {bad[0]})")
    return fs


def find_ground_truth(manifest, frames: str | Path | None = None, ground_truth: str | Path | None = None):
    """The ground truth for the run's frames, or None.

    Given ``ground_truth`` (a folder holding ground_truth.json), it is used. Otherwise it is
    looked for in the frames folder and in its parent (a synth folder's ``frames/``).
    """
    from neuralpuppet.data.synth import load_ground_truth

    if ground_truth is not None:
        return load_ground_truth(ground_truth)
    src = Path(frames) if frames is not None else Path(manifest.source)
    for folder in (src, src.parent):
        if (folder / "ground_truth.json").is_file():
            return load_ground_truth(folder)
    return None


def _gt_frame_ids(gt, manifest) -> np.ndarray:
    """Ground-truth frame index of each of the run's frames, matched by file name."""
    by_name = {Path(f).name: i for i, f in enumerate(gt.frame_files)}
    ids = []
    for name, size in zip(manifest.names, manifest.source_sizes):
        if name not in by_name:
            raise InputError(f"{gt.folder / 'ground_truth.json'}: has no frame named {name} "
                             "(is it the ground truth of these frames?)")
        if tuple(size) != tuple(gt.image_size):
            raise InputError(f"{gt.folder}: ground truth is for {gt.image_size[0]}x{gt.image_size[1]} frames, "
                             f"{name} is {size[0]}x{size[1]}")
        ids.append(by_name[name])
    return np.asarray(ids, np.int64)


def reference_on_canvas(puppet, transform, source_size, background) -> np.ndarray:
    """The puppet's reference frame placed on the run's canvas like a frame: (S, S, 3) uint8."""
    import cv2

    from neuralpuppet.data.frames import normalize_frame

    ref = np.asarray(puppet.reference)
    if source_size is not None and tuple(source_size) != tuple(puppet.image_size):
        ref = cv2.resize(ref, tuple(int(v) for v in source_size), interpolation=cv2.INTER_AREA)
    image, _, _ = normalize_frame(ref, transform, background)
    return image


def _rest_px(model) -> np.ndarray:
    """Rest vertices in the frames' pixels (the reference rescaled to the frames' size)."""
    v = model.puppet.vertices.astype(np.float64)
    if model.source_size is not None and tuple(model.source_size) != tuple(model.puppet.image_size):
        v = v * (model.source_size[0] / model.puppet.image_size[0])
    return v


def _log(msg: str, progress: bool) -> None:
    if progress:
        print(msg, file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------
# the evaluation
# ---------------------------------------------------------------------------------------------
def evaluate_run(run_dir: str | Path, frames: str | Path | None = None, ground_truth: str | Path | None = None,
                 settings: EvalSettings | None = None, progress: bool = False) -> Evaluation:
    """Tables 1 and 2 for a trained run, on its test split.

    Args:
        run_dir: a run folder from ``neuralpuppet train``.
        frames: the run's frames, if they moved since training.
        ground_truth: a folder with ground_truth.json (default: found beside the frames).
        settings: what to run.

    Raises:
        CheckpointError: the run has no trained model.
        InputError: frames or ground truth that do not match the run.
    """
    import torch

    from neuralpuppet.data.frames import to_tensor
    from neuralpuppet.data.split import read_manifest
    from neuralpuppet.deform.metrics import correspond
    from neuralpuppet.deform.preview import to_uint8
    from neuralpuppet.eval.baselines import flow as flowlib
    from neuralpuppet.eval.template import evaluate_template_fit, gt_vertices
    from neuralpuppet.pipeline import Pipeline, render_fits

    st = settings or EvalSettings()
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputError(f"{run_dir}: run folder not found")
    t_start = time.perf_counter()
    pipe = Pipeline(run_dir, device=st.device)
    model = pipe.model
    manifest = read_manifest(run_dir)
    fs = load_run_frames(manifest, frames)
    gt = find_ground_truth(manifest, frames, ground_truth)
    S = fs.canvas_size
    if S != model.canvas_size:
        raise InputError(f"frames load on a {S} canvas but the run's model expects {model.canvas_size}")
    test, train = manifest.test, manifest.train
    if len(test) == 0:
        raise InputError(f"{run_dir}: the run's test split is empty")
    cfg = json.loads((run_dir / "config.json").read_text())
    bg = tuple(int(c) for c in fs.background)
    truth = np.ascontiguousarray(fs.images[test])  # (n, S, S, 3)
    names = [fs.names[i] for i in test]
    timing: dict[str, float] = {}

    # ---- ours
    t0 = time.perf_counter()
    images, masks = to_tensor(fs)
    x, m = images[torch.as_tensor(test)], masks[torch.as_tensor(test)]
    rendered, verts = render_fits(model, x, m, refine_steps=st.refine_steps)
    recon = {}
    ref_img = reference_on_canvas(model.puppet, model.transform, model.source_size, bg)
    recon["reference"] = np.broadcast_to(ref_img, truth.shape).copy()
    with torch.no_grad():
        fit_masks = model.render(verts.to(model.device)).mask[:, 0].cpu().numpy()
    recon["rendered"] = to_uint8(rendered)
    if pipe.generator is not None:
        from neuralpuppet.refine.train import refine_images

        with torch.no_grad():
            recon["generated"] = to_uint8(refine_images(pipe.generator, rendered.to(model.device)))
    timing["ours_s"] = time.perf_counter() - t0
    _log(f"ours: fitted {len(test)} test frames in {timing['ours_s']:.1f} s", progress)
    in_frame, in_frame_note = None, None
    if "wild" in cfg:
        in_frame, in_frame_note = _composite_in_frames(run_dir, cfg["wild"], model, verts, test, st.sheet_frames)
        _log(f"in the wild: {in_frame_note}", progress)

    # ---- flow baselines: warp the reference to each test frame
    for method in st.flow_methods:
        t0 = time.perf_counter()
        recon[method] = flowlib.reconstruct_from_reference(ref_img, truth, method, background=bg)
        timing[f"{method}_reconstruction_s"] = time.perf_counter() - t0
        _log(f"{method}: warped the reference to {len(test)} frames in {timing[f'{method}_reconstruction_s']:.1f} s",
             progress)

    # ---- DAE
    dae_info = None
    dae_model = None
    if st.dae:
        from neuralpuppet.eval.baselines.dae import DAEConfig, reconstruct, train_dae

        steps = st.dae_steps or int(cfg.get("train", {}).get("steps", 3000))
        bs = st.dae_batch_size or int(cfg.get("train", {}).get("batch_size", 16))
        t0 = time.perf_counter()
        _log(f"dae: training {steps} steps (batch {bs}) on {len(train)} training frames", progress)
        dae_model = train_dae(fs.images[train], steps, seed=st.seed, device=st.device,
                              config=DAEConfig(size=S, batch_size=bs), seconds=st.dae_seconds, progress=progress)
        recon["dae"] = reconstruct(dae_model, truth)
        timing["dae_train_s"] = float(dae_model.train_seconds)
        last = dae_model.history[-1]
        dae_info = {"steps": len(dae_model.history), "steps_requested": steps, "batch_size": bs,
                    "seconds": float(dae_model.train_seconds), "final_train_l1": last["rec_l1"],
                    "config": asdict(dae_model.config)}

    # ---- Table 1
    per_frame = {k: T.l2_metrics(v, truth) for k, v in recon.items()}
    ref_l2 = float(per_frame["reference"]["l2"].mean())
    table1 = {}
    for key in METHOD_LABELS:
        if key in per_frame:
            row = T.summarize_l2(per_frame[key], ref_l2)
            row["label"] = METHOD_LABELS[key]
            row["per_frame_l2"] = [float(v) for v in per_frame[key]["l2"]]
            table1[key] = row
    ours_key = "generated" if "generated" in recon else "rendered"
    worst = T.worst_frames(per_frame[ours_key]["l2"], 5)

    # ---- Table 2
    table2 = None
    template_fit = None
    if gt is not None:
        table2, template_fit = _correspondence_tables(
            gt, manifest, fs, test, truth, verts, model, fit_masks, recon, dae_model, st, flowlib,
            correspond, evaluate_template_fit, gt_vertices, timing, progress)

    train_seconds = None
    hist = _run_history(run_dir)
    if hist:
        train_seconds = hist[-1].get("seconds")
    results = {
        "format": RESULTS_FORMAT,
        "version": RESULTS_VERSION,
        "run": str(run_dir),
        "frames_source": str(frames if frames is not None else manifest.source),
        "ground_truth": str(gt.folder) if gt is not None else None,
        "canvas_size": S,
        "test_frames": names,
        "train_frames": len(train),
        "ours": {"refine_steps": st.refine_steps, "has_generated": "generated" in recon,
                 "deform_steps": int(cfg.get("train", {}).get("steps", 0)),
                 "deform_train_seconds": train_seconds},
        "l2_definition": ("per test image at the evaluation size S x S: sqrt of the sum over all "
                          "pixels and the three RGB channels of (reconstruction - target)^2, values "
                          "in 0..255; MSE = that sum / (3 S^2); PSNR = 10 log10(255^2 / MSE) dB "
                          f"(capped at {T.PSNR_CAP:g}); each averaged over the test frames. "
                          "l2_ratio = a method's mean L2 / the unwarped reference frame's."),
        "table1": table1,
        "table2": table2,
        "template_fit": template_fit,
        "summary": _summary(table1, table2),
        "worst_frames": [{"frame": names[i], "l2": float(per_frame[ours_key]["l2"][i]), "method": ours_key}
                         for i in worst],
        "baselines": {"flow": {"methods": list(st.flow_methods),
                               "reconstruction": "reference[p + flow(frame -> reference)[p]] (backward warp, "
                                                 "bilinear, outside = background)",
                               "correspondence": "q + flow(A -> B)(q), flow bilinearly interpolated"},
                      "dae": dae_info, "pwc_net": PWC_NOTE},
        "paper": {"table1": T.PAPER_TABLE1, "table2": T.PAPER_TABLE2},
        "in_the_wild": None if "wild" not in cfg else {"note": in_frame_note, "crops": cfg["wild"].get("crops")},
        "settings": asdict(st),
        "timing_s": {**timing, "total": time.perf_counter() - t_start},
    }
    return Evaluation(_clean(results), truth, recon, names, in_frame=in_frame)


def _run_history(run_dir: Path) -> list[dict]:
    import torch

    try:
        state = torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=True)
        return json.loads(state.get("history", "[]"))
    except Exception:  # the model loaded, so this is only the timing record
        return []


def _correspondence_tables(gt, manifest, fs, test, truth, verts, model, fit_masks, recon, dae_model, st, flowlib,
                           correspond, evaluate_template_fit, gt_vertices, timing, progress):
    S = fs.canvas_size
    ids_all = _gt_frame_ids(gt, manifest)
    ids = ids_all[test]
    pairs = T.select_pairs(len(test), st.pair_limit, st.pair_seed)
    tr = manifest.transform
    labels: dict = {}
    sets = {"dense": T.dense_pairs(gt, ids, pairs, tr, S, labels=labels),
            "keypoints": T.keypoint_pairs(gt, ids, pairs, tr)}
    puppet = model.puppet
    faces, vpart = puppet.faces, puppet.vertex_part
    face_layer = vpart[faces[:, 0]]
    vpx = verts.detach().cpu().numpy().astype(np.float64) * S  # (n, V, 2) canvas px

    carriers = {"identity": lambda a, b, p: p,
                "ours": lambda a, b, p: correspond(vpx[a], vpx[b], faces, face_layer, p)}
    for method in st.flow_methods:
        t0 = time.perf_counter()
        flows = {(a, b): flowlib.dense_flow(truth[a], truth[b], method) for a, b in pairs}
        timing[f"{method}_pair_flow_s"] = time.perf_counter() - t0
        _log(f"{method}: flow of {len(pairs)} test-frame pairs in {timing[f'{method}_pair_flow_s']:.1f} s", progress)
        carriers[method] = (lambda fl: lambda a, b, p: flowlib.correspond_flow(None, None, p, flow=fl[(a, b)]))(flows)
    if dae_model is not None:
        from neuralpuppet.eval.baselines.dae import correspond_dae, warp_grids

        grids = warp_grids(dae_model, truth)
        carriers["dae"] = lambda a, b, p: correspond_dae(grids[a], grids[b], p)

    table2 = {"pairs": len(pairs), "pair_seed": st.pair_seed, "alphas": list(T.ALPHAS), "size_L": S,
              "point_sets": {
                  "dense": "character pixels of A on a regular grid (every "
                           f"{max(1.0, S / 32):g} canvas px), their visible part from the ground-truth label "
                           "map, carried to B by that part's true affine map; kept where the same part is "
                           "visible there in B",
                  "keypoints": "the ground truth's named keypoints visible in both A and B"},
              "methods": {}}
    for key in CORR_LABELS:
        if key not in carriers:
            continue
        row = {"label": CORR_LABELS[key]}
        for name, pp in sets.items():
            row[name] = T.pair_pck(pp, carriers[key], S)
        table2["methods"][key] = row

    # the lead's template-fit measures (vertex error, coverage IoU, pairwise PCK on the mesh)
    rest = _rest_px(model)
    truth_v = gt_vertices(rest, vpart, gt.affines[ids], tr)
    true_masks = fs.masks[test].astype(np.float64) / 255.0
    template_fit = evaluate_template_fit(vpx, truth_v, faces, vpart, S, fit_masks, true_masks,
                                         pair_limit=st.pair_limit, seed=st.pair_seed)
    return table2, template_fit


def _summary(table1: dict, table2: dict | None) -> dict:
    out = {"l2": {k: v["l2"] for k, v in table1.items()},
           "l2_ratio_to_reference": {k: v.get("l2_ratio") for k, v in table1.items()}}
    if table2:
        out["pair_pck@0.05_dense"] = {k: v["dense"]["pck@0.05"] for k, v in table2["methods"].items()}
        out["pair_pck@0.05_keypoints"] = {k: v["keypoints"]["pck@0.05"] for k, v in table2["methods"].items()}
    ours = "generated" if "generated" in table1 else "rendered"
    flows = [k for k in ("dis", "tvl1") if k in table1]
    if flows:
        out["ours_l2_beats_flow"] = all(table1[ours]["l2"] < table1[k]["l2"] for k in flows)
        out["ours_rendered_l2_beats_flow"] = all(table1["rendered"]["l2"] < table1[k]["l2"] for k in flows)
        if table2:
            m = table2["methods"]
            out["ours_pck_beats_flow"] = all(m["ours"]["dense"]["pck@0.05"] > m[k]["dense"]["pck@0.05"]
                                             for k in flows if k in m)
    return out


def _clean(obj):
    """JSON-ready: numpy scalars to Python, NaN / inf to None."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


# ---------------------------------------------------------------------------------------------
# pictures
# ---------------------------------------------------------------------------------------------
def _upscale(img: np.ndarray, min_side: int = 96) -> np.ndarray:
    k = max(1, int(math.ceil(min_side / img.shape[0])))
    return img if k == 1 else np.repeat(np.repeat(img, k, 0), k, 1)


def _sheet_indices(n: int, k: int) -> np.ndarray:
    """k test frames spread evenly over the n (always the same for every method)."""
    return np.unique(np.linspace(0, n - 1, min(n, k)).round().astype(int))


def _composite_in_frames(run_dir: Path, wild: dict, model, verts, test, k: int):
    """Runs in the wild: ([(name, original, composite)], note) for k test frames.

    The original footage is read from where training read it (``config.json``'s
    ``wild.source``); when it has moved, the sheet is skipped and the note says so.
    """
    import torch

    from neuralpuppet.wild.crops import composite_into
    from neuralpuppet.wild.data import load_run_crops, read_raw_frames

    rec = load_run_crops(run_dir)
    source = wild.get("source")
    if rec is None or not source or not Path(source).exists():
        return None, f"original footage not found ({source}): no composites"
    sel = [int(test[i]) for i in _sheet_indices(len(test), k)]
    raw = read_raw_frames(source)
    if len(raw) != len(rec.transforms):
        return None, f"{source} now has {len(raw)} frames, the run was cropped from {len(rec.transforms)}: no composites"
    pos = {int(t): j for j, t in enumerate(test)}
    with torch.no_grad():
        rgba = model.renderer(verts[[pos[i] for i in sel]].to(model.device), model.canvas_size,
                              background=None).rgba.permute(0, 2, 3, 1).cpu().numpy()  # premultiplied
    out = [(raw[i][0], raw[i][1], composite_into(raw[i][1], rgba[j], rec.transforms[i])) for j, i in enumerate(sel)]
    return out, f"{len(out)} test frames composited back into {source}"


def report_images(ev: Evaluation) -> dict[str, tuple[str, np.ndarray]]:
    """file name -> (caption, (H, W, 3) uint8): the report's pictures."""
    from neuralpuppet.data.contact import contact_sheet

    sel = _sheet_indices(len(ev.truth), ev.results["settings"]["sheet_frames"])
    t1 = ev.results["table1"]
    out = {}
    keys = [k for k in METHOD_LABELS if k in ev.recon]
    # side by side, as the paper's Figure 3: one row per frame, one column per method
    tiles, labels = [], []
    for i in sel:
        tiles.append(_upscale(ev.truth[i]))
        labels.append(ev.names[i])
        for k in keys:
            tiles.append(_upscale(ev.recon[k][i]))
            labels.append(f"{k} {t1[k]['per_frame_l2'][i]:.0f}")
    out["sheet_compare.png"] = ("Test frames (first column) and each method's reconstruction; the number is "
                                "the frame's L2. Columns: input, " + ", ".join(keys) + ".",
                                contact_sheet(tiles, columns=len(keys) + 1, labels=labels))
    out["sheet_input.png"] = ("The test frames shown on every sheet.",
                              contact_sheet([_upscale(ev.truth[i]) for i in sel], labels=[ev.names[i] for i in sel]))
    for k in keys:
        out[f"sheet_{k}.png"] = (f"{METHOD_LABELS[k]}: the same test frames (label: frame, L2).",
                                 contact_sheet([_upscale(ev.recon[k][i]) for i in sel],
                                               labels=[f"{ev.names[i]} {t1[k]['per_frame_l2'][i]:.0f}" for i in sel]))
    ours = ev.results["worst_frames"][0]["method"] if ev.results["worst_frames"] else "rendered"
    tiles, labels = [], []
    idx = {n: i for i, n in enumerate(ev.names)}
    for w in ev.results["worst_frames"]:
        i = idx[w["frame"]]
        diff = np.abs(ev.recon[ours][i].astype(np.int16) - ev.truth[i].astype(np.int16)).max(-1).astype(np.uint8)
        tiles += [_upscale(ev.truth[i]), _upscale(ev.recon[ours][i]), _upscale(255 - diff)]
        labels += [w["frame"], f"ours {w['l2']:.0f}", "|difference|"]
    out["sheet_worst.png"] = (f"The five test frames ours ({ours}) reconstructs worst: input, ours, "
                              "absolute difference (dark = large).", contact_sheet(tiles, columns=3, labels=labels))
    if ev.in_frame:
        tiles, labels = [], []
        for name, orig, comp in ev.in_frame:
            tiles += [_upscale(orig), _upscale(comp)]
            labels += [name, "ours, in the frame"]
        out["sheet_in_frame.png"] = ("In the wild: test frames of the original footage and ours rendered back into "
                                     "them through each crop's transform.", contact_sheet(tiles, columns=2, labels=labels))
    return out


def _png_bytes(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


# ---------------------------------------------------------------------------------------------
# text
# ---------------------------------------------------------------------------------------------
def _f(v, fmt="{:.1f}") -> str:
    return "n/a" if v is None else fmt.format(v)


def _pct(v) -> str:
    return "n/a" if v is None else f"{100 * v:.1f}"


def markdown_tables(results: dict) -> str:
    """Tables 1 and 2 (and the template fit) as markdown."""
    S = results["canvas_size"]
    lines = [f"### Table 1: reconstruction of the {len(results['test_frames'])} test frames ({S} x {S})", "",
             "| Method | L2 | L2 / unwarped | MSE | PSNR (dB) |", "|---|---:|---:|---:|---:|"]
    for k, row in results["table1"].items():
        lines.append(f"| {row['label']} | {_f(row['l2'])} | {_f(row.get('l2_ratio'), '{:.3f}')} | "
                     f"{_f(row['mse'])} | {_f(row['psnr'], '{:.2f}')} |")
    lines += ["", "PWC-Net: not available here (see notes).", ""]
    t2 = results.get("table2")
    if t2:
        for name, title in (("dense", "dense character points"), ("keypoints", "named keypoints")):
            lines += [f"### Table 2{'a' if name == 'dense' else 'b'}: PCK (%) between {t2['pairs']} ordered pairs "
                      f"of test frames, {title}", "",
                      "| Method | PCK@0.1 | PCK@0.05 | PCK@0.025 | mean error (px) | points |",
                      "|---|---:|---:|---:|---:|---:|"]
            for k, row in t2["methods"].items():
                r = row[name]
                lines.append(f"| {row['label']} | {_pct(r['pck@0.1'])} | {_pct(r['pck@0.05'])} | "
                             f"{_pct(r['pck@0.025'])} | {_f(r['mean_error_px'], '{:.2f}')} | {r['points']} |")
            lines.append("")
    else:
        lines += ["### Table 2: correspondences", "",
                  "Not computed: these frames have no ground truth (pass --ground-truth DIR, a folder "
                  "with ground_truth.json).", ""]
    tf = results.get("template_fit")
    if tf:
        lines += ["### Template fit against the ground truth (ours)", "",
                  f"- mean vertex error {tf['vertex_error_px']:.2f} px ({tf['vertex_error_pct']:.2f} % of L)",
                  f"- per-vertex PCK@0.1 / 0.05 / 0.025: {_pct(tf['pck_01'])} / {_pct(tf['pck_005'])} / "
                  f"{_pct(tf['pck_0025'])} %",
                  f"- coverage IoU {tf.get('iou', float('nan')):.3f}",
                  f"- pairwise PCK of mesh vertices visible in A: {_pct(tf.get('pair_pck_01'))} / "
                  f"{_pct(tf.get('pair_pck_005'))} / {_pct(tf.get('pair_pck_0025'))} %", ""]
    return "\n".join(lines)


def _notes(results: dict) -> list[str]:
    S = results["canvas_size"]
    notes = [
        "**L2** (Table 1): " + results["l2_definition"],
        "**Reconstructions.** Ours, rendered: the puppet posed by the deformation network "
        f"(refine steps {results['ours']['refine_steps']}) and rendered; ours, generated: that rendering "
        "through the refinement network (when the run has one). Unwarped reference: the frame the puppet "
        "was built from, placed on the canvas like a frame. Flow: the reference warped backward to each "
        "test frame, `reference[p + flow(frame -> reference)[p]]`. DAE: a deforming autoencoder "
        "(Shu et al. 2018) trained here on the same training frames at the same size.",
        "**PCK** (Table 2): a point of A carried to B is correct within alpha * L of the truth, "
        f"L = max(width, height) = {S} px. Ours: located on A's fitted mesh (top-most triangle, barycentric "
        "coordinates) and carried with the same coordinates to B's fitted mesh. Flow: `q + flow(A -> B)(q)`, "
        "the flow of the pair itself. DAE: A's sampling-grid position of the point, matched to the nearest "
        "pixel of B with the same template position. Points a method cannot carry count as wrong.",
        "**PWC-Net.** " + PWC_NOTE + " The paper's numbers are quoted below for context only: its L2 unit "
        "and image size are not stated, so they are not comparable with these in absolute terms.",
    ]
    dae = results["baselines"].get("dae")
    if dae:
        notes.append(f"**DAE budget.** {dae['steps']} steps of batch {dae['batch_size']} in {dae['seconds']:.0f} s "
                     f"(ours: {results['ours']['deform_steps']} steps"
                     + (f" in {results['ours']['deform_train_seconds']:.0f} s" if results['ours']['deform_train_seconds'] else "")
                     + f"); final training L1 {dae['final_train_l1']:.4f}.")
    return notes


def _paper_md() -> str:
    p1, p2 = T.PAPER_TABLE1, T.PAPER_TABLE2
    lines = ["| Paper Table 1 | " + " | ".join(p1["columns"]) + " |", "|---" + "|---:" * len(p1["columns"]) + "|"]
    for k in ("Rendered", "Generated", "PWC-Net", "DAE"):
        lines.append(f"| {k} | " + " | ".join(f"{v:.1f}" for v in p1[k]) + " |")
    lines += ["", "| Paper Table 2 | PCK@0.1 | PCK@0.05 | PCK@0.025 |", "|---|---:|---:|---:|"]
    for k in ("Ours", "UCN", "PWC-Net"):
        lines.append(f"| {k} | " + " | ".join(f"{v:.2f}" for v in p2[k]) + " |")
    return "\n".join(lines)


def render_markdown(results: dict, images: dict[str, tuple[str, np.ndarray]]) -> str:
    s = results["summary"]
    head = [f"# Evaluation of `{results['run']}`", "",
            f"{len(results['test_frames'])} test frames (of {len(results['test_frames']) + results['train_frames']}), "
            f"{results['canvas_size']} x {results['canvas_size']} canvas; frames `{results['frames_source']}`; "
            f"ground truth: {('`' + results['ground_truth'] + '`') if results['ground_truth'] else 'none'}.", ""]
    if "ours_l2_beats_flow" in s:
        head += [f"Ours beats the flow baselines on L2: **{'yes' if s['ours_l2_beats_flow'] else 'no'}**"
                 + (f"; on pair PCK@0.05 (dense): **{'yes' if s['ours_pck_beats_flow'] else 'no'}**"
                    if "ours_pck_beats_flow" in s else "") + ".", ""]
    body = [markdown_tables(results), "## Pictures", ""]
    for name, (caption, _) in images.items():
        body += [f"![{name}]({name})", "", f"*{caption}*", ""]
    body += ["## Notes", ""] + [f"- {n}" for n in _notes(results)] + ["", "## The paper's numbers (context)", "",
                                                                        _paper_md(), ""]
    return "\n".join(head + body)


def _md_to_html(md: str, images: dict[str, tuple[str, np.ndarray]]) -> str:
    """A small converter for the markdown this module writes (headings, tables, lists, images)."""
    import re

    def inline(t: str) -> str:
        t = html.escape(t, quote=False)
        t = re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", t)
        t = re.sub(r"`(.+?)`", r"<code>\1</code>", t)
        t = re.sub(r"(?<![\w*])\*(\S(?:.*?\S)?)\*(?![\w*])", r"<i>\1</i>", t)
        return t

    out, lines, i = [], md.split("\n"), 0
    while i < len(lines):
        ln = lines[i]
        if ln.startswith("#"):
            level = len(ln) - len(ln.lstrip("#"))
            out.append(f"<h{level}>{inline(ln[level:].strip())}</h{level}>")
        elif ln.startswith("|"):
            rows = []
            while i < len(lines) and lines[i].startswith("|"):
                rows.append([c.strip() for c in lines[i].strip("|").split("|")])
                i += 1
            out.append("<table><tr>" + "".join(f"<th>{inline(c)}</th>" for c in rows[0]) + "</tr>")
            for r in rows[2:]:
                out.append("<tr>" + "".join(f"<td>{inline(c)}</td>" for c in r) + "</tr>")
            out.append("</table>")
            continue
        elif ln.startswith("- "):
            out.append("<ul>")
            while i < len(lines) and lines[i].startswith("- "):
                out.append(f"<li>{inline(lines[i][2:])}</li>")
                i += 1
            out.append("</ul>")
            continue
        elif m := re.match(r"!\[(.*?)\]\((.*?)\)", ln):
            name = m.group(2)
            data = base64.b64encode(_png_bytes(images[name][1])).decode("ascii")
            out.append(f'<p><img alt="{html.escape(name)}" src="data:image/png;base64,{data}"></p>')
        elif ln.strip():
            out.append(f"<p>{inline(ln)}</p>")
        i += 1
    style = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;line-height:1.4}"
             "table{border-collapse:collapse;margin:0.5em 0}td,th{border:1px solid #bbb;padding:3px 8px}"
             "td{text-align:right}td:first-child{text-align:left}img{max-width:100%;image-rendering:pixelated}"
             "code{background:#f3f3f3}")
    return ("<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>neuralpuppet evaluation</title>"
            f"<style>{style}</style></head><body>\n" + "\n".join(out) + "\n</body></html>\n")


def write_report(ev: Evaluation, out_dir: str | Path) -> dict[str, Path]:
    """Write report.md, report.html (self-contained), results.json and the sheets into ``out_dir``."""
    from neuralpuppet.utils.io import atomic_path, write_image, write_json

    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"{out_dir}: exists and is not a folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    images = report_images(ev)
    paths = {}
    for name, (_, img) in images.items():
        paths[name] = write_image(out_dir / name, img)
    md = render_markdown(ev.results, images)
    with atomic_path(out_dir / "report.md") as tmp:
        tmp.write_text(md)
    with atomic_path(out_dir / "report.html") as tmp:
        tmp.write_text(_md_to_html(md, images))
    paths["report.md"] = out_dir / "report.md"
    paths["report.html"] = out_dir / "report.html"
    paths["results.json"] = write_json(out_dir / "results.json", ev.results)
    return paths


__all__ = ["EvalSettings", "Evaluation", "evaluate_run", "write_report", "load_run_frames", "find_ground_truth",
           "reference_on_canvas", "markdown_tables", "report_images", "METHOD_LABELS", "CORR_LABELS"]
