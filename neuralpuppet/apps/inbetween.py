"""In-betweening (paper section 4.1, Figure 5): interpolate the latents of keyframes.

Each keyframe is encoded, z_i = E(x_i); the latents are interpolated linearly with uniform
steps; every in-between z is decoded, rendered and (when the run has a refinement stage)
refined. With a test-time fit beyond the network (the default), z_i is the latent nearest to
keyframe i's fit v_i, and the small residual r_i = v_i - D(z_i) that the pose space cannot
hold is blended linearly along each segment (:func:`interpolate_vertices`), so that the
sequence starts and ends exactly on the keyframes' fits. Beside each generated frame, its nearest training frame by Euclidean distance in
image space shows whether the model generalises or copies.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

from neuralpuppet.errors import InputError

if TYPE_CHECKING:
    from neuralpuppet.deform.stage import DeformationModel


def interpolate_latents(z_keys: torch.Tensor, steps: int) -> torch.Tensor:
    """Piecewise-linear interpolation through keyframe latents with uniform steps.

    Args:
        z_keys: (K, Z) latents of K >= 2 keyframes, in order.
        steps: in-between frames inserted between each pair of consecutive keyframes (>= 0).

    Returns:
        (T, Z) with T = (K - 1) * (steps + 1) + 1; row j * (steps + 1) is keyframe j exactly,
        and consecutive rows are equally spaced along each segment.
    """
    if z_keys.ndim != 2 or z_keys.shape[0] < 2:
        raise InputError(f"need at least 2 keyframes, got latents of shape {tuple(z_keys.shape)}")
    if steps < 0:
        raise InputError(f"steps must be >= 0, got {steps}")
    n = steps + 1
    t = torch.arange(n, dtype=z_keys.dtype, device=z_keys.device) / n  # (n,) in [0, 1)
    a, b = z_keys[:-1], z_keys[1:]  # (K-1, Z)
    seg = a[:, None] + t[None, :, None] * (b - a)[:, None]  # (K-1, n, Z)
    return torch.cat([seg.reshape(-1, z_keys.shape[1]), z_keys[-1:]], 0)


def interpolate_vertices(z_keys: torch.Tensor, decode, fits: torch.Tensor | None, steps: int) -> torch.Tensor:
    """The in-between poses: D of the interpolated latents, plus the keyframes' residuals
    ``fits - D(z_keys)`` interpolated the same way (none when ``fits`` is None).

    Args:
        z_keys: (K, Z) keyframe latents; decode: the decoder, (T, Z) -> (T, V, 2).
        fits: (K, V, 2) the keyframes' fitted vertices, or None.

    Returns:
        (T, V, 2); row j * (steps + 1) is ``fits[j]`` (or D(z_keys[j])).
    """
    z = interpolate_latents(z_keys, steps)
    with torch.no_grad():
        verts = decode(z)
        if fits is not None:
            res = (fits.to(verts) - decode(z_keys)).flatten(1)  # (K, 2V)
            verts = verts + interpolate_latents(res, steps).reshape(verts.shape)
    return verts


@dataclass(frozen=True)
class InbetweenResult:
    """An interpolated sequence.

    Attributes:
        z: (T, Z) latents.
        vertices: (T, V, 2) normalised canvas coordinates.
        rendered: (T, 3, S, S) renderings over the run's background.
        generated: (T, 3, S, S) refined frames, or None without a refinement stage.
        key_index: (T,) int64, the keyframe a frame is (-1 for in-betweens).
        nearest_train_index: (T,) int64 frame index (into the run's frames) of the nearest
            training frame to each output (generated if present, else rendered); None when
            no training frames were given.
        nearest_distance: (T,) float Euclidean distance to it, over the (3, S, S) image in
            [0, 1]; None likewise.
    """

    z: torch.Tensor
    vertices: torch.Tensor
    rendered: torch.Tensor
    generated: torch.Tensor | None
    key_index: torch.Tensor
    nearest_train_index: torch.Tensor | None
    nearest_distance: torch.Tensor | None


def nearest_frames(images: torch.Tensor, candidates: torch.Tensor, indices=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest candidate by Euclidean distance in image space.

    Args:
        images: (T, 3, S, S); candidates: (N, 3, S, S), same size.
        indices: (N,) labels of the candidates (default 0..N-1).

    Returns:
        index (T,) int64 (labels), distance (T,) float.
    """
    if images.shape[1:] != candidates.shape[1:]:
        raise InputError(f"images {tuple(images.shape[1:])} and candidates {tuple(candidates.shape[1:])} differ in size")
    d = torch.cdist(images.flatten(1).double(), candidates.flatten(1).double().to(images.device))  # (T, N)
    dist, arg = d.min(1)
    labels = torch.arange(len(candidates)) if indices is None else torch.as_tensor(indices, dtype=torch.long)
    return labels[arg.cpu()], dist.float()


def inbetween(pipeline, keyframes: torch.Tensor, steps: int, train_images: torch.Tensor | None = None,
              train_indices=None, masks: torch.Tensor | None = None, fit=None) -> InbetweenResult:
    """Generate in-betweens of keyframes with a trained run.

    Args:
        pipeline: a :class:`~neuralpuppet.pipeline.Pipeline`.
        keyframes: (K, 3, S, S) float in [0, 1], on the run's canvas (K >= 2).
        steps: in-betweens per pair of consecutive keyframes.
        train_images: (N, 3, S, S) the run's training frames for the nearest-neighbour column.
        train_indices: (N,) their frame indices (labels of ``nearest_train_index``).
        masks: (K, 1, S, S) keyframe masks, used by the test-time fit.
        fit: the keyframes' test-time fit (:class:`~neuralpuppet.deform.fit_settings.FitSettings`,
            default the one every command uses); their z is the latent nearest to it
            (z = E(x) for the network alone, as the paper).

    Returns:
        :class:`InbetweenResult`; its keyframes are the keyframes' fits exactly.
    """
    from neuralpuppet.deform.fit import fit_frames

    model = pipeline.model
    S = model.canvas_size
    if keyframes.ndim != 4 or keyframes.shape[1:] != (3, S, S):
        raise InputError(f"keyframes must be (K, 3, {S}, {S}), got {tuple(keyframes.shape)}")
    m = None if masks is None else masks.to(model.device)
    out_fit = fit_frames(model, keyframes.to(model.device), m, settings=fit)
    z = interpolate_latents(out_fit.z, steps)
    verts = interpolate_vertices(out_fit.z, model.network.decode, out_fit.vertices, steps)
    out = pipeline.from_vertices(verts)
    key = torch.full((len(z),), -1, dtype=torch.long)
    key[torch.arange(0, len(z), steps + 1)] = torch.arange(len(keyframes))
    nn_i = nn_d = None
    if train_images is not None and len(train_images):
        shown = out.generated if out.generated is not None else out.rendered
        nn_i, nn_d = nearest_frames(shown, train_images, train_indices)
    return InbetweenResult(z.detach(), verts, out.rendered, out.generated, key, nn_i, nn_d)


def sequence_rgba(model: DeformationModel, result: InbetweenResult, size: int | None = None, generated: bool | None = None):
    """The frames of a result as (T, size, size, 4) uint8 straight-alpha RGBA, for export.

    Rendered frames are rendered again at ``size`` from the vertices, transparent. Generated
    frames (default when present) exist at the canvas size only: their alpha is the
    rendering's coverage, their colour is un-composited from the run's background
    (c = (g - (1 - a) bg) / a), and at another ``size`` they are resized (Lanczos), which
    adds no detail.
    """
    import numpy as np
    from PIL import Image

    from neuralpuppet.apps.export import straight_rgba
    from neuralpuppet.apps.highres import render_high_res

    S = model.canvas_size
    size = int(size or S)
    use_gen = result.generated is not None if generated is None else generated
    if use_gen and result.generated is None:
        raise InputError("this run has no refinement stage: no generated frames (train with --stage refine)")
    if not use_gen:
        return render_high_res(model, result.vertices, size)
    with torch.no_grad():
        a = model.renderer(result.vertices, S, background=None).rgba[:, 3:].clamp(0, 1)  # (T, 1, S, S)
        bg = torch.as_tensor(model.background, dtype=a.dtype, device=a.device).view(1, 3, 1, 1)
        g = result.generated.to(a.device)
        rgb = ((g - (1 - a) * bg) / a.clamp(min=1e-3)).clamp(0, 1)
        out = straight_rgba(torch.cat([rgb * a, a], 1))
    if size != S:
        out = np.stack([np.asarray(Image.fromarray(f).resize((size, size), Image.LANCZOS)) for f in out])
    return out
