"""The epoch loop both trainers share: shuffled full batches, a divergence check, best-epoch pick.

:func:`~qpg_cli.models.vqvae.train_vqvae` and :func:`~qpg_cli.models.pae.train_pae` differ in
their model, loss, schedule and statistics, which they pass in as callables; the loop, the
selection of the returned epoch and the shape of the history are the same for both.
"""

from __future__ import annotations

import contextlib
import copy
import math
import time
from collections.abc import Callable, Iterator

import numpy as np
import torch

from ..errors import QpgError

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

    Returns
    -------
    list of dict
        One per epoch: ``epoch``, ``loss`` (training mean), the ``epoch_stats``, ``lr`` (at the
        epoch's start), the ``validate`` statistics, ``seconds``, ``selection`` and ``best``.
    """
    n_steps = max(n_items // batch_size, 1)
    history: list[dict] = []
    best_score, best_state, best_epoch = math.inf, None, 0
    for epoch in range(1, epochs + 1):
        started = time.perf_counter()
        model.train()
        order = torch.randperm(n_items, generator=generator).numpy()
        current_lr = optimiser.param_groups[0]["lr"]
        total = 0.0
        for step in range(n_steps):
            loss = batch_loss(order[step * batch_size : (step + 1) * batch_size])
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
        if log is not None:
            tail = summary(entry) if summary is not None else f"loss {entry['loss']:.4f}"
            log(f"{label} epoch {epoch}/{epochs}: {tail} ({entry['seconds']:.1f} s)")
    for entry in history:
        entry["best"] = entry["epoch"] == best_epoch
    model.load_state_dict(best_state)
    model.eval()
    return history
