"""Pictures of pose estimates in the style of the paper's figures.

Each estimate's model outline is drawn on a dimmed copy of the image: green where the estimate is
correct, red where it is wrong and yellow where no ground truth decides (``"unknown"``). The
outline is that of the estimate's *full* silhouette, ignoring occlusion by other estimates or the
bin, so that a wrong pose shows its whole misplaced shape.
"""

from __future__ import annotations

import io
import logging
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from activepose.errors import InputError

from ..geometry.camera import check_K
from ..io import atomic_write_bytes

__all__ = ["STATUS_COLORS", "pose_contours", "draw_overlay", "save_overlay_grid"]

log = logging.getLogger(__name__)

STATUS_COLORS: dict[str, tuple[int, int, int]] = {
    "correct": (0, 230, 0),
    "wrong": (255, 30, 30),
    "unknown": (255, 220, 0),
}
"""RGB colour of the outline per estimate status."""

_NEAR, _FAR = 0.005, 20.0


def _check_poses(T_c_o) -> np.ndarray:
    T = np.asarray(T_c_o, dtype=float)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise InputError(f"T_c_o must have shape (M, 4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise InputError(f"T_c_o (shape {T.shape}) contains NaN or infinite values")
    return T


def _check_K33(K) -> np.ndarray:
    K = check_K(K)
    if K.shape != (3, 3):
        raise InputError(f"K must have shape (3, 3), got {K.shape}")
    return K


def _check_size(size) -> tuple[int, int]:
    try:
        H, W = (int(s) for s in size)
    except (TypeError, ValueError):
        raise InputError(f"size must be (H, W), got {size!r}") from None
    if H <= 0 or W <= 0:
        raise InputError(f"size must be positive (H, W), got {(H, W)}")
    return H, W


def _check_image(image) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise InputError(f"image must be (H, W, 3) uint8, got shape {image.shape} dtype {image.dtype}")
    return image


def _silhouettes_rendered(renderer, model, T: np.ndarray, K: np.ndarray) -> np.ndarray:
    from .types import RenderItem

    key = "part:" + model.model_hash  # the key synth/ and nbv/ use, so a shared renderer reuses the upload
    if not renderer.has_mesh(key):
        renderer.add_mesh(key, model.mesh)
    items = [RenderItem(key, T[i], i + 1) for i in range(len(T))]
    return np.asarray(renderer.render_masks(K, items), dtype=bool)


def _silhouettes_projected(model, T: np.ndarray, K: np.ndarray, H: int, W: int) -> np.ndarray:
    """Silhouettes by filling every projected mesh triangle (no depth test is needed for a mask)."""
    from PIL import Image, ImageDraw

    verts = np.asarray(model.mesh.vertices, dtype=float)
    faces = np.asarray(model.mesh.faces)
    out = np.zeros((len(T), H, W), dtype=bool)
    for i, T_i in enumerate(T):
        p = verts @ T_i[:3, :3].T + T_i[:3, 3]
        # Triangles crossing the near plane would project through infinity; dropping them only
        # loses parts of an object that touches the camera.
        front = (p[faces, 2] > _NEAR).all(axis=1)
        if not front.any():
            continue
        uv = p[:, :2] / np.where(p[:, 2:] > _NEAR, p[:, 2:], 1.0) @ K[:2, :2].T + K[:2, 2]
        img = Image.new("1", (W, H), 0)
        draw = ImageDraw.Draw(img)
        for tri in uv[faces[front]]:
            draw.polygon([tuple(q) for q in tri], fill=1, outline=1)
        out[i] = np.asarray(img, dtype=bool)
    return out


def _outline(sil: np.ndarray, thickness: int) -> np.ndarray:
    """Band of ``thickness`` px straddling the silhouette's boundary, (H, W) bool."""
    from scipy import ndimage

    out = np.zeros_like(sil)
    ys, xs = np.nonzero(sil)
    if len(ys) == 0:
        return out
    inner = (thickness + 1) // 2
    outer = thickness - inner
    pad = outer + 1
    y0, y1 = max(ys.min() - pad, 0), min(ys.max() + pad + 1, sil.shape[0])
    x0, x1 = max(xs.min() - pad, 0), min(xs.max() + pad + 1, sil.shape[1])
    crop = sil[y0:y1, x0:x1]
    # border_value=1: where the silhouette runs off the image, the frame edge is not the part's outline.
    band = crop & ~ndimage.binary_erosion(crop, iterations=inner, border_value=1)
    if outer > 0:
        band |= ndimage.binary_dilation(crop, iterations=outer) & ~crop
    out[y0:y1, x0:x1] = band
    return out


def pose_contours(model, T_c_o, K, size, renderer=None, thickness: int = 2) -> np.ndarray:
    """Outline masks of ``model`` placed at each pose: ``(M, H, W)`` bool.

    Args:
        model: :class:`~activepose.objects.ObjectModel` (metres).
        T_c_o: ``(M, 4, 4)`` object-to-camera poses.
        K: ``(3, 3)`` OpenCV intrinsics.
        size: ``(H, W)`` image size in pixels.
        renderer: a renderer from :func:`activepose.render.make_renderer` of size ``W × H`` to reuse;
            by default one is made (GL, else TinyRenderer) and released again. Without any renderer
            the projected mesh triangles are filled instead, with a warning.
        thickness: width of the outline in pixels, centred on the silhouette's boundary.

    Each mask is the boundary of that pose's unoccluded silhouette.
    """
    T = _check_poses(T_c_o)
    K = _check_K33(K)
    H, W = _check_size(size)
    if int(thickness) < 1:
        raise InputError(f"thickness must be >= 1 px, got {thickness}")
    if renderer is not None and (renderer.height, renderer.width) != (H, W):
        raise InputError(f"renderer is {renderer.height}x{renderer.width} (H x W) but size is {H}x{W}")
    if len(T) == 0:
        return np.zeros((0, H, W), dtype=bool)
    if renderer is not None:
        sil = _silhouettes_rendered(renderer, model, T, K)
    else:
        from . import make_renderer

        try:
            own = make_renderer("auto", W, H, near=_NEAR, far=_FAR)
        except Exception as e:  # whatever stops both backends, the projected fallback still works
            log.warning("no renderer available (%s); outlining projected mesh triangles instead", e)
            sil = _silhouettes_projected(model, T, K, H, W)
        else:
            try:
                sil = _silhouettes_rendered(own, model, T, K)
            finally:
                own.release()
    return np.stack([_outline(s, int(thickness)) for s in sil])


def _normalise_status(status, M: int) -> list[str]:
    if isinstance(status, (str, bytes)):
        raise InputError(f"status must be a sequence of length M={M}, got the single string {status!r}")
    arr = np.asarray(status, dtype=object)
    if arr.ndim != 1 or len(arr) != M:
        raise InputError(f"status must have shape ({M},) to match T_c_o, got {arr.shape}")
    out = []
    for s in arr:
        if isinstance(s, (bool, np.bool_)):
            out.append("correct" if s else "wrong")
        elif s is None:
            out.append("unknown")
        elif isinstance(s, str) and s in STATUS_COLORS:
            out.append(s)
        else:
            raise InputError(f"status entries must be 'correct', 'wrong', 'unknown', a bool or None; got {s!r}")
    return out


def _dim(image: np.ndarray, dim: float, desaturate: float) -> np.ndarray:
    """Greyed, darkened copy so that the coloured outlines stand out on any image."""
    img = image.astype(np.float32)
    grey = img @ np.array([0.299, 0.587, 0.114], np.float32)
    img = (1.0 - desaturate) * img + desaturate * grey[..., None]
    return np.clip(img * dim, 0, 255).astype(np.uint8)


def draw_overlay(image, model, T_c_o, K, status, labels: Sequence[str] | None = None, *, renderer=None,
                 thickness: int = 2, dim: float = 0.6, desaturate: float = 0.7,
                 colors: dict[str, tuple[int, int, int]] | None = None) -> np.ndarray:
    """The image, dimmed and greyed, with each estimate's outline in the colour of its status.

    Args:
        image: ``(H, W, 3)`` uint8 RGB.
        model, T_c_o ``(M, 4, 4)``, K ``(3, 3)``, renderer, thickness: as in :func:`pose_contours`.
        status: ``(M,)`` of ``"correct"``, ``"wrong"``, ``"unknown"``, or bools (``True`` = correct);
            ``None`` entries are unknown.
        labels: optional ``(M,)`` strings written at each object's projected origin.
        dim: brightness factor of the background image, in [0, 1].
        desaturate: 0 keeps the colours, 1 turns the background fully grey.
        colors: overrides of :data:`STATUS_COLORS`.

    Returns:
        ``(H, W, 3)`` uint8. Later estimates are drawn over earlier ones where outlines cross.
    """
    image = _check_image(image)
    T = _check_poses(T_c_o)
    K = _check_K33(K)
    M = len(T)
    st = _normalise_status(status, M)
    if labels is not None:
        labels = [str(s) for s in labels]
        if len(labels) != M:
            raise InputError(f"labels must have length M={M} to match T_c_o, got {len(labels)}")
    if not (0.0 <= dim <= 1.0 and 0.0 <= desaturate <= 1.0):
        raise InputError(f"dim and desaturate must lie in [0, 1], got dim={dim}, desaturate={desaturate}")
    palette = {**STATUS_COLORS, **(colors or {})}
    H, W = image.shape[:2]
    out = _dim(image, dim, desaturate)
    if M == 0:
        return out
    contours = pose_contours(model, T, K, (H, W), renderer=renderer, thickness=thickness)
    for c, s in zip(contours, st, strict=True):
        out[c] = palette[s]
    if labels is not None:
        out = _draw_labels(out, T, K, labels, [palette[s] for s in st])
    return out


def _draw_labels(out: np.ndarray, T: np.ndarray, K: np.ndarray, labels: list[str], fills) -> np.ndarray:
    from PIL import Image, ImageDraw, ImageFont

    img = Image.fromarray(out)
    draw = ImageDraw.Draw(img)
    font = ImageFont.load_default()  # built into Pillow: no font file, works offline
    H, W = out.shape[:2]
    for T_i, text, fill in zip(T, labels, fills, strict=True):
        z = T_i[2, 3]
        if not text or z <= _NEAR:
            continue
        u, v = T_i[:2, 3] / z @ K[:2, :2].T + K[:2, 2]
        if not (-0.5 <= u < W - 0.5 and -0.5 <= v < H - 0.5):
            continue
        l, t, r, b = draw.textbbox((0, 0), text, font=font)
        x, y = u - (l + r) / 2, v - (t + b) / 2
        # A dark box keeps light text readable on bright parts and across outlines.
        draw.rectangle((x + l - 1, y + t - 1, x + r, y + b), fill=(0, 0, 0))
        draw.text((x, y), text, fill=tuple(int(c) for c in fill), font=font)
    return np.asarray(img, dtype=np.uint8).copy()


def save_overlay_grid(images: Sequence[np.ndarray], path: str | os.PathLike, columns: int = 3,
                      titles: Sequence[str] | None = None, pad: int = 4,
                      background: tuple[int, int, int] = (255, 255, 255)) -> Path:
    """Tile ``images`` (each ``(H_i, W_i, 3)`` uint8) row by row into one PNG at ``path``.

    Cells are as large as the largest image, which is centred in its cell; ``titles`` (one per
    image) are written above each cell. The file is written atomically; returns its path.
    """
    from PIL import Image, ImageDraw, ImageFont

    images = list(images)
    if not images:
        raise InputError("save_overlay_grid needs at least one image, got none")
    for i, im in enumerate(images):
        im = np.asarray(im)
        if im.ndim != 3 or im.shape[2] != 3 or im.dtype != np.uint8:
            raise InputError(f"images[{i}] must be (H, W, 3) uint8, got shape {im.shape} dtype {im.dtype}")
    if int(columns) < 1:
        raise InputError(f"columns must be >= 1, got {columns}")
    if titles is not None:
        titles = [str(t) for t in titles]
        if len(titles) != len(images):
            raise InputError(f"titles has length {len(titles)} but there are {len(images)} images")
    font = ImageFont.load_default()
    scratch = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    title_h = 0
    if titles is not None:
        title_h = max(scratch.textbbox((0, 0), t or " ", font=font)[3] for t in titles) + pad
    cols = min(int(columns), len(images))
    rows = -(-len(images) // cols)
    ch = max(np.asarray(im).shape[0] for im in images)
    cw = max(np.asarray(im).shape[1] for im in images)
    grid = Image.new("RGB", (cols * cw + (cols + 1) * pad, rows * (ch + title_h) + (rows + 1) * pad),
                     tuple(background))
    draw = ImageDraw.Draw(grid)
    ink = (0, 0, 0) if np.dot(background, (0.299, 0.587, 0.114)) > 127 else (255, 255, 255)
    for i, im in enumerate(images):
        im = np.asarray(im)
        r, c = divmod(i, cols)
        x = pad + c * (cw + pad)
        y = pad + r * (ch + title_h + pad)
        if titles is not None:
            draw.text((x, y), titles[i], fill=ink, font=font)
        grid.paste(Image.fromarray(im), (x + (cw - im.shape[1]) // 2, y + title_h + (ch - im.shape[0]) // 2))
    buf = io.BytesIO()
    grid.save(buf, format="PNG")
    return atomic_write_bytes(path, buf.getvalue())
