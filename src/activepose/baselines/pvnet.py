"""PVNet (Peng et al., CVPR 2019, "PVNet: Pixel-wise Voting Network for 6DoF Pose Estimation"): the single-view
estimator of the paper's CosyPose+PVNet baseline (§5, "Baselines and Implementations for Pose Estimation").

Per detection PVNet segments the part and regresses, on every pixel of its visible mask, a unit vector to each of
``K + 1`` keypoints' images (``K = 8`` farthest-point samples of the model surface, plus the model's centre); each
keypoint is RANSAC-voted from its vector field, with a covariance, and PnP on the ``K + 1`` 2D-3D pairs gives the
pose. For the paper's fair comparison ("the same ResNet-18 backbone and consistent hyperparameters") the network is
MEC-Net's own — its encoder and U-Net decoder (:class:`~activepose.net.mecnet.MECNet`), its 128² crops of the
detections, its training crops, trainer and budget; only the 1×1 head differs: a visible-mask logit and
``2 (K + 1)`` field channels instead of MEC-Net's mask, edge map and one centre field.

* :func:`farthest_point_sampling`, :func:`pvnet_keypoints`: the keypoints (object frame, m), kept in the weights.
* :class:`PVNetNetwork` (MEC-Net with that head) and :func:`pvnet_loss` (mask BCE + smooth-L1 of the fields on
  the mask, PVNet's ``seg_loss + vote_loss``).
* :func:`vote_keypoints`: every keypoint's field through the project's RANSAC voting
  (:func:`~activepose.net.voting.vote`).
* :func:`keypoint_pose`: :func:`~.pnp.ransac_pnp` on the voted keypoints, each weighted by its inverse variance.
* :func:`export_pvnet_weights`, :func:`load_pvnet`, :func:`load_pvnet_for`: weights files, int8-packed and
  gzipped as MEC-Net's (:func:`~activepose.nn.checkpoint.pack_state`). None are shipped: the ones trained so far
  give no usable poses (docs/training.md, "PVNet baseline"); train and export your own.
* :class:`PVNet`: the :class:`~.protocol.SingleViewEstimator` (``pvnet``, RGB only).

Training: :mod:`activepose.baselines.pvnet_train`.

Where this differs from PVNet's code: PVNet's "uncertainty-driven PnP" minimises the reprojection error under each
keypoint's full 2×2 covariance; :func:`~.pnp.solve_pnp` weighs each point by a scalar, here ``2 / tr Σ`` (the inverse
of the keypoint's mean variance), inside a RANSAC over the keypoints (PVNet runs its PnP on all of them): a keypoint
hidden behind a neighbour is voted from the rest of the part's mask and may be far off. The candidate's score is
the share of the ``K + 1`` keypoints that PnP keeps as inliers times the detection's score (PVNet itself reports
no pose confidence). PVNet has no notion of a part's symmetries: a symmetric part's keypoints are ambiguous, and
:func:`~activepose.baselines.pvnet_train.train_pvnet` warns.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from activepose.config import check_fields
from activepose.errors import InputError, real_array
from activepose.geometry.camera import check_K
from activepose.net.checkpoint import load_checked_state, mecnet_config_from_arch
from activepose.net.data import crop_tensor, crop_to_image, square_windows, to_input
from activepose.net.mecnet import MECNet, MECNetConfig, masked_field_loss
from activepose.net.predictor import INFERENCE_BOX_SCALE
from activepose.net.voting import VoteConfig, vote
from activepose.nn.checkpoint import FORMAT, arch_dict, atomic_save, load_file, pack_state
from activepose.nn.device import resolve_device
from activepose.nn.precision import bf16_is_native

from .pnp import ransac_pnp
from .protocol import Candidate, ViewInput

__all__ = [
    "PVNET_CHECKPOINT",
    "PVNET_WEIGHTS",
    "PVNet",
    "PVNetConfig",
    "PVNetNetwork",
    "PVNetOutput",
    "export_pvnet_weights",
    "farthest_point_sampling",
    "keypoint_pose",
    "load_pvnet",
    "load_pvnet_for",
    "pvnet_arch",
    "pvnet_keypoints",
    "pvnet_loss",
    "vote_keypoints",
]

log = logging.getLogger(__name__)

PVNET_CHECKPOINT = "pvnet"
"""``kind`` of a PVNet training checkpoint (:func:`~activepose.nn.train.fit`'s file)."""
PVNET_WEIGHTS = "pvnet-weights"
"""``kind`` of a PVNet weights file (:func:`export_pvnet_weights`)."""


# ---------------------------------------------------------------------------- keypoints


def farthest_point_sampling(points: np.ndarray, k: int, seed: int | None = None) -> np.ndarray:
    """Indices ``(k,)`` into ``points (N, 3)`` of a farthest-point sample: each pick is the point farthest from
    the picks before it. ``seed`` ``None``: PVNet's start (``init_center=True``): the first pick is the point
    farthest from the points' bounding-box centre; an integer: a first point drawn at random with that seed."""
    X = real_array(points, "points")
    if X.ndim != 2 or X.shape[1] != 3:
        raise InputError(f"points must have shape (N, 3), got {X.shape}")
    if not (isinstance(k, int | np.integer) and 1 <= k <= len(X)):
        raise InputError(f"k must be an integer in [1, {len(X)}] (the number of points), got {k!r}")
    if seed is None:
        first = int(np.argmax(np.linalg.norm(X - 0.5 * (X.min(0) + X.max(0)), axis=1)))
    else:
        first = int(np.random.default_rng(seed).integers(len(X)))
    picks = [first]
    d = np.linalg.norm(X - X[first], axis=1)
    for _ in range(k - 1):
        picks.append(int(np.argmax(d)))
        d = np.minimum(d, np.linalg.norm(X - X[picks[-1]], axis=1))
    return np.array(picks, dtype=np.int64)


def pvnet_keypoints(model, n: int = 8, seed: int | None = None) -> np.ndarray:
    """PVNet's keypoints of ``model`` (an :class:`~activepose.objects.ObjectModel`): ``(n + 1, 3)`` m, object
    frame: ``n`` farthest-point samples of its surface samples ``model.points`` (:func:`farthest_point_sampling`,
    ``seed`` as there), then the centre of their bounding box (PVNet's ``center_3d``, last as in PVNet's code)."""
    pts = real_array(getattr(model, "points", None), "model.points")
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"model.points must have shape (N, 3), got {pts.shape}")
    centre = 0.5 * (pts.min(0) + pts.max(0))
    return np.vstack([pts[farthest_point_sampling(pts, n, seed)], centre])


# ---------------------------------------------------------------------------- network


@dataclass
class PVNetOutput:
    """Raw network output for a batch of B crops of side S."""

    mask: torch.Tensor
    """(B, S, S) visible-mask logits."""
    field: torch.Tensor
    """(B, 2P, S, S) vector fields to the P keypoints (x, y per keypoint, in keypoint order), not normalised."""


class PVNetNetwork(MECNet):
    """MEC-Net's encoder and decoder with PVNet's head: ``forward(x (B, 3, S, S))`` -> :class:`PVNetOutput` with
    fields to ``points`` keypoints."""

    def __init__(self, cfg: MECNetConfig | None = None, points: int = 9):
        if not (isinstance(points, int) and points >= 4):
            raise InputError(f"PVNet needs at least 4 keypoints (PnP), got {points!r}")
        cfg = cfg or MECNetConfig()
        super().__init__(cfg)
        self.points = points
        self.head = nn.Conv2d(cfg.decoder_width, 1 + 2 * points, 1)  # mask, then (x, y) per keypoint

    def forward(self, x: torch.Tensor) -> PVNetOutput:
        o = self.head_maps(x)
        return PVNetOutput(mask=o[:, 0], field=o[:, 1:])


def pvnet_arch(cfg: MECNetConfig, points: int) -> dict:
    """Architecture dict of a :class:`PVNetNetwork` (MEC-Net's, plus the number of keypoints)."""
    return {**arch_dict(cfg), "points": int(points)}


def _network_from_arch(arch, source: str) -> PVNetNetwork:
    try:
        return PVNetNetwork(mecnet_config_from_arch(arch), int(arch["points"]))
    except KeyError as e:
        raise InputError(f"{source}: bad PVNet architecture entry (missing {e})") from None
    except (TypeError, ValueError, AttributeError) as e:
        raise InputError(f"{source}: bad PVNet architecture entry ({e})") from None


def pvnet_loss(out: PVNetOutput, mask: torch.Tensor, field: torch.Tensor,
               weights: tuple[float, float] = (1.0, 1.0)) -> tuple[torch.Tensor, dict]:
    """PVNet's loss of a batch: BCE of the visible mask plus the smooth-L1 of the unit fields on its pixels
    (:func:`~activepose.net.mecnet.masked_field_loss`), weighted ``(mask, field)``.

    ``mask`` (B, S, S) float {0, 1}; ``field`` (B, 2P, S, S) unit vectors (any value off the mask). Returns the
    total and its parts (floats) for logging."""
    l_mask = F.binary_cross_entropy_with_logits(out.mask, mask)
    l_field = masked_field_loss(out.field, field, mask)
    total = weights[0] * l_mask + weights[1] * l_field
    return total, {"mask": l_mask.item(), "field": l_field.item()}


# ---------------------------------------------------------------------------- voting and PnP


def vote_keypoints(prob: torch.Tensor, field: torch.Tensor, cfg: VoteConfig | None = None,
                   generator: torch.Generator | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every keypoint of B crops through :func:`~activepose.net.voting.vote` (``cfg``, default ``VoteConfig()``):
    ``prob (B, S, S)`` mask probability and ``field (B, 2P, S, S)`` -> ``uv (B, P, 2)`` px, ``cov (B, P, 2, 2)``
    px² (the field's pixels; NaN where invalid) and ``valid (B, P)`` bool."""
    if prob.ndim != 3 or field.ndim != 4 or field.shape[1] % 2 or field.shape[0] != prob.shape[0] \
            or field.shape[2:] != prob.shape[1:]:
        raise InputError(f"expected prob (B, S, S) and field (B, 2P, S, S), got {tuple(prob.shape)}, "
                         f"{tuple(field.shape)}")
    B, C, S, W = field.shape
    P = C // 2
    r = vote(prob.repeat_interleave(P, 0), field.reshape(B * P, 2, S, W), cfg or VoteConfig(), generator=generator)
    return (r.center.reshape(B, P, 2).cpu().numpy().astype(np.float64),
            r.cov.reshape(B, P, 2, 2).cpu().numpy().astype(np.float64), r.valid.reshape(B, P).cpu().numpy())


def keypoint_pose(points_o: np.ndarray, uv: np.ndarray, cov: np.ndarray, valid: np.ndarray, K: np.ndarray,
                  inlier_px: float = 5.0, min_keypoints: int = 6, iterations: int = 200,
                  rng: np.random.Generator | int | None = 0) -> tuple[np.ndarray | None, np.ndarray]:
    """``(T_c_o (4, 4) or None, inliers (P,) bool)`` from keypoints ``points_o (P, 3)`` m, their voted images
    ``uv (P, 2)`` px with covariances ``cov (P, 2, 2)`` px² and ``valid (P,)`` flags, through ``K (3, 3)``.

    :func:`~.pnp.ransac_pnp` (samples of 6, inliers within ``inlier_px``) on the valid keypoints, each weighted by
    ``2 / tr Σ`` in the refit; ``None`` when fewer than ``min_keypoints`` are valid or agree on a pose."""
    X = real_array(points_o, "points_o")
    P = len(X)
    u = np.asarray(uv, np.float64)
    c = np.asarray(cov, np.float64)
    ok = np.asarray(valid, bool)
    if X.shape != (P, 3) or u.shape != (P, 2) or c.shape != (P, 2, 2) or ok.shape != (P,):
        raise InputError(f"expected points_o (P, 3), uv (P, 2), cov (P, 2, 2), valid (P,); got {X.shape}, "
                         f"{u.shape}, {c.shape}, {ok.shape}")
    if min_keypoints < 4:
        raise InputError(f"min_keypoints must be >= 4 (PnP), got {min_keypoints}")
    var = 0.5 * np.trace(c, axis1=1, axis2=2)
    ok = ok & np.isfinite(u).all(1) & np.isfinite(var) & (var > 0)
    inliers = np.zeros(P, dtype=bool)
    if ok.sum() < min_keypoints:
        return None, inliers
    idx = np.flatnonzero(ok)
    T, inl = ransac_pnp(X[idx], u[idx], K, threshold_px=inlier_px, iterations=iterations, rng=rng,
                        sample_size=min(6, len(idx)), min_inliers=min_keypoints, weights=1.0 / var[idx])
    if T is None:
        return None, inliers
    inliers[idx[inl]] = True
    return T, inliers


# ---------------------------------------------------------------------------- weights files


def export_pvnet_weights(checkpoint: str | os.PathLike, out: str | os.PathLike) -> dict:
    """Write a weights file (int8-packed, gzipped, no optimiser state) from a PVNet training checkpoint; returns
    its dict."""
    ck = load_file(checkpoint)
    if ck.get("kind") != PVNET_CHECKPOINT:
        raise InputError(f"{checkpoint}: a {ck.get('kind')} checkpoint, not a PVNet training checkpoint")
    prog = ck.get("progress", {})
    last = prog["history"][-1] if prog.get("history") else {}
    w = {"format": FORMAT, "kind": PVNET_WEIGHTS, "part": ck["part"], "model_hash": ck.get("model_hash"),
         "arch": ck["arch"], "keypoints_o": ck["keypoints_o"], "state": pack_state(ck["state"]),
         "train": {k: v for k, v in {"steps": prog.get("steps"), "elapsed_s": prog.get("elapsed_s"), "last": last,
                                     "held_out": prog.get("held_out"), "init": ck.get("init")}.items()
                   if v is not None}}
    atomic_save(w, out, compress=True)
    return w


def load_pvnet(weights: str | os.PathLike) -> tuple[PVNetNetwork, np.ndarray, dict]:
    """``(network (eval mode, CPU), keypoints_o (P, 3) m, record)`` of a PVNet weights file or training checkpoint;
    ``record``: its part, model hash and training summary. FileNotFoundError or InputError naming the file."""
    source = str(weights)
    w = load_file(weights)
    if w.get("kind") not in (PVNET_WEIGHTS, PVNET_CHECKPOINT):
        raise InputError(f"{source}: a {w.get('kind')!r} file, not PVNet weights")
    if not isinstance(w.get("arch"), dict) or "state" not in w:
        raise InputError(f"{source}: no PVNet network in this file")
    net = _network_from_arch(w["arch"], source)
    try:
        kp = np.asarray(w.get("keypoints_o"), dtype=np.float64)
    except (TypeError, ValueError):
        kp = np.zeros(0)
    if kp.shape != (net.points, 3) or not np.all(np.isfinite(kp)):
        raise InputError(f"{source}: keypoints_o must be ({net.points}, 3) finite metres, got shape {kp.shape}")
    net = load_checked_state(net, "pvnet", w["state"], source)
    record = {"part": w.get("part"), "model_hash": w.get("model_hash"), "train": w.get("train", w.get("progress"))}
    return net, kp, record


def load_pvnet_for(weights: str | os.PathLike | None, model) -> tuple[PVNetNetwork, np.ndarray, dict]:
    """:func:`load_pvnet` of ``weights``, checked to be for ``model``'s part (same part name or model hash;
    ``model`` ``None``: unchecked). ``weights`` ``None``: an InputError saying that no PVNet weights are shipped
    and how to make them, since the package holds none."""
    name, own = getattr(model, "name", None), getattr(model, "model_hash", None)
    if weights is None:
        raise InputError(
            f"no PVNet weights are shipped for part {name!r}: train them with "
            "activepose.baselines.pvnet_train.train_pvnet(DATASET, RUN) on an `activepose synth` dataset of the part, "
            "then activepose.baselines.pvnet.export_pvnet_weights('RUN/pvnet.pt', 'PT') (docs/training.md, "
            "\"PVNet baseline\"), and pass that file (PVNet(PT, model); activepose evaluate --pvnet-weights PT)")
    net, kp, record = load_pvnet(weights)
    part, mh = record.get("part"), record.get("model_hash")
    if model is not None and part != name and (mh is None or mh != own):
        raise InputError(f"{weights}: PVNet weights for part {part!r} (model {mh}), not {name!r} ({own})")
    return net, kp, record


# ---------------------------------------------------------------------------- estimator


@dataclass(frozen=True)
class PVNetConfig:
    """How :class:`PVNet` turns a detection into a pose."""

    box_scale: float = INFERENCE_BOX_SCALE
    """Crop window side / detection box side, as MEC-Net's inference (the mean of the training jitter range)."""
    vote: VoteConfig = field(default_factory=VoteConfig)
    """The RANSAC voting of each keypoint (MEC-Net's; PVNet's own uses the same 0.99 cosine and ~128 hypotheses)."""
    inlier_px: float = 5.0
    """A keypoint is a PnP inlier when its voted image is within this many image pixels of the pose's projection:
    a few times the voted keypoints' typical error on ~50 px parts."""
    min_keypoints: int = 6
    """Fewest valid keypoints, and fewest inliers, for a pose (RANSAC samples 6)."""
    ransac_iterations: int = 200
    """Most RANSAC samples per detection (the early stop usually ends it far sooner)."""
    batch: int = 16
    """Crops per network pass (the voting holds about 9 × 0.5 MB per crop)."""
    seed: int = 0
    """Seed of the voting and the RANSAC draws: the same view gives the same candidates."""

    def __post_init__(self):
        check_fields(self, box_scale="positive", inlier_px="positive", min_keypoints="count",
                     ransac_iterations="count", batch="count")
        if self.min_keypoints < 4:
            raise InputError(f"PVNetConfig.min_keypoints must be >= 4 (PnP), got {self.min_keypoints}")


class PVNet:
    """PVNet's single-view poses of a view's detections (``pvnet``, RGB only).

    ``weights``: a PVNet weights file (:func:`export_pvnet_weights`) or training checkpoint; ``None``: an
    InputError, none are shipped (:func:`load_pvnet_for`). ``model``: the part
    (:class:`~activepose.objects.ObjectModel`); the weights must be for it (same part name or model hash).
    ``device``: where the network and the voting run (:func:`~activepose.nn.device.resolve_device`).
    Views must carry their image (:attr:`ViewInput.image`, else the one the learned front end's measurement keeps);
    each detection's box (``measurement.boxes``) is cropped
    as MEC-Net's (:func:`~activepose.net.data.square_windows` at ``config.box_scale``), and its candidate's score is
    the share of keypoints kept by PnP times the detection's score.
    """

    name = "pvnet"
    needs_depth = False

    def __init__(self, weights: str | os.PathLike | None, model, config: PVNetConfig | None = None,
                 device: str | torch.device = "cpu"):
        net, self.keypoints_o, self.record = load_pvnet_for(weights, model)
        self.weights = Path(weights)
        self.device = resolve_device(device)
        self.network = net.to(self.device, memory_format=torch.channels_last)
        self.model = model
        self.config = config or PVNetConfig()
        self.bf16 = bf16_is_native(self.device)

    @classmethod
    def load(cls, weights: str | os.PathLike | None, model, config: PVNetConfig | None = None,
             device: str | torch.device = "cpu") -> PVNet:
        """The same as the constructor."""
        return cls(weights, model, config, device)

    def __repr__(self) -> str:
        return f"PVNet({str(self.weights)!r}, part={self.record.get('part')!r}, keypoints={len(self.keypoints_o)})"

    def keypoints(self, image: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Voted keypoints of the detections ``boxes (D, 4)`` xyxy of ``image (H, W, 3)`` uint8, in image pixels:
        ``uv (D, P, 2)``, ``cov (D, P, 2, 2)`` px² and ``valid (D, P)``."""
        b = real_array(boxes, "boxes")
        if b.ndim != 2 or b.shape[1] != 4:
            raise InputError(f"boxes must have shape (D, 4), got {b.shape}")
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise InputError(f"image must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
        P, S = len(self.keypoints_o), self.network.cfg.crop
        if len(b) == 0:
            return np.zeros((0, P, 2)), np.zeros((0, P, 2, 2)), np.zeros((0, P), bool)
        win = square_windows(b, self.config.box_scale)
        img_t = torch.from_numpy(np.array(image)).to(self.device).permute(2, 0, 1)[None].float() / 255.0
        gen = torch.Generator(device=self.device).manual_seed(self.config.seed)
        uv, cov, ok = [], [], []
        with torch.no_grad():
            for i in range(0, len(win), self.config.batch):
                x = to_input(crop_tensor(img_t, win[i:i + self.config.batch], S))
                with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16):
                    o = self.network(x.contiguous(memory_format=torch.channels_last))
                u, c, v = vote_keypoints(torch.sigmoid(o.mask.float()), o.field.float(), self.config.vote, gen)
                uv.append(u)
                cov.append(c)
                ok.append(v)
        a2 = (win[:, 2].astype(np.float64) / S) ** 2
        return (crop_to_image(np.concatenate(uv), win, S), np.concatenate(cov) * a2[:, None, None, None],
                np.concatenate(ok))

    def candidates(self, view: ViewInput, index: int) -> list[Candidate]:
        """One hypothesis per detection of ``view`` where PnP finds a pose (view index ``index``); InputError when
        the view carries no image."""
        if not isinstance(view, ViewInput):
            raise InputError(f"{self.name}: expected a ViewInput, got {type(view).__name__}")
        image = view.image
        if image is None:
            # The learned front end's FrameMeasurement keeps its image (to measure again on demand): the same pixels.
            image = getattr(view.measurement, "_image", None)
        if image is None:
            raise InputError(f"{self.name}: view {index} carries no image; PVNet runs its network on "
                             "ViewInput.image")
        K = check_K(view.K)
        m = view.measurement
        boxes = np.asarray(m.boxes, np.float64).reshape(-1, 4)
        scores = np.asarray(m.scores, np.float64).reshape(-1)
        uv, cov, ok = self.keypoints(image, boxes)
        cfg = self.config
        out = []
        for d in range(len(boxes)):
            T, inl = keypoint_pose(self.keypoints_o, uv[d], cov[d], ok[d], K, cfg.inlier_px, cfg.min_keypoints,
                                   cfg.ransac_iterations, rng=np.random.default_rng([cfg.seed, index, d]))
            if T is None or not math.isfinite(float(np.sum(T))):
                log.debug("%s: view %d detection %d: no pose (%d valid keypoints)", self.name, index, d, ok[d].sum())
                continue
            out.append(Candidate(index, d, T, float(inl.mean()) * float(scores[d])))
        return out
