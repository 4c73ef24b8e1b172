"""The evaluation plan (``qpg eval-plan``): the takes of one split, the systems, ``eval.mk``.

A plan is checked against the database (same corpus fingerprint), so that the reference motion
is the motion the database was built from. It is written as ``OUT/plan.json`` and
``OUT/eval.mk``, a makefile with one target per system and take; both are rewritten only when
their content changes, so their time stamps (and make's view of what is up to date) survive a
rerun.

A BEAT2 database's corpus is a BEAT2 root (:mod:`qpg_cli.corpus_beat2`): its takes are found
and split as the build found them (the csv, or the rule it was built with), and each take's
SMPL-X skeleton (its rest joints, part of the fingerprint) comes from the database's stored body
shapes, or from the model file where a take's shape is not stored; the plan keeps each distinct
skeleton once (:attr:`EvalPlan.bodies`).
"""

from __future__ import annotations

import json
import os
import shlex
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

from .. import __version__
from ..atomic import atomic_text, check_writable
from ..constants import DEFAULT_EVAL_SPLIT, FEATURE_FPS, SPLIT_RULES, SPLITS, SYSTEMS
from ..corpus import Take, corpus_fingerprint, discover_takes, split_takes
from ..corpus_beat2 import SPLIT_FILE, discover_beat2
from ..database import open_database
from ..errors import CorpusError, InputError, check_seed
from ..outputs import check_outputs

if TYPE_CHECKING:
    from ..database import GestureDatabase

#: A BEAT2 take's SMPL-X rest joints, (55, 3) in metres, as nested tuples (as ``Take`` has them).
Body = tuple[tuple[float, ...], ...]

PLAN_FORMAT = "qpg-eval-plan"
PLAN_VERSION = 1


@dataclass(frozen=True)
class PlanTake:
    """One take of a plan: where its files are and which part of it the database uses.

    Attributes
    ----------
    stem : str
        File stem, the output name (``<system>/<stem>.bvh``).
    index : int
        Index of the take in the database's ``/takes``.
    bvh : str or None
        The corpus motion of a BEAT take (None for a BEAT2 take).
    wav : str
        The corpus audio.
    transcript : str or None
        The corpus transcript, if any.
    start_frame : int
        First 60 fps frame of the part used (non-zero for the halves of a split take).
    n_frames : int
        60 fps frames used (cropped to the audio, as in the database).
    npz : str or None
        The corpus motion of a BEAT2 take (SMPL-X npz).
    body : int or None
        A BEAT2 take's skeleton: its index in :attr:`EvalPlan.bodies`.
    """

    stem: str
    index: int
    bvh: str | None
    wav: str
    transcript: str | None
    start_frame: int
    n_frames: int
    npz: str | None = None
    body: int | None = None

    @property
    def seconds(self) -> float:
        return self.n_frames / FEATURE_FPS

    @property
    def motion_file(self) -> str:
        """The corpus motion: the BVH, or a BEAT2 take's npz."""
        motion = self.bvh if self.bvh is not None else self.npz
        if motion is None:
            raise ValueError(f"take {self.stem} has no motion file")
        return motion

    def to_json(self) -> dict:
        """The take as ``plan.json`` holds it (a BEAT take without the BEAT2 keys, as before)."""
        data = asdict(self)
        for key in ("npz", "body"):
            if data[key] is None:
                del data[key]
        return data


@dataclass(frozen=True)
class EvalPlan:
    """What an evaluation runs: the takes of one split, the systems and where outputs go.

    Paths are kept as given (relative ones relative to the folder the plan is used from, as make
    runs every command from the same folder).
    """

    database: str
    corpus: str
    split: str
    systems: tuple[str, ...]
    seed: int
    out_dir: str
    fingerprint: str
    takes: tuple[PlanTake, ...]
    train: tuple[PlanTake, ...]
    #: The SMPL-X rest joints of the BEAT2 takes, each distinct one once (none for BEAT).
    bodies: tuple[Body, ...] = ()

    @property
    def path(self) -> Path:
        """``OUT/plan.json``."""
        return Path(self.out_dir) / "plan.json"

    @property
    def makefile(self) -> Path:
        """``OUT/eval.mk``."""
        return Path(self.out_dir) / "eval.mk"

    def output(self, system: str, stem: str) -> Path:
        """``OUT/<system>/<stem>.bvh``."""
        return Path(self.out_dir) / system / f"{stem}.bvh"

    def take(self, stem: str) -> PlanTake:
        for t in self.takes:
            if t.stem == stem:
                return t
        shown = ", ".join(t.stem for t in self.takes[:5])
        more = f" and {len(self.takes) - 5} more" if len(self.takes) > 5 else ""
        raise InputError(
            f"take {stem!r} is not in the plan's {self.split} split ({shown}{more})",
            path=self.path,
        )

    def to_json(self) -> dict:
        return {
            "format": PLAN_FORMAT,
            "version": PLAN_VERSION,
            "database": self.database,
            "corpus": self.corpus,
            "split": self.split,
            "systems": list(self.systems),
            "seed": self.seed,
            "out_dir": self.out_dir,
            "fingerprint": self.fingerprint,
            "takes": [t.to_json() for t in self.takes],
            "train": [t.to_json() for t in self.train],
            **({"bodies": [[list(row) for row in b] for b in self.bodies]} if self.bodies else {}),
        }

    def rest_joints(self, take: PlanTake) -> Body | None:
        """The SMPL-X rest joints of a BEAT2 take (None for a BEAT take)."""
        return None if take.body is None else self.bodies[take.body]


def _check_systems(systems: Iterable[str]) -> tuple[str, ...]:
    systems = tuple(systems)
    unknown = [s for s in systems if s not in SYSTEMS]
    if unknown:
        raise InputError(
            f"unknown system(s) {', '.join(unknown)}", hint=f"choose from {', '.join(SYSTEMS)}"
        )
    if not systems:
        raise InputError("no system to evaluate", hint=f"choose from {', '.join(SYSTEMS)}")
    # 'gt' is the reference and the input of every other system: always part of a plan.
    return tuple(s for s in SYSTEMS if s in systems or s == "gt")


def default_out_dir(db: str | os.PathLike[str]) -> Path:
    """``out/<database file stem>``, e.g. ``out/demo`` for ``db/demo.h5``."""
    return Path("out") / Path(db).stem


def plan_evaluation(
    db: str | os.PathLike[str],
    corpus: str | os.PathLike[str],
    *,
    split: str = DEFAULT_EVAL_SPLIT,
    systems: Sequence[str] = SYSTEMS,
    seed: int = 0,
    out_dir: str | os.PathLike[str] | None = None,
    smplx_model: str | os.PathLike[str] | None = None,
    warn: Callable[[str], None] | None = None,
) -> EvalPlan:
    """Plan the evaluation of a database on one split of its corpus.

    The corpus is discovered and split with the database's own settings (split rule, speakers,
    types; for BEAT2 the csv and ``additional``) and must give the database's fingerprint, so
    that the reference motion is the motion the database was built from.

    Parameters
    ----------
    db : path
        The database file.
    corpus : path
        The corpus folder it was built from.
    split : {"test", "val", "train"}
        The takes to evaluate on.
    systems : sequence of str
        Systems to run (:data:`qpg_cli.constants.SYSTEMS`); ``gt`` is always included.
    seed : int
        Seed of ``qpg match`` and of the random baseline.
    out_dir : path, optional
        Default ``out/<database stem>``.
    smplx_model : path, optional
        A BEAT2 database's SMPL-X model file, for takes whose body shape the database does not
        store (it stores each training speaker's); not needed otherwise.

    Returns
    -------
    EvalPlan

    Raises
    ------
    CorpusError
        If the corpus does not match the database, or the split has no takes.
    InputError
        For a BEAT2 take whose body shape the database does not store, without ``smplx_model``.
    """
    systems = _check_systems(systems)
    check_seed(seed)
    if split not in SPLITS:
        raise InputError(f"unknown split {split!r}", hint="use test, val or train")
    db_path = Path(db)
    with open_database(db_path) as database:
        config = database.config
        records = database.takes
        fingerprint = database.fingerprint
        beat2 = database.layout.name == "beat2"
        takes, splits = (
            _beat2_splits(corpus, config, database, smplx_model=smplx_model, warn=warn)
            if beat2
            else (None, None)
        )
    if not any(r.split == split for r in records):
        counts = ", ".join(f"{s} {sum(r.split == s for r in records)}" for s in SPLITS)
        raise CorpusError(
            f"the {split} split of the database has no takes ({counts})",
            path=db_path,
            hint="choose another --split, or rebuild with a split rule that holds takes out",
        )
    if splits is None:
        rule = str(config.get("split", "beat"))
        speakers = config.get("speakers")
        types = config.get("types", [0])
        takes = discover_takes(corpus, speakers=speakers, types=types, warn=warn)
        splits = split_takes(takes, rule=rule, warn=warn)
    ordered = [(s, t) for s in SPLITS for t in splits.get(s, [])]
    found = corpus_fingerprint([t for _, t in ordered])
    if found != fingerprint or len(ordered) != len(records):
        raise CorpusError(
            f"is not the corpus {db_path} was built from (fingerprint {found}, the database "
            f"has {fingerprint})",
            path=corpus,
            hint="give the corpus folder the database was built from, or rebuild the database",
        )
    chosen: list[PlanTake] = []
    train: list[PlanTake] = []
    bodies: dict[Body, int] = {}
    for i, ((s, take), rec) in enumerate(zip(ordered, records, strict=True)):
        if (rec.stem, rec.split) != (take.stem, s):
            raise CorpusError(
                f"take {i} is {take.stem} ({s}) here but {rec.stem} ({rec.split}) in {db_path}",
                path=corpus,
                hint="rebuild the database",
            )
        start = take.first_frame
        item = PlanTake(
            stem=take.stem,
            index=i,
            bvh=None if take.bvh is None else str(take.bvh),
            wav=str(take.wav),
            transcript=None if take.transcript is None else str(take.transcript),
            start_frame=start,
            n_frames=rec.n_frames,
            npz=None if take.npz is None else str(take.npz),
            body=None
            if take.rest_joints is None
            else bodies.setdefault(take.rest_joints, len(bodies)),
        )
        if s == split:
            chosen.append(item)
        if s == "train":
            train.append(item)
    stems = [t.stem for t in chosen]
    if len(set(stems)) != len(stems):
        raise CorpusError(f"the {split} split lists a take twice", path=corpus)
    return EvalPlan(
        database=str(db),
        corpus=str(corpus),
        split=split,
        systems=systems,
        seed=int(seed),
        out_dir=str(out_dir if out_dir is not None else default_out_dir(db)),
        fingerprint=fingerprint,
        takes=tuple(chosen),
        train=tuple(train),
        bodies=tuple(bodies),
    )


def _beat2_splits(
    corpus: str | os.PathLike[str],
    config: dict,
    database: GestureDatabase,
    *,
    smplx_model: str | os.PathLike[str] | None,
    warn: Callable[[str], None] | None,
) -> tuple[list[Take], dict[str, list[Take]]]:
    """A BEAT2 database's corpus found and split as its build did, each take with its skeleton.

    The split is the corpus's ``train_test_split.csv`` when the database records a file of that
    name (the build's default), else the rule or split file it records.
    """
    takes, csv_split = discover_beat2(
        corpus,
        speakers=config.get("speakers"),
        types=config.get("types"),
        additional=bool(config.get("additional", False)),
        warn=warn,
    )
    takes = _with_bodies(takes, database, smplx_model=smplx_model)
    rule = str(config.get("split", ""))
    if rule in SPLIT_RULES or Path(rule).name != SPLIT_FILE:
        return takes, split_takes(takes, rule=rule, warn=warn)
    parts = (*SPLITS, "unused")
    return takes, {part: [t for t in takes if csv_split[t.stem] == part] for part in parts}


def _with_bodies(
    takes: list[Take], database: GestureDatabase, *, smplx_model: str | os.PathLike[str] | None
) -> list[Take]:
    """The BEAT2 takes with their rest joints: from the model file when one is given, else the
    database's stored rest joints of the take's body shape (the build's numbers exactly)."""
    # Imported here: numpy, the npz reader and the model, which a BEAT plan does not need.
    from ..build.takes import with_rest_joints
    from ..smplx.beat2_npz import read_beat2_betas
    from ..smplx.model import load_smplx_model
    from .bodies import Bodies

    if smplx_model is not None:
        return with_rest_joints(takes, load_smplx_model(smplx_model))
    bodies = Bodies.of_database(database)
    out = []
    for take in takes:
        rest = bodies.rest_joints(read_beat2_betas(take.npz))
        if rest is None:
            raise InputError(
                f"take {take.stem}: the database does not store its body shape (it keeps each "
                "training speaker's), so its skeleton needs the SMPL-X model file",
                path=take.npz,
                hint="give --smplx-model SMPLX_NEUTRAL_2020.npz, the file the database was built "
                "with",
            )
        rows = tuple(tuple(float(v) for v in row) for row in rest)
        out.append(replace(take, rest_joints=rows))
    return out


def read_plan(path: str | os.PathLike[str]) -> EvalPlan:
    """Read a ``plan.json`` written by :func:`write_plan`.

    Raises
    ------
    InputError
        If the file is missing or not a plan.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError("plan not found", path=path, hint="run qpg eval-plan first") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"cannot be read as a plan: {exc}", path=path) from None
    if not isinstance(data, dict) or data.get("format") != PLAN_FORMAT:
        raise InputError("is not an evaluation plan", path=path, hint="run qpg eval-plan")
    if data.get("version") != PLAN_VERSION:
        raise InputError(
            f"is a plan of format version {data.get('version')}, this qpg reads {PLAN_VERSION}",
            path=path,
            hint="run qpg eval-plan again",
        )
    try:
        plan = EvalPlan(
            database=str(data["database"]),
            corpus=str(data["corpus"]),
            split=str(data["split"]),
            systems=_check_systems(data["systems"]),
            seed=int(data["seed"]),
            out_dir=str(data["out_dir"]),
            fingerprint=str(data["fingerprint"]),
            takes=tuple(PlanTake(**t) for t in data["takes"]),
            train=tuple(PlanTake(**t) for t in data["train"]),
            bodies=tuple(
                tuple(tuple(float(v) for v in row) for row in b) for b in data.get("bodies", [])
            ),
        )
        for take in (*plan.takes, *plan.train):
            if take.body is not None and not 0 <= take.body < len(plan.bodies):
                raise ValueError(f"take {take.stem} names body {take.body}")
            _ = take.motion_file  # a take without motion is no take
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(
            f"is a damaged plan ({exc})", path=path, hint="run qpg eval-plan"
        ) from None
    return plan


def _write_if_changed(path: Path, text: str) -> bool:
    """Write ``text`` atomically unless the file already holds it (keeps its time stamp)."""
    try:
        if path.read_text(encoding="utf-8") == text:
            return False
    except (OSError, UnicodeDecodeError):
        pass
    with atomic_text(path) as fh:
        fh.write(text)
    return True


def take_prerequisites(plan: EvalPlan, system: str, take: PlanTake) -> list[str]:
    """The files an output is made from: it is stale when one of them is newer.

    ``gt`` outputs come from the take's corpus files and the database (which says what part of
    the take it used); every other system from the take's ``gt`` files (its audio and
    transcript) and the database. The plan itself is not one: adding a system to it redoes
    nothing else.
    """
    if system == "gt":
        files = [take.motion_file, take.wav]
        if take.transcript is not None:
            files.append(take.transcript)
        return [*files, plan.database]
    return [str(plan.output("gt", take.stem)), plan.database]


def _plan_inputs(plan: EvalPlan) -> list[tuple[str, str | None]]:
    """The database and the corpus files of every take a plan reads."""
    files = [("database", plan.database)]
    for take in (*plan.takes, *plan.train):
        files += [("corpus", take.motion_file), ("corpus", take.wav), ("corpus", take.transcript)]
    return files


_MAKE_UNSAFE = set(":%;\n\r\t=")


def _make_path(path: str) -> str:
    """A path as a make target or prerequisite (spaces, ``#`` and ``$`` escaped)."""
    bad = sorted(set(path) & _MAKE_UNSAFE)
    if bad:
        raise InputError(
            f"path {path!r} holds {' '.join(repr(c) for c in bad)}, which make cannot name",
            hint="move the corpus or the database to a path without these characters",
        )
    return path.replace("\\", "\\\\").replace("$", "$$").replace("#", "\\#").replace(" ", "\\ ")


def _make_arg(text: str) -> str:
    """A shell argument in a make recipe."""
    return shlex.quote(text).replace("$", "$$")


def format_makefile(plan: EvalPlan) -> str:
    """The ``eval.mk`` of a plan: one target per system and take, then the scores.

    Run it as ``make -f OUT/eval.mk QPG=path/to/qpg -j N``. Its default target is
    ``OUT/results.json`` (``qpg score`` of every system against ``OUT/gt``); ``SCORE_OPTS``
    passes options to ``qpg score``; ``eval-outputs`` makes the outputs without scoring.
    """
    out = Path(plan.out_dir)
    plan_arg = _make_arg(str(plan.path))
    outputs: list[str] = []
    rules: list[str] = []
    for system in plan.systems:
        for take in plan.takes:
            target = _make_path(str(plan.output(system, take.stem)))
            prereqs = " ".join(_make_path(p) for p in take_prerequisites(plan, system, take))
            outputs.append(target)
            rules += [
                f"{target}: {prereqs}",
                f"\t$(QPG) eval-take {plan_arg} {system} {_make_arg(take.stem)}",
                "",
            ]
    dirs = " ".join(_make_arg(str(out / s)) for s in plan.systems)
    lines = [
        f"# Written by qpg {__version__} eval-plan: {len(plan.takes)} {plan.split} takes of "
        f"{plan.database}, systems {' '.join(plan.systems)}.",
        "# Do not edit: qpg eval-plan rewrites it whenever the plan changes.",
        "QPG ?= qpg",
        "SCORE_OPTS ?=",
        "",
        ".DELETE_ON_ERROR:",
        ".PHONY: eval-outputs",
        "",
        "EVAL_OUTPUTS := \\",
        *(f"\t{o} \\" for o in outputs),
        "",
        f"{_make_path(str(out / 'results.json'))}: $(EVAL_OUTPUTS) {_make_path(str(plan.path))}",
        f"\t$(QPG) score {_make_arg(str(out / 'gt'))} {dirs} --plan {plan_arg} "
        f"-o {_make_arg(str(out))} $(SCORE_OPTS)",
        "",
        "eval-outputs: $(EVAL_OUTPUTS)",
        "",
        *rules,
    ]
    return "\n".join(lines)


def write_plan(plan: EvalPlan) -> tuple[Path, Path]:
    """Write ``OUT/plan.json`` and ``OUT/eval.mk``, each only if its content changed.

    Returns
    -------
    plan_path, makefile_path : Path
    """
    check_outputs({"plan": plan.path, "makefile": plan.makefile}, _plan_inputs(plan))
    check_writable(plan.path)
    text = json.dumps(plan.to_json(), indent=1, sort_keys=True) + "\n"
    makefile = format_makefile(plan)
    _write_if_changed(plan.path, text)
    _write_if_changed(plan.makefile, makefile)
    return plan.path, plan.makefile
