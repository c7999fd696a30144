"""Centre-heatmap detector: targets/decoding round trip, the protocol, training steps, bad input."""

import numpy as np
import pytest
import torch

from activepose.detect import Detector, check_image
from activepose.detect.centernet import (
    CenterNet,
    CenterNetConfig,
    CenterNetDetector,
    centernet_loss,
    centernet_targets,
    decode_centernet,
    flip_average,
)
from activepose.detect.data import FrameSet, build_frame_set, frame_sampler
from activepose.nn.resnet import ResNetConfig
from activepose.nn.train import TrainConfig, fit

TINY = CenterNetConfig(encoder=ResNetConfig(width=8, layers=(1, 1, 1, 1)), head_width=8, image_size=(160, 128))


def test_targets_decode_round_trip():
    boxes = [np.array([[10.0, 12.0, 40.0, 30.0], [50.3, 20.1, 70.9, 60.4]])]
    hm, wh, off, reg = centernet_targets(boxes, TINY)
    assert hm.shape == (1, 1, 16, 24) and reg.sum() == 2  # input 96×64 padded from 80×64
    logit = torch.logit(hm.clamp(1e-4, 1 - 1e-4))
    got, scores = decode_centernet((logit, wh, off), threshold=0.5)[0]
    order = np.argsort(got[:, 0])
    np.testing.assert_allclose(got[order], boxes[0], atol=1e-4)
    assert (scores > 0.99).all()


def test_flip_average_mirrors_the_detections_of_a_mirrored_frame():
    torch.manual_seed(0)
    net = CenterNet(TINY).eval()
    x = torch.randn(1, 3, *TINY.input_size[::-1])
    with torch.no_grad():
        a, b = net(x), net(x.flip(-1))
    every = TINY.input_size[0] * TINY.input_size[1] // 16  # all peaks, so no top-k tie decides
    boxes, scores = decode_centernet(flip_average(a, b), threshold=0.0, top_k=every)[0]
    boxes_m, scores_m = decode_centernet(flip_average(b, a), threshold=0.0, top_k=every)[0]
    W = TINY.input_size[0]
    boxes_m = np.stack([W - boxes_m[:, 2], boxes_m[:, 1], W - boxes_m[:, 0], boxes_m[:, 3]], 1)
    assert len(boxes) == len(boxes_m) > 5
    key = lambda b: np.lexsort(np.round(b, 3).T[::-1])  # noqa: E731
    np.testing.assert_allclose(boxes[key(boxes)], boxes_m[key(boxes_m)], atol=1e-4)
    np.testing.assert_allclose(np.sort(scores), np.sort(scores_m), atol=1e-6)
    # the average is neither pass alone
    assert not any(torch.allclose(flip_average(a, b)[i], a[i], atol=1e-3) for i in range(3))


def test_detector_protocol_and_bad_input():
    det = CenterNetDetector(CenterNet(TINY))
    assert isinstance(det, Detector)
    boxes, scores = det.detect(np.zeros((128, 160, 3), np.uint8))
    assert boxes.shape[1:] == (4,) and scores.shape == (len(boxes),)
    # another camera's size is fitted into the network's (detect_batch keeps the strict size check)
    boxes, _ = det.detect(np.zeros((480, 640, 3), np.uint8))
    assert boxes.shape[1:] == (4,)
    with pytest.raises(ValueError, match="trained on 160×128"):
        det.detect_batch(np.zeros((1, 480, 640, 3), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        check_image(np.zeros((4, 4, 3), np.float32))
    with pytest.raises(ValueError, match="RGB"):
        check_image(np.zeros((4, 4), np.uint8))


def test_a_few_detector_steps_reduce_the_loss(tiny_dataset, tmp_path):
    torch.manual_seed(0)
    frames = build_frame_set(tiny_dataset, TINY, progress=False)
    assert len(frames.boxes) == 6 and frames.images.shape[1:] == (3, 64, 96)
    fixed = frame_sampler(frames, 4, TINY, color=0.0)(torch.Generator().manual_seed(0))
    model = CenterNet(TINY)
    with torch.no_grad():
        before = float(centernet_loss(model.eval()(fixed[0]), fixed[1])[0])
    cfg = TrainConfig(max_steps=25, lr=3e-3, progress=False, warmup_steps=2, threads=1)
    fit(model, lambda g: fixed, centernet_loss, cfg,
        tmp_path / "d.pt", {"kind": "detector", "part": "zigzag", "arch": {}})
    with torch.no_grad():
        after = float(centernet_loss(model.eval()(fixed[0]), fixed[1])[0])
    assert after < 0.8 * before


def test_crop_sampler_puts_every_target_on_its_part():
    """Random windows (and their flips) move the targets with the pixels: each supervised centre lies on
    a bright square of the window, with the square's size, and every square wholly inside has one."""
    from scipy import ndimage

    W, H = TINY.input_size  # 96 × 64, of which 80 × 64 is image
    img = torch.zeros(1, 3, H, W, dtype=torch.uint8)
    boxes = np.array([[4.0, 4.0, 12.0, 12.0], [30.0, 20.0, 38.0, 28.0], [60.0, 44.0, 68.0, 52.0],
                      [70.0, 8.0, 78.0, 16.0]])
    for x0, y0, x1, y1 in boxes.astype(int):
        img[0, :, y0:y1, x0:x1] = 255
    frames = FrameSet(img, [boxes])
    x, (hm, wh, off, reg) = frame_sampler(frames, 32, TINY, color=0.0, crop=32)(torch.Generator().manual_seed(3))
    assert x.shape == (32, 3, 32, 32) and hm.shape == reg.shape == (32, 1, 8, 8)
    n_pos = n_whole = 0
    for k in range(len(x)):
        lab, n = ndimage.label((x[k, 0] > 1.0).numpy())
        hit = set()
        for cy, cx in torch.nonzero(reg[k, 0]).tolist():
            u = (cx + 0.5 + off[k, 0, cy, cx].item()) * 4
            v = (cy + 0.5 + off[k, 1, cy, cx].item()) * 4
            assert lab[int(v), int(u)] > 0, (k, u, v)
            assert np.allclose(wh[k, :, cy, cx].exp().numpy(), 8.0, atol=1e-4)
            hit.add(lab[int(v), int(u)])
            n_pos += 1
        whole = {i for i in range(1, n + 1) if (lab == i).sum() == 64}
        assert whole <= hit, k
        n_whole += len(whole)
    assert n_whole > 0 and n_pos < 32 * len(boxes)
    full = frame_sampler(frames, 2, TINY, color=0.0)(torch.Generator().manual_seed(3))
    assert full[0].shape == (2, 3, H, W) and int(full[1][3].sum()) == 2 * len(boxes)
    with pytest.raises(ValueError, match="multiple of 32"):
        frame_sampler(frames, 2, TINY, crop=48)


def test_windows_on_parts_hold_a_part_where_random_windows_mostly_miss_it():
    """One small part in a corner of the frame (a small bin seen from afar): windows placed on parts all hold it,
    whole, while windows anywhere in the frame mostly hold nothing."""
    W, H = TINY.input_size  # 96 × 64, of which 80 × 64 is image
    img = torch.zeros(1, 3, H, W, dtype=torch.uint8)
    box = np.array([[64.0, 48.0, 72.0, 56.0]])
    img[0, :, 48:56, 64:72] = 255
    frames = FrameSet(img, [box])
    gen = torch.Generator().manual_seed(0)
    on = frame_sampler(frames, 64, TINY, color=0.0, crop=32, on_part=1.0)(gen)
    anywhere = frame_sampler(frames, 64, TINY, color=0.0, crop=32, on_part=0.0)(gen)
    assert int(on[1][3].sum()) == 64 and bool(((on[0][:, 0] > 1.0).sum((1, 2)) > 0).all())
    assert int(anywhere[1][3].sum()) < 16


def test_train_detector_refuses_a_bad_crop_before_it_reads_the_data(tmp_path):
    from activepose.detect.train import train_detector

    with pytest.raises(ValueError, match="multiple of 32.*got 100"):
        train_detector(tmp_path / "no_such_dataset", tmp_path / "det.pt", crop=100)


def test_a_detector_fine_tunes_at_another_input_scale_but_not_another_architecture(tiny_dataset, tmp_path):
    from dataclasses import replace

    from activepose.detect.train import train_detector

    cfg = TrainConfig(max_steps=2, progress=False, warmup_steps=1, threads=1, batch=2)
    train_detector(tiny_dataset, tmp_path / "half.pt", cfg, TINY)
    finer = replace(TINY, input_scale=0.75)
    train_detector(tiny_dataset, tmp_path / "finer.pt", cfg, finer, init=tmp_path / "half.pt")
    got = torch.load(tmp_path / "finer.pt", weights_only=False)
    assert got["arch"]["input_scale"] == 0.75
    with pytest.raises(ValueError, match="architecture"):
        train_detector(tiny_dataset, tmp_path / "wide.pt", cfg, replace(TINY, head_width=16), init=tmp_path / "half.pt")
