"""The deformation network (paper section 3.2, Figure 2): image -> latent -> vertex offsets.

Encoder E: a convolutional network from a frame x (B, 3, S, S) to a latent z (B, Z).
Decoder D: fully connected layers from z to vertex offsets (B, V, 2), added to the rest
vertices \\hat V. The predicted vertices go to the renderer with the puppet's faces and atlas.

All positions here are normalised canvas coordinates: (0, 0) top-left, (1, 1) bottom-right
(see docs/CONVENTIONS.md).

Beyond the paper (both optional, on by default, see :class:`DeformConfig`):

- CoordConv input: two channels holding x and y are appended to the image, which helps a
  convolutional encoder regress absolute positions (Liu et al. 2018).
- Part-rigid head: besides the free per-vertex offsets, the decoder predicts one rotation
  and translation per part, about the part's rest centroid. Offsets are then
  ``rigid_k(\\hat v) - \\hat v + free``. This is still a fully connected decoder of vertex
  offsets, but a limb's whole silhouette gradient now moves the limb as one piece, which
  is what makes large articulations converge from the rest pose.
"""

from __future__ import annotations

import contextlib
import math

import numpy as np
import torch
from torch import nn

from neuralpuppet.deform.arap import rotate2d
from neuralpuppet.deform.config import DeformConfig  # noqa: F401 (its home is deform.config; imported from here too)
from neuralpuppet.errors import InputError


class Encoder(nn.Module):
    """E: (B, 3, S, S) in [0, 1] -> z (B, Z).

    Stride-2 4x4 convs down to 4 x 4 (one level per halving), with an extra 3x3 conv at the
    levels of 16 x 16 and below where it is cheap, GroupNorm (batch statistics would tie
    a frame's latent to its batch), LeakyReLU; then one linear layer to z.
    """

    def __init__(self, config: DeformConfig):
        super().__init__()
        self.config = config
        levels = int(math.log2(config.canvas_size // 4))
        c_in = 3 + (2 if config.coordconv else 0)
        layers: list[nn.Module] = []
        c = config.encoder_base_channels
        for k in range(levels):
            c_out = min(config.encoder_base_channels * 2**k, config.encoder_max_channels)
            layers += [
                nn.Conv2d(c_in, c_out, 4, stride=2, padding=1),
                nn.GroupNorm(min(8, c_out), c_out),
                nn.LeakyReLU(0.2, inplace=True),
            ]
            if config.canvas_size >> (k + 1) <= 16:
                layers += [
                    nn.Conv2d(c_out, c_out, 3, padding=1),
                    nn.GroupNorm(min(8, c_out), c_out),
                    nn.LeakyReLU(0.2, inplace=True),
                ]
            c_in = c = c_out
        self.features = nn.Sequential(*layers)
        self.to_latent = nn.Linear(c * 16, config.latent_dim)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        B, C, H, W = images.shape
        S = self.config.canvas_size
        if C != 3 or H != S or W != S:
            raise InputError(f"encoder input must be (B, 3, {S}, {S}), got {tuple(images.shape)}")
        x = images * 2 - 1
        if self.config.coordconv:
            ys = torch.linspace(-1, 1, H, device=x.device, dtype=x.dtype)
            xs = torch.linspace(-1, 1, W, device=x.device, dtype=x.dtype)
            gy, gx = torch.meshgrid(ys, xs, indexing="ij")
            x = torch.cat([x, gx.expand(B, 1, H, W), gy.expand(B, 1, H, W)], 1)
        h = self.features(x)  # (B, c, 4, 4)
        return self.to_latent(h.flatten(1))  # (B, Z)


class Decoder(nn.Module):
    """D: z (B, Z) -> vertices (B, V, 2) = rest + offsets.

    The last layers start at zero, so an untrained decoder returns the rest pose.
    """

    def __init__(self, config: DeformConfig, rest: np.ndarray, vertex_part: np.ndarray, num_parts: int):
        super().__init__()
        self.config = config
        rest_t = torch.as_tensor(np.asarray(rest), dtype=torch.float32)  # (V, 2)
        part_t = torch.as_tensor(np.asarray(vertex_part), dtype=torch.long)  # (V,)
        self.register_buffer("rest", rest_t)
        self.register_buffer("vertex_part", part_t)
        counts = torch.bincount(part_t, minlength=num_parts).clamp(min=1).float()
        centroids = torch.zeros(num_parts, 2).index_add(0, part_t, rest_t) / counts[:, None]
        self.register_buffer("part_centroid", centroids)  # (P, 2)
        self.num_parts = num_parts
        V = rest_t.shape[0]
        dims = (config.latent_dim, *config.decoder_hidden)
        mlp: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            mlp += [nn.Linear(a, b), nn.LeakyReLU(0.2, inplace=True)]
        self.hidden = nn.Sequential(*mlp)
        self.to_offsets = nn.Linear(dims[-1], V * 2)
        nn.init.zeros_(self.to_offsets.weight)
        nn.init.zeros_(self.to_offsets.bias)
        if config.part_rigid:
            self.to_rigid = nn.Linear(dims[-1], num_parts * 3)  # (angle, tx, ty) per part
            nn.init.zeros_(self.to_rigid.weight)
            nn.init.zeros_(self.to_rigid.bias)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        B = z.shape[0]
        h = self.hidden(z)
        V = self.rest.shape[0]
        offsets = self.to_offsets(h).view(B, V, 2)  # (B, V, 2)
        verts = self.rest + offsets
        if self.config.part_rigid:
            rigid = self.to_rigid(h).view(B, self.num_parts, 3)  # (B, P, 3)
            angle = rigid[..., 0][:, self.vertex_part]  # (B, V)
            shift = rigid[..., 1:][:, self.vertex_part]  # (B, V, 2)
            c, s = torch.cos(angle), torch.sin(angle)
            rel = self.rest - self.part_centroid[self.vertex_part]  # (V, 2)
            rotated = rotate2d(rel, c, s)
            verts = verts + (rotated - rel) + shift
        return verts  # (B, V, 2)

    def jacobian(self, z: torch.Tensor) -> torch.Tensor:
        """dv/dz of :meth:`forward` at one latent, in closed form: (Z,) -> (V, 2, Z).

        Forward-mode through the MLP (Linear and LeakyReLU layers), the offsets and the per-part
        rigid transforms. About 30x faster than ``torch.func.jacfwd`` on the CPU (which spends
        its time in tracing, not arithmetic); the constrained solve (Eq. 9) needs one per
        Gauss-Newton iteration. Tested against ``torch.func.jacfwd``.
        """
        z = z.reshape(-1)
        h = z
        tangent = torch.eye(z.shape[0], dtype=z.dtype, device=z.device)  # dh/dz (Z, Z)
        for layer in self.hidden:
            if isinstance(layer, nn.Linear):
                h = layer(h)
                tangent = layer.weight.to(z.dtype) @ tangent
            elif isinstance(layer, nn.LeakyReLU):
                slope = torch.where(h > 0, 1.0, layer.negative_slope).to(z.dtype)
                h = torch.where(h > 0, h, h * layer.negative_slope)
                tangent = slope[:, None] * tangent
            else:  # pragma: no cover - the decoder is built from these two only
                raise TypeError(f"Decoder.jacobian: unsupported layer {type(layer).__name__}")
        V = self.rest.shape[0]
        J = (self.to_offsets.weight.to(z.dtype) @ tangent).view(V, 2, -1)  # (V, 2, Z)
        if self.config.part_rigid:
            rigid = self.to_rigid(h).view(self.num_parts, 3)
            Jr = (self.to_rigid.weight.to(z.dtype) @ tangent).view(self.num_parts, 3, -1)[self.vertex_part]  # (V, 3, Z)
            angle = rigid[:, 0][self.vertex_part]  # (V,)
            c, s = torch.cos(angle), torch.sin(angle)
            rel = (self.rest - self.part_centroid[self.vertex_part]).to(z.dtype)  # (V, 2)
            # d(rotated)/d(angle) = (-s x - c y, c x - s y)
            drot = torch.stack([-s * rel[:, 0] - c * rel[:, 1], c * rel[:, 0] - s * rel[:, 1]], -1)  # (V, 2)
            J = J + drot[:, :, None] * Jr[:, :1] + Jr[:, 1:]
        return J


class DeformationNetwork(nn.Module):
    """v = D(E(x)): the encoder and decoder together, with the puppet's rest pose inside."""

    def __init__(self, config: DeformConfig, rest: np.ndarray, vertex_part: np.ndarray, num_parts: int):
        super().__init__()
        self.config = config
        self.encoder = Encoder(config)
        self.decoder = Decoder(config, rest, vertex_part, num_parts)

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, S, S) -> z (B, Z)."""
        return self.encoder(images)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """z (B, Z) -> vertices (B, V, 2), normalised canvas coordinates."""
        return self.decoder(z)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.decode(self.encode(images))


@contextlib.contextmanager
def frozen(module: nn.Module):
    """Inside: ``module``'s parameters need no gradients (test-time optimisation of z or of
    the vertices through a fixed network); on exit each gets back its own flag."""
    flags = [p.requires_grad for p in module.parameters()]
    for p in module.parameters():
        p.requires_grad_(False)
    try:
        yield module
    finally:
        for p, f in zip(module.parameters(), flags):
            p.requires_grad_(f)
