"""Cold start of ``qpg match``: a 24-s clip end to end, its stages, and its imports.

Usage: .venv/bin/python bench/bench_startup.py [--db DB.h5] [--repeat 5] [--seconds 24]
       [--before-src DIR --before-db DB.h5]

1. **End to end.** ``qpg -v match clip.wav clip.TextGrid --db DB -o out.bvh`` of a held-out demo
   clip (``--seconds`` long, with its TextGrid) as a fresh process, ``--repeat`` times: best,
   median and range of the wall time, and the match's own per-stage seconds (its ``-v`` line) of
   the best run. With ``--before-src`` (the ``src`` folder of another checkout, e.g. the commit
   before a change, exported with ``git archive``) and ``--before-db`` (a database that code
   reads), the same command of that code runs alternately with this one, so that both see the
   same load, and the table puts them side by side with their ratio.
2. **Imports.** One run of each under ``python -X importtime``: the cumulative import time of
   the heavy packages (a package missing from the list was not imported).
3. **The models, old against new, in one process each:** the sentence model's load and the
   embedding of the clip's contexts by the numpy forward (:class:`qpg_cli.text.SentenceEmbedder`)
   and by sentence-transformers (torch); the VQ-VAE decoding of the clip's codes by the numpy
   decoder and by the torch module; each in a fresh process (its imports included), best of
   ``--repeat``.

Without ``--db``, a demo database is built first in a temporary folder (``qpg demo-corpus``,
2 speakers × 6 takes of 60 s; ``qpg build-db --preset tiny --epochs 2``, about a minute).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
from pathlib import Path

BENCH = Path(__file__).resolve().parent
sys.path.insert(0, str(BENCH))
from bench_match import (  # noqa: E402
    build_demo_database,
    json_child,
    qpg_command,
    run_checked,
    write_clip,
)

#: Packages whose import time part 2 reports (top-level entries of -X importtime).
PACKAGES = (
    "numpy",
    "h5py",
    "rapidfuzz",
    "click",
    "soundfile",
    "threadpoolctl",
    "tokenizers",
    "safetensors",
    "scipy.fft",
    "torch",
    "transformers",
    "sentence_transformers",
    "librosa",
    "numba",
    "scipy.signal",
    "scipy.ndimage",
)


def load() -> str:
    one, five, _ = os.getloadavg()
    return f"load average {one:.2f} (5 min {five:.2f}) on {os.cpu_count()} CPU(s)"


def match_command(src: Path | None, db: Path, wav: Path, grid: Path, out: Path) -> list[str]:
    """``qpg -v match`` of this checkout, or of the code in ``src``."""
    args = ["-v", "match", str(wav), str(grid), "--db", str(db), "-o", str(out)]
    if src is None:
        return [*qpg_command(), *args]
    code = f"import sys; sys.path.insert(0, {str(src)!r}); from qpg_cli.cli import main; main()"
    return [sys.executable, "-c", code, *args]


def run(cmd: list[str], *, env: dict | None = None) -> tuple[float, str]:
    """Wall seconds of a command and its standard error (it must succeed)."""
    wall, _, stderr = run_checked(cmd, what="qpg match", env=env)
    return wall, stderr


def stage_seconds(stderr: str) -> dict[str, float]:
    """The match's own ``seconds: load 0.012, ...`` line (``qpg -v``), or {} (older code)."""
    for line in stderr.splitlines():
        if line.startswith("seconds: "):
            pairs = (item.split() for item in line[len("seconds: ") :].split(", "))
            return {name: float(value) for name, value in pairs}
    return {}


def import_times(cmd: list[str]) -> dict[str, float]:
    """Cumulative import seconds of :data:`PACKAGES` in one run under ``-X importtime``.

    A package's time is the sum over its outermost entries: the lines of the package or its
    submodules whose importer is outside it (a submodule imported on its own, such as
    ``scipy.fft``'s parts through SciPy's lazy loader, is then counted too).
    """
    if cmd[0] != sys.executable:  # the qpg script: run its module instead, under the flag
        cmd = [sys.executable, "-m", "qpg_cli", *cmd[1:]]
    _, stderr = run([cmd[0], "-X", "importtime", *cmd[1:]])
    rows = []  # (depth, name, cumulative seconds), in the order printed: children first
    for line in stderr.splitlines():
        if line.startswith("import time:") and line.count("|") == 2:
            _, cumulative, name = line[len("import time:") :].split("|")
            if cumulative.strip().isdigit():
                depth = (len(name) - len(name.lstrip())) // 2
                rows.append((depth, name.strip(), int(cumulative) / 1e6))

    def member(name: str, package: str) -> bool:
        return name == package or name.startswith(package + ".")

    out: dict[str, float] = {}
    for i, (depth, name, seconds) in enumerate(rows):
        parent = next((r[1] for r in rows[i + 1 :] if r[0] < depth), "")
        for package in PACKAGES:
            if member(name, package) and not member(parent, package):
                out[package] = out.get(package, 0.0) + seconds
    return out


def summary(walls: list[float]) -> str:
    return (
        f"best {min(walls):5.2f} s, median {statistics.median(walls):5.2f} s, "
        f"range {min(walls):.2f}-{max(walls):.2f} s"
    )


MODEL_WORKER = r"""
import json, sys, time
t0 = time.perf_counter()
kind, db, grid, seconds = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
import numpy as np
from qpg_cli.constants import FEATURE_FPS, FRAMES_PER_CODE
from qpg_cli.text import code_contexts
from qpg_cli.transcript import read_transcript
n_codes = -(-round(seconds * FEATURE_FPS) // FRAMES_PER_CODE)
contexts = sorted(set(code_contexts(list(read_transcript(grid).words), n_codes=n_codes)))
t1 = time.perf_counter()
if kind == "embed-numpy":
    from qpg_cli.text import SentenceEmbedder
    model = SentenceEmbedder(); model.embed([""])
    t2 = time.perf_counter(); model.embed(contexts)
elif kind == "embed-torch":
    from sentence_transformers import SentenceTransformer
    from qpg_cli.text import model_path
    model = SentenceTransformer(model_path(), device="cpu"); model.encode([""])
    t2 = time.perf_counter()
    model.encode(contexts, batch_size=32, convert_to_numpy=True, normalize_embeddings=True)
else:
    from qpg_cli.database import open_database
    db = open_database(db)
    codes = np.random.default_rng(0).integers(0, int(db.usage.shape[0]), n_codes)
    if kind == "decode-numpy":
        from qpg_cli.blas import one_blas_thread
        from qpg_cli.decode import load_vqvae
        model = load_vqvae(db)
        t2 = time.perf_counter()
        with one_blas_thread():
            model.decode(codes)
    else:
        import torch
        from qpg_cli.models.vqvae import GestureVQVAE, decode_codes
        from qpg_cli.models.weights import load_module
        torch.set_num_threads(1)
        model = load_module(db.h5["models/vqvae"], GestureVQVAE)
        t2 = time.perf_counter(); decode_codes(model, codes)
t3 = time.perf_counter()
print(json.dumps({"load": t2 - t1, "work": t3 - t2, "total": t3 - t0, "items": len(contexts)}))
"""


def model_rows(db: Path, grid: Path, seconds: float, repeat: int) -> None:
    print(
        f"\nthe models, old (torch) against new (numpy), each in a fresh process, best of {repeat}:"
    )
    print(f"  {'':34} {'import+load':>12} {'work':>8} {'process':>8}")
    best: dict[str, dict] = {}
    for kind in ("embed-numpy", "embed-torch", "decode-numpy", "decode-torch"):
        rows = []
        for _ in range(repeat):
            cmd = [sys.executable, "-c", MODEL_WORKER, kind, str(db), str(grid), str(seconds)]
            rows.append(json_child(cmd, what=f"model timing {kind}"))
        best[kind] = {k: min(r[k] for r in rows) for k in ("load", "work", "total")}
        best[kind]["items"] = rows[0]["items"]
    for what in ("embed", "decode"):
        new, old = best[f"{what}-numpy"], best[f"{what}-torch"]
        label = (
            f"sentence model, {new['items']} contexts"
            if what == "embed"
            else f"VQ-VAE decoder, {round(seconds * 7.5)} codes"
        )
        for name, row in (("numpy", new), ("torch", old)):
            print(
                f"  {label + ' (' + name + ')':34} {row['load']:10.2f} s {row['work']:6.3f} s "
                f"{row['total']:6.2f} s"
            )
        print(f"  {'':34} ratio of the processes, torch / numpy: {old['total'] / new['total']:.1f}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--db", type=Path, help="database to match against [a demo one]")
    parser.add_argument("--repeat", type=int, default=5, help="runs per variant [5]")
    parser.add_argument("--seconds", type=float, default=24.0, help="clip length [24]")
    parser.add_argument("--before-src", type=Path, help="src/ of the code to compare with")
    parser.add_argument("--before-db", type=Path, help="a database that code reads")
    parser.add_argument("--no-models", action="store_true", help="skip part 3")
    args = parser.parse_args()
    if (args.before_src is None) != (args.before_db is None):
        parser.error("--before-src and --before-db go together")
    print(f"{load()}; python {sys.version.split()[0]}; {args.repeat} runs per variant")
    with tempfile.TemporaryDirectory(prefix="qpg-bench-startup-") as work:
        folder = Path(work)
        db = args.db
        if db is None:
            print("building a demo database:")
            db = build_demo_database(folder)
        wav, grid = write_clip(folder / "clip", args.seconds)
        variants = {"now": match_command(None, db, wav, grid, folder / "now.bvh")}
        if args.before_src is not None:
            variants["before"] = match_command(
                args.before_src.resolve(), args.before_db, wav, grid, folder / "before.bvh"
            )
        for cmd in variants.values():  # one unmeasured run each: the page cache holds the files
            run(cmd)
        walls: dict[str, list[float]] = {name: [] for name in variants}
        stages: dict[str, dict[str, float]] = {}
        for _ in range(args.repeat):  # alternately: both variants see the same load
            for name, cmd in variants.items():
                wall, stderr = run(cmd)
                if not walls[name] or wall < min(walls[name]):
                    stages[name] = stage_seconds(stderr)
                walls[name].append(wall)
        print(f"\nqpg match of a {args.seconds:g}-s clip with its TextGrid, a fresh process each:")
        for name, values in walls.items():
            print(f"  {name:>6}: {summary(values)}  ({', '.join(f'{w:.2f}' for w in values)})")
        if "before" in walls:
            ratio = min(walls["before"]) / min(walls["now"])
            print(f"  before / now (best): {ratio:.1f}x")
        for name, seconds in stages.items():
            if seconds:
                parts = ", ".join(f"{k} {v:.3f}" for k, v in seconds.items())
                print(f"  {name} stages of its best run (s): {parts}")
        print("\nimports (cumulative seconds, one run under -X importtime; - : not imported):")
        times = {name: import_times(cmd) for name, cmd in variants.items()}
        print(f"  {'package':>22} " + " ".join(f"{name:>7}" for name in times))
        for package in PACKAGES:
            cells = [t.get(package) for t in times.values()]
            if any(c is not None for c in cells):
                text = " ".join("      -" if c is None else f"{c:7.3f}" for c in cells)
                print(f"  {package:>22} {text}")
        if not args.no_models:
            model_rows(db, grid, args.seconds, args.repeat)
    print(f"\n{load()} at the end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
