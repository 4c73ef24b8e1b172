"""``build-db --models-from DB``: the models of another database, checked and reused.

A database of all speakers trains its VQ-VAE, phase autoencoder, normalisation and audio
tokenizer once; a database of one speaker (or any subset) built with ``--models-from`` only
encodes and indexes its own takes with those models (minutes instead of hours), the way the
reference trains on every speaker and searches one at a time. The source is checked first: a
valid database of this schema, the same feature layout (frame rate, frames per code, feature
width, rotation reading) and the same skeleton (joints and channels) as the corpus's template
take. The new database records where its models came from (``config["models_from"]``: the
source's path, corpus fingerprint and a digest of the models), which ``qpg info`` shows.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import fields
from pathlib import Path

import h5py
import numpy as np

from ..bvh import Skeleton
from ..constants import FEATURE_FPS, FRAMES_PER_CODE
from ..database import GestureDatabase, open_database
from ..errors import InputError
from ..layout import BEAT, BodyLayout
from .presets import Preset

__all__ = ["MODEL_OBJECTS", "ModelSource"]

#: What a build takes from the source database (copied as they are into the new one).
MODEL_OBJECTS = (
    "gesture/norm_mean",
    "gesture/norm_std",
    "gesture/signatures",
    "gesture/code_distance",
    "models/vqvae",
    "models/pae",
    "audio/tokenizer",
)


def _digest(h5: h5py.File) -> str:
    """16 hex digits of SHA-256 over :data:`MODEL_OBJECTS`: names, attributes and values."""
    digest = hashlib.sha256()

    def visit(name: str, obj: h5py.Group | h5py.Dataset) -> None:
        digest.update(name.encode())
        for key in sorted(obj.attrs):
            digest.update(f"{key}={obj.attrs[key]!r}".encode())
        if isinstance(obj, h5py.Dataset):
            value = np.ascontiguousarray(obj[()])
            digest.update(f"{value.dtype.str}{value.shape}".encode())
            digest.update(value.tobytes())
        else:
            for key in sorted(obj):
                visit(f"{name}/{key}", obj[key])

    for name in MODEL_OBJECTS:
        visit(name, h5[name])
    return digest.hexdigest()[:16]


class ModelSource:
    """An open, checked source database of ``--models-from``.

    Use :meth:`open`. Attributes: ``path`` (resolved), ``db`` (the open database), ``preset``
    (its hyper-parameters), ``provenance`` (the ``config["models_from"]`` entry).
    """

    def __init__(self, path: Path, db: GestureDatabase, preset: Preset, provenance: dict) -> None:
        self.path = path
        self.db = db
        self.preset = preset
        self.provenance = provenance

    @classmethod
    def open(
        cls, path: str | os.PathLike[str], *, compat_euler: bool, layout: BodyLayout = BEAT
    ) -> ModelSource:
        """Open and check the source database (schema, feature layout, settings); ``layout``
        is the build's (:mod:`qpg_cli.layout`), whose joints the source's features must have.

        Raises
        ------
        DatabaseError
            When the file is not a valid database of this schema (:func:`open_database`).
        InputError
            When its features are laid out otherwise than this build's.
        """
        resolved = Path(path).resolve()
        db = open_database(resolved)
        try:
            preset = cls._check(db, compat_euler=compat_euler, layout=layout)
            provenance = {
                "path": str(resolved),
                "fingerprint": db.fingerprint,
                "models": _digest(db.h5),
            }
        except BaseException:
            db.close()
            raise
        return cls(resolved, db, preset, provenance)

    @staticmethod
    def _check(db: GestureDatabase, *, compat_euler: bool, layout: BodyLayout) -> Preset:
        config = db.config
        hint = "build its models on this corpus instead (without --models-from)"

        def refuse(what: str) -> InputError:
            return InputError(
                f"cannot lend its models to this build: {what}", path=db.path, hint=hint
            )

        for key, ours in (("feature_fps", FEATURE_FPS), ("frames_per_code", FRAMES_PER_CODE)):
            if config.get(key) != ours:
                raise refuse(f"its {key} is {config.get(key)!r}, this build's {ours}")
        if bool(config.get("compat_euler", False)) != compat_euler:
            said = "with" if config.get("compat_euler") else "without"
            raise refuse(
                f"it was built {said} --qpgesture-compat-euler, which this build must match"
            )
        if db.layout.upper_body != layout.upper_body:
            raise refuse(
                f"its features are of the {db.layout.name} layout's joints, this build's of the "
                f"{layout.name} layout's ({', '.join(layout.upper_body[:3])}, ...)"
            )
        width = db.h5["gesture/norm_mean"].shape
        if width != (layout.feature_dim,):
            raise refuse(f"its features have shape {width}, this build's ({layout.feature_dim},)")
        names = {f.name for f in fields(Preset)}
        stored = config.get("hyper_parameters")
        if not isinstance(stored, dict) or not names >= set(stored):
            raise refuse("it does not record its hyper-parameters (written by an older qpg)")
        values = {**stored, "vq_betas": tuple(stored.get("vq_betas", ()))}
        try:
            return Preset(**values)
        except TypeError as exc:
            raise refuse(f"its hyper-parameters are incomplete ({exc})") from None

    def check_skeleton(self, skeleton: Skeleton, *, where: str | os.PathLike[str]) -> None:
        """Refuse a template take whose skeleton has other joints or channels than the models'.

        Raises
        ------
        InputError
        """
        if not self.db.template.skeleton.same_topology(skeleton):
            raise InputError(
                f"cannot lend its models to this build: they were trained on a skeleton with "
                f"other joints or channels than {where}'s",
                path=self.path,
                hint="use a source database built from takes of this skeleton",
            )

    def copy(self, name: str, parent: h5py.Group) -> h5py.Group | h5py.Dataset:
        """Copy the source's object ``name`` (one of :data:`MODEL_OBJECTS`) into ``parent``
        under its last name component; return the copy."""
        base = name.rsplit("/", 1)[-1]
        if base in parent:
            del parent[base]
        self.db.h5.copy(self.db.h5[name], parent, name=base)
        return parent[base]

    def close(self) -> None:
        self.db.close()
