"""The SMPL-X skeletons of BEAT2 motion in an evaluation: from the model file, or the database.

A BEAT2 npz holds rotations and a body shape (``betas``), no bone lengths: its skeleton is the
SMPL-X model's rest joints for that shape. The evaluation takes them from the user's model file
(``--smplx-model``) when given, else from a BEAT2 database, which stores the rest joints of each
training speaker's shape (``/skeleton/betas``, ``/skeleton/rest_joints``): a take or an output
of one of those speakers then needs no model file.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..database import GestureDatabase, open_database
from ..smplx.beat2_npz import BETAS_SIZE
from ..smplx.model import SmplxModel, load_smplx_model


def shape_key(betas: np.ndarray) -> bytes:
    """A body shape as the model reads it (the first 300 components, zero-padded), as bytes."""
    shape = np.zeros(BETAS_SIZE, np.float32)
    values = np.asarray(betas, np.float32).reshape(-1)[:BETAS_SIZE]
    shape[: values.size] = values
    return shape.tobytes()


@dataclass
class Bodies:
    """Rest joints of body shapes: computed by a model, or looked up among stored ones.

    Attributes
    ----------
    model : SmplxModel or None
        The user's model file: any shape.
    stored : dict
        ``shape_key(betas) -> rest joints (55, 3)`` of a database's speakers.
    source : str
        Where they come from, in words (for messages).
    """

    model: SmplxModel | None = None
    stored: dict[bytes, np.ndarray] = field(default_factory=dict)
    source: str = "nothing"

    @classmethod
    def of_database(cls, database: GestureDatabase) -> Bodies:
        """The body shapes a BEAT2 database stores (none for a BEAT database)."""
        stored = {}
        for speaker in database.speakers:
            betas = database.speaker_betas(speaker)
            if betas is not None:
                rest = database.speaker_rest_joints(speaker)
                stored[shape_key(betas)] = np.asarray(rest, dtype=np.float64)
        return cls(stored=stored, source=f"the body shapes stored in {database.path}")

    @classmethod
    def open(
        cls,
        *,
        smplx_model: str | os.PathLike[str] | None = None,
        database: str | os.PathLike[str] | None = None,
    ) -> Bodies:
        """The model file when given, else the database's stored shapes, else none.

        Raises
        ------
        InputError
            For a model file that is missing or not SMPL-X (saying where to get it).
        """
        if smplx_model is not None:
            model = load_smplx_model(smplx_model)
            return cls(model=model, source=f"the SMPL-X model {model.path}")
        if database is not None:
            with open_database(Path(database)) as db:
                return cls.of_database(db)
        return cls()

    def rest_joints(self, betas: np.ndarray) -> np.ndarray | None:
        """The rest joints (55, 3) in metres of ``betas``; None when they are not known here."""
        if self.model is not None:
            return self.model.rest_joints(betas)
        rest = self.stored.get(shape_key(betas))
        return None if rest is None else rest.copy()
