"""Training the deformation network (paper section 3.2) through the differentiable renderer.

A run folder holds everything a later command needs::

    RUN/config.json       model, training and loss settings, puppet hash, frames source
    RUN/manifest.json     the frames and the 70/30 train/test split (data layer)
    RUN/puppet/           a copy of the puppet
    RUN/checkpoint.pt     weights, optimiser, schedule, RNG states, loss history (atomic)
    RUN/losses.png        loss curves;  RUN/preview_*.png  input | rendering | wireframe
    RUN/pose_augment.png  training frames above the new poses the pose augmentation made from them

``train_deformation`` resumes a killed run from its last checkpoint and then gives the same
result as an uninterrupted run on the same machine.
"""

from __future__ import annotations

import json
import math
import random
import shutil
import sys
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from neuralpuppet.data.frames import CanvasTransform, FrameSet, to_tensor
from neuralpuppet.data.split import split_frames, write_manifest
from neuralpuppet.deform.arap import ArapTerms
from neuralpuppet.deform.joints import JOINTS_FILE
from neuralpuppet.deform.losses import (REFERENCE_SIDE, LossTerms, LossWeights, coverage_area, deformation_loss,
                                        nmr_coordinates)
from neuralpuppet.deform.model import DeformationNetwork, DeformConfig
from neuralpuppet.errors import CheckpointError, InputError, TrainingError
from neuralpuppet.puppet.model import Puppet, load_puppet, save_puppet
from neuralpuppet.render.renderer import PuppetRenderer
from neuralpuppet.utils.io import atomic_path, load_tensors, sweep_temporaries, write_json
from neuralpuppet.utils.signals import stop_between_steps

CHECKPOINT = "checkpoint.pt"
CONFIG = "config.json"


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
                raise InputError(f"{name.replace('_', '-')} must be at least 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise InputError(f"lr must be positive, got {self.lr}")
        object.__setattr__(self, "search_at", tuple(float(f) for f in self.search_at))
        if any(not 0.0 < f < 1.0 for f in self.search_at):
            raise InputError(f"search_at: fractions of training strictly between 0 and 1, got {list(self.search_at)}")
        if self.search_steps < 0 or self.pseudo_weight < 0 or self.search_min_gain < 0 or self.search_min_steps < 0:
            raise InputError("search_steps, search_min_steps, search_min_gain and pseudo_weight must be >= 0")
        if self.release_at is not None and not 0.0 < self.release_at < 1.0:
            raise InputError(f"release_at: a fraction of training strictly between 0 and 1, got {self.release_at}")
        if self.release_gap_px <= 0 or not 0.0 <= self.release_fraction < 1.0:
            raise InputError("release_gap_px must be > 0 and release_fraction in [0, 1)")
        for name in ("pose_augment", "pose_limb_degrees", "pose_global_degrees", "pose_shift", "pose_weight"):
            if getattr(self, name) < 0:
                raise InputError(f"{name.replace('_', '-')} must be >= 0, got {getattr(self, name)}")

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


def _check_fields(path: Path, section: str, cls, d: dict) -> None:
    """Each known field of a saved settings section has its default's type (numbers finite)."""
    import dataclasses

    defaults = cls()
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise CheckpointError(f"{path}: invalid run config: {section} has unknown field(s) {', '.join(unknown)}")
    optional = {f.name for f in dataclasses.fields(cls) if "None" in str(f.type)}
    for name, value in d.items():
        want = getattr(defaults, name)
        if value is None and name in optional:
            continue
        if isinstance(want, bool):
            ok = isinstance(value, bool)
        elif isinstance(want, int):
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif isinstance(want, float):
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        else:
            continue
        if not ok:
            raise CheckpointError(f"{path}: invalid run config: {section}.{name} is {value!r}, expected "
                                  f"{'a finite number' if isinstance(want, float) else type(want).__name__}")


def read_run_config(run_dir: str | Path) -> dict:
    """``RUN/config.json``, checked: an object whose sections build the run's settings.

    Raises:
        CheckpointError: missing, not JSON, or a section that is missing, mistyped or invalid,
            in one line naming the file and the field.
    """
    run_dir = Path(run_dir)
    path = run_dir / CONFIG
    if not path.exists():
        raise CheckpointError(f"{run_dir}: not a training run (no {CONFIG})")
    try:
        cfg = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path}: corrupt run config ({exc})") from None
    if not isinstance(cfg, dict):
        raise CheckpointError(f"{path}: invalid run config: the top level is a {type(cfg).__name__}, not an object")
    for key in ("model", "train", "loss", "transform"):
        if not isinstance(cfg.get(key), dict):
            raise CheckpointError(f"{path}: invalid run config: {key!r} is missing or not an object")
    if not isinstance(cfg.get("puppet_hash"), str):
        raise CheckpointError(f"{path}: invalid run config: 'puppet_hash' is missing or not a string")
    _check_fields(path, "train", TrainConfig, cfg["train"])
    _check_fields(path, "loss", LossWeights, cfg["loss"])
    try:
        DeformConfig.from_dict(cfg["model"])
        CanvasTransform.from_dict(cfg["transform"])
        LossWeights(**cfg["loss"])
    except (TypeError, ValueError, KeyError) as exc:
        raise CheckpointError(f"{path}: invalid run config ({exc.__class__.__name__}: {exc})") from None
    return cfg


def rest_in_canvas(puppet: Puppet, transform: CanvasTransform, source_size: tuple[int, int] | None) -> np.ndarray:
    """The puppet's rest vertices in normalised canvas coordinates, (V, 2) float64.

    The reference frame is expected to come from the same footage as the frames, so the
    frames' shared transform applies to it. If the reference was drawn at another
    resolution with the same aspect ratio, it is rescaled to the frames' size first.

    Raises:
        InputError: the reference's aspect ratio differs from the frames'.
    """
    v = puppet.vertices.astype(np.float64)
    if source_size is not None and tuple(source_size) != tuple(puppet.image_size):
        (fw, fh), (pw, ph) = source_size, puppet.image_size
        if abs(fw / fh - pw / ph) > 0.01:
            raise InputError(
                f"the puppet's reference frame is {pw}x{ph} but the frames are {fw}x{fh}: "
                "build the puppet from a frame of the same footage"
            )
        v = v * (fw / pw)
    return transform.to_canvas(v) / transform.canvas_size


@dataclass
class DeformationModel:
    """A trained (or training) deformation stage: puppet, network, renderer and settings."""

    puppet: Puppet
    network: DeformationNetwork
    renderer: PuppetRenderer
    arap: ArapTerms
    joints: torch.Tensor
    transform: CanvasTransform
    model_config: DeformConfig
    loss_weights: LossWeights
    background: tuple[float, float, float]
    device: torch.device
    source_size: tuple[int, int] | None = None  # (W, H) of the original frames the transform is for
    rest_area: float | None = None  # A_init of Eq. 11 (reference-canvas pixels), for masked losses only
    released: tuple[int, ...] = ()  # indices of the puppet's joints the frames released (deform.joints)
    _tree: object = field(default=None, repr=False)

    @property
    def canvas_size(self) -> int:
        return self.model_config.canvas_size

    def kinematic_tree(self):
        """The parts as a tree hung from the joints the run keeps (built once)."""
        if self._tree is None:
            from neuralpuppet.deform.search import kinematic_tree

            self._tree = kinematic_tree(self.puppet, self.joints.cpu().numpy())
        return self._tree

    def release(self, released) -> None:
        """Drop the puppet's joints with these indices from the joints term and the tree."""
        self.released = tuple(sorted(int(j) for j in released))
        keep = [j for j in range(len(self.puppet.joints)) if j not in set(self.released)]
        self.joints = torch.as_tensor(np.asarray(self.puppet.joints, np.int64).reshape(-1, 2)[keep],
                                      dtype=torch.long, device=self.device)
        self._tree = None

    def rest_pose(self, batch: int = 1) -> torch.Tensor:
        """(batch, V, 2) the rest vertices (no deformation), normalised, a new tensor."""
        return self.network.decoder.rest.detach()[None].repeat(batch, 1, 1)

    def render(self, vertices: torch.Tensor, size: int | None = None):
        """Render (B, V, 2) normalised vertices at ``size`` (default the canvas)."""
        return self.renderer(vertices, size or self.canvas_size, background=self.background)

    def loss(self, vertices, frames, masks, progress: float = 1.0) -> LossTerms:
        # Eq. 10 compares x * mask with the rendering over black
        bg = (0.0, 0.0, 0.0) if self.loss_weights.masked else self.background
        out = self.renderer(vertices, self.canvas_size, background=bg)
        return deformation_loss(out.rgba[:, :3], out.mask, frames, masks, vertices, self.arap,
                                self.joints, self.loss_weights, progress, rest_area=self.rest_area)

    @torch.no_grad()
    def frame_losses(self, vertices, frames, masks, joints: torch.Tensor | None = None) -> torch.Tensor:
        """(B,) the full-resolution loss of Eq. 4 (progress 1) of each frame on its own
        (``joints``: (J, 2) instead of the run's joints)."""
        bg = (0.0, 0.0, 0.0) if self.loss_weights.masked else self.background
        out = self.renderer(vertices, self.canvas_size, background=bg)
        return deformation_loss(out.rgba[:, :3], out.mask, frames, masks, vertices, self.arap,
                                self.joints if joints is None else joints, self.loss_weights, 1.0,
                                rest_area=self.rest_area, per_frame=True).total


def build_model(puppet: Puppet, transform: CanvasTransform, source_size, model_config: DeformConfig,
                loss_weights: LossWeights, background=(1.0, 1.0, 1.0), device="cpu") -> DeformationModel:
    device = torch.device(device)
    if transform.canvas_size != model_config.canvas_size:
        raise InputError(f"frames are on a {transform.canvas_size} canvas but the model expects {model_config.canvas_size}")
    rest = rest_in_canvas(puppet, transform, source_size)
    net = DeformationNetwork(model_config, rest, puppet.vertex_part, len(puppet.part_names)).to(device)
    arap = ArapTerms.from_mesh(nmr_coordinates(torch.as_tensor(rest)).numpy(), puppet.faces, device=device,
                               vertex_part=puppet.vertex_part)
    joints = torch.as_tensor(puppet.joints, dtype=torch.long, device=device)
    renderer = PuppetRenderer(puppet, device=device)
    rest_area = None
    if loss_weights.masked:  # A_init = sum R(V_init, F, I^1), once
        with torch.no_grad():
            v0 = torch.as_tensor(rest, dtype=torch.float32, device=device)[None]
            rest_area = float(coverage_area(renderer(v0, model_config.canvas_size, background=None).mask)[0])
    return DeformationModel(puppet, net, renderer, arap, joints, transform,
                            model_config, loss_weights, tuple(float(c) for c in background), device,
                            tuple(source_size) if source_size else None, rest_area)


@dataclass
class TrainResult:
    run_dir: Path
    steps: int
    history: list[dict]
    train_seconds: float
    model: DeformationModel = field(repr=False)


def _rng_state(gen: torch.Generator) -> dict:
    """RNG states as tensors and JSON strings (loadable with ``torch.load(weights_only=True)``)."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "sampler": gen.get_state(),
        "numpy": json.dumps([name, keys.tolist(), int(pos), int(has_gauss), float(cached)]),
        "python": json.dumps(random.getstate(), default=list),
    }


def _set_rng_state(state: dict, gen: torch.Generator) -> None:
    torch.set_rng_state(state["torch"])
    gen.set_state(state["sampler"])
    name, keys, pos, has_gauss, cached = json.loads(state["numpy"])
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    version, internal, gauss = json.loads(state["python"])
    random.setstate((version, tuple(internal), gauss))


def save_checkpoint(run_dir: Path, model: DeformationModel, optimizer, step: int, history: list[dict],
                    gen: torch.Generator, extra: dict | None = None, tensors: dict | None = None) -> Path:
    """Write RUN/checkpoint.pt atomically (a temporary file renamed into place).

    ``tensors``: more named tensors to keep (the limb search's pseudo-targets).
    """
    state = {
        "format": "neuralpuppet.deform.checkpoint",
        "version": 1,
        "step": step,
        "puppet_hash": model.puppet.content_hash(),
        "network": model.network.state_dict(),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "rng": _rng_state(gen),
        "history": json.dumps(history),
        "extra": json.dumps(extra or {}),
        **(tensors or {}),
    }
    with atomic_path(run_dir / CHECKPOINT) as tmp:
        torch.save(state, tmp)
    return run_dir / CHECKPOINT


def load_checkpoint(run_dir: Path, puppet: Puppet, map_location="cpu") -> dict:
    path = Path(run_dir) / CHECKPOINT
    if not path.exists():
        raise CheckpointError(f"{path}: no checkpoint (was the run trained?)")
    state = load_tensors(path, map_location)
    if not isinstance(state, dict) or state.get("format") != "neuralpuppet.deform.checkpoint":
        raise CheckpointError(f"{path}: not a neuralpuppet deformation checkpoint")
    if state["puppet_hash"] != puppet.content_hash():
        raise CheckpointError(
            f"{path}: this checkpoint was trained with another puppet (hash {state['puppet_hash'][:12]}, "
            f"given puppet {puppet.content_hash()[:12]}); train a new run for this puppet"
        )
    return state


def _reference_px2(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B,) mean squared distance between the vertices of (B, V, 2) ``a`` and ``b``, in squared
    pixels of the 128 x 128 reference canvas (the unit of the pseudo-target and pose terms)."""
    return ((a - b) * REFERENCE_SIDE).pow(2).sum(-1).mean(-1)


def _review_joints(model: DeformationModel, images: torch.Tensor, masks: torch.Tensor, config: TrainConfig,
                   fits: torch.Tensor | None = None):
    """The frames' review of the joints (:mod:`neuralpuppet.deform.joints`) from ``fits``: the limb
    search's from the network's fits (run here if it did not run at this step)."""
    from neuralpuppet.deform.joints import review_joints

    if fits is None:  # no search ran at this step: one for the review (the best hinged explanation)
        fits = _search_pseudo_targets(model, images, masks, config)["targets"]
    return review_joints(model, fits, images, masks, config.release_gap_px, config.release_fraction)


def _search_pseudo_targets(model: DeformationModel, images: torch.Tensor, masks: torch.Tensor,
                           config: TrainConfig) -> dict:
    """Run the limb search from the network's fits of the training frames (see TrainConfig)."""
    import time

    from neuralpuppet.deform.search import search_and_refine

    t0 = time.perf_counter()
    with torch.no_grad():
        start = torch.cat([model.network(images[i:i + 32]) for i in range(0, len(images), 32)])
    before = model.frame_losses(start, images, masks)
    found = search_and_refine(model, start, images, masks, refine_steps=config.search_steps)
    after = model.frame_losses(found, images, masks)
    active = after < before * (1.0 - config.search_min_gain)
    return {"targets": found.detach(), "active": active, "improved": int(active.sum()),
            "before": float(before.mean()), "after": float(torch.where(active, after, before).mean()),
            "seconds": time.perf_counter() - t0}


def _honest_split(puppet: Puppet, frames: FrameSet, config: TrainConfig, source_size, progress: bool = True):
    """The run's split (:func:`~neuralpuppet.data.split.split_frames`): the frames that show the
    puppet's reference are training frames, identical frames stay on one side."""
    import sys

    from neuralpuppet.data.frames import reference_on_canvas
    from neuralpuppet.data.truth import select_frames

    ref = reference_on_canvas(puppet.reference, frames.transform, source_size, frames.background)
    chosen = select_frames(frames.names, config.test_frames) if config.test_frames else None
    split = split_frames(frames.images, seed=config.seed, reference=ref, test=chosen)
    notes = []
    if split.reference_frames:
        notes.append(f"{len(split.reference_frames)} frame(s) show the reference and train "
                     f"({', '.join(frames.names[i] for i in split.reference_frames[:3])})")
    if split.duplicates:
        notes.append(f"{len(split.duplicates)} of {len(split.test)} test frames copy another frame and are left "
                     "out of the evaluation's headline figures")
    if notes and progress:
        print("split: " + "; ".join(notes), file=sys.stderr)
    return split


def train_deformation(
    puppet: Puppet,
    frames: FrameSet,
    run_dir: str | Path,
    model_config: DeformConfig | None = None,
    train_config: TrainConfig | None = None,
    loss_weights: LossWeights | None = None,
    device: str = "cpu",
    resume: bool = False,
    frames_source: str = "",
    frames_load: dict | None = None,
    progress: bool = True,
    stop_after: int | None = None,
    on_preview: Callable[[DeformationModel, int], None] | None = None,
    wild: dict | None = None,
    on_created: Callable[[Path], None] | None = None,
) -> TrainResult:
    """Train the deformation network on the training split of ``frames``.

    Args:
        puppet: the template.
        frames: normalised frames; their canvas size must equal ``model_config.canvas_size``.
        run_dir: the run folder (created; must not exist unless ``resume``).
        frames_source: where the frames came from (recorded in the manifest and config).
        frames_load: the ``load_frames`` settings to reload them (default: canvas, background).
        stop_after: stop (with a checkpoint) after this many steps of this call: used by the
            tests to simulate a killed run.
        wild: settings of a run on characters in the wild (crops, boxes source), recorded in
            config.json under ``"wild"``; such runs use the masked losses (``loss_weights.masked``).
        on_created: called once with the run folder after it is first written (not on
            resume), e.g. to store the crops the manifest points to.

    Raises:
        TrainingError: the run folder exists without ``resume``, or a loss became NaN/inf
            (the message names the step and the last good checkpoint).
        CheckpointError: resuming with another puppet or a corrupt checkpoint.
    """
    import time

    from neuralpuppet.deform.preview import write_loss_plot, write_preview

    run_dir = Path(run_dir)
    if resume and run_dir.is_dir():
        sweep_temporaries(run_dir, (CHECKPOINT,))  # a write killed half-way leaves its temporary file
    has_ckpt = (run_dir / CHECKPOINT).exists()
    if run_dir.exists() and any(run_dir.iterdir()) and not resume:
        hint = "continue it" if has_ckpt else "start it again (it holds no checkpoint yet)"
        raise TrainingError(f"{run_dir}: run folder exists; pass --resume to {hint} or choose another --out")
    restart = resume and not has_ckpt and run_dir.exists() and any(run_dir.iterdir())
    S = frames.canvas_size
    if restart:  # stopped before its first checkpoint: start again, with its settings if they were written
        print(f"note: {run_dir} holds no checkpoint yet (stopped before its first one): starting it again",
              file=sys.stderr)
        if (run_dir / CONFIG).exists() and train_config is None:
            saved = read_run_config(run_dir)
            model_config = model_config or DeformConfig.from_dict(saved["model"])
            train_config = TrainConfig(**saved["train"])
            loss_weights = loss_weights or LossWeights(**saved["loss"])
        for child in run_dir.iterdir():
            shutil.rmtree(child) if child.is_dir() else child.unlink()
    if resume and not has_ckpt:
        resume = False
    if resume:
        saved = read_run_config(run_dir)
        model_config = DeformConfig.from_dict(saved["model"])
        # runs written before the limb search or the pose augmentation existed did without them: keep them so
        train_config = TrainConfig(**{"search_at": (), "pose_augment": 0, "release_at": None, **saved["train"],
                                      **({"steps": train_config.steps} if train_config else {})})
        loss_weights = LossWeights(**saved["loss"])
    model_config = model_config or DeformConfig(canvas_size=S)
    train_config = train_config or TrainConfig()
    loss_weights = loss_weights or LossWeights()
    if loss_weights.masked and train_config.pose_augment:  # renderings over a plain background: not in the wild
        train_config = replace(train_config, pose_augment=0)
    if model_config.canvas_size != S:
        raise InputError(f"frames are {S} x {S} but --size is {model_config.canvas_size}")
    if len(frames) < 2:
        raise InputError(f"need at least 2 frames to train (a train and a test frame), got {len(frames)}")

    torch.manual_seed(train_config.seed)
    np.random.seed(train_config.seed)
    random.seed(train_config.seed)
    bg = tuple(c / 255.0 for c in frames.background)
    source_size = frames.source_sizes[0] if frames.source_sizes else None
    model = build_model(puppet, frames.transform, source_size, model_config, loss_weights, bg, device)
    net = model.network
    optimizer = torch.optim.Adam(net.parameters(), lr=train_config.lr)
    gen = torch.Generator().manual_seed(train_config.seed)
    images, masks = to_tensor(frames, device=device)

    history: list[dict] = []
    start = 0
    reviewed = False
    # pseudo-targets of the limb search: (N_train, V, 2) normalised vertices, which frames
    # have one, and the step range over which their weight decays to 0
    pseudo = {"targets": None, "active": None, "from": 0, "to": 0}
    if resume:
        from neuralpuppet.data.split import read_manifest

        recorded = read_manifest(run_dir)
        train_idx, test_idx = recorded.train, recorded.test
        state = load_checkpoint(run_dir, puppet, map_location=device)
        net.load_state_dict(state["network"])
        optimizer.load_state_dict(state["optimizer"])
        _set_rng_state(state["rng"], gen)
        history = json.loads(state["history"])
        start = int(state["step"])
        extra_state = json.loads(state.get("extra", "{}"))
        if extra_state.get("released_joints"):
            model.release(extra_state["released_joints"])
        reviewed = bool(extra_state.get("joints_reviewed", False))
        if state.get("pseudo_targets") is not None:
            p_from, p_to = json.loads(state["extra"]).get("pseudo_span", [0, 0])
            pseudo = {"targets": state["pseudo_targets"].to(device), "active": state["pseudo_active"].to(device),
                      "from": int(p_from), "to": int(p_to)}
    else:
        split = _honest_split(puppet, frames, train_config, source_size, progress)
        train_idx, test_idx = split.train, split.test
        run_dir.mkdir(parents=True, exist_ok=True)
        save_puppet(puppet, run_dir / "puppet")
        write_manifest(run_dir, frames, split, frames_source, seed=train_config.seed,
                       train_fraction=None if split.method == "chosen" else 0.7, load=frames_load)
        write_json(run_dir / CONFIG, {
            "format": "neuralpuppet.run",
            "version": 1,
            "stage": "deform",
            "puppet_hash": puppet.content_hash(),
            "frames_source": str(frames_source),
            "transform": frames.transform.to_dict(),
            "source_size": list(source_size) if source_size else None,
            "background": list(frames.background),
            "device_trained": str(device),
            "model": model_config.to_dict(),
            "train": asdict(train_config),
            "loss": loss_weights.to_dict(),
            **({"wild": wild} if wild is not None else {}),
        })
        if on_created is not None:
            on_created(run_dir)

    writer = None
    if train_config.tensorboard:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            raise InputError("--tensorboard needs the tensorboard package: pip install tensorboard") from None
        writer = SummaryWriter(str(run_dir / "tensorboard"))

    from tqdm import tqdm

    end = train_config.steps if stop_after is None else min(train_config.steps, start + stop_after)
    bar = tqdm(range(start, end), initial=start, total=train_config.steps, disable=not progress,
               desc="deform", dynamic_ncols=True)
    train_t = torch.as_tensor(train_idx, dtype=torch.long)
    t0 = time.perf_counter()
    prior_seconds = history[-1]["seconds"] if history else 0.0
    last_good = str(run_dir / CHECKPOINT) if has_ckpt and resume else "none yet"
    net.train()
    step = start
    search_steps = train_config.search_steps_at()
    skipped = [s for s in train_config.planned_search_steps() if s not in search_steps]
    if skipped and start == 0:
        print(f"note: limb search skipped at step(s) {', '.join(map(str, skipped))}: fewer than "
              f"{train_config.search_min_steps} steps before it (train longer, or --search-at none)", file=sys.stderr)
    row_of = torch.full((len(frames),), -1, dtype=torch.long)
    row_of[train_t] = torch.arange(len(train_t))
    n_pose = min(train_config.pose_augment, train_config.batch_size)
    if n_pose:
        from neuralpuppet.deform.augment import random_poses, write_pose_sheet
    release_step = train_config.release_step()

    def save(done: int) -> None:
        extra = {"pseudo_span": [pseudo["from"], pseudo["to"]], "joints_reviewed": reviewed,
                 "released_joints": list(model.released)}
        tensors = None
        if pseudo["targets"] is not None:
            tensors = {"pseudo_targets": pseudo["targets"].cpu(), "pseudo_active": pseudo["active"].cpu()}
        save_checkpoint(run_dir, model, optimizer, done, history, gen, extra=extra, tensors=tensors)

    with stop_between_steps() as stop:
        for step in bar:
            for g in optimizer.param_groups:
                g["lr"] = train_config.lr_at(step)
            history_note = {}
            found = None
            if step in search_steps:
                net.eval()
                found = _search_pseudo_targets(model, images[train_t], masks[train_t], train_config)
                net.train()
                nxt = [s_ for s_ in search_steps if s_ > step]
                pseudo = {"targets": found["targets"], "active": found["active"], "from": step,
                          "to": nxt[0] if nxt else train_config.steps}
                msg = (f"limb search at step {step}: {found['improved']} of {len(train_t)} training frames improved "
                       f"(mean loss {found['before']:.1f} -> {found['after']:.1f}) in {found['seconds']:.0f} s")
                if progress:
                    bar.write(msg)
                history_note.update({"search_step": step, "search_improved": found["improved"],
                                     "search_loss_before": found["before"], "search_loss_after": found["after"],
                                     "search_seconds": found["seconds"]})
            if release_step is not None and step >= release_step and not reviewed and len(puppet.joints):
                # from the search's fits where it just ran (the best hinged explanation of each frame)
                net.eval()
                review = _review_joints(model, images[train_t], masks[train_t], train_config,
                                        None if found is None else found["targets"])
                net.train()
                reviewed = True
                model.release(review.released)
                write_json(run_dir / JOINTS_FILE, review.to_json(puppet))
                names = [f"{puppet.part_names[puppet.vertex_part[p]]}-{puppet.part_names[puppet.vertex_part[q]]}"
                         for p, q in np.asarray(puppet.joints)[list(review.released)]]
                msg = (f"joints at step {step}: kept {len(puppet.joints) - len(review.released)} of {len(puppet.joints)}"
                       + (f", released {', '.join(names)} (the frames show those parts apart)" if names else ""))
                if progress:
                    bar.write(msg)
                history_note["released_joints"] = list(model.released)
            pick = train_t[torch.randint(len(train_t), (min(train_config.batch_size, len(train_t)),), generator=gen)]
            x, m = images[pick], masks[pick]
            has_pseudo = pseudo["targets"] is not None and step < pseudo["to"]
            if has_pseudo:
                rows = row_of[pick].to(pseudo["targets"].device)
                act = pseudo["active"][rows]  # (B,)
            verts = net(x)
            if n_pose:
                # pose augmentation: the first n_pose frames' poses (their pseudo-target where they
                # have one, else the network's fit as it stands), limbs turned at random, rendered
                with torch.no_grad():
                    base = verts[:n_pose].detach()
                    if has_pseudo:
                        base = torch.where(act[:n_pose, None, None], pseudo["targets"][rows[:n_pose]], base)
                    pose_v = random_poses(base, model.kinematic_tree(), train_config.pose_limb_degrees,
                                          train_config.pose_global_degrees,
                                          train_config.pose_shift, gen, vertex_part=puppet.vertex_part)
                    pose_x = model.render(pose_v).rgba[:, :3].clamp(0, 1)
                if step == 0:
                    write_pose_sheet(run_dir / "pose_augment.png", x[:n_pose], pose_x)
                pose_pred = net(pose_x)
            terms = model.loss(verts, x, m, progress=step / train_config.steps)
            if has_pseudo:
                decay = 1.0 - (step - pseudo["from"]) / max(1, pseudo["to"] - pseudo["from"])
                d2 = _reference_px2(verts, pseudo["targets"][rows])
                terms.pseudo = train_config.pseudo_weight * decay * (act.to(verts.dtype) * d2).mean()
                terms.total = terms.total + terms.pseudo
            if n_pose:
                terms.pose = train_config.pose_weight * _reference_px2(pose_pred, pose_v).mean()
                terms.total = terms.total + terms.pose
            if not torch.isfinite(terms.total):
                raise TrainingError(
                    f"loss became {float(terms.total.detach())} at step {step + 1} ({terms.items()}); "
                    f"last good checkpoint: {last_good}. Try a lower --lr."
                )
            optimizer.zero_grad(set_to_none=True)
            terms.total.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), train_config.grad_clip)
            optimizer.step()
            rec = {"step": step + 1, "lr": optimizer.param_groups[0]["lr"], **terms.items(), **history_note,
                   "seconds": prior_seconds + time.perf_counter() - t0}
            history.append(rec)
            bar.set_postfix(total=f"{rec['total']:.1f}", rec=f"{rec['rec']:.1f}", reg=f"{rec['reg']:.2e}",
                            joints=f"{rec['joints']:.2e}", **{k: f"{rec[k]:.1f}" for k in ("pseudo", "pose") if k in rec},
                            refresh=False)
            if writer is not None:
                for k in ("total", "rec", "reg", "joints", "mask", "lr", "pseudo", "pose"):
                    if k in rec:
                        writer.add_scalar(f"deform/{k}", rec[k], step + 1)
            done = step + 1
            if done % train_config.checkpoint_every == 0 or done == end or stop:
                save(done)
                last_good = str(run_dir / CHECKPOINT)
            if stop:
                print(f"stopped at step {done} of {train_config.steps} ({stop.name}); checkpoint written: "
                      f"train --out {run_dir} --resume continues", file=sys.stderr)
                raise KeyboardInterrupt
            if done % train_config.preview_every == 0 or done == train_config.steps:
                net.eval()
                write_preview(model, images, masks, train_idx, test_idx, run_dir / "preview_latest.png", step=done)
                write_loss_plot(history, run_dir / "losses.png")
                if on_preview is not None:
                    on_preview(model, done)
                net.train()
    bar.close()
    if writer is not None:
        writer.close()
    net.eval()
    seconds = history[-1]["seconds"] if history else 0.0
    return TrainResult(run_dir, len(history), history, seconds, model)


def load_deformation_model(run_dir: str | Path, device: str = "cpu") -> DeformationModel:
    """Load a trained run: puppet, network weights, renderer, settings.

    Raises:
        CheckpointError: missing, corrupt or foreign files.
    """
    run_dir = Path(run_dir)
    cfg = read_run_config(run_dir)
    puppet = load_puppet(run_dir / "puppet")
    if cfg.get("puppet_hash") != puppet.content_hash():
        raise CheckpointError(f"{run_dir}: the run's puppet folder does not match the puppet it was trained with")
    model = build_model(
        puppet, CanvasTransform.from_dict(cfg["transform"]), cfg.get("source_size"),
        DeformConfig.from_dict(cfg["model"]), LossWeights(**cfg["loss"]),
        tuple(c / 255.0 for c in cfg.get("background", (255, 255, 255))), device,
    )
    state = load_checkpoint(run_dir, puppet, map_location=device)
    model.network.load_state_dict(state["network"])
    model.network.eval()
    released = json.loads(state.get("extra", "{}")).get("released_joints")
    if released:
        model.release(released)
    return model
