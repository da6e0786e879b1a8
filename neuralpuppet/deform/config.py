"""Settings of the deformation stage (paper section 3.2 and what goes beyond it), no torch here.

Three frozen dataclasses, the one home of their defaults (the command line's flags and the
studio's training fields read them from here): the network's architecture
(:class:`DeformConfig`), the loss weights (:class:`LossWeights`) and the training
(:class:`TrainConfig`). Saved in ``RUN/config.json`` (sections ``model``, ``loss``, ``train``)
and read back by :func:`neuralpuppet.deform.stage.read_run_config`. Their messages name the
``train`` flag that sets each field.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from neuralpuppet.errors import InputError


@dataclass(frozen=True)
class DeformConfig:
    """Architecture of the deformation network.

    Attributes:
        canvas_size: S, the side of the square input frames (a power of two, 32 to 512).
        latent_dim: Z, size of the bottleneck z. 64 by default: enough for a few dozen
            joints' angles, small enough that in-betweening by interpolation stays smooth.
        encoder_base_channels: channels of the first conv; doubles each stride-2 level.
            16 keeps a batch of 16 frames at 128 x 128 near 50 ms forward plus backward on
            2 CPU cores (32 costs about three times that).
        encoder_max_channels: cap on channels.
        decoder_hidden: widths of the fully connected decoder's hidden layers.
        part_rigid: add the per-part rotation and translation head (see module doc).
        coordconv: append x, y coordinate channels to the input image.
    """

    canvas_size: int = 128
    latent_dim: int = 64
    encoder_base_channels: int = 16
    encoder_max_channels: int = 256
    decoder_hidden: tuple[int, ...] = (256, 512)
    part_rigid: bool = True
    coordconv: bool = True

    def __post_init__(self) -> None:
        S = self.canvas_size
        if S < 32 or S > 512 or S & (S - 1):
            raise InputError(f"--size must be a power of two from 32 to 512 (the canvas size), got {S}")
        if self.latent_dim < 1:
            raise InputError(f"--latent-dim must be at least 1, got {self.latent_dim}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["decoder_hidden"] = list(self.decoder_hidden)
        return d

    @staticmethod
    def from_dict(d: dict) -> "DeformConfig":
        d = dict(d)
        d["decoder_hidden"] = tuple(d.get("decoder_hidden", (256, 512)))
        return DeformConfig(**d)


@dataclass(frozen=True)
class LossWeights:
    """Weights of Eq. 4 and of the extra terms.

    Attributes:
        reg: lambda_1 of Eq. 4 (ARAP), 2500 as in the paper.
        joints: lambda_2 of Eq. 4, 1e4 as in the paper.
        mask: weight of the coverage-mask term (0 turns it off; not in the paper).
        pyramid_levels: number of coarser levels besides the full-resolution one (each halves
            the size and is blurred with a 1-pixel Gaussian at its own scale).
        coarse_fraction: fraction of training during which the weight moves from the
            coarsest level to full resolution; afterwards only full resolution counts.
        masked: characters in the wild (section 4.4): Eq. 10 instead of Eq. 1, plus Eq. 11.
        area: weight of the area loss (Eq. 11), 2e-3 as in the paper; used only when masked.
    """

    reg: float = 2500.0
    joints: float = 1e4
    mask: float = 1.0
    pyramid_levels: int = 3
    coarse_fraction: float = 0.4
    masked: bool = False
    area: float = 2e-3

    def __post_init__(self) -> None:
        if not (math.isfinite(self.mask) and self.mask >= 0):
            raise InputError(f"--mask-weight must be >= 0, got {self.mask}")
        if self.masked and self.mask > 0:
            raise InputError("masked (in-the-wild) loss: the frames' foreground masks are unknown there, "
                             f"so the mask term must be off (mask=0, got {self.mask})")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings of the deformation stage.

    Attributes:
        steps: optimisation steps (batches).
        batch_size: frames per batch.
        lr: Adam learning rate after warm-up.
        lr_final_fraction: the cosine schedule ends at ``lr * lr_final_fraction``.
        warmup_steps: linear warm-up from 0.
        grad_clip: global gradient-norm clip (robustness against a rare bad batch).
        seed: seeds weights, batch order and the split: same seed, same run.
        preview_every: write a preview PNG and the loss plot every so many steps.
        preview_seconds: also write the preview (not the plot) once this many seconds have
            passed since the last one, for a live view (``serve``'s training page); None: by
            steps only. Previews read the network in eval mode and draw no random numbers, so
            they do not change the run.
        checkpoint_every: write a checkpoint every so many steps (and at the end).
        tensorboard: also log scalars to RUN/tensorboard (needs the tensorboard package).
        search_at: fractions of training at which the limb search
            (:mod:`neuralpuppet.deform.search`, beyond the paper) is run on the network's fits
            of every training frame; where it lowers a frame's loss by more than
            ``search_min_gain`` (relative), the found vertices become that frame's
            pseudo-target until the next search. Empty: off (the paper's training).
        search_steps: vertex steps after each of the search's two rounds.
        search_min_steps: the fewest optimisation steps before a limb search or the joint
            review: earlier, the network has fitted nothing worth searching from, and each
            search costs as much as a few hundred steps; those planned earlier are skipped
            (``train`` says so).
        search_min_gain: relative loss drop that makes a search result a pseudo-target.
        pseudo_weight: weight of the pseudo-target term, mean squared vertex distance in
            pixels of the 128 x 128 reference canvas (a frame whose arm is 36 px off adds
            about 160 x weight, L_rec of such a frame is about 1000); it decays linearly to 0
            at the next search (or the end), so training ends on the paper's loss alone.
        pose_augment: frames of pose augmentation per step (:mod:`neuralpuppet.deform.augment`,
            beyond the paper): training poses with each limb turned at random, rendered, and
            the encoder taught to recover them. 0: off (the paper's training). Not used on
            characters in the wild (masked losses): their frames are not over the renderer's
            plain background.
        pose_limb_degrees: limb turns uniform in +- this many degrees.
        pose_global_degrees: rigid turn of the whole puppet, uniform in +- this many degrees.
        pose_shift: rigid shift of the whole puppet, uniform in +- this fraction of the canvas.
        pose_weight: weight of the pose-augmentation term, mean squared vertex distance in
            pixels of the 128 x 128 reference canvas (a fit 2 px off everywhere adds 40; the
            full-resolution L_rec of a well-fitted training frame is about 50-100).
        release_at: fraction of training at which the frames review the joints
            (:mod:`neuralpuppet.deform.joints`, beyond the paper), from the limb search's fits
            when it runs there (the default: with the first search): a joint whose two parts
            the frames show apart (by more than ``release_gap_px``) in more than
            ``release_fraction`` of the training frames is released. None: every joint is kept.
        release_gap_px, release_fraction: that rule's thresholds (pixels of the training
            canvas; a fraction of the training frames).
        test_frames: the test frames, as comma-separated names or patterns (``run_*,jump_*``:
            hold out whole animations); None: the random 70/30 split over groups of identical
            frames (:func:`~neuralpuppet.data.split.split_frames`).
    """

    steps: int = 3000
    batch_size: int = 16
    lr: float = 1e-3
    lr_final_fraction: float = 0.05
    warmup_steps: int = 50
    grad_clip: float = 100.0
    seed: int = 0
    preview_every: int = 250
    preview_seconds: float | None = None
    checkpoint_every: int = 250
    tensorboard: bool = False
    search_at: tuple[float, ...] = (0.3, 0.5, 0.7)
    search_steps: int = 30
    search_min_steps: int = 100
    search_min_gain: float = 0.02
    pseudo_weight: float = 10.0
    pose_augment: int = 8
    pose_limb_degrees: float = 40.0
    pose_global_degrees: float = 10.0
    pose_shift: float = 0.04
    pose_weight: float = 10.0
    release_at: float | None = 0.3
    release_gap_px: float = 3.0
    release_fraction: float = 0.1
    test_frames: str | None = None

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "preview_every", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise InputError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(self, name)}")
        if self.preview_seconds is not None and not (math.isfinite(self.preview_seconds) and self.preview_seconds > 0):
            raise InputError(f"--preview-seconds must be a positive number, got {self.preview_seconds}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise InputError(f"--lr must be a positive number, got {self.lr}")
        object.__setattr__(self, "search_at", tuple(float(f) for f in self.search_at))
        if any(not 0.0 < f < 1.0 for f in self.search_at):
            raise InputError(f"--search-at: fractions of training strictly between 0 and 1, got {list(self.search_at)}")
        if self.search_steps < 0 or self.pseudo_weight < 0 or self.search_min_gain < 0 or self.search_min_steps < 0:
            raise InputError("search_steps, search_min_steps, search_min_gain and pseudo_weight must be >= 0")
        if self.release_at is not None and not 0.0 < self.release_at < 1.0:
            raise InputError(f"release_at: a fraction of training strictly between 0 and 1, got {self.release_at}")
        if self.release_gap_px <= 0 or not 0.0 <= self.release_fraction < 1.0:
            raise InputError("release_gap_px must be > 0 and release_fraction in [0, 1)")
        flags = {"pose_augment": "--pose-augment", "pose_limb_degrees": "--pose-degrees"}
        for name in ("pose_augment", "pose_limb_degrees", "pose_global_degrees", "pose_shift", "pose_weight"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise InputError(f"{flags.get(name, name)} must be >= 0, got {value}")

    def release_step(self) -> int | None:
        """The optimisation step (0-based) before which the joints are reviewed, or None
        (also when that is before ``search_min_steps``)."""
        if self.release_at is None:
            return None
        step = max(1, int(round(self.release_at * self.steps)))
        return step if step >= self.search_min_steps else None

    def planned_search_steps(self) -> list[int]:
        """The steps ``search_at`` asks for, before ``search_min_steps`` is applied."""
        return sorted({max(1, int(round(f * self.steps))) for f in self.search_at if int(round(f * self.steps)) < self.steps})

    def search_steps_at(self) -> list[int]:
        """The optimisation steps (0-based) before which the limb search runs."""
        return [s for s in self.planned_search_steps() if s >= self.search_min_steps]

    def lr_at(self, step: int) -> float:
        """Learning rate for optimisation step ``step`` (0-based): warm-up then cosine."""
        if step < self.warmup_steps:
            return self.lr * (step + 1) / self.warmup_steps
        t = (step - self.warmup_steps) / max(1, self.steps - self.warmup_steps)
        lo = self.lr * self.lr_final_fraction
        return lo + 0.5 * (self.lr - lo) * (1 + math.cos(math.pi * min(1.0, t)))
