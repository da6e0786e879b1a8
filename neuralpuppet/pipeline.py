"""The two stages chained, as the paper trains them (section 3.3: the cGAN is trained after
the deformation network, which stays frozen), and inference through both.

Above ``deform`` and ``refine`` in the layering; the CLI and the applications call it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from neuralpuppet.data.frames import FrameSet, to_tensor
from neuralpuppet.data.split import read_manifest
from neuralpuppet.deform.fit import FitResult, FitSettings, fit_frames
from neuralpuppet.deform.stage import DeformationModel, load_deformation_model
from neuralpuppet.utils.run_folder import CHECKPOINT, REFINE_DIR



def render_fits(model: DeformationModel, images: torch.Tensor, masks: torch.Tensor | None = None,
                batch_size: int = 16, fit: FitSettings | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Fit and render frames in batches.

    Args:
        images: (N, 3, S, S) in [0, 1].
        fit: the test-time fit (default :data:`~neuralpuppet.deform.fit.DEFAULT_FIT`).

    Returns:
        rendered (N, 3, S, S) over the model's background, vertices (N, V, 2) normalised.
    """
    rendered, verts = [], []
    for i in range(0, len(images), batch_size):
        x = images[i:i + batch_size].to(model.device)
        m = masks[i:i + batch_size].to(model.device) if masks is not None else None
        out = fit_frames(model, x, m, settings=fit)
        with torch.no_grad():
            rendered.append(model.render(out.vertices).rgb)
        verts.append(out.vertices)
    return torch.cat(rendered), torch.cat(verts)


def train_refine_stage(run_dir: str | Path, config, device: str = "cpu", resume: bool = False,
                       progress: bool = True, preview_seconds: float | None = None):
    """Train the refinement network of a run whose deformation stage is trained.

    The fitted puppet is rendered once for every training frame (the deformation network is
    frozen), fitted as at test time (:data:`~neuralpuppet.deform.fit.DEFAULT_FIT`), so that G
    learns on renderings like those it will refine; those renderings are G's inputs, the frames its L1 targets and the critic's
    real samples. Results go to ``RUN/refine/``. In a run in the wild (masked losses) the
    rendered coverage R(V, F, I^1) masks the critic's inputs and the L1 term (supplementary).
    """
    from neuralpuppet.refine.train import train_refinement

    run_dir = Path(run_dir)
    model = load_deformation_model(run_dir, device)
    manifest = read_manifest(run_dir)
    frames = manifest.load_frames()
    images, masks = to_tensor(frames)
    train = torch.as_tensor(manifest.train, dtype=torch.long)
    rendered, verts = render_fits(model, images[train], None if model.loss_weights.masked else masks[train])
    targets = images[train]
    cover = None
    if model.loss_weights.masked:  # in the wild: the critic sees frames masked by the rendered coverage
        with torch.no_grad():
            cover = torch.cat([model.render(verts[i:i + 16]).mask for i in range(0, len(verts), 16)]).cpu()
    return train_refinement(rendered.cpu(), targets, targets, config, run_dir / REFINE_DIR,
                            device=device, resume=resume, progress=progress, masks=cover,
                            preview_seconds=preview_seconds)


@dataclass
class PipelineOutput:
    """vertices (B, V, 2) normalised; rendered (B, 3, S, S); generated (B, 3, S, S) or None."""

    vertices: torch.Tensor
    rendered: torch.Tensor
    generated: torch.Tensor | None


@dataclass
class RunFrames:
    """The run's own frames, as its manifest records them.

    frameset: the frames on the run's canvas; images (N, 3, S, S) and masks (N, 1, S, S) float
    in [0, 1] on the model's device; train: (n,) int64 indices of the training frames.
    """

    frameset: FrameSet
    images: torch.Tensor
    masks: torch.Tensor
    train: np.ndarray


class Pipeline:
    """A trained run: the deformation model and, when trained, the refinement generator."""

    def __init__(self, run_dir: str | Path, device: str = "cpu"):
        self.run_dir = Path(run_dir)
        self.model = load_deformation_model(self.run_dir, device)
        self.generator = None
        if (self.run_dir / REFINE_DIR / CHECKPOINT).exists():
            from neuralpuppet.refine.stage import load_generator

            self.generator = load_generator(self.run_dir / REFINE_DIR, device)

    def run_frames(self) -> RunFrames:
        """Read the run's frames again from its manifest (InputError if they are gone or moved)."""
        from neuralpuppet.errors import InputError

        manifest = read_manifest(self.run_dir)
        fs = manifest.load_frames()
        S = self.model.canvas_size
        if fs.canvas_size != S:
            raise InputError(f"the run's frames are on a {fs.canvas_size} canvas, the model on {S}")
        images, masks = to_tensor(fs, device=self.model.device)
        return RunFrames(fs, images, masks, np.asarray(manifest.train, np.int64))

    def explanation_limit(self) -> tuple[float, str | None]:
        """The run's limit for flagging frames its puppet cannot explain
        (:func:`~neuralpuppet.deform.explained.training_limit`), computed once; and a note when
        the training frames cannot be read, so that the absolute limit alone is used."""
        from neuralpuppet.deform.explained import flag_limit, training_limit
        from neuralpuppet.errors import InputError

        if getattr(self, "_limit", None) is None:
            try:
                rf = self.run_frames()
                self._limit = (training_limit(self.model, rf.images, rf.masks, rf.train), None)
            except InputError as e:
                self._limit = (flag_limit(None), f"the run's training frames cannot be read ({e}); frames are "
                               "flagged by the absolute limit alone")
        return self._limit

    def fit(self, images: torch.Tensor, masks: torch.Tensor | None = None,
            settings: FitSettings | None = None) -> FitResult:
        """The puppet fitted to (B, 3, S, S) frames: vertices and latent codes (``settings``:
        default :data:`~neuralpuppet.deform.fit.DEFAULT_FIT`)."""
        m = None if masks is None else masks.to(self.model.device)
        return fit_frames(self.model, images.to(self.model.device), m, settings=settings)

    def from_vertices(self, vertices: torch.Tensor) -> PipelineOutput:
        with torch.no_grad():
            rendered = self.model.render(vertices).rgb
            generated = None
            if self.generator is not None:
                from neuralpuppet.refine.stage import refine_images

                generated = refine_images(self.generator, rendered)
        return PipelineOutput(vertices, rendered, generated)

    def __call__(self, images: torch.Tensor, masks: torch.Tensor | None = None,
                 fit: FitSettings | None = None) -> PipelineOutput:
        """Fit (``fit``: default :data:`~neuralpuppet.deform.fit.DEFAULT_FIT`), render and refine."""
        return self.from_vertices(self.fit(images, masks, fit).vertices)
