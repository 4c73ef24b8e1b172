"""Body layouts: which joints a database's gesture features hold, per kind of corpus.

A BEAT corpus (BVH on BEAT's 75-joint skeleton) and a BEAT2 corpus (SMPL-X npz) name their
joints differently and have different spines, so the upper-body joints the VQ-VAE and the phase
model see, and the wrists whose speed marks the strokes, are a property of the database: a
BEAT2 database records them in its config (``layout``, ``upper_body_joints``, ``hand_joints``),
and a database without them is a BEAT one (every database built before BEAT2 was read).

Standard library only, like :mod:`qpg_cli.constants`.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from .constants import UPPER_BODY_JOINTS

#: The wrists of BEAT's skeleton, right then left: their speed marks a gesture's strokes.
HAND_JOINTS: tuple[str, ...] = ("RightHand", "LeftHand")

#: SMPL-X's upper body, chosen as BEAT's 15 are: the spine chain, the neck, the head, then the
#: right and the left collar, arm, forearm and wrist (SMPL-X's ``*_shoulder`` is the upper arm,
#: ``*_collar`` the clavicle). SMPL-X has one spine joint and one neck joint fewer than BEAT.
SMPLX_UPPER_BODY_JOINTS: tuple[str, ...] = (
    "spine1",
    "spine2",
    "spine3",
    "neck",
    "head",
    "right_collar",
    "right_shoulder",
    "right_elbow",
    "right_wrist",
    "left_collar",
    "left_shoulder",
    "left_elbow",
    "left_wrist",
)
#: SMPL-X's wrists, right then left.
SMPLX_HAND_JOINTS: tuple[str, ...] = ("right_wrist", "left_wrist")
#: SMPL-X joints a BEAT2 database never plays back, so that every output keeps them at rest:
#: the pelvis (its rotation is SMPL-X's global orientation, which the hip-centric features
#: leave out, as BEAT's root), the jaw and the eyes (qpg has no face).
SMPLX_STILL_JOINTS: tuple[str, ...] = ("pelvis", "jaw", "left_eye_smplhf", "right_eye_smplhf")


def mirror_name(name: str) -> str:
    """The joint's left/right counterpart: ``Right``/``Left`` (BEAT) and ``right_``/``left_``
    (SMPL-X) swapped; a joint of the midline is its own."""
    for a, b in (("Right", "Left"), ("right_", "left_")):
        if a in name or b in name:
            return name.replace(a, "\0").replace(b, a).replace("\0", b)
    return name


@dataclass(frozen=True)
class BodyLayout:
    """The joints of one kind of corpus that the method uses.

    Attributes
    ----------
    name : str
        ``"beat"`` or ``"beat2"``.
    upper_body : tuple of str
        The gesture features' joints, in feature order (9 values each).
    hands : tuple of str
        The wrists, right then left.
    still : tuple of str
        Joints (besides the root) whose motion is never stored for playback: at rest in every
        output.
    """

    name: str
    upper_body: tuple[str, ...]
    hands: tuple[str, ...]
    still: tuple[str, ...] = ()

    @property
    def feature_dim(self) -> int:
        """Values per feature frame: 9 per upper-body joint."""
        return 9 * len(self.upper_body)

    def config(self) -> dict[str, object]:
        """The config keys that record the layout in a database (none for BEAT's, which is what a
        database without them has, so that BEAT databases stay as they were)."""
        if self == BEAT:
            return {}
        return {
            "layout": self.name,
            "upper_body_joints": list(self.upper_body),
            "hand_joints": list(self.hands),
        }


#: BEAT's: the 15 joints of docs/method.md §1.1.
BEAT = BodyLayout("beat", UPPER_BODY_JOINTS, HAND_JOINTS)
#: BEAT2's, on the SMPL-X skeleton: 13 joints, 117 values per frame.
BEAT2 = BodyLayout("beat2", SMPLX_UPPER_BODY_JOINTS, SMPLX_HAND_JOINTS, SMPLX_STILL_JOINTS)
#: The layouts by name.
LAYOUTS: dict[str, BodyLayout] = {layout.name: layout for layout in (BEAT, BEAT2)}


def layout_of(config: Mapping[str, object]) -> BodyLayout:
    """The layout a database's config records (:meth:`BodyLayout.config`); BEAT's without one.

    The joints are the stored lists, so a database keeps meaning what it was built with.
    """
    joints = config.get("upper_body_joints")
    if not isinstance(joints, list):
        return BEAT
    name = str(config.get("layout", ""))
    known = LAYOUTS.get(name)
    hands = config.get("hand_joints")
    if not isinstance(hands, list):
        hands = list(known.hands) if known is not None else []
    return BodyLayout(
        name,
        tuple(str(j) for j in joints),
        tuple(str(j) for j in hands),
        known.still if known is not None else (),
    )


def layout_of_skeleton(names: Iterable[str]) -> BodyLayout:
    """The layout of a skeleton by its joint names: BEAT's when it has BEAT's upper body, else
    BEAT2's when it has SMPL-X's, else BEAT's (whose missing joints the caller then names).

    For files that carry no database config: the motion that ``qpg score`` and ``qpg render``
    read.
    """
    present = set(names)
    for layout in (BEAT, BEAT2):
        if present.issuperset(layout.upper_body) and present.issuperset(layout.hands):
            return layout
    return BEAT
