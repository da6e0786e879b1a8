"""The evaluation report: tables, definitions, notes and pictures of a run's evaluation.

``write_report`` turns an :class:`~neuralpuppet.eval.evaluate.Evaluation` into::

    REPORT/report.md      tables, definitions, notes; pictures as the PNGs beside it
    REPORT/report.html    the same, self-contained (PNGs inline as base64)
    REPORT/results.json   every number, per-frame errors included
    REPORT/sheet_*.png    one contact sheet per method (the same test frames), a side-by-side
                          comparison, ours' five worst frames, and ours' fits over the frames

``evaluate_run`` and the settings live in :mod:`neuralpuppet.eval.evaluate` (re-exported here).
"""

from __future__ import annotations

import base64
import html
import io
import math
from pathlib import Path

import numpy as np

from neuralpuppet.errors import InputError
from neuralpuppet.eval import tables as T
from neuralpuppet.eval.evaluate import (CORR_LABELS, METHOD_LABELS, OUTLINE_SNAP, PWC_NOTE, EvalSettings, Evaluation,  # noqa: F401
                                        _sheet_indices, evaluate_run, find_truth, load_run_frames,
                                        reference_on_canvas)


# ---------------------------------------------------------------------------------------------
# pictures
# ---------------------------------------------------------------------------------------------
def _upscale(img: np.ndarray, min_side: int = 96) -> np.ndarray:
    k = max(1, int(math.ceil(min_side / img.shape[0])))
    return img if k == 1 else np.repeat(np.repeat(img, k, 0), k, 1)


def report_images(ev: Evaluation) -> dict[str, tuple[str, np.ndarray]]:
    """file name -> (caption, (H, W, 3) uint8): the report's pictures."""
    from neuralpuppet.utils.images import contact_sheet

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
    if ev.fits is not None and ev.mesh is not None:
        from neuralpuppet.puppet.show import draw_wireframe

        faces, vpart, joints = ev.mesh
        scale = max(1, int(math.ceil(256 / ev.truth.shape[1])))
        tiles = [draw_wireframe(ev.truth[i], ev.fits[i], faces, vpart, joints, scale=scale, fill_alpha=0.0,
                                outline_only=True) for i in sel]
        out["sheet_fits.png"] = ("Ours: the outline of each fitted part over the same test frames (joints as circles).",
                                 contact_sheet(tiles, labels=[ev.names[i] for i in sel]))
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
    if ev.unexplained is not None and ev.results.get("explained"):
        out["sheet_unexplained.png"] = _unexplained_sheet(ev, ours)
    if ev.in_frame:
        tiles, labels = [], []
        for name, orig, comp in ev.in_frame:
            tiles += [_upscale(orig), _upscale(comp)]
            labels += [name, "ours, in the frame"]
        out["sheet_in_frame.png"] = ("In the wild: test frames of the original footage and ours rendered back into "
                                     "them through each crop's transform.", contact_sheet(tiles, columns=2, labels=labels))
    return out


def _unexplained_sheet(ev: Evaluation, ours: str, k: int = 5) -> tuple[str, np.ndarray]:
    """The k test frames the fitted puppet explains least: input, ours, and the unexplained
    pixels in red over the input."""
    from neuralpuppet.utils.images import contact_sheet

    frames = ev.results["explained"]["frames"]
    order = sorted(range(len(ev.names)), key=lambda i: -frames[ev.names[i]]["unexplained"])[:k]
    tiles, labels = [], []
    for i in order:
        rec = frames[ev.names[i]]
        marked = ev.truth[i].copy()
        marked[ev.unexplained[i]] = (marked[ev.unexplained[i]] // 3 + np.array([170, 0, 0])).astype(np.uint8)
        tiles += [_upscale(ev.truth[i]), _upscale(ev.recon[ours][i]), _upscale(marked)]
        labels += [ev.names[i], f"ours{' FLAGGED' if rec['flagged'] else ''}",
                   f"unexplained {100 * rec['unexplained']:.0f}%"]
    return (f"The {len(order)} test frames the fitted puppet explains least: input, ours ({ours}), and the pixels "
            "it leaves unexplained (red). FLAGGED: more of the figure unexplained than the run's limit "
            f"({100 * ev.results['explained']['limit']:.0f} %).", contact_sheet(tiles, columns=3, labels=labels))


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
    """Table 1, the correspondence tables and the template fit, as markdown."""
    S = results["canvas_size"]
    sp = results.get("split", {})
    excl = len(sp.get("excluded", []))
    lines = [f"### Table 1: reconstruction of the {len(results['test_frames'])} test frames ({S} x {S})", "",
             "| Method | L2 (0..255) | L2 / unwarped | SSE (0..1) | SSE / unwarped | PSNR (dB) |",
             "|---|---:|---:|---:|---:|---:|"]
    for k, row in results["table1"].items():
        lines.append(f"| {row['label']} | {_f(row['l2'])} | {_f(row.get('l2_ratio'), '{:.3f}')} | "
                     f"{_f(row['sse'], '{:.1f}')} | {_f(row.get('sse_ratio'), '{:.3f}')} | {_f(row['psnr'], '{:.2f}')} |")
    lines += ["", "PWC-Net: not available here (see notes)."]
    if excl:
        lines += ["", f"{excl} test frame(s) of the split {'are kept although they' if sp.get('kept_duplicates') else 'are left out: they'} "
                  "copy another frame (see notes)."]
    lines.append("")
    corr = results.get("correspondence")
    if corr:
        L = corr["L"]["character"]
        for key, row in corr["sets"].items():
            for part, title in (("reference", "reference -> each test frame"),
                                ("pairs", f"between {corr['pairs']} ordered pairs of test frames (Table 2)")):
                if not row[part]:
                    continue
                lines += [f"### Correspondences, {row['label']}: {title}", "",
                          f"PCK (%) per {'frame' if part == 'reference' else 'pair'}, averaged; L = {L:.1f} px "
                          "(the character's box). Pooled over all points in brackets.", "",
                          "| Method | PCK@0.1 | PCK@0.05 | PCK@0.025 | mean error (% of L) | points |",
                          "|---|---:|---:|---:|---:|---:|"]
                for m, r in row[part].items():
                    lines.append(f"| {CORR_LABELS.get(m, m)} | " + " | ".join(
                        f"{_pct(r[f'pck@{a:g}'])} ({_pct(r[f'pooled_pck@{a:g}'])})" for a in (0.1, 0.05, 0.025))
                        + f" | {_f(r['mean_error_pct'], '{:.2f}')} | {r['points']} |")
                lines.append("")
                if part == "pairs" and row.get("pairs_strict", {}).get("ours"):
                    r, st = row["pairs"].get("ours", {}), row["pairs_strict"]["ours"]
                    lines += [f"Ours carries {st['uncarried'] - r.get('uncarried', 0)} points that its fitted mesh of A "
                              f"just misses by the nearest triangle (within {100 * OUTLINE_SNAP:g} % of L); "
                              f"{r.get('uncarried', 0)} of {r.get('points', 0)} stay uncarried. Without that, "
                              "PCK@0.1 / 0.05 / 0.025 would be " + " / ".join(_pct(st[f'pck@{a:g}']) for a in (0.1, 0.05, 0.025))
                              + f" ({st['uncarried']} uncarried).", ""]
        for n in corr.get("notes", []):
            lines.append(f"- {n}")
        if corr.get("notes"):
            lines.append("")
    else:
        lines += ["### Correspondences", "",
                  f"Not computed: {results.get('ground_truth_note') or 'no ground truth'}.", ""]
    tf = results.get("template_fit")
    if tf and "vertex_error_pct" in tf:
        lines += ["### Template fit against the ground truth (ours)", "",
                  f"- template-point error {tf['vertex_error_px']:.2f} px ({tf['vertex_error_pct']:.2f} % of L)",
                  f"- PCK@0.1 / 0.05 / 0.025 reference -> frame: {_pct(tf.get('pck_01'))} / {_pct(tf.get('pck_005'))} / "
                  f"{_pct(tf.get('pck_0025'))} %",
                  f"- between test pairs: {_pct(tf.get('pair_pck_01'))} / {_pct(tf.get('pair_pck_005'))} / "
                  f"{_pct(tf.get('pair_pck_0025'))} %",
                  f"- coverage IoU {tf.get('iou', float('nan')):.3f}", ""]
    lines += _explained_md(results)
    return "\n".join(lines)


def _explained_md(results: dict) -> list[str]:
    """The frames the puppet cannot explain: how many, which, and PCK over flagged and
    unflagged frames."""
    ex = results.get("explained")
    if not ex:
        return []
    frames = ex["frames"]
    worst = sorted(frames, key=lambda n: -frames[n]["unexplained"])
    lines = ["### Frames the puppet cannot explain", "",
             f"{len(ex['flagged'])} of {len(frames)} test frames flagged: {ex['rule']} "
             f"(this run: {100 * ex['limit']:.1f} %)" + (": " + ", ".join(ex["flagged"]) if ex["flagged"] else "") + ".",
             "", "Least explained: " + ", ".join(f"{n} {100 * frames[n]['unexplained']:.1f} %" for n in worst[:5]) + ".",
             ""]
    corr = results.get("correspondence") or {}
    for row in corr.get("sets", {}).values():
        by = row.get("by_flag")
        if not by:
            continue
        lines += [f"PCK@0.05 over unflagged / flagged frames, {row['label']}:", "",
                  "| Method | ref -> frame unflagged | flagged | pairs unflagged | any flagged |",
                  "|---|---:|---:|---:|---:|"]
        keys = [k for k in CORR_LABELS if any(k in by[s][part] for s in by for part in ("reference", "pairs"))]
        for k in keys:
            cells = [_pct(by[s][part].get(k, {}).get("pck@0.05")) for part in ("reference", "pairs")
                     for s in ("unflagged", "flagged")]
            lines.append(f"| {CORR_LABELS.get(k, k)} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def _notes(results: dict) -> list[str]:
    from neuralpuppet.eval.evaluate import results_fit

    ours = results["ours"]
    fit = results_fit(ours).describe()
    notes = [
        "**L2 and SSE** (Table 1): " + results["l2_definition"],
        "**Reconstructions.** Ours, rendered: the puppet posed by the deformation network "
        f"(test-time fit: {fit}) and rendered; ours, generated: that rendering through the refinement network "
        "(when the run has one). Unwarped reference: the frame the puppet was built from, placed on the canvas like "
        "a frame. Flow: the reference warped backward to each test frame, `reference[p + flow(frame -> reference)[p]]`. "
        "DAE: a deforming autoencoder (Shu et al. 2018) trained here on the same training frames at the same size.",
        "**Honest split.** Test frames that copy a training frame or another test frame (RMS difference at most "
        "1 in 0..255 at the canvas), and frames that show the puppet's reference, do not count"
        + (" (kept here: --keep-duplicates)" if results.get("split", {}).get("kept_duplicates") else "") + ". "
        + "; ".join(f"{e['frame']} {e['why']}" for e in results.get("split", {}).get("excluded", [])[:12])
        + (" ..." if len(results.get("split", {}).get("excluded", [])) > 12 else ""),
        "**PWC-Net.** " + PWC_NOTE + " The paper's numbers are quoted below for context only: its L2 unit "
        "and image size are not stated, so they are not comparable with these in absolute terms.",
    ]
    corr = results.get("correspondence")
    if corr:
        notes.insert(2, "**PCK** (correspondences): " + corr["L_definition"] + " Reference -> frame: template points "
                     "visible in the frame, carried from the reference (ours: barycentric coordinates on the rest mesh "
                     "moved with the fitted mesh; flow: the flow reference -> frame). Between pairs (the paper's "
                     "Table 2): points visible in both A and B, located on A (ours: the top-most triangle of A's "
                     "fitted mesh, or within 2 % of L of it, its nearest triangle) and carried to B (flow: the flow A -> B). PCK per frame or pair, averaged; "
                     f"points a method cannot carry count as wrong. Ground truth: {corr['truth']}.")
    dae = results["baselines"].get("dae")
    if dae:
        notes.append(f"**DAE budget.** {dae['steps']} steps of batch {dae['batch_size']} in {dae['seconds']:.0f} s "
                     f"(ours: {ours['deform_steps']} steps"
                     + (f" in {ours['deform_train_seconds']:.0f} s" if ours['deform_train_seconds'] else "")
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
    n_test = len(results["test_frames"])
    head = [f"# Evaluation of `{results['run']}`", "",
            f"{n_test} test frames ({results['train_frames']} training frames), "
            f"{results['canvas_size']} x {results['canvas_size']} canvas; frames `{results['frames_source']}`; "
            f"ground truth: {results.get('ground_truth_note') or 'none'}.", ""]
    if "ours_l2_beats_flow" in s:
        head += [f"Ours beats the best flow ({s['best_flow_l2']}) on L2: **{'yes' if s['ours_l2_beats_flow'] else 'no'}** "
                 f"(rendered / best flow: {s['ours_rendered_l2_over_best_flow']:.3f} in L2, "
                 f"{s['ours_rendered_sse_over_best_flow']:.3f} in SSE)"
                 + (f"; on pair PCK@0.05: **{'yes' if s['ours_pair_pck_beats_flow'] else 'no'}**"
                    if "ours_pair_pck_beats_flow" in s else "") + ".", ""]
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


__all__ = ["EvalSettings", "Evaluation", "evaluate_run", "write_report", "load_run_frames", "find_truth",
           "reference_on_canvas", "markdown_tables", "report_images", "METHOD_LABELS", "CORR_LABELS"]
