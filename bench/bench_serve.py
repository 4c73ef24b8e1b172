"""Load test of `qpg serve` on loopback: throughput, latency against speech length, memory.

Usage: .venv/bin/python bench/bench_serve.py [--db db/demo.h5] [--requests 200] [--clients 8]
       [--quick]

Starts `qpg serve` (a subprocess on a free 127.0.0.1 port) and sends it requests built from a
demo corpus (data/demo if it is there, else a small one written to a temporary folder; without
--db and db/demo.h5 a tiny-preset database is built there too, about 2 minutes):

1. **One client**: `--single` requests of 24 s of speech with a TextGrid, one after the other
   (target: p50 under 1 s).
2. **Load**: `--clients` concurrent clients send `--requests` requests of 10-60 s of speech,
   a third without a transcript, one in ten bad (undecodable audio, an unknown option, a
   transcript in the wrong encoding, speech longer than the server takes). Prints requests per
   second, p50/p95/p99 latency per speech length, good requests that failed (target 0), bad
   requests that did not get a 4xx (target 0), and the server's resident memory after 20 and
   after all requests (target: within 10 %).
3. **Workers**: the same `--throughput` requests against 1 and then 2 workers: requests per
   second of each.

A client that gets 503 waits its Retry-After and sends again (counted apart). Every number
comes with the load average (the machine may be shared).
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import soundfile as sf

ROOT = Path(__file__).resolve().parents[1]
QPG = str(Path(sys.executable).with_name("qpg"))
SR = 16000
BUCKETS = ((10, 20), (20, 30), (30, 45), (45, 61))


@dataclass
class Request:
    """One request of the load: the form to send, the speech length, whether it is bad."""

    files: dict
    data: dict
    seconds: float
    bad: str | None = None


@dataclass
class Outcome:
    request: Request
    status: int
    latency: float
    retries: int


# ----------------------------------------------------------------------------------------------
# inputs


def corpus_takes(work: Path) -> list[Path]:
    """Takes (stems with .wav and .TextGrid) of data/demo, else of a small corpus written now."""
    root = ROOT / "data" / "demo"
    if not (root / ".complete").exists():
        from qpg_cli.demo_corpus import write_demo_corpus

        root = work / "corpus"
        write_demo_corpus(root, speakers=1, takes=10, seconds=60.0, seed=0)
    return sorted(p.with_suffix("") for p in root.glob("*/*.wav"))


def tiny_database(work: Path, takes: list[Path]) -> Path:
    from qpg_cli.build import build_database

    out = work / "tiny.h5"
    print(f"no database given and no db/demo.h5: building a tiny-preset one in {out}", flush=True)
    build_database(takes[0].parents[1], out=out, preset="tiny", seed=0, progress=False)
    return out


def clip(take: Path, start: float, seconds: float, work: Path, name: str) -> tuple[bytes, bytes]:
    """``seconds`` of a take's speech from ``start``, and its words as a start/end/word table."""
    from qpg_cli.transcript import read_transcript

    wav, sr = sf.read(take.with_suffix(".wav"), dtype="int16")
    a = int(start * sr)
    part = wav[a : a + int(seconds * sr)]
    path = work / f"{name}.wav"
    sf.write(path, part, sr, subtype="PCM_16")
    words = read_transcript(take.with_suffix(".TextGrid")).words
    rows = [
        f"{w.start - start:.3f}\t{w.end - start:.3f}\t{w.text}"
        for w in words
        if w.start >= start and w.end <= start + seconds
    ]
    return path.read_bytes(), ("\n".join(rows) + "\n").encode()


def take_seconds(take: Path) -> float:
    return sf.info(str(take.with_suffix(".wav"))).duration


def load_requests(takes: list[Path], n: int, work: Path, rng: np.random.Generator) -> list:
    """``n`` requests of 10-60 s (as long as the takes allow); one in ten is bad."""
    requests = []
    for i in range(n):
        take = takes[int(rng.integers(len(takes)))]
        length = take_seconds(take)
        seconds = float(rng.uniform(10.0, min(60.0, length)))
        start = float(rng.uniform(0.0, length - seconds))
        wav, words = clip(take, start, seconds, work, f"r{i}")
        files = {"speech": (f"r{i}.wav", wav)}
        kind = i % 10
        if kind < 6:
            files["transcript"] = (f"r{i}.tsv", words)
        elif kind < 9:
            pass  # audio only
        requests.append(Request(files=files, data={"seed": str(i % 4)}, seconds=seconds))
        if kind == 9:  # bad, in four ways
            bad = ("undecodable", "option", "encoding", "too-long")[(i // 10) % 4]
            r = requests[-1]
            r.bad = bad
            if bad == "undecodable":
                r.files = {"speech": (f"r{i}.wav", words)}
            elif bad == "option":
                r.data = {"speed": "2"}
            elif bad == "encoding":
                r.files["transcript"] = (f"r{i}.txt", "café au lait".encode("latin-1"))
            else:
                long = np.zeros(int(400 * SR), dtype=np.int16)
                sf.write(work / "long.wav", long, SR, subtype="PCM_16")
                r.files = {"speech": ("long.wav", (work / "long.wav").read_bytes())}
                r.seconds = 400.0
    return requests


# ----------------------------------------------------------------------------------------------
# the server


class Server:
    """``qpg serve`` on a free loopback port, ready when constructed."""

    def __init__(self, db: Path, *, workers: int) -> None:
        t0 = time.perf_counter()
        self.lines: list[str] = []
        self.proc = subprocess.Popen(
            [QPG, "serve", "--db", str(db), "--port", "0", "--workers", str(workers)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        threading.Thread(target=self._read, daemon=True).start()
        self.url = ""
        while True:
            if self.proc.poll() is not None:
                raise SystemExit("qpg serve exited:\n" + "\n".join(self.lines[-20:]))
            found = [re.search(r"on (http://[\d.]+:\d+)/", line) for line in self.lines]
            self.url = next((m.group(1) for m in found if m), "")
            if self.url:
                try:
                    if httpx.get(f"{self.url}/readyz", timeout=5).status_code == 200:
                        break
                except httpx.HTTPError:
                    pass
            if time.perf_counter() - t0 > 600:
                raise SystemExit("qpg serve not ready in 600 s")
            time.sleep(0.1)
        if workers > 1:  # every worker has loaded (each answers /readyz only once it has)
            self._all_ready(workers)
        self.start_seconds = time.perf_counter() - t0

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))

    def _all_ready(self, workers: int) -> None:
        deadline = time.perf_counter() + 600
        while time.perf_counter() < deadline:
            if sum("Application startup complete" in line for line in self.lines) >= workers:
                return
            time.sleep(0.1)

    def rss_mb(self) -> float:
        """Resident memory of the server and its worker processes, MiB."""
        pids = [self.proc.pid]
        children = Path(f"/proc/{self.proc.pid}/task/{self.proc.pid}/children")
        if children.exists():
            pids += [int(p) for p in children.read_text().split()]
        total = 0
        for pid in pids:
            status = Path(f"/proc/{pid}/status")
            if status.exists():
                for line in status.read_text().splitlines():
                    if line.startswith("VmRSS:"):
                        total += int(line.split()[1])
        return total / 1024

    def stop(self) -> int:
        self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout=300)


def send(client: httpx.Client, url: str, request: Request) -> Outcome:
    t0 = time.perf_counter()
    retries = 0
    while True:
        r = client.post(f"{url}/v1/match", files=request.files, data=request.data)
        if r.status_code != 503 or retries >= 20:
            return Outcome(request, r.status_code, time.perf_counter() - t0, retries)
        retries += 1
        time.sleep(float(r.headers.get("retry-after", "1")))


def run_load(server: Server, requests: list[Request], clients: int) -> tuple[list, float, dict]:
    """Send ``requests`` from ``clients`` threads; outcomes, wall seconds, RSS at 20 and at end."""
    rss: dict[str, float] = {}
    done = 0
    lock = threading.Lock()

    def one(request: Request) -> Outcome:
        nonlocal done
        with httpx.Client(timeout=600) as client:
            outcome = send(client, server.url, request)
        with lock:
            done += 1
            if done == 20:
                rss["20"] = server.rss_mb()
        return outcome

    t0 = time.perf_counter()
    with ThreadPoolExecutor(clients) as pool:
        outcomes = list(pool.map(one, requests))
    wall = time.perf_counter() - t0
    rss[str(len(requests))] = server.rss_mb()
    return outcomes, wall, rss


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--db", type=Path, help="database [db/demo.h5, else a tiny one built]")
    parser.add_argument("--requests", type=int, default=200, help="requests of the load")
    parser.add_argument("--clients", type=int, default=8, help="concurrent clients")
    parser.add_argument("--single", type=int, default=10, help="24-s requests of one client")
    parser.add_argument("--throughput", type=int, default=40, help="requests per worker count")
    parser.add_argument("--quick", action="store_true", help="60 requests, 5 single, 16 each")
    args = parser.parse_args()
    if args.quick:
        args.requests, args.single, args.throughput = 60, 5, 16
    rng = np.random.default_rng(16)
    print(
        f"bench_serve: {os.cpu_count()} CPU(s), load average {os.getloadavg()[0]:.2f}; "
        f"{args.requests} requests from {args.clients} clients",
        flush=True,
    )
    with tempfile.TemporaryDirectory(prefix="qpg-bench-serve-") as tmp:
        work = Path(tmp)
        takes = corpus_takes(work)
        db = args.db or (ROOT / "db" / "demo.h5")
        if not db.is_file():
            db = tiny_database(work, takes)
        print(f"database {db}; speech from {takes[0].parents[1]} ({len(takes)} takes)")

        server = Server(db, workers=1)  # the default queue: 8 waiting, 9 held per worker
        print(f"1 worker ready in {server.start_seconds:.1f} s (imports, database, warm-up)")
        try:
            # 1. one client, 24 s of speech with its words
            long_take = max(takes, key=take_seconds)
            wav, words = clip(long_take, 5.0, 24.0, work, "single")
            single = Request(
                files={"speech": ("single.wav", wav), "transcript": ("single.tsv", words)},
                data={},
                seconds=24.0,
            )
            with httpx.Client(timeout=600) as client:
                times = [send(client, server.url, single).latency for _ in range(args.single)]
            print(
                f"\none client, 24 s of speech + transcript, {args.single} requests: "
                f"p50 {pct(times, 50):.2f} s, min {min(times):.2f} s, max {max(times):.2f} s "
                f"(target p50 < 1 s); load average {os.getloadavg()[0]:.2f}"
            )

            # 2. the load
            requests = load_requests(takes, args.requests, work, rng)
            outcomes, wall, rss = run_load(server, requests, args.clients)
        finally:
            code = server.stop()
        good = [o for o in outcomes if o.request.bad is None]
        bad = [o for o in outcomes if o.request.bad is not None]
        failed = [o for o in good if o.status != 200]
        not_4xx = [o for o in bad if not 400 <= o.status < 500]
        speech = sum(o.request.seconds for o in good)
        print(
            f"\nload: {len(outcomes)} requests in {wall:.1f} s = {len(outcomes) / wall:.2f} "
            f"requests/s ({speech / wall:.1f} s of speech per second); "
            f"load average {os.getloadavg()[0]:.2f}"
        )
        print(f"good requests failed: {len(failed)} of {len(good)} (target 0)")
        statuses = sorted({o.status for o in bad})
        print(f"bad requests not answered 4xx: {len(not_4xx)} of {len(bad)} (statuses {statuses})")
        print(f"retries after 503: {sum(o.retries for o in outcomes)}")
        print("\n| speech | requests | p50 | p95 | p99 | p50 per s of speech |")
        print("|---|---:|---:|---:|---:|---:|")
        for lo, hi in BUCKETS:
            lat = [o.latency for o in good if lo <= o.request.seconds < hi]
            per = [o.latency / o.request.seconds for o in good if lo <= o.request.seconds < hi]
            if lat:
                print(
                    f"| {lo}-{min(hi, 60)} s | {len(lat)} | {pct(lat, 50):.2f} s | "
                    f"{pct(lat, 95):.2f} s | {pct(lat, 99):.2f} s | {pct(per, 50):.3f} |"
                )
        lat = [o.latency for o in good]
        print(
            f"| all | {len(lat)} | {pct(lat, 50):.2f} s | {pct(lat, 95):.2f} s | "
            f"{pct(lat, 99):.2f} s | |"
        )
        first, last = rss["20"], rss[str(len(requests))]
        print(
            f"\nresident memory: {first:.0f} MiB after 20 requests, {last:.0f} MiB after "
            f"{len(requests)} ({100 * (last - first) / first:+.1f} %, target within 10 %); "
            f"server exit status {code}"
        )

        # 3. 1 against 2 workers
        subset = [r for r in requests if r.bad is None][: args.throughput]
        print(f"\nworkers: {len(subset)} good requests from {args.clients} clients")
        print("| workers | start | requests/s | s of speech per s | load average |")
        print("|---:|---:|---:|---:|---:|")
        for workers in (1, 2):
            server = Server(db, workers=workers)
            try:
                outcomes, wall, _ = run_load(server, subset, args.clients)
            finally:
                server.stop()
            assert all(o.status == 200 for o in outcomes)
            seconds = sum(r.seconds for r in subset)
            print(
                f"| {workers} | {server.start_seconds:.1f} s | {len(subset) / wall:.2f} | "
                f"{seconds / wall:.1f} | {os.getloadavg()[0]:.2f} |"
            )
    print(f"\nload average at the end {os.getloadavg()[0]:.2f}")
    return 1 if failed or not_4xx else 0


if __name__ == "__main__":
    sys.exit(main())
