"""Reader for the real ROBI dataset (Yang et al. 2021, reflective parts in bins) as a :class:`BopScene`.

Layout (millimetres in files, metres and radians in memory)::

    ROOT/cam/Ensenso_LEFT.yml, RealSense_RGB.yml, *_DEPTH.yml   intrinsics (or ROOT/<Object>/cam/)
    ROOT/<Object>/Scene_k/GT_world2obj.json       {"Object_i": [16 floats]}: T_w_o, 4×4 row-major, mm
    ROOT/<Object>/Scene_k/<Sensor>/list.txt       view names, one a line (``view_0`` or ``LEFT_view_0``)
    ROOT/<Object>/Scene_k/<Sensor>/Stereo/LEFT_view_N.bmp  Ensenso, 1280×1024 monochrome
    ROOT/<Object>/Scene_k/<Sensor>/Stereo/LEFT_view_N.json {"cam_pose": [16 floats]}: T_w_c, mm
    ROOT/<Object>/Scene_k/<Sensor>/Color/RGB_view_N.bmp    RealSense, 1280×720 colour (+ RGB_view_N.json)
    ROOT/<Object>/Scene_k/<Sensor>/Depth/DEPTH_view_N.png  uint16 depth, ``depth_unit`` mm per unit

The ``<Sensor>/`` level (``Ensenso/`` or ``RealSense/``) may also be left out (``Scene_k/list.txt``,
``Scene_k/Stereo/...``): the reader looks in ``Scene_k/<Sensor>/`` first, then in ``Scene_k/``.

Per-view JSON: ``cam_pose`` is the camera pose in the world (``T_w_c``). The files may also carry
lines like ``{"object_k_visibility": v}`` (visible fraction of instance ``Object_k`` in that view),
so a file need not be one valid JSON document: it is parsed as JSON when it is one, otherwise
tolerantly (the ``cam_pose`` array and every ``object_k_visibility`` value, wherever they are).

Visibility defaults: a view file with no visibility entry at all gives 1.0 ("not given", every
instance assumed visible; :attr:`RobiScene.visib_given` is False for that view); when a file lists
some instances, an instance it does not list gets 0.0.

Intrinsics ``*.yml``: either the ROBI toolkit's plain keys (``fx, fy, cx, cy, width, height``) or an
OpenCV FileStorage ``!!opencv-matrix`` (3×3 camera matrix, ``data: [...]`` possibly over several
lines); parsed without OpenCV. Without a file the documented values in :data:`SENSORS` are used
and a warning is logged. Lens distortion, when the file gives it (a 1×4/1×5 or 4×1/5×1 matrix named
``distortion_coefficients``, ``dist_coeffs`` or ``D``, OpenCV's order), is :attr:`RobiScene.dist`; the
pipeline undistorts each image with it.

Frames: ``T_a_b`` maps points of frame ``b`` into frame ``a``; ``T_c_o = inv(T_w_c) · T_w_o``.
ROBI gives no masks; every instance of the scene's single part is listed in every view with
``obj_id`` 1.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from activepose.errors import InputError

from ..geometry import se3, so3
from ..geometry.distortion import check_dist
from .bop import BopScene

__all__ = [
    "SENSORS",
    "RobiSensor",
    "RobiScene",
    "robi_objects",
    "list_robi_scenes",
    "load_robi_scene",
    "read_robi_gt",
    "read_robi_view",
    "read_robi_intrinsics",
    "read_robi_camera",
]

log = logging.getLogger(__name__)

POSE_ATOL = 1e-4
"""Tolerance on the rotation blocks of file poses (printed with few digits); they are then orthonormalised."""


@dataclass(frozen=True)
class RobiSensor:
    """One ROBI camera: folders, file prefix, image size (pixels) and documented intrinsics (pixels)."""

    name: str
    folder: str
    """Image folder inside the sensor folder (``Stereo`` or ``Color``)."""
    prefix: str
    """Image file prefix: ``<prefix>_view_N.bmp`` and ``<prefix>_view_N.json``."""
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    depth_unit: float = 0.03125
    """mm per unit of the ``Depth/DEPTH_view_N.png`` images (ROBI toolkit's ``*_DEPTH.yml``)."""
    depth_registered: bool = True
    """Whether the depth images share this camera's intrinsics and pose (Ensenso left camera)."""

    @property
    def K(self) -> np.ndarray:
        """(3, 3) documented intrinsics."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def cam_file(self) -> str:
        """Name of the intrinsics file, e.g. ``Ensenso_LEFT.yml``."""
        return f"{self.name}_{self.prefix}.yml"


SENSORS: dict[str, RobiSensor] = {
    "Ensenso": RobiSensor("Ensenso", "Stereo", "LEFT", 1280, 1024, 1083.097046, 1083.097046, 379.326874, 509.437195),
    "RealSense": RobiSensor("RealSense", "Color", "RGB", 1280, 720, 923.844666, 923.844666, 644.324097, 361.015259,
                            depth_registered=False),
}
"""ROBI cameras by name: Ensenso (monochrome left stereo image) and RealSense (colour image)."""


@dataclass
class RobiScene(BopScene):
    """A ROBI scene in memory, metres (see :class:`BopScene`). ``im_ids`` are the view numbers N."""

    sensor: str = "Ensenso"
    image_paths: list[Path] = field(default_factory=list)
    """(V,) image file per view (``.../Stereo/LEFT_view_N.bmp``)."""
    visib_given: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    """(V,) bool: whether the view file gave visibilities (else every ``visib_fract`` is 1.0, "not given")."""

    def rgb(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 image of view index ``i`` (monochrome Ensenso images repeated to 3 channels)."""
        p = self.image_paths[i]
        try:
            img = Image.open(p)
        except FileNotFoundError:
            raise FileNotFoundError(f"{p}: image of view {self.im_ids[i]} missing") from None
        if img.mode not in ("L", "RGB"):
            if img.mode.startswith(("I", "F")):
                raise InputError(f"{p}: unsupported image mode {img.mode!r} (expected 8-bit grey or RGB)")
            img = img.convert("RGB")
        a = np.asarray(img, np.uint8)
        return np.repeat(a[..., None], 3, axis=2) if a.ndim == 2 else a[..., :3]

    def depth(self, i: int) -> np.ndarray:
        """(H, W) float32 metric depth (m) of view index ``i``, 0 where unknown (``Depth/DEPTH_view_N.png``).

        Only for the Ensenso, whose depth maps are in the left camera; RealSense depth is not registered
        to the colour camera and raises ``NotImplementedError``.
        """
        sensor = SENSORS[self.sensor]
        if not sensor.depth_registered:
            raise NotImplementedError(f"{self.path}: {self.sensor} depth is not registered to the "
                                      f"{sensor.prefix} camera; depth() is only available for Ensenso")
        img_path = self.image_paths[i]
        p = img_path.parent.parent / "Depth" / f"DEPTH_view_{self.im_ids[i]}.png"
        if not p.exists():
            raise FileNotFoundError(f"{p}: no depth image for view {self.im_ids[i]}")
        d = np.asarray(Image.open(p))
        if d.ndim != 2:
            raise InputError(f"{p}: depth image must be single-channel, got shape {d.shape}")
        return d.astype(np.float32) * np.float32(self.depth_scale[i] / 1000.0)

    def _no_masks(self, *_args) -> np.ndarray:
        raise NotImplementedError(f"{self.path}: ROBI gives no instance masks or edge maps")

    mask_visib = mask = edge = _no_masks


def _natural_key(p: Path) -> tuple:
    m = re.search(r"(\d+)$", p.name)
    return (int(m.group(1)) if m else math.inf, p.name)


def robi_objects(root: str | os.PathLike) -> list[str]:
    """Names of the object folders of a ROBI root (those holding ``Scene_k`` folders), sorted."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: ROBI root folder does not exist")
    return sorted(p.name for p in root.iterdir()
                  if p.is_dir() and any(_is_scene_dir(q) for q in p.iterdir()))


def _is_scene_dir(p: Path) -> bool:
    return p.is_dir() and re.fullmatch(r"scene_?\d+", p.name, re.IGNORECASE) is not None


def list_robi_scenes(root: str | os.PathLike, object: str) -> list[Path]:
    """``ROOT/<object>/Scene_k`` folders, sorted by ``k``."""
    obj_dir = Path(root) / object
    if not obj_dir.is_dir():
        avail = robi_objects(root) if Path(root).is_dir() else []
        raise FileNotFoundError(f"{obj_dir}: object folder does not exist (objects: {avail})")
    return sorted((p for p in obj_dir.iterdir() if _is_scene_dir(p)), key=_natural_key)


def _sensor(name: str) -> RobiSensor:
    for k, s in SENSORS.items():
        if k.lower() == str(name).lower():
            return s
    raise InputError(f"unknown ROBI sensor {name!r}; known sensors: {list(SENSORS)}")


def _pose16(values, where: str, atol: float) -> np.ndarray:
    """4×4 row-major mm pose from 16 floats (or a 4×4 nested list), checked rigid, returned in metres."""
    try:
        a = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{where}: expected 16 floats (4×4 row-major pose, mm), got {values!r:.80}") from None
    if a.size != 16:
        raise InputError(f"{where}: expected 16 floats (4×4 row-major pose, mm), got {a.size}")
    T = a.reshape(4, 4).copy()
    se3.check_T(T, name=where, atol=atol)
    T[:3, :3] = so3.project_to_so3(T[:3, :3])  # file values have few digits
    T[:3, 3] /= 1000.0
    return T


def read_robi_gt(path: str | os.PathLike, atol: float = POSE_ATOL) -> tuple[list[int], np.ndarray]:
    """``GT_world2obj.json`` → instance numbers ``i`` of ``Object_i`` (sorted) and ``T_w_o (N, 4, 4)``, metres."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: missing (ground-truth object poses of a ROBI scene)") from None
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(doc, dict) or not doc:
        raise InputError(f"{path}: expected a non-empty object {{\"Object_i\": [16 floats]}}")
    items = []
    for key, val in doc.items():
        m = re.fullmatch(r"\s*object_?(\d+)\s*", str(key), re.IGNORECASE)
        if m is None:
            raise InputError(f"{path}: key {key!r} is not of the form 'Object_i'")
        items.append((int(m.group(1)), key, val))
    items.sort()
    ids = [i for i, _, _ in items]
    if len(set(ids)) != len(ids):
        raise InputError(f"{path}: duplicate instance numbers in {[k for _, k, _ in items]}")
    T_w_o = np.array([_pose16(v, f"{path}: {k}", atol) for _, k, v in items]).reshape(-1, 4, 4)
    return ids, T_w_o


_CAM_POSE = re.compile(r'"?cam_pose"?\s*:\s*\[((?:[^\[\]]|\[[^\[\]]*\])*)\]', re.IGNORECASE)  # flat or 4×4
_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|[-+]?(?:nan|inf(?:inity)?)|null"
_VISIB = re.compile(r'"?object_?(\d+)_visibility"?\s*:\s*(' + _NUM + r")", re.IGNORECASE)


def _visib_value(raw, where: str) -> float:
    try:
        v = float("nan" if raw is None or str(raw).lower() == "null" else raw)
    except (TypeError, ValueError):
        raise InputError(f"{where}: visibility {raw!r} is not a number") from None
    if not math.isfinite(v) or not -1e-6 <= v <= 1.0 + 1e-6:
        raise InputError(f"{where}: visibility {raw!r} is not a fraction in [0, 1]")
    return min(max(v, 0.0), 1.0)


def read_robi_view(path: str | os.PathLike, atol: float = POSE_ATOL) -> tuple[np.ndarray, dict[int, float]]:
    """Per-view JSON → ``T_w_c (4, 4)`` metres and ``{k: visible fraction}`` from ``object_k_visibility``.

    Accepts one JSON document or a file of several JSON lines (or fragments); see the module docstring.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: missing (per-view camera pose of a ROBI image)") from None
    pose, visib = None, {}
    try:
        doc = json.loads(text)
    except json.JSONDecodeError:
        doc = None
    docs = doc if isinstance(doc, list) else [doc] if isinstance(doc, dict) else None
    if docs is not None and all(isinstance(d, dict) for d in docs):
        for d in docs:
            for key, val in d.items():
                m = re.fullmatch(r"object_?(\d+)_visibility", str(key), re.IGNORECASE)
                if str(key).lower() == "cam_pose":
                    pose = val
                elif m:
                    visib[int(m.group(1))] = _visib_value(val, f"{path}: {key}")
    else:  # not one JSON document: tolerant scan of the text
        m = _CAM_POSE.search(text)
        if m:
            try:
                pose = [float(x) for x in re.sub(r"[\[\],]", " ", m.group(1)).split()]
            except ValueError:
                raise InputError(f"{path}: cam_pose: expected 16 floats, got [{m.group(1).strip():.80}]") from None
        for m in _VISIB.finditer(text):
            visib[int(m.group(1))] = _visib_value(m.group(2), f"{path}: object_{m.group(1)}_visibility")
    if pose is None:
        raise InputError(f"{path}: no 'cam_pose' entry (camera pose in world, 16 floats, mm)")
    return _pose16(pose, f"{path}: cam_pose", atol), visib


_OCV_MATRIX = re.compile(r"^[ \t]*([\w\-]+)[ \t]*:[ \t]*!!opencv-matrix(.*?)data[ \t]*:[ \t]*\[([^\]]*)\]",
                         re.MULTILINE | re.DOTALL)


def _yml_scalar(text: str, key: str) -> float | None:
    m = re.search(rf"^[ \t]*{key}[ \t]*:[ \t]*({_NUM})[ \t]*$", text, re.MULTILINE | re.IGNORECASE)
    return float(m.group(1)) if m else None


def read_robi_intrinsics(path: str | os.PathLike) -> tuple[np.ndarray, tuple[int, int] | None]:
    """Camera ``*.yml`` → ``K (3, 3)`` (pixels) and the image size ``(width, height)`` when the file gives it.

    Reads an OpenCV ``!!opencv-matrix`` 3×3 (a block named like ``camera_matrix``/``K`` is preferred
    when there are several) or plain ``fx, fy, cx, cy`` keys. The lens distortion too:
    :func:`read_robi_camera`.
    """
    path = Path(path)
    return _intrinsics(_read_cam(path), path)


def read_robi_camera(path: str | os.PathLike) -> tuple[np.ndarray, tuple[int, int] | None, np.ndarray | None]:
    """Camera ``*.yml`` → ``(K (3, 3), size (width, height) or None, dist (5,) or None)``: as
    :func:`read_robi_intrinsics`, with the lens distortion of an ``!!opencv-matrix`` named
    ``distortion_coefficients``, ``dist_coeffs`` or ``D`` (1×4, 1×5, 4×1 or 5×1, OpenCV's order
    ``k1, k2, p1, p2[, k3]``; ``None`` when absent or all zeros)."""
    path = Path(path)
    text = _read_cam(path)
    K, size = _intrinsics(text, path)
    return K, size, _distortion(text, path)


_DIST_NAMES = ("distortion_coefficients", "dist_coeffs", "D")


def _distortion(text: str, path: Path) -> np.ndarray | None:
    found = [m for m in _OCV_MATRIX.finditer(text) if m.group(1) in _DIST_NAMES]
    if not found:
        return None
    if len(found) > 1:
        raise InputError(f"{path}: several distortion matrices {[m.group(1) for m in found]}")
    m = found[0]
    where = f"{path}: {m.group(1)}"
    rows, cols = (re.search(rf"\b{k}\s*:\s*(\d+)", m.group(2)) for k in ("rows", "cols"))
    try:
        data = [float(x) for x in m.group(3).replace(",", " ").split()]
    except ValueError:
        raise InputError(f"{where}: distortion data is not numeric: [{m.group(3).strip():.80}]") from None
    if rows and cols:
        r, c = int(rows.group(1)), int(cols.group(1))
        if 1 not in (r, c):
            raise InputError(f"{where}: distortion must be a 1×N or N×1 matrix, got {r}×{c}")
        if r * c != len(data):
            raise InputError(f"{where}: a {r}×{c} matrix needs {r * c} numbers, got {len(data)}")
    return check_dist(data, where)


def _read_cam(path: Path) -> str:
    try:
        return path.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: missing (camera intrinsics)") from None


def _intrinsics(text: str, path: Path) -> tuple[np.ndarray, tuple[int, int] | None]:
    K = None
    mats = []
    for m in _OCV_MATRIX.finditer(text):
        rows, cols = (re.search(rf"\b{k}\s*:\s*(\d+)", m.group(2)) for k in ("rows", "cols"))
        if not (rows and cols) or (int(rows.group(1)), int(cols.group(1))) != (3, 3):
            continue
        try:
            data = [float(x) for x in m.group(3).replace(",", " ").split()]
        except ValueError:
            raise InputError(f"{path}: {m.group(1)}: camera matrix data is not numeric") from None
        if len(data) != 9:
            raise InputError(f"{path}: {m.group(1)}: 3×3 camera matrix needs 9 numbers, got {len(data)}")
        mats.append((m.group(1), np.array(data).reshape(3, 3)))
    if mats:
        named = [K_ for n, K_ in mats if re.search(r"camera|intrinsic|^k$|^m1?$", n, re.IGNORECASE)]
        if len(mats) > 1 and len(named) != 1:
            raise InputError(f"{path}: several 3×3 matrices {[n for n, _ in mats]}; cannot tell the camera matrix")
        K = named[0] if len(mats) > 1 else mats[0][1]
    else:
        vals = {k: _yml_scalar(text, k) for k in ("fx", "fy", "cx", "cy")}
        if any(v is None for v in vals.values()):
            raise InputError(f"{path}: no 3×3 '!!opencv-matrix' camera matrix and no fx/fy/cx/cy keys")
        K = np.array([[vals["fx"], 0.0, vals["cx"]], [0.0, vals["fy"], vals["cy"]], [0.0, 0.0, 1.0]])
    if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1])
            and K[1, 0] == 0):
        raise InputError(f"{path}: not a pinhole camera matrix (fx, fy > 0, last row [0, 0, 1]): {K.tolist()}")
    w, h = (_yml_scalar(text, k) for k in ("width", "height"))
    if w is None or h is None:
        w, h = (_yml_scalar(text, k) for k in ("image_width", "image_height"))
    return K, (int(w), int(h)) if w is not None and h is not None else None


def _depth_unit(cam_dirs: list[Path], sensor: RobiSensor) -> float:
    for d in cam_dirs:
        p = d / f"{sensor.name}_DEPTH.yml"
        if p.is_file():
            text = p.read_text()
            v = _yml_scalar(text, "depth_unit") or _yml_scalar(text, "depth_scale")
            if v is not None:
                return v
    return sensor.depth_unit


def _view_number(line: str, where: str) -> int:
    stem = re.split(r"[\\/]", line.strip())[-1]
    stem = re.sub(r"\.(bmp|png|json|jpg|tif+)$", "", stem, flags=re.IGNORECASE)
    m = re.fullmatch(r"(?:[A-Za-z]+_)?view_?(\d+)|(\d+)", stem, re.IGNORECASE)
    if m is None:
        raise InputError(f"{where}: cannot read a view number from {line.strip()!r} (expected e.g. 'view_3')")
    return int(m.group(1) or m.group(2))


def _read_list(path: Path) -> list[int]:
    views = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip() and not line.lstrip().startswith("#"):
            views.append(_view_number(line, f"{path}:{n}"))
    if not views:
        raise InputError(f"{path}: empty view list")
    dup = sorted({v for v in views if views.count(v) > 1})
    if dup:
        raise InputError(f"{path}: views listed twice: {dup}")
    return sorted(views)


def _scene_path(root_or_scene_dir, object, scene) -> Path:
    if object is None and scene is None:
        path = Path(root_or_scene_dir)
    elif object is None or scene is None:
        raise InputError("give both object and scene (or neither, with a Scene_k folder)")
    else:
        name = scene if isinstance(scene, str) and not scene.isdigit() else f"Scene_{int(scene)}"
        path = Path(root_or_scene_dir) / object / name
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: ROBI scene folder does not exist")
    return path


def load_robi_scene(root_or_scene_dir: str | os.PathLike, object: str | None = None, scene: int | str | None = None,
                    sensor: str = "Ensenso", cam_file: str | os.PathLike | None = None,
                    check_images: bool = True, atol: float = POSE_ATOL) -> RobiScene:
    """Read one ROBI scene as a :class:`RobiScene` (metres).

    ``root_or_scene_dir`` is a ``Scene_k`` folder, or the ROBI root with ``object`` (folder name) and
    ``scene`` (``k`` or ``"Scene_k"``). ``sensor``: ``"Ensenso"`` or ``"RealSense"``. ``cam_file``
    overrides the search for ``<Sensor>_<PREFIX>.yml`` in ``ROOT/<Object>/cam``, ``ROOT/cam``,
    ``Scene_k/cam``. ``check_images`` checks every image exists and warns when its size disagrees
    with the intrinsics.

    Result: ``im_ids`` the view numbers N (sorted), ``K (V, 3, 3)``, ``T_w_c (V, 4, 4)`` from ``cam_pose``,
    ``T_w_o (N, 4, 4)`` from ``GT_world2obj.json`` (instances by ``Object_i``, ``i`` sorted) and per view
    every instance ``{obj_id: 1, T_c_o = inv(T_w_c) T_w_o, gt_id (instance order), inst_id: i,
    visib_fract, bbox_visib: None}``; ``depth_scale (V,)`` mm per depth-PNG unit; ``dist (V, 5)`` the camera
    file's lens distortion, or ``None`` when it gives none (or there is no file).
    """
    s = _sensor(sensor)
    path = _scene_path(root_or_scene_dir, object, scene)
    ids, T_w_o = read_robi_gt(path / "GT_world2obj.json", atol=atol)

    bases = [path / s.name, path]
    lists = [b / "list.txt" for b in bases]
    list_path = next((p for p in lists if p.is_file()), None)
    if list_path is None:
        raise FileNotFoundError(f"{path}: no view list ({' or '.join(str(p) for p in lists)})")
    views = _read_list(list_path)
    img_dirs = [b / s.folder for b in bases]
    img_dir = next((d for d in img_dirs if d.is_dir()), None)
    if img_dir is None:
        raise FileNotFoundError(f"{path}: no {s.name} image folder ({' or '.join(str(d) for d in img_dirs)})")

    cam_dirs = [path.parent / "cam", path.parent.parent / "cam", path / "cam"]
    size, dist = None, None
    if cam_file is not None:
        K, size, dist = read_robi_camera(cam_file)
    else:
        found = next((d / s.cam_file for d in cam_dirs if (d / s.cam_file).is_file()), None)
        if found is not None:
            K, size, dist = read_robi_camera(found)
        else:
            log.warning("%s: no %s in %s; using the documented %s intrinsics", path, s.cam_file,
                        ", ".join(str(d) for d in cam_dirs), s.name)
            K, size = s.K, (s.width, s.height)
    depth_unit = _depth_unit(cam_dirs, s)

    Ts, gt, given, images = [], [], [], []
    for n in views:
        stem = f"{s.prefix}_view_{n}"
        T_w_c, vis = read_robi_view(img_dir / f"{stem}.json", atol=atol)
        extra = sorted(set(vis) - set(ids))
        if extra:
            log.warning("%s: visibility of unknown instances %s ignored", img_dir / f"{stem}.json", extra)
        T_c_w = se3.inv_T(T_w_c)
        default = 0.0 if vis else 1.0
        gt.append([{"obj_id": 1, "T_c_o": T_c_w @ T_w_o[g], "gt_id": g, "inst_id": i,
                    "visib_fract": vis.get(i, default), "bbox_visib": None} for g, i in enumerate(ids)])
        Ts.append(T_w_c)
        given.append(bool(vis))
        images.append(img_dir / f"{stem}.bmp")
    if check_images:
        _check_images(images, K, size)
    V = len(views)
    return RobiScene(path=path, im_ids=views, K=np.repeat(K[None], V, axis=0), T_w_c=np.array(Ts), gt=gt,
                     T_w_o=T_w_o, depth_scale=np.full(V, depth_unit),
                     dist=None if dist is None else np.repeat(dist[None], V, axis=0), sensor=s.name,
                     image_paths=images, visib_given=np.array(given, bool))


def _check_images(images: list[Path], K: np.ndarray, size: tuple[int, int] | None) -> None:
    warned = set()
    for p in images:
        if not p.is_file():
            raise FileNotFoundError(f"{p}: image missing")
        with Image.open(p) as img:
            wh = img.size
        if wh in warned:
            continue
        if size is not None and wh != tuple(size):
            log.warning("%s: image is %d×%d but the intrinsics are for %d×%d", p, *wh, *size)
            warned.add(wh)
        elif not (0 <= K[0, 2] < wh[0] and 0 <= K[1, 2] < wh[1]):
            log.warning("%s: principal point (%.1f, %.1f) lies outside the %d×%d image", p, K[0, 2], K[1, 2], *wh)
            warned.add(wh)
