"""The options of ``POST /v1/match``: one form field per :class:`~qpg_cli.options.MatchOptions`
field, named and parsed as the CLI's flags are, and described in OpenAPI from the same fields."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..formats import FORMAT_NAMES, OutputFormat, format_named
from ..options import MatchOptions, option_schema, parse_flag, parse_option_text
from .httperror import HttpError, _bad

#: Form field name -> its MatchOptions field.
FORM_FIELDS = {MatchOptions.outside_name(f): f for f, _ in MatchOptions.fields()}
#: The form's file fields: the recording, its transcript, and the options that are files (the
#: target character's BVH, its joint map), uploaded.
OPTION_FILES = MatchOptions.path_fields()
FILE_FIELDS = ("speech", "transcript", *OPTION_FILES)


def parse_options(fields: dict[str, str], files: Mapping[str, Path] | None = None) -> MatchOptions:
    """The options of a match from the form's option fields (text, as a form sends it) and its
    uploaded option files (``target``: the path of the upload).

    Raises
    ------
    HttpError
        400 for an unknown field, a value the option does not take (in qpg match's words), or
        text sent for a field that takes a file.
    """
    unknown = sorted(set(fields) - set(FORM_FIELDS))
    if unknown:
        raise _bad(
            f"unknown option {', '.join(repr(u) for u in unknown)}",
            f"the form fields are speech, transcript, {', '.join(FORM_FIELDS)}",
        )
    as_text = sorted(set(fields) & set(OPTION_FILES))
    if as_text:
        raise _bad(
            f"the form field {as_text[0]!r} must be a file, not text",
            f"upload the file as the field {as_text[0]!r}",
        )
    try:
        values: dict[str, Any] = {
            name: parse_option_text(FORM_FIELDS[name], text) for name, text in fields.items()
        }
        values.update({name: Path(path) for name, path in (files or {}).items()})
        return MatchOptions.from_outside(values)
    except InputError as exc:
        raise HttpError(400, f"error: {exc}") from None


def query_format(text: str) -> OutputFormat:
    """The ``?format=`` of a match (``bvh``, ``npz``, ``vrma``); 400 for another word."""
    try:
        return format_named(text)
    except InputError as exc:
        raise HttpError(400, f"error: {exc}") from None


def format_schema() -> dict[str, Any]:
    """The OpenAPI description of the ``format`` query parameter."""
    return {
        "name": "format",
        "in": "query",
        "required": False,
        "description": "The response's format: bvh (text/plain), npz (a BEAT2 motion file, "
        "application/octet-stream; from a BEAT2 database) or vrma (VRM Animation, "
        "model/gltf-binary); the bytes qpg match writes to -o out.<format>. Not with trace "
        "or view, whose JSON holds the BVH.",
        "schema": {"type": "string", "enum": list(FORMAT_NAMES), "default": FORMAT_NAMES[0]},
    }


def query_flag(name: str, text: str) -> bool:
    """A query parameter's true or false (``?trace=1``); 400 for another word."""
    try:
        return parse_flag(name, text)
    except InputError as exc:
        raise HttpError(400, f"error: {exc}") from None


def options_schema() -> dict[str, Any]:
    """The OpenAPI properties of the option fields, by form field name."""
    return {name: option_schema(f) for name, f in FORM_FIELDS.items()}
