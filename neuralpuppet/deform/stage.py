"""The deformation stage as one object: puppet, network, renderer and settings (Figure 2).

Everything that uses a trained deformation network (the pipeline, the applications, the
evaluation, the command line) imports it from here, not from the training loop:

- :class:`DeformationModel`: v = D(E(x)), the renderer R(V, F, I_uv), the ARAP terms of Eq. 2
  and the joints of Eq. 3, the loss of Eq. 4 (:meth:`DeformationModel.loss`), the kinematic
  tree of the joints the run keeps (built once).
- :func:`build_model`: a fresh one for a puppet and a canvas.
- :func:`load_deformation_model`: a trained run folder's (``RUN/config.json``,
  ``RUN/checkpoint.pt``, ``RUN/puppet/``), with one-line errors for foreign or broken files.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from neuralpuppet.data.frames import CanvasTransform
from neuralpuppet.deform.arap import ArapTerms
from neuralpuppet.deform.config import TrainConfig
from neuralpuppet.deform.losses import (
    LossTerms,
    LossWeights,
    coverage_area,
    deformation_loss,
    nmr_coordinates,
)
from neuralpuppet.deform.model import DeformationNetwork, DeformConfig
from neuralpuppet.errors import CheckpointError, InputError
from neuralpuppet.puppet.model import Puppet, load_puppet
from neuralpuppet.puppet.skeleton import KinematicTree, kinematic_tree, look_alike_pairs
from neuralpuppet.render.renderer import PuppetRenderer
from neuralpuppet.utils import run_folder

CHECKPOINT = run_folder.CHECKPOINT
CONFIG = run_folder.CONFIG
CHECKPOINT_VERSION = 1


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
    _pairs: list | None = field(default=None, repr=False)

    @property
    def canvas_size(self) -> int:
        return self.model_config.canvas_size

    def kinematic_tree(self) -> KinematicTree:
        """The parts as a tree hung from the joints the run keeps
        (:func:`~neuralpuppet.puppet.skeleton.kinematic_tree`, built once)."""
        if self._tree is None:
            self._tree = kinematic_tree(self.puppet, self.joints.cpu().numpy())
        return self._tree

    def look_alike_pairs(self) -> list:
        """The puppet's look-alike parts under the run's tree (:func:`~neuralpuppet.puppet.skeleton.look_alike_pairs`),
        found once: every search of a training run and every test-time fit asks for them."""
        if self._pairs is None:
            self._pairs = look_alike_pairs(self.puppet, self.kinematic_tree())
        return self._pairs

    def release(self, released) -> None:
        """Drop the puppet's joints with these indices from the joints term and the tree."""
        self.released = tuple(sorted(int(j) for j in released))
        keep = [j for j in range(len(self.puppet.joints)) if j not in set(self.released)]
        self.joints = torch.as_tensor(np.asarray(self.puppet.joints, np.int64).reshape(-1, 2)[keep],
                                      dtype=torch.long, device=self.device)
        self._tree = None
        self._pairs = None  # found under the tree, which changes with the joints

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


def load_checkpoint(run_dir: Path, puppet: Puppet, map_location="cpu") -> dict:
    """``RUN/checkpoint.pt`` of the deformation stage, checked against ``puppet``."""
    path = Path(run_dir) / CHECKPOINT
    state = run_folder.load_checkpoint(path, "deform", CHECKPOINT_VERSION, map_location,
                                       missing="no checkpoint (was the run trained?)")
    for key, kind in (("puppet_hash", str), ("network", dict)):
        if not isinstance(state.get(key), kind):
            raise CheckpointError(f"{path}: incomplete deformation checkpoint: {key!r} is missing or not a "
                                  f"{'string' if kind is str else 'dict of tensors'} (a damaged file?)")
    if state["puppet_hash"] != puppet.content_hash():
        raise CheckpointError(
            f"{path}: this checkpoint was trained with another puppet (hash {state['puppet_hash'][:12]}, "
            f"given puppet {puppet.content_hash()[:12]}); train a new run for this puppet"
        )
    return state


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
    restore_network(model.network, state, run_dir / CHECKPOINT)
    model.network.eval()
    try:
        released = json.loads(state.get("extra", "{}")).get("released_joints")
        if released:
            model.release(released)
    except (TypeError, ValueError, AttributeError, IndexError) as exc:
        raise CheckpointError(f"{run_dir / CHECKPOINT}: the released joints cannot be read "
                              f"({exc.__class__.__name__}: {one_line(exc)})") from None
    return model


def one_line(exc: BaseException, limit: int = 240) -> str:
    """An exception's message on one line (torch's load_state_dict lists its problems on several), cut at ``limit``."""
    text = " ".join(str(exc).split())
    return text if len(text) <= limit else text[:limit - 3] + "..."


def restore_network(network: torch.nn.Module, state: dict, path: Path) -> None:
    """Load ``state["network"]`` into ``network``, strictly.

    Raises:
        CheckpointError: weights of other shapes, or keys missing or left over: a checkpoint of
            another model configuration than the run's config.json, or a damaged one.
    """
    try:
        network.load_state_dict(state["network"])
    except (RuntimeError, TypeError, ValueError, KeyError, AttributeError) as exc:
        raise CheckpointError(f"{path}: the weights do not fit the network of the run's {CONFIG} ({one_line(exc)}); "
                              "the checkpoint and the config are of different runs, or the file is damaged") from None
