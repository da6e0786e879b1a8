"""`neuralpuppet evaluate` end to end on a tiny trained run, report files, bad input."""

import json
import shutil

import numpy as np
import pytest
import torch

from neuralpuppet.cli import main
from neuralpuppet.data.frames import load_frames
from neuralpuppet.data.split import read_manifest
from neuralpuppet.data.synth import SynthConfig, synthesize, write_character
from neuralpuppet.deform.losses import LossWeights
from neuralpuppet.deform.model import DeformConfig
from neuralpuppet.deform.train import TrainConfig, train_deformation
from neuralpuppet.eval.report import EvalSettings, evaluate_run
from neuralpuppet.puppet.build import BuildSettings

S = 32


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("eval")
    char = synthesize(SynthConfig(frames=16, size=S, seed=3))
    write_character(char, root / "char")
    puppet = char.build_puppet(BuildSettings(target_edge_px=4.0))
    frames = load_frames(root / "char" / "frames", canvas_size=S)
    tc = TrainConfig(steps=6, batch_size=4, lr=3e-3, warmup_steps=2, preview_every=100, checkpoint_every=100, seed=1)
    mc = DeformConfig(canvas_size=S, latent_dim=16, encoder_base_channels=8, decoder_hidden=(64,))
    train_deformation(puppet, frames, root / "run", mc, tc, LossWeights(coarse_fraction=0.3), progress=False,
                      frames_source=str(root / "char" / "frames"), frames_load={"canvas_size": S})
    return root


@pytest.fixture(scope="module")
def report(trained):
    out = trained / "report"
    rc = main(["evaluate", str(trained / "run"), "--out", str(out), "--dae-steps", "3", "--pair-limit", "4",
               "--flow", "dis", "--quiet"])  # TV-L1 is tested in test_eval_baselines (it is slow)
    assert rc == 0
    return out


def test_report_files_and_html_is_self_contained(report):
    for name in ("report.md", "report.html", "results.json", "sheet_compare.png", "sheet_worst.png",
                 "sheet_reference.png", "sheet_dis.png", "sheet_dae.png", "sheet_rendered.png", "sheet_fits.png"):
        assert (report / name).is_file(), name
    html = (report / "report.html").read_text()
    assert 'src="data:image/png;base64,' in html
    srcs = html.count("src=")
    assert srcs == html.count('src="data:') and srcs >= 5  # nothing external
    assert "href=" not in html and "<link" not in html
    md = (report / "report.md").read_text()
    assert "Table 1" in md and "(Table 2)" in md and "reference -> each test frame" in md and "PWC-Net" in md


def test_results_json_tables(report, trained):
    r = json.loads((report / "results.json").read_text())
    assert r["format"] == "neuralpuppet.evaluation"
    manifest = read_manifest(trained / "run")
    n = len(manifest.test) - len(r["split"]["excluded"])
    assert len(r["test_frames"]) == n
    t1 = r["table1"]
    # no refinement stage in this run; the network alone beside the default test-time fit
    assert list(t1) == ["reference", "dis", "dae", "rendered_net", "rendered"]
    for row in t1.values():
        l2 = np.asarray(row["per_frame_l2"])
        assert len(l2) == n
        assert row["mse"] == pytest.approx(np.mean(l2 ** 2) / (3 * S * S), rel=1e-9)
        assert row["sse"] == pytest.approx(np.mean(l2 ** 2) / 255 ** 2, rel=1e-9)
        assert row["l2_ratio"] == pytest.approx(row["l2"] / t1["reference"]["l2"])
        assert row["sse_ratio"] == pytest.approx(row["sse"] / t1["reference"]["sse"])
    assert r["ground_truth"].endswith("ground_truth.json") and "synth" in r["ground_truth_note"]
    corr = r["correspondence"]
    assert set(corr["sets"]) == {"template", "keypoints"}
    assert set(corr["sets"]["template"]["pairs"]) == {"identity", "dis", "dae", "ours_net", "ours"}
    assert corr["pairs"] == 4 and len(r["worst_frames"]) == min(5, n)
    assert "weights" in r["baselines"]["pwc_net"]
    tf = r["template_fit"]
    assert tf["pck_005"] == corr["sets"]["template"]["reference"]["ours"]["pck@0.05"]
    # points A's fitted mesh just misses are carried by the nearest triangle: fewer uncarried, never a lower PCK
    snapped, strict = corr["sets"]["template"]["pairs"]["ours"], corr["sets"]["template"]["pairs_strict"]["ours"]
    assert snapped["points"] == strict["points"] and snapped["uncarried"] <= strict["uncarried"]
    for a in (0.1, 0.05, 0.025):
        assert snapped[f"pck@{a:g}"] >= strict[f"pck@{a:g}"]


def test_frames_the_puppet_cannot_explain(report):
    """Every test frame gets its unexplained share and flag; the PCK over flagged and unflagged
    frames recombines into the whole table; the report lists them and shows them."""
    r = json.loads((report / "results.json").read_text())
    ex = r["explained"]
    assert list(ex["frames"]) == r["test_frames"]
    assert 0.2 <= ex["limit"] <= 0.5
    for name, rec in ex["frames"].items():
        assert 0.0 <= rec["unexplained"] <= 1.0 and 0.0 <= rec["coverage_iou"] <= 1.0
        assert rec["flagged"] == (rec["unexplained"] > ex["limit"]) and (name in ex["flagged"]) == rec["flagged"]
    md = (report / "report.md").read_text()
    assert "### Frames the puppet cannot explain" in md and (report / "sheet_unexplained.png").is_file()
    assert f"{len(ex['flagged'])} of {len(r['test_frames'])} test frames flagged" in md
    tmpl = r["correspondence"]["sets"]["template"]
    assert ("by_flag" in tmpl) == bool(ex["flagged"])


def test_pck_over_flagged_and_unflagged_frames():
    """Reference -> frame groups split by their frame's flag, pairs by either frame's, and the
    two sides recombine into the whole."""
    from neuralpuppet.eval import correspondence as C
    from neuralpuppet.eval.evaluate import _pck_by_flag

    rng = np.random.default_rng(0)
    n, P, L = 5, 6, 100.0
    truth = rng.uniform(0, 100, (n, P, 2))
    template = rng.uniform(0, 100, (P, 2))
    rsets = [C.FramePoints(f, np.arange(P), template, np.zeros(P, np.int64), truth[f]) for f in range(n)]
    pairs = C.select_pairs(n)
    psets = [C.PairPoints(a, b, np.arange(P), truth[a], truth[b]) for a, b in pairs]
    noise = {f: rng.normal(0, 2 + 4 * f, (P, 2)) for f in range(n)}  # frame f: error grows with f
    ref = {"ours": lambda s: s.truth + noise[s.frame]}
    pair = {"ours": lambda a, b, p: truth[b] + noise[b]}
    flagged = np.array([False, False, True, False, True])
    by = _pck_by_flag(rsets, psets, ref, pair, L, flagged, True)
    assert by["unflagged"]["frames"] == 3 and by["flagged"]["frames"] == 2
    u, f = by["unflagged"]["pairs"]["ours"], by["flagged"]["pairs"]["ours"]
    assert u["groups"] == 3 * 2 and f["groups"] == len(pairs) - 6  # both of 0, 1, 3; else any flagged
    whole = C.pair_pck(psets, pair["ours"], L)
    for a in (0.1, 0.05, 0.025):
        k = f"pck@{a:g}"
        assert (u["groups"] * u[k] + f["groups"] * f[k]) / whole["groups"] == pytest.approx(whole[k])
    ru = by["unflagged"]["reference"]["ours"]
    expect = np.mean([np.mean(np.linalg.norm(noise[i], axis=-1) <= 0.05 * L) for i in (0, 1, 3)])
    assert ru["pck@0.05"] == pytest.approx(expect)


def test_identity_rows_agree_with_the_rig_computed_directly(report, trained):
    """The no-motion row, recomputed here from the synth ground truth's affine maps and label maps."""
    from neuralpuppet.data.synth import load_ground_truth
    from neuralpuppet.data.truth import label_at, load_truth, template_points
    from neuralpuppet.eval import correspondence as C

    r = json.loads((report / "results.json").read_text())
    manifest = read_manifest(trained / "run")
    gt = load_ground_truth(trained / "char")
    pts, parts = template_points(load_truth(trained / "char").rig, r["settings"]["template_points"])
    ids = [gt.frame_files.index(f"frames/{n}") for n in r["test_frames"]]
    L = r["correspondence"]["L"]["character"]
    tr = manifest.transform
    per_frame = []
    for n in ids:
        q = gt.map_points(n, pts, parts)
        vis = label_at(gt.labels(n), q) == parts + 1
        err = np.linalg.norm(tr.to_canvas(q[vis]) - tr.to_canvas(pts[vis]), axis=-1)
        per_frame.append(np.mean(err <= 0.1 * L))
    got = r["correspondence"]["sets"]["template"]["reference"]["identity"]["pck@0.1"]
    assert got == pytest.approx(np.mean(per_frame))
    # and the L is the character's box at the canvas
    fs = load_frames(trained / "char" / "frames", canvas_size=S, transform=manifest.transform)
    assert L == C.character_box_side(fs.masks)


def test_duplicate_test_frames_are_left_out(tmp_path):
    """Frames of a cycle that repeats every 4 frames: the split keeps copies on one side, and
    evaluate leaves out test frames that copy each other unless told to keep them."""
    char = synthesize(SynthConfig(frames=20, size=S, seed=2, period=4, cyclic_fraction=1.0, global_motion=False))
    write_character(char, tmp_path / "char")
    puppet = char.build_puppet(BuildSettings(target_edge_px=4.0))
    frames = load_frames(tmp_path / "char" / "frames", canvas_size=S)
    tc = TrainConfig(steps=2, batch_size=4, warmup_steps=1, preview_every=100, checkpoint_every=100, seed=0,
                     search_at=(), pose_augment=0)
    mc = DeformConfig(canvas_size=S, latent_dim=8, encoder_base_channels=8, decoder_hidden=(32,))
    train_deformation(puppet, frames, tmp_path / "run", mc, tc, progress=False,
                      frames_source=str(tmp_path / "char" / "frames"), frames_load={"canvas_size": S})
    m = read_manifest(tmp_path / "run")
    from neuralpuppet.data.split import duplicate_groups

    groups = duplicate_groups(frames.images)
    assert len(set(groups.tolist())) < 20  # the cycle repeats
    assert not {int(groups[t]) for t in m.test} & {int(groups[t]) for t in m.train}
    plain = dict(flow_methods=(), dae=False, pair_limit=4)
    ev = evaluate_run(tmp_path / "run", settings=EvalSettings(**plain))
    kept = evaluate_run(tmp_path / "run", settings=EvalSettings(**plain, keep_duplicates=True))
    names = ev.results["test_frames"]
    assert len(set(int(groups[frames.names.index(n)]) for n in names)) == len(names)  # no two copies
    assert len(kept.results["test_frames"]) == len(m.test) > len(names)
    assert len(ev.results["split"]["excluded"]) == len(m.test) - len(names)


def test_bad_inputs_exit_2(trained, tmp_path, capsys):
    # a run folder without a trained model
    empty = tmp_path / "norun"
    empty.mkdir()
    assert main(["evaluate", str(empty), "--out", str(tmp_path / "r1"), "--no-dae"]) == 2
    assert "not a training run" in capsys.readouterr().err
    # frames that do not match the manifest
    other = tmp_path / "frames"
    shutil.copytree(trained / "char" / "frames", other)
    (other / "frame_0003.png").unlink()
    assert main(["evaluate", str(trained / "run"), "--frames", str(other), "--out", str(tmp_path / "r2"),
                 "--no-dae"]) == 2
    err = capsys.readouterr().err
    assert "not the run's frames" in err and "frame_0003.png" in err
    # ground truth of another character
    gt = tmp_path / "gt"
    write_character(synthesize(SynthConfig(frames=4, size=S, seed=0)), gt)
    assert main(["evaluate", str(trained / "run"), "--ground-truth", str(gt), "--out", str(tmp_path / "r3"),
                 "--no-dae"]) == 2
    assert "has no frame named" in capsys.readouterr().err
    # an unknown flow method
    assert main(["evaluate", str(trained / "run"), "--flow", "pwc", "--out", str(tmp_path / "r4")]) == 2


def test_parser_defaults():
    from neuralpuppet.cli import build_parser

    a = build_parser().parse_args(["evaluate", "RUN", "--out", "R"])
    assert a.dae_steps is None and not a.no_dae and a.flow == "dis,tvl1" and a.pair_limit == 100 and not a.json
