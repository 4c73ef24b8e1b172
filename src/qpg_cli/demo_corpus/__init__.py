"""The built-in demo corpus: synthetic speech, transcripts and gestures in the BEAT v0.2 layout.

``qpg demo-corpus DIR`` writes a small corpus that every stage of qpg accepts as if it were BEAT,
so that the tool can be tried (and tested) without the 76 hours of real data. It is synthetic,
deterministic and cheap (ten minutes of corpus in a few seconds), and it carries the structure that
speech-driven gesture matching exploits, planted on purpose so that tests can prove the method
finds it.

Layout (BEAT v0.2 naming, type 0 = speech)::

    DIR/<speaker id>/<id>_<name>_0_<take>_<take>.bvh        75-joint BEAT skeleton, 120 fps
    DIR/<speaker id>/<id>_<name>_0_<take>_<take>.wav        16 kHz mono PCM16
    DIR/<speaker id>/<id>_<name>_0_<take>_<take>.TextGrid   long format, tier "words"

Speakers (:data:`SPEAKERS`) use the ids of BEAT's ten 4-hour speakers (1, 2, 3, 4, 6, 7, 8, 9, 11,
21) with synthetic names (``1_alba``, ``2_bruno``, ...), so the official BEAT split applies.

Take numbering (:func:`demo_takes`): of ``takes`` takes per speaker, ``round(takes / 10)`` (at
least one when ``takes >= 2``) are test takes, numbered 1, 2, ... 8, 65, 73, 81, 87, 95, 103, 111;
as many (at least one when ``takes >= 3``) are validation takes 57, 58, ... 64, 72, 80, ...; the
rest are training takes 9, 10, ... 56, 66, ... For 10 takes: test 1, validation 57, training 9-16.
The official BEAT split (docs/beat-format.md §3) then gives about 10 % test, 10 % validation.

Planted relations (what the tests of the whole project check):

* **Words sound the same.** A vocabulary of 57 English words (:data:`VOCABULARY`, ARPAbet-like
  pronunciations) is synthesised by a source-filter model: a glottal pulse train (speaker pitch,
  1 % jitter, 5 % shimmer, phrase declination) through time-varying formant resonators, plus
  band-pass noise for fricatives and stop bursts and aspiration. Each word has fixed phones,
  durations and formant targets, so it always sounds the same up to the speaker's pitch, tempo and
  vocal-tract length (and the intonation of its phrase). Each word has one stressed syllable,
  louder (+4 dB), longer (x1.4 vowel) and higher (+6 % pitch).
* **Pitch accents.** Each content word carries a pitch accent with probability
  :data:`ACCENT_RATE` (semantic words always do): its stressed syllable is a further +3 dB louder
  and rises +16 % instead of +6 %. Accents are drawn per occurrence, so they are heard in the
  audio but not written in the transcript.
* **Phrases and pauses.** Takes are random phrases of 2-7 words from templates
  (:data:`PHRASE_TEMPLATES`), separated by pauses of 0.3-1.2 s; the TextGrid has an empty interval
  for each pause. Word times are exact (the synthesis timeline), rounded to 1 ms.
* **Beats on accents.** Each accented word's stressed-syllable onset
  (:attr:`TakePlan.accented_onsets`) gets a beat stroke of the dominant hand (down and slightly
  forward), whose wrist-speed peak lies within ±40 ms of the onset (jitter N(0, 15 ms) clipped; a
  stroke closer than 0.3 s to the previous one is skipped). Unaccented words get none, so only
  the audio tells which words of a phrase are beaten, as beat gestures follow prosodic prominence
  in real speech. A phrase is gestured with both hands with a speaker-specific probability.
  Before a phrase the hands rise into gesture space, and they return to rest (arms hanging beside
  the hips, idle sway) in pauses longer than 0.6 s. The head nods with the beats.
* **Semantic gestures** (:data:`SEMANTIC_GESTURES`), over the word, with their stroke at the
  stressed onset: "big" spreads both arms (wrists about a metre apart), "small" brings both hands
  close together in front, "me" puts the dominant hand on the chest, "you" points forward with
  the dominant arm, "up" raises the dominant hand above the head, "no" shakes the head.
* **Hand shapes** (:mod:`.hands`, :data:`SEMANTIC_HANDS`): the fingers curl by one synergy per
  finger (all its joints together, the outer ones less) and the hand takes the gesture's
  shape: open spread palms for "big", thumb and index pinched for "small", the index finger
  pointing for "you", "me" and "up", the speaker's beat shape (a pinch or a loose fist) around
  each beat with a tightening of the fingers and a flick of the wrist at the stroke, a slightly
  opened hand in gesture space and a relaxed curl at rest. The shoulders lift with the strokes
  (most for "up"). Wrists, fingers, shoulders and arms move by about the amounts and speeds of a
  real BEAT take (docs/history.md §5); the arms sway and the elbows swivel between strokes, as
  real arms are almost never still. The finger tips (``*4``) and the legs are still.
* **Style and variation.** Per speaker (:class:`DemoSpeaker`): pitch, tempo, vocal-tract length,
  gesture amplitude, handedness, two-handed rate, bone scale and hand style
  (:class:`HandStyle`: beat shape, finger tension and spread, wrist pose, restlessness). Per
  take: random phrase choice, order and pause lengths, stroke amplitude and direction jitter,
  hold-position drift, idle sway, so no two takes are copies.

The ground truth is not written to disk (the tool never needs it): :func:`plan_take` regenerates
it from ``(speaker, take, seconds, seed)``, and :func:`stressed_onsets` recomputes the stressed
onsets from any transcript of vocabulary words (which of them are accented only the plan knows).
Each take draws its random numbers from ``SeedSequence([seed, speaker id, take, stream])``
(stream 0 plan, 1 audio, 2 body and arms, 3 hands and shoulders), so the same arguments always
give byte-identical files and one take can be regenerated alone.

Files: :mod:`.speakers` (the ten styles), :mod:`.phones` and :mod:`.lexicon` (the sounds and
words), :mod:`.plan` (take numbers and the ground truth of a take), :mod:`.randomness` (the
seeded streams), :mod:`.speech` and :mod:`.motion` (the two synthesizers; :mod:`.hands` for the
hands and shoulders), :mod:`.write` (the files).
"""

from .hands import SEMANTIC_HANDS
from .lexicon import (
    FUNCTION_WORDS,
    PHRASE_TEMPLATES,
    SEMANTIC_GESTURES,
    VOCABULARY,
    stress_fraction,
    stressed_onsets,
    word_duration,
)
from .motion import demo_skeleton, synthesize_motion
from .plan import (
    ACCENT_RATE,
    FPS,
    PlannedWord,
    Stroke,
    TakePlan,
    demo_stem,
    demo_takes,
    plan_take,
)
from .speakers import BEAT_HANDS, SPEAKERS, DemoSpeaker, HandStyle, demo_speaker
from .speech import synthesize_speech
from .write import FRAME_TIME_TEXT, write_demo_corpus, write_demo_take

__all__ = [
    "ACCENT_RATE",
    "BEAT_HANDS",
    "FPS",
    "FRAME_TIME_TEXT",
    "FUNCTION_WORDS",
    "PHRASE_TEMPLATES",
    "SEMANTIC_GESTURES",
    "SEMANTIC_HANDS",
    "SPEAKERS",
    "VOCABULARY",
    "DemoSpeaker",
    "HandStyle",
    "PlannedWord",
    "Stroke",
    "TakePlan",
    "demo_skeleton",
    "demo_speaker",
    "demo_stem",
    "demo_takes",
    "plan_take",
    "stress_fraction",
    "stressed_onsets",
    "synthesize_motion",
    "synthesize_speech",
    "word_duration",
    "write_demo_corpus",
    "write_demo_take",
]
