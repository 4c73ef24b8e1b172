"""The scores written out: the terminal table, ``results.md``, speed plots, ``results.json``.

Also the two entry points that score and write: :func:`score_and_write` (``qpg score``) and
:func:`evaluate` (a whole plan in-process: run, score, write).
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from ..atomic import atomic_path, atomic_text, check_writable
from ..outputs import check_outputs
from .motion import MOTION_SUFFIXES
from .params import ScoreParams
from .plan import EvalPlan, read_plan
from .scoring import (
    MOVING_CHANNEL_STD,
    PAPER_RESULTS,
    TRANSITION_PERCENTILE,
    TRANSITION_RADIUS,
    ScoreResult,
    score_folders,
    system_names,
)
from .systems import run_plan
from .table import layout, number

log = logging.getLogger("qpg")

_COLUMNS = (
    ("system", "<"),
    ("Hellinger↓", ">"),
    ("FGD feature↓", ">"),
    ("FGD raw↓", ">"),
    ("BeatAlign↑", ">"),
    ("null (mean±std)", ">"),
    ("z↑", ">"),
    ("L1div", ">"),
    ("jerk cm/s³", ">"),
    ("acc cm/s²", ">"),
)
#: The whole-skeleton table: the hands, the channels that move, the jerk at the switches.
_SKELETON_COLUMNS = (
    ("system", "<"),
    ("hands Hellinger↓", ">"),
    ("moving channels", ">"),
    ("switches", ">"),
    ("jerk p99 at switches", ">"),
    ("× reference p99", ">"),
)
_RESULT_FILES = ("results.json", "results.md", "results.txt")


def _row(name: str, s: dict) -> list[str]:
    ba = s["beat_align"]
    null = (
        "–"
        if ba["null_mean"] is None
        else f"{number(ba['null_mean'], 3)}±{number(ba['null_std'], 3)}"
    )
    return [
        name,
        number(s["hellinger"], 3),
        number(s["fgd_feature"], 3),
        number(s["fgd_raw"], 3),
        number(ba["value"], 3),
        null,
        number(ba["z"], 1),
        number(s["l1_diversity"], 1),
        f"{number(s['jerk']['mean'], 0)}±{number(s['jerk']['std'], 0)}",
        f"{number(s['acceleration']['mean'], 1)}±{number(s['acceleration']['std'], 1)}",
    ]


def _skeleton_row(name: str, s: dict, reference: dict) -> list[str]:
    t = s.get("transitions")
    return [
        name,
        "–" if s.get("hand_hellinger") is None else number(s["hand_hellinger"], 3),
        f"{s['moving_channels']} of {reference['moving_channels']}",
        "–" if t is None else str(t["switches"]),
        "–" if t is None or t["jerk"] is None else number(t["jerk"], 0),
        "–" if t is None or t["ratio"] is None else f"{t['ratio']:.2f}",
    ]


def _skeleton_rows(result: ScoreResult) -> list[list[str]]:
    return [_skeleton_row(n, s, result.reference) for n, s in result.systems.items()]


def _caption(result: ScoreResult) -> str:
    r = result.reference
    p = result.params
    return (
        f"{len(r['takes'])} reference takes ({r['seconds'] / 60:.1f} min, {r['clips']} clips of "
        f"{p['clip_length']} frames at {p['fps']:g} fps, stride {p['clip_stride']}); FGD "
        f"extractor trained on {result.extractor['source']}"
    )


def format_table(result: ScoreResult) -> list[str]:
    """The terminal table, in the paper's layout (Hellinger, FGD feature, FGD raw) and more."""
    rows = [[c for c, _ in _COLUMNS]] + [_row(n, s) for n, s in result.systems.items()]
    skeleton = [[c for c, _ in _SKELETON_COLUMNS], *_skeleton_rows(result)]
    return [
        _caption(result),
        *layout(rows, [a for _, a in _COLUMNS]),
        "",
        f"Whole skeleton (reference: jerk p99 {number(result.reference['jerk_p99'], 0)} cm/s³)",
        *layout(skeleton, [a for _, a in _SKELETON_COLUMNS]),
    ]


def format_markdown(result: ScoreResult) -> list[str]:
    """``results.md``: the table, the parameters and the paper's numbers beside it."""
    head = [c for c, _ in _COLUMNS]
    lines = [
        "# Objective evaluation",
        "",
        _caption(result) + ".",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "|".join(":--" if a == "<" else "--:" for _, a in _COLUMNS) + "|",
    ]
    lines += ["| " + " | ".join(_row(n, s)) + " |" for n, s in result.systems.items()]
    lines += [
        "",
        "Hellinger distance average of the joint-speed histograms and FGD on feature and raw data "
        "space are the paper's three columns (lower is better; the reference scores 0). "
        "BeatAlign is the mean over audio onsets of exp(−d²/2σ²) to the nearest motion beat; "
        "its null is the same motion shifted in time (circularly, by at least "
        f"{result.params['min_shift']:g} s, {result.params['shifts']} shifts), and z says how "
        "many null standard deviations the value lies above it. L1div: mean L1 distance of a "
        "pose to its take's mean pose (cm). Jerk and acceleration: mean ± std over takes.",
        "",
        "## The whole skeleton",
        "",
        "| " + " | ".join(c for c, _ in _SKELETON_COLUMNS) + " |",
        "|" + "|".join(":--" if a == "<" else "--:" for _, a in _SKELETON_COLUMNS) + "|",
        *("| " + " | ".join(row) + " |" for row in _skeleton_rows(result)),
        "",
        "Hands Hellinger: distance of the histograms of the rotation speeds (deg/s) of the wrists "
        "and every joint below them. Moving channels: rotation channels whose standard deviation "
        f"over the takes exceeds {MOVING_CHANNEL_STD:g}°, against the reference's count. "
        "Switches: where the output changed source (from each take's trace); the jerk there is "
        f"the {TRANSITION_PERCENTILE:g}th percentile of the 15 joints' jerk within "
        f"{TRANSITION_RADIUS} frames of a switch (cm/s³), against the same percentile of the "
        "reference's jerk everywhere, its takes cut to the system's lengths (uncut: "
        f"{number(result.reference['jerk_p99'], 0)} cm/s³).",
        "",
        "## The paper's numbers (BEAT, for comparison)",
        "",
        "Other data, other FGD extractor and another number of clips: compare rankings, not "
        "values.",
        "",
        "| method | Hellinger↓ | FGD feature↓ | FGD raw↓ |",
        "|:--|--:|--:|--:|",
    ]
    lines += [
        f"| {name} | {h:.3f} | {f:.3f} | {r:.3f} |" for name, (h, f, r) in PAPER_RESULTS.items()
    ]
    lines += ["", "## Parameters", "", "```json"]
    lines += json.dumps(result.params, indent=1, sort_keys=True).splitlines()
    lines += ["```", ""]
    if result.warnings:
        lines += ["## Warnings", "", *(f"- {w}" for w in result.warnings), ""]
    return lines


def _plot_histograms(result: ScoreResult, out_dir: Path) -> list[Path]:
    # Imported here: matplotlib is an optional dependency (qpg[render]); without it the scores
    # are written without their plots.
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log.warning("matplotlib is not installed: no histogram plots (pip install 'qpg[render]')")
        return []
    edges = np.asarray(result.histograms["edges"])
    ref = np.asarray(result.histograms["reference"])
    if ref.ndim == 2:  # per-joint histograms: plot their mean
        ref = ref.mean(axis=0)
    written = []
    for name, s in result.systems.items():
        hist = np.asarray(result.histograms[name])
        if hist.ndim == 2:
            hist = hist.mean(axis=0)
        fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=100)
        ax.stairs(ref, edges, label="ground truth", color="black", linewidth=1.5)
        ax.stairs(hist, edges, label=name, color="tab:orange", fill=True, alpha=0.5)
        ax.set_yscale("log")  # slow joints fill the first bins; the tail is where systems differ
        ax.set_xlabel("joint speed (cm/s)")
        ax.set_ylabel("fraction of frames × joints")
        ax.set_title(f"{name}: Hellinger distance {number(s['hellinger'], 3)}")
        ax.legend()
        fig.tight_layout()
        path = out_dir / f"speed_{_safe_name(name)}.png"
        with atomic_path(path) as tmp:
            # no software/date metadata: the same scores give the same bytes
            fig.savefig(tmp, format="png", metadata={"Software": None})
        plt.close(fig)
        written.append(path)
    return written


def _safe_name(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def _motion(folder: str | os.PathLike[str]) -> list[Path]:
    """The scored files of a folder (BVH and BEAT2 npz)."""
    return sorted(p for suffix in MOTION_SUFFIXES for p in Path(folder).glob(f"*{suffix}"))


def _check_score_files(
    out_dir: Path,
    names: Sequence[str],
    *,
    gt_dir: str | os.PathLike[str],
    pred_dirs: Sequence[str | os.PathLike[str]],
    audio_dir: str | os.PathLike[str] | None,
    plan: str | os.PathLike[str] | None = None,
    extractor: str | os.PathLike[str] | None = None,
    smplx_model: str | os.PathLike[str] | None = None,
) -> None:
    """Refuse results, plots or an extractor that would overwrite a scored file or each other."""
    outputs: list = [("-o", out_dir / n) for n in _RESULT_FILES]
    outputs += [("-o", out_dir / f"speed_{_safe_name(n)}.png") for n in names]
    outputs.append(("--extractor", extractor))  # also read, when it matches: not an input here
    audio = Path(audio_dir if audio_dir is not None else gt_dir)
    inputs: list = [("GT_DIR", p) for p in _motion(gt_dir)]
    inputs += [("PRED_DIR", p) for d in pred_dirs for p in _motion(d)]
    inputs += [("--audio-dir", p) for p in sorted(audio.glob("*.wav"))]
    inputs.append(("--plan", plan))
    inputs.append(("--smplx-model", smplx_model))
    check_outputs(outputs, inputs)


def _relative(path: str | None, base: Path) -> str | None:
    if path is None:
        return None
    return os.path.relpath(Path(path).resolve(), base.resolve())


def write_results(result: ScoreResult, out_dir: str | os.PathLike[str]) -> list[Path]:
    """Write ``results.json``, ``results.md``, ``results.txt`` (the terminal table) and
    ``speed_<system>.png`` into ``out_dir``. Paths inside ``results.json`` are relative to it.

    Returns
    -------
    list of Path
        The files written.
    """
    out_dir = Path(out_dir)
    systems = result.systems.values()
    _check_score_files(
        out_dir,
        list(result.systems),
        gt_dir=result.reference["folder"],
        pred_dirs=[s["folder"] for s in systems],
        audio_dir=result.reference["audio_folder"],
    )
    check_writable(out_dir / "results.json")
    data = result.to_json()
    data["reference"] = {
        **data["reference"],
        "folder": _relative(data["reference"]["folder"], out_dir),
        "audio_folder": _relative(data["reference"]["audio_folder"], out_dir),
    }
    data["extractor"] = {**data["extractor"], "file": _relative(data["extractor"]["file"], out_dir)}
    data["systems"] = {
        n: {**s, "folder": _relative(s["folder"], out_dir)} for n, s in data["systems"].items()
    }
    written = []
    # plots first, the results last: results.json is make's target, so it marks completion
    written += _plot_histograms(result, out_dir)
    for name, text in (
        ("results.md", "\n".join(format_markdown(result))),
        ("results.txt", "\n".join(format_table(result)) + "\n"),
        ("results.json", json.dumps(data, indent=1, sort_keys=False, allow_nan=False) + "\n"),
    ):
        with atomic_text(out_dir / name) as fh:
            fh.write(text)
        written.append(out_dir / name)
    return written


def evaluate(
    plan: EvalPlan,
    *,
    params: ScoreParams | None = None,
    progress: Callable[[str, str], None] | None = None,
    warn: Callable[[str], None] | None = None,
) -> ScoreResult:
    """Run a whole plan in-process and score it: :func:`~qpg_cli.evaluate.systems.run_plan`,
    then :func:`~qpg_cli.evaluate.scoring.score_folders` of every system against ``OUT/gt``,
    written by :func:`write_results` into ``OUT``.

    The FGD extractor is ``OUT/fgd_extractor.h5`` (reused when it matches).
    """
    out = Path(plan.out_dir)
    _check_score_files(  # before any run: the results' names are known from the plan
        out,
        list(plan.systems),
        gt_dir=out / "gt",
        pred_dirs=[out / s for s in plan.systems],
        audio_dir=None,
        plan=plan.path,
        extractor=out / "fgd_extractor.h5",
    )
    run_plan(plan, progress=progress, warn=warn)
    result = score_folders(
        out / "gt",
        [out / s for s in plan.systems],
        plan=plan,
        extractor=out / "fgd_extractor.h5",
        params=params,
    )
    write_results(result, out)
    return result


def score_and_write(
    gt_dir: str | os.PathLike[str],
    pred_dirs: Sequence[str | os.PathLike[str]],
    *,
    out_dir: str | os.PathLike[str] | None = None,
    audio_dir: str | os.PathLike[str] | None = None,
    plan: EvalPlan | str | os.PathLike[str] | None = None,
    extractor: str | os.PathLike[str] | None = None,
    params: ScoreParams | None = None,
    smplx_model: str | os.PathLike[str] | None = None,
) -> tuple[ScoreResult, list[Path]]:
    """``qpg score``: :func:`~qpg_cli.evaluate.scoring.score_folders`, then
    :func:`write_results`.

    ``out_dir`` defaults to the folder above ``gt_dir`` (``out/demo`` for ``out/demo/gt``), the
    extractor to ``<plan's out_dir or out_dir>/fgd_extractor.h5``.

    Returns
    -------
    result : ScoreResult
    written : list of Path
    """
    plan_file = plan.path if isinstance(plan, EvalPlan) else plan
    if plan is not None and not isinstance(plan, EvalPlan):
        plan = read_plan(plan)
    out = Path(out_dir) if out_dir is not None else Path(gt_dir).resolve().parent
    if extractor is None:
        extractor = (Path(plan.out_dir) if plan is not None else out) / "fgd_extractor.h5"
    _check_score_files(
        out,
        system_names([Path(p) for p in pred_dirs]),
        gt_dir=gt_dir,
        pred_dirs=pred_dirs,
        audio_dir=audio_dir,
        plan=plan_file,
        extractor=extractor,
        smplx_model=smplx_model,
    )
    check_writable(out / "results.json")
    result = score_folders(
        gt_dir,
        pred_dirs,
        audio_dir=audio_dir,
        plan=plan,
        extractor=extractor,
        params=params,
        smplx_model=smplx_model,
    )
    return result, write_results(result, out)
