"""The demo corpus in BEAT2's layout: the same takes, their motion retargeted onto SMPL-X.

``qpg demo-corpus DIR --layout beat2`` writes every take of the BEAT-layout demo corpus as BEAT2
has it::

    DIR/smplxflame_30/<stem>.npz    SMPL-X motion, 30 fps (the seven keys of a BEAT2 file)
    DIR/wave16k/<stem>.wav          the same speech
    DIR/textgrid/<stem>.TextGrid    the same transcript
    DIR/train_test_split.csv        id,type: the split the BEAT rule gives the demo takes

The motion is the BEAT skeleton's (:func:`~qpg_cli.demo_corpus.motion.synthesize_motion`),
retargeted by world orientation: each SMPL-X joint takes the world rotation of the BEAT joint
that plays its part (:data:`FROM_BEAT`: the spine's second to fourth joints for SMPL-X's three,
``Neck1`` for the neck, the clavicles, arms, wrists and the three joints of every finger), and
every other joint keeps its parent's (the legs, the jaw and the eyes at rest). Both skeletons
stand in the same rest pose (y up, facing +z, arms along ±x, flat hands), so the bones point the
same ways and every planted relation (beats on accents, the semantic gestures and hand shapes,
the head shake) is carried over: the wrists move at the same times in the same directions.
Frames are every fourth of the 120 fps motion; ``trans`` is the Hips' position in metres.
Each speaker has one body shape (``betas``, 300 numbers drawn from the speaker's own stream),
as BEAT2's speakers do; ``expressions`` are zeros.
"""

from __future__ import annotations

import numpy as np

from ..bvh import BvhMotion, Skeleton
from ..features import local_rotations
from ..inertialize import quat_from_matrix, quat_log
from ..kinematics import forward_kinematics_rotations
from ..smplx.beat2_npz import BEAT2_FPS, BETAS_SIZE, Beat2Motion
from ..smplx.joints import FINGERS, JOINT_NAMES, NUM_JOINTS, PARENTS, depth_first_order
from .motion import demo_skeleton, synthesize_motion
from .plan import FPS, TakePlan
from .randomness import take_rng
from .speakers import DemoSpeaker


def _from_beat() -> dict[str, str]:
    table = {
        "pelvis": "Hips",
        "spine1": "Spine1",
        "spine2": "Spine2",
        "spine3": "Spine3",
        "neck": "Neck1",
        "head": "Head",
    }
    for side in ("right", "left"):
        beat = side.capitalize()
        for smplx, ours in (
            ("collar", "Shoulder"),
            ("shoulder", "Arm"),
            ("elbow", "ForeArm"),
            ("wrist", "Hand"),
        ):
            table[f"{side}_{smplx}"] = f"{beat}{ours}"
        for finger in FINGERS:
            for k in (1, 2, 3):
                table[f"{side}_{finger}{k}"] = f"{beat}Hand{finger.capitalize()}{k}"
    return table


#: The BEAT joint whose world orientation each SMPL-X joint takes (the others keep their
#: parent's).
FROM_BEAT: dict[str, str] = _from_beat()
#: The random stream of a speaker's body shape (drawn as take 0, which no demo take is).
SHAPE_STREAM = 4


def speaker_betas(speaker: DemoSpeaker, *, seed: int) -> np.ndarray:
    """The demo speaker's body shape: 300 standard normal numbers, shape (300,), float32."""
    rng = take_rng(speaker, 0, seed, SHAPE_STREAM)
    return rng.standard_normal(BETAS_SIZE).astype(np.float32)


def retarget_to_smplx(values: np.ndarray, skeleton: Skeleton) -> tuple[np.ndarray, np.ndarray]:
    """BEAT-skeleton motion at 120 fps as SMPL-X ``poses`` and ``trans`` at 30 fps.

    Parameters
    ----------
    values : np.ndarray, shape (T, C)
        BVH channel values of ``skeleton`` (the demo's, at :data:`~.plan.FPS`).
    skeleton : Skeleton
        The BEAT skeleton (:func:`~.motion.demo_skeleton`).

    Returns
    -------
    poses : np.ndarray, shape (ceil(T / 4), 165), float32
        Axis-angle of the 55 SMPL-X joints relative to their parents.
    trans : np.ndarray, shape (ceil(T / 4), 3), float64
        The Hips' position in metres.
    """
    step = FPS // BEAT2_FPS
    kept = np.asarray(values, dtype=np.float64)[::step]
    motion = BvhMotion(skeleton, 1.0 / BEAT2_FPS, kept.astype(np.float32))
    world = forward_kinematics_rotations(
        parents=skeleton.parents, rotations=local_rotations(motion)
    )
    n = len(kept)
    glob = np.empty((n, NUM_JOINTS, 3, 3))
    local = np.empty((n, NUM_JOINTS, 3, 3))
    for j in depth_first_order():  # parents first
        name, parent = JOINT_NAMES[j], int(PARENTS[j])
        if name in FROM_BEAT:
            glob[:, j] = world[:, skeleton.index(FROM_BEAT[name])]
        else:
            glob[:, j] = glob[:, parent]
        if parent < 0:
            local[:, j] = glob[:, j]
        else:
            local[:, j] = np.swapaxes(glob[:, parent], -1, -2) @ glob[:, j]
    poses = quat_log(quat_from_matrix(local)).reshape(n, 3 * NUM_JOINTS)
    hips = skeleton.channel_columns(skeleton.joints[0].name)[:3]
    trans = kept[:, hips] / 100.0
    return poses.astype(np.float32), trans


def beat2_motion(plan: TakePlan, *, betas: np.ndarray) -> Beat2Motion:
    """A demo take's motion as a BEAT2 take (30 fps, the speaker's ``betas``)."""
    poses, trans = retarget_to_smplx(synthesize_motion(plan), demo_skeleton(plan.speaker))
    return Beat2Motion(poses=poses, trans=trans, betas=np.asarray(betas, dtype=np.float32))
