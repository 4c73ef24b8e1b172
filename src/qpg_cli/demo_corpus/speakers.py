"""The ten synthetic speakers of the demo corpus and their styles (voice, tempo, gesture, body).

They carry the ids of BEAT's ten 4-hour speakers, so that the official BEAT split applies.
"""

from __future__ import annotations

from dataclasses import dataclass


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


SPEAKERS: tuple[DemoSpeaker, ...] = (
    DemoSpeaker(1, "alba", 205.0, 1.10, 1.00, 1.00, "right", 0.30, 0.94),
    DemoSpeaker(2, "bruno", 112.0, 1.00, 0.92, 1.15, "right", 0.45, 1.04),
    DemoSpeaker(3, "clara", 222.0, 1.12, 1.08, 0.85, "left", 0.25, 0.92),
    DemoSpeaker(4, "dario", 126.0, 0.98, 1.05, 1.25, "right", 0.55, 1.00),
    DemoSpeaker(6, "elena", 192.0, 1.08, 0.95, 1.10, "right", 0.35, 0.96),
    DemoSpeaker(7, "felix", 101.0, 0.96, 1.00, 0.90, "left", 0.30, 1.06),
    DemoSpeaker(8, "greta", 232.0, 1.12, 1.10, 1.05, "right", 0.40, 0.93),
    DemoSpeaker(9, "hugo", 118.0, 1.00, 0.90, 1.20, "right", 0.50, 1.08),
    DemoSpeaker(11, "iris", 200.0, 1.10, 1.02, 0.80, "left", 0.20, 0.95),
    DemoSpeaker(21, "jonas", 108.0, 0.97, 0.97, 1.00, "right", 0.35, 1.02),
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
