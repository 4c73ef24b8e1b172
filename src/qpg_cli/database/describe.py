"""What ``qpg info`` reports about a database (and ``qpg serve``'s ``GET /v1/info``)."""

from __future__ import annotations

import numpy as np

from ..constants import FRAMES_PER_CODE, SPLITS
from ..tokens.windows import windows_pack
from .reader import GestureDatabase


def _perplexity(counts: np.ndarray) -> float:
    p = counts[counts > 0] / max(counts.sum(), 1)
    return float(np.exp(-(p * np.log(p)).sum())) if p.size else 0.0


def database_summary(db: GestureDatabase) -> dict:
    """What ``qpg info`` reports, as plain JSON-ready values (``qpg serve``'s ``GET /v1/info``).

    Returns
    -------
    dict
        ``database``, ``schema_version``, ``qpg_version``, ``fingerprint``, ``preset``;
        ``models_from`` (``build-db --models-from``: the source database's ``path``, corpus
        ``fingerprint`` and ``models`` digest, or None for models trained on this corpus);
        ``splits`` (per split: takes, hours, takes per speaker); ``speakers`` (per speaker with
        searchable takes, for ``--speaker``: its searchable takes and hours of searchable
        motion); ``codes``
        (searchable codes, continuation starts, codebook size and use, perplexity); ``vqvae``
        and ``phase`` (model quality, or None when not recorded); ``audio`` (tokenizer, distinct
        window symbols, how windows are compared); ``text`` (distinct contexts, share of codes
        from takes with text); ``motion`` (the playback motion, :func:`motion_storage`).
    """
    fps = float(db.config.get("feature_fps", 60))
    by: dict[tuple[str, int], list[int]] = {}
    for t in db.takes:
        by.setdefault((t.split, t.speaker), []).append(t.n_frames)
    splits = {}
    for split in SPLITS:
        rows = [(spk, f) for (s, spk), f in sorted(by.items()) if s == split]
        splits[split] = {
            "takes": sum(len(f) for _, f in rows),
            "hours": sum(sum(f) for _, f in rows) / fps / 3600,
            "speakers": [{"speaker": spk, "takes": len(f)} for spk, f in rows],
        }
    speakers = []
    for speaker in db.speakers:
        own = [t for t in db.takes if t.db_start >= 0 and t.speaker == speaker]
        frames = sum(t.n_codes for t in own) * FRAMES_PER_CODE  # trimmed to whole codes
        speakers.append({"speaker": speaker, "takes": len(own), "hours": frames / fps / 3600})
    usage = db.usage
    vq = db.h5["models/vqvae"].attrs
    vqvae = None
    if "val_error_deg" in vq:
        vqvae = {
            "error_deg": float(vq["val_error_deg"]),
            "error_split": str(vq.get("error_split", "val")),
            "baseline_error_deg": float(vq["baseline_error_deg"]),
            "error_norm": float(vq["val_error_norm"]),
        }
    pae = db.h5["models/pae"].attrs
    phase = None
    if "final_loss" in pae:
        window = pae.get("window")
        phase = {
            "loss": float(pae["final_loss"]),
            "window": None if window is None else int(window),
        }
    windows = db.audio_windows
    if "audio/index" in db.h5:
        compare = "symbol-index"
    elif windows_pack(windows):
        compare = "distinct-windows"
    else:
        compare = "index-on-load"
    return {
        "database": str(db.path),
        "schema_version": db.schema_version,
        "qpg_version": db.qpg_version,
        "fingerprint": db.fingerprint,
        "preset": str(db.config.get("preset", "?")),
        "models_from": db.config.get("models_from"),
        "splits": splits,
        "speakers": speakers,
        "codes": {
            "searchable": len(db.codes),
            "continuation_starts": len(db.candidates),
            "codebook_size": len(usage),
            "codebook_used": int((usage > 0).sum()),
            "perplexity": _perplexity(usage),
        },
        "vqvae": vqvae,
        "phase": phase,
        "audio": {
            "tokenizer": str(db.h5["audio/tokenizer"].attrs.get("name", "?")),
            "distinct_window_symbols": len(np.unique(windows)),
            "compare": compare,
        },
        "text": {
            "contexts": len(db.text_vectors),
            "share_with_text": float(db.code_has_text.mean()) if len(db.code_has_text) else 0.0,
        },
        "motion": motion_storage(db),
    }


def motion_storage(db: GestureDatabase) -> dict:
    """What the stored motion costs: ``joints`` (names), ``channels``, ``hours`` of searchable
    motion, ``bytes`` on disk of the frames (compressed) and the search's join keys together,
    ``frame_bytes`` and ``key_bytes`` of each, and ``bytes_per_hour`` of motion."""
    frames = db.h5["motion/frames"]
    hours = frames.shape[0] / float(db.config.get("feature_fps", 60)) / 3600
    frame_bytes = int(frames.id.get_storage_size())
    keys = int(db.h5["motion/keys"].id.get_storage_size())
    return {
        "joints": db.motion_joints,
        "channels": int(frames.shape[1]),
        "moving_std_deg": float(db.h5["motion"].attrs["moving_std_deg"]),
        "hours": hours,
        "bytes": frame_bytes + keys,
        "frame_bytes": frame_bytes,
        "key_bytes": keys,
        "bytes_per_hour": (frame_bytes + keys) / hours if hours > 0 else 0.0,
    }


#: How ``qpg info`` words each way of comparing audio windows (``database_summary``'s ``compare``).
_COMPARE_TEXT = {
    "symbol-index": "symbol index stored",
    "distinct-windows": "each distinct window compared once (small alphabet, no symbol index)",
    "index-on-load": "symbol index built when loaded (older file)",
}


def describe_database(db: GestureDatabase) -> list[str]:
    """The report of ``qpg info``: takes, hours, codebook, model quality, audio and text tables."""
    s = database_summary(db)
    lines = [
        f"database  {s['database']}",
        f"schema    {s['schema_version']} (written by qpg {s['qpg_version']})",
        f"corpus    fingerprint {s['fingerprint']}, preset {s['preset']}",
    ]
    if (source := s["models_from"]) is not None:
        lines.append(
            f"models    from {source['path']} (corpus fingerprint {source['fingerprint']}, "
            f"models {source['models']})"
        )
    else:
        lines.append("models    trained on this corpus")
    for split, row in s["splits"].items():
        if not row["speakers"]:
            lines.append(f"{split:<9} 0 takes")
            continue
        per = ", ".join(f"speaker {r['speaker']}: {r['takes']}" for r in row["speakers"])
        lines.append(f"{split:<9} {row['takes']} takes, {row['hours']:.2f} h ({per})")
    per = ", ".join(
        f"{r['speaker']} ({r['hours']:.3g} h, {r['takes']} take{'' if r['takes'] == 1 else 's'})"
        for r in s["speakers"]
    )
    lines.append(f"speakers  {len(s['speakers'])} with searchable motion (--speaker): {per}")
    c = s["codes"]
    lines.append(
        f"codes     {c['searchable']} searchable ({c['continuation_starts']} continuation starts); "
        f"codebook {c['codebook_used']}/{c['codebook_size']} used, "
        f"perplexity {c['perplexity']:.1f}"
    )
    if (vq := s["vqvae"]) is not None:
        lines.append(
            f"vq-vae    reconstruction error {vq['error_deg']:.2f}° per joint "
            f"({vq['error_split']} takes; mean-pose baseline {vq['baseline_error_deg']:.2f}°), "
            f"{vq['error_norm']:.4f} in normalised units"
        )
    if (pae := s["phase"]) is not None:
        window = "?" if pae["window"] is None else pae["window"]
        lines.append(f"phase     PAE loss {pae['loss']:.4f}, window {window}")
    a = s["audio"]
    lines.append(
        f"audio     tokenizer {a['tokenizer']}, {a['distinct_window_symbols']} distinct window "
        f"symbols, {_COMPARE_TEXT[a['compare']]}"
    )
    t = s["text"]
    lines.append(
        f"text      {t['contexts']} distinct contexts, "
        f"{t['share_with_text']:.0%} of codes from takes with text"
    )
    m = s["motion"]
    lines.append(
        f"motion    {len(m['joints'])} moving joints ({m['channels']} channels, std over "
        f"{m['moving_std_deg']:g}°) stored for --decode frames|hybrid and the search's joins: "
        f"{m['bytes'] / 1e6:.2f} MB ({m['key_bytes'] / 1e6:.2f} MB of join keys), "
        f"{m['bytes_per_hour'] / 1e6:.1f} MB per hour of motion"
    )
    return lines
