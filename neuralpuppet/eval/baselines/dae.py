"""A compact Deforming Autoencoder (Shu et al. 2018), the paper's DAE baseline (Table 1).

An image is encoded into an appearance latent and a deformation latent. The texture
decoder paints a (3, S, S) image in a shared template space; the warp decoder paints
*positive differentials* of a sampling grid, which are integrated (cumulative sum along x
for the x coordinate, along y for the y coordinate) over the regular lattice, so the grid
is strictly increasing along each axis: it cannot fold. The output samples the texture
with that grid::

    z_app, z_warp = E(x)
    T = D_tex(z_app)                       # (B, 3, S, S) in [0, 1], template space
    d = (m + (1-m) softplus(D_warp(z_warp)) / ln 2) * 2/S   # (B, 2, S, S), m = MIN_DIFF; identity 2/S
    grid_x = -1 - 1/S + cumsum_x(d_x)      # normalised [-1, 1], align_corners=False
    grid_y = -1 - 1/S + cumsum_y(d_y)
    x_hat = grid_sample(T, grid)

Loss: L1 reconstruction + ``smooth_weight`` * total variation of the differentials (in
pixel units, 0 for any translation) + ``bias_weight`` * squared mean displacement of the
batch's grids from the identity lattice (pixels^2), Shu et al.'s "bias reduction" that
keeps the template in the average pose.

The warp decoder's last layer starts at zero, so the warp starts as the identity.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from neuralpuppet.errors import InputError


@dataclass(frozen=True)
class DAEConfig:
    """Settings of the DAE baseline.

    Attributes:
        size: square image side S (a power of two, at least 16).
        app_dim, warp_dim: sizes of the appearance and deformation latents.
        channels: width of the first conv layer (doubles per level, at most 8x).
        lr: Adam step size.
        batch_size: frames per step.
        smooth_weight: weight of the warp-smoothness (TV of the differentials) term.
        bias_weight: weight of the zero-mean-warp term.
    """

    size: int = 128
    app_dim: int = 32
    warp_dim: int = 32
    channels: int = 16
    lr: float = 1e-3
    batch_size: int = 16
    smooth_weight: float = 0.01
    bias_weight: float = 1e-3

    def __post_init__(self) -> None:
        s = int(self.size)
        if s < 16 or s & (s - 1):
            raise InputError(f"DAE size must be a power of two >= 16, got {self.size}")
        for name in ("app_dim", "warp_dim", "channels", "batch_size"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"DAE {name} must be at least 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise InputError(f"DAE lr must be positive, got {self.lr}")

    @property
    def levels(self) -> int:
        """Stride-2 levels between S and the 4 x 4 bottleneck."""
        return int(round(math.log2(self.size))) - 2


def _width(cfg: DAEConfig, level: int) -> int:
    return cfg.channels * min(2 ** level, 8)


class _Decoder(nn.Module):
    """z (B, Z) -> (B, C, S, S): a linear layer to 4 x 4, then transposed convs doubling the size."""

    def __init__(self, cfg: DAEConfig, z_dim: int, out_channels: int):
        super().__init__()
        L = cfg.levels
        self.top = _width(cfg, L - 1)
        self.fc = nn.Linear(z_dim, self.top * 16)
        layers: list[nn.Module] = []
        for level in range(L - 1, 0, -1):
            layers += [nn.ConvTranspose2d(_width(cfg, level), _width(cfg, level - 1), 4, 2, 1),
                       nn.BatchNorm2d(_width(cfg, level - 1)), nn.LeakyReLU(0.2)]
        layers.append(nn.ConvTranspose2d(_width(cfg, 0), out_channels, 4, 2, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        h = F.leaky_relu(self.fc(z), 0.2).view(len(z), self.top, 4, 4)
        return self.net(h)


MIN_DIFF = 0.05  # smallest grid spacing, pixels: the warp may compress at most 20x


def integrate_warp(raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Positive differentials integrated into a sampling grid that cannot fold.

    Args:
        raw: (B, 2, S, S) unconstrained warp-decoder output (0 = identity).

    Returns:
        grid: (B, S, S, 2) float, (x, y) normalised to [-1, 1] for ``grid_sample``
            (align_corners=False), strictly increasing in x along each row and in y down
            each column.
        diff: (B, 2, S, S) the differentials, in pixels: at least ``MIN_DIFF``, 1 for raw = 0.
    """
    B, C, H, W = raw.shape
    if C != 2 or H != W:
        raise InputError(f"warp decoder output must be (B, 2, S, S), got {tuple(raw.shape)}")
    S = W
    # (B, 2, S, S) >= MIN_DIFF > 0 (a floor, since softplus underflows to 0 in float32), 1 at raw = 0
    diff = MIN_DIFF + (1.0 - MIN_DIFF) * F.softplus(raw) / math.log(2.0)
    gx = -1.0 - 1.0 / S + torch.cumsum(diff[:, 0] * (2.0 / S), dim=2)  # along x (columns)
    gy = -1.0 - 1.0 / S + torch.cumsum(diff[:, 1] * (2.0 / S), dim=1)  # along y (rows)
    return torch.stack([gx, gy], dim=-1), diff


def identity_grid(S: int, device="cpu") -> torch.Tensor:
    """(S, S, 2) the identity lattice in ``grid_sample`` coordinates (align_corners=False)."""
    c = (torch.arange(S, dtype=torch.float32, device=device) * 2 + 1) / S - 1
    gy, gx = torch.meshgrid(c, c, indexing="ij")
    return torch.stack([gx, gy], dim=-1)


@dataclass
class DAEOutput:
    """image (B, 3, S, S) reconstruction; texture (B, 3, S, S); grid (B, S, S, 2); diff (B, 2, S, S)."""

    image: torch.Tensor
    texture: torch.Tensor
    grid: torch.Tensor
    diff: torch.Tensor


class DAE(nn.Module):
    """Deforming autoencoder: encoder, texture decoder, integral warp decoder."""

    def __init__(self, config: DAEConfig):
        super().__init__()
        self.config = config
        cfg = config
        layers: list[nn.Module] = []
        c_in = 3
        for level in range(cfg.levels):
            layers += [nn.Conv2d(c_in, _width(cfg, level), 4, 2, 1)]
            if level > 0:
                layers.append(nn.BatchNorm2d(_width(cfg, level)))
            layers.append(nn.LeakyReLU(0.2))
            c_in = _width(cfg, level)
        self.encoder = nn.Sequential(*layers, nn.Flatten(), nn.Linear(c_in * 16, cfg.app_dim + cfg.warp_dim))
        self.texture_decoder = _Decoder(cfg, cfg.app_dim, 3)
        self.warp_decoder = _Decoder(cfg, cfg.warp_dim, 2)
        last = self.warp_decoder.net[-1]
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        self.history: list[dict] = []

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, 3, S, S) in [0, 1] -> z_app (B, app_dim), z_warp (B, warp_dim)."""
        z = self.encoder(x * 2 - 1)
        return z[:, :self.config.app_dim], z[:, self.config.app_dim:]

    def decode(self, z_app: torch.Tensor, z_warp: torch.Tensor) -> DAEOutput:
        texture = torch.sigmoid(self.texture_decoder(z_app))  # (B, 3, S, S)
        grid, diff = integrate_warp(self.warp_decoder(z_warp))
        image = F.grid_sample(texture, grid, mode="bilinear", padding_mode="border", align_corners=False)
        return DAEOutput(image, texture, grid, diff)

    def forward(self, x: torch.Tensor) -> DAEOutput:
        return self.decode(*self.encode(x))


def dae_loss(model: DAE, out: DAEOutput, x: torch.Tensor) -> tuple[torch.Tensor, dict]:
    """Total loss and its terms (floats) for a batch ``x`` (B, 3, S, S)."""
    cfg = model.config
    S = x.shape[-1]
    rec = (out.image - x).abs().mean()
    d = out.diff
    smooth = (d[..., :, 1:] - d[..., :, :-1]).abs().mean() + (d[..., 1:, :] - d[..., :-1, :]).abs().mean()
    mean_disp = (out.grid.mean(0) - identity_grid(S, x.device)) * (S / 2)  # (S, S, 2) pixels
    bias = (mean_disp ** 2).sum(-1).mean()
    total = rec + cfg.smooth_weight * smooth + cfg.bias_weight * bias
    return total, {"total": float(total.detach()), "rec_l1": float(rec.detach()),
                   "smooth": float(smooth.detach()), "bias_px2": float(bias.detach())}


def _to_tensor(frames: np.ndarray, device) -> torch.Tensor:
    a = np.asarray(frames)
    if a.dtype != np.uint8 or a.ndim != 4 or a.shape[3] != 3 or a.shape[1] != a.shape[2]:
        raise InputError(f"frames must be (N, S, S, 3) uint8, got {a.shape} {a.dtype}")
    return torch.from_numpy(np.ascontiguousarray(a)).to(device).permute(0, 3, 1, 2).float().div(255.0)


def train_dae(frames_train: np.ndarray, steps: int, seed: int = 0, device: str = "cpu",
              config: DAEConfig | None = None, seconds: float | None = None,
              progress: bool = False) -> DAE:
    """Train a DAE on frames with Adam.

    Args:
        frames_train: (N, S, S, 3) uint8 training frames.
        steps: optimisation steps (batches of ``config.batch_size``).
        seed: seeds the weights and the batch order.
        config: settings; ``size`` is taken from the frames.
        seconds: optional wall-clock budget; training stops at whichever comes first.

    Returns:
        the trained :class:`DAE` in eval mode; ``dae.history`` holds per-step loss terms and
        ``dae.train_seconds`` the time spent.
    """
    if int(steps) < 1:
        raise InputError(f"DAE steps must be at least 1, got {steps}")
    x_all = _to_tensor(frames_train, device)
    N, _, S, _ = x_all.shape
    if N < 1:
        raise InputError("DAE: no training frames")
    cfg = config or DAEConfig(size=S)
    if cfg.size != S:
        cfg = DAEConfig(**{**asdict(cfg), "size": S})
    torch.manual_seed(seed)
    model = DAE(cfg).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(seed)
    t0 = time.perf_counter()
    model.train()
    for step in range(int(steps)):
        pick = torch.randint(N, (min(cfg.batch_size, N),), generator=gen)
        x = x_all[pick.to(device)]
        out = model(x)
        total, terms = dae_loss(model, out, x)
        if not torch.isfinite(total):
            raise InputError(f"DAE loss became {terms['total']} at step {step + 1}; try a lower lr")
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        model.history.append({"step": step + 1, **terms, "seconds": time.perf_counter() - t0})
        if progress and (step + 1) % 100 == 0:
            print(f"dae step {step + 1}/{steps}: L1 {terms['rec_l1']:.4f}", flush=True)
        if seconds is not None and time.perf_counter() - t0 >= seconds:
            break
    model.eval()
    model.train_seconds = time.perf_counter() - t0
    return model


@torch.no_grad()
def reconstruct(dae: DAE, frames: np.ndarray, batch_size: int = 16) -> np.ndarray:
    """(N, S, S, 3) uint8 frames -> (N, S, S, 3) uint8 DAE reconstructions."""
    device = next(dae.parameters()).device
    x = _to_tensor(frames, device)
    out = [dae(x[i:i + batch_size]).image for i in range(0, len(x), batch_size)]
    img = torch.cat(out).clamp(0, 1).mul(255).round().byte().permute(0, 2, 3, 1)
    return img.cpu().numpy()


@torch.no_grad()
def warp_grids(dae: DAE, frames: np.ndarray, batch_size: int = 16) -> np.ndarray:
    """(N, S, S, 2) float64: for each output pixel, the template-space position it samples (pixels)."""
    device = next(dae.parameters()).device
    x = _to_tensor(frames, device)
    S = x.shape[-1]
    g = torch.cat([dae(x[i:i + batch_size]).grid for i in range(0, len(x), batch_size)])
    return ((g.double() + 1) * (S / 2)).cpu().numpy()


def correspond_dae(grid_a: np.ndarray, grid_b: np.ndarray, points_a: np.ndarray) -> np.ndarray:
    """Carry points of A to B through the DAE's template space (nearest pixel of B).

    Args:
        grid_a, grid_b: (S, S, 2) from :func:`warp_grids`.
        points_a: (N, 2) canvas pixels in A.

    Returns:
        (N, 2) pixel centres of B whose template position is nearest to the point's.
    """
    from scipy.spatial import cKDTree

    from neuralpuppet.eval.baselines.flow import sample_flow

    S = grid_a.shape[0]
    t = sample_flow(grid_a, points_a)  # template positions of the points
    _, idx = cKDTree(grid_b.reshape(-1, 2)).query(t)
    r, c = np.divmod(idx, S)
    return np.stack([c + 0.5, r + 0.5], axis=-1).astype(np.float64)


__all__ = ["DAEConfig", "DAE", "DAEOutput", "integrate_warp", "identity_grid", "dae_loss", "train_dae",
           "reconstruct", "warp_grids", "correspond_dae"]
