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
                 "sheet_reference.png", "sheet_dis.png", "sheet_dae.png", "sheet_rendered.png"):
        assert (report / name).is_file(), name
    html = (report / "report.html").read_text()
    assert 'src="data:image/png;base64,' in html
    srcs = html.count("src=")
    assert srcs == html.count('src="data:') and srcs >= 5  # nothing external
    assert "href=" not in html and "<link" not in html
    md = (report / "report.md").read_text()
    assert "Table 1" in md and "Table 2a" in md and "PWC-Net" in md


def test_results_json_tables(report, trained):
    r = json.loads((report / "results.json").read_text())
    assert r["format"] == "neuralpuppet.evaluation"
    manifest = read_manifest(trained / "run")
    assert len(r["test_frames"]) == len(manifest.test)
    t1 = r["table1"]
    assert list(t1) == ["reference", "dis", "dae", "rendered"]  # no refinement stage in this run
    assert t1["reference"]["l2_ratio"] == pytest.approx(1.0)
    for row in t1.values():
        assert len(row["per_frame_l2"]) == len(manifest.test)
        assert row["mse"] == pytest.approx(np.mean(np.square(row["per_frame_l2"])) / (3 * S * S), rel=1e-9)
    assert r["ground_truth"].endswith("char")  # found beside the frames
    m = r["table2"]["methods"]
    assert set(m) == {"identity", "dis", "dae", "ours"}
    for row in m.values():
        for name in ("dense", "keypoints"):
            assert 0.0 <= row[name]["pck@0.025"] <= row[name]["pck@0.05"] <= row[name]["pck@0.1"] <= 1.0
            assert row[name]["points"] > 0
    assert r["table2"]["pairs"] == 4
    assert len(r["worst_frames"]) == min(5, len(manifest.test))
    assert "weights" in r["baselines"]["pwc_net"]


def test_flow_and_template_rows_agree_with_direct_computation(trained):
    """The report's ours / no-motion pair PCK uses the same pairs as the lead's template fit."""
    ev = evaluate_run(trained / "run", settings=EvalSettings(flow_methods=(), dae=False, pair_limit=4))
    r = ev.results
    assert set(r["table1"]) == {"reference", "rendered"}
    assert r["template_fit"]["pairs"] == r["table2"]["pairs"] == 4
    np.testing.assert_array_equal(ev.recon["reference"][0], ev.recon["reference"][-1])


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
