"""Tests of the appearance refinement network (neuralpuppet.refine, paper section 3.3).

Grouped as in kornia: losses (hand-built critics with known gradients, gradcheck), networks
(smoke, shapes across sizes and batches, bad input), training (L1 drops, artefacts, resume,
NaN). Everything runs on tiny synthetic pairs at 32x32 in a few seconds.

A measurement at 128x128 (32 pairs) runs only with REFINE_BENCH=1:
    REFINE_BENCH=1 .venv/bin/python -m pytest tests/test_refine.py -k bench -s
"""

from __future__ import annotations

import json
import math
import os
import time

import pytest
import torch
import torch.nn.functional as F

from neuralpuppet.errors import CheckpointError, InputError, TrainingError
from neuralpuppet.refine import (
    PatchCritic,
    RefineConfig,
    UNetGenerator,
    critic_loss,
    generator_loss,
    gradient_penalty,
    l1_term,
    load_generator,
    refine_images,
    train_refinement,
)
from neuralpuppet.refine import train as refine_train
from neuralpuppet.refine.networks import clamp_toward_range


@pytest.fixture(autouse=True)
def one_thread():
    """One intra-op thread: these nets are tiny and the test machine is shared (restored after)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def synthetic_pairs(n: int, size: int, seed: int = 0, outline: bool = True) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Cartoon-like renderings and their 'drawn' frames.

    rendered: flat-coloured disc and rectangle on white; target: the same shapes with a
    shading gradient (darker towards the bottom right) and a dark outline, i.e. what warping a
    reference cannot produce. Returns rendered, target (n, 3, S, S) and mask (n, 1, S, S).
    """
    g = torch.Generator().manual_seed(seed)
    ys, xs = torch.meshgrid(torch.linspace(0, 1, size), torch.linspace(0, 1, size), indexing="ij")
    rendered, target, masks = [], [], []
    for _ in range(n):
        cx, cy, r = (0.3 + 0.4 * torch.rand(3, generator=g)).tolist()
        r *= 0.4
        disc = ((xs - cx) ** 2 + (ys - cy) ** 2 <= r**2).float()
        x0, y0 = (0.1 + 0.5 * torch.rand(2, generator=g)).tolist()
        rect = ((xs >= x0) & (xs <= x0 + 0.3) & (ys >= y0) & (ys <= y0 + 0.25)).float()
        c1, c2 = torch.rand(2, 3, generator=g) * 0.6 + 0.3
        img = torch.ones(3, size, size)
        img = img * (1 - rect) + c2[:, None, None] * rect
        img = img * (1 - disc) + c1[:, None, None] * disc
        mask = torch.clamp(disc + rect, 0, 1)
        shade = 1.0 - 0.35 * (xs + ys) / 2  # darker towards the bottom right
        tgt = img * (1 - mask) + img * shade * mask
        # outline: a mask pixel with a background neighbour
        inner = -F.max_pool2d(-mask[None, None], 3, 1, 1)[0, 0]
        edge = (mask - inner).clamp(0, 1)
        if outline:
            tgt = tgt * (1 - edge) + 0.1 * edge
        rendered.append(img)
        target.append(tgt)
        masks.append(mask[None])
    return torch.stack(rendered), torch.stack(target), torch.stack(masks)


def tiny_config(**changes) -> RefineConfig:
    base = RefineConfig(
        base_channels=8, max_channels=32, depth=3, critic_channels=8, critic_layers=2,
        batch_size=4, critic_steps=1, steps=6, generator_lr=1e-3, critic_lr=1e-3,
        preview_interval=3, checkpoint_interval=3, preview_rows=2,
    )
    return base.replace(**changes)


# ----------------------------------------------------------------------------- losses


class LinearCritic(torch.nn.Module):
    """D(x) = <w, x>: its gradient is w everywhere, so GP = (||w|| - 1)^2 exactly."""

    def __init__(self, w: torch.Tensor) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(w)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x * self.w).flatten(1).sum(1)  # (B,)


@pytest.mark.parametrize("scale", [0.25, 1.0, 3.0])
def test_gradient_penalty_linear_critic_exact(scale):
    torch.manual_seed(0)
    w = torch.randn(3, 8, 8, dtype=torch.float64)
    w = w / w.norm() * scale  # ||w|| = scale
    critic = LinearCritic(w)
    real = torch.rand(5, 3, 8, 8, dtype=torch.float64)
    fake = torch.rand(5, 3, 8, 8, dtype=torch.float64)
    gp = gradient_penalty(critic, real, fake)  # random eps: a linear critic does not care
    assert gp.item() == pytest.approx((scale - 1.0) ** 2, abs=1e-12)
    # differentiable w.r.t. the critic: d/dw (||w|| - 1)^2 = 2 (||w|| - 1) w / ||w||
    gp.backward()
    expected = 2 * (scale - 1.0) * critic.w.detach() / scale
    torch.testing.assert_close(critic.w.grad, expected)


def test_gradient_penalty_quadratic_critic_per_sample_norm_and_eps():
    # D(x) = 0.5 ||x||^2 has gradient x: ||grad D(x_hat)|| = ||x_hat||, x_hat = eps*fake + (1-eps)*real.
    torch.manual_seed(1)
    real = torch.rand(4, 3, 6, 6, dtype=torch.float64)
    fake = torch.rand(4, 3, 6, 6, dtype=torch.float64)
    eps = torch.tensor([0.0, 0.3, 0.7, 1.0], dtype=torch.float64)
    critic = lambda x: 0.5 * (x**2).flatten(1).sum(1)  # noqa: E731
    gp = gradient_penalty(critic, real, fake, eps=eps)
    x_hat = eps[:, None, None, None] * fake + (1 - eps[:, None, None, None]) * real
    expected = ((x_hat.flatten(1).norm(dim=1) - 1) ** 2).mean()
    assert gp.item() == pytest.approx(expected.item(), rel=1e-12)


def test_gradient_penalty_patch_scores_are_averaged():
    # A critic returning a (B, 1, h, w) map: the frame score is the mean of the patches, so a
    # map of k copies of <w, x> has the same gradient as one copy.
    w = torch.randn(3, 8, 8, dtype=torch.float64)
    critic = lambda x: (x * w).flatten(1).sum(1)[:, None, None, None].expand(-1, 1, 2, 3)  # noqa: E731
    real, fake = torch.rand(2, 3, 8, 8, dtype=torch.float64), torch.rand(2, 3, 8, 8, dtype=torch.float64)
    assert gradient_penalty(critic, real, fake).item() == pytest.approx((w.norm().item() - 1) ** 2)


def test_gradient_penalty_gradcheck_float64():
    torch.manual_seed(2)
    real = torch.rand(2, 3, 5, 5, dtype=torch.float64)
    fake = torch.rand(2, 3, 5, 5, dtype=torch.float64)
    eps = torch.tensor([0.2, 0.9], dtype=torch.float64)
    weight = torch.randn(2, 3, 3, 3, dtype=torch.float64, requires_grad=True)

    def penalty(w):
        return gradient_penalty(lambda x: torch.tanh(F.conv2d(x, w)), real, fake, eps=eps)

    assert torch.autograd.gradcheck(penalty, (weight,))


def test_gradient_penalty_bad_input():
    critic = LinearCritic(torch.randn(3, 4, 4))
    with pytest.raises(InputError):
        gradient_penalty(critic, torch.rand(2, 3, 4, 4), torch.rand(3, 3, 4, 4))
    with pytest.raises(InputError):
        gradient_penalty(critic, torch.rand(2, 3, 4, 4), torch.rand(2, 3, 4, 4), eps=torch.rand(3))


def test_generator_and_critic_loss_values():
    w = torch.full((3, 4, 4), 0.5)
    critic = LinearCritic(w)  # D(x) = 0.5 * sum(x)
    fake = torch.full((2, 3, 4, 4), 0.25)
    target = torch.full((2, 3, 4, 4), 0.75)
    real = torch.ones(2, 3, 4, 4)
    loss, parts = generator_loss(critic, fake, target, gamma_1=10.0)
    d_fake = 0.5 * 0.25 * 48
    assert parts["l1"].item() == pytest.approx(0.5)  # a mean, not a sum
    assert loss.item() == pytest.approx(-d_fake + 10.0 * 0.5)
    loss_d, parts_d = critic_loss(critic, real, fake, gamma_2=10.0)
    gp = (w.norm().item() - 1) ** 2
    assert parts_d["wasserstein"].item() == pytest.approx(0.5 * 48 - d_fake)
    assert loss_d.item() == pytest.approx(d_fake - 0.5 * 48 + 10.0 * gp, rel=1e-5)


def test_l1_term_masked():
    fake, target = torch.zeros(1, 3, 2, 2), torch.ones(1, 3, 2, 2)
    target[..., 0, 0] = 0.0
    mask = torch.zeros(1, 1, 2, 2)
    mask[..., 0, 0] = 1.0
    assert l1_term(fake, target, mask).item() == 0.0  # only the masked pixel counts
    assert l1_term(fake, target).item() == pytest.approx(0.75)


def test_clamp_toward_range_gradient():
    x = torch.tensor([-0.5, 0.5, 1.5, -0.5, 1.5], requires_grad=True)
    y = clamp_toward_range(x)
    assert y.tolist() == [0.0, 0.5, 1.0, 0.0, 1.0]
    # grads: first two push up/down as they like; 1.5 with grad +1 (descent lowers it) passes,
    # -0.5 with grad +1 (descent lowers it further) is blocked, 1.5 with grad -1 is blocked.
    y.backward(torch.tensor([-1.0, 1.0, 1.0, 1.0, -1.0]))
    assert x.grad.tolist() == [-1.0, 1.0, 1.0, 0.0, 0.0]


# ----------------------------------------------------------------------------- networks


@pytest.mark.parametrize("size", [32, 64, 128])
@pytest.mark.parametrize("batch", [1, 3])
def test_network_shapes(size, batch):
    config = RefineConfig(base_channels=8, max_channels=32, critic_channels=8)  # depth 5, 3 critic layers
    G, D = UNetGenerator(config), PatchCritic(config)
    x = torch.rand(batch, 3, size, size)
    y = G(x)
    assert y.shape == (batch, 3, size, size) and y.dtype == torch.float32
    assert y.min() >= 0 and y.max() <= 1
    assert D(x).shape == (batch, 1, size // 8 - 2, size // 8 - 2)


def test_generator_non_square_and_depth():
    G = UNetGenerator(RefineConfig(base_channels=4, depth=3))
    assert G(torch.rand(2, 3, 24, 40)).shape == (2, 3, 24, 40)


def test_generator_starts_as_identity():
    G = UNetGenerator(RefineConfig(base_channels=8))
    x = torch.rand(2, 3, 64, 64)
    assert torch.equal(G(x), x)


def test_generator_residual_learns_through_clamp():
    # A white pixel whose target is grey must receive a gradient at the first step.
    G = UNetGenerator(RefineConfig(base_channels=4, depth=2))
    x = torch.ones(1, 3, 8, 8)
    (G(x) - 0.5).abs().mean().backward()
    assert G.up[0][1].weight.grad.abs().sum() > 0


def test_networks_bad_input():
    config = RefineConfig(base_channels=8, critic_channels=8)
    G, D = UNetGenerator(config), PatchCritic(config)
    with pytest.raises(InputError, match="3, H, W"):
        G(torch.rand(1, 4, 64, 64))
    with pytest.raises(InputError, match="multiple of 32"):
        G(torch.rand(1, 3, 48, 48))
    with pytest.raises(InputError, match="3, H, W"):
        D(torch.rand(3, 64, 64))
    with pytest.raises(InputError, match="at least 24"):
        D(torch.rand(1, 3, 16, 16))


def test_config_validation_and_roundtrip():
    with pytest.raises(InputError, match="depth"):
        RefineConfig(depth=0)
    with pytest.raises(InputError, match="critic_norm"):
        RefineConfig(critic_norm="batch")
    with pytest.raises(InputError, match="unknown"):
        RefineConfig.from_dict({"ngf": 64})
    c = RefineConfig(gamma_1=50.0)
    assert RefineConfig.from_dict(json.loads(json.dumps(c.to_dict()))) == c


# ----------------------------------------------------------------------------- training


def test_tiny_training_lowers_l1(tmp_path):
    # target = rendered with a fixed shading transform (darker towards the bottom right)
    rendered, target, _ = synthetic_pairs(8, 32, seed=0, outline=False)
    config = tiny_config(steps=40, preview_interval=20, checkpoint_interval=20)
    result = train_refinement(rendered, target, target, config, tmp_path / "run", progress=False)
    assert result.steps == 40 and len(result.history) == 40
    assert result.l1_generated < 0.7 * result.l1_rendered, (result.l1_rendered, result.l1_generated)
    # artefacts of a run
    run = tmp_path / "run"
    for name in ("checkpoint.pt", "config.json", "losses.json", "losses.png", "preview.png",
                 "previews/step_000020.png", "previews/step_000040.png"):
        assert (run / name).is_file(), name
    assert RefineConfig.from_dict(json.loads((run / "config.json").read_text())) == config
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    assert state["step"] == 40 and state["config"] == config.to_dict()
    # inference from the folder reproduces the trained generator
    G = load_generator(run)
    out = refine_images(G, rendered[:3])
    torch.testing.assert_close(out, result.generator(rendered[:3]), rtol=0, atol=0)
    assert not list(run.glob(".*"))  # no temporary files left behind


def test_training_with_masks(tmp_path):
    rendered, target, masks = synthetic_pairs(4, 32, seed=3)
    result = train_refinement(rendered, target, target, tiny_config(steps=2), tmp_path / "r",
                              progress=False, masks=masks)
    assert math.isfinite(result.l1_generated)
    with pytest.raises(InputError, match="real_masks"):
        train_refinement(rendered, target, target.clone() * 0.5, tiny_config(steps=2), tmp_path / "r2",
                         progress=False, masks=masks)


def test_training_bad_input(tmp_path):
    rendered, target, _ = synthetic_pairs(4, 32)
    with pytest.raises(InputError, match="targets"):
        train_refinement(rendered, target[:3], target, tiny_config(), tmp_path / "a", progress=False)
    bad = target.clone()
    bad[0, 0, 0, 0] = float("nan")
    with pytest.raises(InputError, match="NaN"):
        train_refinement(rendered, bad, target, tiny_config(), tmp_path / "b", progress=False)
    with pytest.raises(InputError, match=r"\[0, 1\]"):
        train_refinement(rendered * 1.1, target, target, tiny_config(), tmp_path / "d", progress=False)
    with pytest.raises(InputError, match="multiple of"):
        train_refinement(rendered[..., :28, :28], target[..., :28, :28], target[..., :28, :28],
                         tiny_config(), tmp_path / "c", progress=False)


def _weights(module):
    return {k: v.clone() for k, v in module.state_dict().items()}


def test_resume_after_kill_matches_uninterrupted(tmp_path):
    rendered, target, _ = synthetic_pairs(6, 32, seed=1)
    config = tiny_config(steps=6, checkpoint_interval=3, max_shift=2, dropout=0.2)
    full = train_refinement(rendered, target, target, config, tmp_path / "full", progress=False)

    class Killed(Exception):
        pass

    def kill_at_5(step, losses):
        if step == 5:
            raise Killed

    with pytest.raises(Killed):
        train_refinement(rendered, target, target, config, tmp_path / "cut", progress=False, callback=kill_at_5)
    assert torch.load(tmp_path / "cut" / "checkpoint.pt", weights_only=True)["step"] == 3
    with pytest.raises(TrainingError, match="resume"):
        train_refinement(rendered, target, target, config, tmp_path / "cut", progress=False)
    resumed = train_refinement(rendered, target, target, config, tmp_path / "cut", progress=False, resume=True)

    assert resumed.steps == 6
    timeless = lambda h: [{k: v for k, v in r.items() if k != "seconds"} for r in h]  # wall time differs
    assert timeless(resumed.history) == timeless(full.history)
    assert all(b["seconds"] >= a["seconds"] for a, b in zip(resumed.history, resumed.history[1:]))
    a, b = _weights(full.generator), _weights(resumed.generator)
    assert all(torch.equal(a[k], b[k]) for k in a)
    sa = torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=True)
    sb = torch.load(tmp_path / "cut" / "checkpoint.pt", weights_only=True)
    assert all(torch.equal(sa["critic"][k], sb["critic"][k]) for k in sa["critic"])


def test_resume_refuses_other_settings_or_data(tmp_path):
    rendered, target, _ = synthetic_pairs(4, 32)
    train_refinement(rendered, target, target, tiny_config(steps=2), tmp_path / "r", progress=False)
    with pytest.raises(CheckpointError, match="gamma_1"):
        train_refinement(rendered, target, target, tiny_config(steps=4, gamma_1=1.0), tmp_path / "r",
                         progress=False, resume=True)
    with pytest.raises(CheckpointError, match="other frames"):
        train_refinement(rendered, target * 0.9, target, tiny_config(steps=4), tmp_path / "r",
                         progress=False, resume=True)
    # more steps is allowed: training goes on
    assert train_refinement(rendered, target, target, tiny_config(steps=4), tmp_path / "r",
                            progress=False, resume=True).steps == 4


def test_nan_loss_raises_and_keeps_last_good_checkpoint(tmp_path, monkeypatch):
    rendered, target, _ = synthetic_pairs(4, 32)
    calls = {"n": 0}
    real_loss = refine_train.generator_loss

    def poisoned(*args, **kwargs):
        calls["n"] += 1
        loss, parts = real_loss(*args, **kwargs)
        return (loss * float("nan"), parts) if calls["n"] == 5 else (loss, parts)

    monkeypatch.setattr(refine_train, "generator_loss", poisoned)
    run = tmp_path / "run"
    with pytest.raises(TrainingError, match=r"step 5; last good checkpoint: .*checkpoint\.pt"):
        train_refinement(rendered, target, target, tiny_config(steps=6), run, progress=False)
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    assert state["step"] == 3
    assert all(torch.isfinite(v).all() for v in state["generator"].values())


def test_load_generator_errors(tmp_path):
    with pytest.raises(CheckpointError, match="no refinement checkpoint"):
        load_generator(tmp_path)
    (tmp_path / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="cannot read checkpoint"):
        load_generator(tmp_path)


# ----------------------------------------------------------------------------- measurement


@pytest.mark.skipif(os.environ.get("REFINE_BENCH") != "1", reason="measurement; set REFINE_BENCH=1")
def test_bench_128(tmp_path):
    steps = int(os.environ.get("REFINE_BENCH_STEPS", "60"))
    torch.set_num_threads(int(os.environ.get("REFINE_BENCH_THREADS", "2")))  # restored by one_thread
    changes = json.loads(os.environ.get("REFINE_BENCH_CONFIG", "{}"))  # e.g. '{"gamma_1": 100}'
    rendered, target, _ = synthetic_pairs(32, 128, seed=0)
    config = RefineConfig(steps=steps, preview_interval=steps, checkpoint_interval=steps).replace(**changes)
    t = time.perf_counter()
    result = train_refinement(rendered, target, target, config, tmp_path / "bench", progress=False)
    seconds = time.perf_counter() - t
    print(f"\n128x128, 32 pairs, {steps} steps, changes {changes}: {seconds:.1f} s "
          f"({seconds / steps:.2f} s/step, {torch.get_num_threads()} threads); "
          f"L1 rendered {result.l1_rendered:.4f} -> generated {result.l1_generated:.4f} "
          f"({100 * (1 - result.l1_generated / result.l1_rendered):.1f} % lower)")
    out = os.environ.get("REFINE_BENCH_OUT")
    if out:
        import shutil
        shutil.copytree(tmp_path / "bench", out, dirs_exist_ok=True)
