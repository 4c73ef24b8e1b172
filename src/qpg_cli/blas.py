"""One BLAS thread for a block of numpy work, so that its result does not depend on the machine.

OpenBLAS splits a matrix product over its threads by blocks of the output, and an element near
a split is computed by another kernel, which sums in another order: on a 2-core machine, 4 of 5
float32 products of the decoder's and the sentence model's shapes differed in their last bits
between 1 and 2 threads (measured). The numpy inference of the models (sentence embeddings,
VQ-VAE decoding, audio features and tokens) runs inside :func:`one_blas_thread`, so the same
inputs give the same bytes on any machine; their products are small enough that one thread is
about as fast, and a busy machine's other cores stay free.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from threadpoolctl import threadpool_limits


@contextlib.contextmanager
def one_blas_thread() -> Iterator[None]:
    """Run numpy's BLAS (and LAPACK) on one thread for the block, then restore its count.

    The count is process-wide: it suits the one thread that runs a match (``qpg serve`` has one
    per worker).
    """
    with threadpool_limits(limits=1, user_api="blas"):
        yield
