"""The optional YOLOv8 extra: dataset export (always), the detector itself only where ultralytics is installed."""

import importlib.util

import numpy as np
import pytest

from activepose.data.bop import list_scenes, load_scene
from activepose.detect.yolo import YoloDetector, export_yolo_dataset

HAVE_ULTRALYTICS = importlib.util.find_spec("ultralytics") is not None


def test_export_writes_normalised_labels_of_visible_instances(tiny_dataset, tmp_path):
    yaml = export_yolo_dataset(tiny_dataset, tmp_path / "yolo", val_share=0.34)
    text = yaml.read_text()
    assert "train: images/train" in text and "val: images/val" in text and "0: part" in text
    train = sorted((tmp_path / "yolo" / "labels" / "train").glob("*.txt"))
    val = sorted((tmp_path / "yolo" / "labels" / "val").glob("*.txt"))
    assert len(train) == 4 and len(val) == 2  # 3 scenes × 2 views, the last scene held out
    for lab in train + val:
        img = tmp_path / "yolo" / "images" / lab.parent.name / (lab.stem + ".jpg")
        assert img.exists()
    sc = load_scene(list_scenes(tiny_dataset)[0])
    H, W = sc.rgb(0).shape[:2]
    rows = np.loadtxt(train[0], ndmin=2)
    want = [g for g in sc.gt[0] if g["visib_fract"] >= 0.3 and g["bbox_visib"][2] > 1 and g["bbox_visib"][3] > 1]
    assert len(rows) == len(want)
    x, y, w, h = want[0]["bbox_visib"]
    np.testing.assert_allclose(rows[0, 1:], [(x + w / 2) / W, (y + h / 2) / H, w / W, h / H], atol=1e-5)
    assert np.all((rows[:, 1:] > 0) & (rows[:, 1:] <= 1)) and np.all(rows[:, 0] == 0)


def test_export_of_an_empty_folder_is_a_clear_error(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no scenes"):
        export_yolo_dataset(tmp_path / "empty", tmp_path / "out")


@pytest.mark.skipif(HAVE_ULTRALYTICS, reason="ultralytics is installed")
def test_without_the_extra_the_error_says_how_to_install_it(tmp_path):
    with pytest.raises(ImportError, match=r"\.\[yolo\]"):
        YoloDetector(tmp_path / "best.pt")


@pytest.mark.skipif(not HAVE_ULTRALYTICS, reason="optional extra activepose[yolo] (ultralytics) not installed")
def test_yolo_trains_and_detects_behind_the_protocol(tiny_dataset, tmp_path):
    from activepose.detect import Detector
    from activepose.detect.yolo import train_yolo

    yaml = export_yolo_dataset(tiny_dataset, tmp_path / "yolo")
    best = train_yolo(yaml, tmp_path / "run", epochs=1, imgsz=160, batch=4)
    det = YoloDetector(best, imgsz=160, threshold=0.0)
    assert isinstance(det, Detector)
    boxes, scores = det.detect(load_scene(list_scenes(tiny_dataset)[0]).rgb(0))
    assert boxes.shape[1] == 4 and len(boxes) == len(scores) and np.all(np.diff(scores) <= 0)
