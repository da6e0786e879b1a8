"""Compiled CPU kernels (numba) behind the differentiable stages.

Each kernel is one pass over pixels, parallel over jobs = (image, band of rows). Backward
kernels that accumulate into per-vertex gradients write into a private buffer per job, summed
afterwards, so there are no races. Everything is computed in float64; the torch wrappers cast
back to the caller's dtype. The torch implementations in the stage modules are the reference
for these and the path used on other devices.
"""

from __future__ import annotations

import contextlib
import math

import numba
import numpy as np


SERIAL_BELOW = 65536  # pixels: below this a parallel region costs more than it saves


@contextlib.contextmanager
def threads_for(num_pixels: int):
    """Run the kernels inside on one thread when the work is small (numba's setting is
    per calling thread, so this does not disturb other threads)."""
    if num_pixels >= SERIAL_BELOW or numba.get_num_threads() == 1:
        yield
        return
    old = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        yield
    finally:
        numba.set_num_threads(old)


def jobs_for(B: int, H: int) -> tuple[int, int]:
    """(rows per band, bands per image): at least 4 jobs per thread, 8 rows per band."""
    threads = max(1, numba.get_num_threads())
    bands = max(1, math.ceil(4 * threads / B))
    band = max(8, math.ceil(H / bands))
    return band, (H + band - 1) // band


# ---------------------------------------------------------------------------------------
# barycentrics
# ---------------------------------------------------------------------------------------
@numba.njit(parallel=True, cache=True, nogil=True)
def bary_fwd(vpx, faces, face_id, band, out):  # pragma: no cover - compiled
    # vpx (B, V, 2) pixels; face_id (B, H, W) i8; out (B, H, W, 3), zeros written where empty
    B, H, W = face_id.shape
    nb = (H + band - 1) // band
    for job in numba.prange(B * nb):
        b = job // nb
        r0 = (job % nb) * band
        for r in range(r0, min(H, r0 + band)):
            py = r + 0.5
            for c in range(W):
                f = face_id[b, r, c] - 1
                if f < 0:
                    out[b, r, c, 0] = 0.0
                    out[b, r, c, 1] = 0.0
                    out[b, r, c, 2] = 0.0
                    continue
                px = c + 0.5
                x0 = vpx[b, faces[f, 0], 0]
                y0 = vpx[b, faces[f, 0], 1]
                x1 = vpx[b, faces[f, 1], 0]
                y1 = vpx[b, faces[f, 1], 1]
                x2 = vpx[b, faces[f, 2], 0]
                y2 = vpx[b, faces[f, 2], 1]
                area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
                out[b, r, c, 0] = ((x2 - x1) * (py - y1) - (y2 - y1) * (px - x1)) / area
                out[b, r, c, 1] = ((x0 - x2) * (py - y2) - (y0 - y2) * (px - x2)) / area
                out[b, r, c, 2] = ((x1 - x0) * (py - y0) - (y1 - y0) * (px - x0)) / area


@numba.njit(parallel=True, cache=True, nogil=True)
def bary_bwd(vpx, faces, face_id, bary, grad, band, gbuf):  # pragma: no cover - compiled
    # grad (B, H, W, 3) f8 = dL/dbary; gbuf (jobs, V, 2) f8 zero-initialised, per-job dL/dvpx[b]
    B, H, W = face_id.shape
    nb = (H + band - 1) // band
    for job in numba.prange(B * nb):
        b = job // nb
        r0 = (job % nb) * band
        for r in range(r0, min(H, r0 + band)):
            py = r + 0.5
            for c in range(W):
                f = face_id[b, r, c] - 1
                if f < 0:
                    continue
                g0 = grad[b, r, c, 0]
                g1 = grad[b, r, c, 1]
                g2 = grad[b, r, c, 2]
                if g0 == 0.0 and g1 == 0.0 and g2 == 0.0:
                    continue
                px = c + 0.5
                i0 = faces[f, 0]
                i1 = faces[f, 1]
                i2 = faces[f, 2]
                x0 = vpx[b, i0, 0]
                y0 = vpx[b, i0, 1]
                x1 = vpx[b, i1, 0]
                y1 = vpx[b, i1, 1]
                x2 = vpx[b, i2, 0]
                y2 = vpx[b, i2, 1]
                ia = 1.0 / ((x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0))
                gw = g0 * bary[b, r, c, 0] + g1 * bary[b, r, c, 1] + g2 * bary[b, r, c, 2]
                gbuf[job, i0, 0] += (g1 * (py - y2) + g2 * (y1 - py) - gw * (y1 - y2)) * ia
                gbuf[job, i1, 0] += (g0 * (y2 - py) + g2 * (py - y0) - gw * (y2 - y0)) * ia
                gbuf[job, i2, 0] += (g0 * (py - y1) + g1 * (y0 - py) - gw * (y0 - y1)) * ia
                gbuf[job, i0, 1] += (g1 * (x2 - px) + g2 * (px - x1) - gw * (x2 - x1)) * ia
                gbuf[job, i1, 1] += (g0 * (px - x2) + g2 * (x0 - px) - gw * (x0 - x2)) * ia
                gbuf[job, i2, 1] += (g0 * (x1 - px) + g1 * (px - x0) - gw * (x1 - x0)) * ia


# ---------------------------------------------------------------------------------------
# interpolation
# ---------------------------------------------------------------------------------------
@numba.njit(parallel=True, cache=True, nogil=True)
def interp_fwd(attr, faces, face_id, bary, band, out):  # pragma: no cover - compiled
    # attr (Ba, V, C) with Ba in {1, B}; out (B, H, W, C), zeros written where empty
    B, H, W = face_id.shape
    C = attr.shape[2]
    shared = attr.shape[0] == 1
    nb = (H + band - 1) // band
    for job in numba.prange(B * nb):
        b = job // nb
        ba = 0 if shared else b
        r0 = (job % nb) * band
        for r in range(r0, min(H, r0 + band)):
            for c in range(W):
                f = face_id[b, r, c] - 1
                if f < 0:
                    for k in range(C):
                        out[b, r, c, k] = 0.0
                    continue
                w0 = bary[b, r, c, 0]
                w1 = bary[b, r, c, 1]
                w2 = bary[b, r, c, 2]
                i0 = faces[f, 0]
                i1 = faces[f, 1]
                i2 = faces[f, 2]
                for k in range(C):
                    out[b, r, c, k] = w0 * attr[ba, i0, k] + w1 * attr[ba, i1, k] + w2 * attr[ba, i2, k]


@numba.njit(parallel=True, cache=True, nogil=True)
def interp_bwd(attr, faces, face_id, bary, grad, band, need_attr, gbary, gattr):  # pragma: no cover
    # grad (B, H, W, C); gbary (B, H, W, 3) zeros written where empty; gattr (jobs, V, C) zero-init
    B, H, W = face_id.shape
    C = attr.shape[2]
    shared = attr.shape[0] == 1
    nb = (H + band - 1) // band
    for job in numba.prange(B * nb):
        b = job // nb
        ba = 0 if shared else b
        r0 = (job % nb) * band
        for r in range(r0, min(H, r0 + band)):
            for c in range(W):
                f = face_id[b, r, c] - 1
                if f < 0:
                    gbary[b, r, c, 0] = 0.0
                    gbary[b, r, c, 1] = 0.0
                    gbary[b, r, c, 2] = 0.0
                    continue
                i0 = faces[f, 0]
                i1 = faces[f, 1]
                i2 = faces[f, 2]
                s0 = 0.0
                s1 = 0.0
                s2 = 0.0
                for k in range(C):
                    g = grad[b, r, c, k]
                    s0 += g * attr[ba, i0, k]
                    s1 += g * attr[ba, i1, k]
                    s2 += g * attr[ba, i2, k]
                gbary[b, r, c, 0] = s0
                gbary[b, r, c, 1] = s1
                gbary[b, r, c, 2] = s2
                if need_attr:
                    w0 = bary[b, r, c, 0]
                    w1 = bary[b, r, c, 1]
                    w2 = bary[b, r, c, 2]
                    for k in range(C):
                        g = grad[b, r, c, k]
                        gattr[job, i0, k] += w0 * g
                        gattr[job, i1, k] += w1 * g
                        gattr[job, i2, k] += w2 * g


# ---------------------------------------------------------------------------------------
# antialiasing: discrete part (which pixel pairs, which edge)
# ---------------------------------------------------------------------------------------
MAX_WALK = 8  # faces a silhouette search may cross inside one part


@numba.njit(cache=True, nogil=True)
def _exit_edge(vpx, faces, adj, b, f, along, a0, s, direction):  # pragma: no cover - compiled
    """Boundary edge of the front surface that the ray from the front centre leaves through.

    The ray starts at the front pixel's centre inside face f and runs along the pair
    direction. When it leaves f through an internal edge (``adj >= 0``) the walk continues
    in the neighbouring face, up to MAX_WALK faces. Returns face * 3 + edge, or -1 when
    there is no crossing within one pixel or the edge is handled by the other pair axis.
    """
    perp = 1 - along
    prev = -1
    t_min = -1e-6
    for _step in range(MAX_WALK):
        best_t = np.inf
        best_k = -1
        for k in range(3):
            if prev >= 0 and adj[f, k] == prev:
                continue  # the edge we came in through
            ia = faces[f, k]
            ib = faces[f, (k + 1) % 3]
            pa = vpx[b, ia, along]
            pp = vpx[b, ia, perp]
            qa = vpx[b, ib, along]
            qp = vpx[b, ib, perp]
            den = qp - pp
            if den == 0.0 or (pp - s) * (qp - s) > 0.0:
                continue
            x = pa + (s - pp) * (qa - pa) / den
            t = (x - a0) * direction
            if t >= t_min and t < best_t:
                best_t = t
                best_k = k
        if best_k < 0 or best_t > 1.0 + 1e-6:
            return -1
        nxt = adj[f, best_k]
        if nxt < 0:
            ia = faces[f, best_k]
            ib = faces[f, (best_k + 1) % 3]
            d_along = abs(vpx[b, ib, along] - vpx[b, ia, along])
            d_perp = abs(vpx[b, ib, perp] - vpx[b, ia, perp])
            if along == 0:
                ok = d_along <= d_perp
            else:
                ok = d_along < d_perp
            return f * 3 + best_k if ok else -1
        prev = f
        f = nxt
        t_min = best_t - 1e-6
    return -1


@numba.njit(parallel=True, cache=True, nogil=True)
def aa_pairs(vpx, faces, adj, face_id, rank, group, band, counts, out, count_only):  # pragma: no cover
    """Pixel pairs across a surface boundary whose front surface's boundary edge lies between them.

    adj (F, 3) i8 face across edge k (vertex k -> k+1) inside the same group, -1 at boundaries.
    counts (jobs,) i8; out (M, 5) i8 rows (b, front_pix, back_pix, face, edge + 3 * axis),
    pix = r * W + c. Run once with count_only to size ``out``, then again to fill it at the
    offsets cumsum(counts) - counts.
    """
    B, H, W = face_id.shape
    nb = (H + band - 1) // band
    for job in numba.prange(B * nb):
        b = job // nb
        r0 = (job % nb) * band
        n = 0
        base = 0
        if not count_only:
            base = counts[job]
        for r in range(r0, min(H, r0 + band)):
            for c in range(W):
                fa = face_id[b, r, c]
                ga = group[fa - 1] if fa > 0 else -1
                ka = rank[fa - 1] + 1 if fa > 0 else 0
                for axis in range(2):
                    if axis == 0:
                        if c + 1 >= W:
                            continue
                        rb = r
                        cb = c + 1
                    else:
                        if r + 1 >= H:
                            continue
                        rb = r + 1
                        cb = c
                    fb = face_id[b, rb, cb]
                    gb = group[fb - 1] if fb > 0 else -1
                    if ga == gb:
                        continue
                    kb = rank[fb - 1] + 1 if fb > 0 else 0
                    a_front = ka > kb
                    ff = fa - 1 if a_front else fb - 1
                    direction = 1.0 if a_front else -1.0
                    if axis == 0:
                        a0 = (c if a_front else cb) + 0.5
                        s = r + 0.5
                    else:
                        a0 = (r if a_front else rb) + 0.5
                        s = c + 0.5
                    fk = _exit_edge(vpx, faces, adj, b, ff, axis, a0, s, direction)
                    if fk < 0:
                        continue
                    if not count_only:
                        i = base + n
                        pa = r * W + c
                        pb = rb * W + cb
                        out[i, 0] = b
                        out[i, 1] = pa if a_front else pb
                        out[i, 2] = pb if a_front else pa
                        out[i, 3] = fk // 3
                        out[i, 4] = fk % 3 + 3 * axis
                    n += 1
        if count_only:
            counts[job] = n


# ---------------------------------------------------------------------------------------
# bilinear texture (align_corners=False, border padding: torch grid_sample's semantics)
# ---------------------------------------------------------------------------------------
@numba.njit(parallel=True, cache=True, nogil=True)
def tex_fwd(atlas, uv, mask, use_mask, band, out):  # pragma: no cover - compiled
    # atlas (C, Ha, Wa); uv (B, H, W, 2); mask (B, H, W) bool, zeros written where False
    # when use_mask; out (B, C, H, W)
    C, Ha, Wa = atlas.shape
    B, H, W, _ = uv.shape
    nb = (H + band - 1) // band
    for job in numba.prange(B * nb):
        b = job // nb
        r0 = (job % nb) * band
        for r in range(r0, min(H, r0 + band)):
            for c in range(W):
                if use_mask and not mask[b, r, c]:
                    for k in range(C):
                        out[b, k, r, c] = 0.0
                    continue
                x = min(max(uv[b, r, c, 0] * Wa - 0.5, 0.0), Wa - 1.0)
                y = min(max(uv[b, r, c, 1] * Ha - 0.5, 0.0), Ha - 1.0)
                x0 = int(math.floor(x))
                y0 = int(math.floor(y))
                x1 = min(x0 + 1, Wa - 1)
                y1 = min(y0 + 1, Ha - 1)
                fx = x - x0
                fy = y - y0
                for k in range(C):
                    out[b, k, r, c] = ((1 - fx) * (1 - fy) * atlas[k, y0, x0] + fx * (1 - fy) * atlas[k, y0, x1]
                                       + (1 - fx) * fy * atlas[k, y1, x0] + fx * fy * atlas[k, y1, x1])


@numba.njit(parallel=True, cache=True, nogil=True)
def tex_bwd(atlas, uv, mask, use_mask, grad, band, need_atlas, guv, gatlas):  # pragma: no cover - compiled
    # grad (B, C, H, W); guv (B, H, W, 2) written everywhere; gatlas (jobs, C, Ha, Wa) zero-init
    C, Ha, Wa = atlas.shape
    B, H, W, _ = uv.shape
    nb = (H + band - 1) // band
    for job in numba.prange(B * nb):
        b = job // nb
        r0 = (job % nb) * band
        for r in range(r0, min(H, r0 + band)):
            for c in range(W):
                if use_mask and not mask[b, r, c]:
                    guv[b, r, c, 0] = 0.0
                    guv[b, r, c, 1] = 0.0
                    continue
                xr = uv[b, r, c, 0] * Wa - 0.5
                yr = uv[b, r, c, 1] * Ha - 0.5
                x = min(max(xr, 0.0), Wa - 1.0)
                y = min(max(yr, 0.0), Ha - 1.0)
                x0 = int(math.floor(x))
                y0 = int(math.floor(y))
                x1 = min(x0 + 1, Wa - 1)
                y1 = min(y0 + 1, Ha - 1)
                fx = x - x0
                fy = y - y0
                gx = 0.0
                gy = 0.0
                for k in range(C):
                    g = grad[b, k, r, c]
                    if g == 0.0:
                        continue
                    a00 = atlas[k, y0, x0]
                    a01 = atlas[k, y0, x1]
                    a10 = atlas[k, y1, x0]
                    a11 = atlas[k, y1, x1]
                    gx += g * ((1 - fy) * (a01 - a00) + fy * (a11 - a10))
                    gy += g * ((1 - fx) * (a10 - a00) + fx * (a11 - a01))
                    if need_atlas:
                        gatlas[job, k, y0, x0] += g * (1 - fx) * (1 - fy)
                        gatlas[job, k, y0, x1] += g * fx * (1 - fy)
                        gatlas[job, k, y1, x0] += g * (1 - fx) * fy
                        gatlas[job, k, y1, x1] += g * fx * fy
                # clamped coordinates carry no gradient (grid_sample's border padding)
                guv[b, r, c, 0] = gx * Wa if (xr > 0.0 and xr < Wa - 1.0) else 0.0
                guv[b, r, c, 1] = gy * Ha if (yr > 0.0 and yr < Ha - 1.0) else 0.0


# ---------------------------------------------------------------------------------------
# composite: premultiplied texture x coverage over the background, plus the coverage channel
# ---------------------------------------------------------------------------------------
@numba.njit(parallel=True, cache=True, nogil=True)
def comp_fwd(tex, face_id, bg, has_bg, band, out):  # pragma: no cover - compiled
    # tex (B, 4, H, W) premultiplied; bg (3,); out (B, 5, H, W): rgb, a, coverage
    B, _, H, W = tex.shape
    nb = (H + band - 1) // band
    for job in numba.prange(B * nb):
        b = job // nb
        r0 = (job % nb) * band
        for r in range(r0, min(H, r0 + band)):
            for c in range(W):
                if face_id[b, r, c] > 0:
                    a = tex[b, 3, r, c]
                    for k in range(3):
                        out[b, k, r, c] = tex[b, k, r, c] + ((1.0 - a) * bg[k] if has_bg else 0.0)
                    out[b, 3, r, c] = a
                    out[b, 4, r, c] = 1.0
                else:
                    for k in range(3):
                        out[b, k, r, c] = bg[k] if has_bg else 0.0
                    out[b, 3, r, c] = 0.0
                    out[b, 4, r, c] = 0.0


@numba.njit(parallel=True, cache=True, nogil=True)
def comp_bwd(face_id, grad, bg, has_bg, band, gtex):  # pragma: no cover - compiled
    # grad (B, 5, H, W); gtex (B, 4, H, W) written everywhere
    B, _, H, W = grad.shape
    nb = (H + band - 1) // band
    for job in numba.prange(B * nb):
        b = job // nb
        r0 = (job % nb) * band
        for r in range(r0, min(H, r0 + band)):
            for c in range(W):
                if face_id[b, r, c] > 0:
                    ga = grad[b, 3, r, c]
                    for k in range(3):
                        g = grad[b, k, r, c]
                        gtex[b, k, r, c] = g
                        if has_bg:
                            ga -= g * bg[k]
                    gtex[b, 3, r, c] = ga
                else:
                    for k in range(4):
                        gtex[b, k, r, c] = 0.0


# ---------------------------------------------------------------------------------------
# antialias blend: out = color + pair deltas, and its backward, without full-size scatters
# ---------------------------------------------------------------------------------------
@numba.njit(cache=True, nogil=True)
def blend_fwd(color, t, b, front, back, out):  # pragma: no cover - compiled
    # color, out (B, C, HW) (out a copy of color); t (M,) in [-.5, .5]; b/front/back (M,)
    C = color.shape[1]
    for m in range(t.shape[0]):
        bb = b[m]
        f = front[m]
        k = back[m]
        tm = t[m]
        for ch in range(C):
            d = color[bb, ch, f] - color[bb, ch, k]
            if tm >= 0.0:
                out[bb, ch, k] += tm * d
            else:
                out[bb, ch, f] += tm * d


@numba.njit(cache=True, nogil=True)
def blend_bwd(color, t, b, front, back, grad, gcolor, gt):  # pragma: no cover - compiled
    # grad (B, C, HW); gcolor (B, C, HW) a copy of grad; gt (M,) written
    C = color.shape[1]
    for m in range(t.shape[0]):
        bb = b[m]
        f = front[m]
        k = back[m]
        tm = t[m]
        acc = 0.0
        for ch in range(C):
            d = color[bb, ch, f] - color[bb, ch, k]
            g = grad[bb, ch, k] if tm >= 0.0 else grad[bb, ch, f]
            acc += g * d
            w = tm * g
            gcolor[bb, ch, f] += w
            gcolor[bb, ch, k] -= w
        gt[m] = acc
