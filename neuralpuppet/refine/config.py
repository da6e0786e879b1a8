"""Settings of the appearance refinement network (paper section 3.3), as one typed dataclass.

The same object sizes the networks, sets the loss weights and drives training; it is saved
as ``config.json`` beside every checkpoint and, as a plain dict, inside it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from neuralpuppet.errors import InputError

# Fields that may differ between a run and its resumption without changing its result:
# they say how long to train and how often to report, not what is trained.
RESUMABLE_FIELDS = ("steps", "preview_interval", "checkpoint_interval", "preview_rows")


@dataclass(frozen=True)
class RefineConfig:
    # --- generator G: pix2pix U-Net over the rendering, predicting a residual ---
    base_channels: int = 32  # channels of the first encoder level; doubled per level...
    max_channels: int = 256  # ...up to this cap (pix2pix: 64 -> 512)
    depth: int = 5  # encoder levels, each halves the size: S must be a multiple of 2**depth
    generator_norm: str = "instance"  # "instance" | "batch" | "none"; instance suits batches of 4
    dropout: float = 0.0  # decoder dropout (pix2pix uses 0.5 as noise; 0 keeps G deterministic)
    # --- critic D: PatchGAN, no sigmoid (WGAN), no batch norm (the GP is per sample) ---
    critic_channels: int = 32  # channels of the first critic layer, doubled per layer up to 8x
    critic_layers: int = 3  # stride-2 layers; 3 gives pix2pix's 70x70 patches
    critic_norm: str = "layer"  # "layer" | "instance" | "none" (WGAN-GP recommends layer norm)
    # --- losses (Eq. 5 and 6) ---
    # gamma_1 weighs the *mean* L1. The gradient penalty holds the critic's gradient near norm
    # 1 over the whole frame, while the mean L1's gradient has norm gamma_1 / sqrt(C*H*W) per
    # frame: 500 gives about 2.3 at 128x128, so L1 anchors the frame and the critic adds detail.
    # pix2pix's 100 (made for a bounded BCE loss) lets the critic win at this size (tests: L1
    # fell 20 % instead of 52 % in 60 steps). Scale it by sqrt(pixel ratio) for other sizes.
    gamma_1: float = 500.0
    gamma_2: float = 10.0  # gradient penalty weight (Gulrajani et al.; per frame, so size-free)
    # critic updates per generator update (Gulrajani et al.'s n_critic, 5 there: the critic's
    # gradient approximates the Wasserstein gradient only near the optimal critic). 1 here: on
    # gbot (600 steps, the same deformation run) 5 gave generated L2 1864 and 1 gave 1884 (0.421
    # and 0.425 of TV-L1's), at 0.46 s a step on 2 cores instead of 1.53: the L1 term (gamma_1)
    # anchors the frame, and each critic update with its gradient penalty costs more than the
    # generator's.
    critic_steps: int = 1
    # --- optimisation: Adam with WGAN-GP's betas ---
    generator_lr: float = 1e-4
    critic_lr: float = 1e-4
    betas: tuple[float, float] = (0.5, 0.9)
    batch_size: int = 4
    steps: int = 600  # generator updates (128x128: about 0.45 s each on 2 CPU cores)
    max_shift: int = 0  # augmentation: random translation in pixels (0 = off), never flips
    seed: int = 0
    # --- reporting ---
    preview_interval: int = 50  # steps between preview PNGs and loss plots
    checkpoint_interval: int = 50  # steps between checkpoints (one is always written at the end)
    preview_rows: int = 4  # frames shown in a preview (input | rendered | generated)

    def __post_init__(self) -> None:
        # JSON gives lists; keep the dataclass hashable and comparable.
        object.__setattr__(self, "betas", tuple(float(b) for b in self.betas))
        positive_ints = (
            "base_channels", "max_channels", "depth", "critic_channels", "critic_layers",
            "critic_steps", "batch_size", "steps", "preview_interval", "checkpoint_interval",
            "preview_rows",
        )
        for name in positive_ints:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise InputError(f"refine config: {name} must be a positive integer, got {value!r}")
        if self.max_channels < self.base_channels:
            raise InputError(
                f"refine config: max_channels ({self.max_channels}) is below base_channels "
                f"({self.base_channels})"
            )
        if self.generator_norm not in ("instance", "batch", "none"):
            raise InputError(
                f"refine config: generator_norm must be 'instance', 'batch' or 'none', "
                f"got {self.generator_norm!r}"
            )
        if self.critic_norm not in ("layer", "instance", "none"):
            raise InputError(
                f"refine config: critic_norm must be 'layer', 'instance' or 'none' (batch norm "
                f"breaks the per-sample gradient penalty), got {self.critic_norm!r}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise InputError(f"refine config: dropout must be in [0, 1), got {self.dropout}")
        for name in ("gamma_1", "gamma_2"):
            if not getattr(self, name) >= 0.0:
                raise InputError(f"refine config: {name} must be >= 0, got {getattr(self, name)}")
        for name in ("generator_lr", "critic_lr"):
            if not getattr(self, name) > 0.0:
                raise InputError(f"refine config: {name} must be > 0, got {getattr(self, name)}")
        if len(self.betas) != 2 or not all(0.0 <= b < 1.0 for b in self.betas):
            raise InputError(f"refine config: betas must be two numbers in [0, 1), got {self.betas}")
        if not isinstance(self.max_shift, int) or self.max_shift < 0:
            raise InputError(f"refine config: max_shift must be an integer >= 0, got {self.max_shift!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-serialisable dict (betas as a list)."""
        d = dataclasses.asdict(self)
        d["betas"] = list(self.betas)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "RefineConfig":
        """Inverse of :meth:`to_dict`. Unknown keys raise :class:`InputError`."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise InputError(f"refine config: unknown field(s) {', '.join(unknown)}")
        return cls(**d)

    def replace(self, **changes: Any) -> "RefineConfig":
        return dataclasses.replace(self, **changes)
