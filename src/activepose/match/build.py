"""Rendering the templates of one part: view directions, LINE-2D features and dense edge points per view,
and the in-plane rolls made from them (what :class:`~activepose.match.TemplateBank` is built of).

The part at ``t_c_o = [0, 0, z_r]`` is rendered into an ``l_r × l_r`` RoI from every view direction of a
Fibonacci view sphere; its edge map is taken with :func:`activepose.render.edge_maps` (the definition
MEC-Net's edge targets use) and up to ``n_features`` well-spread LINE-2D features are picked on it. Each
feature keeps its pixel offset in the RoI, its orientation bin and its 3D point in the object frame
(back-projected from the template's depth; the next-best-view Fisher information re-projects them).

In-plane rotations are not rendered: rolling the camera about its optical axis rotates the image exactly
about the principal point (the RoI centre, ``fx = fy``), so the features of roll ``α`` are the view's
features rotated by ``α``, with the same 3D points. Only ``n_views`` renders are needed for
``n_views × n_inplane`` templates.

Symmetric views are pruned: a view direction ``d`` and ``Sᵀ d`` (``S`` a symmetry) give the same images up
to roll, so only directions in a Dirichlet domain of the symmetry group (plus a margin of about two
covering radii, so that no orientation loses its nearest template) are kept.

Each view also keeps ``n_edge_points`` dense edge points with their 3D points (and edge tangents) in the
object frame, for the chamfer re-ranking of :mod:`activepose.match.refine`.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from activepose.errors import InputError

from ..geometry.camera import back_project, intrinsics
from ..geometry.viewpoints import view_sphere_rotations
from ..render.edges import EdgeParams, edge_maps, outline_dense_edges
from . import line2d

__all__ = ["TemplateConfig", "render_templates"]

_GENERIC = np.array([0.5377, 0.3183, 0.7808])  # reference of the Dirichlet domain: on no symmetry axis
_GENERIC /= np.linalg.norm(_GENERIC)



@dataclass(frozen=True)
class TemplateConfig:
    """What a template bank is made of (part of the cache key)."""

    n_views: int = 642
    """View directions on the Fibonacci sphere before symmetry pruning (642: ~8.6° apart)."""
    n_inplane: int = 36
    """In-plane rotations per view (36: every 10°)."""
    max_polar_deg: float = 180.0
    """View directions within this angle of object +z (180: the whole sphere)."""
    n_features: int = 64
    """Features per template (fewer where the edge map has fewer usable pixels)."""
    min_features: int = 12
    """Templates left with fewer features (edge-on views, rolls that push features out) are dropped."""
    n_edge_points: int = 192
    """Dense edge points per view (object-frame point, farthest-point spread; edge tangent stored too) for the
    chamfer re-ranking (:mod:`activepose.match.refine`): the 64 LINE-2D features are too sparse to
    tell how well a hypothesis covers the query's edges (192 on a ~100-px template: ~1.5 image px
    apart on a 40-px part)."""
    fill: float = 0.8
    """Part diameter as a fraction of the RoI side at z_r; sets the template focal length."""
    focal: float | None = None
    """Template focal length (px); None: ``fill · roi_size · z_r / diameter``."""
    prune_symmetric: bool = True
    """Keep only view directions in one symmetry domain (plus margin)."""
    edge: EdgeParams = field(default_factory=EdgeParams)
    """Edge definition of the rendered templates (the training targets' one)."""
    dense_radius_mm: float = 2.2
    """Regions of the template's edge map that a disk of this radius (mm, on the part) fits in
    are replaced by their outline (:func:`~activepose.render.edges.outline_dense_edges`): creases too close
    for the query image to resolve (the eye bolt's ribs, 1 mm apart) merge into a plateau of MEC-Net's
    edge probability, which the front end outlines the same way (``FrontEndConfig.dense_radius_px``, 2 px:
    2.2 mm on the default 640×480, 60° camera at 0.6 m). 0: off."""
    line2d: line2d.Line2DParams = field(default_factory=line2d.Line2DParams)
    """Orientation extraction, shared by templates and queries."""
    renderer: str = "auto"
    """Renderer backend for the templates: auto, gl or tiny (not part of the cache key)."""

    def __post_init__(self):
        if self.n_views < 1 or self.n_inplane < 1 or self.n_features < 1:
            raise InputError(f"n_views, n_inplane, n_features must be >= 1, got {self.n_views}, "
                             f"{self.n_inplane}, {self.n_features}")
        if self.n_edge_points < 1:
            raise InputError(f"n_edge_points must be >= 1, got {self.n_edge_points}")
        if self.n_features > 255:
            raise InputError(f"n_features must be <= 255 (stored as uint8 indices), got {self.n_features}")
        if not self.dense_radius_mm >= 0:
            raise InputError(f"dense_radius_mm must be >= 0, got {self.dense_radius_mm}")
        if not 0.0 < self.fill <= 1.5:
            raise InputError(f"fill must be in (0, 1.5], got {self.fill}")

    def key_dict(self) -> dict:
        d = asdict(self)
        d.pop("renderer")  # backends agree to the pixel convention; the bank does not depend on it
        return d



def _prune_views(dirs: np.ndarray, symmetries: np.ndarray, margin: float) -> np.ndarray:
    """Mask ``(V,)`` of view directions ``(V, 3)`` within ``margin`` rad of the symmetry domain of g.

    A direction ``d`` is in the Dirichlet domain when no symmetric copy ``S d`` is closer to the
    generic reference ``g``; the margin keeps the directions just outside it, which are the nearest
    templates of orientations just inside.
    """
    if len(symmetries) <= 1:
        return np.ones(len(dirs), dtype=bool)
    cos_self = np.clip(dirs @ _GENERIC, -1.0, 1.0)
    orbit = np.einsum("sij,vj->svi", symmetries, dirs)  # S d for every symmetry
    cos_best = np.clip((orbit @ _GENERIC).max(axis=0), -1.0, 1.0)
    return np.arccos(cos_self) <= np.arccos(cos_best) + margin


def _view_features(out, R: np.ndarray, z_r: float, K: np.ndarray, cfg: TemplateConfig):
    """Features of one rendered view: offsets from the RoI centre (F, 2) float, angles (F,), 3D points (F, 3),
    the dense edge points and tangents, and (edge pixels, of them outlined away as dense)."""
    edges = edge_maps(out.depth, out.normals, out.instance, cfg.edge)
    n_edge = int(edges.sum())
    if cfg.dense_radius_mm > 0:
        edges = outline_dense_edges(edges, 1e-3 * cfg.dense_radius_mm * K[0, 0] / z_r)
    counts = (n_edge, n_edge - int(edges.sum()))
    labels, angle, coherence = line2d.edge_orientations(edges, cfg.line2d)
    xy = line2d.select_features(labels, coherence, cfg.n_features, cfg.line2d)
    if len(xy) == 0:
        return np.zeros((0, 2)), np.zeros(0), np.zeros((0, 3)), (np.zeros((0, 3)), np.zeros((0, 3))), counts
    x, y = xy[:, 0], xy[:, 1]
    depth = out.depth[y, x]
    if np.any(depth <= 0):  # edge pixels lie on the part by definition; guard against a backend bug
        raise RuntimeError("template feature without depth: edge map and depth disagree")
    p_c = back_project(K, xy.astype(float), depth)
    p_o = (p_c - np.array([0.0, 0.0, z_r])) @ R  # Rᵀ (p_c - t), row vectors
    c = K[0, 2]
    dense = _dense_edge_points(out, labels, angle, R, z_r, K, cfg)
    return xy.astype(float) - c, angle[y, x].astype(float), p_o, dense, counts


def _dense_edge_points(out, labels, angle, R: np.ndarray, z_r: float, K: np.ndarray,
                       cfg: TemplateConfig) -> tuple[np.ndarray, np.ndarray]:
    """``n_edge_points`` spread edge pixels of a view as object-frame points ``(P, 3)`` and unit edge
    tangents ``(P, 3)`` (the image tangent at the point's depth, rotated into the object frame)."""
    on = labels >= 0
    if not on.any():
        return np.zeros((0, 3)), np.zeros((0, 3))
    # Every oriented pixel is a candidate (equal weights): coverage of the outline matters, not straightness.
    xy = line2d.select_features(labels, on.astype(np.float32), cfg.n_edge_points,
                                replace(cfg.line2d, feature_coherence=0.0))
    x, y = xy[:, 0], xy[:, 1]
    depth = out.depth[y, x]
    if np.any(depth <= 0):
        raise RuntimeError("template edge point without depth: edge map and depth disagree")
    p_o = (back_project(K, xy.astype(float), depth) - np.array([0.0, 0.0, z_r])) @ R
    th = angle[y, x].astype(float)  # the edge normal's angle; the tangent is perpendicular, in the image plane
    tan_c = np.stack([-np.sin(th), np.cos(th), np.zeros_like(th)], axis=1)
    return p_o, tan_c @ R


def _roll(base_xy: np.ndarray, base_angle: np.ndarray, alpha: float, roi_size: int):
    """Features of a view rolled by ``alpha``: (xy (F, 2) int RoI pixels, labels (F,), kept (F,) bool)."""
    c, s = np.cos(alpha), np.sin(alpha)
    # Image x right, y down: rolling the camera frame by exp(α e_z) rotates pixels by the same matrix.
    x = c * base_xy[:, 0] - s * base_xy[:, 1]
    y = s * base_xy[:, 0] + c * base_xy[:, 1]
    centre = (roi_size - 1) / 2.0
    xi = np.floor(x + centre + 0.5).astype(np.int64)
    yi = np.floor(y + centre + 0.5).astype(np.int64)
    kept = (xi >= 0) & (xi < roi_size) & (yi >= 0) & (yi < roi_size)
    theta = (base_angle + alpha) % np.pi
    lab = np.floor(theta / (np.pi / line2d.N_BINS) + 0.5).astype(np.int64) % line2d.N_BINS
    return np.stack([xi, yi], axis=1), lab, kept


def _progress(enabled: bool):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    return Progress("[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(),
                    TimeRemainingColumn(), disable=not enabled, transient=False)



def render_templates(model, z_r: float, roi_size: int, config: TemplateConfig, progress: bool = False
                     ) -> tuple[dict[str, np.ndarray], dict]:
    """Render the templates of ``model`` at ``t = [0, 0, z_r]`` (m) into ``roi_size²`` RoIs.

    Returns the arrays of a :class:`~activepose.match.TemplateBank` (see its docstring) and facts of the
    build: ``focal`` (px), ``n_views_kept``, ``render_s`` and ``dense_fraction``.
    """
    z_r, roi_size = float(z_r), int(roi_size)
    if not z_r > 0:
        raise InputError(f"z_r must be > 0 m, got {z_r}")
    if roi_size < 16 or roi_size > 1024:
        raise InputError(f"roi_size must be in [16, 1024], got {roi_size}")
    if z_r <= 0.5 * model.diameter:
        raise InputError(f"z_r = {z_r:.3f} m puts the camera inside the part (diameter {model.diameter:.3f} m)")
    t0 = time.perf_counter()
    focal = config.focal or config.fill * roi_size * z_r / model.diameter
    c = (roi_size - 1) / 2.0
    K = intrinsics(focal, focal, c, c)
    I = config.n_inplane
    R_all, d_all = view_sphere_rotations(config.n_views, I, config.max_polar_deg, return_directions=True)
    R_views, dirs = R_all[::I], d_all[::I]
    spacing = np.sqrt(4.0 * np.pi / config.n_views)
    symmetries = np.asarray(model.symmetries, dtype=np.float64)
    keep = _prune_views(dirs, symmetries, 1.3 * spacing) if config.prune_symmetric else np.ones(len(dirs), bool)
    views = np.flatnonzero(keep)

    from ..render import make_renderer
    from ..render.types import RenderItem

    r = make_renderer(config.renderer, roi_size, roi_size, near=max(z_r - model.diameter, 1e-3),
                      far=z_r + 2.0 * model.diameter)
    F = config.n_features
    base = []
    try:
        r.add_mesh("part", model.mesh)
        with _progress(progress) as bar:
            task = bar.add_task(f"templates {model.name}", total=len(views))
            for v in views:
                T = np.eye(4)
                T[:3, :3] = R_views[v]
                T[2, 3] = z_r
                out = r.render(K, [RenderItem("part", T, 1)])
                base.append(_view_features(out, R_views[v], z_r, K, config))
                bar.advance(task)
    finally:
        r.release()
    t_render = time.perf_counter() - t0

    # In-plane copies from each view's features.
    R_list, off, lab, src, nv, view_idx, roll_idx = [], [], [], [], [], [], []
    points = np.zeros((len(views), F, 3), np.float32)
    P = config.n_edge_points
    edge_pts = np.zeros((len(views), P, 3), np.float32)
    edge_tan = np.zeros((len(views), P, 3), np.float32)
    n_edge = np.zeros(len(views), np.int32)
    counts = np.array([b[4] for b in base], float).reshape(-1, 2)
    for vi, (bxy, bang, p_o, (e_p, e_t), _) in enumerate(base):
        points[vi, :len(p_o)] = p_o
        edge_pts[vi, :len(e_p)], edge_tan[vi, :len(e_t)], n_edge[vi] = e_p, e_t, len(e_p)
        for j in range(I):
            xy, lb, kept = _roll(bxy, bang, 2.0 * np.pi * j / I, roi_size)
            k = np.flatnonzero(kept)
            if len(k) < config.min_features:
                continue
            o = np.zeros((F, 2), np.int16)
            o[:len(k)] = xy[k]
            lab_j = np.zeros(F, np.uint8)
            lab_j[:len(k)] = lb[k]
            s = np.zeros(F, np.uint8)
            s[:len(k)] = k
            R_list.append(R_all[views[vi] * I + j])
            off.append(o)
            lab.append(lab_j)
            src.append(s)
            nv.append(len(k))
            view_idx.append(vi)
            roll_idx.append(j)
    if not R_list:
        raise InputError(f"{model.name}: no template has {config.min_features} features; is the part "
                         f"visible at z_r = {z_r} m with focal {focal:.1f} px?")
    R_c_o = np.stack(R_list)
    view_idx = np.array(view_idx)
    roll_idx = np.array(roll_idx)

    facts = {"focal": float(focal), "n_views_kept": int(len(views)), "render_s": t_render,
             "dense_fraction": float(counts[:, 1].sum() / max(counts[:, 0].sum(), 1.0))}
    arrays = {
        "R_c_o": R_c_o, "offsets": np.stack(off), "labels": np.stack(lab), "n_valid": np.array(nv, np.int32),
        "source": np.stack(src), "view": view_idx.astype(np.int32), "inplane": roll_idx.astype(np.int32),
        "view_dirs": dirs[views], "points_o": points, "symmetries": symmetries,
        "edge_points_o": edge_pts, "edge_tangents_o": edge_tan, "n_edge": n_edge,
    }
    return arrays, facts
