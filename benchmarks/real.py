"""The real characters end to end, as a new user runs them (issues 15, 16 and 29).

For each character of ``--datasets``: ``gbot`` and ``brawler`` (frames/, masks/, a rig's
ground_truth.json), ``grant`` (frames/, one label map in masks/, parts.json, hand-placed
keypoints.json):

1. ``neuralpuppet puppet build`` from the frame that has a label map (``rest_000``, grant's
   ``run_000``), the part names in label order (ground_truth.json or parts.json), every
   other setting the default;
2. ``neuralpuppet train`` with the defaults (``--stage deform``, then ``--stage refine``
   unless ``--no-refine``), timed per stage; the limb searches' share comes from the run's
   history;
3. ``neuralpuppet evaluate`` with the ground truth: ours with the default test-time fit and
   with the network alone, the unwarped reference, DIS and TV-L1 flow, the DAE, on the same
   honest test frames and pairs.

Prints one table per character with ours beside the baselines, and with ``--json`` the
figures under the keys of issue 15 (``vertex_error_pct``, ``pck_01`` ... ``train_seconds``;
``net_`` for the network alone). ``--test-frames 'run_*,jump_*'`` holds out whole animations;
grant's default test frames are :data:`GRANT_TEST_FRAMES` (the protocol of issue 29: 9 distinct
drawings, each held two frames). ``--train-frames N --seed S`` trains on N of the training
frames drawn at random with seed S (the test frames stay the same): the frames are copied into
``WORK/NAME/frames`` and the others left out; the reference frame is always one of the N.

``--characters suite`` (or ``char1`` ... ``char4``): the AnimatedDrawings drawings moved by
motion capture (issue 35). Per drawing, ``neuralpuppet synth --drawing`` makes one character
folder in ``WORK/NAME_frames`` from two training clips and one clip it never trains on
(:data:`SUITE`; each clip with the retarget config AnimatedDrawings pairs it with), 48 frames
per training clip and 16 of the unseen one (``--suite-frames``), all on one canvas; the test
frames are the unseen clip's (``--test-frames '<clip>_*'``), the reference frame is the rest
pose (``rest_000``), the ground truth the generator's own meshes.

    .venv/bin/python benchmarks/real.py [--characters gbot,brawler] [--work DIR] [--json]

Runs on ``--threads`` torch / OpenCV threads (default 2, the whole machine: run it alone).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

DATASETS = Path(__file__).resolve().parents[1].parent / "shared" / "datasets"
#: grant's held-out frames (issue 29): both frames of 9 drawings the keypoints annotate
GRANT_TEST_FRAMES = ("run_004,run_005,run_008,run_009,run_012,run_013,run_018,run_019,jump_004,jump_005,"
                     "jump_012,jump_013,jump_020,jump_021,jump_028,jump_029,jump_036,jump_037")


#: the suite (issue 35): drawing -> (training clips, the unseen test clip)
SUITE = {"char1": (("dab", "zombie"), "jumping_jacks"), "char2": (("wave_hello", "jumping"), "jesse_dance"),
         "char3": (("dab", "wave_hello"), "jumping_jacks"), "char4": (("zombie", "jumping"), "jesse_dance")}
#: clip -> (BVH under animated-drawings/bvh/, its retarget config under config/retarget/)
MOCAP_CLIPS = {"dab": ("fair1/dab.bvh", "fair1_ppf.yaml"), "jumping": ("fair1/jumping.bvh", "fair1_ppf.yaml"),
               "wave_hello": ("fair1/wave_hello.bvh", "fair1_ppf.yaml"), "zombie": ("fair1/zombie.bvh", "fair1_ppf.yaml"),
               "jumping_jacks": ("cmu1/jumping_jacks.bvh", "cmu1_pfp.yaml"),
               "jesse_dance": ("rokoko/jesse_dance.bvh", "mixamo_fff.yaml")}


def character_names(text: str) -> list[str]:
    """``--characters``: comma-separated names, ``suite`` standing for char1 ... char4."""
    names = []
    for n in (c.strip() for c in text.split(",")):
        names += list(SUITE) if n == "suite" else [n] if n else []
    return names


def suite_character(cli, name: str, datasets: Path, work: Path, args) -> tuple[Path, str]:
    """Generate a suite drawing's frames (``neuralpuppet synth --drawing``) into
    ``WORK/NAME_frames``; returns that folder and the test frames' pattern."""
    ad = datasets / "animated-drawings"
    train, test = SUITE[name]
    n_train, n_test = (int(v) for v in args.suite_frames.split(","))
    folder = work / f"{name}_frames"
    if args.evaluate_only and (folder / "ground_truth.json").is_file():
        return folder, f"{test}_*"
    argv = ["synth", "--drawing", str(ad / "characters" / name)]
    for clip, n in [(c, n_train) for c in train] + [(test, n_test)]:
        bvh, retarget = MOCAP_CLIPS[clip]
        argv += ["--bvh", str(ad / "bvh" / bvh), "--retarget", str(ad / "config" / "retarget" / retarget),
                 "--frames", str(n)]
    _call(cli, argv + ["--out", str(folder), "--force"])
    return folder, f"{test}_*"


def character_files(folder: Path) -> dict:
    """What a character folder gives the protocol: the reference frame and its label map, the
    part names in label order, the ground truth for ``evaluate`` and the default test frames."""
    if (folder / "ground_truth.json").is_file():  # a rig: gbot, brawler
        gt = json.loads((folder / "ground_truth.json").read_text())
        order = [p["name"] for p in sorted(gt["parts"], key=lambda p: int(p["label"]))]
        return {"reference": "rest_000.png", "order": order, "truth": folder / "ground_truth.json", "test": None}
    if (folder / "parts.json").is_file() and (folder / "keypoints.json").is_file():  # drawn: grant
        maps = sorted((folder / "masks").glob("*.png"))
        if len(maps) != 1:
            raise SystemExit(f"{folder / 'masks'}: expected one label map, found {len(maps)}")
        order = json.loads((folder / "parts.json").read_text())["order"]
        test = GRANT_TEST_FRAMES if folder.name == "grant" else None
        return {"reference": maps[0].name, "order": order, "truth": folder / "keypoints.json", "test": test}
    raise SystemExit(f"{folder}: not a character folder (frames/, masks/ and ground_truth.json, or parts.json "
                     "and keypoints.json)")


def subset_frames(folder: Path, out: Path, test_patterns: str | None, n: int, seed: int, reference: str) -> Path:
    """``out`` holding the test frames and ``n`` training frames, copied: the reference frame
    (the puppet's template, which the user has) and ``n - 1`` others drawn with ``seed``."""
    import fnmatch
    import random

    frames = sorted(p for p in (folder / "frames").iterdir() if p.suffix.lower() == ".png")
    pats = [t.strip() for t in (test_patterns or "").split(",") if t.strip()]
    if not pats:
        raise SystemExit("--train-frames needs the test frames (--test-frames, or a character with a default)")
    is_test = lambda p: any(fnmatch.fnmatch(p.stem, t) or fnmatch.fnmatch(p.name, t) for t in pats)  # noqa: E731
    test = [p for p in frames if is_test(p)]
    ref = [p for p in frames if p.name == reference and not is_test(p)]
    rest = [p for p in frames if not is_test(p) and p.name != reference]
    if not ref:
        raise SystemExit(f"{folder / 'frames' / reference}: the reference frame is missing or a test frame")
    if not 1 <= n <= len(rest) + 1:
        raise SystemExit(f"--train-frames {n}: between 1 and {len(rest) + 1} (the frames that are not test frames)")
    keep = ref + sorted(random.Random(seed).sample(rest, n - 1)) + test
    out.mkdir(parents=True)
    for p in keep:
        shutil.copy(p, out / p.name)
    return out


def _call(cli, argv: list[str]) -> float:
    print("$ neuralpuppet " + " ".join(argv), file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    if cli(argv) != 0:
        raise SystemExit(f"failed: neuralpuppet {' '.join(argv)}")
    return time.perf_counter() - t0


def figures(results: dict, timing: dict) -> dict:
    """The issue's keys from an evaluation's results.json."""
    t1 = results["table1"]
    out = {}
    for prefix, fit in (("", results.get("template_fit") or {}), ("net_", (results.get("template_fit") or {}).get("net"))):
        if prefix and fit is None:  # the default fit is the network alone
            fit = results.get("template_fit") or {}
        for k in ("vertex_error_pct", "pck_01", "pck_005", "pck_0025", "pair_pck_01", "pair_pck_005",
                  "pair_pck_0025", "iou"):
            out[prefix + k] = fit.get(k)
        suffix = "" if not prefix or "rendered_net" not in t1 else "_net"
        out[prefix + "l2_rendered"] = t1.get("rendered" + suffix, {}).get("l2")
        out[prefix + "l2_generated"] = t1.get("generated" + suffix, {}).get("l2")
        out[prefix + "sse_rendered"] = t1.get("rendered" + suffix, {}).get("sse")
        out[prefix + "sse_generated"] = t1.get("generated" + suffix, {}).get("sse")
    for k in ("tvl1", "dis", "dae"):
        out[f"l2_{k}"] = t1.get(k, {}).get("l2")
        out[f"sse_{k}"] = t1.get(k, {}).get("sse")
    out["l2_identity"] = t1["reference"]["l2"]
    out["sse_identity"] = t1["reference"]["sse"]
    corr = results.get("correspondence") or {}
    sets = corr.get("sets") or {}
    tmpl = sets.get("template") or next(iter(sets.values()), {})  # a rig's template points, or named points
    for m in ("dis", "tvl1", "identity", "dae"):  # ours (default fit, network alone): template_fit above
        for part, pre in (("pairs", "pair_"), ("reference", "")):
            r = tmpl.get(part, {}).get(m)
            for a, key in ((0.1, "01"), (0.05, "005"), (0.025, "0025")):
                out[f"{pre}pck_{key}_{m}"] = None if r is None else r[f"pck@{a:g}"]
            if part == "reference":
                out[f"vertex_error_pct_{m}"] = None if r is None else r["mean_error_pct"]
    per = {}
    for m, r in (tmpl.get("reference") or {}).items():
        for row in r.get("per_frame", []):
            per.setdefault(results["test_frames"][row["frame"]], {})[m] = row["pck@0.05"]
    out["per_frame_pck_005"] = per
    ex = results.get("explained") or {}
    out["flagged_frames"] = ex.get("flagged")
    out["flag_limit"] = ex.get("limit")
    by = tmpl.get("by_flag") or {}
    for side in ("unflagged", "flagged"):
        for part, pre in (("pairs", "pair_"), ("reference", "")):
            for m in ("ours", "dis", "tvl1", "identity"):
                r = by.get(side, {}).get(part, {}).get(m)
                out[f"{side}_{pre}pck_005_{m}"] = None if r is None else r["pck@0.05"]
    ours_pairs, strict = tmpl.get("pairs", {}).get("ours") or {}, tmpl.get("pairs_strict", {}).get("ours") or {}
    out["pair_points_ours"], out["pair_uncarried_ours"] = ours_pairs.get("points"), ours_pairs.get("uncarried")
    out["pair_uncarried_ours_strict"] = strict.get("uncarried")
    for a, key in ((0.1, "01"), (0.05, "005"), (0.025, "0025")):
        out[f"pair_pck_{key}_ours_strict"] = strict.get(f"pck@{a:g}")
    out["test_frames"] = len(results["test_frames"])
    out["excluded_test_frames"] = len(results["split"]["excluded"])
    out["L_px"] = corr.get("L", {}).get("character")
    out.update(timing)
    return out


def table(name: str, f: dict) -> str:
    pct = lambda v: "n/a" if v is None else f"{100 * v:.1f}"
    num = lambda v, fmt="{:.0f}": "n/a" if v is None else fmt.format(v)
    rows = [f"## {name}: {f['test_frames']} test frames ({f['excluded_test_frames']} copies left out), "
            f"L = {num(f['L_px'], '{:.1f}')} px", "",
            "| | error % of L | PCK@0.1 / 0.05 / 0.025 ref -> frame | PCK@0.1 / 0.05 / 0.025 between pairs | "
            "L2 rendered | L2 generated |", "|---|---:|---:|---:|---:|---:|"]
    for label, pre, suf in (("ours (default fit)", "", ""), ("ours (network alone)", "net_", "")):
        rows.append(f"| {label} | {num(f[pre + 'vertex_error_pct'], '{:.2f}')} | "
                    f"{pct(f[pre + 'pck_01'])} / {pct(f[pre + 'pck_005'])} / {pct(f[pre + 'pck_0025'])} | "
                    f"{pct(f[pre + 'pair_pck_01'])} / {pct(f[pre + 'pair_pck_005'])} / {pct(f[pre + 'pair_pck_0025'])} | "
                    f"{num(f[pre + 'l2_rendered'])} | {num(f[pre + 'l2_generated'])} |")
    for label, m, l2 in (("DIS flow", "dis", "l2_dis"), ("TV-L1 flow", "tvl1", "l2_tvl1"), ("DAE", "dae", "l2_dae"),
                         ("rest pose / unwarped reference", "identity", "l2_identity")):
        rows.append(f"| {label} | {num(f.get(f'vertex_error_pct_{m}'), '{:.2f}')} | "
                    f"{pct(f.get(f'pck_01_{m}'))} / {pct(f.get(f'pck_005_{m}'))} / {pct(f.get(f'pck_0025_{m}'))} | "
                    f"{pct(f.get(f'pair_pck_01_{m}'))} / {pct(f.get(f'pair_pck_005_{m}'))} / "
                    f"{pct(f.get(f'pair_pck_0025_{m}'))} | {num(f.get(l2))} | |")
    best = min((f[k], k) for k in ("l2_dis", "l2_tvl1") if f.get(k))
    ratio = lambda v: "n/a" if v is None else f"{v / best[0]:.3f}"
    sbest = f["sse_" + best[1][3:]]
    sratio = lambda v: "n/a" if v is None or not sbest else f"{v / sbest:.3f}"
    rows += ["", f"rendered / best flow ({best[1][3:]}): L2 {ratio(f['l2_rendered'])}, SSE {sratio(f['sse_rendered'])}; "
             f"generated / best flow: L2 {ratio(f['l2_generated'])}, SSE {sratio(f['sse_generated'])}",
             _flag_line(f, pct), _harm_line(f, pct), _outline_line(f, pct),
             f"time: deformation stage {num(f['deform_seconds'])} s ({f['deform_steps']} steps, limb searches "
             f"{num(f['search_seconds'])} s), refinement stage {num(f.get('refine_seconds'))} s, "
             f"train_seconds {num(f['train_seconds'])}; evaluate {num(f['evaluate_seconds'])} s"]
    return "\n".join(rows)


def _outline_line(f: dict, pct) -> str:
    """Between pairs: the points ours carries by the nearest triangle (A's fitted mesh just misses
    them), those left uncarried, and ours' pair PCK without that."""
    if f.get("pair_uncarried_ours_strict") is None:
        return "outline points: not reported"
    return (f"pairs: {f['pair_uncarried_ours_strict'] - f['pair_uncarried_ours']} of {f['pair_points_ours']} points "
            f"carried by the nearest triangle, {f['pair_uncarried_ours']} uncarried; without that ours' pairs PCK "
            f"would be {pct(f['pair_pck_01_ours_strict'])} / {pct(f['pair_pck_005_ours_strict'])} / "
            f"{pct(f['pair_pck_0025_ours_strict'])}")


def _harm_line(f: dict, pct) -> str:
    """Per test frame, ref -> frame PCK@0.05: where the default fit is below the network alone,
    and where ours is more than 10 points below the rest pose."""
    per = f.get("per_frame_pck_005") or {}
    if not per:
        return "per frame: not reported"
    cell = lambda n, r: f"{n} {pct(r.get('ours'))} (net {pct(r.get('ours_net'))}, rest {pct(r.get('identity'))})"
    worse = [cell(n, r) for n, r in per.items() if r.get("ours_net") is not None and r.get("ours") is not None
             and r["ours"] < r["ours_net"]]
    below = [cell(n, r) for n, r in per.items() if r.get("identity") is not None and r.get("ours") is not None
             and r["ours"] < r["identity"] - 0.10]
    return (f"per frame, ref -> frame PCK@0.05: fit below the network alone on {len(worse)} of {len(per)}"
            + (" (" + ", ".join(worse) + ")" if worse else "")
            + f"; ours more than 10 points below the rest pose on {len(below)}"
            + (" (" + ", ".join(below) + ")" if below else ""))


def _flag_line(f: dict, pct) -> str:
    """Frames the puppet cannot explain: how many, and PCK@0.05 over unflagged and flagged frames."""
    flagged = f.get("flagged_frames")
    if flagged is None:
        return "explained: not reported (an evaluation before deform/explained.py)"
    line = (f"explained: {len(flagged)} of {f['test_frames']} test frames flagged as not explained "
            f"(limit {pct(f['flag_limit'])} % unexplained)" + (": " + ", ".join(flagged) if flagged else ""))
    if flagged and f.get("unflagged_pck_005_ours") is not None:
        cell = lambda side, pre: " / ".join(pct(f.get(f"{side}_{pre}pck_005_{m}")) for m in ("ours", "dis", "tvl1", "identity"))
        line += ("; PCK@0.05 ours / DIS / TV-L1 / rest, ref -> frame unflagged " + cell("unflagged", "")
                 + ", flagged " + cell("flagged", "") + "; pairs unflagged " + cell("unflagged", "pair_")
                 + ", any flagged " + cell("flagged", "pair_"))
    return line


def run_character(cli, name: str, folder: Path, work: Path, args, test: str | None = None) -> dict:
    files = character_files(folder)
    order = ",".join(files["order"])
    test_frames = args.test_frames or test or files["test"]
    out = work / name
    timing = {}
    if args.evaluate_only:  # the run is there: its stages' times come from its records
        if not (out / "run" / "checkpoint.pt").is_file():
            raise SystemExit(f"{out / 'run'}: no trained run to evaluate")
        return _evaluate(cli, name, out, args, _recorded_timing(out / "run"), files["truth"])
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    frames = folder / "frames"
    if args.train_frames is not None:
        frames = subset_frames(folder, out / "frames", test_frames, args.train_frames, args.seed, files["reference"])
    timing["puppet_seconds"] = _call(cli, ["puppet", "build", "--image", str(folder / "frames" / files["reference"]),
                                           "--parts", str(folder / "masks" / files["reference"]), "--order", order,
                                           "--out", str(out / "puppet"), *args.build_args.split()])
    train = ["train", "--puppet", str(out / "puppet"), "--frames", str(frames), "--out", str(out / "run"),
             "--device", args.device, "--quiet"]
    if args.steps:
        train += ["--steps", str(args.steps)]
    if test_frames:
        train += ["--test-frames", test_frames]
    train += args.train_args.split()
    timing["deform_seconds"] = _call(cli, train)
    timing.update({k: v for k, v in _recorded_timing(out / "run").items() if k in ("deform_steps", "search_seconds")})
    if not args.no_refine:
        refine = ["train", "--out", str(out / "run"), "--stage", "refine", "--device", args.device, "--quiet"]
        if args.refine_steps:
            refine += ["--refine-steps", str(args.refine_steps)]
        timing["refine_seconds"] = _call(cli, refine)
    timing["train_seconds"] = timing["deform_seconds"] + timing.get("refine_seconds", 0.0)
    return _evaluate(cli, name, out, args, timing, files["truth"])


def _recorded_timing(run: Path) -> dict:
    """Stage times from a run's own records (training history, refinement losses)."""
    import torch

    state = torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=True)
    hist = json.loads(state["history"])
    t = {"deform_steps": len(hist), "deform_seconds": hist[-1]["seconds"] if hist else None,
         "search_seconds": sum(h.get("search_seconds", 0.0) for h in hist)}
    losses = run / "refine" / "losses.json"
    if losses.is_file():
        rh = json.loads(losses.read_text()).get("history", [])
        if rh and "seconds" in rh[-1]:
            t["refine_seconds"] = rh[-1]["seconds"]
    t["train_seconds"] = (t["deform_seconds"] or 0.0) + t.get("refine_seconds", 0.0)
    return t


def _evaluate(cli, name: str, out: Path, args, timing: dict, truth: Path) -> dict:
    ev = ["evaluate", str(out / "run"), "--out", str(out / "report"), "--force", "--pair-limit", str(args.pair_limit),
          "--ground-truth", str(truth), "--device", args.device, "--quiet"]
    if args.dae_seconds:
        ev += ["--dae-seconds", str(args.dae_seconds)]
    if args.no_dae:
        ev += ["--no-dae"]
    timing["evaluate_seconds"] = _call(cli, ev)
    results = json.loads((out / "report" / "results.json").read_text())
    if args.images:
        args.images.mkdir(parents=True, exist_ok=True)
        for sheet in ("sheet_fits.png", "sheet_compare.png", "sheet_worst.png"):
            if (out / "report" / sheet).exists():
                shutil.copy(out / "report" / sheet, args.images / f"{name}_{sheet.replace('sheet_', '')}")
    return figures(results, timing)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--characters", default="gbot,brawler",
                    help="comma-separated: gbot, brawler, grant, and char1 ... char4 or suite (the drawings moved "
                    "by motion capture)")
    ap.add_argument("--suite-frames", default="48,16", metavar="TRAIN,TEST",
                    help="suite drawings: frames per training clip and of the unseen test clip (default 48,16)")
    ap.add_argument("--datasets", type=Path, default=DATASETS)
    ap.add_argument("--work", type=Path, default=None, help="keep everything here (default: a temporary folder)")
    ap.add_argument("--steps", type=int, default=None, help="deformation steps (default: train's default)")
    ap.add_argument("--refine-steps", type=int, default=None, help="refinement steps (default: train's default)")
    ap.add_argument("--no-refine", action="store_true", help="skip the refinement stage")
    ap.add_argument("--evaluate-only", action="store_true", help="evaluate the runs already in --work again")
    ap.add_argument("--test-frames", default=None, help="hold out these frames (names or patterns, e.g. 'run_*,jump_*'; "
                    "default: the character's own, grant's GRANT_TEST_FRAMES, else train's split)")
    ap.add_argument("--train-frames", type=int, default=None, metavar="N",
                    help="train on N of the training frames: the reference frame and N - 1 drawn at random with "
                    "--seed (the same test frames)")
    ap.add_argument("--seed", type=int, default=0, help="seed of --train-frames' draw (default 0)")
    ap.add_argument("--train-args", default="", help="more `train` options, for ablations (e.g. '--search-at none')")
    ap.add_argument("--build-args", default="", help="more `puppet build` options, for ablations")
    ap.add_argument("--pair-limit", type=int, default=100)
    ap.add_argument("--dae-seconds", type=float, default=None, help="cap on the DAE's training time")
    ap.add_argument("--no-dae", action="store_true")
    ap.add_argument("--images", type=Path, default=None, help="copy each character's fit sheets here")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    import cv2
    import torch

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    from neuralpuppet.cli import main as cli

    work = args.work or Path(tempfile.mkdtemp(prefix="np-real-"))
    work.mkdir(parents=True, exist_ok=True)
    out, names = {}, []
    for name in character_names(args.characters):
        folder, test = (suite_character(cli, name, args.datasets, work, args) if name in SUITE
                        else (args.datasets / name, None))
        character_files(folder)  # a clear stop before any work if it is not a character folder
        out[name] = run_character(cli, name, folder, work, args, test)
        names.append(name)
        print(table(name, out[name]), file=sys.stderr, flush=True)
    out["settings"] = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    out["work"] = str(work)
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        for name in names:
            print(table(name, out[name]))
            print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
