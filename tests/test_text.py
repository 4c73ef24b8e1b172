"""Per-code word contexts and the offline sentence embedder."""

from __future__ import annotations

import math
import socket

import numpy as np
import pytest

from qpg_cli.constants import EMBEDDING_DIM
from qpg_cli.text import (
    MODEL_NAME,
    SentenceEmbedder,
    code_contexts,
    embed_unique,
    word_bins,
)
from qpg_cli.transcript import Word


def test_words_go_to_the_bin_of_their_centre_and_straddlers_are_not_moved():
    words = [
        Word(0.00, 0.10, "first"),  # centre 0.05 s -> code 0
        Word(3.90, 4.10, "straddles"),  # centre 4.0 s, exactly the start of code 30
        Word(3.95, 4.00, "before"),  # centre 3.975 s -> code 29
        Word(1.00, 1.40, "middle"),  # centre 1.2 s -> code 9
        Word(9.50, 9.90, "trailing"),  # past the last code: kept, in the last one
    ]
    np.testing.assert_array_equal(word_bins(words, n_codes=45), [0, 30, 29, 9, 44])
    # a word before time 0 (clock offsets) is clamped into code 0
    assert word_bins([Word(-0.5, -0.2, "early")], n_codes=3).tolist() == [0]


def test_contexts_hold_words_within_three_codes_in_bin_then_time_order():
    words = [
        Word(4.05, 4.12, "c"),  # code 30
        Word(3.92, 3.99, "b"),  # code 29
        Word(3.70, 3.72, "a"),  # code 27
        Word(4.02, 4.05, "x"),  # code 30, earlier than "c"
        Word(9.0, 9.5, "tail"),  # beyond n_codes: last code
    ]
    ctx = code_contexts(words, n_codes=40)
    assert len(ctx) == 40
    assert ctx[30] == "a b x c"  # bins 27..33, bin order, then time order within bin 30
    assert ctx[24] == "a"  # 24 + 3 = 27
    assert ctx[23] == ""  # nothing within three codes
    assert ctx[33] == "x c"  # bins 30..36
    assert ctx[34] == ""
    assert ctx[39] == "tail" and ctx[36] == "tail" and ctx[35] == ""
    # the span is a parameter; whitespace inside a word's text is normalised
    assert code_contexts([Word(0.0, 0.1, "  two\twords ")], n_codes=3, span=0) == [
        "two words",
        "",
        "",
    ]


def test_untimed_words_must_be_aligned_first():
    with pytest.raises(ValueError, match="align"):
        code_contexts([Word(math.nan, math.nan, "hello")], n_codes=10)


@pytest.fixture(scope="module")
def embedder() -> SentenceEmbedder:
    """The real model, loaded while every network connection attempt fails."""
    emb = SentenceEmbedder()
    mp = pytest.MonkeyPatch()

    def refuse(*args, **kwargs):
        raise OSError("network disabled in this test")

    mp.setattr(socket.socket, "connect", refuse)
    mp.setattr(socket, "create_connection", refuse)
    try:
        emb.embed(["warm up"])  # loads the model now, offline
    finally:
        mp.undo()
    return emb


def test_embedder_loads_offline_and_returns_unit_vectors(embedder):
    assert MODEL_NAME == "all-MiniLM-L6-v2"
    vectors = embedder.embed(["a man is playing the guitar", "", "where is the train station"])
    assert vectors.shape == (3, EMBEDDING_DIM) and vectors.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(vectors, axis=1), 1.0, atol=1e-5)
    assert embedder.embed([]).shape == (0, EMBEDDING_DIM)


def test_embeddings_are_deterministic_and_meaningful(embedder):
    sentences = [
        "I really love playing football with my friends",
        "the cat sat quietly on the warm mat",
        "playing soccer with friends is what I enjoy most",
        "quarterly tax revenue fell by three percent",
        "I really love playing football with my friends",
    ]
    first = embedder.embed(sentences)
    assert first.tobytes() == embedder.embed(sentences).tobytes()
    # a batch is one matrix product, whose rows round in their last bits by position
    np.testing.assert_allclose(first[0], first[4], rtol=0, atol=1e-6)
    sims = first @ first.T
    assert sims[0, 2] > 0.6  # paraphrases
    assert sims[0, 2] > sims[0, 1] + 0.3 and sims[0, 2] > sims[0, 3] + 0.3


def test_embed_unique_embeds_each_distinct_string_once(embedder):
    strings = ["", "hello there", "", "good morning", "hello there", ""]
    calls = []

    class Counting(SentenceEmbedder):
        def embed(self, batch):
            calls.append(list(batch))
            return embedder.embed(batch)

    vectors, index = embed_unique(strings, Counting())
    assert calls == [["", "good morning", "hello there"]]  # sorted, each once
    assert vectors.shape == (3, EMBEDDING_DIM) and vectors.dtype == np.float16
    assert index.dtype == np.int32 and index.tolist() == [0, 2, 0, 1, 2, 0]
    direct = embedder.embed(strings)
    np.testing.assert_allclose(vectors[index].astype(np.float32), direct, atol=2e-3)
    # the table does not depend on the order of the input
    shuffled, _ = embed_unique(strings[::-1], embedder)
    assert shuffled.tobytes() == vectors.tobytes()
    empty_vectors, empty_index = embed_unique([], embedder)
    assert empty_vectors.shape == (0, EMBEDDING_DIM) and empty_index.shape == (0,)


# Strings the embedder must treat as sentence-transformers does: empty, one word, whitespace at
# the ends and inside, accents and other scripts, emoji, punctuation, and text far past the
# model's 256-token input (which both cut off).
VARIED = [
    "",
    "hello",
    "a man is playing the guitar",
    "   leading and trailing spaces   ",
    "\ttabs\nand newlines\r\n inside",
    "Ünïcödé café naïve façade — résumé",
    "日本語のテキストと中文",
    "emoji 😀 and 🎸 here!!!",
    "punctuation... ,;:!? (brackets) [x] {y} 'quotes' \"double\"",
    "The QUICK Brown Fox; jumps over the lazy dog's back?!",
    "numbers 3.14159 and 2,718 and 1e-9",
    " ".join(["word"] * 400),
    "x" * 600,
    "big big big small me you me you",
]


def test_embeddings_match_sentence_transformers(embedder):
    """The numpy forward against the reference implementation (PyTorch, sentence-transformers)
    on the packaged model: per row, cosine at least 0.99999 and no coordinate off by more than
    1e-5 (measured: 1.9e-7 at most, cosines 1 to float32 precision)."""
    from sentence_transformers import SentenceTransformer

    from qpg_cli.text import model_path

    reference = SentenceTransformer(model_path(), device="cpu")
    expected = reference.encode(
        VARIED, batch_size=32, convert_to_numpy=True, normalize_embeddings=True
    )
    got = embedder.embed(VARIED)
    assert got.shape == expected.shape == (len(VARIED), EMBEDDING_DIM)
    cosine = np.einsum("ij,ij->i", got, expected) / (
        np.linalg.norm(got, axis=1) * np.linalg.norm(expected, axis=1)
    )
    assert cosine.min() >= 0.99999, dict(zip(VARIED, cosine, strict=True))
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-5)
    # the same token ids, truncation included (the 400-word row is cut to 256 tokens)
    model = embedder._load()
    for text in VARIED:
        ids = reference.tokenizer(text, truncation=True, max_length=256)["input_ids"]
        assert model.token_ids([text])[0] == ids, text
    assert len(model.token_ids([VARIED[11]])[0]) == 256


def test_embeddings_do_not_depend_on_the_blas_thread_count(embedder):
    from threadpoolctl import threadpool_limits

    short = [s for s in VARIED if len(s) < 100]  # the long ones only cost time here
    with threadpool_limits(limits=1, user_api="blas"):
        one = embedder.embed(short)
    with threadpool_limits(limits=4, user_api="blas"):
        many = embedder.embed(short)
    assert one.tobytes() == many.tobytes()
