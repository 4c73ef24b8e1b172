"""The ten synthetic speakers of the demo corpus and their styles (voice, tempo, gesture, body).

Each also has a hand style (:class:`HandStyle`). They carry the ids of BEAT's ten 4-hour
speakers, so that the official BEAT split applies.
"""

from __future__ import annotations

from dataclasses import dataclass

#: The hand shapes a speaker's beats may take: thumb and index pinched, or a loose fist.
BEAT_HANDS = ("pinch", "fist")


@dataclass(frozen=True)
class HandStyle:
    """How one synthetic speaker holds and moves the hands.

    Attributes
    ----------
    beat : str
        The hand shape of the beats, one of :data:`BEAT_HANDS`.
    tension : float
        Extra flexion of every finger at rest and in gesture space (degrees; negative: a more
        open hand).
    spread : float
        Extra spread of the fingers (degrees).
    wrist : tuple of 3 float
        Wrist twist, deviation and flexion in gesture space (degrees, right hand; mirrored for
        the left).
    fidget : float
        Scale of the hands' small restless movements.
    """

    beat: str
    tension: float
    spread: float
    wrist: tuple[float, float, float]
    fidget: float


@dataclass(frozen=True)
class DemoSpeaker:
    """Style of one synthetic speaker.

    Attributes
    ----------
    id : int
        BEAT speaker id (one of the 4-hour speakers).
    name : str
        Lower-case synthetic name, the second field of the file names.
    pitch : float
        Mean fundamental frequency in Hz.
    vocal_tract : float
        Formant frequency scale (shorter vocal tract: higher formants).
    tempo : float
        Speaking rate; phone durations are divided by it.
    amplitude : float
        Gesture stroke amplitude factor.
    hand : str
        Dominant hand, ``"right"`` or ``"left"``.
    two_handed : float
        Probability that a phrase is gestured with both hands.
    scale : float
        Bone length scale of the BEAT skeleton (body size).
    hands : HandStyle
        Hand shapes and finger motion.
    """

    id: int
    name: str
    pitch: float
    vocal_tract: float
    tempo: float
    amplitude: float
    hand: str
    two_handed: float
    scale: float
    hands: HandStyle


# Hand styles by speaker id: beat shape, tension, spread, wrist (twist, deviation, flexion), fidget.
_HANDS = {
    1: HandStyle("pinch", -2.0, 2.0, (0.0, 4.0, -6.0), 1.0),
    2: HandStyle("fist", 6.0, -2.0, (0.0, -3.0, 4.0), 1.2),
    3: HandStyle("pinch", 2.0, 4.0, (2.0, 6.0, -10.0), 0.8),
    4: HandStyle("fist", 9.0, -3.0, (0.0, -5.0, 8.0), 1.4),
    6: HandStyle("pinch", -5.0, 5.0, (-2.0, 3.0, -12.0), 1.1),
    7: HandStyle("fist", 3.0, 0.0, (0.0, 0.0, 2.0), 0.7),
    8: HandStyle("pinch", 0.0, 6.0, (2.0, 8.0, -4.0), 1.3),
    9: HandStyle("fist", 7.0, -4.0, (-2.0, -6.0, 10.0), 1.0),
    11: HandStyle("pinch", 4.0, 1.0, (0.0, 2.0, -8.0), 0.75),
    21: HandStyle("fist", -1.0, 3.0, (0.0, 4.0, 0.0), 1.15),
}

SPEAKERS: tuple[DemoSpeaker, ...] = (
    DemoSpeaker(1, "alba", 205.0, 1.10, 1.00, 1.00, "right", 0.30, 0.94, _HANDS[1]),
    DemoSpeaker(2, "bruno", 112.0, 1.00, 0.92, 1.15, "right", 0.45, 1.04, _HANDS[2]),
    DemoSpeaker(3, "clara", 222.0, 1.12, 1.08, 0.85, "left", 0.25, 0.92, _HANDS[3]),
    DemoSpeaker(4, "dario", 126.0, 0.98, 1.05, 1.25, "right", 0.55, 1.00, _HANDS[4]),
    DemoSpeaker(6, "elena", 192.0, 1.08, 0.95, 1.10, "right", 0.35, 0.96, _HANDS[6]),
    DemoSpeaker(7, "felix", 101.0, 0.96, 1.00, 0.90, "left", 0.30, 1.06, _HANDS[7]),
    DemoSpeaker(8, "greta", 232.0, 1.12, 1.10, 1.05, "right", 0.40, 0.93, _HANDS[8]),
    DemoSpeaker(9, "hugo", 118.0, 1.00, 0.90, 1.20, "right", 0.50, 1.08, _HANDS[9]),
    DemoSpeaker(11, "iris", 200.0, 1.10, 1.02, 0.80, "left", 0.20, 0.95, _HANDS[11]),
    DemoSpeaker(21, "jonas", 108.0, 0.97, 0.97, 1.00, "right", 0.35, 1.02, _HANDS[21]),
)
"""The ten demo speakers, in the order ``write_demo_corpus(speakers=n)`` takes them."""


def demo_speaker(speaker: int | str | DemoSpeaker) -> DemoSpeaker:
    """The :class:`DemoSpeaker` with this BEAT id or name."""
    if isinstance(speaker, DemoSpeaker):
        return speaker
    for s in SPEAKERS:
        if speaker in (s.id, s.name):
            return s
    known = ", ".join(f"{s.id}_{s.name}" for s in SPEAKERS)
    raise KeyError(f"no demo speaker {speaker!r} (known: {known})")
