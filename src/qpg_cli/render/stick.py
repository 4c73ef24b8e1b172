"""A BVH motion as a stick figure: hip-centric points per frame, the bones to draw and their style.

The whole skeleton is computed by forward kinematics (:mod:`qpg_cli.kinematics`) hip-centric, as
the gesture features see it: the root's translation and rotation are removed (on SMPL-X also
the pelvis's rotation, the global orientation: :func:`~qpg_cli.features.body_frame`), so the
body faces the skeleton's rest direction (+Z in BEAT and SMPL-X, Y up, its right towards -X).
The upper-body joints of the gesture features (BEAT's 15, or SMPL-X's 13: the skeleton's
:func:`~qpg_cli.layout.layout_of_skeleton`) are drawn strong (right side red, left side blue),
the head as a circle, everything else (fingers, legs) thin.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..bvh import BvhMotion, read_bvh
from ..errors import BvhError
from ..features import body_frame, local_rotations, motion_fps
from ..kinematics import end_site_positions, forward_kinematics, forward_kinematics_rotations
from ..layout import layout_of_skeleton

LogFn = Callable[[str], None]

# Colours: strong right / left / trunk, and the thin bones of the same sides.
RIGHT = "#c8364b"
LEFT = "#2a66b0"
TRUNK = "#25272c"
_THIN_RIGHT = "#e3a3ac"
_THIN_LEFT = "#9fbde2"
_THIN = "#a3a7ad"

# Frames per forward-kinematics batch: bounds the memory of long clips (rotations are 72 B each).
_FK_CHUNK = 4096


@dataclass(frozen=True)
class Stick:
    """One motion as a stick figure: points per frame and the polylines joining them."""

    label: str
    path: Path
    positions: np.ndarray  # (T, P, 3) float32: joints, then End Sites
    fps: float
    # Drawing order of (colour, strong, point indices): chains of points with -1 between chains.
    groups: tuple[tuple[str, bool, np.ndarray], ...]
    names: tuple[str, ...]  # (P,) joint names; End Sites as "<joint>/end"
    # The head as a circle from the Head joint (skull base) to its farthest descendant (crown).
    head: tuple[int, int] | None
    head_size: float  # circle diameter, in the motion's units

    @property
    def duration(self) -> float:
        return self.positions.shape[0] / self.fps

    def point(self, name: str) -> int:
        return self.names.index(name)


def _side(name: str) -> int:
    """-1 for the character's right, +1 for its left, 0 for the middle (BEAT's ``Right…`` and
    ``Left…``, SMPL-X's ``right_…`` and ``left_…``)."""
    if name.startswith(("Right", "right_")):
        return -1
    if name.startswith(("Left", "left_")):
        return 1
    return 0


def _skeleton_points(motion: BvhMotion) -> np.ndarray:
    """Hip-centric world positions of every joint and End Site, shape (T, J + E, 3), float32."""
    skel = motion.skeleton
    parents = skel.parents
    offsets = skel.offsets
    roots = [j for j, q in enumerate(parents) if q < 0]
    site_parents = np.array([j for j, jt in enumerate(skel.joints) if jt.end_site is not None])
    site_offsets = np.array([jt.end_site for jt in skel.joints if jt.end_site is not None])
    n_frames = motion.num_frames
    out = np.empty((n_frames, len(parents) + len(site_parents), 3), dtype=np.float32)
    for a in range(0, n_frames, _FK_CHUNK):
        part = motion.with_values(motion.values[a : a + _FK_CHUNK])
        rot = local_rotations(part)
        # Hip-centric: the root neither moves nor turns, so the body faces its rest direction.
        rot[:, roots] = np.eye(3)
        pos = forward_kinematics(
            parents=parents, offsets=offsets, rotations=rot, root_positions=np.zeros(3)
        )
        out[a : a + len(rot), : len(parents)] = pos
        if len(site_parents):
            glob = forward_kinematics_rotations(parents=parents, rotations=rot)
            out[a : a + len(rot), len(parents) :] = end_site_positions(
                positions=pos,
                global_rotations=glob,
                site_parents=site_parents,
                site_offsets=site_offsets,
            )
    return out


def _chains(bones: list[tuple[int, int]]) -> np.ndarray:
    """Point indices of polylines through ``bones`` (depth-first order), -1 between polylines.

    A bone that starts where the previous one ended continues its polyline, so that arms and
    the spine are drawn with round joins instead of overlapping caps.
    """
    idx: list[int] = []
    for parent, child in bones:
        if not idx or idx[-1] != parent:
            if idx:
                idx.append(-1)
            idx.append(parent)
        idx.append(child)
    return np.array(idx, dtype=np.int64)


def stick_build(motion: BvhMotion, *, label: str, path: Path) -> Stick:
    """The stick figure of ``motion``, labelled ``label`` (``path``: its file)."""
    skel = motion.skeleton
    names = list(skel.names)
    layout = layout_of_skeleton(names)
    n_joints = len(names)
    point_parents = [int(q) for q in skel.parents]
    for j, jt in enumerate(skel.joints):
        if jt.end_site is not None:
            names.append(f"{jt.name}/end")
            point_parents.append(j)
    positions = _skeleton_points(body_frame(motion, joints=layout.upper_body))

    def ancestors(point: int) -> Iterator[int]:
        while point_parents[point] >= 0:
            point = point_parents[point]
            yield point

    # Bones below the head (BEAT's HeadEnd and its End Site, SMPL-X's jaw and eyes) are replaced
    # by the head circle.
    head = None
    head_size = 0.0
    head_name = next((n for n in ("Head", "head") if n in layout.upper_body and n in names), None)
    if head_name is not None:
        h = names.index(head_name)
        skull = [q for q in range(len(names)) if h in ancestors(q)]
        if skull:
            dist = np.linalg.norm(positions[0, skull] - positions[0, h], axis=-1)
            head, head_size = (h, skull[int(np.argmax(dist))]), float(dist.max())
    upper = set(layout.upper_body)
    by_style: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for child, parent in enumerate(point_parents):
        if parent < 0 or (head is not None and head[0] in ancestors(child)):
            continue
        strong = child < n_joints and names[child] in upper
        side = _side(names[child] if child < n_joints else names[parent])
        by_style.setdefault((int(strong), side), []).append((parent, child))
    colors = {
        (1, -1): RIGHT,
        (1, 1): LEFT,
        (1, 0): TRUNK,
        (0, -1): _THIN_RIGHT,
        (0, 1): _THIN_LEFT,
        (0, 0): _THIN,
    }
    # Thin first, then left, trunk, right: seen from its right, the right arm is the nearest.
    order = [(0, 0), (0, 1), (0, -1), (1, 1), (1, 0), (1, -1)]
    groups = tuple(
        (colors[key], bool(key[0]), _chains(_dfs_sorted(by_style[key], n_joints)))
        for key in order
        if key in by_style
    )
    return Stick(
        label=label,
        path=path,
        positions=positions,
        fps=motion_fps(motion),
        groups=groups,
        names=tuple(names),
        head=head,
        head_size=head_size,
    )


def _dfs_sorted(bones: list[tuple[int, int]], n_joints: int) -> list[tuple[int, int]]:
    """Bones in depth-first order of their child (End Sites right after their joint)."""

    def key(bone: tuple[int, int]) -> tuple[int, int]:
        parent, child = bone
        return (child, 0) if child < n_joints else (parent, 1)

    return sorted(bones, key=key)


def motion_load(path: Path, *, log: LogFn) -> BvhMotion:
    """Read a BVH file to render: refuse one that is missing, a folder or has no frames."""
    if not path.exists():
        raise BvhError("does not exist", path=path, hint="check the BVH file name")
    if path.is_dir():
        raise BvhError("is a folder, expected a BVH file", path=path)
    motion = read_bvh(path)
    if motion.num_frames == 0:
        raise BvhError("has no motion frames, so there is nothing to render", path=path)
    if motion.header_frames is not None and motion.header_frames != motion.num_frames:
        log(
            f"{path}: the header says {motion.header_frames} frames but the file holds "
            f"{motion.num_frames}; rendering the {motion.num_frames} frames"
        )
    return motion
