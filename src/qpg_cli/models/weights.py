"""Model weights as plain HDF5 arrays: no pickle, no ``torch.load``.

A saved module is one HDF5 group:

- one dataset per state-dict entry (parameters and buffers), named by its state-dict key
  (e.g. ``encoder.blocks.0.0.weight``), float32 for floating tensors, int64 for integer and
  boolean ones;
- attribute ``class``: the module's class name;
- attribute ``config``: the constructor keyword arguments as JSON.

Loading builds ``cls(**config)`` and copies every array in after checking names, shapes and
types, so a truncated or foreign file fails with a :class:`~qpg_cli.errors.DatabaseError` that
names the group, never with a half-loaded model.
"""

from __future__ import annotations

import json
from typing import TypeVar

import h5py
import numpy as np
import torch
from torch import nn

from ..errors import DatabaseError

__all__ = ["load_module", "save_module"]

M = TypeVar("M", bound=nn.Module)


def save_module(group: h5py.Group, module: nn.Module, *, config: dict) -> None:
    """Write a module's state and constructor arguments into an (empty) HDF5 group.

    Parameters
    ----------
    group : h5py.Group
        Destination; must not already hold datasets of the same names.
    module : nn.Module
        Any module whose state dict holds floating, integer or boolean tensors.
    config : dict
        JSON-serialisable keyword arguments that rebuild the module (e.g. ``model.config``).

    Datasets are written without timestamps, so the same weights give the same bytes.
    """
    try:
        text = json.dumps(config, sort_keys=True)
    except TypeError as exc:
        raise ValueError(f"config is not JSON-serialisable: {exc}") from None
    group.attrs["class"] = type(module).__name__
    group.attrs["config"] = text
    for key, tensor in module.state_dict().items():
        array = tensor.detach().cpu().numpy()
        dtype = np.float32 if tensor.is_floating_point() else np.int64
        group.create_dataset(key, data=array.astype(dtype), track_times=False)


def load_module(group: h5py.Group, cls: type[M]) -> M:
    """Rebuild a module saved by :func:`save_module`, in eval mode on the CPU.

    Parameters
    ----------
    group : h5py.Group
    cls : type
        The module class, called as ``cls(**config)``.

    Raises
    ------
    DatabaseError
        When the group has no or invalid ``config``, was saved from another class, lacks an
        entry, holds an unexpected one, links one to another file, or holds one of the wrong
        shape or type (float32 for floating entries, int64 for the others, as saved) or with a
        non-finite value.
    """
    where = f"{group.file.filename}:{group.name}"
    hint = "rebuild the database"
    if "config" not in group.attrs:
        raise DatabaseError("holds no model configuration", path=where, hint=hint)
    saved_class = group.attrs.get("class")
    if saved_class is not None and str(saved_class) != cls.__name__:
        raise DatabaseError(
            f"holds a {saved_class}, expected a {cls.__name__}", path=where, hint=hint
        )
    try:
        config = json.loads(group.attrs["config"])
        if not isinstance(config, dict):
            raise TypeError("not a JSON object")
        module = cls(**config)
    except (TypeError, ValueError) as exc:
        raise DatabaseError(f"invalid model configuration: {exc}", path=where, hint=hint) from None
    expected = module.state_dict()
    present = set()
    for key in group:
        link = group.get(key, getlink=True)
        if isinstance(link, h5py.ExternalLink):
            raise DatabaseError(
                f"weights '{key}' are a link to {link.path} in another file, {link.filename}",
                path=where,
                hint=hint,
            )
        # get, not items(): a dangling soft link reads as absent, not as a KeyError
        if isinstance(group.get(key), h5py.Dataset):
            present.add(key)
    missing = sorted(set(expected) - present)
    if missing:
        more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
        raise DatabaseError(
            f"lacks the weights '{missing[0]}'{more}", path=where, hint="the file is truncated"
        )
    extra = sorted(present - set(expected))
    if extra:
        raise DatabaseError(
            f"holds unexpected weights '{extra[0]}' for a {cls.__name__}", path=where, hint=hint
        )
    state = {}
    for key, target in expected.items():
        dataset = group[key]
        if dataset.shape is None or tuple(dataset.shape) != tuple(target.shape):
            raise DatabaseError(
                f"weights '{key}' have shape {tuple(dataset.shape)}, "
                f"expected {tuple(target.shape)}",
                path=where,
                hint=hint,
            )
        # the types save_module writes: a float64 or int32 entry is not one of its files
        stored = np.dtype(np.float32 if target.is_floating_point() else np.int64)
        if dataset.dtype != stored:
            raise DatabaseError(
                f"weights '{key}' are of type {dataset.dtype}, expected {stored}",
                path=where,
                hint=hint,
            )
        try:
            array = np.asarray(dataset[()])
        except (OSError, ValueError) as exc:
            raise DatabaseError(
                f"weights '{key}' cannot be read: {exc}", path=where, hint=hint
            ) from None
        if array.dtype.kind == "f" and not np.isfinite(array).all():
            raise DatabaseError(f"weights '{key}' hold non-finite values", path=where, hint=hint)
        state[key] = torch.from_numpy(np.array(array)).to(target.dtype)
    module.load_state_dict(state)
    module.eval()
    return module
