"""The user's SMPL-X body model file: rest joint positions for a body shape (``betas``).

BEAT2 stores rotations and a root translation, no joint positions: the skeleton's bone lengths
come from the SMPL-X model, ``SMPLX_NEUTRAL_2020.npz``, which is licensed separately and never
shipped with qpg. Its rest joints for shape coefficients ``b`` are

    J(b) = J_regressor @ (v_template + shapedirs[:, :, :n] @ b[:n]),

linear in ``b``, so only ``J_regressor @ v_template`` (55 × 3) and ``J_regressor @ shapedirs``
(55 × 3 × n) are kept once the file is read: a few numbers per speaker follow from them, and the
100 MB of vertex data are released.

Only the numeric keys ``v_template``, ``shapedirs``, ``J_regressor`` and ``kintree_table`` (and
``hands_meanl``/``hands_meanr`` when present) are read, one at a time and without unpickling
(:class:`~qpg_cli.smplx.npzfile.NpzReader`); the file's object arrays are never opened.

Shape components: the 2020 model's ``shapedirs`` has 400 columns, 300 body-shape components then
100 expression components (a file with exactly 300 has only the shape ones). BEAT2's ``betas``
are 300 coefficients of that model. Files with fewer than 300 (the 2019 SMPL-X release: 10 shape
+ 10 expression) describe another shape space and are refused. Betas shorter than 300 are padded
with zeros; components beyond 300 are ignored, as the SMPL-X reference code does.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import SmplxModelError
from .joints import NUM_JOINTS, PARENTS
from .npzfile import NpzReader

#: The model file BEAT2 was made with.
MODEL_FILE_NAME = "SMPLX_NEUTRAL_2020.npz"
#: Body-shape components of the 2020 model (BEAT2's ``betas`` length).
SHAPE_COMPONENTS = 300
#: Where a user gets the model, for every message about a missing or unusable one.
MODEL_HINT = (
    f"BEAT2's bone lengths come from the SMPL-X body model {MODEL_FILE_NAME}, which BEAT2 users "
    "have from the EMAGE setup or download, after registering, from the SMPL-X site "
    "https://smpl-x.is.tue.mpg.de; give its path with --smplx-model"
)
_WHAT = f"the SMPL-X model file {MODEL_FILE_NAME}"


@dataclass(frozen=True)
class SmplxModel:
    """What qpg keeps of an SMPL-X model file.

    Attributes
    ----------
    path : Path
        The file it was read from.
    joint_template : np.ndarray, shape (55, 3), float64
        Rest joint positions of the mean shape, in metres (``J_regressor @ v_template``).
    joint_shapedirs : np.ndarray, shape (55, 3, 300), float64
        How each rest joint moves per shape coefficient (``J_regressor @ shapedirs``).
    hands_mean : np.ndarray, shape (2, 15, 3), or None
        The model's mean hand pose (``hands_meanl``, ``hands_meanr``, axis-angle), if it has one:
        what SMPL-X adds to the hand poses when built with ``flat_hand_mean=False``.
    """

    path: Path
    joint_template: np.ndarray
    joint_shapedirs: np.ndarray
    hands_mean: np.ndarray | None = None

    @property
    def num_betas(self) -> int:
        """Shape coefficients the model uses (300)."""
        return int(self.joint_shapedirs.shape[2])

    def rest_joints(self, betas: np.ndarray | None = None) -> np.ndarray:
        """Rest joint positions for a body shape.

        Parameters
        ----------
        betas : np.ndarray, shape (N,), optional
            Shape coefficients (BEAT2's ``betas``); None or all zeros: the mean shape. Padded with
            zeros when shorter than :attr:`num_betas`, cut when longer.

        Returns
        -------
        np.ndarray, shape (55, 3), float64
            Metres, in the model's frame (y up, the body facing +z).
        """
        if betas is None:
            return self.joint_template.copy()
        b = np.asarray(betas, dtype=np.float64).reshape(-1)[: self.num_betas]
        if not np.all(np.isfinite(b)):
            raise ValueError("betas hold non-finite values")
        return self.joint_template + self.joint_shapedirs[:, :, : b.size] @ b


def bone_offsets(rest_joints: np.ndarray) -> np.ndarray:
    """Each joint's offset from its parent (the pelvis: its rest position), shape (55, 3)."""
    j = np.asarray(rest_joints, dtype=np.float64)
    if j.shape != (NUM_JOINTS, 3):
        raise ValueError(f"rest joints must have shape ({NUM_JOINTS}, 3), got {j.shape}")
    out = j.copy()
    out[1:] -= j[PARENTS[1:]]
    return out


def _numeric(reader: NpzReader, key: str, ndim: int) -> np.ndarray:
    if key not in reader.keys:
        raise SmplxModelError(
            f"has no {key!r} array, so it is not an SMPL-X model file",
            path=reader.path,
            hint=MODEL_HINT,
        )
    shape, dtype = reader.header(key)
    if dtype.kind not in "fiu" or len(shape) != ndim:
        raise SmplxModelError(
            f"array {key!r} is {dtype} of shape {shape}, expected a {ndim}-D numeric array",
            path=reader.path,
            hint=MODEL_HINT,
        )
    a = reader.array(key)
    if not np.all(np.isfinite(a)):
        raise SmplxModelError(f"array {key!r} holds non-finite values", path=reader.path)
    return a


def load_smplx_model(path: str | os.PathLike[str] | None) -> SmplxModel:
    """Read an SMPL-X model file (``SMPLX_NEUTRAL_2020.npz``) from its numeric keys only.

    Parameters
    ----------
    path : str or PathLike or None
        The model file; None (not given) is an error saying where to get it.

    Returns
    -------
    SmplxModel

    Raises
    ------
    SmplxModelError
        One line, naming the file: missing, not an npz (a ``.pkl`` release is never unpickled),
        lacking a key, another body model (not 55 joints in SMPL-X's tree), or a shape space of
        fewer than 300 components.
    """
    if path is None:
        raise SmplxModelError(
            "no SMPL-X model file was given, and the skeleton of BEAT2 motion needs one",
            hint=MODEL_HINT,
        )
    path = Path(path)
    if path.is_dir():
        candidate = path / MODEL_FILE_NAME
        if not candidate.is_file():
            raise SmplxModelError(
                f"is a folder without {MODEL_FILE_NAME}; expected {_WHAT}",
                path=path,
                hint=MODEL_HINT,
            )
        path = candidate
    with NpzReader(path, error=SmplxModelError, what=_WHAT, hint=MODEL_HINT) as reader:
        kintree = _numeric(reader, "kintree_table", 2)
        if kintree.shape != (2, NUM_JOINTS) or not np.array_equal(
            kintree[0, 1:].astype(np.int64), PARENTS[1:]
        ):
            joints = kintree.shape[1] if kintree.shape[0] == 2 else kintree.size
            raise SmplxModelError(
                f"is not an SMPL-X model: its kinematic tree has {joints} joints, not SMPL-X's "
                f"{NUM_JOINTS} (an SMPL or SMPL-H file?)",
                path=path,
                hint=MODEL_HINT,
            )
        v_template = _numeric(reader, "v_template", 2)
        n_vertices = v_template.shape[0]
        regressor = _numeric(reader, "J_regressor", 2)
        shape_header, _ = reader.header("shapedirs") if "shapedirs" in reader.keys else ((), None)
        if v_template.shape[1] != 3 or regressor.shape != (NUM_JOINTS, n_vertices):
            raise SmplxModelError(
                f"has v_template {v_template.shape} and J_regressor {regressor.shape}, expected "
                f"(V, 3) and ({NUM_JOINTS}, V)",
                path=path,
                hint=MODEL_HINT,
            )
        if len(shape_header) == 3 and shape_header[2] < SHAPE_COMPONENTS:
            raise SmplxModelError(
                f"has {shape_header[2]} shape components, fewer than the {SHAPE_COMPONENTS} of "
                f"BEAT2's betas: an older SMPL-X release, whose shape space differs",
                path=path,
                hint=MODEL_HINT,
            )
        shapedirs = _numeric(reader, "shapedirs", 3)
        if shapedirs.shape[:2] != (n_vertices, 3):
            raise SmplxModelError(
                f"has shapedirs {shapedirs.shape}, expected ({n_vertices}, 3, 400)",
                path=path,
                hint=MODEL_HINT,
            )
        regressor = regressor.astype(np.float64)
        template = regressor @ v_template.astype(np.float64)
        shape_dirs = np.tensordot(
            regressor, shapedirs[:, :, :SHAPE_COMPONENTS].astype(np.float64), axes=(1, 0)
        )
        del shapedirs
        hands = None
        if {"hands_meanl", "hands_meanr"} <= reader.keys:
            means = [_numeric(reader, k, 1) for k in ("hands_meanl", "hands_meanr")]
            if all(m.size == 45 for m in means):
                hands = np.stack([m.reshape(15, 3) for m in means]).astype(np.float64)
    return SmplxModel(path, template, shape_dirs, hands)
