"""The BEAT v0.2 skeleton: 75 joints in file (depth-first) order, speaker 2's bone lengths.

Facts from the BEAT English v0.2.x BVH header (``2_scott_0_1_1``): 75 joints, 13 End Sites (after
HeadEnd, after each ``*4`` finger tip, after each ``*ToeBaseEnd``), 228 channels per frame. The
root has ``Xposition Yposition Zposition Xrotation Yrotation Zrotation``, every other joint
``Xrotation Yrotation Zrotation``. Offsets are in cm, Y up, the character faces +Z and its right is
-X, so in the T-pose the right arm points along -X and the left arm along +X.

Topology and names are the same for every BEAT speaker; only the bone lengths differ, which
:func:`beat_skeleton` models with one ``scale`` factor.
"""

from __future__ import annotations

from .bvh import Joint, Skeleton

_ROOT_CHANNELS = (
    "Xposition",
    "Yposition",
    "Zposition",
    "Xrotation",
    "Yrotation",
    "Zrotation",
)
_ROTATION_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")

# One row per joint in file order: name, parent name ("-" for the root), OFFSET x y z and, for the
# 13 joints that have one, the End Site offset x y z. Values as written in the BEAT header.
_TABLE = """
Hips - 0 0 0
Spine Hips 0 6.269896 -2.264934
Spine1 Spine 0 12.478628 -2.200320
Spine2 Spine1 0 12.622911 -1.104362
Spine3 Spine2 0 12.671129 0
Neck Spine3 0 16.291454 1.629145
Neck1 Neck 0 3.456791 0.302430
Head Neck1 0 3.417274 0.602559
HeadEnd Head 0 9.727730 0 | 0 9.727722 0
RightShoulder Spine3 0 11.636753 5.879170
RightArm RightShoulder -19.553394 0.000008 0
RightForeArm RightArm -30.623638 0.000011 0
RightHand RightForeArm -25.458359 0.000008 0
RightHandMiddle1 RightHand -9.328308 0.000004 0
RightHandMiddle2 RightHandMiddle1 -4.931488 0 0
RightHandMiddle3 RightHandMiddle2 -3.177132 0 0
RightHandMiddle4 RightHandMiddle3 -1.927650 0 0 | -1.927643 0 0
RightHandRing RightHand -0.25 -0.25 -0.855603
RightHandRing1 RightHandRing -8.228668 0.000004 -0.742586
RightHandRing2 RightHandRing1 -4.579102 0 -0.413236
RightHandRing3 RightHandRing2 -3.089668 0 -0.278823
RightHandRing4 RightHandRing3 -1.908813 0 -0.172259 | -1.908813 0 -0.172258
RightHandPinky RightHandRing -0.172089 -0.25 -0.874610
RightHandPinky1 RightHandPinky -6.812508 0.000004 -1.523409
RightHandPinky2 RightHandPinky1 -3.617294 0 -0.808899
RightHandPinky3 RightHandPinky2 -2.311783 0 -0.516959
RightHandPinky4 RightHandPinky3 -1.725502 0 -0.385855 | -1.725502 0 -0.385856
RightHandIndex RightHand -0.25 -0.25 0.855603
RightHandIndex1 RightHandIndex -9.013367 0.000004 0.813400
RightHandIndex2 RightHandIndex1 -4.737785 0 0.427556
RightHandIndex3 RightHandIndex2 -2.835075 0 0.255847
RightHandIndex4 RightHandIndex3 -1.745514 0 0.157522 | -1.745514 0 0.157522
RightHandThumb1 RightHandIndex -0.172089 -0.75 0.874610
RightHandThumb2 RightHandThumb1 -5.475700 0.845421 2.271264
RightHandThumb3 RightHandThumb2 -3.582893 0.553185 1.486152
RightHandThumb4 RightHandThumb3 -2.195290 0.338943 0.910584 | -2.195290 0.338943 0.910584
LeftShoulder Spine3 0 11.636753 5.879170
LeftArm LeftShoulder 19.553394 0.000008 0
LeftForeArm LeftArm 30.623638 0.000011 0
LeftHand LeftForeArm 25.458359 0.000008 0
LeftHandMiddle1 LeftHand 9.327454 0.000004 0
LeftHandMiddle2 LeftHandMiddle1 4.935944 0 0
LeftHandMiddle3 LeftHandMiddle2 3.187286 0 0
LeftHandMiddle4 LeftHandMiddle3 1.919037 0 0 | 1.919052 0 0
LeftHandRing LeftHand 0.25 -0.25 -0.911864
LeftHandRing1 LeftHandRing 8.228249 0.000004 -0.742548
LeftHandRing2 LeftHandRing1 4.570602 0 -0.412469
LeftHandRing3 LeftHandRing2 3.097679 0 -0.279546
LeftHandRing4 LeftHandRing3 1.900299 0 -0.171490 | 1.900299 0 -0.171490
LeftHandPinky LeftHandRing 0.167030 -0.25 -0.930643
LeftHandPinky1 LeftHandPinky 6.794594 0.000004 -1.519404
LeftHandPinky2 LeftHandPinky1 3.623344 0 -0.810251
LeftHandPinky3 LeftHandPinky2 2.307434 0 -0.515988
LeftHandPinky4 LeftHandPinky3 1.717804 0 -0.384134 | 1.717804 0 -0.384135
LeftHandIndex LeftHand 0.25 -0.25 0.911864
LeftHandIndex1 LeftHandIndex 8.998260 0.000004 0.812038
LeftHandIndex2 LeftHandIndex1 4.745354 0 0.428239
LeftHandIndex3 LeftHandIndex2 2.836342 0 0.255961
LeftHandIndex4 LeftHandIndex3 1.737732 0 0.156820 | 1.737732 0 0.156819
LeftHandThumb1 LeftHandIndex 0.167030 -0.75 0.930643
LeftHandThumb2 LeftHandThumb1 5.434509 0.839062 2.254179
LeftHandThumb3 LeftHandThumb2 3.593353 0.554794 1.490485
LeftHandThumb4 LeftHandThumb3 2.185493 0.337429 0.906521 | 2.185501 0.337429 0.906523
RightUpLeg Hips -8.246678 0 0
RightLeg RightUpLeg 0 -42.827576 0
RightFoot RightLeg 0 -43.165855 0
RightForeFoot RightFoot 0 -2.559708 0
RightToeBase RightForeFoot 0 0 10.024612
RightToeBaseEnd RightToeBase 0 0 14.750254 | 0 0 14.750250
LeftUpLeg Hips 8.246678 0 0
LeftLeg LeftUpLeg 0 -42.827576 0
LeftFoot LeftLeg 0 -43.165855 0
LeftForeFoot LeftFoot 0 -2.559708 0
LeftToeBase LeftForeFoot 0 0 10.024612
LeftToeBaseEnd LeftToeBase 0 0 14.330561 | 0 0 14.330564
"""

#: Number of joints, End Sites and motion channels of a BEAT BVH.
NUM_JOINTS = 75
NUM_END_SITES = 13
NUM_CHANNELS = 228


def _vec(values: list[str], scale: float) -> tuple[float, float, float]:
    # "+ 0.0" turns a scaled -0.0 into 0.0 so that written offsets never read "-0.000000".
    x, y, z = (float(v) * scale + 0.0 for v in values)
    return (x, y, z)


def beat_skeleton(*, scale: float = 1.0) -> Skeleton:
    """The BEAT v0.2 hierarchy (75 joints, 13 End Sites, 228 channels).

    Parameters
    ----------
    scale : float
        Multiplies every bone length (joint offsets and End Sites); 1.0 gives BEAT speaker 2's
        offsets in cm. Other speakers of a corpus differ by their body size.

    Returns
    -------
    Skeleton
        Joints in BVH file (depth-first) order; the root ``Hips`` has 6 channels, every other
        joint ``Xrotation Yrotation Zrotation``.
    """
    if not scale > 0:
        raise ValueError(f"scale must be positive, got {scale}")
    joints: list[Joint] = []
    index: dict[str, int] = {}
    for row in _TABLE.strip().splitlines():
        main, _, site = row.partition("|")
        name, parent, *offset = main.split()
        index[name] = len(joints)
        joints.append(
            Joint(
                name=name,
                parent=-1 if parent == "-" else index[parent],
                offset=_vec(offset, scale),
                channels=_ROOT_CHANNELS if parent == "-" else _ROTATION_CHANNELS,
                end_site=_vec(site.split(), scale) if site else None,
            )
        )
    return Skeleton(tuple(joints))
