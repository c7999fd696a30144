"""YOLOv8 (the paper's detector) through ``ultralytics``, behind the :class:`~activepose.detect.Detector`
protocol. An optional extra: ``pip install -e ".[yolo]"``.

Why optional: ``ultralytics`` needs ``torchvision``, whose operators need the CUDA build of torch
(≈ 6 GB, not the CPU build this project pins), it is AGPL-3.0, and it trains at ≈ 8 img/s at 320² on
a 2-core CPU (the built-in centre-heatmap detector: ≈ 60). Offline use needs ``YOLO_OFFLINE=1``,
``amp=False`` (the AMP check downloads weights) and ``workers=0``; models are built from the
``yolov8n.yaml`` architecture, never from hub weights.

- :func:`export_yolo_dataset` writes a BOP-layout dataset of ``activepose synth`` as a YOLO dataset
  (``images/{train,val}``, ``labels/{train,val}`` with one ``0 cx cy w h`` line per instance visible
  enough, normalised; ``data.yaml``). Needs no ``ultralytics``.
- :func:`train_yolo` trains from scratch on it.
- :class:`YoloDetector` runs a trained model: ``detect(image) -> boxes, scores``; use it as
  ``FramePredictor.load(weights, detector=YoloDetector("best.pt"))``.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from .protocol import check_image

__all__ = ["export_yolo_dataset", "train_yolo", "YoloDetector", "require_ultralytics"]

log = logging.getLogger(__name__)


def require_ultralytics():
    """The ``ultralytics`` module, or an ImportError saying how to get it."""
    os.environ.setdefault("YOLO_OFFLINE", "1")  # no hub or font downloads at run time
    try:
        import ultralytics
    except ImportError as e:
        raise ImportError("YOLOv8 needs the optional extra: pip install -e '.[yolo]' (ultralytics, which pulls "
                          "torchvision and the CUDA build of torch); the built-in detector needs neither") from e
    return ultralytics


def export_yolo_dataset(dataset, out, val_share: float = 0.1, min_visib: float = 0.3) -> Path:
    """Write ``out/`` (images linked, labels, ``data.yaml``) from a BOP-layout ``dataset``; returns the yaml path.

    The split is by scene, the last ``val_share`` held out, as :func:`activepose.net.train.split_scenes`.
    Boxes are ``bbox_visib`` of instances with ``visib_fract >= min_visib``.
    """
    from activepose.data.bop import list_scenes, load_scene
    from activepose.io import atomic_write_text

    dataset, out = Path(dataset), Path(out)
    scenes = list_scenes(dataset)
    if not scenes:
        raise FileNotFoundError(f"{dataset}: no scenes to export")
    n_val = max(1, int(round(len(scenes) * val_share))) if len(scenes) > 1 else 0
    counts = {"train": 0, "val": 0}
    for k, path in enumerate(scenes):
        split = "val" if k >= len(scenes) - n_val else "train"
        (out / "images" / split).mkdir(parents=True, exist_ok=True)
        (out / "labels" / split).mkdir(parents=True, exist_ok=True)
        sc = load_scene(path)
        for i, im_id in enumerate(sc.im_ids):
            src = next((sc.path / "rgb" / f"{im_id:06d}.{e}" for e in ("jpg", "png")
                        if (sc.path / "rgb" / f"{im_id:06d}.{e}").exists()), None)
            if src is None:
                raise FileNotFoundError(f"{sc.path / 'rgb'}: no image {im_id:06d}")
            H, W = sc.rgb(i).shape[:2]
            stem = f"{path.name}_{im_id:06d}"
            dst = out / "images" / split / f"{stem}{src.suffix}"
            if not dst.exists():
                os.symlink(src.resolve(), dst)
            lines = []
            for g in sc.gt[i]:
                b = g.get("bbox_visib")
                if g["visib_fract"] < min_visib or not b or b[2] <= 1 or b[3] <= 1:
                    continue
                x, y, w, h = (float(v) for v in b)
                lines.append(f"0 {(x + w / 2) / W:.6f} {(y + h / 2) / H:.6f} {w / W:.6f} {h / H:.6f}")
            atomic_write_text(out / "labels" / split / f"{stem}.txt", "\n".join(lines) + ("\n" if lines else ""))
            counts[split] += 1
    yaml = out / "data.yaml"
    atomic_write_text(yaml, f"path: {out.resolve()}\ntrain: images/train\nval: images/val\nnames:\n  0: part\n")
    log.info("YOLO dataset %s: %d train and %d val images", out, counts["train"], counts["val"])
    return yaml


def train_yolo(data_yaml, out, epochs: int = 30, imgsz: int = 320, batch: int = 16, device: str = "cpu",
               arch: str = "yolov8n.yaml") -> Path:
    """Train YOLOv8 from scratch (``arch``: an architecture yaml, no pretrained weights); returns ``best.pt``."""
    require_ultralytics()
    from ultralytics import YOLO

    out = Path(out)
    model = YOLO(arch)
    model.train(data=str(data_yaml), epochs=epochs, imgsz=imgsz, batch=batch, device=device, workers=0, amp=False,
                pretrained=False, project=str(out.parent), name=out.name, exist_ok=True, plots=False, verbose=False)
    best = out / "weights" / "best.pt"
    if not best.exists():
        raise FileNotFoundError(f"{best}: training ended without a best checkpoint")
    return best


class YoloDetector:
    """A trained YOLOv8 model as a :class:`~activepose.detect.Detector`."""

    def __init__(self, weights, imgsz: int = 320, threshold: float = 0.25, device: str = "cpu"):
        require_ultralytics()
        from ultralytics import YOLO

        if not Path(weights).exists():
            raise FileNotFoundError(f"{weights}: no YOLO weights file")
        self.model = YOLO(str(weights))
        self.imgsz = int(imgsz)
        self.threshold = float(threshold)
        self.device = device

    def detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        image = check_image(image)
        # ultralytics reads numpy images as OpenCV does: BGR.
        res = self.model.predict(np.ascontiguousarray(image[..., ::-1]), imgsz=self.imgsz, conf=self.threshold,
                                 device=self.device, verbose=False)[0]
        boxes = res.boxes.xyxy.cpu().numpy().astype(np.float64).reshape(-1, 4)
        scores = res.boxes.conf.cpu().numpy().astype(np.float64).reshape(-1)
        order = np.argsort(-scores, kind="stable")
        return boxes[order], scores[order]
