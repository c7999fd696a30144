"""``RerunRecorder``: the pipeline's state, view by view, as a `rerun <https://rerun.io>`_ recording.

>>> rec = RerunRecorder("run.rrd")                        # or spawn=True: the live viewer  # doctest: +SKIP
>>> est = ActivePoseEstimator("zigzag", K, recorder=rec)  # doctest: +SKIP
>>> ...; rec.close()                                      # writes run.rrd; then `rerun run.rrd`  # doctest: +SKIP

Needs the ``viewer`` extra (``pip install activepose[viewer]``); rerun is imported when a recorder is made, so
``import activepose`` does without it. Everything is logged on the sequence timeline ``view``: the index of the
view last added (0 for the first). World frame, metres, z up. Entities:

- ``world/views/{k}``: view ``k``'s camera, a frustum (``Transform3D`` of ``T_w_c`` + ``Pinhole`` of ``K``);
  ``.../image`` the image (JPEG), ``.../image/boxes`` the detections (xyxy, score), ``.../image/masks`` their
  visible masks and ``.../image/edges`` their edge maps (segmentation images, class ``d + 1`` for detection
  ``d``), ``.../image/centres`` the centres measured.
- ``world/parts/{id}``: each estimated part's pose (``Transform3D`` of ``T_w_o``; ``entropy_6d``, ``support``,
  ``n_views``); ``.../points`` points of the model, ``.../sigma_t`` its translation's covariance ellipsoid
  (:attr:`RerunRecorder.SIGMAS` σ, about the part's origin). A part no longer estimated is cleared.
- ``world/candidates``: the candidate camera centres a policy scored, coloured by their score (the predicted
  entropy for NBV: yellow the lowest, i.e. the best), with their optical axes (``.../axes``) and ``index`` and
  ``score`` per candidate; ``world/next_view``: the frustum of the view chosen (``index``, ``score``).
- ``plots/entropy`` (summed ``h_6D``, nats), ``plots/parts``, ``plots/predicted_entropy`` (the score of the view
  chosen, at the step that adds it); ``log``: one line per view added and per choice.

The ``.rrd`` file is written to a temporary sibling and renamed onto ``path`` by :meth:`RerunRecorder.close` (or
at the end of a ``with`` block); a block that raises removes it, so ``path`` never holds a partial recording.
"""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path

import numpy as np

from activepose.errors import InputError

__all__ = ["RerunRecorder", "import_rerun"]

_LOG = logging.getLogger(__name__)

INSTALL = "pip install activepose[viewer]"

# viridis at five stops: the colour of a candidate's score, 0 (the lowest) → 1 (the highest)
_VIRIDIS = np.array([[253, 231, 37], [94, 201, 98], [33, 145, 140], [59, 82, 139], [68, 1, 84]], float)


def import_rerun():
    """The ``rerun`` module; :class:`~activepose.InputError` saying how to install it where it is missing."""
    try:
        import rerun
    except ImportError as e:
        raise InputError(f"the rerun viewer is not installed ({e}): {INSTALL}") from None
    return rerun


def _colours(scores: np.ndarray) -> np.ndarray:
    """``(N, 3)`` uint8 colours of finite ``scores (N,)``: the lowest yellow, the highest purple."""
    lo, hi = (float(scores.min()), float(scores.max())) if len(scores) else (0.0, 0.0)
    x = (scores - lo) / (hi - lo) if hi > lo else np.zeros(len(scores))
    stops = np.linspace(0.0, 1.0, len(_VIRIDIS))
    return np.stack([np.interp(x, stops, _VIRIDIS[:, c]) for c in range(3)], axis=-1).astype(np.uint8)


def _axis_angle(R: np.ndarray) -> tuple[np.ndarray, float]:
    from activepose.geometry import so3

    w = so3.log(R)
    th = float(np.linalg.norm(w))
    return (np.array([0.0, 0.0, 1.0]) if th < 1e-12 else w / th), th


class RerunRecorder:
    """A rerun recording of the pipeline: views, detections, estimates, candidates and the views chosen.

    Give it to :class:`~activepose.pipeline.ActivePoseEstimator` (``recorder=``) or to
    :class:`~activepose.nbv.ActiveSession`, which call :meth:`log_view`, :meth:`log_estimates` and
    :meth:`log_candidates`; or call them yourself."""

    SIGMAS = 3.0
    """Half-axes of the translation ellipsoids, in standard deviations."""
    IMAGE_PLANE_M = 0.05
    """Depth (m) at which a camera's frustum ends and its image is drawn in 3D."""
    MODEL_POINTS = 400
    """Model points drawn per part (at most)."""
    FLUSH_S = 30.0
    """How long :meth:`close` waits for the viewer to take what was logged."""

    def __init__(self, path=None, spawn: bool = False, application_id: str = "activepose",
                 recording_id: str | None = None, what: str = "recording"):
        """``path``: the ``.rrd`` file to write (``None``: none); ``spawn``: start the rerun viewer and stream to
        it live (with ``path``: both); ``what``: how messages name ``path`` (e.g. ``"--rerun"``).
        :class:`~activepose.InputError` where rerun is missing, ``path`` is a folder or cannot be written, or
        neither ``path`` nor ``spawn`` is given."""
        from activepose.io import atomic_path, check_writable

        rr = import_rerun()
        if path is None and not spawn:
            raise InputError("RerunRecorder: give a path to save to, spawn=True, or both")
        self.path = None if path is None else Path(path)
        """The recording's file, written by :meth:`close` (``None``: streamed to the viewer only)."""
        self._atomic = None  # the atomic_path context of the temporary file, entered here, left by close()
        self._tmp = None
        if self.path is not None:
            if self.path.is_dir():
                raise InputError(f"{what} {self.path}: is a folder; give a file path (e.g. run.rrd)")
            try:
                check_writable(self.path, f"{what} {self.path}")
                self._atomic = atomic_path(self.path, suffix=".rrd.tmp")
                self._tmp = self._atomic.__enter__()
            except OSError as e:
                self._atomic = None
                raise InputError(str(e) if str(self.path) in str(e) else f"{what} {self.path}: {e}") from None
        self._rr = rr
        self._closed = False
        self.rec = rr.RecordingStream(application_id, recording_id=recording_id)
        """The rerun ``RecordingStream`` (log more to it as you like)."""
        try:
            if spawn:
                self.rec.spawn(connect=self._tmp is None)
            if spawn and self._tmp is not None:
                self.rec.set_sinks(rr.GrpcSink(), rr.FileSink(str(self._tmp)))
            elif self._tmp is not None:
                self.rec.save(self._tmp)
        except BaseException:
            self._abort()
            raise
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._parts: set[int] = set()

    # -- lifetime ------------------------------------------------------------------

    def __enter__(self) -> RerunRecorder:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self._abort()

    def close(self) -> Path | None:
        """Flush the recording and move it onto :attr:`path` (which it returns); idempotent."""
        if self._closed:
            return self.path
        self._closed = True
        try:
            self.rec.flush(timeout_sec=self.FLUSH_S)
        except RuntimeError as e:  # a viewer closed or gone: the file still gets everything
            _LOG.warning("rerun viewer: %s", e)
        self.rec.disconnect()  # closes the file
        if self._atomic is not None:
            self._atomic.__exit__(None, None, None)  # renames the temporary onto path
            _LOG.debug("wrote %s (view it with: rerun %s)", self.path, self.path)
        return self.path

    def _abort(self) -> None:
        """Stop recording and remove the temporary file: nothing is left under :attr:`path`."""
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(Exception):
            self.rec.disconnect()
        if self._atomic is not None:  # an exception through atomic_path removes its temporary
            err = RuntimeError("recording aborted")
            self._atomic.__exit__(RuntimeError, err, None)

    def _time(self, k: int) -> None:
        self.rec.set_time("view", sequence=int(k))

    # -- what is logged ------------------------------------------------------------

    def _camera(self, T_w_c: np.ndarray, K: np.ndarray, size: tuple[int, int] | None, **style) -> list:
        """The frustum of a camera at ``T_w_c`` with intrinsics ``K`` and image ``size (H, W)`` (default: twice
        the principal point): its ``Transform3D`` and ``Pinhole``."""
        rr = self._rr
        K = np.asarray(K, float)
        H, W = size if size is not None else (2.0 * K[1, 2] + 1.0, 2.0 * K[0, 2] + 1.0)
        T = np.asarray(T_w_c, float)
        return [rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]),
                rr.Pinhole(image_from_camera=K, resolution=[W, H], camera_xyz=rr.ViewCoordinates.RDF,
                           image_plane_distance=self.IMAGE_PLANE_M, **style)]

    def log_view(self, k: int, T_w_c: np.ndarray, K: np.ndarray, image: np.ndarray | None = None, frame=None,
                 measurements=None, label: str | None = None) -> None:
        """View ``k`` (its order, from 0) from a camera at ``T_w_c (4, 4)`` with intrinsics ``K (3, 3)``:
        the frustum, ``image (H, W[, 3])`` uint8 (default: the image ``frame`` measured, undistorted), and what
        the front end found, ``frame`` (a :class:`~activepose.pipeline.FrameMeasurement`: boxes, masks, edge
        maps, centres) or only the centres of ``measurements`` (:class:`~activepose.estimate.Measurements`);
        ``label``: a name for the view (e.g. the candidate's index)."""
        rr = self._rr
        self._time(k)
        path = f"world/views/{int(k)}"
        if frame is not None:
            # the image the front end measured (undistorted where the view has a lens distortion): what its boxes,
            # masks and edge maps are drawn on
            measured = getattr(frame, "_image", None)
            image = image if measured is None else measured
            measurements = frame.measurements if measurements is None else measurements
        size = None if image is None else image.shape[:2]
        if size is None and frame is not None:
            size = tuple(frame.image_size)
        self.rec.log(path, *self._camera(T_w_c, K, size), *([] if label is None else [rr.AnyValues(label=str(label))]))
        if image is not None:
            img = rr.Image(np.ascontiguousarray(image))
            with contextlib.suppress(Exception):  # JPEG keeps the file small; raw where it cannot encode
                img = img.compress(jpeg_quality=90)
            self.rec.log(f"{path}/image", img)
        if frame is not None and size is not None:
            D = len(frame)
            ids = np.arange(1, D + 1)
            self.rec.log(f"{path}/image/boxes", rr.Boxes2D(array=np.asarray(frame.boxes, float).reshape(-1, 4),
                                                          array_format=rr.Box2DFormat.XYXY, class_ids=ids,
                                                          labels=[f"{d} ({s:.2f})" for d, s in
                                                                  enumerate(np.asarray(frame.scores))]))
            masks = np.zeros(size, np.uint16)
            edges = np.zeros(size, np.uint16)
            for d in range(D):
                m = frame.mask_map(d)
                if m is not None:
                    masks[m > 0.5] = d + 1
                edges[frame.edge_map(d) > 0.5] = d + 1
            self.rec.log(f"{path}/image/masks", rr.SegmentationImage(masks, opacity=0.35, draw_order=1.0))
            self.rec.log(f"{path}/image/edges", rr.SegmentationImage(edges, opacity=0.9, draw_order=2.0))
        if measurements is not None:
            u = np.asarray(measurements.u, float).reshape(-1, 2)
            self.rec.log(f"{path}/image/centres", rr.Points2D(u, class_ids=np.arange(1, len(u) + 1), radii=2.0))
        what = "" if label is None else f" ({label})"
        n = "no" if measurements is None else len(measurements.u)
        self.rec.log("log", rr.TextLog(f"view {k}{what} added: {n} detections"))

    def log_estimates(self, k: int, objects, model=None, entropy: float | None = None) -> None:
        """The parts estimated after view ``k``: ``objects``, each with ``id``, ``T_w_o (4, 4)``, ``cov_t (3, 3)``
        and ``entropy_6d`` (:class:`~activepose.estimate.ObjectEstimate` or
        :class:`~activepose.pipeline.PartPose`); ``model``: the part, whose points are drawn on each;
        ``entropy``: the scene's (default: the summed ``entropy_6d``). Parts logged before and missing now are
        cleared."""
        rr = self._rr
        self._time(k)
        pts = None
        if model is not None:
            P = np.asarray(model.points, float).reshape(-1, 3)
            pts = P[:: max(1, int(np.ceil(len(P) / self.MODEL_POINTS)))]
        now = set()
        for o in objects:
            i = int(o.id)
            now.add(i)
            path = f"world/parts/{i}"
            T = np.asarray(o.T_w_o, float)
            self.rec.log(path, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]),
                         rr.AnyValues(entropy_6d=float(o.entropy_6d), support=float(getattr(o, "support", np.nan)),
                                      n_views=int(getattr(o, "n_views", 0))))
            if pts is not None and i not in self._parts:
                self.rec.log(f"{path}/points", rr.Points3D(pts, class_ids=np.full(len(pts), i), radii=0.0008))
            # the translation's covariance is a world-frame one: its axes in the part's frame
            lam, V = np.linalg.eigh(0.5 * (o.cov_t + np.swapaxes(o.cov_t, -1, -2)))
            V = V * np.sign(np.linalg.det(V))
            axis, angle = _axis_angle(T[:3, :3].T @ V)
            sigma_mm = 1000.0 * np.sqrt(max(float(lam[-1]), 0.0))
            self.rec.log(f"{path}/sigma_t", rr.Ellipsoids3D(
                half_sizes=[self.SIGMAS * np.sqrt(np.maximum(lam, 0.0))], centers=[[0.0, 0.0, 0.0]],
                rotation_axis_angles=[rr.RotationAxisAngle(axis=axis, radians=angle)], class_ids=[i],
                labels=[f"{i}: σt {sigma_mm:.1f} mm"]))
        for i in sorted(self._parts - now):
            for sub in ("", "/points", "/sigma_t"):  # each entity it logged (rerun deprecates recursive clears)
                self.rec.log(f"world/parts/{i}{sub}", rr.Clear(recursive=False))
        self._parts = now
        h = float(np.nansum([o.entropy_6d for o in objects])) if entropy is None else float(entropy)
        self.rec.log("plots/entropy", rr.Scalars([h]))
        self.rec.log("plots/parts", rr.Scalars([float(len(now))]))

    def log_candidates(self, k: int, candidates: np.ndarray, scores: np.ndarray, chosen: int | None = None,
                       K: np.ndarray | None = None, reason: str = "") -> None:
        """A choice after view ``k``: ``candidates (N, 4, 4)`` camera poses ``T_w_c``, the policy's ``scores (N,)``
        (predicted entropy for NBV, lower better; NaN where not scored: those are not drawn), the index ``chosen``
        (``None``: none) and ``K`` (``(3, 3)`` or ``(N, 3, 3)``: the chosen view's frustum)."""
        rr = self._rr
        self._time(k)
        C = np.asarray(candidates, float).reshape(-1, 4, 4)
        s = np.asarray(scores, float).reshape(-1)
        idx = np.flatnonzero(np.isfinite(s))
        col = _colours(s[idx])
        labels = [f"{i}: {v:.1f}" for i, v in zip(idx, s[idx], strict=True)]
        self.rec.log("world/candidates", rr.Points3D(C[idx, :3, 3], colors=col, radii=0.006, labels=labels),
                     rr.AnyValues(index=idx.astype(np.int64), score=s[idx]))
        self.rec.log("world/candidates/axes", rr.Arrows3D(origins=C[idx, :3, 3], vectors=0.04 * C[idx, :3, 2],
                                                          colors=col))
        if chosen is None:
            self.rec.log("world/next_view", rr.Clear(recursive=True))
            self.rec.log("log", rr.TextLog(f"after view {k}: no view chosen ({reason})"))
            return
        c = int(chosen)
        score = float(s[c]) if c < len(s) else float("nan")
        if K is not None:
            Kc = np.asarray(K, float)
            camera = self._camera(C[c], Kc[c] if Kc.ndim == 3 else Kc, None, color=[255, 64, 0], line_width=0.004)
        else:
            camera = [rr.Transform3D(translation=C[c, :3, 3], mat3x3=C[c, :3, :3])]
        self.rec.log("world/next_view", *camera, rr.AnyValues(index=c, score=score))
        self.rec.log("log", rr.TextLog(f"after view {k}: candidate {c} chosen of {len(idx)} scored ({reason})"))
        if np.isfinite(score):  # beside the entropy reached once it is added
            self._time(k + 1)
            self.rec.log("plots/predicted_entropy", rr.Scalars([score]))
