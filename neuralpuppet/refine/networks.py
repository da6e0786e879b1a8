"""The two networks of the appearance refinement stage (paper section 3.3, Figure 2).

- :class:`UNetGenerator` G: the pix2pix U-Net, from the rendering of the fitted puppet to the
  final frame. It predicts a *residual* over the rendering: the rendering is already close to
  the target (Table 1: refinement lowers the error by about 10 %), so G only has to learn the
  difference (shading, redrawn lines, small out-of-plane changes). Its last layer starts at
  zero, so an untrained G is exactly the identity and training never starts worse than the
  rendering.
- :class:`PatchCritic` D: the pix2pix PatchGAN, one unbounded score per patch (a WGAN critic:
  no sigmoid) and no batch norm, because the gradient penalty is taken per sample and batch
  norm would couple the samples of a batch.

Both are sized by :class:`~neuralpuppet.refine.config.RefineConfig` and are fully
convolutional: any image size that is a multiple of ``2**depth`` works with the same weights.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from neuralpuppet.errors import InputError
from neuralpuppet.refine.config import RefineConfig


class _ClampTowardRange(torch.autograd.Function):
    """Clamp to [0, 1] forward; backward, let the gradient through wherever a descent step
    would move the value back into range (and everywhere inside it).

    A plain ``clamp`` has zero gradient outside [0, 1]: a pixel pushed past white whose target
    is grey would never be pulled back. A sigmoid avoids that but needs huge logits for the
    pure white and black that fill cartoons. This keeps outputs exactly in [0, 1] with no
    dead gradients in the direction that matters.
    """

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:  # noqa: D401
        ctx.save_for_backward(x)
        return x.clamp(0.0, 1.0)

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:
        (x,) = ctx.saved_tensors
        # gradient descent moves x by -lr * grad: above 1 that helps only if grad > 0.
        keep = ((x >= 0.0) & (x <= 1.0)) | ((x > 1.0) & (grad > 0)) | ((x < 0.0) & (grad < 0))
        return grad * keep


def clamp_toward_range(x: Tensor) -> Tensor:
    """``x.clamp(0, 1)`` whose gradient is not blocked when it points back into range.

    Shape: any. Returns the same shape and dtype.
    """
    return _ClampTowardRange.apply(x)


def _check_images(x: Tensor, name: str, multiple: int, minimum: int) -> None:
    if not isinstance(x, Tensor):
        raise InputError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if x.ndim != 4 or x.shape[1] != 3:
        raise InputError(f"{name}: expected images of shape (B, 3, H, W), got {tuple(x.shape)}")
    H, W = x.shape[-2:]
    if H % multiple or W % multiple:
        raise InputError(
            f"{name}: image size {H}x{W} must be a multiple of {multiple} (2**depth in the refine config)"
        )
    if H < minimum or W < minimum:
        raise InputError(
            f"{name}: image size {H}x{W} must be at least {minimum} (set by the layer count in the refine config)"
        )


def _generator_norm(kind: str, channels: int) -> nn.Module:
    if kind == "instance":
        return nn.InstanceNorm2d(channels, affine=True)
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    return nn.Identity()


def _critic_norm(kind: str, channels: int) -> nn.Module:
    if kind == "layer":
        return nn.GroupNorm(1, channels)  # one group = layer norm over (C, H, W), per sample
    if kind == "instance":
        return nn.InstanceNorm2d(channels, affine=True)
    return nn.Identity()


class UNetGenerator(nn.Module):
    """pix2pix U-Net predicting a residual over the rendering.

    Encoder level i (0 = outermost) halves the size with a 4x4 stride-2 convolution to
    ``min(base_channels * 2**i, max_channels)`` channels; the decoder mirrors it with
    transposed convolutions and concatenates the encoder features of the same size (the skip
    connections). As in pix2pix, the outermost encoder layer and the innermost one (which may
    be 1x1) have no normalisation.

    Shape:
        input: (B, 3, H, W) float32 rendering in [0, 1], H and W multiples of ``2**depth``.
        output: (B, 3, H, W) float32 in [0, 1]: ``clamp(input + residual)``.

    Example:
        >>> g = UNetGenerator(RefineConfig(depth=5))
        >>> g(torch.rand(2, 3, 64, 64)).shape
        torch.Size([2, 3, 64, 64])
    """

    def __init__(self, config: RefineConfig) -> None:
        super().__init__()
        self.config = config
        depth, norm = config.depth, config.generator_norm
        channels = [min(config.base_channels * 2**i, config.max_channels) for i in range(depth)]
        use_bias = norm != "batch"  # batch norm's shift replaces the bias

        self.down = nn.ModuleList()
        for i in range(depth):
            if i == 0:
                self.down.append(nn.Conv2d(3, channels[0], 4, 2, 1))
                continue
            innermost = i == depth - 1
            self.down.append(nn.Sequential(
                nn.LeakyReLU(0.2),
                nn.Conv2d(channels[i - 1], channels[i], 4, 2, 1, bias=use_bias or innermost),
                nn.Identity() if innermost else _generator_norm(norm, channels[i]),
            ))

        # up[i] turns level-i features (size S / 2**(i+1)) into level i-1 features (S / 2**i).
        self.up = nn.ModuleList()
        for i in range(depth):
            c_in = channels[i] if i == depth - 1 else 2 * channels[i]  # + skip, except innermost
            if i == 0:
                last = nn.ConvTranspose2d(c_in, 3, 4, 2, 1)
                nn.init.zeros_(last.weight)  # G starts as the identity
                nn.init.zeros_(last.bias)
                self.up.append(nn.Sequential(nn.ReLU(), last))
                continue
            self.up.append(nn.Sequential(
                nn.ReLU(),
                nn.ConvTranspose2d(c_in, channels[i - 1], 4, 2, 1, bias=use_bias),
                _generator_norm(norm, channels[i - 1]),
                nn.Dropout(config.dropout) if config.dropout > 0 else nn.Identity(),
            ))

    @property
    def size_multiple(self) -> int:
        return 2**self.config.depth

    def residual(self, x: Tensor) -> Tensor:
        """(B, 3, H, W) rendering -> (B, 3, H, W) unbounded residual."""
        _check_images(x, "generator input", self.size_multiple, self.size_multiple)
        skips = []
        h = x
        for block in self.down:
            h = block(h)
            skips.append(h)  # level i: (B, channels[i], H / 2**(i+1), W / 2**(i+1))
        for i in reversed(range(len(self.up))):
            if i < len(self.up) - 1:
                h = torch.cat([h, skips[i]], dim=1)  # (B, 2 * channels[i], ...)
            h = self.up[i](h)
        return h  # (B, 3, H, W)

    def forward(self, x: Tensor) -> Tensor:
        return clamp_toward_range(x + self.residual(x))


class PatchCritic(nn.Module):
    """pix2pix PatchGAN as a WGAN critic: an unbounded score for each overlapping patch.

    ``critic_layers`` stride-2 4x4 convolutions, then one stride-1 convolution and a 1-channel
    stride-1 output convolution; with 3 layers each score sees a 70x70 patch. Channels start
    at ``critic_channels`` and double per layer up to 8x. LeakyReLU(0.2) between layers.

    Shape:
        input: (B, 3, H, W) float32 in [0, 1], H and W at least ``3 * 2**critic_layers``.
        output: (B, 1, H / 2**critic_layers - 2, W / 2**critic_layers - 2) float32 scores
        (for sizes that are multiples of ``2**critic_layers``). A frame's score D(x) is the mean.
    """

    def __init__(self, config: RefineConfig) -> None:
        super().__init__()
        self.config = config
        c, n, norm = config.critic_channels, config.critic_layers, config.critic_norm
        layers: list[nn.Module] = [nn.Conv2d(3, c, 4, 2, 1), nn.LeakyReLU(0.2)]
        c_prev = c
        for i in range(1, n + 1):
            c_next = c * min(2**i, 8)
            stride = 2 if i < n else 1
            layers += [nn.Conv2d(c_prev, c_next, 4, stride, 1), _critic_norm(norm, c_next), nn.LeakyReLU(0.2)]
            c_prev = c_next
        layers.append(nn.Conv2d(c_prev, 1, 4, 1, 1))
        self.net = nn.Sequential(*layers)

    @property
    def min_size(self) -> int:
        return 3 * 2**self.config.critic_layers

    def forward(self, x: Tensor) -> Tensor:
        _check_images(x, "critic input", 1, self.min_size)
        return self.net(x)  # (B, 1, h, w)
