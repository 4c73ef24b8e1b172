"""Scoring folders of motion against a reference folder (``qpg score``): every metric per system.

The folders hold BVH or BEAT2 npz files (:func:`~qpg_cli.evaluate.motion.read_motion`); the
joints scored are those of the reference's layout (BEAT's 15, or SMPL-X's 13 upper-body joints
and its fingers for the hands).

Per system: Hellinger distance of the joint-speed histograms, FGD on feature space (the
extractor's features) and on raw data space (the z-scored windows), BeatAlign with its
time-shifted null and z-score, L1 diversity, jerk and acceleration; and on the whole skeleton,
the Hellinger distance of the hands' rotation-speed histograms, the count of moving channels,
and the jerk around the output's switches (definitions in docs/metrics.md §9, the math in
:mod:`qpg_cli.metrics`).
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .. import __version__
from ..audio import load_audio
from ..constants import SAMPLE_RATE
from ..errors import InputError
from ..layout import BEAT
from ..metrics import (
    audio_onsets,
    beat_align,
    beat_align_null,
    beat_align_z,
    boundary_jerk,
    clip_windows,
    frechet_distance,
    hellinger_distance,
    jerk_and_acceleration,
    jerk_magnitude,
    l1_diversity,
    moving_channels,
    rotation_speed_histogram,
    speed_histogram,
)
from .bodies import Bodies
from .extractor import FgdExtractor, get_extractor
from .motion import MOTION_SUFFIXES, Motion, load_reference, load_system, motion_files
from .params import ScoreParams
from .plan import EvalPlan

log = logging.getLogger("qpg")

#: Bins of the hands' rotation-speed histogram (deg/s); faster speeds go to the last bin. The
#: real BEAT sample's wrists move at 124 deg/s at the 95th percentile, its fingers at 27–62.
HAND_BIN_WIDTH = 2.0
HAND_MAX_SPEED = 300.0
#: A rotation channel moves when its standard deviation over the takes exceeds this (degrees).
MOVING_CHANNEL_STD = 0.01
#: Frames either side of a switch whose jerk counts as the transition's.
TRANSITION_RADIUS = 2
#: The percentile of jerk compared at the transitions and in the reference.
TRANSITION_PERCENTILE = 99.0

#: The paper's BEAT table (QPGesture, CVPR 2023): Hellinger distance average, FGD on feature
#: space, FGD on raw data space. Other data, extractor and clip count: compare rankings only.
PAPER_RESULTS: dict[str, tuple[float, float, float]] = {
    "GT": (0.0, 0.0, 0.0),
    "StyleGestures": (0.136, 35.842, 9846.927),
    "KNN": (0.364, 43.030, 12470.061),
    "CaMN": (0.149, 52.496, 10549.455),
    "QPGesture": (0.136, 19.921, 5742.281),
}


@dataclass
class ScoreResult:
    """The scores of several systems against one reference set.

    Attributes
    ----------
    reference : dict
        ``folder``, ``takes`` (stems), ``frames``, ``seconds``, ``clips`` and BeatAlign audio info.
    systems : dict
        Per system (in the order given) its ``folder`` and metrics; see :func:`score_folders`.
    params : dict
        :class:`ScoreParams` as a dict.
    extractor : dict
        Where the FGD extractor came from and how it was trained.
    histograms : dict
        ``edges`` and, per system and for ``reference``, the speed histogram (for the plots).
    """

    reference: dict
    systems: dict
    params: dict
    extractor: dict
    histograms: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        return {
            "qpg_version": __version__,
            "reference": self.reference,
            "parameters": self.params,
            "extractor": self.extractor,
            "systems": self.systems,
            "paper": {
                name: dict(zip(("hellinger", "fgd_feature", "fgd_raw"), v, strict=True))
                for name, v in PAPER_RESULTS.items()
            },
            "warnings": self.warnings,
        }


def _fd(a: np.ndarray, b: np.ndarray) -> float:
    # Identical sets are at distance 0 by definition; the formula would give rounding noise.
    if a.shape == b.shape and np.array_equal(a, b):
        return 0.0
    return frechet_distance(a, b)


def _weighted_mean(values: np.ndarray, weights: np.ndarray) -> float:
    return float(np.sum(values * weights) / np.sum(weights))


def _clips(positions: list[np.ndarray], ex: FgdExtractor, params: ScoreParams) -> np.ndarray:
    """The z-scored FGD windows of a set of takes, flattened."""
    return clip_windows(
        positions, length=params.clip_length, stride=params.clip_stride, mean=ex.mean, std=ex.std
    )


def _histogram(positions: list[np.ndarray], params: ScoreParams) -> tuple[np.ndarray, float]:
    """The joint-speed histogram of a set of takes and the fraction of speeds above it."""
    return speed_histogram(
        positions,
        fps=params.fps,
        bin_width=params.bin_width,
        max_speed=params.max_speed,
        clip_overflow=params.clip_overflow,
        per_joint=params.per_joint,
    )


def _hand_histogram(motion: Sequence[Motion], lengths: Sequence[int]) -> np.ndarray:
    """The pooled rotation-speed histogram of the takes' hands, each cut to its length."""
    speeds = [m.hand_speed[: max(0, n - 1)] for m, n in zip(motion, lengths, strict=True)]
    return rotation_speed_histogram(speeds, bin_width=HAND_BIN_WIDTH, max_speed=HAND_MAX_SPEED)


def _hellinger(histogram: np.ndarray, reference: np.ndarray) -> float:
    """:func:`~qpg_cli.metrics.hellinger_distance`, and 0 for a histogram equal to the
    reference's (so that the reference scored against itself, or two empty ones, give 0)."""
    return 0.0 if np.array_equal(histogram, reference) else hellinger_distance(histogram, reference)


def _moving_count(motion: Sequence[Motion]) -> int:
    """Rotation channels that move over the takes, pooled by name (takes of other skeletons
    add their own channels)."""
    names = sorted({name for m in motion for name in m.channel_names})
    slot = {name: k for k, name in enumerate(names)}
    moments = []
    for m in motion:
        full = np.zeros((3, len(names)))  # a channel a take lacks: 0 frames
        full[:, [slot[name] for name in m.channel_names]] = m.channels
        moments.append(full)
    return int(moving_channels(moments, threshold=MOVING_CHANNEL_STD).sum())


def _transitions(
    motion: Sequence[Motion], positions: list[np.ndarray], params: ScoreParams, reference: float
) -> dict | None:
    """The jerk percentile within :data:`TRANSITION_RADIUS` frames of every switch, or None."""
    if any(m.boundaries is None for m in motion):
        return None
    near = [
        boundary_jerk(p, m.boundaries, fps=params.fps, radius=TRANSITION_RADIUS)
        for m, p in zip(motion, positions, strict=True)
    ]
    values = np.concatenate(near) if near else np.zeros(0)
    inside = sum(
        int(((m.boundaries >= 0) & (m.boundaries < len(p))).sum())
        for m, p in zip(motion, positions, strict=True)
    )
    if values.size == 0:
        return {"switches": inside, "jerk": None, "ratio": None}
    jerk = float(np.percentile(values, TRANSITION_PERCENTILE))
    return {"switches": inside, "jerk": jerk, "ratio": jerk / reference if reference else None}


class _Reference:
    """Reference-side quantities for one set of per-take lengths (cached across systems)."""

    def __init__(
        self,
        positions: list[np.ndarray],
        ex: FgdExtractor,
        params: ScoreParams,
        motion: Sequence[Motion],
    ):
        self.clips = _clips(positions, ex, params)
        self.features = ex.embed(self.clips) if len(self.clips) else np.zeros((0, 1))
        self.hist, self.overflow = _histogram(positions, params)
        self.hand_hist = _hand_histogram(motion, [len(p) for p in positions])
        jerk = np.concatenate([jerk_magnitude(p, fps=params.fps).reshape(-1) for p in positions])
        self.jerk = float(np.percentile(jerk, TRANSITION_PERCENTILE))


def _beat_scores(
    onsets: dict[str, np.ndarray],
    positions: dict[str, np.ndarray],
    stems: list[str],
    ex: FgdExtractor,
    params: ScoreParams,
) -> dict:
    """BeatAlign over the takes with audio, its shifted null and the z-score."""
    kw = {
        "sigma": params.sigma,
        "order": params.order,
        "min_speed": params.min_speed,
        "mean_speed": ex.mean_speed,
        "trim": params.trim,
    }
    raw, null, weights, used = [], [], [], []
    for k, stem in enumerate(stems):
        if stem not in onsets:
            continue
        pos = positions[stem]
        if pos.shape[0] / params.fps < 2 * params.min_shift + 1.0 / params.fps:
            continue  # no admissible shift: left out of both the value and its null
        value = beat_align(onsets[stem], pos, fps=params.fps, **kw)
        if not math.isfinite(value):
            continue  # no audio onset inside the trimmed window
        _, _, shifted = beat_align_null(
            onsets[stem],
            pos,
            fps=params.fps,
            shifts=params.shifts,
            min_shift=params.min_shift,
            seed=params.seed + k,
            **kw,
        )
        raw.append(value)
        null.append(shifted)
        weights.append(pos.shape[0])
        used.append(stem)
    if not raw:
        return {"value": None, "null_mean": None, "null_std": None, "z": None, "takes": 0}
    w = np.asarray(weights, dtype=np.float64)
    value = _weighted_mean(np.asarray(raw), w)
    # The null of the duration-weighted mean: shift s of every take averaged alike.
    shifted = np.stack(null)  # (takes, shifts); nan where a shift left no onset
    per_shift = np.array(
        [
            _weighted_mean(shifted[ok, s], w[ok])
            for s in range(shifted.shape[1])
            if (ok := np.isfinite(shifted[:, s])).any()
        ]
    )
    mean = float(per_shift.mean())
    std = float(per_shift.std(ddof=1)) if len(per_shift) > 1 else float("nan")
    z = beat_align_z(value, mean, std)
    return {
        "value": value,
        "null_mean": mean,
        "null_std": std if math.isfinite(std) else None,
        "z": z if math.isfinite(z) else None,
        "takes": len(used),
    }


def _audio_onsets(
    stems: list[str], audio_dir: Path | None, warnings: list[str]
) -> dict[str, np.ndarray]:
    if audio_dir is None:
        return {}
    if not audio_dir.is_dir():
        raise InputError("audio folder not found", path=audio_dir)
    out = {}
    missing = []
    for stem in stems:
        path = audio_dir / f"{stem}.wav"
        if not path.is_file():
            missing.append(stem)
            continue
        out[stem] = audio_onsets(load_audio(path, sr=SAMPLE_RATE), sr=SAMPLE_RATE)
    if missing:
        msg = (
            f"{audio_dir}: no .wav for {len(missing)} of {len(stems)} takes "
            f"({', '.join(missing[:3])}{', …' if len(missing) > 3 else ''}): "
            "BeatAlign leaves them out"
        )
        log.warning(msg)
        warnings.append(msg)
    return out


def _listing(folder: Path) -> list[Path]:
    """The motion files of a folder by name alone (none when it is not a folder)."""
    if not folder.is_dir():
        return []
    return [p for p in folder.iterdir() if p.suffix in MOTION_SUFFIXES]


def system_names(pred_dirs: Sequence[Path], names: Sequence[str] | None = None) -> list[str]:
    """The systems' names: given, else the folder names (a repeated one is the whole path)."""
    names = list(names) if names is not None else [p.name or str(p) for p in pred_dirs]
    if len(names) != len(pred_dirs):
        raise ValueError("one name per prediction folder")
    seen: dict[str, int] = {}
    for i, n in enumerate(names):
        if n in seen:
            names[i] = str(pred_dirs[i])
        seen[n] = i
    return names


def score_folders(
    gt_dir: str | os.PathLike[str],
    pred_dirs: Sequence[str | os.PathLike[str]],
    *,
    audio_dir: str | os.PathLike[str] | None = None,
    plan: EvalPlan | None = None,
    extractor: str | os.PathLike[str] | None = None,
    params: ScoreParams | None = None,
    names: Sequence[str] | None = None,
    smplx_model: str | os.PathLike[str] | None = None,
) -> ScoreResult:
    """Score folders of BVH or BEAT2 npz against a reference folder (``qpg score``).

    Every ``<stem>.bvh`` or ``<stem>.npz`` of ``gt_dir`` is a reference take; each prediction
    folder must hold a file of the same stem and skeleton (joint names and hierarchy of the
    scored upper-body joints: BEAT's 15, or SMPL-X's 13 when the reference is SMPL-X motion) for
    each. Positions come from forward kinematics at ``params.fps`` (other frame rates are
    resampled); each prediction is trimmed to its reference's length (and the reference to the
    prediction's, if that is shorter, which is reported), so both sides use the same windows.

    An npz is read onto the SMPL-X skeleton of its body shape: the rest joints come from
    ``smplx_model`` when given, else from the plan's BEAT2 database (which stores each training
    speaker's shape); a prediction scored on the reference's bones (the default) needs neither,
    it is read on its reference take's skeleton.

    Parameters
    ----------
    gt_dir : path
        The reference (ground-truth) folder.
    pred_dirs : sequence of path
        One folder per system; the folder name is the system's name.
    audio_dir : path, optional
        ``<stem>.wav`` speech of each take, for BeatAlign; default ``gt_dir`` when it holds any
        ``.wav``. Without audio the BeatAlign columns are empty.
    plan : EvalPlan, optional
        The evaluation plan: the FGD extractor is then trained on the database's training takes.
        Without it, it is trained on the reference motion itself (and says so).
    extractor : path, optional
        HDF5 file of the extractor: reused when its training data and parameters match, else
        (re)trained and written there.
    params : ScoreParams, optional
    names : sequence of str, optional
        System names instead of the folder names.
    smplx_model : path, optional
        The SMPL-X model file (``SMPLX_NEUTRAL_2020.npz``), for npz files (see above).

    Returns
    -------
    ScoreResult
        Per system: ``hellinger``, ``fgd_feature``, ``fgd_raw`` (with ``clips``, the N of both
        sets), ``speed_overflow`` (fraction of speeds above the top bin), ``beat_align``
        (``value``, ``null_mean``, ``null_std``, ``z``, ``takes``), ``l1_diversity`` (cm),
        ``jerk`` and ``acceleration`` (mean and std over takes, cm/s³ and cm/s²), the trimmed
        frames, and on the whole skeleton ``hand_hellinger`` (a file without fingers is scored
        on its wrists), ``moving_channels`` (the reference's count is in ``reference``) and
        ``transitions`` (``switches``, ``jerk``: the :data:`TRANSITION_PERCENTILE` of jerk
        within :data:`TRANSITION_RADIUS` frames of them, ``ratio`` to the same percentile of
        the reference's jerk with its takes cut to the system's lengths (``reference``'s
        ``jerk_p99``: uncut); None without traces).

    Raises
    ------
    InputError
        For a missing or empty folder, a prediction folder missing takes (named), a file of
        another skeleton (saying how it differs), motion too short for one FGD clip, or an npz
        whose skeleton is not known (saying what to give).
    """
    params = params or ScoreParams()
    gt_dir = Path(gt_dir)
    pred_dirs = [Path(p) for p in pred_dirs]
    if not pred_dirs:
        raise InputError("no prediction folder to score", hint="give GT_DIR PRED_DIR...")
    names = system_names(pred_dirs, names)
    warnings: list[str] = []

    ref_files = motion_files(gt_dir, what="reference folder")
    bodies = None
    if smplx_model is not None or any(
        p.suffix == ".npz" for folder in (gt_dir, *pred_dirs) for p in _listing(folder)
    ):  # the model, or the database's shapes, are read only for npz files
        bodies = Bodies.open(
            smplx_model=smplx_model, database=plan.database if plan is not None else None
        )
    reference, layout = load_reference(ref_files, fps=params.fps, bodies=bodies)
    stems = list(reference)
    systems = {
        name: load_system(d, reference, ref_files, params, layout=layout, bodies=bodies)
        for name, d in zip(names, pred_dirs, strict=True)
    }
    if audio_dir is None and any(gt_dir.glob("*.wav")):
        audio_dir = gt_dir
    onsets = _audio_onsets(stems, Path(audio_dir) if audio_dir is not None else None, warnings)

    ex = get_extractor(
        Path(extractor) if extractor is not None else None,
        params=params,
        plan=plan,
        reference=reference,
        joints=layout.upper_body,
    )
    cache: dict[tuple[int, ...], _Reference] = {}
    results: dict[str, dict] = {}
    histograms: dict[str, list] = {}
    for name, folder in zip(names, pred_dirs, strict=True):
        motion = systems[name]
        lengths = tuple(
            min(reference[s].positions.shape[0], motion[s].positions.shape[0]) for s in stems
        )
        short = [
            s for s, n in zip(stems, lengths, strict=True) if n < reference[s].positions.shape[0]
        ]
        if short:
            worst = max(
                reference[s].positions.shape[0] - motion[s].positions.shape[0] for s in short
            )
            msg = (
                f"{name}: {len(short)} take(s) shorter than the reference (by up to {worst} "
                "frames): the reference is cut to match on those"
            )
            log.warning(msg)
            warnings.append(msg)
        turned = max(m.bone_turn for m in motion.values())
        if turned > 30.0:
            msg = (
                f"{name}: a bone points {turned:.0f}° away from the reference's; with --bones "
                "reference its rotations are read on the reference's rest pose"
            )
            log.warning(msg)
            warnings.append(msg)
        if lengths not in cache:
            cache[lengths] = _Reference(
                [reference[s].positions[:n] for s, n in zip(stems, lengths, strict=True)],
                ex,
                params,
                [reference[s] for s in stems],
            )
        ref = cache[lengths]
        if len(ref.clips) < 2:
            raise InputError(
                f"the reference gives {len(ref.clips)} clip(s) of {params.clip_length} frames; "
                "FGD needs at least 2",
                path=gt_dir,
                hint="score more or longer takes, or lower --clip-length",
            )
        pos = [motion[s].positions[:n] for s, n in zip(stems, lengths, strict=True)]
        clips = _clips(pos, ex, params)
        hist, overflow = _histogram(pos, params)
        jerks = np.array([jerk_and_acceleration(p, fps=params.fps) for p in pos])
        takes = [motion[s] for s in stems]
        results[name] = {
            "folder": str(folder),
            "takes": len(stems),
            "frames": int(sum(lengths)),
            "clips": len(clips),
            "hellinger": _hellinger(hist, ref.hist),
            "fgd_feature": _fd(ex.embed(clips), ref.features),
            "fgd_raw": _fd(clips, ref.clips),
            "speed_overflow": overflow,
            "beat_align": _beat_scores(
                onsets, dict(zip(stems, pos, strict=True)), stems, ex, params
            ),
            "l1_diversity": l1_diversity(pos),
            "jerk": {"mean": float(jerks[:, 0].mean()), "std": float(jerks[:, 0].std())},
            "acceleration": {"mean": float(jerks[:, 1].mean()), "std": float(jerks[:, 1].std())},
            "hand_hellinger": _hellinger(_hand_histogram(takes, lengths), ref.hand_hist),
            "moving_channels": _moving_count(takes),
            "transitions": _transitions(takes, pos, params, ref.jerk),
            "frames_dropped": int(
                sum(motion[s].positions.shape[0] - n for s, n in zip(stems, lengths, strict=True))
            ),
            "reference_frames_cut": int(
                sum(
                    reference[s].positions.shape[0] - n for s, n in zip(stems, lengths, strict=True)
                )
            ),
        }
        histograms[name] = np.asarray(hist).tolist()
    full = tuple(reference[s].positions.shape[0] for s in stems)
    if full not in cache:
        cache[full] = _Reference(
            [reference[s].positions for s in stems], ex, params, [reference[s] for s in stems]
        )
    ref_all = cache[full]
    histograms["reference"] = np.asarray(ref_all.hist).tolist()
    n_bins = ref_all.hist.shape[-1]
    histograms["edges"] = (np.arange(n_bins + 1) * params.bin_width).tolist()
    ref_info = {
        "folder": str(gt_dir),
        "takes": stems,
        "frames": int(sum(full)),
        "seconds": round(sum(full) / params.fps, 3),
        "clips": len(ref_all.clips),
        "speed_overflow": ref_all.overflow,
        "audio_folder": None if audio_dir is None else str(audio_dir),
        "takes_with_audio": len(onsets),
        "audio_onsets": int(sum(len(v) for v in onsets.values())),
        "moving_channels": _moving_count([reference[s] for s in stems]),
        "jerk_p99": ref_all.jerk,
        # the joints scored, where they are not BEAT's (whose results stay as they were)
        **(
            {}
            if layout == BEAT
            else {
                "layout": layout.name,
                "joints": list(layout.upper_body),
                "hand_joints": list(layout.hands),
            }
        ),
    }
    ex_info = {
        "file": None if extractor is None else str(extractor),
        "source": ex.source,
        "fingerprint": ex.fingerprint,
        "training_clips": ex.n_clips,
        "final_loss": ex.loss,
        **{k: ex.params[k] for k in sorted(ex.params) if k != "joints"},
    }
    return ScoreResult(
        reference=ref_info,
        systems=results,
        params=asdict(params),
        extractor=ex_info,
        histograms=histograms,
        warnings=warnings,
    )
