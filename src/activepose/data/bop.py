"""BOP dataset layout: writers used by :mod:`activepose.synth` and a reader for any BOP-like scene.

Layout of a dataset written by ``activepose synth`` (millimetres in files, metres in memory)::

    DIR/dataset_info.json          generator parameters (part, seed, image size, ...)
    DIR/models/models_info.json    BOP model info (diameter, extents, symmetries), mm
    DIR/models/obj_000001.ply      the part's mesh, mm
    DIR/000000/scene_camera.json   per image: cam_K, cam_R_w2c, cam_t_w2c (mm), depth_scale[, cam_dist]
    DIR/000000/scene_gt.json       per image: [{obj_id, cam_R_m2c, cam_t_m2c (mm)}]
    DIR/000000/scene_gt_info.json  per image: [{bbox_obj, bbox_visib, px_count_*, visib_fract}]
    DIR/000000/scene_gt_world.json per instance: {obj_id, T_w_o (16 floats, mm)}
    DIR/000000/rgb/000000.png, depth/000000.png (uint16, depth_scale mm per unit)
    DIR/000000/mask/000000_000000.png, mask_visib/..., edge/... (im_id_gt_id)

A reader also accepts the standard BOP nesting ``DIR/<split>/<scene>/``. ``cam_dist`` (not in BOP, optional):
the lens distortion of that image, 4 or 5 floats in OpenCV's order ``k1, k2, p1, p2[, k3]``
(:mod:`activepose.geometry.distortion`).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from ..geometry.camera import check_K
from ..geometry.distortion import check_dist
from ..geometry.so3 import check_rotation, project_to_so3
from ..io import atomic_path, atomic_write_json

__all__ = [
    "atomic_write_json",
    "atomic_write_png",
    "write_png",
    "BopScene",
    "load_scene",
    "scene_dir",
    "list_scenes",
    "camera_entry",
    "gt_entry",
    "bbox_xywh",
]


def write_png(path: str | os.PathLike, array: np.ndarray, compress_level: int = 1) -> None:
    """Write a PNG: uint8 grey/RGB, uint16 grey, or bool as a 1-bit PNG (3× faster to encode).

    Not atomic: for files inside a folder that is itself renamed into place when complete.
    """
    Image.fromarray(np.asarray(array)).save(path, format="PNG", compress_level=compress_level)


def atomic_write_png(path: str | os.PathLike, array: np.ndarray, compress_level: int = 1) -> None:
    """Like :func:`write_png`, through a temporary file and an atomic rename."""
    img = Image.fromarray(np.asarray(array))
    with atomic_path(path, suffix=".png") as tmp:
        img.save(tmp, format="PNG", compress_level=compress_level)


def bbox_xywh(mask: np.ndarray) -> list[int]:
    """BOP bounding box ``[x, y, w, h]`` of a boolean mask; ``[-1, -1, -1, -1]`` when empty."""
    ys = np.flatnonzero(mask.any(axis=1))
    xs = np.flatnonzero(mask.any(axis=0))
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs[0]), int(ys[0]), int(xs[-1] - xs[0] + 1), int(ys[-1] - ys[0] + 1)]


def camera_entry(K: np.ndarray, T_w_c: np.ndarray, depth_scale: float, dist=None) -> dict:
    """``scene_camera.json`` entry: intrinsics and the world-to-camera transform in mm; ``cam_dist`` (5 floats)
    when ``dist`` (4 or 5 OpenCV coefficients) is given and not all zeros."""
    T_c_w = np.linalg.inv(T_w_c)
    entry = {
        "cam_K": np.asarray(K, float).ravel().tolist(),
        "cam_R_w2c": T_c_w[:3, :3].ravel().tolist(),
        "cam_t_w2c": (T_c_w[:3, 3] * 1000.0).tolist(),
        "depth_scale": float(depth_scale),
    }
    d = check_dist(dist, "camera_entry: dist")
    if d is not None:
        entry["cam_dist"] = d.tolist()
    return entry


def gt_entry(obj_id: int, T_c_o: np.ndarray) -> dict:
    """``scene_gt.json`` entry of one instance in one image (translation in mm)."""
    return {
        "obj_id": int(obj_id),
        "cam_R_m2c": np.asarray(T_c_o)[:3, :3].ravel().tolist(),
        "cam_t_m2c": (np.asarray(T_c_o)[:3, 3] * 1000.0).tolist(),
    }


def _read_json(path: Path):
    try:
        with open(path) as f:
            return json.load(f)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: missing (is this a BOP scene folder?)") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None


def list_scenes(dataset: str | os.PathLike) -> list[Path]:
    """Scene folders of a dataset: ``DIR/NNNNNN`` or ``DIR/<split>/NNNNNN``, sorted."""
    root = Path(dataset)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: dataset folder does not exist")
    found = sorted(p.parent for p in root.glob("*/scene_gt.json"))
    if not found:
        found = sorted(p.parent for p in root.glob("*/*/scene_gt.json"))
    return found


def scene_dir(dataset: str | os.PathLike, scene_id: int) -> Path:
    """Folder of scene ``scene_id`` in a dataset (either nesting)."""
    name = f"{int(scene_id):06d}"
    for p in list_scenes(dataset):
        if p.name == name:
            return p
    raise FileNotFoundError(f"{dataset}: no scene {name} (scenes: {[p.name for p in list_scenes(dataset)]})")


@dataclass
class BopScene:
    """A scene in memory, metres. Views are sorted by image id."""

    path: Path
    im_ids: list[int]
    K: np.ndarray
    """(V, 3, 3) intrinsics per view."""
    T_w_c: np.ndarray
    """(V, 4, 4) camera poses."""
    gt: list[list[dict]]
    """Per view: list of ``{obj_id, T_c_o (4, 4), visib_fract, bbox_visib, gt_id}``."""
    T_w_o: np.ndarray | None
    """(N, 4, 4) world poses of the instances when the dataset gives them (``scene_gt_world.json``)."""
    depth_scale: np.ndarray
    """(V,) mm per depth-PNG unit."""
    dist: np.ndarray | None = None
    """(V, 5) lens distortion per view (OpenCV's ``k1, k2, p1, p2, k3``; zeros for a view without), or ``None``
    when no view has any: the images are then pinhole with ``K``."""

    def rgb(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 image of view index ``i`` (grey images are repeated to 3 channels)."""
        im = self.im_ids[i]
        for ext in ("png", "jpg", "bmp"):
            p = self.path / "rgb" / f"{im:06d}.{ext}"
            if p.exists():
                a = np.asarray(Image.open(p))
                return np.repeat(a[..., None], 3, axis=2) if a.ndim == 2 else a[..., :3]
        raise FileNotFoundError(f"{self.path / 'rgb'}: no image {im:06d}")

    def depth(self, i: int) -> np.ndarray:
        """(H, W) float32 metric depth of view index ``i``, 0 where unknown."""
        p = self.path / "depth" / f"{self.im_ids[i]:06d}.png"
        return np.asarray(Image.open(p), np.float32) * (self.depth_scale[i] / 1000.0)

    def _instance_png(self, folder: str, i: int, gt_id: int) -> np.ndarray:
        p = self.path / folder / f"{self.im_ids[i]:06d}_{gt_id:06d}.png"
        a = np.asarray(Image.open(p))
        return a if a.dtype == bool else a > 127  # 1-bit PNGs read as bool, 8-bit ones as 0/255

    def mask_visib(self, i: int, gt_id: int) -> np.ndarray:
        """(H, W) bool visible mask of instance ``gt_id`` in view index ``i``."""
        return self._instance_png("mask_visib", i, gt_id)

    def mask(self, i: int, gt_id: int) -> np.ndarray:
        """(H, W) bool full (unoccluded) silhouette."""
        return self._instance_png("mask", i, gt_id)

    def edge(self, i: int, gt_id: int) -> np.ndarray:
        """(H, W) bool edge map of the instance (see :mod:`activepose.render.edges`)."""
        return self._instance_png("edge", i, gt_id)


def load_scene(path: str | os.PathLike) -> BopScene:
    """Read a BOP scene folder (``scene_camera.json``, ``scene_gt.json``, optional ``scene_gt_info.json``)."""
    path = Path(path)
    cams = _read_json(path / "scene_camera.json")
    gts = _read_json(path / "scene_gt.json")
    info_path = path / "scene_gt_info.json"
    infos = _read_json(info_path) if info_path.exists() else {}
    im_ids = sorted(int(k) for k in cams)
    Ks, Ts, scales, dists, gt = [], [], [], [], []
    for im in im_ids:
        c = cams[str(im)]
        d = check_dist(c.get("cam_dist"), f"{path / 'scene_camera.json'}: image {im}: cam_dist")
        dists.append(np.zeros(5) if d is None else d)
        try:
            K = np.asarray(c["cam_K"], float).reshape(3, 3)
            R_c_w = np.asarray(c.get("cam_R_w2c", np.eye(3).ravel()), float).reshape(3, 3)
            t_c_w = np.asarray(c.get("cam_t_w2c", [0, 0, 0]), float).reshape(3) / 1000.0
        except (KeyError, ValueError) as e:
            raise ValueError(f"{path / 'scene_camera.json'}: image {im}: bad camera entry ({e})") from None
        where = f"{path / 'scene_camera.json'}: image {im}"
        check_K(K, f"{where}: cam_K")
        # printed rotations carry a few digits: accepted to 1e-3, then made exact
        R_c_w = project_to_so3(check_rotation(R_c_w, f"{where}: cam_R_w2c", atol=1e-3))
        if not np.all(np.isfinite(t_c_w)):
            raise ValueError(f"{where}: cam_t_w2c contains NaN or infinite values")
        T_c_w = np.eye(4)
        T_c_w[:3, :3], T_c_w[:3, 3] = R_c_w, t_c_w
        Ks.append(K)
        Ts.append(np.linalg.inv(T_c_w))
        scales.append(float(c.get("depth_scale", 1.0)))
        view = []
        for gt_id, g in enumerate(gts.get(str(im), [])):
            T = np.eye(4)
            T[:3, :3] = np.asarray(g["cam_R_m2c"], float).reshape(3, 3)
            T[:3, 3] = np.asarray(g["cam_t_m2c"], float) / 1000.0
            inf = infos.get(str(im), [{}] * (gt_id + 1))[gt_id] if infos else {}
            view.append({"obj_id": int(g["obj_id"]), "T_c_o": T, "gt_id": gt_id,
                         "visib_fract": float(inf.get("visib_fract", 1.0)),
                         "bbox_visib": inf.get("bbox_visib"), "inst_id": g.get("inst_id", gt_id)})
        gt.append(view)
    world = path / "scene_gt_world.json"
    T_w_o = None
    if world.exists():
        ws = _read_json(world)
        T_w_o = np.array([np.asarray(w["T_w_o"], float).reshape(4, 4) for w in ws]).reshape(-1, 4, 4)
        T_w_o[:, :3, 3] /= 1000.0
    dist = np.array(dists).reshape(-1, 5)
    return BopScene(path=path, im_ids=im_ids, K=np.array(Ks), T_w_c=np.array(Ts), gt=gt, T_w_o=T_w_o,
                    depth_scale=np.array(scales), dist=dist if np.any(dist) else None)
