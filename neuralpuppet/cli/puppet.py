"""``neuralpuppet puppet build|show|info``: make a layered puppet from a segmented frame."""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

from neuralpuppet.cli.options import say
from neuralpuppet.errors import InputError


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("puppet", help="build, show and inspect a layered puppet (paper section 3.1)",
                              description="Build, show and inspect a layered deformable puppet.")
    sub = p.add_subparsers(dest="puppet_command", metavar="ACTION", required=True)
    from neuralpuppet.puppet.build import BuildSettings

    d = BuildSettings()  # the defaults, written once there

    b = sub.add_parser(
        "build", help="build a puppet folder from a segmented reference frame",
        description="Build a puppet from a reference frame and its parts: a label map image, a folder of "
        "per-part masks (00_body.png, 01_head.png...), or a layered .psd/.ora file (one part per layer).",
    )
    b.add_argument("--image", metavar="REF", help="reference frame (optional for .psd/.ora: their composite is used)")
    b.add_argument("--parts", metavar="PARTS", required=True, help="label map image, mask folder, .psd or .ora file")
    b.add_argument("--order", metavar="NAME,NAME,...",
                   help="part names back to front; label i is the i-th name; for colour label maps name=#rrggbb")
    b.add_argument("--out", metavar="DIR", required=True, help="puppet folder to write")
    b.add_argument("--force", action="store_true", help="replace an earlier puppet at --out (never another folder, nor an input's)")
    b.add_argument("--joints", metavar="FILE", help="JSON file adding, moving or removing joints by part names")
    size = b.add_mutually_exclusive_group()
    size.add_argument("--edge-length", metavar="PX", type=float, default=None,
                      help="target triangle edge length in reference pixels (default: --canvas-edge pixels of the "
                      "training canvas)")
    size.add_argument("--canvas-edge", metavar="PX", type=float, default=d.canvas_edge_px,
                      help="target edge length in pixels of the --canvas-size training canvas that the character fills "
                      f"(default {d.canvas_edge_px:g}: the mesh density follows what the network sees, whatever the "
                      "reference's resolution)")
    size.add_argument("--target-vertices", metavar="N", type=int, help="choose the edge length for about N vertices in all")
    b.add_argument("--canvas-size", metavar="S", type=int, default=d.canvas_size,
                   help=f"the training canvas the mesh density is chosen for (train --size; default {d.canvas_size})")
    b.add_argument("--joint-rule", choices=("tree", "overlaps"), default=d.joint_rule,
                   help="tree (default): each part hinges to one parent, the overlapping part nearest the torso, and "
                   "the other overlaps are listed as suggestions; overlaps: every overlap of two parts is a hinge")
    b.add_argument("--subdivide", metavar="N", type=int, default=d.subdivide,
                   help=f"midpoint subdivision steps (default {d.subdivide})")
    b.add_argument("--triangulator", choices=("delaunay", "triangle"), default=d.triangulator,
                   help="delaunay: built in (default); triangle: Shewchuk's Triangle (pip install 'neuralpuppet[triangle]', non-commercial licence)")
    b.add_argument("--min-angle", metavar="DEG", type=float, default=d.min_angle_deg,
                   help=f"smallest triangle angle, 20..30 (default {d.min_angle_deg:g})")
    b.add_argument("--simplify", metavar="PX", type=float, default=d.simplify_px,
                   help="outline simplification tolerance, in canvas pixels (reference pixels with --edge-length); "
                   f"default {d.simplify_px:g}")
    b.add_argument("--grow-under", metavar="PX", type=int,
                   help="grow parts under the parts in front so touching parts overlap (default: 3 for label maps, else 0)")
    b.add_argument("--complete-under", action=argparse.BooleanOptionalAction, default=None,
                   help="a label-map part continues under the parts hung from it that are drawn in front of it, "
                   "to its convex hull (a body under its hand has no hand-shaped bite when the hand moves away); "
                   "default: on for label maps, off for amodal inputs (mask folders, PSD, ORA)")
    b.add_argument("--complete-max", metavar="PX", type=float, default=d.complete_max_px,
                   help=f"how far that reaches under a front part, canvas pixels (default {d.complete_max_px:g})")
    b.set_defaults(func=cmd_build)

    s = sub.add_parser("show", help="draw the wireframe, joints, draw order and atlas into a PNG")
    s.add_argument("dir", metavar="DIR", help="puppet folder")
    s.add_argument("--out", metavar="PNG", required=True, help="preview image to write")
    s.add_argument("--scale", type=float, help="upscaling factor (default: reference about 512 px tall)")
    s.set_defaults(func=cmd_show)

    i = sub.add_parser("info", help="print parts, sizes, joints and mesh quality")
    i.add_argument("dir", metavar="DIR", help="puppet folder")
    i.add_argument("--json", action="store_true", help="print one JSON object")
    i.set_defaults(func=cmd_info)
    return p


def _print_warnings(caught) -> None:
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)


def build_settings(args: argparse.Namespace):
    """The :class:`~neuralpuppet.puppet.build.BuildSettings` of parsed ``puppet build`` flags, validated."""
    from neuralpuppet.puppet.build import BuildSettings

    return BuildSettings(
        target_edge_px=args.edge_length,
        canvas_edge_px=args.canvas_edge,
        canvas_size=args.canvas_size,
        joint_rule=args.joint_rule,
        target_vertices=args.target_vertices,
        min_angle_deg=args.min_angle,
        subdivide=args.subdivide,
        triangulator=args.triangulator,
        simplify_px=args.simplify,
        grow_under_px=args.grow_under,
        complete_under=args.complete_under,
        complete_max_px=args.complete_max,
    ).validate()


def cmd_build(args: argparse.Namespace) -> int:
    from neuralpuppet.puppet.build import build_puppet, read_joints_file
    from neuralpuppet.puppet.model import save_puppet
    from neuralpuppet.puppet.sources import parse_order, read_parts
    from neuralpuppet.utils.io import atomic_dir, check_output_folder

    out = Path(args.out)
    check_output_folder(out, "puppet", args.force, [args.image, args.parts, args.joints])
    settings = build_settings(args)
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            joints = read_joints_file(args.joints) if args.joints else None
            source = read_parts(args.parts, args.image, parse_order(args.order))
            puppet = build_puppet(source, settings, joints)
        finally:
            _print_warnings(caught)
    with atomic_dir(out, force=True, kind="puppet") as tmp:  # checked above: new, empty or an earlier puppet
        save_puppet(puppet, tmp)
    say(
        f"wrote {out}: {len(puppet.part_names)} parts, {puppet.num_vertices} vertices, {puppet.num_faces} triangles, "
        f"{len(puppet.joints)} joints ({time.perf_counter() - t0:.2f} s)"
    )
    sugg = puppet.meta.get("suggested_joints", [])
    if sugg:
        say("suggested joints, not made (the parts also overlap there; add one with --joints FILE): "
              + ", ".join(f"{a}-{b}" for a, b in (j['parts'] for j in sugg)))
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    from neuralpuppet.puppet.model import load_puppet
    from neuralpuppet.puppet.show import preview
    from neuralpuppet.utils.io import refuse_inputs, write_image

    if args.scale is not None and not 0 < args.scale <= 16:
        raise InputError(f"--scale must lie in (0, 16], got {args.scale}")
    out, folder = Path(args.out), Path(args.dir)
    if out.is_dir():
        raise InputError(f"{out}: --out is a folder; give the preview's file name (PNG)")
    refuse_inputs(out, [folder / name for name in ("puppet.json", "atlas.png", "reference.png")], "puppet show")
    puppet = load_puppet(folder)
    if out.suffix.lower() != ".png":
        raise InputError(f"{out}: the preview is written as PNG; give a .png file name")
    write_image(out, preview(puppet, args.scale))
    say(f"wrote {out}")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    from neuralpuppet.puppet.info import describe, format_summary
    from neuralpuppet.puppet.model import load_puppet

    info = describe(load_puppet(args.dir))
    print(json.dumps(info) if args.json else format_summary(info))
    return 0
