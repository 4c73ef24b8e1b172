"""Forward kinematics of a joint tree: local rotations and offsets to global rotations/positions.

Pure math, vectorised over any leading (time) axes, float64 inside. Conventions follow BVH:
column vectors, a child's global rotation is ``G_child = G_parent · L_child`` and its position is
``p_child = p_parent + G_parent · offset_child``. The root's position is its translation when one
is given (BVH root position channels are absolute), otherwise its offset.
"""

from __future__ import annotations

import numpy as np


def _parents_check(parents: np.ndarray) -> np.ndarray:
    p = np.asarray(parents, dtype=np.int64)
    if p.ndim != 1 or p.size == 0:
        raise ValueError(f"parents must be a non-empty 1-D array, got shape {p.shape}")
    bad = [j for j, q in enumerate(p) if q >= j or q < -1]
    if bad:
        raise ValueError(
            f"each parent must come before its child (or be -1 for a root); joints {bad} do not"
        )
    return p


def forward_kinematics_rotations(*, parents: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    """Global rotations from local ones.

    Parameters
    ----------
    parents : np.ndarray, shape (J,)
        Parent index per joint, -1 for a root; every parent comes before its children.
    rotations : np.ndarray, shape (..., J, 3, 3)
        Local rotation of each joint relative to its parent.

    Returns
    -------
    np.ndarray, shape (..., J, 3, 3), float64
        Rotation of each joint's frame relative to the world.
    """
    p = _parents_check(parents)
    rot = np.asarray(rotations, dtype=np.float64)
    if rot.shape[-3:] != (p.size, 3, 3):
        raise ValueError(f"rotations must have shape (..., {p.size}, 3, 3), got {rot.shape}")
    out = np.empty_like(rot)
    for j, q in enumerate(p):
        out[..., j, :, :] = rot[..., j, :, :] if q < 0 else out[..., q, :, :] @ rot[..., j, :, :]
    return out


def forward_kinematics(
    *,
    parents: np.ndarray,
    offsets: np.ndarray,
    rotations: np.ndarray,
    root_positions: np.ndarray | None = None,
) -> np.ndarray:
    """Global joint positions.

    Parameters
    ----------
    parents : np.ndarray, shape (J,)
        Parent index per joint, -1 for a root; every parent comes before its children.
    offsets : np.ndarray, shape (J, 3)
        Each joint's offset from its parent, in the parent's frame (cm for BEAT).
    rotations : np.ndarray, shape (..., J, 3, 3)
        Local rotations (for example ``T`` frames: shape (T, J, 3, 3)).
    root_positions : np.ndarray, shape (..., 3), optional
        World position of the root(s) per frame (a BVH root's position channels). When omitted,
        a root sits at its own offset.

    Returns
    -------
    np.ndarray, shape (..., J, 3), float64
        World positions in the offsets' units.
    """
    p = _parents_check(parents)
    off = np.asarray(offsets, dtype=np.float64)
    if off.shape != (p.size, 3):
        raise ValueError(f"offsets must have shape ({p.size}, 3), got {off.shape}")
    glob = forward_kinematics_rotations(parents=p, rotations=rotations)
    lead = glob.shape[:-3]
    if root_positions is None:
        root = np.zeros((*lead, 3))
        use_offset = True
    else:
        root = np.broadcast_to(np.asarray(root_positions, dtype=np.float64), (*lead, 3))
        use_offset = False
    pos = np.empty((*lead, p.size, 3), dtype=np.float64)
    for j, q in enumerate(p):
        if q < 0:
            pos[..., j, :] = off[j] if use_offset else root
        else:
            pos[..., j, :] = pos[..., q, :] + glob[..., q, :, :] @ off[j]
    return pos


def end_site_positions(
    *,
    positions: np.ndarray,
    global_rotations: np.ndarray,
    site_parents: np.ndarray,
    site_offsets: np.ndarray,
) -> np.ndarray:
    """World positions of End Sites (leaf markers without channels).

    Parameters
    ----------
    positions : np.ndarray, shape (..., J, 3)
        Joint positions from :func:`forward_kinematics`.
    global_rotations : np.ndarray, shape (..., J, 3, 3)
        Global rotations from :func:`forward_kinematics_rotations`.
    site_parents : np.ndarray, shape (E,)
        Index of the joint each End Site hangs from.
    site_offsets : np.ndarray, shape (E, 3)
        End Site offsets in their joint's frame.

    Returns
    -------
    np.ndarray, shape (..., E, 3), float64
    """
    idx = np.asarray(site_parents, dtype=np.int64)
    off = np.asarray(site_offsets, dtype=np.float64)
    if off.shape != (idx.size, 3):
        raise ValueError(f"site_offsets must have shape ({idx.size}, 3), got {off.shape}")
    pos = np.asarray(positions, dtype=np.float64)
    rot = np.asarray(global_rotations, dtype=np.float64)
    return pos[..., idx, :] + np.einsum("...eab,eb->...ea", rot[..., idx, :, :], off)
