"""A BERT encoder's forward pass in numpy, with mean pooling: sentence embeddings without torch.

The sentence model all-MiniLM-L6-v2 is a BERT encoder (6 layers, hidden size 384, 12 heads,
feed-forward 1536, GELU) whose token states are averaged over the attention mask and scaled to
unit length. This module is the arithmetic of that model and nothing else: arrays in, arrays
out, no files (:class:`qpg_cli.text.SentenceEmbedder` reads the weights and the tokenizer). It
runs in float32, like the model's own weights; against the reference implementation (PyTorch,
through sentence-transformers) its embeddings agree to a cosine above 0.99999 (tested).

The GELU is the exact one, ``x/2 · (1 + erf(x/√2))``; numpy has no ``erf``, so it is evaluated
from a Chebyshev fit of ``erfc`` whose error (below 1.2e-7) is that of float32 rounding.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["BertLayer", "BertWeights", "encode", "gelu", "layer_norm", "mean_pool"]

# Chebyshev fit of erfc(z) = t·exp(-z² + P(t)), t = 1 / (1 + z/2), z >= 0, fractional error
# below 1.2e-7 for every z (Press et al., Numerical Recipes, §6.2): P's coefficients, t⁰ first.
_ERFC_COEFFICIENTS = (
    -1.26551223,
    1.00002368,
    0.37409196,
    0.09678418,
    -0.18628806,
    0.27886807,
    -1.13520398,
    1.48851587,
    -0.82215223,
    0.17087277,
)


_CHUNK = 8192  # elements per pass of gelu: its temporaries stay in the core's cache


def _erfc_abs(z: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``erfc(z)`` for ``z >= 0`` into ``out`` (same shape and dtype), in place where it can."""
    t = np.multiply(z, 0.5, dtype=out.dtype)
    t += 1.0
    np.reciprocal(t, out=t)
    out.fill(_ERFC_COEFFICIENTS[-1])
    for c in _ERFC_COEFFICIENTS[-2::-1]:
        out *= t
        out += c
    out -= z * z
    np.exp(out, out=out)
    out *= t
    return out


def gelu(x: np.ndarray) -> np.ndarray:
    """The exact GELU, ``x/2 · (1 + erf(x/√2))``, in the dtype of ``x`` (float32 or float64).

    Computed as ``x - h`` for ``x >= 0`` and ``h`` below, with ``h = x/2 · erfc(|x|/√2)``, in
    slices of :data:`_CHUNK` elements: the few passes over each slice then stay in the cache.
    """
    x = np.ascontiguousarray(x)
    flat = x.reshape(-1)
    out = np.empty_like(flat)
    z = np.empty(min(_CHUNK, flat.size), dtype=flat.dtype)
    for lo in range(0, flat.size, _CHUNK):
        v, o = flat[lo : lo + _CHUNK], out[lo : lo + _CHUNK]
        zz = z[: len(v)]
        np.abs(v, out=zz)
        zz *= np.sqrt(0.5, dtype=flat.dtype)
        _erfc_abs(zz, o)
        o *= v
        o *= 0.5
        np.subtract(v, o, out=o, where=v >= 0)
    return out.reshape(x.shape)


def layer_norm(x: np.ndarray, weight: np.ndarray, bias: np.ndarray, *, eps: float) -> np.ndarray:
    """Layer normalisation over the last axis: ``(x - mean) / sqrt(var + eps) · weight + bias``.

    Parameters
    ----------
    x : np.ndarray, shape (..., H)
    weight, bias : np.ndarray, shape (H,)
    eps : float
        Added to the (biased) variance.
    """
    mean = x.mean(axis=-1, keepdims=True)
    centred = x - mean
    var = np.mean(centred * centred, axis=-1, keepdims=True)
    return centred / np.sqrt(var + np.asarray(eps, dtype=x.dtype)) * weight + bias


@dataclass(frozen=True)
class BertLayer:
    """The weights of one encoder layer, linear weights as (out, in).

    Attributes
    ----------
    qkv_weight : (3H, H)
        Query, key and value projections stacked (in that order).
    qkv_bias : (3H,)
    attn_out_weight : (H, H)
    attn_out_bias : (H,)
    attn_norm_weight, attn_norm_bias : (H,)
        The layer norm after the attention block's residual sum.
    ffn_in_weight : (F, H)
    ffn_in_bias : (F,)
    ffn_out_weight : (H, F)
    ffn_out_bias : (H,)
    ffn_norm_weight, ffn_norm_bias : (H,)
        The layer norm after the feed-forward block's residual sum.
    """

    qkv_weight: np.ndarray
    qkv_bias: np.ndarray
    attn_out_weight: np.ndarray
    attn_out_bias: np.ndarray
    attn_norm_weight: np.ndarray
    attn_norm_bias: np.ndarray
    ffn_in_weight: np.ndarray
    ffn_in_bias: np.ndarray
    ffn_out_weight: np.ndarray
    ffn_out_bias: np.ndarray
    ffn_norm_weight: np.ndarray
    ffn_norm_bias: np.ndarray


@dataclass(frozen=True)
class BertWeights:
    """A BERT encoder: embeddings, layers and the shape of its attention.

    Attributes
    ----------
    word_embeddings : (V, H)
    position_embeddings : (P, H)
        P is the longest input the model takes.
    token_type_embedding : (H,)
        The embedding of token type 0 (single sentences).
    embedding_norm_weight, embedding_norm_bias : (H,)
    layers : tuple of BertLayer
    heads : int
        Attention heads; H must be a multiple of it.
    eps : float
        Epsilon of every layer norm.
    """

    word_embeddings: np.ndarray
    position_embeddings: np.ndarray
    token_type_embedding: np.ndarray
    embedding_norm_weight: np.ndarray
    embedding_norm_bias: np.ndarray
    layers: tuple[BertLayer, ...]
    heads: int
    eps: float

    @property
    def hidden(self) -> int:
        """Hidden size H."""
        return int(self.word_embeddings.shape[1])


def _linear(x: np.ndarray, weight: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """``x @ weight.T + bias`` over the last axis, as one matrix product of all the rows (a
    (B, L, H) operand would be B small products)."""
    out = x.reshape(-1, x.shape[-1]) @ weight.T
    out += bias
    return out.reshape(*x.shape[:-1], weight.shape[0])


def _attention(x: np.ndarray, layer: BertLayer, bias: np.ndarray, heads: int) -> np.ndarray:
    """Multi-head self-attention of (B, L, H) states; ``bias`` (B, 1, 1, L) masks padding."""
    b, length, hidden = x.shape
    d = hidden // heads
    qkv = _linear(x, layer.qkv_weight, layer.qkv_bias)  # (B, L, 3H)
    qkv = qkv.reshape(b, length, 3, heads, d).transpose(2, 0, 3, 1, 4)  # (3, B, heads, L, d)
    q, k, v = qkv[0], qkv[1], qkv[2]
    scores = q @ k.transpose(0, 1, 3, 2) * np.float32(1.0 / np.sqrt(d)) + bias
    scores = np.exp(scores - scores.max(axis=-1, keepdims=True))
    scores /= scores.sum(axis=-1, keepdims=True)
    context = (scores @ v).transpose(0, 2, 1, 3).reshape(b, length, hidden)
    return _linear(context, layer.attn_out_weight, layer.attn_out_bias)


def encode(weights: BertWeights, ids: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Token states of a batch of token id sequences.

    Parameters
    ----------
    weights : BertWeights
    ids : np.ndarray, shape (B, L), int
        Token ids, padded on the right; L at most the number of position embeddings.
    mask : np.ndarray, shape (B, L), bool or 0/1
        True for real tokens, False for padding (each row holds at least one real token).

    Returns
    -------
    np.ndarray, shape (B, L, H), float32
        The last layer's states (those of padding positions are computed but meaningless).
    """
    ids = np.asarray(ids)
    mask = np.asarray(mask, dtype=bool)
    if ids.ndim != 2 or mask.shape != ids.shape:
        raise ValueError(f"ids and mask must both have shape (B, L), got {ids.shape}, {mask.shape}")
    length = ids.shape[1]
    if length > len(weights.position_embeddings):
        raise ValueError(
            f"{length} tokens, more than the model's {len(weights.position_embeddings)}"
        )
    if weights.hidden % weights.heads:
        raise ValueError(f"hidden size {weights.hidden} is not a multiple of {weights.heads} heads")
    x = (
        weights.word_embeddings[ids]
        + weights.position_embeddings[:length]
        + weights.token_type_embedding
    )
    x = layer_norm(x, weights.embedding_norm_weight, weights.embedding_norm_bias, eps=weights.eps)
    # padding keys get a weight of exactly 0: exp(-inf) after the row maximum is subtracted
    bias = np.where(mask, np.float32(0.0), np.float32(-np.inf))[:, None, None, :]
    for layer in weights.layers:
        x = layer_norm(
            x + _attention(x, layer, bias, weights.heads),
            layer.attn_norm_weight,
            layer.attn_norm_bias,
            eps=weights.eps,
        )
        h = gelu(_linear(x, layer.ffn_in_weight, layer.ffn_in_bias))
        x = layer_norm(
            x + _linear(h, layer.ffn_out_weight, layer.ffn_out_bias),
            layer.ffn_norm_weight,
            layer.ffn_norm_bias,
            eps=weights.eps,
        )
    return x.astype(np.float32, copy=False)


def mean_pool(states: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The mean of each sequence's real-token states, scaled to unit length (divided by its
    Euclidean norm, at least 1e-12), as the sentence model's pooling and normalisation do.

    Parameters
    ----------
    states : np.ndarray, shape (B, L, H)
    mask : np.ndarray, shape (B, L), bool or 0/1

    Returns
    -------
    np.ndarray, shape (B, H), float32
    """
    m = np.asarray(mask, dtype=states.dtype)[:, :, None]
    summed = (states * m).sum(axis=1)
    count = np.maximum(m.sum(axis=1), np.float32(1e-9))
    pooled = summed / count
    norm = np.sqrt(np.einsum("ij,ij->i", pooled, pooled))[:, None]
    pooled = pooled / np.maximum(norm, np.float32(1e-12))
    return pooled.astype(np.float32, copy=False)
