"""Per-frame measurements: detector -> 128² crops -> MEC-Net -> voting, mapped back to the image.

``FramePredictor.load()`` reads the weights shipped for the default part; ``predictor(image)``
returns one :class:`Detection` per detected instance with a voted centre (DESIGN §5). The networks and the
voting run on the CPU by default, or on a GPU (``device="cuda"``); the detections are numpy either way.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from activepose.errors import InputError

from ..detect.centernet import CenterNetDetector
from ..detect.protocol import Detector, check_image
from ..nn.checkpoint import load_file
from ..nn.datasets import GENERIC_PART
from ..nn.device import resolve_device
from ..nn.precision import bf16_is_native
from ..objects.model import VOTE_POINTS
from .checkpoint import build_network, default_weights, shipped_weights
from .data import crop_tensor, crop_to_image, square_windows, to_input
from .mecnet import MECNet
from .voting import VoteConfig, vote

__all__ = ["Detection", "FramePredictor", "paste_crops", "paste_windows"]

log = logging.getLogger(__name__)

REFINE_TOL = 0.05
"""A mask-refined window is run again only where it moved by more than this share of its side: MEC-Net's training
windows are jittered by about as much (centre σ ≈ 3.5 % of the side, side ±10 %), so a nearer window is one more
crop of the kind it was trained on, and a second pass there costs its time for the same answer."""
INFERENCE_BOX_SCALE = 1.22  # window side / box side: the mean of the training jitter range (1.1, 1.35)


@dataclass
class Detection:
    """One detected instance in an image of size (H, W)."""

    box: np.ndarray
    """(4,) xyxy image pixels."""
    score: float
    """Detector confidence in [0, 1]."""
    center: np.ndarray
    """(2,) voted projection of the object origin, image pixels."""
    cov: np.ndarray
    """(2, 2) covariance of ``center``, pixels²."""
    mask_window: tuple[int, int, np.ndarray]
    """``(y0, x0, patch (h, w) float32)``: the visible-mask probability over the crop window's pixels in the image,
    the patch's top-left pixel at row ``y0``, column ``x0``; 0 elsewhere (:attr:`mask`)."""
    edge_window: tuple[int, int, np.ndarray]
    """The edge-map probability, as ``mask_window`` (:attr:`edge`)."""
    image_size: tuple[int, int]
    """``(H, W)`` of the image."""
    inliers: int
    """Votes of the best centre hypothesis."""
    det_box: np.ndarray
    """(4,) the box as it came in (the detector's); ``box`` is the mask-refined one when refining."""

    @property
    def mask(self) -> np.ndarray:
        """(H, W) float32 visible-mask probability (0 outside the crop window), made on each access."""
        return _full(self.mask_window, self.image_size)

    @property
    def edge(self) -> np.ndarray:
        """(H, W) float32 edge-map probability (0 outside the crop window), made on each access."""
        return _full(self.edge_window, self.image_size)


def _full(window: tuple[int, int, np.ndarray], size: tuple[int, int]) -> np.ndarray:
    y0, x0, patch = window
    out = np.zeros(size, np.float32)
    out[y0:y0 + patch.shape[0], x0:x0 + patch.shape[1]] = patch
    return out


def paste_windows(maps: torch.Tensor, windows: np.ndarray, H: int, W: int) -> list[tuple[int, int, np.ndarray]]:
    """Resample crop maps ``(N, S, S)`` into the image pixels of their windows ``(N, 3)`` ``(cx, cy, side)``: per
    window ``(y0, x0, patch (h, w) float32)``, its part inside an ``H`` × ``W`` image (``(0, 0)`` patch if none).
    A detection's maps are a window's worth of pixels: at 1280×1024 full-image maps would be 5 MB each."""
    S = maps.shape[-1]
    out = []
    for n, (cx, cy, L) in enumerate(np.asarray(windows, np.float64)):
        x0, x1 = max(int(np.floor(cx - L / 2)), 0), min(int(np.ceil(cx + L / 2)), W - 1)
        y0, y1 = max(int(np.floor(cy - L / 2)), 0), min(int(np.ceil(cy + L / 2)), H - 1)
        if x1 < x0 or y1 < y0:
            out.append((0, 0, np.zeros((0, 0), np.float32)))
            continue
        a = L / S
        xc = (np.arange(x0, x1 + 1) - cx + L / 2) / a - 0.5  # crop pixel coordinates of image pixels
        yc = (np.arange(y0, y1 + 1) - cy + L / 2) / a - 0.5
        gx = torch.as_tensor((2 * xc + 1) / S - 1, dtype=torch.float32)
        gy = torch.as_tensor((2 * yc + 1) / S - 1, dtype=torch.float32)
        g = torch.stack([gx[None, :].expand(len(gy), -1), gy[:, None].expand(-1, len(gx))], -1)[None]
        v = F.grid_sample(maps[n][None, None].float(), g, mode="bilinear", padding_mode="zeros", align_corners=False)
        out.append((y0, x0, v[0, 0].numpy()))
    return out


def paste_crops(maps: torch.Tensor, windows: np.ndarray, H: int, W: int) -> np.ndarray:
    """Resample crop maps ``(N, S, S)`` back into ``(N, H, W)`` float32 images (0 outside each window):
    :func:`paste_windows`, each in a full image."""
    return np.stack([_full(w, (H, W)) for w in paste_windows(maps, windows, H, W)]) if len(maps) else \
        np.zeros((0, H, W), np.float32)


class FramePredictor:
    """Detector + MEC-Net + voting for the instances of one part."""

    def __init__(self, detector: Detector, mecnet: MECNet, cov_scale: float = 1.0, part: str | None = None,
                 image_size: tuple[int, int] | None = None, vote_cfg: VoteConfig | None = None, batch: int = 64,
                 seed: int = 0, refine: bool = True, nms_iou: float = 0.7, bf16: bool | None = None,
                 device: str | torch.device = "cpu"):
        """``device``: where MEC-Net and the voting run (:func:`~activepose.nn.device.resolve_device`: cpu, cuda
        or auto); ``mecnet`` is moved there. ``detector`` runs where it is (the built-in one: on its network's
        device)."""
        self.device = resolve_device(device)
        """The ``torch.device`` MEC-Net and the voting run on."""
        self.detector = detector
        self.mecnet = mecnet.to(self.device).eval()
        self.cov_scale = float(cov_scale)
        self.edge_dense_radius_px = 0.0
        """Dense-region outline of the edge targets MEC-Net was trained on (``CropSetConfig.dense_radius_px``;
        0: the raw edge definition, or weights older than the record)."""
        self.vote_point = "origin"
        """The point of the part the voted centres are images of (:func:`~activepose.objects.model.vote_point`;
        ``"origin"`` for weights older than the record)."""
        self.part = part
        self.image_size = image_size
        self.vote_cfg = vote_cfg or VoteConfig()
        self.batch = batch
        self.seed = seed
        self.refine = refine
        self.refine_tol = REFINE_TOL
        """Share of its side by which a refined window must move (centre or side) to be run again
        (:data:`REFINE_TOL`; 0: every refined window)."""
        self.nms_iou = nms_iou
        self.runtime = "torch"
        """What runs MEC-Net's inference (:meth:`use_runtime`): ``torch``, ``openvino`` or ``int8``."""
        self._mecnet_rt = None
        self.bf16 = bf16_is_native(self.device) if bf16 is None else bool(bf16)
        """MEC-Net under bf16 autocast; default only where the device computes bf16 natively
        (:func:`~activepose.nn.precision.bf16_is_native`): emulated on a CPU, it is 7× slower than fp32."""

    @classmethod
    def load(cls, weights: str | os.PathLike | None = None, part: str | None = None, threshold: float = 0.4,
             threads: int | None = None, detector: Detector | None = None, flip: bool = False,
             device: str | torch.device = "cpu", runtime: str = "auto", frames=None) -> FramePredictor:
        """Load a weights file (None: the weights shipped for ``part``, default the built-in default part;
        the shipped generic weights for a part without its own).

        ``detector``: another :class:`~activepose.detect.Detector` to use instead of the file's (e.g. a
        :class:`~activepose.detect.yolo.YoloDetector`); MEC-Net still comes from the file.

        ``part``, when given, must match the file's part, or the file must be generic (trained on several
        parts, :data:`~activepose.nn.datasets.GENERIC_PART`). ``threshold``: detector score cut (0.4: chosen on
        the training set's held-out scenes, trading found parts against false detections).
        ``flip``: the file's detector also reads each frame mirrored and averages the two
        (:func:`~activepose.detect.centernet.flip_average`).
        ``device``: where both networks and the voting run: ``"cpu"`` (default), ``"cuda"`` (an
        :class:`~activepose.errors.InputError` where CUDA is not available) or ``"auto"``
        (:func:`~activepose.nn.device.resolve_device`). A given ``detector`` runs where it is.
        ``runtime``: what runs the networks' inference on the CPU (:mod:`activepose.nn.runtime`): ``"auto"``
        (OpenVINO int8 where NNCF is installed and ``frames`` are given, else OpenVINO fp32 where installed, else
        torch), ``"torch"`` (the reference), ``"openvino"`` (fp32) or ``"int8"``; ``frames``: what int8 is
        calibrated on (:meth:`use_runtime`).
        """
        from ..nn.runtime import resolve_runtime
        from ..objects import DEFAULT_PART

        device = resolve_device(device)  # before reading any file: a machine without CUDA fails at once
        asked, runtime = runtime, resolve_runtime(runtime, device)
        if threads:
            torch.set_num_threads(threads)
        if weights is None:
            weights = default_weights(part or DEFAULT_PART)
            if weights != shipped_weights(part or DEFAULT_PART) and weights.exists():
                log.info("no weights shipped for part %r alone: %s (trained on several parts)",
                         part or DEFAULT_PART, weights.name)
            if not weights.exists():
                raise FileNotFoundError(f"no shipped weights for part {part or DEFAULT_PART!r} ({weights}); "
                                        "train them with `activepose train` and pass weights=PATH")
        w = load_file(weights)
        if w.get("kind") != "weights":
            raise InputError(f"{weights}: a training checkpoint ({w.get('kind')}), not a weights file; "
                             "export one with `activepose train --export`")
        if not isinstance(w.get("part"), str):
            raise InputError(f"{weights}: names no part (got {w.get('part')!r})")
        if part is not None and w["part"] not in (part, GENERIC_PART):
            raise InputError(f"{weights}: weights are for part {w['part']!r}, not {part!r}")
        for k in ("detector", "mecnet"):
            if not isinstance(w.get(k), dict) or "arch" not in w[k] or "state" not in w[k]:
                raise InputError(f"{weights}: missing the {k} network")
        for k, lo in (("cov_scale", 1e-9), ("edge_dense_radius_px", 0.0)):
            v = w["mecnet"].get(k, 1.0 if k == "cov_scale" else 0.0)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < lo:
                raise InputError(f"{weights}: MEC-Net's {k} must be a finite number ≥ {lo:g}, got {v!r}")
        det = build_network("detector", w["detector"]["arch"], w["detector"]["state"], str(weights))
        mec = build_network("mecnet", w["mecnet"]["arch"], w["mecnet"]["state"], str(weights))
        det = det.to(device, memory_format=torch.channels_last)
        mec = mec.to(device, memory_format=torch.channels_last)
        if detector is not None and not isinstance(detector, Detector):
            raise InputError(f"detector must have detect(image) -> (boxes, scores), got {type(detector).__name__}")
        # MEC-Net works on crops of any image size; only the built-in detector has a fixed input size.
        out = cls(detector or CenterNetDetector(det, threshold, flip), mec, w["mecnet"].get("cov_scale", 1.0),
                  part=w["part"], image_size=None if detector is not None else det.cfg.image_size, device=device)
        out.edge_dense_radius_px = float(w["mecnet"].get("edge_dense_radius_px", 0.0))
        out.vote_point = str(w["mecnet"].get("vote_point", "origin"))
        if runtime != "torch":
            out.use_runtime(asked, frames)
        if out.vote_point not in VOTE_POINTS:
            raise InputError(f"{weights}: MEC-Net votes for an unknown point {out.vote_point!r} "
                             f"(known: {', '.join(VOTE_POINTS)})")
        return out

    @property
    def edge_pixels(self) -> int:
        """Side, in its own pixels, of the edge map MEC-Net predicts over a window (the decoder's last stage: the
        crop's side at full resolution, half of it otherwise): a window of side ``L`` image px resolves edges to
        ``L / edge_pixels`` px, however finely its map is resampled into the image."""
        c = self.mecnet.cfg
        return int(c.crop if c.full_res else c.crop // 2)

    def use_runtime(self, runtime: str, frames=None) -> None:
        """Run MEC-Net (and the built-in detector) with ``runtime`` (:func:`~activepose.nn.runtime.compile_network`;
        ``"torch"``: the modules themselves). ``frames``: a :class:`~activepose.nn.runtime.Calibration` whose
        ``make()`` returns ``(image (H, W, 3) uint8, boxes (N, 4) xyxy)`` pairs of the part's bins: ``int8`` (and
        ``auto`` where NNCF is installed) quantizes MEC-Net on the boxes' crops (the detector runs OpenVINO fp32).
        Without ``frames``, ``auto`` runs OpenVINO fp32 and ``int8`` is an :class:`InputError`."""
        from ..nn.runtime import Calibration, compile_network, resolve_runtime

        asked = runtime
        runtime = resolve_runtime(runtime, self.device)
        if runtime == "int8" and frames is None:
            if asked == "int8":
                raise InputError("runtime int8: the networks are calibrated on images of the part's bins; load "
                                 "them through load_frontend(model, ...) or pass frames")
            runtime = "openvino"
        S = self.mecnet.cfg.crop
        crops = None if runtime != "int8" else Calibration(f"{frames.key}/crops{S}",
                                                            lambda: _crop_inputs(frames.make(), S))
        self._mecnet_rt = None if runtime == "torch" else compile_network(
            self.mecnet, torch.zeros(1, 3, S, S), runtime, "mecnet", calibration=crops)
        if isinstance(self.detector, CenterNetDetector):
            # The detector stays fp32: its heatmap's peaks did not survive NNCF's int8 (a 14-part test bin gave
            # 2 to 60 boxes, by preset), and it is a fifth of the networks' time.
            self.detector.use_runtime("openvino" if runtime == "int8" else runtime)
        self.runtime = runtime

    def __call__(self, image: np.ndarray) -> list[Detection]:
        """``image (H, W, 3) uint8`` -> detections sorted by score (empty list when nothing is found)."""
        image = check_image(image)  # the built-in detector fits another size into its own
        boxes, scores = self.detector.detect(image)
        return self.predict_boxes(image, boxes, scores)

    def predict_boxes(self, image: np.ndarray, boxes: np.ndarray, scores: np.ndarray | None = None,
                      refine: bool | None = None) -> list[Detection]:
        """MEC-Net and voting on given ``boxes (N, 4)`` xyxy (e.g. ground truth, for evaluation).

        ``refine`` (default: the predictor's setting): replace each box by the bounding box of its
        predicted visible mask, run MEC-Net again on the re-centred crop, and drop duplicates (refined
        boxes overlapping a higher-scored one at IoU > ``nms_iou``). The detector's boxes are a few
        pixels off on ~40 px parts; the mask is far sharper.
        """
        image = check_image(image)
        boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
        scores = np.ones(len(boxes)) if scores is None else np.asarray(scores, np.float64).reshape(-1)
        if len(scores) != len(boxes):
            raise InputError(f"{len(boxes)} boxes but {len(scores)} scores")
        if len(boxes) == 0:
            return []
        refine = self.refine if refine is None else refine
        H, W = image.shape[:2]
        # uint8 to the device, then float: a quarter of the bytes over the bus.
        img_t = torch.from_numpy(np.array(image)).to(self.device).permute(2, 0, 1)[None].float() / 255.0
        det_boxes = boxes
        r = self._run(img_t, boxes)
        if refine:
            mb = self._mask_boxes(r["prob"], r["win"])
            ok = np.isfinite(mb).all(1)
            boxes = np.where(ok[:, None], mb, boxes)
            redo = np.flatnonzero(ok & _window_moved(r["win"], square_windows(boxes, INFERENCE_BOX_SCALE),
                                                     self.refine_tol))
            if len(redo):
                r = _replace_rows(r, redo, self._run(img_t, boxes[redo]))
        keep = np.flatnonzero(r["valid"])
        if len(keep) < len(boxes):
            log.debug("%d of %d detections without a voted centre dropped", len(boxes) - len(keep), len(boxes))
        if refine and len(keep) > 1:
            keep = _nms(boxes, scores, keep, self.nms_iou)
        masks = paste_windows(r["prob"][keep], r["win"][keep], H, W)
        edge_maps = paste_windows(r["edge"][keep], r["win"][keep], H, W)
        dets = [Detection(box=boxes[k], score=float(scores[k]), center=r["center"][k], cov=r["cov"][k],
                          mask_window=masks[j], edge_window=edge_maps[j], image_size=(H, W),
                          inliers=int(r["inliers"][k]), det_box=det_boxes[k])
                for j, k in enumerate(keep)]
        return sorted(dets, key=lambda d: -d.score)

    def _run(self, img_t: torch.Tensor, boxes: np.ndarray) -> dict:
        """MEC-Net + voting on the crops of ``boxes`` of one image ``(1, 3, H, W)`` in [0, 1] on ``self.device``;
        the maps come back on the CPU, the rest as numpy."""
        S = self.mecnet.cfg.crop
        win = square_windows(boxes, INFERENCE_BOX_SCALE)
        gen = torch.Generator(device=self.device).manual_seed(self.seed)  # voting draws on the device
        probs, edges, centers, covs, inl, valid = [], [], [], [], [], []
        with torch.no_grad():
            for i in range(0, len(win), self.batch):
                x = to_input(crop_tensor(img_t, win[i:i + self.batch], S))
                if self._mecnet_rt is not None:
                    mask, edge, fld = self._mecnet_rt(x)
                else:
                    with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16):
                        o = self.mecnet(x.contiguous(memory_format=torch.channels_last))
                    mask, edge, fld = o.mask, o.edge, o.field
                p, e = torch.sigmoid(mask), torch.sigmoid(edge)
                v = vote(p, fld, self.vote_cfg, generator=gen)
                probs.append(p.cpu())
                edges.append(e.cpu())
                centers.append(v.center.cpu().numpy())
                covs.append(v.cov.cpu().numpy())
                inl.append(v.inliers.cpu().numpy())
                valid.append(v.valid.cpu().numpy())
        a2 = (win[:, 2].astype(np.float64) / S) ** 2
        cov = np.concatenate(covs).astype(np.float64) * (a2 * self.cov_scale)[:, None, None]
        return {"win": win, "prob": torch.cat(probs), "edge": torch.cat(edges), "cov": cov,
                "center": crop_to_image(np.concatenate(centers), win, S), "inliers": np.concatenate(inl),
                "valid": np.concatenate(valid)}

    def _mask_boxes(self, prob: torch.Tensor, win: np.ndarray, min_pixels: int = 16) -> np.ndarray:
        """Boxes ``(N, 4)`` xyxy (first pixel, one past the last) of the crop masks in image pixels; NaN rows
        where a mask has fewer than ``min_pixels`` pixels."""
        S = prob.shape[-1]
        m = (prob > 0.5).numpy()
        out = np.full((len(m), 4), np.nan)
        for n in range(len(m)):
            if m[n].sum() < min_pixels:
                continue
            ys, xs = np.flatnonzero(m[n].any(1)), np.flatnonzero(m[n].any(0))
            # Pixel edges (±0.5) mapped to the image, then back to the first-pixel / one-past convention.
            corners = np.array([[[xs[0] - 0.5, ys[0] - 0.5], [xs[-1] + 0.5, ys[-1] + 0.5]]])
            c = crop_to_image(corners, win[n:n + 1], S)[0] + 0.5
            out[n] = [c[0, 0], c[0, 1], c[1, 0], c[1, 1]]
        return out


def _crop_inputs(pairs, S: int, limit: int = 300) -> list[np.ndarray]:
    """MEC-Net's normalised inputs ``(1, 3, S, S)`` of the windows around ``boxes`` in each ``(image, boxes)`` pair,
    at most ``limit``, spread over the pairs (calibration inputs of the int8 network)."""
    out = []
    for image, boxes in pairs:
        if len(boxes) == 0:
            continue
        img_t = torch.from_numpy(np.array(image)).permute(2, 0, 1)[None].float() / 255.0
        x = to_input(crop_tensor(img_t, square_windows(np.asarray(boxes, float), INFERENCE_BOX_SCALE), S))
        out += [c[None].numpy() for c in x]
    step = max(1, len(out) // limit)
    return out[::step][:limit]


def _window_moved(a: np.ndarray, b: np.ndarray, tol: float) -> np.ndarray:
    """``(N,)`` whether windows ``b (N, 3)`` (cx, cy, L) differ from ``a`` by more than ``tol`` of ``a``'s side in
    centre or in side."""
    shift = np.linalg.norm(b[:, :2] - a[:, :2], axis=1) / a[:, 2]
    return (shift > tol) | (np.abs(np.log(b[:, 2] / a[:, 2])) > tol)


def _replace_rows(r: dict, rows: np.ndarray, new: dict) -> dict:
    """``r`` (a :meth:`FramePredictor._run` result) with ``rows`` replaced by ``new``'s, in order."""
    out = {}
    for k, v in r.items():
        v = v.clone() if isinstance(v, torch.Tensor) else v.copy()
        v[torch.as_tensor(rows) if isinstance(v, torch.Tensor) else rows] = new[k]
        out[k] = v
    return out


def _nms(boxes: np.ndarray, scores: np.ndarray, idx: np.ndarray, thr: float) -> np.ndarray:
    """Indices of ``idx`` kept by greedy non-maximum suppression at IoU ``thr``."""
    order = idx[np.argsort(-scores[idx])]
    kept: list[int] = []
    for i in order:
        b = boxes[i]
        ok = True
        for j in kept:
            c = boxes[j]
            iw = min(b[2], c[2]) - max(b[0], c[0])
            ih = min(b[3], c[3]) - max(b[1], c[1])
            if iw > 0 and ih > 0:
                inter = iw * ih
                u = (b[2] - b[0]) * (b[3] - b[1]) + (c[2] - c[0]) * (c[3] - c[1]) - inter
                if inter / u > thr:
                    ok = False
                    break
        if ok:
            kept.append(int(i))
    return np.array(sorted(kept), int)
