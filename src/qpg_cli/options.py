"""The options of one match, as one frozen value: :class:`MatchOptions` and :class:`DecodeMode`.

Every layer that takes a match's options takes this one object: the Python API
(:meth:`qpg_cli.match.Matcher.match`, :func:`~qpg_cli.match.match_speech`,
:func:`~qpg_cli.match.match_many`), the search, the decode, the evaluation's systems. The command
line builds its ``match`` and ``match-many`` flags, and the service its form fields and their
OpenAPI description, from the fields' :class:`OptionSpec` metadata, so that an option added here
reaches all of them and none can drift (``tests/test_options.py`` checks it).

Standard library only (with :mod:`qpg_cli.constants` and :mod:`qpg_cli.errors`): ``qpg --help``
builds its flags from here without importing numpy.
"""

from __future__ import annotations

import dataclasses
import enum
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .constants import DEFAULT_ENGINE, ENGINES, FEATURE_FPS, FPS_RANGE
from .errors import MAX_SEED, InputError, check_range, check_seed

if TYPE_CHECKING:
    from .database import GestureDatabase


class DecodeMode(enum.StrEnum):
    """How a search result becomes motion (``qpg match --decode``; docs/method.md §7).

    Each member carries its rules, so that no module branches on the mode's name.
    """

    #: The VQ-VAE's decode of the codes (the paper's): 15 upper-body joints, the others at rest.
    VQVAE = "vqvae"
    #: Playback of the corpus's stored frames of every moving joint at the chosen positions,
    #: joined by inertialized transitions.
    FRAMES = "frames"
    #: The VQ-VAE's 15 joints, with the other moving joints (the fingers) played back.
    HYBRID = "hybrid"

    @property
    def needs_vqvae(self) -> bool:
        """Whether the mode runs the VQ-VAE decoder (``frames`` needs no model)."""
        return self is not DecodeMode.FRAMES

    @property
    def plays_frames(self) -> bool:
        """Whether the mode plays stored frames at the steps' positions (and so has switches,
        the inertialized transitions between takes, which the trace reports)."""
        return self is not DecodeMode.VQVAE

    @property
    def joins_ties(self) -> bool:
        """Whether the search plays, of a code's equally near positions, the one that joins
        best onto the motion so far: the modes that play the positions' upper-body frames. The
        VQ-VAE decodes only the codes, and for it the first position measured better
        (docs/method.md §6.8)."""
        return self is DecodeMode.FRAMES

    def played_joints(self, stored: Sequence[str], *, decoded: Sequence[str]) -> list[str]:
        """Of the database's ``stored`` joints, those this mode plays back from the corpus.

        ``decoded`` are the joints the VQ-VAE decodes (the upper body): ``hybrid`` plays the
        others, ``frames`` all of them, ``vqvae`` none.
        """
        if self is DecodeMode.VQVAE:
            return []
        if self is DecodeMode.HYBRID:
            return [name for name in stored if name not in decoded]
        return list(stored)


DEFAULT_DECODE = DecodeMode.FRAMES


@dataclass(frozen=True)
class OptionSpec:
    """How one :class:`MatchOptions` field is offered outside Python.

    Parameters
    ----------
    help : str
        One line, for ``--help`` and the OpenAPI description.
    name : str, optional
        The option's outside name (the CLI's ``--no-audio``, the form's ``no_audio``); else the
        field's name.
    invert : bool
        A boolean field offered as its negation (``use_audio`` as ``--no-audio``).
    choices : tuple of str
        The values a text field takes.
    minimum, maximum : float, optional
        The range of a number.
    path : bool
        A file the match reads: a path on the command line and in Python, a file upload field
        in the service (OpenAPI: binary), an input that no output may overwrite.
    """

    help: str
    name: str | None = None
    invert: bool = False
    choices: tuple[str, ...] = ()
    minimum: float | None = None
    maximum: float | None = None
    path: bool = False


def _spec(help: str, **kwargs: Any) -> dict[str, OptionSpec]:
    return {"qpg": OptionSpec(help, **kwargs)}


_DECODE_HELP = (
    "frames: play back the corpus's frames of every moving joint (inertialized transitions); "
    "vqvae: the VQ-VAE's decode (15 upper-body joints); hybrid: the VQ-VAE's joints, the "
    "others (fingers) played back."
)


@dataclass(frozen=True)
class MatchOptions:
    """What a match may be asked to do differently; the same inputs and options give the same
    bytes.

    Checked when made (a seed, frame rate, engine or decode mode out of range is an
    :class:`~qpg_cli.errors.InputError` at once, before any file is opened);
    :meth:`checked` adds what needs the database (the speaker).

    Parameters
    ----------
    seed : int
        The initial database position (0 to 2**32 - 1).
    use_audio, use_text, use_phase : bool
        The search's three guides; False: the paper's ablations (``--no-audio`` ...). Without a
        transcript the text branch is off whatever ``use_text`` says.
    speaker : int, optional
        Search only this speaker's takes and write the output on their skeleton (their bone
        offsets); None: every speaker's takes, on the database's template skeleton.
    decode : DecodeMode or str
        How the search result becomes motion (:class:`DecodeMode`).
    engine : {"fast", "reference"}
        The search engine: the fast one, or the plain loop that checks it (same result).
    fps : float
        The output frame rate (1 to 1000). An output with a frame rate of its own takes that
        one instead: a ``target``'s, a BEAT2 npz's 30 fps (:mod:`qpg_cli.formats`).
    target : path, optional
        A character's BVH: the motion is written on its hierarchy, bone lengths, rest pose,
        joint names, channel orders and frame rate (:mod:`qpg_cli.retarget`; BVH output only).
    joint_map : path, optional
        Which of the target's joints is which humanoid bone, for a skeleton no built-in name
        table pairs (docs/retarget.md); only with ``target``.
    in_place : bool
        Keep the hips still (no translation, no turn about the vertical) and the legs at rest,
        with or without ``target``.
    """

    seed: int = field(
        default=0,
        metadata=_spec("Initial database position.", minimum=0, maximum=MAX_SEED),
    )
    use_audio: bool = field(
        default=True, metadata=_spec("Ablation: no audio matching.", name="no_audio", invert=True)
    )
    use_text: bool = field(
        default=True, metadata=_spec("Ablation: no text matching.", name="no_text", invert=True)
    )
    use_phase: bool = field(
        default=True,
        metadata=_spec("Ablation: no phase guidance.", name="no_phase", invert=True),
    )
    speaker: int | None = field(
        default=None,
        metadata=_spec(
            "Search only this speaker's takes; write on their skeleton (qpg info lists them)."
        ),
    )
    decode: DecodeMode = field(
        default=DEFAULT_DECODE,
        metadata=_spec(_DECODE_HELP, choices=tuple(m.value for m in DecodeMode)),
    )
    engine: str = field(
        default=DEFAULT_ENGINE,
        metadata=_spec("Search engine: fast, or the plain reference loop.", choices=ENGINES),
    )
    fps: float = field(
        default=float(FEATURE_FPS),
        metadata=_spec(
            "Output frame rate (with --target: the target's; a .npz: 30).",
            minimum=FPS_RANGE[0],
            maximum=FPS_RANGE[1],
        ),
    )
    target: Path | None = field(
        default=None,
        metadata=_spec(
            "Write the motion on this character's BVH skeleton (its names, rest pose, channel "
            "orders and frame rate; docs/retarget.md).",
            path=True,
        ),
    )
    joint_map: Path | None = field(
        default=None,
        metadata=_spec(
            "Which --target joint is which humanoid bone, one '<joint> <bone>' line each, for a "
            "skeleton no built-in table names.",
            path=True,
        ),
    )
    in_place: bool = field(
        default=False,
        metadata=_spec("Keep the hips still and the legs at rest (with or without --target)."),
    )

    def __post_init__(self) -> None:
        # normalised in place (frozen: object.__setattr__), so that equal options compare equal
        set_ = object.__setattr__
        set_(self, "seed", check_seed(self.seed))
        for name in ("use_audio", "use_text", "use_phase", "in_place"):
            if not isinstance(getattr(self, name), bool):
                raise InputError(f"{name} must be True or False, not {getattr(self, name)!r}")
        if self.engine not in ENGINES:
            raise InputError(f"unknown engine {self.engine!r}", hint=f"use {' or '.join(ENGINES)}")
        try:
            set_(self, "decode", DecodeMode(self.decode))
        except ValueError:
            modes = ", ".join(m.value for m in DecodeMode)
            raise InputError(f"unknown decode mode {self.decode!r}", hint=f"use {modes}") from None
        set_(self, "fps", check_range(self.fps, "fps", *FPS_RANGE, unit=" frames per second"))
        speaker = self.speaker
        if speaker is not None and (isinstance(speaker, bool) or not isinstance(speaker, int)):
            raise InputError(
                f"speaker {speaker!r} is not a whole number",
                hint="give --speaker a speaker id (qpg info lists them), or leave it out",
            )
        for f, spec in self.fields():
            value = getattr(self, f.name)
            if spec.path and value is not None:
                text = os.fspath(value) if isinstance(value, str | os.PathLike) else None
                if not isinstance(text, str) or not text:
                    raise InputError(f"{f.name} must be a file path, not {value!r}")
                set_(self, f.name, Path(text))
        if self.joint_map is not None and self.target is None:
            raise InputError(
                "joint_map is given without target: the joint map names the target's joints",
                hint="give --target CHARACTER.bvh too, or leave out --joint-map",
            )

    def checked(self, database: GestureDatabase) -> MatchOptions:
        """These options, refused in one line where ``database`` cannot take them (a speaker
        it does not hold lists the ones it has)."""
        if self.speaker is not None:
            database.check_speaker(self.speaker)
        return self

    def replace(self, **changes: Any) -> MatchOptions:
        """A copy with ``changes`` (checked as a new value is)."""
        return dataclasses.replace(self, **changes)

    # -- outside names ----------------------------------------------------------------------
    @classmethod
    def fields(cls) -> Iterator[tuple[dataclasses.Field, OptionSpec]]:
        """Each field with its :class:`OptionSpec`, in the order ``--help`` lists them."""
        for f in dataclasses.fields(cls):
            yield f, f.metadata["qpg"]

    @classmethod
    def outside_name(cls, f: dataclasses.Field) -> str:
        """The field's name outside Python (``no_audio``), with underscores."""
        return f.metadata["qpg"].name or f.name

    @classmethod
    def from_outside(cls, values: Mapping[str, Any]) -> MatchOptions:
        """Options from outside names and values already of the field's type (the CLI's
        parsed flags, a form's parsed fields); an inverted flag is negated here.

        Raises
        ------
        InputError
            For an unknown name or a value the option does not take.
        """
        by_name = {cls.outside_name(f): (f, spec) for f, spec in cls.fields()}
        unknown = sorted(set(values) - set(by_name))
        if unknown:
            raise InputError(
                f"unknown option {', '.join(map(repr, unknown))}",
                hint=f"the options are {', '.join(by_name)}",
            )
        kwargs = {}
        for name, value in values.items():
            f, spec = by_name[name]
            kwargs[f.name] = (not value) if spec.invert else value
        return cls(**kwargs)

    def to_outside(self) -> dict[str, Any]:
        """The inverse of :meth:`from_outside`: outside names and plain values (JSON-ready)."""
        out = {}
        for f, spec in self.fields():
            value = getattr(self, f.name)
            out[self.outside_name(f)] = (not value) if spec.invert else value
        return {k: str(v) if isinstance(v, enum.Enum | Path) else v for k, v in out.items()}

    @classmethod
    def path_fields(cls) -> tuple[str, ...]:
        """The outside names of the fields that are files the match reads (``target``)."""
        return tuple(cls.outside_name(f) for f, spec in cls.fields() if spec.path)


def parse_option_text(f: dataclasses.Field, text: str) -> Any:
    """A field's value from text, as a form sends it.

    A number that does not parse is passed on as text, so that making the options refuses it in
    the words ``qpg match`` uses; ranges are checked there too.

    Raises
    ------
    InputError
        For a flag that is not a true or false word, or a text that is not one of the choices.
    """
    spec: OptionSpec = f.metadata["qpg"]
    name = spec.name or f.name
    value = text.strip()
    if spec.path:
        return value  # MatchOptions makes it a Path (and refuses an empty one)
    kind = option_kind(f)
    if kind == "boolean":
        return parse_flag(name, text)
    if kind == "integer":
        try:
            return int(value)
        except ValueError:
            return text  # the options' own check says it is not a whole number, as qpg match does
    if kind == "number":
        try:
            return float(value)  # nan and inf too: the range check refuses them
        except ValueError:
            return text  # the range check says it is not a number, as qpg match does
    if spec.choices and value not in spec.choices:
        raise InputError(f"{name} must be one of {', '.join(spec.choices)}, not {text!r}")
    return value


def parse_flag(name: str, text: str) -> bool:
    """True or False from the words a form or a query string uses for them."""
    lowered = text.strip().lower()
    if lowered in ("1", "true", "yes", "on"):
        return True
    if lowered in ("0", "false", "no", "off"):
        return False
    raise InputError(
        f"{name} must be true or false, not {text!r}", hint="send 1, true, on, 0, false or off"
    )


def option_kind(f: dataclasses.Field) -> str:
    """The JSON-schema type of a field (from its annotation, which is a string here)."""
    annotation = str(f.type)
    if annotation == "bool":
        return "boolean"
    if annotation.startswith("int"):
        return "integer"
    if annotation == "float":
        return "number"
    return "string"


def option_schema(f: dataclasses.Field) -> dict[str, Any]:
    """A field's OpenAPI (JSON schema) property, under its outside name's description."""
    spec: OptionSpec = f.metadata["qpg"]
    schema: dict[str, Any] = {"type": option_kind(f), "description": spec.help}
    if spec.path:
        schema["format"] = "binary"  # a file upload field
    default = f.default
    if default is not None:
        default = (not default) if spec.invert else default
        schema["default"] = str(default) if isinstance(default, enum.Enum) else default
    if spec.choices:
        schema["enum"] = list(spec.choices)
    if spec.minimum is not None:
        schema["minimum"] = spec.minimum
    if spec.maximum is not None:
        schema["maximum"] = spec.maximum
    return schema
