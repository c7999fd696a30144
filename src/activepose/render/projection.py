"""OpenGL projection matrices that reproduce the OpenCV pinhole convention exactly.

OpenCV puts pixel (0, 0) at the *centre* of the top-left pixel; OpenGL's window coordinates put
pixel centres at half-integers. Mapping ``u = fx x/z + cx`` onto NDC therefore needs
``cx + 0.5`` (and likewise for y). We build the matrix directly in OpenCV camera coordinates
(z forward, y down) so no axis flip of the model-view is needed; the read-back image is flipped
vertically once.
"""

from __future__ import annotations

import numpy as np

__all__ = ["gl_projection_from_K"]


def gl_projection_from_K(K: np.ndarray, width: int, height: int, near: float, far: float,
                         pixel_offset: tuple[float, float] = (0.5, 0.5)) -> np.ndarray:
    """(4, 4) clip-from-camera matrix for OpenCV camera coordinates; row-major numpy.

    ``pixel_offset`` is added to the principal point: (0.5, 0.5) for real OpenGL; pybullet's
    TinyRenderer rasterises with another pixel origin and needs (0, 1) (measured, see tests).

    ``clip = P @ [x, y, z, 1]`` with ``w_clip = z``; after the GL viewport transform and a vertical
    flip of the read-back image, a point projects onto pixel ``(fx x/z + cx, fy y/z + cy)``.
    """
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * fx / width
    P[0, 1] = 2.0 * s / width
    P[0, 2] = 2.0 * (cx + pixel_offset[0]) / width - 1.0
    P[1, 1] = -2.0 * fy / height
    P[1, 2] = 1.0 - 2.0 * (cy + pixel_offset[1]) / height
    P[2, 2] = (far + near) / (far - near)
    P[2, 3] = -2.0 * far * near / (far - near)
    P[3, 2] = 1.0
    return P
