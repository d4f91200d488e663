#!/usr/bin/env python3
"""The recording benchmark of the README (Recordings and live views): wall time of the paper
example with and without --mcap and --foxglove (no viewer, and examples/python/foxglove_client.py
attached on /metrics), N runs of each, interleaved; prints min / median / max per command.
Run from the repository root after `cargo build --release --workspace`, with a Python that has
`websockets` (target/py-venv/bin/python after the tests made it):

  target/py-venv/bin/python tools/bench_recording.py [--runs N] [--only mcap]

--runs: runs of each command (default 10); --only mcap: simulate and run with and without --mcap
only (the default-on decision). Besides the wall time it prints the CPU time (user + system of
ptbc and the processes it waited for), min / median / max.
"""
import argparse
import os
import random
import statistics
import subprocess
import sys
import time
cfgs = [("simulate", "simulate", [], False), ("simulate --mcap", "simulate", ["--mcap"], False),
        ("run", "run", [], False), ("run --mcap", "run", ["--mcap"], False),
        ("run --foxglove, no viewer", "run", ["--foxglove", "PORT"], False),
        ("run --foxglove, viewer attached", "run", ["--foxglove", "PORT"], True),
        ("run --mcap --foxglove, viewer", "run", ["--mcap", "--foxglove", "PORT"], True)]
ap = argparse.ArgumentParser()
ap.add_argument("--runs", type=int, default=10)
ap.add_argument("--only", choices=["mcap"])
a = ap.parse_args()
if a.only == "mcap":
    cfgs = [c for c in cfgs if "foxglove" not in c[0]]
res = {c[0]: [] for c in cfgs}
cpu = {c[0]: [] for c in cfgs}
for i in range(a.runs):
    for label, mode, extra, viewer in cfgs:
        port = f"127.0.0.1:{random.randint(19000, 19999)}"
        args = [port if a == "PORT" else a for a in extra]
        cl = None
        if viewer:
            cl = subprocess.Popen([sys.executable, "examples/python/foxglove_client.py", "--addr", port, "--summary"], stdout=subprocess.DEVNULL)
        s = time.perf_counter()
        p = subprocess.Popen(["./target/release/ptbc", mode, "scenarios/paper-example-1.toml", "--out", f"/tmp/ptbc-bench-recording/{mode}", "--force", "--quiet", "--no-plots", *args], stdout=subprocess.DEVNULL)
        _, status, ru = os.wait4(p.pid, 0)
        res[label].append(time.perf_counter() - s)
        p.returncode = os.waitstatus_to_exitcode(status)
        if p.returncode != 0:
            sys.exit(f"{label}: exit {p.returncode}")
        cpu[label].append(ru.ru_utime + ru.ru_stime)
        if cl: cl.wait()
print("| command | wall min s | median | max | CPU min s | median | max |")
print("| --- | --- | --- | --- | --- | --- | --- |")
for label, ts in res.items():
    ts.sort()
    cs = sorted(cpu[label])
    print(f"| {label} | {ts[0]:.3f} | {statistics.median(ts):.3f} | {ts[-1]:.3f} "
          f"| {cs[0]:.3f} | {statistics.median(cs):.3f} | {cs[-1]:.3f} |")
