"""A training's state after its last finished epoch, as plain arrays in one HDF5 file.

:func:`~qpg_cli.models.training.fit_epochs` saves it after every epoch and, given the file of an
interrupted run, continues from it: the model's parameters and buffers (the VQ-VAE's EMA
codebook among them), the optimiser's moments, the learning-rate schedule, the random generators
(the shuffles' and torch's global one, which the codebook restarts draw from; CUDA's too) and the
best epoch so far. The continued run is the uninterrupted one, step for step and bit for bit.

Tensors are datasets; everything else is JSON (tuples, counters and integer-keyed dicts are
tagged so that they come back as they were). Nothing is pickled. The file is written under a
temporary name, synced and renamed, so a kill at any moment leaves the previous epoch's file;
so does a write that fails (full disk, file size limit), which raises its ``OSError`` (written
through :class:`~qpg_cli.h5write.HDF5Writer`, so that HDF5 never meets it).
"""

from __future__ import annotations

import collections
import json
import os
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch

from ..h5write import HDF5Writer

__all__ = ["TrainingCheckpoint", "TrainingState"]


@dataclass
class TrainingState:
    """Everything a training loop needs to continue after epoch :attr:`epoch`."""

    #: What the training is (model, items, batch, epochs): a checkpoint of another one is refused.
    key: dict
    epoch: int
    model: dict[str, torch.Tensor]
    optimizer: dict
    schedule: dict | None
    generator: torch.Tensor
    torch_rng: torch.Tensor
    cuda_rng: list[torch.Tensor] | None
    history: list[dict]
    best_score: float
    best_epoch: int
    best_state: dict[str, torch.Tensor] | None


def _encode(value: object) -> object:
    """``value`` as JSON-ready data, with tuples, Counters and non-string keys tagged."""
    if isinstance(value, collections.Counter):
        return {"__counter__": [[_encode(k), v] for k, v in value.items()]}
    if isinstance(value, dict):
        if all(isinstance(k, str) for k in value):
            return {k: _encode(v) for k, v in value.items()}
        return {"__items__": [[_encode(k), _encode(v)] for k, v in value.items()]}
    if isinstance(value, tuple):
        return {"__tuple__": [_encode(v) for v in value]}
    if isinstance(value, list):
        return [_encode(v) for v in value]
    if isinstance(value, torch.Tensor):
        if value.numel() != 1:
            raise TypeError("only scalar tensors can be stored as JSON")
        return {"__scalar__": value.item(), "dtype": str(value.dtype).removeprefix("torch.")}
    if value is None or isinstance(value, bool | int | float | str):
        return value
    raise TypeError(f"cannot store a {type(value).__name__} in a training checkpoint")


def _decode(value: object) -> object:
    if isinstance(value, list):
        return [_decode(v) for v in value]
    if not isinstance(value, dict):
        return value
    if "__counter__" in value:
        return collections.Counter({_decode(k): v for k, v in value["__counter__"]})
    if "__items__" in value:
        return {_decode(k): _decode(v) for k, v in value["__items__"]}
    if "__tuple__" in value:
        return tuple(_decode(v) for v in value["__tuple__"])
    if "__scalar__" in value:
        return torch.tensor(value["__scalar__"], dtype=getattr(torch, value["dtype"]))
    return {k: _decode(v) for k, v in value.items()}


def _dumps(value: object) -> str:
    # keys in their order: a restored history must be written as the uninterrupted one is
    return json.dumps(_encode(value))


def _loads(text: str | bytes) -> object:
    return _decode(json.loads(text))


def _write_tensors(group: h5py.Group, tensors: dict[str, torch.Tensor]) -> None:
    for name, tensor in tensors.items():
        group.create_dataset(name, data=tensor.detach().cpu().numpy(), track_times=False)


def _read_tensors(group: h5py.Group) -> dict[str, torch.Tensor]:
    # in the order they were written (a state dict's order), not HDF5's name order
    names = json.loads(group.attrs["order"])
    return {name: torch.from_numpy(np.array(group[name][()])) for name in names}


def _write_state_dict(group: h5py.Group, tensors: dict[str, torch.Tensor]) -> None:
    group.attrs["order"] = json.dumps(list(tensors))
    _write_tensors(group, tensors)


class TrainingCheckpoint:
    """The checkpoint file of one training, ``path``; saved after each epoch, read on resume.

    Parameters
    ----------
    path : path
        The file (its folder must exist); ``<path>.tmp`` is written first and renamed.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.tmp = self.path.with_name(self.path.name + ".tmp")

    def progress(self) -> tuple[int, int] | None:
        """(last finished epoch, epochs of the training) in the file; None without a (readable)
        file."""
        try:
            with h5py.File(self.path, "r") as f:
                return int(f.attrs["epoch"]), int(_loads(f.attrs["key"])["epochs"])
        except (OSError, KeyError, ValueError, TypeError):
            return None

    def save(self, state: TrainingState) -> None:
        """Write ``state`` (tmp file, fsync, rename over the previous epoch's file); a write that
        fails removes the tmp file and raises its ``OSError``."""
        try:
            self._write(state)
            fd = os.open(self.tmp, os.O_RDONLY)
            try:  # on disk before it replaces the previous epoch's file
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(self.tmp, self.path)
        except BaseException:
            self.tmp.unlink(missing_ok=True)
            raise

    def _write(self, state: TrainingState) -> None:
        with HDF5Writer(self.tmp) as f:
            f.attrs["key"] = _dumps(state.key)
            f.attrs["epoch"] = state.epoch
            f.attrs["history"] = _dumps(state.history)
            f.attrs["best_score"] = state.best_score
            f.attrs["best_epoch"] = state.best_epoch
            f.attrs["schedule"] = _dumps(state.schedule)
            _write_state_dict(f.create_group("model"), state.model)
            if state.best_state is not None:
                _write_state_dict(f.create_group("best"), state.best_state)
            optimizer = f.create_group("optimizer")
            optimizer.attrs["param_groups"] = _dumps(state.optimizer["param_groups"])
            for index, entries in state.optimizer["state"].items():
                group = optimizer.create_group(str(index))
                tensors = {k: v for k, v in entries.items() if isinstance(v, torch.Tensor)}
                others = {k: v for k, v in entries.items() if k not in tensors}
                group.attrs["others"] = _dumps(others)
                _write_state_dict(group, tensors)
            rng = f.create_group("rng")
            _write_tensors(rng, {"generator": state.generator, "torch": state.torch_rng})
            if state.cuda_rng is not None:
                _write_state_dict(
                    rng.create_group("cuda"), {str(i): s for i, s in enumerate(state.cuda_rng)}
                )

    def load(self) -> TrainingState | None:
        """The saved state, or None when there is no file."""
        if not self.path.exists():
            return None
        with h5py.File(self.path, "r") as f:
            optimizer_state = {}
            for index in f["optimizer"]:
                group = f["optimizer"][index]
                entries = _read_tensors(group)
                entries.update(_loads(group.attrs["others"]))
                optimizer_state[int(index)] = entries
            rng = f["rng"]
            cuda = _read_tensors(rng["cuda"]) if "cuda" in rng else None
            return TrainingState(
                key=_loads(f.attrs["key"]),
                epoch=int(f.attrs["epoch"]),
                model=_read_tensors(f["model"]),
                optimizer={
                    "state": optimizer_state,
                    "param_groups": _loads(f["optimizer"].attrs["param_groups"]),
                },
                schedule=_loads(f.attrs["schedule"]),
                generator=torch.from_numpy(np.array(rng["generator"][()])),
                torch_rng=torch.from_numpy(np.array(rng["torch"][()])),
                cuda_rng=None if cuda is None else [cuda[str(i)] for i in range(len(cuda))],
                history=_loads(f.attrs["history"]),
                best_score=float(f.attrs["best_score"]),
                best_epoch=int(f.attrs["best_epoch"]),
                best_state=_read_tensors(f["best"]) if "best" in f else None,
            )

    def remove(self) -> None:
        """Remove the file and any temporary one."""
        self.path.unlink(missing_ok=True)
        self.tmp.unlink(missing_ok=True)
