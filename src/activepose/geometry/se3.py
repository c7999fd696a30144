"""Rigid transforms SE(3) as homogeneous ``(..., 4, 4)`` matrices.

Naming follows DESIGN.md §2: ``T_a_b`` maps points from frame ``b`` to frame ``a``
(``p_a = T_a_b @ p_b``), units are metres and radians. Every function is batched over
leading dimensions, which broadcast.

Tangent vectors are ``xi = [rho, phi]`` (translation part first, then rotation vector), with
``se3_exp(xi) = [[exp(phi), V(phi) rho], [0, 1]]`` and ``V`` the left Jacobian of SO(3).
"""

from __future__ import annotations

import numpy as np

from activepose.errors import InputError

from . import so3

__all__ = [
    "make_T",
    "inv_T",
    "transform_points",
    "check_T",
    "check_point",
    "se3_exp",
    "se3_log",
    "pose_error",
]

_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Homogeneous transform from rotation ``R (..., 3, 3)`` and translation ``t (..., 3)``.

    Leading dimensions broadcast, so one ``R`` with many ``t`` (or the reverse) works.
    Returns ``(..., 4, 4)``. ``R`` is not checked to be a rotation (see :func:`check_T`).
    """
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    if R.ndim < 2 or R.shape[-2:] != (3, 3):
        raise InputError(f"R must have shape (..., 3, 3), got {R.shape}")
    if t.ndim < 1 or t.shape[-1] != 3:
        raise InputError(f"t must have shape (..., 3), got {t.shape}")
    try:
        batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    except ValueError:
        raise InputError(
            f"R {R.shape} and t {t.shape} have leading dimensions that do not broadcast"
        ) from None
    T = np.zeros(batch + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms ``(..., 4, 4)`` in closed form ``[Rᵀ, -Rᵀ t]``.

    Exact only for rigid transforms; a general matrix inverse would hide a non-rotation block.
    """
    T = np.asarray(T, dtype=float)
    if T.ndim < 2 or T.shape[-2:] != (4, 4):
        raise InputError(f"T must have shape (..., 4, 4), got {T.shape}")
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_T(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def transform_points(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply ``T (4, 4)`` or ``(..., 4, 4)`` to points ``p (..., N, 3)``, ``(N, 3)`` or ``(3,)``.

    The leading dimensions of ``T`` and of ``p`` without its point axis broadcast: ``T (K, 4, 4)``
    with ``p (N, 3)`` gives ``(K, N, 3)``. A single point ``(3,)`` gives ``(..., 3)``.
    """
    T = np.asarray(T, dtype=float)
    p = np.asarray(p, dtype=float)
    if T.ndim < 2 or T.shape[-2:] != (4, 4):
        raise InputError(f"T must have shape (4, 4) or (..., 4, 4), got {T.shape}")
    if p.ndim < 1 or p.shape[-1] != 3:
        raise InputError(f"p must have shape (..., N, 3), (N, 3) or (3,), got {p.shape}")
    single = p.ndim == 1
    if single:
        p = p[None, :]
    try:
        np.broadcast_shapes(T.shape[:-2], p.shape[:-2])
    except ValueError:
        raise InputError(
            f"T {T.shape} and p {p.shape} have leading dimensions that do not broadcast"
        ) from None
    out = np.einsum("...ij,...nj->...ni", T[..., :3, :3], p) + T[..., None, :3, 3]
    return out[..., 0, :] if single else out


def check_point(p, name: str = "p") -> np.ndarray:
    """``p`` as a ``(3,)`` float array (``None``: the origin) after checking it is 3 finite numbers;
    ``InputError`` naming ``name`` otherwise."""
    if p is None:
        return np.zeros(3)
    out = np.asarray(p, dtype=float).reshape(-1)
    if out.shape != (3,) or not np.all(np.isfinite(out)):
        raise InputError(f"{name} must be 3 finite numbers, got {p!r}")
    return out


def check_T(T: np.ndarray, name: str = "T", atol: float = 1e-5) -> np.ndarray:
    """Return ``T`` as a float array after checking it holds rigid transforms ``(..., 4, 4)``.

    Checks shape, finiteness, that the rotation block is a rotation (within ``atol``) and that
    the last row is ``[0, 0, 0, 1]``. Raises ``InputError`` naming ``name`` and the problem.
    """
    T = np.asarray(T, dtype=float)
    if T.ndim < 2 or T.shape[-2:] != (4, 4):
        raise InputError(f"{name} must have shape (..., 4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise InputError(f"{name} (shape {T.shape}) contains NaN or infinite values")
    bad_row = np.any(np.abs(T[..., 3, :] - _LAST_ROW) > atol, axis=-1)
    if np.any(bad_row):
        idx = tuple(int(i) for i in np.argwhere(bad_row)[0]) if bad_row.ndim else ()
        raise InputError(
            f"{name} (shape {T.shape}) last row must be [0, 0, 0, 1], got {T[idx][3].tolist()}"
            + (f" at index {idx}" if idx else "")
        )
    so3.check_rotation(T[..., :3, :3], name=f"{name}[..., :3, :3]", atol=atol)
    return T


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Exponential map ``xi = [rho, phi] (..., 6) -> T (..., 4, 4)``.

    ``R = exp(phi)`` and ``t = V(phi) rho`` with ``V = J_l(phi) = J_r(-phi)``.
    """
    xi = np.asarray(xi, dtype=float)
    if xi.ndim < 1 or xi.shape[-1] != 6:
        raise InputError(f"xi must have shape (..., 6), got {xi.shape}")
    rho, phi = xi[..., :3], xi[..., 3:]
    V = so3.right_jacobian(-phi)
    return make_T(so3.exp(phi), np.einsum("...ij,...j->...i", V, rho))


def se3_log(T: np.ndarray) -> np.ndarray:
    """Logarithm ``T (..., 4, 4) -> xi = [rho, phi] (..., 6)``, rotation angle in ``[0, π]``.

    ``rho = V(phi)⁻¹ t`` with ``V⁻¹ = J_l⁻¹(phi) = J_r⁻¹(-phi)``, finite on the whole principal branch.
    """
    T = np.asarray(T, dtype=float)
    if T.ndim < 2 or T.shape[-2:] != (4, 4):
        raise InputError(f"T must have shape (..., 4, 4), got {T.shape}")
    phi = so3.log(T[..., :3, :3])
    rho = np.einsum("...ij,...j->...i", so3.right_jacobian_inv(-phi), T[..., :3, 3])
    return np.concatenate([rho, phi], axis=-1)


def pose_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation angle (rad, ``[0, π]``) and translation distance between poses ``(..., 4, 4)``.

    Both are measured in the frame the poses map into (e.g. ``T_w_o`` estimates vs ground truth:
    world-frame distance between object origins). Leading dimensions broadcast.
    """
    T_a = np.asarray(T_a, dtype=float)
    T_b = np.asarray(T_b, dtype=float)
    for name, T in (("T_a", T_a), ("T_b", T_b)):
        if T.ndim < 2 or T.shape[-2:] != (4, 4):
            raise InputError(f"{name} must have shape (..., 4, 4), got {T.shape}")
    angle = so3.angle_between(T_a[..., :3, :3], T_b[..., :3, :3])
    dist = np.linalg.norm(T_a[..., :3, 3] - T_b[..., :3, 3], axis=-1)
    return angle, dist
