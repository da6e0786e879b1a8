"""Backgrounds of characters in the wild: clutter and a photographic noise, with a slow camera pan.
"""

from __future__ import annotations

from typing import TYPE_CHECKING


import cv2
import numpy as np

if TYPE_CHECKING:
    from neuralpuppet.data.synth import SynthConfig




# ---------------------------------------------------------------------------------------------
# backgrounds
# ---------------------------------------------------------------------------------------------
def _pan(N: int, rng: np.random.Generator, amount: int) -> np.ndarray:
    """(N, 2) int offsets of a slow random camera pan within [0, 2 * amount]."""
    if N == 1 or amount == 0:
        return np.full((N, 2), amount, np.int64)
    steps = rng.normal(0, 1, size=(N, 2)).cumsum(axis=0)
    steps -= steps.mean(axis=0)
    steps /= max(np.abs(steps).max(), 1e-9)
    return np.clip(np.rint(amount + amount * steps), 0, 2 * amount).astype(np.int64)


def _clutter(size: int, rng: np.random.Generator) -> np.ndarray:
    M = size * 2
    base = rng.uniform(150, 230, size=3)
    img = np.empty((M, M, 3), np.uint8)
    img[:] = base.astype(np.uint8)
    for _ in range(int(rng.integers(25, 40))):
        col = tuple(int(v) for v in rng.uniform(40, 250, size=3))
        kind = rng.integers(0, 4)
        c = tuple(int(v) for v in rng.uniform(0, M, size=2))
        r = int(rng.uniform(0.03, 0.2) * M)
        if kind == 0:
            cv2.circle(img, c, r, col, -1, cv2.LINE_AA)
        elif kind == 1:
            d = tuple(int(v) for v in (c[0] + rng.uniform(-1, 1) * r * 2, c[1] + rng.uniform(-1, 1) * r * 2))
            cv2.rectangle(img, c, d, col, -1, cv2.LINE_AA)
        elif kind == 2:
            d = tuple(int(v) for v in rng.uniform(0, M, size=2))
            cv2.line(img, c, d, col, int(rng.integers(1, max(2, M // 40))), cv2.LINE_AA)
        else:
            pts = (np.asarray(c) + rng.uniform(-r, r, size=(int(rng.integers(3, 6)), 2))).astype(np.int32)
            cv2.fillPoly(img, [pts], col, cv2.LINE_AA)
    img = cv2.GaussianBlur(img, (0, 0), 0.6)
    return cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)


def _photo(size: int, rng: np.random.Generator) -> np.ndarray:
    S = size
    noise = np.zeros((S, S), np.float32)
    amp = 1.0
    for octave in (3, 6, 12, 24, 48):
        if octave > S:
            break
        g = rng.normal(0, 1, size=(octave, octave)).astype(np.float32)
        noise += amp * cv2.resize(g, (S, S), interpolation=cv2.INTER_CUBIC)
        amp *= 0.55
    noise /= max(np.abs(noise).max(), 1e-6)
    y = np.linspace(0, 1, S, dtype=np.float32)[:, None, None]
    sky = rng.uniform([120, 160, 200], [180, 210, 250]).astype(np.float32)
    ground = rng.uniform([70, 90, 40], [140, 150, 100]).astype(np.float32)
    horizon = rng.uniform(0.45, 0.65)
    t = 1.0 / (1.0 + np.exp(-(y - horizon) / 0.04))
    img = sky * (1 - t) + ground * t
    img = img + noise[..., None] * np.array([28, 26, 22], np.float32)
    r = np.hypot(*np.meshgrid(np.linspace(-1, 1, S), np.linspace(-1, 1, S)))
    img *= (1.0 - 0.25 * np.clip(r - 0.4, 0, None))[..., None]
    return np.clip(img, 0, 255).astype(np.uint8)


def _backgrounds(cfg: SynthConfig, rng: np.random.Generator) -> np.ndarray | None:
    """(N, S, S, 3) float32 backgrounds in [0, 1], or None for plain."""
    if cfg.background == "plain":
        return None
    S, N = int(cfg.size), int(cfg.frames)
    amount = max(1, S // 16)
    big = (_clutter if cfg.background == "clutter" else _photo)(S + 2 * amount, rng)
    offs = _pan(N, rng, amount)
    out = np.empty((N, S, S, 3), np.float32)
    for n, (ox, oy) in enumerate(offs):
        out[n] = big[oy:oy + S, ox:ox + S].astype(np.float32) / 255.0
    if cfg.background == "photo":
        out += rng.normal(0, 0.012, size=out.shape).astype(np.float32)  # film grain
        np.clip(out, 0, 1, out=out)
    return out
