#!/usr/bin/env python3
"""The recording benchmark of the README (Recordings and live views): wall time of the paper
example with and without --mcap and --foxglove (no viewer, and examples/python/foxglove_client.py
attached on /metrics), 5 runs of each, interleaved; prints min / median / max per command.
Run from the repository root after `cargo build --release --workspace`, with a Python that has
`websockets` (target/py-venv/bin/python after the tests made it):

  target/py-venv/bin/python tools/bench_recording.py
"""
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
res = {c[0]: [] for c in cfgs}
for i in range(5):
    for label, mode, extra, viewer in cfgs:
        port = f"127.0.0.1:{random.randint(19000, 19999)}"
        args = [port if a == "PORT" else a for a in extra]
        cl = None
        if viewer:
            cl = subprocess.Popen([sys.executable, "examples/python/foxglove_client.py", "--addr", port, "--summary"], stdout=subprocess.DEVNULL)
        s = time.perf_counter()
        subprocess.run(["./target/release/ptbc", mode, "scenarios/paper-example-1.toml", "--out", f"/tmp/ptbc-bench-recording/{mode}", "--force", "--quiet", "--no-plots", *args], check=True, stdout=subprocess.DEVNULL)
        res[label].append(time.perf_counter() - s)
        if cl: cl.wait()
for label, ts in res.items():
    ts.sort()
    print(f"| {label} | {ts[0]:.3f} | {statistics.median(ts):.3f} | {ts[-1]:.3f} |")
