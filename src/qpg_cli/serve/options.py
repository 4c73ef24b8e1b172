"""The options of ``POST /v1/match``: one form field per :class:`~qpg_cli.options.MatchOptions`
field, named and parsed as the CLI's flags are, and described in OpenAPI from the same fields."""

from __future__ import annotations

from typing import Any

from ..errors import InputError
from ..options import MatchOptions, option_schema, parse_flag, parse_option_text
from .httperror import HttpError, _bad

#: Form field name -> its MatchOptions field.
FORM_FIELDS = {MatchOptions.outside_name(f): f for f, _ in MatchOptions.fields()}


def parse_options(fields: dict[str, str]) -> MatchOptions:
    """The options of a match from the form's option fields (text, as a form sends it).

    Raises
    ------
    HttpError
        400 for an unknown field or a value the option does not take, in qpg match's words.
    """
    unknown = sorted(set(fields) - set(FORM_FIELDS))
    if unknown:
        raise _bad(
            f"unknown option {', '.join(repr(u) for u in unknown)}",
            f"the form fields are speech, transcript, {', '.join(FORM_FIELDS)}",
        )
    try:
        values = {name: parse_option_text(FORM_FIELDS[name], text) for name, text in fields.items()}
        return MatchOptions.from_outside(values)
    except InputError as exc:
        raise HttpError(400, f"error: {exc}") from None


def query_flag(name: str, text: str) -> bool:
    """A query parameter's true or false (``?trace=1``); 400 for another word."""
    try:
        return parse_flag(name, text)
    except InputError as exc:
        raise HttpError(400, f"error: {exc}") from None


def options_schema() -> dict[str, Any]:
    """The OpenAPI properties of the option fields, by form field name."""
    return {name: option_schema(f) for name, f in FORM_FIELDS.items()}
