"""Denoisers: OIDN through pyoidn lowers FLIP on a noisy frame; the tiny torch CNN learns (loss decreases)."""
import pytest
import torch

import torch_restcv as trc
from torch_restcv import denoise


@pytest.fixture(scope="module")
def cornell32():
    scene = trc.scenes.cornell_box(width=32, height=32)
    cfg = trc.RenderConfig(width=32, height=32, spp=2, max_depth=6, seed=1)
    ref = trc.render_reference(scene, cfg, spp=256, passes=4)
    return scene, cfg, ref


def test_oidn_reduces_flip(cornell32):
    pytest.importorskip("pyoidn")
    flip = pytest.importorskip("flip_evaluator")
    scene, cfg, ref = cornell32
    frame = trc.Renderer(scene, cfg).render_frame()
    out = denoise.oidn(frame)                       # colour + albedo + normal
    assert out.shape == frame.color.shape and out.device == frame.color.device and torch.isfinite(out).all()
    _, e_noisy, _ = flip.evaluate(ref.color.numpy(), frame.color.numpy(), "HDR")
    _, e_oidn, _ = flip.evaluate(ref.color.numpy(), out.numpy(), "HDR")
    print(f"FLIP noisy {e_noisy:.4f} -> OIDN {e_oidn:.4f}")
    assert e_oidn < 0.85 * e_noisy, (e_noisy, e_oidn)
    # colour only, and explicit buffers, also work; bad shapes are refused
    assert denoise.oidn(frame.color).shape == (32, 32, 3)
    with pytest.raises(ValueError, match="albedo"):
        denoise.oidn(frame.color, albedo=frame.color[:8])


def test_frame_features_shapes_and_device(device):
    scene = trc.scenes.cornell_box(width=12, height=8, device=device)
    f = trc.Renderer(scene, trc.RenderConfig(width=12, height=8, device=str(device))).render_frame()
    x = denoise.frame_features(f)
    assert x.shape == (1, denoise.FEATURES, 8, 12) and x.device == f.color.device
    model = denoise.TinyDenoiser().to(device)
    y = model(x)
    assert y.shape == (1, 3, 8, 12) and y.device == f.color.device
    # untrained = identity on the colour (zero-initialised head)
    torch.testing.assert_close(y[0].permute(1, 2, 0), f.color.clamp_min(0), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="TinyDenoiser"):
        model(x[:, :3])


def test_tiny_cnn_loss_decreases():
    """Trained on 40 frames rendered on the fly, the CNN beats its start (the identity) on held-out frames."""
    res = 24
    scene = trc.scenes.cornell_box(width=res, height=res)
    cfg = trc.RenderConfig(width=res, height=res, spp=1, max_depth=8, seed=0)
    ref_hwc = trc.render_reference(scene, cfg, spp=128, passes=4).color
    ref = ref_hwc.permute(2, 0, 1).unsqueeze(0)
    held = [denoise.frame_features(trc.Renderer(scene, cfg.model_copy(update={"seed": 99})).render_frame(i)) for i in range(3)]

    def held_out_loss(m):
        with torch.no_grad():
            return sum(float(denoise.log_l1(m(x), ref)) for x in held) / len(held)

    start = held_out_loss(denoise.TinyDenoiser())
    model, losses = denoise.train_tiny_denoiser(scene, cfg, steps=40, reference=ref_hwc, seed=0)
    assert losses.shape == (40,) and torch.isfinite(losses).all()
    assert losses[-10:].mean() < losses[:10].mean()
    end = held_out_loss(model)
    print(f"held-out log-L1: {start:.5f} -> {end:.5f}; training loss {float(losses[:10].mean()):.5f} -> {float(losses[-10:].mean()):.5f}")
    assert end < 0.97 * start, (start, end)
