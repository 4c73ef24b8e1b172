"""Training of the stroke tokenizer's classifier (torch): :meth:`StrokeAudioTokenizer.fit`'s part.

Kept apart from :mod:`.stroke`, whose inference is numpy, so that tokenizing audio (every
``qpg match``) never imports torch.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from ..models.training import ProgressFn, fit_epochs

__all__ = ["StrokeNet", "train_stroke_net"]


class StrokeNet(nn.Module):
    """Per-frame classifier: prosody context -> logits of (pause, word, word near a stroke).

    Parameters
    ----------
    inputs : int
        Width of :func:`~qpg_cli.tokens.stroke.prosody_context` rows.
    hidden : int
        Hidden ReLU units.
    classes : int
        Output classes (3).
    """

    def __init__(self, *, inputs: int, hidden: int, classes: int) -> None:
        super().__init__()
        self.hidden = nn.Linear(inputs, hidden)
        self.out = nn.Linear(hidden, classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, inputs)`` standardised contexts -> ``(B, classes)`` logits."""
        return self.out(torch.relu(self.hidden(x)))


def train_stroke_net(
    x: np.ndarray,
    y: np.ndarray,
    *,
    classes: int,
    hidden: int,
    epochs: int,
    batch_size: int,
    lr: float,
    weight_decay: float,
    seed: int,
    progress: ProgressFn | None = None,
    log: Callable[[str], None] | None = None,
) -> list[np.ndarray]:
    """Train a :class:`StrokeNet` with Adam and cross-entropy; return its weights as arrays.

    Parameters
    ----------
    x : np.ndarray, shape (N, I)
        Standardised prosody contexts.
    y : np.ndarray, shape (N,), int
        Class of each frame (0 pause, 1 word, 2 word near a stroke).
    classes : int
        Number of classes (3).
    hidden, epochs, batch_size, lr, weight_decay, seed, progress, log
        As for :meth:`~qpg_cli.tokens.stroke.StrokeAudioTokenizer.fit`; ``seed`` seeds the
        initial weights and the batch order.

    Returns
    -------
    list of 4 np.ndarray, float64
        Hidden weight (H, I), hidden bias (H,), output weight (classes, H), output bias
        (classes,).
    """
    xt = torch.from_numpy(np.asarray(x).astype(np.float32))
    yt = torch.from_numpy(np.asarray(y, dtype=np.int64))
    generator = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    model = StrokeNet(inputs=xt.shape[1], hidden=hidden, classes=classes)
    optimiser = torch.optim.Adam(model.parameters(), lr=lr, weight_decay=weight_decay)
    loss_fn = nn.CrossEntropyLoss()

    def batch_loss(idx: np.ndarray) -> torch.Tensor:
        index = torch.from_numpy(idx)
        return loss_fn(model(xt[index]), yt[index])

    fit_epochs(
        model,
        optimiser,
        label="stroke tokens",
        title="stroke tokenizer",
        epochs=epochs,
        n_items=len(yt),
        batch_size=batch_size,
        generator=generator,
        batch_loss=batch_loss,
        progress=progress,
        log=log,
    )
    return [
        p.detach().numpy().astype(np.float64)
        for p in (model.hidden.weight, model.hidden.bias, model.out.weight, model.out.bias)
    ]
