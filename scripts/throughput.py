#!/usr/bin/env python3
"""Service throughput, by hand (not part of the test suite: its figures depend on the machine).

Starts `boneset serve` (development mode, SQLite in a temporary directory), uploads the given
case directories, keeps the job queue full for --seconds, and reports jobs finished per
minute and the latency of `GET /v1/jobs/{id}` (p50, p99, max) measured meanwhile by a few
polling clients. Needs Python 3 and `requests`.

    scripts/throughput.py --bin target/release/boneset --concurrent-jobs 2 --engine-nice 10 \
        --seconds 60 /tmp/cases/n3/case-000*/case

Run it with --engine-nice 0 and 10 to see what the engine threads' lower priority buys.
"""

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time

import requests


def percentile(xs, p):
    if not xs:
        return float("nan")
    xs = sorted(xs)
    k = min(len(xs) - 1, max(0, int(round(p / 100.0 * (len(xs) - 1)))))
    return xs[k]


def upload(base, case_dir):
    manifest = open(os.path.join(case_dir, "case.json"), "rb").read()
    m = json.loads(manifest)
    files = [("manifest", ("case.json", manifest, "application/json"))]
    for f in m["fragments"]:
        name = f["mesh"]
        files.append((name, (name, open(os.path.join(case_dir, name), "rb").read())))
    r = requests.post(base + "/v1/cases", files=files, timeout=120)
    r.raise_for_status()
    return r.json()["id"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bin", default="target/release/boneset")
    ap.add_argument("--concurrent-jobs", type=int, default=1)
    ap.add_argument("--engine-nice", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=60)
    ap.add_argument("--pollers", type=int, default=4)
    ap.add_argument("cases", nargs="+")
    a = ap.parse_args()

    data = tempfile.mkdtemp(prefix="boneset-throughput-")
    proc = subprocess.Popen(
        [a.bin, "serve", "--listen", "127.0.0.1:0", "--data-dir", data,
         "--concurrent-jobs", str(a.concurrent_jobs), "--engine-nice", str(a.engine_nice),
         "--max-queued-per-tenant", "1000"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    base = None
    for line in proc.stdout:
        m = re.search(r"127\.0\.0\.1:(\d+)", line)
        if "listening" in line and m:
            base = "http://127.0.0.1:" + m.group(1)
            break
    if base is None:
        sys.exit("the server did not start")
    threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()
    try:
        cases = [upload(base, c) for c in a.cases]
        s = requests.Session()
        lock = threading.Lock()
        jobs, done, lat = [], {}, []
        stop = threading.Event()
        backlog = a.concurrent_jobs + 2

        def submit(n):
            r = s.post(base + "/v1/jobs", json={"case_id": cases[n % len(cases)]}, timeout=30)
            r.raise_for_status()
            with lock:
                jobs.append(r.json()["id"])

        def poller(me):
            ps = requests.Session()
            n = me
            while not stop.is_set():
                with lock:
                    pending = [j for j in jobs if j not in done]
                if not pending:
                    time.sleep(0.01)
                    continue
                n += 1
                j = pending[n % len(pending)]
                t = time.perf_counter()
                r = ps.get(base + "/v1/jobs/" + j, timeout=30)
                dt = (time.perf_counter() - t) * 1000
                st = r.json().get("status")
                with lock:
                    lat.append(dt)
                    if st in ("succeeded", "failed", "cancelled") and j not in done:
                        done[j] = (time.monotonic(), st)
                time.sleep(0.02)

        for i in range(backlog):
            submit(i)
        threads = [threading.Thread(target=poller, args=(i,)) for i in range(a.pollers)]
        for t in threads:
            t.start()
        t0 = time.monotonic()
        n = backlog
        while time.monotonic() - t0 < a.seconds:
            with lock:
                unfinished = len(jobs) - len(done)
            if unfinished < backlog:
                submit(n)
                n += 1
            time.sleep(0.05)
        stop.set()
        for t in threads:
            t.join()
        wall = time.monotonic() - t0
        finished = [v for v in done.values() if v[0] - t0 <= wall]
        ok = sum(1 for v in finished if v[1] == "succeeded")
        print(json.dumps({
            "concurrent_jobs": a.concurrent_jobs,
            "engine_nice": a.engine_nice,
            "cases": len(cases),
            "seconds": round(wall, 1),
            "jobs_finished": len(finished),
            "jobs_succeeded": ok,
            "jobs_per_minute": round(len(finished) / wall * 60, 1),
            "poll_n": len(lat),
            "poll_p50_ms": round(percentile(lat, 50), 1),
            "poll_p99_ms": round(percentile(lat, 99), 1),
            "poll_max_ms": round(max(lat) if lat else float("nan"), 1),
            "load_average": os.getloadavg()[0],
        }))
    finally:
        proc.terminate()
        proc.wait(timeout=30)


if __name__ == "__main__":
    main()
