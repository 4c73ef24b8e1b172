"""``--joint-map FILE``: which joint of a skeleton is which humanoid bone, for any skeleton.

The file is plain text (UTF-8), one pair per line: the joint's name as the BVH spells it, then
the humanoid bone, separated by spaces or tabs::

    # my character (comments start with #; blank lines are skipped)
    Bip01_Pelvis     hips
    Bip01_Spine      spine
    Bip01_L_UpperArm leftUpperArm

The bone is a VRM 1.0 humanoid bone name or one of :data:`~qpg_cli.retarget.names.EXTRA_BONES`
(``docs/retarget.md`` lists them), or a BEAT joint name (``LeftArm`` means ``leftUpperArm``). The
map is complete: joints it does not list are not paired (they stay at rest on a target).
"""

from __future__ import annotations

import os
from pathlib import Path

from ..bvh import Skeleton
from ..errors import RetargetError
from .names import BONES, TABLES, HumanoidMap

_BONE_OF_BEAT = {joint: bone for bone, joint in TABLES["beat"].items()}
_HINT = "write one '<joint name> <humanoid bone>' pair per line (docs/retarget.md)"


def _bone(word: str) -> str | None:
    if word in BONES:
        return word
    return _BONE_OF_BEAT.get(word)


def read_joint_map(path: str | os.PathLike[str]) -> dict[str, str]:
    """Read a joint map file.

    Parameters
    ----------
    path : str or PathLike

    Returns
    -------
    dict of str to str
        Joint name -> humanoid bone, in the file's order.

    Raises
    ------
    RetargetError
        For a file that cannot be read, a line that is not two words, an unknown bone, or a
        joint or bone named twice; the message names the file and the line.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise RetargetError("is not a UTF-8 text file, so not a joint map", path=path) from None
    except OSError as exc:
        raise RetargetError(f"cannot be read: {exc.strerror}", path=path) from None
    pairs: dict[str, str] = {}
    seen: dict[str, int] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        if len(words) != 2:
            raise RetargetError(
                f"line {number} has {len(words)} words, expected a joint and a bone",
                path=path,
                hint=_HINT,
            )
        joint, word = words
        bone = _bone(word)
        if bone is None:
            raise RetargetError(
                f"line {number}: {word!r} is not a humanoid bone name",
                path=path,
                hint="use a VRM 1.0 humanoid bone such as leftUpperArm, or a BEAT joint name "
                "(docs/retarget.md lists them)",
            )
        if joint in pairs:
            raise RetargetError(f"line {number}: joint {joint!r} is listed twice", path=path)
        if bone in seen:
            raise RetargetError(
                f"line {number}: bone {bone!r} is already given to line {seen[bone]}", path=path
            )
        pairs[joint] = bone
        seen[bone] = number
    if not pairs:
        raise RetargetError("holds no joint pairs", path=path, hint=_HINT)
    return pairs


def apply_joint_map(
    skeleton: Skeleton,
    pairs: dict[str, str],
    *,
    source: str | os.PathLike[str],
    skeleton_path: str | os.PathLike[str] | None = None,
) -> HumanoidMap:
    """The :class:`HumanoidMap` a joint map gives a skeleton.

    Parameters
    ----------
    skeleton : Skeleton
    pairs : dict of str to str
        From :func:`read_joint_map`.
    source : str or PathLike
        The joint map's path (kept in the map and named in messages).
    skeleton_path : str or PathLike, optional
        The skeleton's file, for the message when the map names joints it lacks.

    Raises
    ------
    RetargetError
        When the map names joints the skeleton does not have (all of them listed).
    """
    index = {name: i for i, name in enumerate(skeleton.names)}
    absent = [joint for joint in pairs if joint not in index]
    if absent:
        raise RetargetError(
            f"the joint map {source} names joints this skeleton does not have: {', '.join(absent)}",
            path=skeleton_path,
            hint="check the spelling against the BVH's JOINT lines",
        )
    return HumanoidMap(skeleton, {bone: index[j] for j, bone in pairs.items()}, str(source))
