"""Several runs (e.g. matching seeds) of one evaluation: mean ± std, and who beats whom how often.

``qpg eval-summary`` reads the runs' ``results.json`` files (``make demo-eval-seeds``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..errors import InputError
from .table import layout, number

#: (key, column, direction, digits): direction +1 higher is better, -1 lower, 0 neither.
SUMMARY_METRICS: tuple[tuple[str, str, int, int], ...] = (
    ("hellinger", "Hellinger↓", -1, 3),
    ("fgd_feature", "FGD feature↓", -1, 3),
    ("fgd_raw", "FGD raw↓", -1, 1),
    ("beat_z", "BeatAlign z↑", 1, 1),
    ("l1_diversity", "L1div", 0, 1),
    ("hand_hellinger", "hands Hellinger↓", -1, 3),
)


def _summary_value(system: dict, key: str) -> float | None:
    value = system["beat_align"]["z"] if key == "beat_z" else system.get(key)
    return None if value is None else float(value)


def summarize_runs(
    results: Sequence[str | os.PathLike[str]], *, system: str = "full", baseline: str = "random"
) -> dict:
    """Mean and standard deviation of every score over several runs of one evaluation.

    A single run's comparison of two systems can flip with the matching seed (the demo corpus'
    test split is two minutes), so ``make demo-eval-seeds`` runs the evaluation with several
    seeds and this says how often ``system`` beats ``baseline`` on each metric.

    Parameters
    ----------
    results : sequence of paths
        ``results.json`` files, or the folders holding them, of runs that differ only in
        their seed: the same reference takes and the same scoring parameters.

    Returns
    -------
    dict
        ``runs`` (the folders), ``systems`` ({name: {metric: {"mean", "std", "values"}}}) and
        ``wins`` ({metric: [runs won, runs compared]} for ``system`` against ``baseline``).

    Raises
    ------
    InputError
        For a missing or unreadable file, or runs of different takes or parameters.
    """
    runs = []
    for item in results:
        path = Path(item)
        path = path / "results.json" if path.is_dir() else path
        try:
            runs.append((path, json.loads(path.read_text())))
        except (OSError, ValueError) as exc:
            raise InputError(
                f"cannot read {path}: {exc}", hint="give results.json files or their folders"
            ) from None
    if not runs:
        raise InputError("no results to summarise", hint="give one results.json per run")

    def scoring(data: dict) -> dict:
        return {"takes": data["reference"]["takes"], "parameters": data["parameters"]}

    first_path, first = runs[0]
    reference = scoring(first)
    for path, data in runs[1:]:
        for part, value in scoring(data).items():
            if value != reference[part]:
                raise InputError(
                    f"{path} and {first_path} were scored with different {part}",
                    hint="summarise runs of one evaluation that differ only in their seed",
                )
    names = [n for n in first["systems"] if all(n in d["systems"] for _, d in runs)]
    systems: dict[str, dict] = {}
    for name in names:
        systems[name] = {}
        for key, *_ in SUMMARY_METRICS:
            values = [_summary_value(d["systems"][name], key) for _, d in runs]
            known = np.array([v for v in values if v is not None], dtype=np.float64)
            systems[name][key] = {
                "mean": float(known.mean()) if len(known) else None,
                "std": float(known.std(ddof=1)) if len(known) > 1 else None,
                "values": values,
            }
    wins: dict[str, list[int]] = {}
    if system in systems and baseline in systems:
        for key, _, direction, _ in SUMMARY_METRICS:
            if direction == 0:
                continue
            pairs = [
                (a, b)
                for a, b in zip(
                    systems[system][key]["values"], systems[baseline][key]["values"], strict=True
                )
                if a is not None and b is not None
            ]
            wins[key] = [sum(direction * (a - b) > 0 for a, b in pairs), len(pairs)]
    return {
        "runs": [str(p.parent) for p, _ in runs],
        "system": system,
        "baseline": baseline,
        "systems": systems,
        "wins": wins,
    }


def format_summary(summary: dict) -> list[str]:
    """The summary as a terminal table: mean ± std per system and metric, then the wins."""
    rows = [["system", *(label for _, label, _, _ in SUMMARY_METRICS)]]
    for name, metrics in summary["systems"].items():
        row = [name]
        for key, _, _, digits in SUMMARY_METRICS:
            m, sd = metrics[key]["mean"], metrics[key]["std"]
            row.append(number(m, digits) + ("" if sd is None else f"±{number(sd, digits)}"))
        rows.append(row)
    lines = [f"mean ± std over {len(summary['runs'])} runs ({', '.join(summary['runs'])})"]
    lines += layout(rows, ["<"] + [">"] * len(SUMMARY_METRICS))
    if summary["wins"]:
        labels = {key: label for key, label, _, _ in SUMMARY_METRICS}
        won = ", ".join(f"{labels[k]} {a}/{b}" for k, (a, b) in summary["wins"].items())
        lines.append(f"{summary['system']} better than {summary['baseline']} in: {won} runs")
    return lines
