"""The epoch loop both trainers share: shuffled full batches, a divergence check, best-epoch pick.

:func:`~qpg_cli.models.vqvae.train_vqvae` and :func:`~qpg_cli.models.pae.train_pae` differ in
their model, loss, schedule and statistics, which they pass in as callables; the loop, the
selection of the returned epoch and the shape of the history are the same for both. Given a
:class:`~qpg_cli.models.checkpoint.TrainingCheckpoint`, the loop saves its whole state after
every epoch and an interrupted training continues from the last one, to the same weights.
"""

from __future__ import annotations

import contextlib
import copy
import math
import os
import time
from collections.abc import Callable, Iterator

import numpy as np
import torch

from ..errors import QpgError
from .checkpoint import TrainingCheckpoint, TrainingState

ProgressFn = Callable[[int, int, int], None]


@contextlib.contextmanager
def torch_threads(threads: int | None, *, flush_denormal: bool = False) -> Iterator[None]:
    """Run torch on ``threads`` threads for the block (None: as it is), then restore the count.

    One thread makes a result independent of the machine's core count (a computation split
    over threads sums in another order) and is as fast for these small networks.
    ``flush_denormal`` sets flush-to-zero, left on afterwards: it is a per-thread CPU flag that
    PyTorch sets on the calling thread only, and without it the denormal gradients of
    near-constant channels made a training epoch 30x slower (measured).
    """
    before = torch.get_num_threads()
    if flush_denormal:
        torch.set_flush_denormal(True)
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@contextlib.contextmanager
def deterministic_cuda() -> Iterator[None]:
    """Ask torch for deterministic CUDA kernels for the block (then restore its settings).

    cuDNN picks deterministic convolution algorithms (no benchmarking), cuBLAS gets a fixed
    workspace (``CUBLAS_WORKSPACE_CONFIG``, set only if unset, and only read when CUDA starts),
    and :func:`torch.use_deterministic_algorithms` is on with ``warn_only``: an operation that
    has no deterministic CUDA kernel warns (naming itself) instead of failing. Results are then
    repeatable on one GPU and software stack, but not equal to the CPU's (other kernels, other
    summation orders).
    """
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    before = (
        torch.backends.cudnn.deterministic,
        torch.backends.cudnn.benchmark,
        torch.are_deterministic_algorithms_enabled(),
        torch.is_deterministic_algorithms_warn_only_enabled(),
    )
    torch.backends.cudnn.deterministic = True
    torch.backends.cudnn.benchmark = False
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        yield
    finally:
        torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = before[:2]
        torch.use_deterministic_algorithms(before[2], warn_only=before[3])


def fit_epochs(
    model: torch.nn.Module,
    optimiser: torch.optim.Optimizer,
    *,
    label: str,
    title: str,
    epochs: int,
    n_items: int,
    batch_size: int,
    generator: torch.Generator,
    batch_loss: Callable[[np.ndarray], torch.Tensor],
    after_step: Callable[[int, int, int], None] | None = None,
    epoch_stats: Callable[[int], dict] | None = None,
    validate: Callable[[], dict] | None = None,
    score: str | None = None,
    selection: str = "",
    summary: Callable[[dict], str] | None = None,
    progress: ProgressFn | None = None,
    log: Callable[[str], None] | None = None,
    schedule: torch.optim.lr_scheduler.LRScheduler | None = None,
    checkpoint: TrainingCheckpoint | None = None,
    data: object | None = None,
) -> list[dict]:
    """Train ``model`` for ``epochs`` epochs and leave it holding the best epoch, in eval mode.

    Each epoch shuffles the ``n_items`` training items (with ``generator``) and runs
    ``max(n_items // batch_size, 1)`` batches: the last partial batch is dropped unless it is the
    only one (a tiny batch gives noisy BatchNorm statistics and restarts codes on a handful of
    vectors).

    Parameters
    ----------
    model, optimiser
        The model (trained in place) and its optimiser.
    label, title : str
        The model's name in log lines (``"vqvae"``) and in errors (``"VQ-VAE"``).
    epochs, n_items, batch_size : int
    generator : torch.Generator
        Seeded generator of the shuffles.
    batch_loss : callable(indices) -> scalar tensor
        The loss of the batch of items ``indices`` (int64, shape (B,)); it may record statistics.
    after_step : callable(epoch, step, n_steps), optional
        Called after each optimiser step (e.g. a per-batch schedule); epoch and step from 1.
    epoch_stats : callable(n_steps) -> dict, optional
        Called after an epoch's last step with the number of steps: training statistics for its
        history entry (and the place to step a per-epoch schedule).
    validate : callable() -> dict, optional
        Validation statistics of the model after an epoch, for its history entry.
    score : str, optional
        The statistic of ``validate`` whose lowest value picks the returned epoch; without it (or
        where it is None) the last epoch is returned.
    selection : str
        How the returned epoch is chosen, recorded in every entry.
    summary : callable(entry) -> str, optional
        The end of the epoch's log line, after ``"<label> epoch e/E: "``.
    progress : callable(epoch, step, n_steps), optional
    log : callable(str), optional
    schedule : LRScheduler, optional
        The learning-rate schedule the callables step; only saved and restored here.
    checkpoint : TrainingCheckpoint, optional
        Saved after every epoch; when it holds an earlier run's epoch e, training continues at
        epoch e + 1 from exactly that state (model, optimiser, ``schedule``, ``generator``,
        torch's global generators, best epoch, history).
    data : object, optional
        The training items. If it has a ``plan(batches)`` method, that is called at each epoch's
        start with the epoch's batches of indices, in order, so it can prepare them ahead.

    Returns
    -------
    list of dict
        One per epoch: ``epoch``, ``loss`` (training mean), the ``epoch_stats``, ``lr`` (at the
        epoch's start), the ``validate`` statistics, ``seconds``, ``selection`` and ``best``.
    """
    n_steps = max(n_items // batch_size, 1)
    history: list[dict] = []
    best_score, best_state, best_epoch = math.inf, None, 0
    key = {
        "label": label,
        "epochs": epochs,
        "n_items": n_items,
        "batch_size": batch_size,
        "shapes": {name: list(t.shape) for name, t in model.state_dict().items()},
    }
    first = 1
    saved = checkpoint.load() if checkpoint is not None else None
    if saved is not None:
        if saved.key != key or saved.epoch > epochs:
            raise QpgError(
                f"cannot resume the {title} training: its checkpoint belongs to another one",
                path=checkpoint.path if checkpoint is not None else None,
                hint="run again without --resume to start over",
            )
        _restore(saved, model, optimiser, schedule, generator)
        history = saved.history
        best_score, best_state, best_epoch = saved.best_score, saved.best_state, saved.best_epoch
        first = saved.epoch + 1
        if log is not None:
            log(f"{label}: continuing after epoch {saved.epoch}/{epochs} of an interrupted run")
    for epoch in range(first, epochs + 1):
        started = time.perf_counter()
        model.train()
        order = torch.randperm(n_items, generator=generator).numpy()
        batches = [order[step * batch_size : (step + 1) * batch_size] for step in range(n_steps)]
        if data is not None and hasattr(data, "plan"):
            data.plan(batches)
        current_lr = optimiser.param_groups[0]["lr"]
        total = 0.0
        for step, batch in enumerate(batches):
            loss = batch_loss(batch)
            if not torch.isfinite(loss):
                raise QpgError(
                    f"{title} training diverged (non-finite loss) at epoch {epoch}, "
                    f"step {step + 1}",
                    hint="lower the learning rate",
                )
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            if after_step is not None:
                after_step(epoch, step + 1, n_steps)
            total += float(loss.detach())
            if progress is not None:
                progress(epoch, step + 1, n_steps)
        entry: dict = {"epoch": epoch, "loss": total / n_steps}
        entry.update(epoch_stats(n_steps) if epoch_stats is not None else {})
        entry["lr"] = current_lr
        entry.update(validate() if validate is not None else {})
        value = entry.get(score) if score is not None else None
        if value is None or value < best_score:
            best_score = value if value is not None else math.inf
            best_epoch = epoch
            best_state = copy.deepcopy(model.state_dict())
        entry["seconds"] = time.perf_counter() - started
        entry["selection"] = selection
        history.append(entry)
        if checkpoint is not None:
            checkpoint.save(
                _state(
                    key,
                    epoch,
                    model,
                    optimiser,
                    schedule,
                    generator,
                    history,
                    best_score,
                    best_epoch,
                    best_state,
                )
            )
        if log is not None:
            tail = summary(entry) if summary is not None else f"loss {entry['loss']:.4f}"
            log(f"{label} epoch {epoch}/{epochs}: {tail} ({entry['seconds']:.1f} s)")
    for entry in history:
        entry["best"] = entry["epoch"] == best_epoch
    model.load_state_dict(best_state)
    model.eval()
    return history


def _state(
    key: dict,
    epoch: int,
    model: torch.nn.Module,
    optimiser: torch.optim.Optimizer,
    schedule: torch.optim.lr_scheduler.LRScheduler | None,
    generator: torch.Generator,
    history: list[dict],
    best_score: float,
    best_epoch: int,
    best_state: dict | None,
) -> TrainingState:
    """The loop's state after ``epoch`` (tensors copied off the device where needed)."""
    on_cuda = any(p.is_cuda for p in model.parameters())
    return TrainingState(
        key=key,
        epoch=epoch,
        model=model.state_dict(),
        optimizer=optimiser.state_dict(),
        schedule=schedule.state_dict() if schedule is not None else None,
        generator=generator.get_state(),
        torch_rng=torch.get_rng_state(),
        cuda_rng=torch.cuda.get_rng_state_all() if on_cuda else None,
        history=history,
        best_score=best_score,
        best_epoch=best_epoch,
        best_state=best_state,
    )


def _restore(
    saved: TrainingState,
    model: torch.nn.Module,
    optimiser: torch.optim.Optimizer,
    schedule: torch.optim.lr_scheduler.LRScheduler | None,
    generator: torch.Generator,
) -> None:
    """Put the loop's objects and torch's generators back into the state ``saved``."""
    model.load_state_dict(saved.model)
    optimiser.load_state_dict(saved.optimizer)
    if schedule is not None and saved.schedule is not None:
        schedule.load_state_dict(saved.schedule)
    generator.set_state(saved.generator)
    torch.set_rng_state(saved.torch_rng)
    cuda = saved.cuda_rng
    if cuda is not None and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(cuda)
