"""Camera effects: each degradation does to an image what it says, and the random mixes stay in range."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from activepose.synth import Degradation, apply_degradation, random_degradation


def _scene(h=96, w=128, seed=0):
    """A textured test image: smooth gradients, hard edges and fine noise, so that every effect shows."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:h, :w]
    img = np.stack([xx * 255 / w, yy * 255 / h, 128 + 60 * np.sin(xx / 5.0)], -1)
    img[20:60, 30:90] = [230, 40, 40]
    img += rng.normal(0, 25, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


@settings(max_examples=20, deadline=None)
@given(st.integers(1, 40), st.integers(1, 40), st.integers(0, 2**31))
def test_zero_degradation_is_identity(h, w, seed):
    img = np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)
    out = apply_degradation(img, Degradation(), np.random.default_rng(0))
    np.testing.assert_array_equal(out, img)
    assert out is not img


def test_jpeg_quality_matters():
    img = _scene()
    q95 = apply_degradation(img, Degradation(jpeg_quality=95), np.random.default_rng(0))
    q50 = apply_degradation(img, Degradation(jpeg_quality=50), np.random.default_rng(0))
    err95 = np.abs(q95.astype(int) - img).mean()
    err50 = np.abs(q50.astype(int) - img).mean()
    assert not np.array_equal(q50, q95)
    assert 0 < err95 < err50


def test_monochrome_gives_equal_channels():
    out = apply_degradation(_scene(), Degradation(monochrome=True, noise_sigma=3.0), np.random.default_rng(1))
    assert out.shape == (96, 128, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(out[..., 0], out[..., 1])
    np.testing.assert_array_equal(out[..., 0], out[..., 2])


@pytest.mark.parametrize("angle", [0.0, 90.0, 45.0])
def test_motion_blur_smooths_along_its_direction(angle):
    img = np.random.default_rng(2).integers(0, 256, (80, 80, 3), dtype=np.uint8)
    out = apply_degradation(img, Degradation(motion_blur_px=6.0, motion_angle_deg=angle), np.random.default_rng(0))
    x = out.astype(float)
    a = np.radians(angle)
    along = np.array([np.cos(a), np.sin(a)])  # (dx, dy) image step along the streak
    across = np.array([-np.sin(a), np.cos(a)])

    def roughness(step):
        # Mean squared difference between pixels one (rounded) step apart, away from the border.
        dx, dy = np.round(step).astype(int)
        c = x[10:-10, 10:-10]
        return ((c - x[10 + dy:70 + dy, 10 + dx:70 + dx]) ** 2).mean()

    assert roughness(along) < 0.5 * roughness(across)
    assert roughness(across) < ((img[10:-10, 10:-10].astype(float) - img[11:-9, 10:-10]) ** 2).mean()


def test_defocus_vignetting_gain_gamma_noise():
    img = _scene()
    rng = np.random.default_rng(0)
    hf = lambda x: np.abs(np.diff(x.astype(float), axis=1)).mean()  # noqa: E731
    assert hf(apply_degradation(img, Degradation(defocus_px=2.0), rng)) < 0.6 * hf(img)
    flat = np.full((60, 80, 3), 200, np.uint8)
    v = apply_degradation(flat, Degradation(vignetting=0.5), rng).astype(int)
    assert v[30, 40].min() >= 199 and abs(v[0, 0] - 100).max() <= 2  # corners darkened by half
    assert apply_degradation(flat, Degradation(gain=1.5), rng).min() == 255
    assert apply_degradation(flat, Degradation(gamma=2.0), rng).max() < 200
    noisy = apply_degradation(flat, Degradation(noise_sigma=8.0), rng).astype(float)
    assert 6.0 < noisy.std() < 10.0


def test_bad_input_and_fields_are_rejected():
    with pytest.raises(ValueError, match=r"\(4, 4\)"):
        apply_degradation(np.zeros((4, 4), np.uint8), Degradation(), np.random.default_rng(0))
    with pytest.raises(ValueError, match="jpeg_quality"):
        Degradation(jpeg_quality=100)
    with pytest.raises(ValueError, match="vignetting"):
        Degradation(vignetting=1.5)
    with pytest.raises(ValueError, match="strength"):
        random_degradation(np.random.default_rng(0), "heavy")


def test_random_mixes():
    rng = np.random.default_rng(3)
    basic = [random_degradation(rng, "basic") for _ in range(300)]
    assert all(0.5 <= d.noise_sigma <= 6.0 and d.blur_sigma_px <= 1.0 and 0.7 <= d.gain <= 1.35
               and 0.8 <= d.gamma <= 1.25 for d in basic)
    assert not any(d.motion_blur_px or d.defocus_px or d.jpeg_quality or d.vignetting or d.monochrome for d in basic)
    assert random_degradation(rng, "basic", monochrome=True).monochrome
    train = [random_degradation(rng, "train") for _ in range(600)]
    noise = np.array([d.noise_sigma for d in train])
    motion = np.array([d.motion_blur_px for d in train])
    quality = [d.jpeg_quality for d in train if d.jpeg_quality is not None]
    assert noise.max() <= 10.0 and np.median(noise) < 4.0 and (noise > 6.0).mean() > 0.05  # mostly mild, some strong
    assert motion.max() <= 6.0 and (motion > 3.0).mean() > 0.03 and (motion == 0).mean() > 0.5
    assert max(d.defocus_px for d in train) <= 2.0 and min(quality) >= 40 and max(quality) <= 95
    assert 0.1 < len(quality) / len(train) < 0.6
    assert all(0.6 <= d.gain <= 1.5 and 0.75 <= d.gamma <= 1.35 for d in train)
    assert 0.1 < np.mean([d.monochrome for d in train]) < 0.2
    assert not any(random_degradation(rng, "train", monochrome=False).monochrome for _ in range(20))
