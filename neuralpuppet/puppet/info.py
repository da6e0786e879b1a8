"""Summary and quality measures of a built puppet (``neuralpuppet puppet info``)."""

from __future__ import annotations

import numpy as np

from neuralpuppet.geometry.mesh import mask_quality, min_angle_deg, signed_areas
from neuralpuppet.puppet.atlas import AtlasTile, part_masks_from_atlas
from neuralpuppet.puppet.model import PUPPET_FORMAT_VERSION, Puppet


def part_masks(puppet: Puppet) -> np.ndarray | None:
    """(P, H, W) bool part masks, recovered from the atlas alpha; None if the puppet has no
    ``meta["atlas_tiles"]`` (not built by :mod:`neuralpuppet.puppet.build`)."""
    tiles = puppet.meta.get("atlas_tiles")
    if not tiles:
        return None
    return part_masks_from_atlas(puppet.atlas, [AtlasTile.from_json(t) for t in tiles], puppet.image_size)


def describe(puppet: Puppet) -> dict:
    """One JSON-serialisable summary of a puppet.

    Keys: ``parts`` (names, back to front), ``vertices``, ``triangles``, ``joints``
    (``[part_a, part_b, x, y]``), ``min_angle_deg``, ``coverage`` (fraction of mask pixels
    covered by the mesh), ``outside`` (fraction of mesh area outside the masks),
    ``outside_max_px``, ``image_size``, ``atlas_size``, ``per_part``, ``completed_under_px`` (per
    part, the pixels of its amodal completion under the parts in front) and the build settings.
    """
    masks = part_masks(puppet)
    per_part = []
    n_mask = covered = 0.0
    area_all = area_out = 0.0
    fpart = puppet.face_part
    for k, name in enumerate(puppet.part_names):
        sel = np.flatnonzero(puppet.vertex_part == k)
        remap = np.full(puppet.num_vertices, -1, dtype=np.int64)
        remap[sel] = np.arange(len(sel))
        fk = remap[puppet.faces[fpart == k]]
        vk = puppet.vertices[sel]
        entry = {"name": name, "draw_order": k, "vertices": int(len(sel)), "triangles": int(len(fk)),
                 "min_angle_deg": round(min_angle_deg(vk, fk), 3)}
        if masks is not None:
            q = mask_quality(vk, fk, masks[k])
            area = float(np.abs(signed_areas(vk, fk)).sum())
            m = float(masks[k].sum())
            n_mask += m
            covered += q["coverage"] * m
            area_all += area
            area_out += q["outside"] * area
            entry.update(mask_px=int(m), coverage=round(q["coverage"], 5), outside=round(q["outside"], 5),
                         outside_max_px=round(q["outside_max_px"], 3))
        per_part.append(entry)
    joints = []
    for p, q in puppet.joints:
        x, y = puppet.vertices[p]
        joints.append([puppet.part_names[puppet.vertex_part[p]], puppet.part_names[puppet.vertex_part[q]], round(float(x), 3), round(float(y), 3)])
    meta = puppet.meta
    return {
        "format_version": PUPPET_FORMAT_VERSION,
        "parts": list(puppet.part_names),
        "vertices": puppet.num_vertices,
        "triangles": puppet.num_faces,
        "joints": joints,
        "min_angle_deg": round(min_angle_deg(puppet.vertices, puppet.faces), 3),
        "coverage": round(covered / n_mask, 5) if masks is not None and n_mask else None,
        "outside": round(area_out / area_all, 5) if masks is not None and area_all else None,
        "outside_max_px": max((e.get("outside_max_px", 0.0) for e in per_part), default=0.0) if masks is not None else None,
        "image_size": list(puppet.image_size),
        "atlas_size": [int(puppet.atlas.shape[1]), int(puppet.atlas.shape[0])],
        "triangulator": meta.get("triangulator"),
        "target_edge_px": meta.get("target_edge_px"),
        "subdivide": meta.get("subdivide"),
        "canvas_px_per_reference_px": meta.get("canvas_px_per_reference_px"),
        "joint_rule": meta.get("joint_rule", "overlaps"),
        "suggested_joints": meta.get("suggested_joints", []),
        "completed_under_px": meta.get("completed_under_px", {}),
        "source": meta.get("source"),
        "warnings": meta.get("warnings", []),
        "per_part": per_part,
    }


def format_summary(info: dict) -> str:
    """Readable multi-line text of :func:`describe`'s result."""
    lines = [
        f"{len(info['parts'])} parts, {info['vertices']} vertices, {info['triangles']} triangles, {len(info['joints'])} joints",
        f"image {info['image_size'][0]}x{info['image_size'][1]}, atlas {info['atlas_size'][0]}x{info['atlas_size'][1]}, "
        f"triangulator {info['triangulator']}, edge {info['target_edge_px'] and round(info['target_edge_px'], 2)} px"
        + (f" ({info['target_edge_px'] * info['canvas_px_per_reference_px']:.1f} px of the training canvas)"
           if info.get("canvas_px_per_reference_px") and info["target_edge_px"] else "")
        + f", subdivide {info['subdivide']}",
        f"min angle {info['min_angle_deg']:.1f} deg"
        + (f", coverage {100 * info['coverage']:.2f} %, outside {100 * info['outside']:.2f} % (max {info['outside_max_px']:.2f} px)"
           if info["coverage"] is not None else ""),
        "parts (back to front):",
    ]
    for e in info["per_part"]:
        extra = f", coverage {100 * e['coverage']:.1f} %" if "coverage" in e else ""
        lines.append(f"  {e['draw_order']:>2}  {e['name']:<16} {e['vertices']:>5} vertices {e['triangles']:>5} triangles, min angle {e['min_angle_deg']:.1f}{extra}")
    lines.append("joints:" if info["joints"] else "joints: none")
    for a, b, x, y in info["joints"]:
        lines.append(f"  {a} - {b} at ({x:.1f}, {y:.1f})")
    if info["suggested_joints"]:
        lines.append(f"suggested joints (overlaps the {info['joint_rule']} rule did not make hinges):")
        for j in info["suggested_joints"]:
            lines.append(f"  {j['parts'][0]} - {j['parts'][1]} at ({j['at'][0]:.1f}, {j['at'][1]:.1f}), "
                         f"{j['overlap_px']} px of overlap")
    for w in info["warnings"]:
        lines.append(f"warning: {w}")
    return "\n".join(lines)
