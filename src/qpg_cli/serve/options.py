"""The options of ``POST /v1/match``: form fields named like the CLI's options."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from ..constants import (
    DECODE_MODES,
    DEFAULT_DECODE,
    DEFAULT_ENGINE,
    ENGINES,
    FEATURE_FPS,
    FPS_RANGE,
)
from ..errors import InputError, check_range, check_seed
from .httperror import HttpError, _bad


def _flag(name: str, text: str) -> bool:
    value = text.strip().lower()
    if value in ("1", "true", "yes", "on"):
        return True
    if value in ("0", "false", "no", "off"):
        return False
    raise _bad(f"{name} must be true or false, not {text!r}", "send 1, true, on, 0, false or off")


# seed and fps are checked by the API's own checks, so that the lines are those of qpg match


def _seed(name: str, text: str) -> int:
    try:
        value: object = int(text.strip())
    except ValueError:
        value = text  # check_seed says it is not a whole number
    return check_seed(value, name=name)


def _fps(name: str, text: str) -> float:
    try:
        value: object = float(text.strip())
    except ValueError:
        value = text
    return check_range(value, name, *FPS_RANGE, unit=" frames per second")


def _choice(choices: tuple[str, ...]) -> Callable[[str, str], str]:
    """The parser of a field that takes one of ``choices`` (the CLI's choice list)."""

    def parse(name: str, text: str) -> str:
        value = text.strip()
        if value not in choices:
            raise _bad(f"{name} must be one of {', '.join(choices)}, not {text!r}")
        return value

    return parse


def _speaker(name: str, text: str) -> int:
    # whether the database has that speaker is the matcher's check, with the CLI's line
    try:
        return int(text.strip())
    except ValueError:
        raise _bad(f"{name} must be a speaker id (a whole number), not {text!r}") from None


#: Form field -> (parser, keyword of :meth:`qpg_cli.match.Matcher.match`, default). A capability
#: that adds a ``qpg match`` option adds its field here, under the option's name.
MATCH_OPTIONS: dict[str, tuple[Callable[[str, str], Any], str, Any]] = {
    "seed": (_seed, "seed", 0),
    "fps": (_fps, "fps", float(FEATURE_FPS)),
    "no_audio": (lambda n, t: not _flag(n, t), "use_audio", True),
    "no_text": (lambda n, t: not _flag(n, t), "use_text", True),
    "no_phase": (lambda n, t: not _flag(n, t), "use_phase", True),
    "engine": (_choice(ENGINES), "engine", DEFAULT_ENGINE),
    "decode": (_choice(DECODE_MODES), "decode", DEFAULT_DECODE),
    "speaker": (_speaker, "speaker", None),
}


def parse_options(fields: dict[str, str]) -> dict[str, Any]:
    """Keyword arguments of :meth:`~qpg_cli.match.Matcher.match` from the form's option fields.

    Raises
    ------
    HttpError
        400 for an unknown field or a value the option does not take.
    """
    unknown = sorted(set(fields) - set(MATCH_OPTIONS))
    if unknown:
        raise _bad(
            f"unknown option {', '.join(repr(u) for u in unknown)}",
            f"the form fields are speech, transcript, {', '.join(MATCH_OPTIONS)}",
        )
    kwargs = {keyword: default for keyword, default in (v[1:] for v in MATCH_OPTIONS.values())}
    for name, text in fields.items():
        parser, keyword, _ = MATCH_OPTIONS[name]
        try:
            kwargs[keyword] = parser(name, text)
        except InputError as exc:
            raise HttpError(400, f"error: {exc}") from None
    return kwargs
