"""Objective evaluation: every system on every take of a split, then the paper's table.

Three steps, each one command, so that ``make -j`` can run the takes in parallel and a rerun does
only what is missing or stale:

1. ``qpg eval-plan DB CORPUS`` (:mod:`.plan`): checks that the corpus is the one the database
   was built from (same fingerprint), lists the takes of the split and writes ``OUT/plan.json``
   and ``OUT/eval.mk``, a makefile with one target per system and take.
2. ``qpg eval-take PLAN SYSTEM STEM`` (:mod:`.systems`): one system on one take, written to
   ``OUT/<system>/<stem>.bvh`` (atomically: an interrupted batch leaves no partial file).
3. ``qpg score GT_DIR PRED_DIR...`` (:mod:`.scoring`, :mod:`.report`): the metrics of each
   prediction folder against the reference folder, as a table on the terminal,
   ``results.json``, ``results.md`` and PNG plots of the speed histograms.

The other files: :mod:`.params` (the scores' parameters and defaults, standard library only, for
the CLI), :mod:`.motion` (reading and checking the motion that is scored), :mod:`.extractor`
(the FGD feature extractor), :mod:`.table` (text tables), :mod:`.summary` (several runs of one
evaluation, ``qpg eval-summary``). The systems are :data:`qpg_cli.constants.SYSTEMS`; the
metrics are defined in docs/metrics.md.

The names below are loaded on first use, so that importing this package (as the CLI does for
:class:`ScoreParams`) imports neither numpy nor torch.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

from ..constants import BONES, SYSTEMS

#: The submodule that defines each public name.
_SOURCES: dict[str, str] = {
    "ScoreParams": "params",
    "EvalPlan": "plan",
    "PlanTake": "plan",
    "default_out_dir": "plan",
    "format_makefile": "plan",
    "plan_evaluation": "plan",
    "read_plan": "plan",
    "take_prerequisites": "plan",
    "write_plan": "plan",
    "MATCH_SYSTEMS": "systems",
    "RANDOM_SEGMENT_CODES": "systems",
    "random_codes": "systems",
    "run_plan": "systems",
    "run_take": "systems",
    "stale_outputs": "systems",
    "skeleton_difference": "motion",
    "FgdExtractor": "extractor",
    "load_extractor": "extractor",
    "save_extractor": "extractor",
    "train_extractor": "extractor",
    "PAPER_RESULTS": "scoring",
    "ScoreResult": "scoring",
    "score_folders": "scoring",
    "evaluate": "report",
    "format_markdown": "report",
    "format_table": "report",
    "score_and_write": "report",
    "write_results": "report",
    "SUMMARY_METRICS": "summary",
    "format_summary": "summary",
    "summarize_runs": "summary",
}

__all__ = ["BONES", "SYSTEMS", *_SOURCES]  # one table: a new name is added in one place


def __getattr__(name: str) -> Any:
    module = _SOURCES.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(import_module(f".{module}", __name__), name)
    globals()[name] = value  # the next lookup is a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_SOURCES})
