"""Rotation matrices and Euler angles in the BVH convention.

Pure math, vectorised over any leading axes, float64 inside.

Convention: Euler angles are *intrinsic* and applied in the listed order, as in BVH files. For the
order ``"XYZ"`` and angles ``(x, y, z)`` the rotation is ``R = Rx(x) · Ry(y) · Rz(z)``, with the
elementary matrices of right-handed rotations about the coordinate axes (column vectors,
``v' = R v``). ``angles[..., k]`` is always the angle about axis ``order[k]``.
"""

from __future__ import annotations

import numpy as np

#: The six Tait-Bryan orders (three distinct axes) a BVH joint may declare.
EULER_ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")

_AXIS_INDEX = {"X": 0, "Y": 1, "Z": 2}

# Below this value of |cos(middle angle)| the first and last axes are parallel (gimbal lock):
# only their combined angle is defined, so the last angle is set to 0.
_GIMBAL_EPS = 1e-12


def _order_indices(order: str) -> tuple[int, int, int]:
    if order not in EULER_ORDERS:
        raise ValueError(f"Euler order must be one of {', '.join(EULER_ORDERS)}, got {order!r}")
    i, j, k = (_AXIS_INDEX[a] for a in order)
    return i, j, k


def _order_sign(i: int, j: int, k: int) -> float:
    """+1 when (i, j, k) is a cyclic (even) permutation of (0, 1, 2), -1 otherwise."""
    return 1.0 if (j - i) % 3 == 1 else -1.0


def elementary_matrix(angles: np.ndarray, axis: str, *, degrees: bool = True) -> np.ndarray:
    """Rotation matrices about one coordinate axis.

    Parameters
    ----------
    angles : np.ndarray, shape (...)
        Rotation angles (right-handed about ``axis``).
    axis : {"X", "Y", "Z"}
    degrees : bool
        Whether ``angles`` are in degrees (else radians).

    Returns
    -------
    np.ndarray, shape (..., 3, 3), float64
    """
    if axis not in _AXIS_INDEX:
        raise ValueError(f"axis must be 'X', 'Y' or 'Z', got {axis!r}")
    a = np.asarray(angles, dtype=np.float64)
    if degrees:
        a = np.deg2rad(a)
    c, s = np.cos(a), np.sin(a)
    i = _AXIS_INDEX[axis]
    j, k = (i + 1) % 3, (i + 2) % 3
    out = np.zeros((*a.shape, 3, 3), dtype=np.float64)
    out[..., i, i] = 1.0
    out[..., j, j] = c
    out[..., k, k] = c
    out[..., j, k] = -s
    out[..., k, j] = s
    return out


def euler_to_matrix(angles: np.ndarray, order: str, *, degrees: bool = True) -> np.ndarray:
    """Rotation matrices from intrinsic Euler angles (BVH convention).

    Parameters
    ----------
    angles : np.ndarray, shape (..., 3)
        ``angles[..., k]`` is the angle about axis ``order[k]``.
    order : str
        One of ``"XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"``; the rotation is
        ``R = R_order[0] · R_order[1] · R_order[2]``.
    degrees : bool
        Whether ``angles`` are in degrees (else radians).

    Returns
    -------
    np.ndarray, shape (..., 3, 3), float64
    """
    _order_indices(order)
    a = np.asarray(angles, dtype=np.float64)
    if a.shape[-1:] != (3,):
        raise ValueError(f"angles must have shape (..., 3), got {a.shape}")
    r0 = elementary_matrix(a[..., 0], order[0], degrees=degrees)
    r1 = elementary_matrix(a[..., 1], order[1], degrees=degrees)
    r2 = elementary_matrix(a[..., 2], order[2], degrees=degrees)
    return r0 @ r1 @ r2


def matrix_to_euler(matrices: np.ndarray, order: str, *, degrees: bool = True) -> np.ndarray:
    """Intrinsic Euler angles of rotation matrices, the inverse of :func:`euler_to_matrix`.

    Robust everywhere, gimbal lock included: the last angle is taken from the well-conditioned
    entries, then the first one is solved exactly given it, so ``euler_to_matrix`` of the result
    reproduces the input to rounding even when the middle angle is at ±90°. At exact gimbal lock
    the last angle is 0. Never returns NaN for finite input.

    Parameters
    ----------
    matrices : np.ndarray, shape (..., 3, 3)
        Rotation matrices (use :func:`rotation_project` first on noisy ones).
    order : str
        One of the six orders of :data:`EULER_ORDERS`.
    degrees : bool
        Whether to return degrees (else radians).

    Returns
    -------
    np.ndarray, shape (..., 3), float64
        ``out[..., k]`` is the angle about axis ``order[k]``; the first and last angles lie in
        [-180°, 180°], the middle one in [-90°, 90°].
    """
    i, j, k = _order_indices(order)
    s = _order_sign(i, j, k)
    m = np.asarray(matrices, dtype=np.float64)
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"matrices must have shape (..., 3, 3), got {m.shape}")

    # With R = Ri(a) Rj(b) Rk(c): R[i,k] = s sin b, R[i,i] = cos b cos c, R[i,j] = -s cos b sin c.
    cos_b = np.hypot(m[..., i, i], m[..., i, j])
    b = np.arctan2(s * m[..., i, k], cos_b)
    locked = cos_b < _GIMBAL_EPS
    c = np.where(locked, 0.0, np.arctan2(-s * m[..., i, j], m[..., i, i]))
    # R · Rk(c)^T = Ri(a) Rj(b), whose column j is Ri(a) e_j = cos a e_j + s sin a e_k: both
    # entries are O(1), so a is accurate even when cos b is tiny.
    cc, sc = np.cos(c), np.sin(c)
    # Column j of R · Rk(-c): Rk(-c) e_j = cos c e_j + s sin c e_i.
    col_j = cc[..., None] * m[..., :, j] + (s * sc)[..., None] * m[..., :, i]
    a = np.arctan2(s * col_j[..., k], col_j[..., j])
    out = np.stack([a, b, c], axis=-1)
    return np.rad2deg(out) if degrees else out


def rotation_project(matrices: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (Frobenius norm) of each 3×3 matrix.

    Uses the SVD ``M = U S V^T`` and returns ``U diag(1, 1, det(U V^T)) V^T``, so the result is
    orthonormal with determinant +1 even when ``M`` is a reflection or degenerate.

    Parameters
    ----------
    matrices : np.ndarray, shape (..., 3, 3)

    Returns
    -------
    np.ndarray, shape (..., 3, 3), float64
    """
    m = np.asarray(matrices, dtype=np.float64)
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"matrices must have shape (..., 3, 3), got {m.shape}")
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    d = np.where(d == 0, 1.0, d)
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt


#: Below this value of ``1 − w + w cos θ`` (θ the angle between the two rotations) the closed
#: form of :func:`rotation_lerp` loses digits (the mix is near singular: θ near half a turn), and
#: the SVD projection is used instead.
_LERP_CLOSED_MIN = 0.25


def rotation_lerp(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Nearest rotation to ``(1 − w) a + w b`` of two rotations: :func:`rotation_project` of the
    linear mix, in closed form.

    With ``r = aᵀ b`` a rotation by θ about the axis n, ``(1 − w) I + w r`` turns the plane
    normal to n by φ = atan2(w sin θ, 1 − w + w cos θ) and scales it by
    ρ = |(1 − w) + w e^{iθ}|, leaving n as it is: its nearest rotation (the polar factor) is
    the turn by φ about n, and that of the mix is ``a`` times it. With ``v = sin θ · n`` (from
    the antisymmetric part of r) and ``c = 1 − w + w cos θ`` the turn is
    ``I + (w / ρ) [v]× + w² / (ρ (ρ + c)) [v]×²``, which needs no division by sin θ. Where
    ``c < 0.25`` (θ near half a turn, where the mix is near singular) the SVD is used instead.
    The result is the SVD projection's rotation to rounding (1e-15 rad), about six times faster.

    Parameters
    ----------
    a, b : np.ndarray, shape (..., 3, 3)
        Rotation matrices.
    w : np.ndarray, shape (...) or broadcastable
        Weights of ``b``, in [0, 1].

    Returns
    -------
    np.ndarray, shape (..., 3, 3), float64
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape[-2:] != (3, 3) or b.shape != a.shape:
        raise ValueError(f"a and b must have one shape (..., 3, 3), got {a.shape} and {b.shape}")
    shape = a.shape
    w = np.broadcast_to(np.asarray(w, dtype=np.float64), shape[:-2]).reshape(-1)
    a = a.reshape(-1, 3, 3)
    b = b.reshape(-1, 3, 3)
    r = (np.swapaxes(a, -1, -2) @ b).reshape(-1, 9)
    # cos θ from the trace, v = sin θ · n from the antisymmetric part
    cos = (r[:, 0] + r[:, 4] + r[:, 8] - 1.0) / 2.0
    v0, v1, v2 = (r[:, 7] - r[:, 5]) / 2.0, (r[:, 2] - r[:, 6]) / 2.0, (r[:, 3] - r[:, 1]) / 2.0
    c = 1.0 - w + w * cos
    closed = c >= _LERP_CLOSED_MIN
    c = np.where(closed, c, 1.0)  # the others are projected below
    s2 = v0 * v0 + v1 * v1 + v2 * v2
    rho = np.sqrt(c * c + w * w * s2)
    f = w / rho
    g = w * w / (rho * (rho + c))
    # I + f [v]× + g [v]×², with [v]×² = v vᵀ − |v|² I
    diag = 1.0 - g * s2
    g01, g02, g12 = g * v0 * v1, g * v0 * v2, g * v1 * v2
    turn = np.stack(
        (
            diag + g * v0 * v0, g01 - f * v2, g02 + f * v1,
            g01 + f * v2, diag + g * v1 * v1, g12 - f * v0,
            g02 - f * v1, g12 + f * v0, diag + g * v2 * v2,
        ),
        axis=-1,
    )  # fmt: skip
    out = a @ turn.reshape(-1, 3, 3)
    if not np.all(closed):
        far = ~closed
        wf = w[far][:, None, None]
        out[far] = rotation_project((1.0 - wf) * a[far] + wf * b[far])
    return out.reshape(shape)


def rotation_angle(a: np.ndarray, b: np.ndarray, *, degrees: bool = True) -> np.ndarray:
    """Angle of the relative rotation between two stacks of rotation matrices.

    Parameters
    ----------
    a, b : np.ndarray, shape (..., 3, 3)

    Returns
    -------
    np.ndarray, shape (...)
        ``arccos((tr(aᵀ b) − 1) / 2)``, in degrees by default.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    cos = (np.einsum("...ij,...ij->...", a, b) - 1.0) / 2.0
    angle = np.arccos(np.clip(cos, -1.0, 1.0))
    return np.degrees(angle) if degrees else angle
