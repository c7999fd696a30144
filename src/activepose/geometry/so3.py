"""The rotation group SO(3): exponential and logarithm maps, Jacobians, distances.

Every function is batched over leading dimensions: a rotation vector has shape ``(..., 3)``
and a rotation matrix ``(..., 3, 3)``. Small-angle (θ→0) and near-π branches use series or
eigen-decomposition-free formulas so that results stay accurate to machine precision.
"""

from __future__ import annotations

import numpy as np

from activepose.errors import InputError

__all__ = [
    "hat",
    "vee",
    "exp",
    "log",
    "right_jacobian",
    "right_jacobian_inv",
    "angle_between",
    "project_to_so3",
    "is_rotation",
    "check_rotation",
    "random_rotation",
]

_SMALL = 1e-6  # below this angle the Taylor series are exact to double precision


def hat(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix of ``w``: ``hat(w) @ v == cross(w, v)``. ``(..., 3) -> (..., 3, 3)``."""
    w = np.asarray(w, dtype=float)
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1] = -w[..., 2]
    out[..., 0, 2] = w[..., 1]
    out[..., 1, 0] = w[..., 2]
    out[..., 1, 2] = -w[..., 0]
    out[..., 2, 0] = -w[..., 1]
    out[..., 2, 1] = w[..., 0]
    return out


def vee(W: np.ndarray) -> np.ndarray:
    """Inverse of :func:`hat` (antisymmetric part only). ``(..., 3, 3) -> (..., 3)``."""
    W = np.asarray(W, dtype=float)
    return 0.5 * np.stack(
        [W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]], axis=-1
    )


def _theta(w: np.ndarray) -> np.ndarray:
    return np.linalg.norm(w, axis=-1)


def _one_minus_cos_over_sq(th: np.ndarray) -> np.ndarray:
    # (1 - cos θ)/θ² written as 2 sin²(θ/2)/θ²: the direct form cancels catastrophically for small θ.
    s = np.sin(0.5 * th)
    return 2.0 * s * s / (th * th)


def exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: rotation vector ``(..., 3)`` (rad) to rotation matrix ``(..., 3, 3)``."""
    w = np.asarray(w, dtype=float)
    th = _theta(w)[..., None, None]
    small = th < _SMALL
    th_safe = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(th_safe) / th_safe)
    b = np.where(small, 0.5 - th**2 / 24.0, _one_minus_cos_over_sq(th_safe))
    W = hat(w)
    return np.eye(3) + a * W + b * (W @ W)


def log(R: np.ndarray) -> np.ndarray:
    """Rotation matrix ``(..., 3, 3)`` to rotation vector ``(..., 3)`` with angle in ``[0, π]``.

    Near π the antisymmetric part vanishes, so the axis is read from the symmetric part
    ``(R + Rᵀ)/2 = cos θ I + (1 - cos θ) n nᵀ`` and its sign from the (small) antisymmetric part.
    """
    R = np.asarray(R, dtype=float)
    tr = np.trace(R, axis1=-2, axis2=-1)
    cos = np.clip((tr - 1.0) / 2.0, -1.0, 1.0)
    v = vee(R)  # = sin θ · n
    sin = np.linalg.norm(v, axis=-1)
    th = np.arctan2(sin, cos)  # accurate at both ends, unlike arccos
    out = np.empty(R.shape[:-2] + (3,))

    small = th < 1e-4
    near_pi = th > np.pi - 1e-3
    mid = ~(small | near_pi)

    # Small: θ/sin θ ≈ 1 + θ²/6.
    out[small] = v[small] * (1.0 + th[small, None] ** 2 / 6.0)
    out[mid] = v[mid] * (th[mid] / sin[mid])[:, None]
    if np.any(near_pi):
        Rp = R[near_pi]
        S = 0.5 * (Rp + np.swapaxes(Rp, -1, -2))
        one_minus_cos = 1.0 - cos[near_pi]
        nn = (S - cos[near_pi, None, None] * np.eye(3)) / one_minus_cos[:, None, None]  # = n nᵀ
        diag = np.clip(np.diagonal(nn, axis1=-2, axis2=-1), 0.0, None)
        k = np.argmax(diag, axis=-1)
        idx = np.arange(len(k))
        n = nn[idx, k, :] / np.sqrt(diag[idx, k])[:, None]
        # Fix the sign with the antisymmetric part when it carries any information.
        sgn = np.sign(np.einsum("ij,ij->i", n, v[near_pi]))
        sgn[sgn == 0] = 1.0
        n = n * sgn[:, None]
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        out[near_pi] = n * th[near_pi, None]
    return out


def right_jacobian(w: np.ndarray) -> np.ndarray:
    """Right Jacobian ``J_r(w)``: ``exp(w + δ) ≈ exp(w) exp(J_r(w) δ)``. ``(..., 3) -> (..., 3, 3)``."""
    w = np.asarray(w, dtype=float)
    th = _theta(w)[..., None, None]
    small = th < 1e-4
    th_safe = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th**2 / 24.0, _one_minus_cos_over_sq(th_safe))
    b = np.where(small, 1.0 / 6.0 - th**2 / 120.0, (th_safe - np.sin(th_safe)) / th_safe**3)
    W = hat(w)
    return np.eye(3) - a * W + b * (W @ W)


def right_jacobian_inv(w: np.ndarray) -> np.ndarray:
    """Inverse right Jacobian ``J_r⁻¹(w)``, the Jacobian of ``log`` on the right. ``(..., 3) -> (..., 3, 3)``.

    Singular at θ = 2π only; well defined on the principal branch ``θ ≤ π``.
    """
    w = np.asarray(w, dtype=float)
    th = _theta(w)[..., None, None]
    small = th < 1e-4
    th_safe = np.where(small, 1.0, th)
    # (1 + cos θ)/(2θ sin θ) == cot(θ/2)/(2θ); the half-angle form keeps full precision near π,
    # where 1 + cos θ is pure rounding noise.
    half = 0.5 * th_safe
    c = np.where(
        small,
        1.0 / 12.0 + th**2 / 720.0,
        1.0 / th_safe**2 - np.cos(half) / (2.0 * th_safe * np.sin(half)),
    )
    W = hat(w)
    return np.eye(3) + 0.5 * W + c * (W @ W)


def angle_between(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Geodesic angle (rad, in ``[0, π]``) between rotations; broadcasts ``(..., 3, 3)``."""
    R_a = np.asarray(R_a, dtype=float)
    R_b = np.asarray(R_b, dtype=float)
    # arccos of the trace alone loses half the digits near 0 (angles below ~1e-8 read as 0);
    # atan2(sin, cos) with sin from the antisymmetric part is accurate over all of [0, π].
    R_ab = np.swapaxes(R_a, -1, -2) @ R_b
    tr = np.trace(R_ab, axis1=-2, axis2=-1)
    cos = np.clip((tr - 1.0) / 2.0, -1.0, 1.0)
    sin = np.linalg.norm(vee(R_ab), axis=-1)
    return np.arctan2(sin, cos)


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Closest rotation (Frobenius norm) to a near-rotation matrix ``(..., 3, 3)``, via SVD."""
    M = np.asarray(M, dtype=float)
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    D = np.ones(M.shape[:-2] + (3,))
    D[..., 2] = d
    return (U * D[..., None, :]) @ Vt


def is_rotation(R: np.ndarray, atol: float = 1e-5) -> np.ndarray:
    """True where ``R`` (``(..., 3, 3)``) is orthonormal with determinant +1 within ``atol``."""
    R = np.asarray(R, dtype=float)
    if R.shape[-2:] != (3, 3):
        return np.zeros(R.shape[:-2], dtype=bool)
    finite = np.all(np.isfinite(R), axis=(-2, -1))
    Rs = np.where(finite[..., None, None], R, 0.0)
    orth = np.all(np.abs(np.swapaxes(Rs, -1, -2) @ Rs - np.eye(3)) < atol, axis=(-2, -1))
    det = np.abs(np.linalg.det(Rs) - 1.0) < atol
    return finite & orth & det


def check_rotation(R: np.ndarray, name: str = "R", atol: float = 1e-5) -> np.ndarray:
    """Return ``R`` as float array after checking every matrix is a rotation; ``InputError`` otherwise."""
    R = np.asarray(R, dtype=float)
    if R.ndim < 2 or R.shape[-2:] != (3, 3):
        raise InputError(f"{name} must have shape (..., 3, 3), got {R.shape}")
    finite = np.all(np.isfinite(R), axis=(-2, -1))
    if not np.all(finite):
        n_bad = int(np.size(finite) - np.count_nonzero(finite))
        raise InputError(f"{name} (shape {R.shape}) contains NaN or infinite values in {n_bad} matrices")
    ok = np.asarray(is_rotation(R, atol))
    if not np.all(ok):
        bad = tuple(int(i) for i in np.argwhere(~ok)[0]) if ok.ndim else ()
        Rb = R[bad]
        where = f" at index {bad}" if bad else ""
        raise InputError(
            f"{name} (shape {R.shape}) is not a rotation matrix{where}: det={np.linalg.det(Rb):.6f}, "
            f"|RᵀR - I|max={np.abs(Rb.T @ Rb - np.eye(3)).max():.2e}"
        )
    return R


def random_rotation(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Uniformly distributed rotations (Haar measure) from unit quaternions: ``(3, 3)`` or ``(n, 3, 3)``."""
    q = rng.normal(size=(1 if n is None else n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    R = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    ).reshape(-1, 3, 3)
    return R[0] if n is None else R
