"""Phase-guided motion matching over a gesture database: the search itself, on arrays only.

This package knows nothing of files. It turns per-code query features of an utterance (audio-token
windows and text-context vectors, one per output code) into a sequence of database codes, following
the clean per-step algorithm of QPGesture (docs/method.md §6):

* each step emits 4 codes (0.533 s); the loop runs continuously over the whole utterance;
* pose term: rank of the signature distance from the last emitted code (which is masked, so a code
  is never continued by itself, unless it is the only code the database has: then it continues
  itself) plus 0.05 × the rank of the code's usage (frequent codes favoured);
* audio term: per code, the minimum Levenshtein distance between the query window and every
  database window of that code; text term: likewise with the cosine distance of context vectors;
* each modality's winner is the code with the best combined rank; phase guidance (docs/method.md
  §5.4) picks between the audio and the text winner; the winner's 4-code continuation is emitted.

Ties are broken deterministically: sorts are stable and among equal scores the lower code id wins;
of the database positions at a code's minimum, the one whose first frame joins best onto the end
of the last step (rotations and angular velocities, :func:`~qpg_cli.inertialize.pose_difference`)
is taken (``join``; else, and among equals, the first in database order). Scores are kept
as integers (20·rank_pose + rank_usage + 20·rank_modality, i.e. the 0.05 weight times 20), so both
engines compare exactly the same numbers. Codes absent from the database are never candidates.

Two engines compute the same result:

* ``"fast"`` (default): the audio and text distances of all steps do not depend on the path taken,
  so they are computed in bulk, 64 steps at a time (``rapidfuzz.process.cdist`` over the distinct
  windows or those that share a symbol with the queries; matrix products of the distinct queries
  with blocks of contexts, reduced to per-code maxima while the block is in cache), and only the
  cheap per-step choice runs sequentially;
* ``"reference"``: a plain loop over every database window at every step, kept as the correctness
  oracle and the benchmark baseline.

Text vectors live on an integer grid (see :func:`to_text_grid`), which makes every float32 dot
product exact whatever the summation order, so the two engines' text distances agree bit for bit.

Modules, each importing only those above it:

* :mod:`.grid` (the text grid), :mod:`.order` (stable orders and ranks), :mod:`.symbols` (the
  audio symbol index), :mod:`.text_blocks` (the contexts' block layout), :mod:`.phase` (phase
  distance): array code that knows nothing of the database;
* :mod:`.tables`: the database's tables (:class:`SearchTables`), the utterance's :class:`Query`;
* :mod:`.audio_minima`, :mod:`.text_minima`: the fast engine's per-code distances, in bulk;
* :mod:`.reference`: the reference engine's plain loop;
* :mod:`.steps`: the step loop, :func:`search_codes`, and what it returns.
"""

from .audio_minima import audio_minima_bulk
from .grid import text_distance, to_text_grid
from .order import candidate_windows, stable_order, stable_rank
from .phase import phase_distance
from .steps import SearchResult, Step, search_codes
from .symbols import SymbolIndex
from .tables import Query, SearchTables
from .text_minima import text_minima_bulk

__all__ = [
    "Query",
    "SearchResult",
    "SearchTables",
    "Step",
    "SymbolIndex",
    "audio_minima_bulk",
    "candidate_windows",
    "phase_distance",
    "search_codes",
    "stable_order",
    "stable_rank",
    "text_distance",
    "text_minima_bulk",
    "to_text_grid",
]
