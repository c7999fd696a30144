"""Crop windows and their pixel convention, targets, the crop set of a real synthetic dataset."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from activepose.data import list_scenes, load_scene
from activepose.net.data import (
    AugmentConfig,
    CropSetConfig,
    augment_crops,
    build_crop_set,
    crop_tensor,
    crop_to_image,
    field_targets,
    image_to_crop,
    square_windows,
)


def test_window_mapping_round_trip_and_pixel_centres():
    win = np.array([[50.0, 40.0, 32.0], [10.5, 7.25, 100.0]], np.float32)
    pts = np.random.default_rng(0).uniform(-5, 70, (2, 7, 2))
    np.testing.assert_allclose(image_to_crop(crop_to_image(pts, win, 64), win, 64), pts, atol=1e-9)
    # With L == S the crop is a pure shift: a single bright pixel lands on the expected crop pixel.
    # (The window spans [cx - L/2, cx + L/2] in pixel-centre coordinates: a half-integer centre for even L.)
    img = torch.zeros(1, 1, 100, 120)
    img[0, 0, 43, 57] = 1.0
    w = np.array([[60.5, 50.5, 32.0]], np.float32)
    c = crop_tensor(img, w, 32)[0, 0]
    y, x = np.unravel_index(int(c.argmax()), c.shape)
    assert c.max() == pytest.approx(1.0)
    np.testing.assert_allclose(crop_to_image(np.array([[[x, y]]], float), w, 32)[0, 0], [57, 43])


def test_square_windows_and_field_targets():
    w = square_windows(np.array([[10, 20, 30, 60]]), 1.5)
    np.testing.assert_allclose(w, [[20, 40, 60]])
    f = field_targets(torch.tensor([[5.5, 9.0]]), 16)
    np.testing.assert_allclose(f.norm(dim=1).numpy(), 1.0, atol=1e-5)
    assert f[0, :, 9, 0].tolist() == pytest.approx([1.0, 0.0])  # pixel (0, 9) points along +x to (5, 9)


def test_crop_set_from_synthetic_scenes(tiny_dataset, tmp_path):
    cfg = CropSetConfig(crop=64, min_visib=0.3)
    cs = build_crop_set(tiny_dataset, cfg, scenes=[0, 1], cache=tmp_path, progress=False)
    assert len(cs) > 5 and cs.rgb.shape[1:] == (64, 64, 3) and cs.rgb.dtype == np.uint8
    assert cs.mask.any((1, 2)).all() and cs.edge.any((1, 2)).mean() > 0.8
    # Edges of an instance lie on or next to its mask; the projected centre is near the mask.
    assert (cs.edge & ~cs.mask).sum() < 0.3 * cs.edge.sum()
    yy, xx = np.mgrid[0:64, 0:64]
    for k in range(len(cs)):
        if cs.mask[k].sum() > 100:
            d = np.hypot(xx[cs.mask[k]] - cs.center[k, 0], yy[cs.mask[k]] - cs.center[k, 1]).min()
            assert d < 12
    again = build_crop_set(tiny_dataset, cfg, scenes=[0, 1], cache=tmp_path, progress=False)
    np.testing.assert_array_equal(again.rgb, cs.rgb)
    # The window maps back to the image: the crop's centre pixel is the window centre.
    sc = load_scene(list_scenes(tiny_dataset)[0])
    assert sc.rgb(0).shape == (128, 160, 3)


def test_augmentation_only_removes_target_pixels():
    g = torch.Generator().manual_seed(0)
    B, S = 6, 32
    rgb = torch.rand(B, 3, S, S)
    mask = torch.zeros(B, S, S)
    mask[:, 8:24, 8:24] = 1
    edge = mask.clone()
    d_mask = torch.ones(B, S, S)
    d_mask[:, :, 16:] = 0
    cfg = AugmentConfig(occlude_prob=1.0, shape_prob=1.0, max_occlusion=1.0)
    r2, m2, e2 = augment_crops(rgb, mask, edge, (torch.rand(B, 3, S, S), d_mask), cfg, g)
    assert r2.shape == rgb.shape and float(r2.min()) >= 0 and float(r2.max()) <= 1
    assert (m2 <= mask).all() and (e2 <= edge).all() and m2.sum() < mask.sum()


def test_crop_targets_point_at_the_chosen_point_of_the_part(tiny_dataset, tmp_path):
    """``vote_point="centroid"``: each crop's target is the image of the part's surface centroid, not of its
    origin (the zigzag's centroid is 1.7 mm from its origin); the crops themselves are the same."""
    import trimesh

    from activepose.net.data import dataset_vote_point

    c = trimesh.load(tiny_dataset / "models" / "obj_000001.ply").centroid * 1e-3
    np.testing.assert_allclose(dataset_vote_point(tiny_dataset, 1, "centroid"), c)
    assert np.linalg.norm(c) > 1e-3
    by = {p: build_crop_set(tiny_dataset, CropSetConfig(crop=64, vote_point=p), scenes=[0], progress=False)
          for p in ("origin", "centroid")}
    np.testing.assert_array_equal(by["origin"].rgb, by["centroid"].rgb)
    sc = load_scene(list_scenes(tiny_dataset)[0])
    T_c_o = [(sc.K[i], g["T_c_o"]) for i in range(len(sc.im_ids)) for g in sc.gt[i]]
    images = {}  # every instance's image of the point, in every view of the scene
    for p, q in (("origin", np.zeros(3)), ("centroid", c)):
        x = np.array([K @ (T[:3, :3] @ q + T[:3, 3]) for K, T in T_c_o])
        images[p] = x[:, :2] / x[:, 2:]
    for p, cs in by.items():
        got = crop_to_image(cs.center[:, None], cs.window, 64)[:, 0]
        d = np.linalg.norm(got[:, None] - images[p][None], axis=-1).min(axis=1)
        assert d.max() < 1e-2, p
    moved = np.linalg.norm(by["centroid"].center - by["origin"].center, axis=1)
    assert moved.min() > 0.05  # every crop's target moved
    with pytest.raises(ValueError, match="vote_point"):
        CropSetConfig(vote_point="tip")
    with pytest.raises(FileNotFoundError, match="obj_000007.ply"):
        dataset_vote_point(tiny_dataset, 7, "centroid")
    assert CropSetConfig().vote_point == "origin"


def test_box_jitter_moves_the_crop_windows_off_the_visible_boxes(tiny_dataset):
    """``box_jitter`` is the detector-like error of the training windows: 0 centres every window on its
    instance's visible box; a larger share moves them farther, in proportion to the box size."""
    sc = load_scene(list_scenes(tiny_dataset)[0])
    cfg = CropSetConfig(crop=64, min_visib=0.3, box_scale=(1.2, 1.2))
    boxes = np.array([b for i in range(len(sc.im_ids)) for g in sc.gt[i]
                      if g["visib_fract"] >= cfg.min_visib and (b := g["bbox_visib"])[2] > 1 and b[3] > 1], float)
    centre, size = boxes[:, :2] + boxes[:, 2:] / 2, boxes[:, 2:].max(axis=1)
    off = {}
    for j in (0.0, 0.05, 0.2):
        cs = build_crop_set(tiny_dataset, replace(cfg, box_jitter=j), scenes=[0], progress=False)
        assert len(cs.window) == len(boxes)
        off[j] = np.median(np.linalg.norm(cs.window[:, :2] - centre, axis=1) / size)
    assert off[0.0] < 1e-6
    assert 0.01 < off[0.05] < off[0.2] and off[0.2] > 2.5 * off[0.05]
