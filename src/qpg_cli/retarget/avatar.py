"""The page's default avatar: a simple skinned humanoid as a VRM 1.0 file, made by qpg itself.

A VRM 1.0 file is a binary glTF 2.0 file with the ``VRMC_vrm`` extension (spec: the
vrm-c/vrm-specification repository, ``specification/VRMC_vrm-1.0``): its ``meta`` (name,
authors, licence) and its ``humanoid`` (which node is which humanoid bone). The avatar's nodes are
the humanoid bones of the BEAT skeleton (speaker 2's bone lengths, fingers included) in the VRM
T-pose, built by :func:`~qpg_cli.retarget.vrma.vrm_rig`, so they are the same bones, lengths
and identity rest rotations as those of a ``.vrma`` qpg writes from its own output: raw and
normalized bones coincide. The body is made of ellipsoid-ended tubes and ellipsoids (torso,
limbs, head, fingers, shoes), each vertex skinned to the one bone it rides on; four plain
materials (skin, shirt, trousers, shoes) and the eyes. No third-party model or texture is used.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import __version__
from ..atomic import atomic_path
from ..beat_skeleton import beat_skeleton
from .names import humanoid_map
from .rest import rest_positions
from .vrma import CENTIMETRES, gltf_writer, joint_nodes, vrm_rig

EXTENSION = "VRMC_vrm"

#: The VRM 1.0 licence document (VRMC_vrm meta.licenseUrl must name it).
VRM_LICENSE_URL = "https://vrm.dev/licenses/1.0/"

_SIDES = (("left", 1.0), ("right", -1.0))
_FINGERS = ("Index", "Middle", "Ring", "Little")

#: Material name -> sRGB colour.
_COLOURS = {
    "skin": (0.91, 0.74, 0.62),
    "shirt": (0.22, 0.45, 0.72),
    "trousers": (0.25, 0.27, 0.33),
    "shoes": (0.13, 0.13, 0.14),
    "hair": (0.30, 0.20, 0.13),
    "eyes": (0.07, 0.07, 0.09),
}


@dataclass(frozen=True)
class _Part:
    """A tube from ``a`` to ``b`` (rest positions, cm) with elliptical cross-section (``rx``
    along ``across``, ``rz`` across both) and ellipsoid ends of axial radius ``ra``; ``a == b``
    makes an ellipsoid. Every vertex rides on ``bone``."""

    bone: str
    material: str
    a: np.ndarray
    b: np.ndarray
    rx: float
    rz: float
    ra: float
    across: np.ndarray


def _part(
    bone: str,
    material: str,
    a,
    b,
    rx: float,
    rz: float | None = None,
    ra: float | None = None,
    across=(1.0, 0.0, 0.0),
) -> _Part:
    rz = rx if rz is None else rz
    return _Part(
        bone,
        material,
        np.asarray(a, dtype=np.float64),
        np.asarray(b, dtype=np.float64),
        float(rx),
        float(rz),
        float(min(rx, rz) if ra is None else ra),
        np.asarray(across, dtype=np.float64),
    )


def _parts(p: dict[str, np.ndarray]) -> list[_Part]:
    """The avatar's body, from the rig's rest positions (cm; facing +Z, left +X, Y up)."""
    up = (0.0, 1.0, 0.0)

    def at(bone: str, dx: float = 0.0, dy: float = 0.0, dz: float = 0.0) -> np.ndarray:
        return p[bone] + (dx, dy, dz)

    face, hair = at("head", 0, 9, 1.5), at("head", 0, 10.6, -0.1)
    parts = [
        _part("hips", "trousers", at("hips", 0, -3, -1), at("spine", 0, 1), 15, 10, 8),
        _part("spine", "shirt", p["spine"], p["chest"], 14, 9.5, 7),
        _part("chest", "shirt", p["chest"], p["upperChest"], 15, 10.5, 8),
        _part("upperChest", "shirt", p["upperChest"], at("neck", 0, -4), 15, 10, 7),
        _part("neck", "skin", at("neck", 0, -2), p["head"], 5, 5.5),
        _part("head", "skin", face, face, 8.5, 10, 11.5),
        _part("head", "hair", hair, hair, 8.9, 10.4, 11.4),
        _part("head", "skin", at("head", 0, 6, 11), at("head", 0, 6, 11), 1.3, 1.8, 2.2),  # nose
    ]
    for s, x in _SIDES:
        eye = at("head", 3.3 * x, 9.5, 9.6)
        wrist = at(f"{s}Hand", -3 * x)
        parts += [
            _part("head", "eyes", eye, eye, 1.4),
            _part(f"{s}Shoulder", "shirt", at(f"{s}Shoulder", 10 * x, -1), p[f"{s}UpperArm"], 5.6),
            _part(f"{s}UpperArm", "shirt", p[f"{s}UpperArm"], p[f"{s}LowerArm"], 5.2, across=up),
            _part(f"{s}LowerArm", "shirt", p[f"{s}LowerArm"], wrist, 4.2, across=up),
            _part(f"{s}LowerArm", "skin", wrist, p[f"{s}Hand"], 3.2, across=up),
        ]
        # the palm: flat, across the knuckles (along Z at rest), from the wrist to them
        knuckles = (p[f"{s}IndexProximal"] + p[f"{s}LittleProximal"]) / 2 + (-1.2 * x, -0.4, 0)
        palm = _part(
            f"{s}Hand", "skin", at(f"{s}Hand", 1.5 * x, -0.4), knuckles, 4.0, 1.7, 2.5, (0, 0, 1)
        )
        parts.append(palm)
        for f in _FINGERS:
            chain = [f"{s}{f}{part}" for part in ("Proximal", "Intermediate", "Distal")]
            radius = 0.75 if f == "Little" else 0.85
            for k, bone in enumerate(chain):
                end = p[chain[k + 1]] if k < 2 else p[bone] + 0.8 * (p[bone] - p[chain[1]])
                parts.append(_part(bone, "skin", p[bone], end, radius * (1 - 0.08 * k), across=up))
        thumb = [f"{s}Thumb{part}" for part in ("Metacarpal", "Proximal", "Distal")]
        for k, bone in enumerate(thumb):
            end = p[thumb[k + 1]] if k < 2 else p[bone] + 0.9 * (p[bone] - p[thumb[1]])
            parts.append(_part(bone, "skin", p[bone], end, 1.3 if k == 0 else 1.0, across=up))
        foot, toes = p[f"{s}Foot"], p[f"{s}Toes"]
        heel, tip = (foot[0], 3.5, foot[2] - 4), (toes[0], 3.0, toes[2] + 3)
        parts += [
            _part(f"{s}UpperLeg", "trousers", p[f"{s}UpperLeg"], p[f"{s}LowerLeg"], 7.5),
            _part(f"{s}LowerLeg", "trousers", p[f"{s}LowerLeg"], at(f"{s}Foot", 0, 3), 5.5),
            _part(f"{s}Foot", "shoes", heel, tip, 4.2, 3.0, 3.0),
        ]
    return parts


def _tube(part: _Part, *, around: int, rings: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices, normals (outward) and triangles (counter-clockwise seen from outside)."""
    d = part.b - part.a
    length = float(np.linalg.norm(d))
    axis = d / length if length > 1e-9 else np.array([0.0, 1.0, 0.0])
    e1 = part.across - axis * float(part.across @ axis)
    if np.linalg.norm(e1) < 1e-6:  # across along the axis: any perpendicular will do
        e1 = np.cross(axis, [0.0, 0.0, 1.0] if abs(axis[2]) < 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    theta = 2 * np.pi * np.arange(around) / around
    # latitudes of the rings, pole to pole: the lower end's cap around a, the upper's around b
    lat = np.concatenate(
        [np.linspace(-np.pi / 2, 0, rings + 1)[1:], np.linspace(0, np.pi / 2, rings + 1)[:-1]]
    )
    at_b = np.concatenate([np.zeros(rings, bool), np.ones(rings, bool)])
    cos_l, sin_l = np.cos(lat)[:, None], np.sin(lat)[:, None]
    cos_t, sin_t = np.cos(theta)[None, :], np.sin(theta)[None, :]
    centre = np.where(at_b[:, None], part.b, part.a)  # (R, 3)
    pos = (
        centre[:, None, :]
        + (part.rx * cos_l * cos_t)[..., None] * e1
        + (part.rz * cos_l * sin_t)[..., None] * e2
        + (part.ra * sin_l)[..., None] * axis
    )
    nrm = (
        (cos_l * cos_t / part.rx)[..., None] * e1
        + (cos_l * sin_t / part.rz)[..., None] * e2
        + np.broadcast_to(sin_l / part.ra, (len(lat), around))[..., None] * axis
    )
    pos = np.concatenate([[part.a - part.ra * axis], pos.reshape(-1, 3), [part.b + part.ra * axis]])
    nrm = np.concatenate([[-axis], nrm.reshape(-1, 3), [axis]])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    n_rings = len(lat)
    last = 1 + n_rings * around
    tris = []
    for k in range(around):  # (e1, e2, axis) is right-handed: increasing theta turns e1 to e2
        k1 = (k + 1) % around
        tris.append((0, 1 + k1, 1 + k))  # the lower pole's fan, seen from below
        top = 1 + (n_rings - 1) * around
        tris.append((last, top + k, top + k1))
        for r in range(n_rings - 1):
            i0, i1 = 1 + r * around, 1 + (r + 1) * around
            tris += [(i0 + k, i0 + k1, i1 + k1), (i0 + k, i1 + k1, i1 + k)]
    return pos, nrm, np.array(tris, dtype=np.int64)


def _resolution(part: _Part) -> tuple[int, int]:
    """Segments around and rings per end: fewer for the small parts (fingers, eyes)."""
    return (16, 5) if max(part.rx, part.rz) > 2.5 else (8, 3)


def avatar_rig():
    """The avatar's skeleton: :func:`~qpg_cli.retarget.vrma.vrm_rig` of the BEAT skeleton."""
    return vrm_rig(humanoid_map(beat_skeleton()))


@functools.cache
def avatar_bytes() -> bytes:
    """The default avatar as a VRM 1.0 binary glTF file (the same bytes every call).

    Raises
    ------
    QpgError
        Without pygltflib (``pip install 'qpg[vrm]'``).
    """
    gl = gltf_writer()
    rig = avatar_rig()
    skel = rig.skeleton
    world = rest_positions(skel)  # cm
    p = {joint.name: world[j] for j, joint in enumerate(skel.joints)}
    index = {joint.name: j for j, joint in enumerate(skel.joints)}

    by_material: dict[str, list] = {name: [] for name in _COLOURS}
    for part in _parts(p):
        around, rings = _resolution(part)
        pos, nrm, tris = _tube(part, around=around, rings=rings)
        by_material[part.material].append((pos, nrm, tris, index[part.bone]))

    blobs: list[bytes] = []
    views: list = []
    accessors: list = []

    def add(data: np.ndarray, dtype: str, component: int, kind: str, **extra) -> int:
        offset = sum(len(b) for b in blobs)
        raw = np.ascontiguousarray(data, dtype=dtype).tobytes()
        blobs.append(raw + b"\0" * (-len(raw) % 4))  # each view 4-byte aligned
        target = extra.pop("target", None)
        views.append(gl.BufferView(buffer=0, byteOffset=offset, byteLength=len(raw), target=target))
        accessors.append(
            gl.Accessor(
                bufferView=len(views) - 1,
                componentType=component,
                count=int(data.shape[0]),
                type=kind,
                **extra,
            )
        )
        return len(accessors) - 1

    primitives, materials = [], []
    for name, pieces in by_material.items():
        if not pieces:
            continue
        starts = np.cumsum([0] + [len(piece[0]) for piece in pieces])
        pos = np.concatenate([piece[0] for piece in pieces]) * CENTIMETRES
        nrm = np.concatenate([piece[1] for piece in pieces])
        tris = np.concatenate([piece[2] + s for piece, s in zip(pieces, starts, strict=False)])
        bones = np.concatenate([np.full(len(piece[0]), piece[3]) for piece in pieces])
        joints = np.zeros((len(pos), 4), dtype=np.uint8)
        joints[:, 0] = bones
        weights = np.zeros((len(pos), 4), dtype=np.uint8)
        weights[:, 0] = 255  # normalized: 1.0
        attributes = gl.Attributes(
            POSITION=add(
                pos,
                "<f4",
                gl.FLOAT,
                gl.VEC3,
                min=pos.min(0).astype(np.float32).tolist(),
                max=pos.max(0).astype(np.float32).tolist(),
                target=gl.ARRAY_BUFFER,
            ),
            NORMAL=add(nrm, "<f4", gl.FLOAT, gl.VEC3, target=gl.ARRAY_BUFFER),
            JOINTS_0=add(joints, "u1", gl.UNSIGNED_BYTE, gl.VEC4, target=gl.ARRAY_BUFFER),
            WEIGHTS_0=add(
                weights, "u1", gl.UNSIGNED_BYTE, gl.VEC4, normalized=True, target=gl.ARRAY_BUFFER
            ),
        )
        indices = add(
            tris.reshape(-1), "<u2", gl.UNSIGNED_SHORT, gl.SCALAR, target=gl.ELEMENT_ARRAY_BUFFER
        )
        colour = [float(c) ** 2.2 for c in _COLOURS[name]] + [1.0]  # sRGB -> linear
        materials.append(
            gl.Material(
                name=name,
                pbrMetallicRoughness=gl.PbrMetallicRoughness(
                    baseColorFactor=colour, metallicFactor=0.0, roughnessFactor=0.85
                ),
            )
        )
        primitives.append(
            gl.Primitive(attributes=attributes, indices=indices, material=len(materials) - 1)
        )

    metres = world * CENTIMETRES
    inverse_bind = np.zeros((len(skel.joints), 4, 4))
    inverse_bind[:] = np.eye(4)
    inverse_bind[:, 3, :3] = -metres  # column-major: the translation is the last column
    ibm = add(inverse_bind.reshape(len(skel.joints), 16), "<f4", gl.FLOAT, gl.MAT4)

    nodes = joint_nodes(gl, skel, scale=CENTIMETRES)
    body = len(nodes)
    nodes.append(gl.Node(name="body", mesh=0, skin=0))
    blob = b"".join(blobs)
    gltf = gl.GLTF2(
        asset=gl.Asset(version="2.0", generator=f"qpg {__version__}"),
        scene=0,
        scenes=[gl.Scene(nodes=[rig.bones["hips"], body])],
        nodes=nodes,
        meshes=[gl.Mesh(name="body", primitives=primitives)],
        skins=[
            gl.Skin(
                name="body",
                joints=list(range(len(skel.joints))),
                inverseBindMatrices=ibm,
                skeleton=rig.bones["hips"],
            )
        ],
        materials=materials,
        buffers=[gl.Buffer(byteLength=len(blob))],
        bufferViews=views,
        accessors=accessors,
        extensionsUsed=[EXTENSION],
        extensions={
            EXTENSION: {
                "specVersion": "1.0",
                "meta": {
                    "name": "qpg default avatar",
                    "version": __version__,
                    "authors": ["qpg"],
                    "copyrightInformation": "generated by qpg (MIT licence)",
                    "licenseUrl": VRM_LICENSE_URL,
                    "avatarPermission": "everyone",
                    "commercialUsage": "corporation",
                    "creditNotation": "unnecessary",
                    "allowRedistribution": True,
                    "modification": "allowModificationRedistribution",
                },
                "humanoid": {"humanBones": {b: {"node": j} for b, j in rig.bones.items()}},
            }
        },
    )
    gltf.set_binary_blob(blob)
    return b"".join(gltf.save_to_bytes())


def write_avatar(path: str | os.PathLike[str]) -> Path:
    """Write the default avatar (:func:`avatar_bytes`) to ``path`` (a ``.vrm``), atomically."""
    path = Path(path)
    data = avatar_bytes()
    with atomic_path(path) as tmp:
        Path(tmp).write_bytes(data)
    return path
