"""FramePredictor with the shipped default-part weights on a freshly rendered bin; bad input."""

import subprocess
import sys

import numpy as np
import pytest

from activepose.net.checkpoint import default_weights
from activepose.objects import DEFAULT_PART

HAVE_WEIGHTS = default_weights(DEFAULT_PART).exists()
needs_weights = pytest.mark.skipif(not HAVE_WEIGHTS, reason="shipped weights file absent")


def _iou(a, b):
    x0, y0 = np.maximum(a[:2], b[:2])
    x1, y1 = np.minimum(a[2:], b[2:])
    inter = max(x1 - x0, 0) * max(y1 - y0, 0)
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def _matched(dets, r, min_visib: float = 0.75):
    """The ground truths of a rendered view visible above ``min_visib``, the detection matching each (IoU > 0.5 with
    its visible box) and its centre's error (px) from the projected origin."""
    from activepose.geometry.camera import project

    T_c_w = np.linalg.inv(r["T_w_c"][0])
    gts = [(i, g) for i, g in enumerate(r["info"]["0"]) if g["visib_fract"] > min_visib]
    matched, errs = [], []
    for i, g in gts:
        x, y, w, h = g["bbox_visib"]
        box = np.array([x, y, x + w, y + h], float)
        best = max(dets, key=lambda d: _iou(d.box, box))
        if _iou(best.box, box) > 0.5:
            matched.append(best)
            errs.append(np.linalg.norm(best.center - project(r["K"], (T_c_w @ r["T_w_o"][i])[:3, 3])))
    return gts, matched, errs


def test_import_stays_light():
    code = "import sys, activepose, activepose.net, activepose.detect; sys.exit('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_windowed_maps_are_the_full_maps_cut_to_their_windows():
    """paste_windows gives each crop map over its window's image pixels: placed in a full image it is paste_crops'
    map, a window over the image's edge is cut there, one outside it is empty; the front end's stored map of a
    window is that of its full map."""
    import torch

    from activepose.net.predictor import paste_crops, paste_windows
    from activepose.pipeline.maps import _Edge

    rng = np.random.default_rng(0)
    maps = torch.from_numpy(rng.random((3, 16, 16)).astype(np.float32))
    windows = np.array([[20.0, 15.0, 12.0], [2.0, 28.0, 10.0], [100.0, 100.0, 8.0]])  # inside, a corner, outside
    H, W = 30, 40
    full, wins = paste_crops(maps, windows, H, W), paste_windows(maps, windows, H, W)
    for f, (y0, x0, patch) in zip(full, wins, strict=True):
        assert y0 >= 0 and x0 >= 0 and y0 + patch.shape[0] <= H and x0 + patch.shape[1] <= W
        placed = np.zeros((H, W), np.float32)
        placed[y0:y0 + patch.shape[0], x0:x0 + patch.shape[1]] = patch
        np.testing.assert_array_equal(placed, f)
        for thin in (False, True):
            a, ia = _Edge.of(f, thin)
            b, ib = _Edge.of(patch, thin, origin=(y0, x0))
            assert (a.y0, a.x0, ia) == (b.y0, b.x0, ib)
            np.testing.assert_array_equal(a.patch, b.patch)
    assert full[0].any() and full[1][:, 0].any() and full[1][-1].any() and wins[2][2].size == 0 and not full[2].any()


@pytest.fixture(scope="module")
def predictor():
    from activepose.net import FramePredictor

    return FramePredictor.load()


@needs_weights
def test_shipped_weights_find_parts_in_a_fresh_bin(predictor):
    from activepose.objects import builtin_part
    from activepose.synth import SynthConfig, render_scene

    r = render_scene(builtin_part(DEFAULT_PART), SynthConfig(views=1, parts=(12, 16), seed=4242), 0, None)
    image = r["arrays"][0]["rgb"]
    dets = predictor(image)
    assert dets and all(d.mask.shape == image.shape[:2] and d.edge.shape == image.shape[:2] for d in dets)
    gts, matched, errs = _matched(dets, r)
    for best in matched:
        assert np.all(np.linalg.eigvalsh(best.cov) > 0)
        assert 0 <= best.mask.min() and best.mask.max() <= 1
    assert len(matched) >= 0.7 * len(gts)
    assert np.median(errs) < 4.0



@needs_weights
def test_refined_windows_near_the_first_are_not_run_again(predictor, monkeypatch):
    """A mask-refined window within ``refine_tol`` of the detector's is not cropped and run again; the parts' centres
    are those of re-running every window, to a pixel."""
    from activepose.net import predictor as module
    from activepose.objects import builtin_part
    from activepose.synth import SynthConfig, render_scene

    r = render_scene(builtin_part(DEFAULT_PART), SynthConfig(views=1, parts=(12, 16), seed=4246), 0, None)
    image = r["arrays"][0]["rgb"]
    boxes, scores = predictor.detector.detect(image)
    crops = []
    run = module.FramePredictor._run
    monkeypatch.setattr(module.FramePredictor, "_run", lambda self, img, b: crops.append(len(b)) or run(self, img, b))
    got = {}
    for tol in (0.0, module.REFINE_TOL):
        monkeypatch.setattr(predictor, "refine_tol", tol)
        crops.clear()
        got[tol] = predictor.predict_boxes(image, boxes, scores)
        assert crops[0] == len(boxes)
        if tol == 0.0:
            assert crops[1] >= len(boxes) - 2  # every window with a mask moved a little
        else:
            assert len(crops) == 1 or crops[1] < 0.8 * len(boxes)
    _gts, every, errs_every = _matched(got[0.0], r)
    _gts, some, errs_some = _matched(got[module.REFINE_TOL], r)
    assert abs(len(every) - len(some)) <= 1 and len(some) >= 6
    assert abs(np.median(errs_some) - np.median(errs_every)) < 1.0

@needs_weights
def test_flipped_detector_finds_the_same_parts(predictor):
    from activepose.net import FramePredictor
    from activepose.objects import builtin_part
    from activepose.synth import SynthConfig, render_scene

    r = render_scene(builtin_part(DEFAULT_PART), SynthConfig(views=1, parts=(12, 16), seed=4243), 0, None)
    image = r["arrays"][0]["rgb"]
    plain, flipped = predictor.detector, FramePredictor.load(flip=True).detector
    assert flipped.flip and not plain.flip
    gts = [g["bbox_visib"] for g in r["info"]["0"] if g["visib_fract"] > 0.75]
    gts = [np.array([x, y, x + w, y + h], float) for x, y, w, h in gts]
    found = {}
    for name, det in (("plain", plain), ("flip", flipped)):
        boxes, scores = det.detect(image)
        found[name] = sum(max((_iou(b, g) for b in boxes), default=0) > 0.7 for g in gts)
    assert found["flip"] >= 0.7 * len(gts) and found["flip"] >= found["plain"] - 1
    # the mirrored pass runs on the mirror image: it finds the mirrored parts
    boxes_m, _ = flipped.detect(np.ascontiguousarray(image[:, ::-1]))
    W = image.shape[1]
    boxes_m = np.stack([W - boxes_m[:, 2], boxes_m[:, 1], W - boxes_m[:, 0], boxes_m[:, 3]], 1)
    assert sum(max((_iou(b, g) for b in boxes_m), default=0) > 0.7 for g in gts) == found["flip"]


@needs_weights
def test_bad_input_is_a_clear_error_or_empty(predictor, zigzag_only_weights):
    assert isinstance(predictor(np.zeros((240, 320, 3), np.uint8)), list)  # another size is fitted in
    with pytest.raises(ValueError, match="uint8"):
        predictor(np.zeros((480, 640, 3), np.float64))
    with pytest.raises(ValueError, match="RGB"):
        predictor(np.zeros((480, 640), np.uint8))
    assert predictor.predict_boxes(np.zeros((480, 640, 3), np.uint8), np.zeros((0, 4))) == []
    assert isinstance(predictor(np.full((480, 640, 3), 128, np.uint8)), list)
    from activepose.net import FramePredictor

    with pytest.raises(ValueError, match="not 'gear'"):
        FramePredictor.load(zigzag_only_weights, part="gear")


@needs_weights
def test_another_detector_behind_the_protocol_feeds_mec_net():
    """E.g. YOLOv8: here a detector that returns the true boxes, on a larger image than the built-in one takes."""
    from activepose.net import FramePredictor
    from activepose.objects import builtin_part
    from activepose.synth import SynthConfig, render_scene

    r = render_scene(builtin_part(DEFAULT_PART), SynthConfig(views=1, parts=(6, 6), seed=77, width=800, height=600),
                     0, None)
    image = r["arrays"][0]["rgb"]
    gts = [g for g in r["info"]["0"] if g["visib_fract"] > 0.75]
    boxes = np.array([[x, y, x + w, y + h] for x, y, w, h in (g["bbox_visib"] for g in gts)], float)

    class TrueBoxes:
        def detect(self, img):
            return boxes, np.linspace(0.9, 0.5, len(boxes))

    p = FramePredictor.load(detector=TrueBoxes())
    dets = p(image)
    assert len(dets) >= 0.8 * len(gts) and all(d.mask.shape == (600, 800) for d in dets)
    with pytest.raises(ValueError, match="detect"):
        FramePredictor.load(detector=object())


def test_missing_weights_is_a_clear_error(tmp_path):
    from activepose.net import FramePredictor

    with pytest.raises(FileNotFoundError):
        FramePredictor.load(tmp_path / "none.pt")


@needs_weights
def test_device_cpu_gives_the_detections_of_the_default_call(predictor):
    import torch

    from activepose.net import FramePredictor
    from activepose.objects import builtin_part
    from activepose.synth import SynthConfig, render_scene

    r = render_scene(builtin_part(DEFAULT_PART), SynthConfig(views=1, parts=(6, 6), seed=4244), 0, None)
    image = r["arrays"][0]["rgb"]
    on_cpu = FramePredictor.load(device="cpu")
    assert predictor.device == on_cpu.device == torch.device("cpu")
    nets = (on_cpu.mecnet, on_cpu.detector.net)
    assert all(t.device.type == "cpu" for net in nets for t in (*net.parameters(), *net.buffers()))
    want, got = predictor(image), on_cpu(image)
    assert len(got) == len(want) > 0
    for a, b in zip(want, got, strict=True):
        for k in ("box", "det_box", "center", "cov", "mask", "edge"):
            np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)
        assert (a.score, a.inliers) == (b.score, b.inliers)
        assert isinstance(b.center, np.ndarray) and isinstance(b.mask, np.ndarray)


def test_device_cuda_without_cuda_fails_before_reading_the_weights(tmp_path, monkeypatch):
    import torch

    from activepose.errors import InputError
    from activepose.net import FramePredictor

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(InputError, match="CUDA is not available"):  # not the missing file: nothing was read
        FramePredictor.load(tmp_path / "none.pt", device="cuda")
    with pytest.raises(InputError, match="'gpu'"):
        FramePredictor.load(tmp_path / "none.pt", device="gpu")


def test_mask_boxes_and_nms():
    import torch

    from activepose.net.data import crop_tensor, square_windows
    from activepose.net.predictor import FramePredictor, _nms

    img = torch.zeros(1, 1, 120, 160)
    img[0, 0, 30:61, 40:81] = 1.0  # box [40, 30, 81, 61) in the first-pixel / one-past convention
    box = np.array([[38.0, 33.0, 84.0, 58.0]])  # a detector-like, slightly wrong box
    win = square_windows(box, 1.22)
    prob = crop_tensor(img, win, 128)[:, 0]
    got = FramePredictor._mask_boxes(None, prob, win)
    np.testing.assert_allclose(got[0], [40, 30, 81, 61], atol=0.6)
    assert np.isnan(FramePredictor._mask_boxes(None, torch.zeros(1, 128, 128), win)).all()
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [20, 20, 30, 30]], float)
    assert _nms(boxes, np.array([0.5, 0.9, 0.4]), np.arange(3), 0.7).tolist() == [1, 2]


@needs_weights
def test_mec_net_runs_in_fp32_where_the_cpu_would_emulate_bf16(monkeypatch):
    """Emulated bf16 (an AVX2-only CPU) made MEC-Net inference 7× slower than fp32; a CPU with AMX keeps it."""
    import torch

    from activepose.net import FramePredictor
    from activepose.objects import builtin_part
    from activepose.synth import SynthConfig, render_scene

    r = render_scene(builtin_part(DEFAULT_PART), SynthConfig(views=1, parts=(4, 4), seed=91), 0, None)
    image = r["arrays"][0]["rgb"]
    boxes = np.array([[x, y, x + w, y + h] for x, y, w, h in
                      (g["bbox_visib"] for g in r["info"]["0"] if g["visib_fract"] > 0.75)], float)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    centers = {}
    for amx in (False, True):
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda amx=amx: amx)
        p = FramePredictor.load(runtime="torch")  # the torch path: its modules run
        assert p.bf16 is amx
        conv = next(m for m in p.mecnet.modules() if isinstance(m, torch.nn.Conv2d))
        seen = []
        hook = conv.register_forward_hook(lambda mod, inp, out, seen=seen: seen.append(out.dtype))
        dets = p.predict_boxes(image, boxes, refine=False)
        hook.remove()
        assert set(seen) == {torch.bfloat16 if amx else torch.float32}
        centers[amx] = np.array([d.center for d in dets])
    assert len(centers[False]) == len(boxes) > 0
    np.testing.assert_allclose(centers[False], centers[True], atol=1.5)


@needs_weights
def test_a_larger_camera_finds_the_same_parts(predictor):
    """The same bin at 1280×1024 (ROBI's size; another aspect): the built-in 640×480 detector reads it fitted into
    its own size, MEC-Net reads the full-resolution crops, and the parts are found where they are."""
    from activepose.objects import builtin_part
    from activepose.synth import SynthConfig, render_scene

    r = render_scene(builtin_part(DEFAULT_PART), SynthConfig(views=1, parts=(10, 12), seed=4245, width=1280,
                                                              height=1024), 0, None)
    image = r["arrays"][0]["rgb"]
    dets = predictor(image)
    gts, matched, errs = _matched(dets, r)
    assert len(matched) >= 0.7 * len(gts) and len(gts) >= 4
    assert np.median(errs) < 6.0
