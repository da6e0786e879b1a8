"""Evaluate a trained run on its held-out test frames against the paper's baselines (Tables 1, 2).

``evaluate_run`` gathers every number; :mod:`neuralpuppet.eval.report` writes them as a report.

The protocol (honest by default):

* the test frames are the run's test split minus every frame that copies a training frame or
  an earlier test frame (:func:`~neuralpuppet.data.split.duplicate_groups`), and minus any
  frame that shows the puppet's reference; how many were left out is reported
  (``keep_duplicates`` keeps them);
* Table 1 (reconstruction): ours rendered (and generated), the unwarped reference frame, the
  reference warped to each frame with DIS and TV-L1 optical flow, a deforming autoencoder
  trained on the same training frames; per image the L2 norm (0..255 units) and the sum of
  squared errors (0..1 units), each averaged over the frames, with ratios to the unwarped
  reference's (a ratio of norms is not a ratio of squares, so both are given);
* correspondences (Table 2), when ground truth is found (any format of
  :mod:`neuralpuppet.data.truth`): reference -> frame and between test pairs, PCK at
  alpha = 0.1, 0.05, 0.025 (:mod:`neuralpuppet.eval.correspondence`), for ours, the point
  left where it is (rest pose / no motion), the flows and the DAE.

Ours is fitted with the run's default test-time fit (``EvalSettings.fit_mode`` and
``fit_steps``); when that is more than the network alone, the network alone is reported
beside it (keys ending ``_net``).
"""

from __future__ import annotations

import json
import sys
import time
import warnings
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from neuralpuppet.deform.config import TrainConfig
from neuralpuppet.deform.fit_settings import DEFAULT_FIT, FitSettings
from neuralpuppet.errors import InputError
from neuralpuppet.eval import correspondence as C
from neuralpuppet.eval import tables as T
from neuralpuppet.utils import run_folder

if TYPE_CHECKING:
    from neuralpuppet.deform.stage import DeformationModel

RESULTS_FORMAT = "neuralpuppet.evaluation"
RESULTS_VERSION = 2

# Table 1 rows, in display order: key -> label
METHOD_LABELS = {
    "reference": "Unwarped reference frame",
    "dis": "Reference + OpenCV DIS flow",
    "tvl1": "Reference + TV-L1 flow",
    "dae": "Deforming autoencoder (DAE)",
    "rendered_net": "Ours, rendered (network alone)",
    "generated_net": "Ours, generated (network alone)",
    "rendered": "Ours, rendered",
    "generated": "Ours, generated",
}
# correspondence rows: key -> label
CORR_LABELS = {
    "identity": "No motion (rest pose: the point stays put)",
    "dis": "OpenCV DIS flow",
    "tvl1": "TV-L1 flow",
    "dae": "DAE, through its template space",
    "ours_net": "Ours, network alone",
    "ours": "Ours, through the template",
}
PWC_NOTE = ("PWC-Net (the paper's flow baseline) is not run here: its trained weights cannot be "
            "obtained on this machine. OpenCV's DIS and TV-L1 flow stand in for it.")
TEMPLATE_POINTS = 300

OUTLINE_SNAP = 0.02
"""Between pairs, a point of frame A that A's fitted mesh just misses (a hand tip, an outline
pixel) is carried by the nearest triangle when it lies within this fraction of L of it
(:func:`~neuralpuppet.geometry.locate.correspond`); ``pairs_strict`` keeps ours' figures
without it."""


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
        fit_mode, fit_steps: the test-time fit of ours
            (:class:`~neuralpuppet.deform.fit_settings.FitSettings`; default the one every
            command uses, :data:`~neuralpuppet.deform.fit_settings.DEFAULT_FIT`).
        keep_duplicates: keep test frames that copy a training frame (or each other).
        template_points: about this many template points on a rig's reference frame.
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
    fit_mode: str = DEFAULT_FIT.mode
    fit_steps: int = DEFAULT_FIT.steps
    keep_duplicates: bool = False
    template_points: int = TEMPLATE_POINTS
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
        if self.dae_seconds is not None and not self.dae_seconds > 0:
            raise InputError(f"--dae-seconds must be positive, got {self.dae_seconds}")
        if self.pair_limit < 1:
            raise InputError(f"--pair-limit must be at least 1, got {self.pair_limit}")
        FitSettings(self.fit_mode, self.fit_steps)  # validates both
        if self.template_points < 1:
            raise InputError(f"template_points must be at least 1, got {self.template_points}")
        if self.sheet_frames < 1:
            raise InputError(f"sheet_frames must be at least 1, got {self.sheet_frames}")

    @property
    def fit(self) -> FitSettings:
        return FitSettings(self.fit_mode, self.fit_steps)

    @property
    def network_only(self) -> bool:
        return self.fit.network_only


@dataclass
class Evaluation:
    """What ``evaluate_run`` found: ``results`` (JSON-ready) and the images for the report.

    Attributes:
        results: every number (see results.json).
        truth: (n, S, S, 3) uint8 test frames.
        recon: method key -> (n, S, S, 3) uint8 reconstructions of the test frames.
        names: (n,) test-frame names.
        fits: (n, V, 2) float64 ours' fitted vertices, canvas pixels.
        mesh: the puppet's faces, vertex parts and joints, to draw ``fits``.
        in_frame: runs in the wild only: [(name, original frame, ours composited into it)].
    """

    results: dict
    truth: np.ndarray
    recon: dict[str, np.ndarray]
    names: list[str]
    fits: np.ndarray | None = field(default=None, repr=False)
    in_frame: list | None = field(default=None, repr=False)
    #: (faces (F, 3), vertex_part (V,), joints (J, 2)) of the puppet, to draw the fits
    mesh: tuple | None = field(default=None, repr=False)
    #: (n, S, S) bool, the pixels of each test frame that ours' fit leaves unexplained
    unexplained: np.ndarray | None = field(default=None, repr=False)


# ---------------------------------------------------------------------------------------------
# inputs
# ---------------------------------------------------------------------------------------------
_LOAD_KEYS = ("canvas_size", "background", "sheet_grid", "margin", "fit", "max_frames")


def load_run_frames(manifest, frames: str | Path | None = None):
    """The run's frames on its canvas, checked against its manifest.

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


def find_truth(manifest, frames: str | Path | None = None, ground_truth: str | Path | None = None):
    """The ground truth for the run's frames: ``(Truth or None, note)``.

    Given ``ground_truth`` (a file, or a folder holding ground_truth.json), it is used;
    otherwise ground_truth.json is looked for in the frames folder and in its parent. A file
    of none of the known formats is a warning (Table 1 alone), never an error.
    """
    from neuralpuppet.data.truth import (
        GROUND_TRUTH_NAME,
        UnknownTruthFormat,
        load_truth,
    )

    if ground_truth is not None:
        candidates = [Path(ground_truth)]
    else:
        src = Path(frames) if frames is not None else Path(manifest.source)
        candidates = [f for f in (src, src.parent) if (f / GROUND_TRUTH_NAME).is_file()][:1]
    if not candidates:
        return None, "no ground truth found beside the frames (pass --ground-truth)"
    try:
        truth = load_truth(candidates[0])
    except UnknownTruthFormat as exc:
        warnings.warn(f"{exc}; reporting Table 1 alone", stacklevel=2)
        return None, str(exc)
    return truth, f"{truth.path} ({truth.kind})"


#: results.json's names of ours' test-time fit before issue 33 (``refine`` meant the fit there)
OLD_FIT_KEYS = {"refine": "fit_mode", "refine_steps": "fit_steps"}


def results_fit(ours: dict) -> FitSettings:
    """The test-time fit recorded in a results.json's ``ours`` entry, under its names
    (``fit_mode``, ``fit_steps``) or those of evaluations written before (``refine``,
    ``refine_steps``)."""
    ours = {OLD_FIT_KEYS.get(k, k): v for k, v in ours.items()}
    return FitSettings(ours.get("fit_mode", DEFAULT_FIT.mode), int(ours.get("fit_steps", DEFAULT_FIT.steps)))


def excluded_test_frames(manifest, fs, reference_image: np.ndarray) -> dict[int, str]:
    """Test frames that must not count in the headline figures: frame index -> why.

    A test frame that shows the puppet's reference, or copies a training frame or an earlier test
    frame (RMS difference at most :data:`~neuralpuppet.data.split.DUPLICATE_RMS`; the split's own
    rule, :func:`~neuralpuppet.data.split.copies_in_test`, checked again on the frames as they load
    now: manifests written before the honest split record no duplicates)."""
    from neuralpuppet.data.split import copies_in_test, duplicate_groups, matching_frames

    groups = duplicate_groups(fs.images)
    ref = set(matching_frames(fs.images, reference_image).tolist())
    train = {int(i) for i in manifest.train}
    copies = copies_in_test(groups, manifest.train, [t for t in manifest.test if int(t) not in ref])
    out: dict[int, str] = {}
    for t in manifest.test:
        t = int(t)
        if t in ref:
            out[t] = "shows the puppet's reference frame"
        elif t in copies:
            out[t] = f"copies {'training' if copies[t] in train else 'test'} frame {fs.names[copies[t]]}"
    return out


def _log(msg: str, progress: bool) -> None:
    if progress:
        print(msg, file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------
# ground truth -> track sets on the test frames
# ---------------------------------------------------------------------------------------------
def truth_track_sets(truth, manifest, puppet, names: list[str], reference_names: list[str],
                     count: int = TEMPLATE_POINTS) -> tuple[list[tuple[str, C.TrackSet]], list[str]]:
    """The ground truth as track sets on the evaluated frames (canvas pixels), and notes.

    Rigs give template points on the puppet's reference frame (and synth characters also
    their named keypoints); point tracks give their points, with the reference frame's
    annotation as the template where there is one.

    Raises:
        InputError: a rig whose parts are not the puppet's, frames of another size, a
            reference frame the rig does not have, or point tracks with a part the puppet
            lacks or a point far outside its frame (:func:`~neuralpuppet.data.truth.check_tracks`).
    """
    from neuralpuppet.data.truth import check_tracks, match_parts, rig_tracks

    tr = manifest.transform
    notes: list[str] = []
    out: list[tuple[str, C.TrackSet]] = []
    pidx = {n: i for i, n in enumerate(puppet.part_names)}

    def to_canvas(xy):
        flat = np.asarray(xy, float).reshape(-1, 2)
        return tr.to_canvas(flat).reshape(np.shape(xy))

    def on_frames(tracks, label, template=None):
        xy, vis = tracks.for_frames(names)
        if not vis.any():
            notes.append(f"{label}: no annotated point on the test frames")
            return
        parts = np.asarray([pidx.get(p, -1) if p is not None else -1 for p in tracks.parts], np.int64)
        tmpl = template if template is not None else tracks.template
        out.append((label, C.TrackSet(tracks.names, to_canvas(xy), vis,
                                      None if tmpl is None else to_canvas(tmpl), parts, label)))

    if truth.rig is not None:
        rig = truth.rig
        match_parts(rig.part_names, puppet.part_names, str(truth.path))
        sizes = {tuple(s) for s in manifest.source_sizes}
        if sizes != {tuple(rig.image_size)}:
            raise InputError(f"{truth.path}: ground truth is for {rig.image_size[0]}x{rig.image_size[1]} frames, "
                             f"the run's are {', '.join(f'{w}x{h}' for w, h in sorted(sizes))}")
        missing = [n for n in names if Path(n).name not in {Path(f).name for f in rig.frame_names}]
        if missing:
            raise InputError(f"{truth.path}: has no frame named {missing[0]} (is it the ground truth of these frames?)")
        if rig.reference_frame is not None or reference_names:
            have = [n for n in reference_names if Path(n).name in {Path(f).name for f in rig.frame_names}]
            if have:
                rig = replace(rig, reference_frame=Path(have[0]).name)
            elif rig.reference_frame is not None:
                raise InputError(f"{truth.path}: the puppet's reference frame is not one of the ground truth's frames "
                                 "(build the puppet from a frame of the footage so that template points can be placed)")
        tracks = rig_tracks(rig, count=count)
        on_frames(tracks, f"template points ({len(tracks.names)} on a grid over the reference frame)")
    if truth.tracks is not None:
        tk = truth.tracks
        # a part the puppet lacks, or a point far outside its frame: one line, not a part -1
        check_tracks(tk, puppet.part_names, dict(zip(manifest.names, manifest.source_sizes)))
        template = tk.template
        for n in reference_names:
            i = tk.frame_index(n)
            if i is not None and tk.visible[i].any():
                template = np.where(tk.visible[i][:, None], tk.xy[i], np.nan)
                break
        if template is None:
            notes.append(f"{tk.kind}: the reference frame is not annotated: no reference -> frame figure")
        on_frames(tk, f"named points ({tk.kind}, {len(tk.names)})", template)
    return out, notes


def locate_template(rest_px: np.ndarray, faces: np.ndarray, face_part: np.ndarray, template: np.ndarray,
                    parts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where template points lie on the puppet's rest mesh: (P,) face, (P, 3) barycentric.

    A point of a known part is placed on that part's triangles (the nearest one if it falls
    just outside the part's mesh); a point of unknown part on the top-most triangle there.
    """
    from neuralpuppet.geometry.locate import locate_nearest, locate_points

    P = len(template)
    face = np.full(P, -1, np.int64)
    bary = np.zeros((P, 3))
    ok = np.isfinite(template).all(-1)
    for k in np.unique(parts[ok]):
        rows = np.nonzero(ok & (parts == k))[0]
        if k < 0:
            f, b = locate_points(rest_px, faces, face_part, template[rows])
            miss = f < 0
            if miss.any():
                f2, b2, _ = locate_nearest(rest_px, faces, template[rows[miss]])
                f[miss], b[miss] = f2, b2
        else:
            sel = np.nonzero(face_part == k)[0]
            f, b, _ = locate_nearest(rest_px, faces[sel], template[rows])
            f = np.where(f >= 0, sel[np.maximum(f, 0)], -1)
        face[rows], bary[rows] = f, b
    return face, bary


# ---------------------------------------------------------------------------------------------
# the evaluation
# ---------------------------------------------------------------------------------------------
def evaluate_run(run_dir: str | Path, frames: str | Path | None = None, ground_truth: str | Path | None = None,
                 settings: EvalSettings | None = None, progress: bool = False) -> Evaluation:
    """Tables 1 and 2 for a trained run, on its test split.

    The stages: the run and its honest test frames (:func:`_honest_test`), ours fitted and
    rendered (:func:`_fit_ours`), how well the fits explain the frames, the flow and DAE
    baselines (:func:`_flow_reconstructions`, :func:`_dae_baseline`), Table 1, the
    correspondences (Table 2, with ground truth) and the record (:func:`_results_record`).

    Args:
        run_dir: a run folder from ``neuralpuppet train``.
        frames: the run's frames, if they moved since training.
        ground_truth: a ground-truth file or a folder with ground_truth.json (default: found
            beside the frames).
        settings: what to run.

    Raises:
        CheckpointError: the run has no trained model.
        InputError: frames or ground truth that do not match the run.
    """
    from neuralpuppet.data.split import read_manifest
    from neuralpuppet.deform.stage import read_run_config
    from neuralpuppet.pipeline import Pipeline

    st = settings or EvalSettings()
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputError(f"{run_dir}: run folder not found")
    t_start = time.perf_counter()
    pipe = Pipeline(run_dir, device=st.device)
    model = pipe.model
    manifest = read_manifest(run_dir)
    fs = load_run_frames(manifest, frames)
    truth_src, truth_note = find_truth(manifest, frames, ground_truth)
    S = fs.canvas_size
    if S != model.canvas_size:
        raise InputError(f"frames load on a {S} canvas but the run's model expects {model.canvas_size}")
    bg = tuple(int(c) for c in fs.background)
    ref_img = reference_on_canvas(model.puppet, model.transform, model.source_size, bg)
    test, excluded = _honest_test(run_dir, manifest, fs, ref_img, st, progress)
    cfg = read_run_config(run_dir)
    train = manifest.train
    truth = np.ascontiguousarray(fs.images[test])  # (n, S, S, 3)
    names = [fs.names[i] for i in test]
    timing: dict[str, float] = {}

    fits, recon, fit_masks, (images, masks, x, m) = _fit_ours(pipe, fs, test, ref_img, truth, st, timing, progress)
    verts = fits["ours"][1]
    explanation = _explain(model, verts, x, m, images, masks, train)
    if explanation.flagged.any():
        _log(f"explained: {int(explanation.flagged.sum())} of {len(test)} test frames flagged as not explained by the "
             f"puppet (more than {100 * explanation.limit:.0f} % of the figure unexplained): "
             + ", ".join(names[i] for i in np.nonzero(explanation.flagged)[0]), progress)
    in_frame, in_frame_note = None, None
    if "wild" in cfg:
        in_frame, in_frame_note = _composite_in_frames(run_dir, cfg["wild"], model, verts, test, st.sheet_frames)
        _log(f"in the wild: {in_frame_note}", progress)
    _flow_reconstructions(recon, ref_img, truth, bg, st, timing, progress)
    dae_info, dae_model = _dae_baseline(recon, fs.images[train], truth, cfg, S, st, timing, progress)

    # ---- Table 1
    per_frame = {k: T.l2_metrics(v, truth) for k, v in recon.items()}
    table1 = T.table1_rows(per_frame, METHOD_LABELS)
    ours_key = "generated" if "generated" in recon else "rendered"
    worst = T.worst_frames(per_frame[ours_key]["l2"], 5)

    # ---- correspondences
    corr, template_fit = None, None
    if truth_src is not None:
        vpx = {k: v.detach().cpu().numpy().astype(np.float64) * S for k, (_, v) in fits.items()}
        corr = _correspondences(truth_src, manifest, fs, model, test, names, truth, ref_img, vpx, dae_model, st,
                                timing, progress, flagged=explanation.flagged)
        template_fit = _template_fit(corr, fit_masks, fs.masks[test], "ours")
        if "ours_net" in fits:
            template_fit["net"] = _template_fit(corr, fit_masks, fs.masks[test], "ours_net")

    results = _results_record(run_dir, frames, manifest, fs, cfg, st, truth_src, truth_note, names, excluded, recon)
    results.update({
        "table1": table1,
        "correspondence": corr,
        "template_fit": template_fit,
        "summary": _summary(table1, corr),
        "explained": _explained_record(explanation, names),
        "worst_frames": [{"frame": names[i], "l2": float(per_frame[ours_key]["l2"][i]), "method": ours_key}
                         for i in worst],
        "baselines": {"flow": {"methods": list(st.flow_methods),
                               "reconstruction": "reference[p + flow(frame -> reference)[p]] (backward warp, "
                                                 "bilinear, outside = background)",
                               "correspondence": "q + flow(A -> B)(q), flow bilinearly interpolated; from the "
                                                 "reference: the flow reference -> frame"},
                      "dae": dae_info, "pwc_net": PWC_NOTE},
        "paper": {"table1": T.PAPER_TABLE1, "table2": T.PAPER_TABLE2},
        "in_the_wild": None if "wild" not in cfg else {"note": in_frame_note, "crops": cfg["wild"].get("crops")},
        "settings": asdict(st),
        "timing_s": {**timing, "total": time.perf_counter() - t_start},
    })
    pup = model.puppet
    return Evaluation(_clean(results), truth, recon, names, fits=vpx_of(fits, S), in_frame=in_frame,
                      mesh=(pup.faces, pup.vertex_part, pup.joints), unexplained=explanation.unexplained_map)


def _honest_test(run_dir: Path, manifest, fs, ref_img: np.ndarray, st: EvalSettings, progress: bool):
    """The test frames that count (:func:`excluded_test_frames` left out unless
    ``keep_duplicates``), as an int64 array, and the excluded ones (frame -> why)."""
    if len(manifest.test) == 0:
        raise InputError(f"{run_dir}: the run's test split is empty")
    excluded = excluded_test_frames(manifest, fs, ref_img)
    test = np.asarray([t for t in manifest.test if st.keep_duplicates or int(t) not in excluded], np.int64)
    if len(test) == 0:
        raise InputError(f"{run_dir}: every test frame copies a training frame; nothing honest is left to "
                         "evaluate (pass --keep-duplicates to score them anyway)")
    if excluded:
        _log(f"split: {len(excluded)} of {len(manifest.test)} test frames copy another frame "
             + ("(kept: --keep-duplicates)" if st.keep_duplicates else "and are left out"), progress)
    return test, excluded


def _fit_ours(pipe, fs, test: np.ndarray, ref_img: np.ndarray, truth: np.ndarray, st: EvalSettings, timing: dict,
              progress: bool):
    """Ours on the test frames: the default test-time fit, and the network alone when that is more.

    Returns:
        fits: "ours" (and "ours_net") -> (rendered (n, 3, S, S), vertices (n, V, 2));
        recon: the reconstructions so far, (n, S, S, 3) uint8: the unwarped reference, ours
            rendered and, with a refinement stage, generated;
        fit_masks: key of ``fits`` -> (n, S, S) the fits' coverage;
        (images, masks, x, m): every frame's tensors and the test frames'.
    """
    import torch

    from neuralpuppet.data.frames import to_tensor
    from neuralpuppet.pipeline import render_fits
    from neuralpuppet.utils.images import to_uint8

    model = pipe.model
    t0 = time.perf_counter()
    images, masks = to_tensor(fs)
    x, m = images[torch.as_tensor(test)], masks[torch.as_tensor(test)]
    fits = {}
    rendered, verts = render_fits(model, x, m, fit=st.fit)
    fits["ours"] = (rendered, verts)
    timing["ours_s"] = time.perf_counter() - t0
    if not st.network_only:
        t1 = time.perf_counter()
        fits["ours_net"] = render_fits(model, x, m, fit=FitSettings("none", 0))
        timing["ours_net_s"] = time.perf_counter() - t1
    recon = {"reference": np.broadcast_to(ref_img, truth.shape).copy()}
    fit_masks = {}
    for key, (rend, v) in fits.items():
        suffix = "" if key == "ours" else "_net"
        recon["rendered" + suffix] = to_uint8(rend)
        with torch.no_grad():
            fit_masks[key] = torch.cat([model.render(v[i:i + 16].to(model.device)).mask[:, 0].cpu()
                                        for i in range(0, len(v), 16)]).numpy()
        if pipe.generator is not None:
            from neuralpuppet.refine.stage import refine_images

            with torch.no_grad():
                recon["generated" + suffix] = np.concatenate([
                    to_uint8(refine_images(pipe.generator, rend[i:i + 16].to(model.device)))
                    for i in range(0, len(rend), 16)])
    _log(f"ours: fitted {len(test)} test frames in {timing['ours_s']:.1f} s "
         f"({st.fit.describe()})", progress)
    return fits, recon, fit_masks, (images, masks, x, m)


def _flow_reconstructions(recon: dict, ref_img: np.ndarray, truth: np.ndarray, bg, st: EvalSettings, timing: dict,
                          progress: bool) -> None:
    """The flow baselines: the reference warped to each test frame, into ``recon[method]``."""
    from neuralpuppet.eval.baselines import flow as flowlib

    for method in st.flow_methods:
        t0 = time.perf_counter()
        recon[method] = flowlib.reconstruct_from_reference(ref_img, truth, method, background=bg)
        timing[f"{method}_reconstruction_s"] = time.perf_counter() - t0
        _log(f"{method}: warped the reference to {len(truth)} frames in {timing[f'{method}_reconstruction_s']:.1f} s",
             progress)


def _dae_baseline(recon: dict, train_images: np.ndarray, truth: np.ndarray, cfg: dict, S: int, st: EvalSettings,
                  timing: dict, progress: bool):
    """The deforming autoencoder trained on the training frames (with the run's steps and batch
    size unless set), its reconstructions into ``recon["dae"]``: (record, model), or (None, None)."""
    if not st.dae:
        return None, None
    from neuralpuppet.eval.baselines.dae import DAEConfig, reconstruct, train_dae

    steps = st.dae_steps or int(cfg.get("train", {}).get("steps", TrainConfig.steps))
    bs = st.dae_batch_size or int(cfg.get("train", {}).get("batch_size", TrainConfig.batch_size))
    _log(f"dae: training {steps} steps (batch {bs}) on {len(train_images)} training frames", progress)
    dae_model = train_dae(train_images, steps, seed=st.seed, device=st.device,
                          config=DAEConfig(size=S, batch_size=bs), seconds=st.dae_seconds, progress=progress)
    recon["dae"] = reconstruct(dae_model, truth)
    timing["dae_train_s"] = float(dae_model.train_seconds)
    last = dae_model.history[-1]
    return {"steps": len(dae_model.history), "steps_requested": steps, "batch_size": bs,
            "seconds": float(dae_model.train_seconds), "final_train_l1": last["rec_l1"],
            "config": asdict(dae_model.config)}, dae_model


def _results_record(run_dir: Path, frames, manifest, fs, cfg: dict, st: EvalSettings, truth_src, truth_note,
                    names: list[str], excluded: dict, recon: dict) -> dict:
    """results.json's head: what was evaluated, on which frames, against what, and ours' settings
    (:func:`evaluate_run` adds the figures)."""
    hist = _run_history(run_dir)
    train_seconds = hist[-1].get("seconds") if hist else None
    return {
        "format": RESULTS_FORMAT,
        "version": RESULTS_VERSION,
        "run": str(run_dir),
        "frames_source": str(frames if frames is not None else manifest.source),
        "ground_truth": str(truth_src.path) if truth_src is not None else None,
        "ground_truth_note": truth_note,
        "canvas_size": fs.canvas_size,
        "test_frames": names,
        "train_frames": len(manifest.train),
        "split": {"method": manifest.split_method, "test_frames_in_split": len(manifest.test),
                  "excluded": [{"frame": fs.names[t], "why": w} for t, w in sorted(excluded.items())],
                  "kept_duplicates": st.keep_duplicates,
                  "reference_frames": [fs.names[i] for i in manifest.reference_frames]},
        "ours": {"fit_mode": st.fit_mode, "fit_steps": st.fit_steps, "network_only": st.network_only,
                 "has_generated": "generated" in recon,
                 "deform_steps": int(cfg.get("train", {}).get("steps", 0)),
                 "deform_train_seconds": train_seconds},
        "l2_definition": ("per test image at the evaluation size S x S: L2 = sqrt of the sum over all pixels and the "
                          "three RGB channels of (reconstruction - target)^2, values in 0..255; SSE = the same sum "
                          "on values in 0..1 (= L2^2 / 255^2); MSE = the 0..255 sum / (3 S^2); PSNR = "
                          f"10 log10(255^2 / MSE) dB (capped at {T.PSNR_CAP:g}); each averaged over the test frames. "
                          "l2_ratio / sse_ratio = a method's mean / the unwarped reference frame's."),
    }


def vpx_of(fits: dict, S: int) -> np.ndarray:
    """Ours' fitted vertices in canvas pixels, (n, V, 2) float64."""
    return fits["ours"][1].detach().cpu().numpy().astype(np.float64) * S


def reference_on_canvas(puppet, transform, source_size, background) -> np.ndarray:
    """The puppet's reference frame placed on the run's canvas like a frame: (S, S, 3) uint8."""
    from neuralpuppet.data.frames import reference_on_canvas as on_canvas

    return on_canvas(puppet.reference, transform, source_size, background)


def _run_history(run_dir: Path) -> list[dict]:
    import torch

    try:
        state = torch.load(run_dir / run_folder.CHECKPOINT, map_location="cpu", weights_only=True)
        return json.loads(state.get("history", "[]"))
    except Exception:  # the model loaded, so this is only the timing record
        return []


def _correspondences(truth_src, manifest, fs, model: DeformationModel, test, names, truth, ref_img, vpx, dae_model, st, timing,
                     progress, flagged: np.ndarray | None = None) -> dict:
    from neuralpuppet.geometry.locate import correspond
    from neuralpuppet.eval.baselines import flow as flowlib
    from neuralpuppet.geometry.locate import carry_points

    S = fs.canvas_size
    puppet = model.puppet
    ref_names = [fs.names[i] for i in manifest.reference_frames]
    if not ref_names:  # manifests written before the honest split: find the reference among the frames
        from neuralpuppet.data.split import matching_frames

        ref_names = [fs.names[i] for i in matching_frames(fs.images, ref_img)]
    sets, notes = truth_track_sets(truth_src, manifest, puppet, names, ref_names, st.template_points)
    lengths = C.pck_lengths(fs.masks, manifest.transform, manifest.source_sizes[0] if manifest.source_sizes else None)
    L = lengths["character"]
    pairs = C.select_pairs(len(test), st.pair_limit, st.pair_seed)
    faces, face_part = puppet.faces, puppet.face_part
    rest_px = model.rest_pose(1)[0].detach().cpu().numpy().astype(np.float64) * S

    # per-method carriers: reference -> frame (FramePoints -> (M, 2)) and pair (a, b, pts) -> (M, 2)
    ref_carriers, pair_carriers = {}, {}
    ref_carriers["identity"] = lambda s: s.template
    pair_carriers["identity"] = lambda a, b, p: p
    for method in st.flow_methods:
        t0 = time.perf_counter()
        to_frame = [flowlib.dense_flow(ref_img, truth[n], method) for n in range(len(test))]
        between = {(a, b): flowlib.dense_flow(truth[a], truth[b], method) for a, b in pairs}
        timing[f"{method}_correspondence_flow_s"] = time.perf_counter() - t0
        _log(f"{method}: flow reference -> {len(test)} frames and of {len(pairs)} test pairs in "
             f"{timing[f'{method}_correspondence_flow_s']:.1f} s", progress)
        ref_carriers[method] = (lambda fl: lambda s: flowlib.correspond_flow(None, None, s.template, flow=fl[s.frame]))(to_frame)
        pair_carriers[method] = (lambda fl: lambda a, b, p: flowlib.correspond_flow(None, None, p, flow=fl[(a, b)]))(between)
    if dae_model is not None:
        from neuralpuppet.eval.baselines.dae import correspond_dae, warp_grids

        grids = warp_grids(dae_model, truth)
        g_ref = warp_grids(dae_model, ref_img[None])[0]
        ref_carriers["dae"] = lambda s: correspond_dae(g_ref, grids[s.frame], s.template)
        pair_carriers["dae"] = lambda a, b, p: correspond_dae(grids[a], grids[b], p)

    out_sets = {}
    strict = {}
    for name, ts in sets:
        face, bary = (locate_template(rest_px, faces, face_part, ts.template, ts.parts) if ts.has_template
                      else (None, None))
        for key in ("ours_net", "ours"):
            if key not in vpx:
                continue
            v = vpx[key]
            if face is not None:
                ref_carriers[key] = (lambda v, face, bary: lambda s: carry_points(face[s.index], bary[s.index], faces,
                                                                               v[s.frame]))(v, face, bary)
            pair_carriers[key] = (lambda v: lambda a, b, p: correspond(v[a], v[b], faces, face_part, p,
                                                                       snap=OUTLINE_SNAP * L))(v)
            strict[key] = (lambda v: lambda a, b, p: correspond(v[a], v[b], faces, face_part, p))(v)
        rsets, psets = C.reference_sets(ts), C.pair_sets(ts, pairs)
        row = {"label": ts.label, "points": len(ts.names), "reference": {}, "pairs": {}}
        for key in CORR_LABELS:
            if key in ref_carriers and rsets and not (key.startswith("ours") and face is None):
                row["reference"][key] = C.reference_pck(rsets, ref_carriers[key], L)
            if key in pair_carriers:
                row["pairs"][key] = C.pair_pck(psets, pair_carriers[key], L)
        row["pairs_strict"] = {k: C.pair_pck(psets, c, L) for k, c in strict.items()}
        if flagged is not None and flagged.any():
            row["by_flag"] = _pck_by_flag(rsets, psets, ref_carriers, pair_carriers, L, flagged, face is not None)
        out_sets["template" if name.startswith("template") else "keypoints" if "keypoint" in name else name] = row
    return {"L": lengths, "L_used": "character",
            "L_definition": ("L = the longer side of the union bounding box of the character's masks over all the "
                             f"run's frames, at the canvas: {L:.1f} px of {S}. The paper's L, max(W, H) of the "
                             f"frame, is {lengths['frame']:.1f} px here; PCK with it is more lenient when the "
                             "character is small in its frames."),
            "alphas": list(C.ALPHAS), "pairs": len(pairs), "pair_seed": st.pair_seed,
            "methods": {k: v for k, v in CORR_LABELS.items()}, "sets": out_sets, "notes": notes,
            "truth": truth_src.kind}


def _explain(model: DeformationModel, verts, x, m, images, masks, train):
    """How well ours' fits explain the test frames, flagged against the run's training frames
    (:mod:`neuralpuppet.deform.explained`)."""
    from neuralpuppet.deform.explained import explain_fits, training_limit

    return explain_fits(model, verts, x, m, training_limit(model, images, masks, train))


def _explained_record(explanation, names: list[str]) -> dict:
    """The evaluation's ``explained`` entry: the limit, the flagged frames, each frame's figures."""
    from neuralpuppet.deform.explained import ABSOLUTE_LIMIT, RELATIVE_LIMIT, UPPER_LIMIT

    return {"limit": float(explanation.limit),
            "rule": (f"a frame is flagged when more of its figure is unexplained by the fitted rendering than "
                     f"{RELATIVE_LIMIT:g} x the 90th percentile of the training frames', clipped to "
                     f"[{ABSOLUTE_LIMIT:g}, {UPPER_LIMIT:g}]"),
            "flagged": [names[i] for i in np.nonzero(explanation.flagged)[0]],
            "frames": {n: explanation.record(i) for i, n in enumerate(names)}}


def _pck_by_flag(rsets, psets, ref_carriers, pair_carriers, L, flagged: np.ndarray, has_template: bool) -> dict:
    """PCK over the unflagged and the flagged frames (pairs: both frames unflagged, or either
    flagged), for every method, so that flagged frames can be told apart from the rest."""
    out = {}
    for side in ("unflagged", "flagged"):
        want = side == "flagged"
        rs = [s for s in rsets if bool(flagged[s.frame]) == want]
        ps = [q for q in psets if bool(flagged[q.a] or flagged[q.b]) == want]
        row = {"frames": int((flagged == want).sum()), "reference": {}, "pairs": {}}
        for key in CORR_LABELS:
            if key in ref_carriers and rs and not (key.startswith("ours") and not has_template):
                row["reference"][key] = C.reference_pck(rs, ref_carriers[key], L)
            if key in pair_carriers and ps:
                row["pairs"][key] = C.pair_pck(ps, pair_carriers[key], L)
        out[side] = row
    return out


def _template_fit(corr: dict, fit_masks: dict, true_masks: np.ndarray, key: str) -> dict:
    """Ours' headline fit figures from the correspondence tables, plus coverage IoU."""
    from neuralpuppet.eval.metrics import mask_iou

    out = {"iou": float(np.mean([mask_iou(a, b / 255.0) for a, b in zip(fit_masks[key], true_masks)]))}
    sets = corr["sets"]
    first = sets.get("template") or next(iter(sets.values()), None)
    if first is None:
        return out
    r, p = first["reference"].get(key), first["pairs"].get(key)
    if r:
        out.update(vertex_error_pct=r["mean_error_pct"], vertex_error_px=r["mean_error_px"], pck_01=r["pck@0.1"],
                   pck_005=r["pck@0.05"], pck_0025=r["pck@0.025"])
    if p:
        out.update(pair_pck_01=p["pck@0.1"], pair_pck_005=p["pck@0.05"], pair_pck_0025=p["pck@0.025"])
    return out


def _summary(table1: dict, corr: dict | None) -> dict:
    out = {"l2": {k: v["l2"] for k, v in table1.items()},
           "l2_ratio_to_reference": {k: v.get("l2_ratio") for k, v in table1.items()}}
    ours = "generated" if "generated" in table1 else "rendered"
    flows = [k for k in ("dis", "tvl1") if k in table1]
    if flows:
        best = min(flows, key=lambda k: table1[k]["l2"])
        out["best_flow_l2"] = best
        out["ours_l2_beats_flow"] = table1[ours]["l2"] < table1[best]["l2"]
        out["ours_rendered_l2_over_best_flow"] = table1["rendered"]["l2"] / table1[best]["l2"]
        out["ours_rendered_sse_over_best_flow"] = table1["rendered"]["sse"] / max(table1[best]["sse"], 1e-300)
        if "generated" in table1:
            out["ours_generated_l2_over_best_flow"] = table1["generated"]["l2"] / table1[best]["l2"]
    if corr:
        first = corr["sets"].get("template") or next(iter(corr["sets"].values()), None)
        if first:
            out["pair_pck@0.05"] = {k: v["pck@0.05"] for k, v in first["pairs"].items()}
            out["reference_pck@0.05"] = {k: v["pck@0.05"] for k, v in first["reference"].items()}
            fl = [k for k in flows if k in first["pairs"]]
            if fl and "ours" in first["pairs"]:
                out["ours_pair_pck_beats_flow"] = all(
                    (first["pairs"]["ours"]["pck@0.05"] or 0) > (first["pairs"][k]["pck@0.05"] or 0) for k in fl)
    return out


def _clean(obj):
    """JSON-ready: numpy scalars to Python, NaN / inf to None."""
    import math

    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def _sheet_indices(n: int, k: int) -> np.ndarray:
    """k test frames spread evenly over the n (always the same for every method)."""
    return np.unique(np.linspace(0, n - 1, min(n, k)).round().astype(int))


def _composite_in_frames(run_dir: Path, wild: dict, model: DeformationModel, verts, test, k: int):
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


__all__ = ["EvalSettings", "Evaluation", "evaluate_run", "load_run_frames", "find_truth", "excluded_test_frames",
           "truth_track_sets", "locate_template", "reference_on_canvas", "METHOD_LABELS", "CORR_LABELS"]
