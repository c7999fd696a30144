"""Synthetic bin datasets in BOP layout: physics drop, multi-view rendering, domain randomisation.

Every scene depends only on ``(config.seed, scene_id)``, so the output is the same whatever the
number of workers. The dataset is built in a hidden sibling folder and renamed into place at the
end: an interrupted run never leaves a half-written dataset under the requested name.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from ..data.bop import atomic_write_json, bbox_xywh, camera_entry, gt_entry, write_png
from ..geometry.camera import intrinsics
from ..geometry.viewpoints import candidate_views
from ..render.edges import EdgeParams, edge_maps
from ..render.types import RenderItem
from .physics import BinSpec, bin_mesh, drop_parts
from .randomize import (
    MATERIALS,
    apply_sensor,
    random_bin_material,
    random_light,
    random_part_material,
    random_sensor,
)

__all__ = ["SynthConfig", "default_K", "generate_dataset", "recorded_bin", "render_scene", "scene_geometry"]

log = logging.getLogger(__name__)

_BIN_ID = 60000  # instance id of the bin in the render; reported as background
DEPTH_SCALE_MM = 0.1  # depth PNG unit: 0.1 mm, so uint16 reaches 6.5 m


def recorded_bin(dataset) -> BinSpec | None:
    """The ``BinSpec`` that :func:`generate_dataset` recorded in ``dataset/dataset_info.json``; ``None`` for
    a dataset it did not write (or an unreadable record, logged)."""
    info = Path(dataset) / "dataset_info.json"
    try:
        meta = json.loads(info.read_text()) if info.exists() else {}
        spec = meta.get("config", {}).get("bin") if meta.get("generator") == "activepose synth" else None
        return BinSpec(**spec) if isinstance(spec, dict) else None
    except (OSError, ValueError, TypeError) as exc:
        log.warning("%s: unreadable (%s); no bin recorded", info, exc)
        return None


def default_K(width: int, height: int) -> np.ndarray:
    """Intrinsics of a 60° horizontal field of view camera centred on the image."""
    f = 0.5 * width / np.tan(np.radians(30.0))
    return intrinsics(f, f, (width - 1) / 2.0, (height - 1) / 2.0)


@dataclass(frozen=True)
class SynthConfig:
    """Parameters of a synthetic dataset."""

    scenes: int = 1
    """Number of bins (scenes)."""
    views: int = 8
    """Views rendered per scene, drawn without repetition from the candidate viewpoint set."""
    parts: tuple[int, int] = (10, 20)
    """Range (inclusive) of parts dropped per scene."""
    width: int = 640
    """Image width, pixels."""
    height: int = 480
    """Image height, pixels."""
    K: tuple[float, ...] | None = None
    """Row-major 3×3 intrinsics; None: a 60° horizontal field of view centred camera."""
    material: str = "random"
    """Part material family: matte, metal, transparent or random (one draw per scene)."""
    monochrome: bool = False
    """Grey images (ROBI's Ensenso is monochrome)."""
    candidates: int = 55
    """Size of the candidate viewpoint set over the bin."""
    distance_range: tuple[float, float] = (0.4, 0.8)
    """Camera distance to the bin centre, metres."""
    max_polar_deg: float = 40.0
    """Largest angle between a camera's direction from the bin centre and the vertical."""
    bin: BinSpec = field(default_factory=BinSpec)
    """Bin geometry."""
    edge: EdgeParams = field(default_factory=EdgeParams)
    """Edge map definition (shared with the template renderer)."""
    seed: int = 0
    """Master seed; scene s uses the stream (seed, s)."""
    renderer: str = "auto"
    """Renderer backend: auto, gl or tiny."""
    image_format: str = "jpg"
    """rgb/ file format: jpg (quality 95, as BOP's PBR training sets; 30× faster to write than a
    noisy PNG) or png (lossless)."""

    def __post_init__(self):
        if self.material not in MATERIALS:
            raise ValueError(f"unknown material {self.material!r}; choose one of {', '.join(MATERIALS)}")
        if self.scenes < 1 or self.views < 1:
            raise ValueError(f"need at least one scene and one view, got scenes={self.scenes}, views={self.views}")
        if self.views > self.candidates:
            raise ValueError(f"views={self.views} exceeds the {self.candidates} candidate viewpoints")
        if self.image_format not in ("jpg", "png"):
            raise ValueError(f"image_format must be 'jpg' or 'png', got {self.image_format!r}")
        if not 1 <= self.parts[0] <= self.parts[1]:
            raise ValueError(f"parts range must satisfy 1 <= min <= max, got {self.parts}")

    def intrinsics(self) -> np.ndarray:
        if self.K is None:
            return default_K(self.width, self.height)
        return np.asarray(self.K, float).reshape(3, 3)


# One renderer per worker process: creating a GL context costs ~50 ms and meshes upload once.
_WORKER: dict = {}


def _renderer(cfg: SynthConfig, model):
    from ..render import make_renderer

    key = (cfg.renderer, cfg.width, cfg.height)
    r = _WORKER.get(key)
    if r is None:
        r = _WORKER[key] = make_renderer(cfg.renderer, cfg.width, cfg.height, near=0.05, far=3.0)
    if not r.has_mesh("part:" + model.model_hash):
        r.add_mesh("part:" + model.model_hash, model.mesh)
    if not r.has_mesh(f"bin:{cfg.bin}"):
        r.add_mesh(f"bin:{cfg.bin}", bin_mesh(cfg.bin), smooth_angle_deg=1.0)
    return r


def _part_edges(out, params: EdgeParams) -> np.ndarray:
    """Edge maps of the parts, computed only over the box that holds them (the bin is most pixels)."""
    parts = (out.instance > 0) & (out.instance != _BIN_ID)
    edges = np.zeros(parts.shape, dtype=bool)
    ys, xs = np.flatnonzero(parts.any(1)), np.flatnonzero(parts.any(0))
    if len(xs):
        sl = (slice(max(ys[0] - 1, 0), ys[-1] + 2), slice(max(xs[0] - 1, 0), xs[-1] + 2))
        edges[sl] = edge_maps(out.depth[sl], out.normals[sl], out.instance[sl], params) & parts[sl]
    return edges


def render_scene(model, cfg: SynthConfig, scene_id: int, out_dir: Path | None) -> dict:
    """Drop parts, render the views of scene ``scene_id``; write them under ``out_dir`` if given.

    Returns timing and counts; with ``out_dir=None`` also the arrays (for tests).
    """
    rng = np.random.default_rng([cfg.seed, scene_id])
    t0 = time.perf_counter()
    n = int(rng.integers(cfg.parts[0], cfg.parts[1] + 1))
    T_w_o = drop_parts(model.mesh, n, cfg.bin, seed=rng)
    if len(T_w_o) == 0:
        raise RuntimeError(f"scene {scene_id}: every dropped part left the bin")
    t_physics = time.perf_counter() - t0

    r = _renderer(cfg, model)
    K = cfg.intrinsics()
    cands = candidate_views(cfg.candidates, distance_range=cfg.distance_range,
                            max_polar_deg=cfg.max_polar_deg, seed=int(rng.integers(2**31)))
    view_idx = np.sort(rng.choice(cfg.candidates, size=cfg.views, replace=False))
    part_mat = random_part_material(cfg.material, rng)
    bin_mat = random_bin_material(rng)
    bg = tuple(rng.uniform(0.0, 0.3, 3))
    T_w_bin = np.eye(4)

    cams, gts, infos = {}, {}, {}
    arrays = []
    if out_dir is not None:
        for sub in ("rgb", "depth", "mask", "mask_visib", "edge"):
            (out_dir / sub).mkdir(parents=True, exist_ok=True)
    t_render = time.perf_counter()
    for im_id, vi in enumerate(view_idx):
        T_w_c = cands[vi]
        T_c_w = np.linalg.inv(T_w_c)
        items = [RenderItem("part:" + model.model_hash, T_c_w @ T, i + 1, part_mat) for i, T in enumerate(T_w_o)]
        scene_items = items + [RenderItem(f"bin:{cfg.bin}", T_c_w @ T_w_bin, _BIN_ID, bin_mat)]
        out = r.render(K, scene_items, light=random_light(rng, T_w_c), background=bg)
        edges = _part_edges(out, cfg.edge)
        masks = r.render_masks(K, items)
        inst = np.where(out.instance == _BIN_ID, 0, out.instance)
        rgb = apply_sensor(out.rgb, random_sensor(rng, cfg.monochrome), rng)
        if not (inst > 0).any():
            raise ValueError(f"scene {scene_id}, view {im_id}: the camera sees none of the {len(items)} parts "
                             "(check the model's units and the camera distance range)")
        cams[str(im_id)] = {**camera_entry(K, T_w_c, DEPTH_SCALE_MM), "view_index": int(vi)}
        gts[str(im_id)] = [gt_entry(1, it.T_c_o) for it in items]
        view_info = []
        for i, it in enumerate(items):
            vis = inst == it.instance_id
            full = masks[i]
            n_all, n_vis = int(full.sum()), int(vis.sum())
            view_info.append({
                "bbox_obj": bbox_xywh(full), "bbox_visib": bbox_xywh(vis),
                "px_count_all": n_all, "px_count_valid": n_all, "px_count_visib": n_vis,
                "visib_fract": float(n_vis / n_all) if n_all else 0.0,
            })
            if out_dir is not None:
                name = f"{im_id:06d}_{i:06d}.png"
                write_png(out_dir / "mask" / name, full)
                write_png(out_dir / "mask_visib" / name, vis)
                write_png(out_dir / "edge" / name, edges & vis)
        infos[str(im_id)] = view_info
        if out_dir is not None:
            img = rgb[..., 0] if cfg.monochrome else rgb  # grey files stay one-channel
            if cfg.image_format == "jpg":
                Image.fromarray(img).save(out_dir / "rgb" / f"{im_id:06d}.jpg", format="JPEG", quality=95)
            else:
                write_png(out_dir / "rgb" / f"{im_id:06d}.png", img)
            depth = np.where(inst > 0, out.depth, out.depth * (out.instance == _BIN_ID))
            write_png(out_dir / "depth" / f"{im_id:06d}.png",
                             np.clip(np.round(depth * 1000.0 / DEPTH_SCALE_MM), 0, 65535).astype(np.uint16))
        else:
            arrays.append({"rgb": rgb, "depth": out.depth, "instance": inst, "edges": edges, "masks": masks})
    t_render = time.perf_counter() - t_render
    world = [{"obj_id": 1, "inst_id": i, "T_w_o": np.r_[np.c_[T[:3, :3], T[:3, 3:] * 1000.0], [[0, 0, 0, 1]]]
              .ravel().tolist()} for i, T in enumerate(T_w_o)]
    result = {"scene_id": scene_id, "parts": len(T_w_o), "views": len(view_idx),
              "t_physics": t_physics, "t_render": t_render}
    if out_dir is not None:
        atomic_write_json(out_dir / "scene_camera.json", cams)
        atomic_write_json(out_dir / "scene_gt.json", gts)
        atomic_write_json(out_dir / "scene_gt_info.json", infos)
        atomic_write_json(out_dir / "scene_gt_world.json", world)
    else:
        result.update(arrays=arrays, cameras=cams, gt=gts, info=infos, T_w_o=T_w_o,
                      T_w_c=cands[view_idx], K=K)
    return result


def scene_geometry(model, cfg: SynthConfig, scene_id: int, cache: str | None = None) -> dict[str, np.ndarray]:
    """Poses and visibility of scene ``scene_id`` without the images: ``T_w_o (N,4,4)``,
    ``T_w_c (V,4,4)``, ``K (3,3)``, ``visib (V,N)`` visible fractions.

    With ``cache`` (a subfolder name of :func:`activepose.cache.cache_dir`), the arrays are kept
    on disk keyed by the part and the configuration, so benchmarks render each bin once.
    """
    import hashlib

    from ..cache import cache_dir

    f = None
    if cache is not None:
        key = hashlib.sha1(f"v1/{model.model_hash}/{cfg}/{scene_id}".encode()).hexdigest()[:16]
        f = cache_dir(cache) / f"{model.name}_{key}.npz"
        if f.exists():
            with np.load(f) as z:
                return {k: z[k] for k in ("T_w_o", "T_w_c", "K", "visib")}
    r = render_scene(model, cfg, scene_id, None)
    vis = np.array([[d["visib_fract"] for d in r["info"][str(v)]] for v in range(len(r["T_w_c"]))])
    out = {"T_w_o": r["T_w_o"], "T_w_c": r["T_w_c"], "K": r["K"], "visib": vis}
    if f is not None:
        tmp = f.with_suffix(f".{os.getpid()}.tmp.npz")
        np.savez(tmp, **out)
        os.replace(tmp, f)
    return out


def _scene_job(args):
    model, cfg, scene_id, out_dir = args
    return render_scene(model, cfg, scene_id, out_dir)


def _write_models(model, models_dir: Path) -> None:
    models_dir.mkdir(parents=True, exist_ok=True)
    mesh_mm = model.mesh.copy()
    mesh_mm.apply_scale(1000.0)
    mesh_mm.export(models_dir / "obj_000001.ply")
    atomic_write_json(models_dir / "models_info.json", {"1": model.to_models_info_entry()})


def generate_dataset(model, out: str | os.PathLike, cfg: SynthConfig, workers: int = 1,
                     overwrite: bool = False, progress: bool = True) -> dict:
    """Write a BOP-layout dataset of ``cfg.scenes`` scenes of ``model`` to ``out``.

    Raises:
        FileExistsError: ``out`` exists and ``overwrite`` is False.
    """
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: output folder exists; choose another or pass overwrite (--overwrite)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    t0 = time.perf_counter()
    try:
        _write_models(model, tmp / "models")
        jobs = [(model, cfg, s, tmp / f"{s:06d}") for s in range(cfg.scenes)]
        results = []
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

        with Progress("[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(),
                      TimeRemainingColumn(), disable=not progress, transient=False) as bar:
            task = bar.add_task(f"synth {model.name}", total=cfg.scenes)
            if workers <= 1:
                for j in jobs:
                    results.append(_scene_job(j))
                    bar.advance(task)
            else:
                import multiprocessing as mp

                # spawn, not fork: a forked child must not inherit a parent's GL context.
                with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
                    for res in ex.map(_scene_job, jobs):
                        results.append(res)
                        bar.advance(task)
        wall = time.perf_counter() - t0
        n_views = sum(r["views"] for r in results)
        summary = {
            "part": model.name, "scenes": cfg.scenes, "views": n_views,
            "parts_total": sum(r["parts"] for r in results), "wall_s": wall,
            "s_per_view": wall / n_views, "physics_s": sum(r["t_physics"] for r in results),
            "render_s": sum(r["t_render"] for r in results), "workers": workers,
        }
        cfg_dict = asdict(cfg)
        cfg_dict["K"] = cfg.intrinsics().ravel().tolist()
        atomic_write_json(tmp / "dataset_info.json", {"generator": "activepose synth", "config": cfg_dict,
                                                      "model": model.name, "model_hash": model.model_hash,
                                                      "summary": summary})
        if out.exists():
            trash = out.parent / f".{out.name}.old-{os.getpid()}"
            os.replace(out, trash)
            os.replace(tmp, out)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp, out)
        return summary
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
