"""The service's routes for the user's character: ``POST /v1/retarget``, ``qpg retarget`` over
HTTP (a BVH onto a character, in place, or as VRM Animation), and ``GET /v1/avatar.vrm``, the
page's default avatar (:mod:`qpg_cli.retarget.avatar`)."""

from __future__ import annotations

import asyncio
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.responses import Response

from ..errors import InputError, QpgError
from .form import receive_form
from .httperror import HttpError, _bad
from .options import query_flag
from .settings import ServeSettings, log
from .worker import MatchWorker, _shown_error

#: The file fields of ``POST /v1/retarget``: ``qpg retarget``'s MOTION, ``--target`` and
#: ``--joint-map``.
RETARGET_FILES = ("motion", "target", "joint_map")
#: Its text fields: ``--in-place``, and which file to answer with.
RETARGET_FIELDS = ("in_place", "format")
FORMATS = {"bvh": "text/plain; charset=utf-8", "vrma": "model/gltf-binary"}
VRM_TYPE = "model/gltf-binary"


def _retarget_body() -> dict:
    """The request body of ``POST /v1/retarget`` as OpenAPI describes it."""
    binary = {"type": "string", "format": "binary"}
    return {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["motion"],
                    "properties": {
                        "motion": {**binary, "description": "The BVH to transfer."},
                        "target": {**binary, "description": "The character's BVH."},
                        "joint_map": {**binary, "description": "'<joint> <bone>' lines."},
                        "in_place": {"type": "boolean", "description": "Hips still, legs at rest."},
                        "format": {"type": "string", "enum": list(FORMATS), "default": "bvh"},
                    },
                }
            }
        },
    }


def add_character_routes(app: FastAPI, worker: MatchWorker, settings: ServeSettings) -> None:
    """Add ``POST /v1/retarget`` and ``GET /v1/avatar.vrm`` to the app of one worker."""

    @app.get(
        "/v1/avatar.vrm",
        summary="The page's default avatar: a VRM 1.0 humanoid that qpg generates.",
        responses={200: {"content": {VRM_TYPE: {}}}},
    )
    async def avatar() -> Response:
        from ..retarget.avatar import avatar_bytes

        try:
            data = await asyncio.to_thread(avatar_bytes)  # made once, then cached
        except QpgError as exc:  # pygltflib is not installed
            log.error("%s", exc)
            raise HttpError(500, f"error: {exc}") from None
        headers = {"Content-Disposition": 'inline; filename="qpg-avatar.vrm"'}
        return Response(data, media_type=VRM_TYPE, headers=headers)

    @app.post(
        "/v1/retarget",
        summary="A BVH onto a character, in place, or as VRM Animation (qpg retarget).",
        description="A multipart form: the file `motion` (a BVH qpg wrote, or any skeleton the "
        "built-in name tables pair), optionally the file `target` (the character's BVH), the "
        "file `joint_map`, `in_place=1`, and `format` (`bvh`, the default, or `vrma`). Returns "
        "the file `qpg retarget` writes for the same inputs, byte for byte. Bad input: 400 with "
        "`{error}`, the line qpg retarget prints.",
        openapi_extra={"requestBody": _retarget_body()},
        responses={
            200: {"content": {FORMATS["bvh"]: {}, FORMATS["vrma"]: {}}},
            400: {"description": "Bad input: `{error}`, one line."},
            413: {"description": "Body too large."},
            503: {"description": "Queue full (Retry-After), or the worker is starting."},
        },
    )
    async def retarget(request: Request) -> Response:
        if request.query_params:
            raise _bad("/v1/retarget takes no query parameters", "send the options as form fields")
        worker.admit()
        try:
            with worker.request_folder() as folder:
                form = await receive_form(
                    request,
                    folder,
                    max_bytes=settings.max_bytes,
                    file_fields=RETARGET_FILES,
                    expected="the BVH as the file field 'motion'",
                )
                unknown = sorted(set(form.fields) - set(RETARGET_FIELDS))
                if unknown:
                    raise _bad(
                        f"unknown form field {', '.join(repr(u) for u in unknown)}",
                        f"the form fields are {', '.join(RETARGET_FILES + RETARGET_FIELDS)}",
                    )
                if "motion" not in form.files:
                    raise _bad("no motion in the form", "send the BVH as the file field 'motion'")
                in_place = query_flag("in_place", form.fields.get("in_place", "0"))
                kind = form.fields.get("format", "bvh").strip().lower()
                if kind not in FORMATS:
                    raise _bad(
                        f"format must be {' or '.join(FORMATS)}, not {form.fields['format']!r}"
                    )
                # the CLI's two refusals of retarget_file, in the form's words
                if kind == "vrma" and "target" in form.files:
                    raise _bad(
                        "a target gives a BVH character, but format=vrma asks for VRM "
                        "Animation, which plays on any VRM avatar",
                        "leave out the target for a .vrma, or ask for format=bvh",
                    )
                if kind == "bvh" and not ("target" in form.files or in_place):
                    raise _bad(
                        "nothing to do: the answer would be the motion itself",
                        "send a target, in_place=1, or format=vrma",
                    )
                out = folder / "out" / f"{Path(form.files['motion'][0]).stem or 'motion'}.{kind}"
                data = await worker.run(
                    lambda: _retarget(folder, form.files, out, in_place=in_place)
                )
        finally:
            worker.leave()
        headers = {"Content-Disposition": f'inline; filename="{out.name}"'}
        return Response(data, media_type=FORMATS[kind], headers=headers)


def _retarget(
    folder: Path, files: dict[str, tuple[str, Path]], out: Path, *, in_place: bool
) -> bytes:
    """:func:`~qpg_cli.retarget.retarget_file` on the uploads (on the match thread); the bytes it
    wrote."""
    from ..retarget import retarget_file

    shown = {path: name for name, path in files.values()}
    path = {name: files[name][1] if name in files else None for name in RETARGET_FILES}
    out.parent.mkdir()
    try:
        retarget_file(
            path["motion"],
            out=out,
            target=path["target"],
            joint_map=path["joint_map"],
            in_place=in_place,
        )
    except InputError as exc:  # the request's files
        raise HttpError(400, f"error: {_shown_error(exc, shown, folder)}") from None
    except QpgError as exc:  # the server's own (pygltflib missing, its folder)
        log.error("%s", exc)
        raise HttpError(500, f"error: {exc}") from None
    return out.read_bytes()
