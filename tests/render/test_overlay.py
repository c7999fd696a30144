"""Outlines of posed models and the coloured overlay pictures built from them."""

import logging

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from activepose.objects import builtin_part
from activepose.render import RenderItem, make_renderer
from activepose.render.overlay import STATUS_COLORS, draw_overlay, pose_contours, save_overlay_grid

H, W = 480, 640
K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
# Object y onto camera z: the camera looks down on the strip and sees a 50 x 22 mm rectangle
# centred on the origin, whose outline is symmetric about the projected origin.
R_TOP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def _T(R, t):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


@pytest.fixture(scope="module")
def model():
    return builtin_part("zigzag")


@pytest.fixture(scope="module")
def renderer():
    r = make_renderer("gl", W, H, near=0.005, far=20.0)
    yield r
    r.release()


def _silhouette(renderer, model, T):
    key = "part:" + model.model_hash
    if not renderer.has_mesh(key):
        renderer.add_mesh(key, model.mesh)
    return renderer.render(K, [RenderItem(key, T, 7)]).instance == 7


def _grey_image(seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(90, 170, size=(H, W, 3), dtype=np.uint8)


@pytest.mark.parametrize("R", [np.eye(3), R_TOP], ids=["profile", "top"])
def test_contour_lies_on_silhouette_boundary(model, renderer, R):
    T = _T(R, [0.0, 0.0, 0.4])
    c = pose_contours(model, T[None], K, (H, W), renderer=renderer)
    assert c.shape == (1, H, W) and c.dtype == bool
    c = c[0]
    sil = _silhouette(renderer, model, T)
    assert c.sum() > 100
    near_edge = ndimage.binary_dilation(sil, iterations=2) & ndimage.binary_dilation(~sil, iterations=2)
    assert not (c & ~near_edge).any(), "outline pixels away from the silhouette's edge"
    boundary = sil & ~ndimage.binary_erosion(sil)
    assert (c[boundary]).all(), "the silhouette's boundary is not fully outlined"
    assert not (c & ~ndimage.binary_dilation(sil, iterations=2)).any()


def test_contour_centroid_at_projected_origin(model):
    t = np.array([0.01, -0.005, 0.4])
    c = pose_contours(model, _T(R_TOP, t)[None], K, (H, W))[0]  # default renderer, made and released
    ys, xs = np.nonzero(c)
    u, v = K[:2, :2] @ (t[:2] / t[2]) + K[:2, 2]
    assert abs(xs.mean() - u) < 2.0 and abs(ys.mean() - v) < 2.0


def test_one_mask_per_pose_and_empty_input(model, renderer):
    Ts = np.stack([_T(R_TOP, [-0.07, 0, 0.4]), _T(R_TOP, [0.07, 0, 0.4]), _T(R_TOP, [0, 0, -0.4])])
    c = pose_contours(model, Ts, K, (H, W), renderer=renderer)
    assert c.shape == (3, H, W)
    assert (c[0].nonzero()[1] < W / 2).all() and (c[1].nonzero()[1] > W / 2).all()
    assert not c[2].any()  # behind the camera
    assert pose_contours(model, np.zeros((0, 4, 4)), K, (H, W)).shape == (0, H, W)


def test_fallback_without_renderer_warns_and_still_outlines(model, renderer, monkeypatch, caplog):
    import activepose.render as render

    def broken(*a, **kw):
        raise RuntimeError("no GL here")

    monkeypatch.setattr(render, "make_renderer", broken)
    T = _T(R_TOP, [0.0, 0.0, 0.4])
    with caplog.at_level(logging.WARNING, logger="activepose.render.overlay"):
        c = pose_contours(model, T[None], K, (H, W))[0]
    assert "no renderer available" in caplog.text
    sil = _silhouette(renderer, model, T)
    assert c.sum() > 100
    assert not (c & ~ndimage.binary_dilation(sil, iterations=3)).any()


def test_renderer_size_must_match(model, renderer):
    with pytest.raises(ValueError, match="480x640"):
        pose_contours(model, np.eye(4)[None], K, (240, 320), renderer=renderer)


def test_overlay_colours_follow_status(model, renderer):
    Ts = np.stack([_T(R_TOP, [-0.08, 0, 0.4]), _T(R_TOP, [0.08, 0, 0.4]), _T(R_TOP, [0, 0.06, 0.4])])
    img = _grey_image()
    before = img.copy()
    out = draw_overlay(img, model, Ts, K, ["correct", "wrong", "unknown"], renderer=renderer)
    assert out.shape == img.shape and out.dtype == np.uint8
    np.testing.assert_array_equal(img, before)  # the input is left alone
    c = pose_contours(model, Ts, K, (H, W), renderer=renderer)
    px = [out[ci].astype(int) for ci in c]
    r, g, b = px[0].T
    assert (g > r + 100).all() and (g > b + 100).all()
    r, g, b = px[1].T
    assert (r > g + 100).all() and (r > b + 100).all()
    r, g, b = px[2].T
    assert (r > b + 100).all() and (g > b + 100).all()
    # Away from the outlines the picture is a dimmed copy: darker, and not coloured.
    bg = ~c.any(axis=0)
    assert out[bg].mean() < img[bg].mean() - 20
    assert np.abs(out[bg].astype(int) - out[bg].mean(axis=1, keepdims=True)).max() < 25


def test_bool_status_means_correct_or_wrong(model, renderer):
    Ts = np.stack([_T(R_TOP, [-0.08, 0, 0.4]), _T(R_TOP, [0.08, 0, 0.4])])
    img = _grey_image(1)
    a = draw_overlay(img, model, Ts, K, np.array([True, False]), renderer=renderer)
    b = draw_overlay(img, model, Ts, K, ["correct", "wrong"], renderer=renderer)
    np.testing.assert_array_equal(a, b)
    custom = draw_overlay(img, model, Ts, K, [True, False], renderer=renderer, colors={"correct": (0, 0, 255)})
    c0 = pose_contours(model, Ts[:1], K, (H, W), renderer=renderer)[0]
    assert (custom[c0] == (0, 0, 255)).all()
    assert STATUS_COLORS["correct"][1] > STATUS_COLORS["correct"][0]


def test_labels_are_drawn_at_projected_origin(model, renderer):
    Ts = np.stack([_T(R_TOP, [-0.08, 0, 0.4]), _T(R_TOP, [0.08, 0, 0.4])])
    img = _grey_image(2)
    plain = draw_overlay(img, model, Ts, K, ["correct", "wrong"], renderer=renderer)
    labelled = draw_overlay(img, model, Ts, K, ["correct", "wrong"], labels=["#1", "#2"], renderer=renderer)
    diff = np.any(plain != labelled, axis=2)
    ys, xs = np.nonzero(diff)
    assert len(xs) > 20
    u = K[0, 0] * np.array([-0.08, 0.08]) / 0.4 + K[0, 2]
    near = np.minimum(np.abs(xs - u[0]), np.abs(xs - u[1]))
    assert near.max() < 20 and np.abs(ys - K[1, 2]).max() < 15


def test_no_estimates_gives_dimmed_image(model):
    img = _grey_image(3)
    out = draw_overlay(img, model, np.zeros((0, 4, 4)), K, [])
    assert out.shape == img.shape and out.mean() < img.mean()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"image": np.zeros((H, W), np.uint8)}, r"\(480, 640\)"),
        ({"image": np.zeros((H, W, 3), np.float32)}, "float32"),
        ({"image": np.zeros((H, W, 4), np.uint8)}, r"\(480, 640, 4\)"),
        ({"T_c_o": np.eye(4)}, r"\(4, 4\)"),
        ({"T_c_o": np.zeros((2, 3, 4))}, r"\(2, 3, 4\)"),
        ({"status": ["correct"]}, r"\(2,\).*\(1,\)"),
        ({"status": ["correct", "maybe"]}, "maybe"),
        ({"labels": ["a"]}, "length M=2"),
        ({"K": np.eye(4)}, r"\(4, 4\)"),
    ],
)
def test_bad_input_raises_naming_the_shape(model, kwargs, match):
    args = {"image": np.zeros((H, W, 3), np.uint8), "T_c_o": np.stack([np.eye(4)] * 2), "K": K,
            "status": ["correct", "wrong"], "labels": None}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        draw_overlay(args["image"], model, args["T_c_o"], args["K"], args["status"], labels=args["labels"])


def test_grid_tiles_images_into_one_png(tmp_path):
    a = np.full((40, 60, 3), 200, np.uint8)
    b = np.zeros((30, 50, 3), np.uint8)
    b[..., 1] = 255
    path = save_overlay_grid([a, b, a, b], tmp_path / "sub" / "grid.png", columns=3, titles=["a", "b", "c", "d"], pad=4)
    assert path.exists() and sorted(p.name for p in path.parent.iterdir()) == ["grid.png"]
    with Image.open(path) as im:
        assert im.format == "PNG"
        arr = np.asarray(im.convert("RGB"))
    assert arr.shape[1] == 3 * 60 + 4 * 4
    assert arr.shape[0] > 2 * 40 + 3 * 4  # two rows plus their titles
    assert (np.all(arr == (0, 255, 0), axis=2)).sum() == 2 * 30 * 50


def test_grid_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="at least one image"):
        save_overlay_grid([], tmp_path / "g.png")
    with pytest.raises(ValueError, match=r"images\[1\].*\(5, 5\)"):
        save_overlay_grid([np.zeros((5, 5, 3), np.uint8), np.zeros((5, 5), np.uint8)], tmp_path / "g.png")
    with pytest.raises(ValueError, match="titles has length 1"):
        save_overlay_grid([np.zeros((5, 5, 3), np.uint8)] * 2, tmp_path / "g.png", titles=["x"])
    assert not list(tmp_path.iterdir())
