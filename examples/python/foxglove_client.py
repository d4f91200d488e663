#!/usr/bin/env python3
"""A minimal Foxglove WebSocket viewer of a live `ptbc run --foxglove [ADDR]`: connects with the
subprotocol foxglove.websocket.v1 (retrying until the server is up), reads serverInfo and the
advertised channels, subscribes to TOPIC (default /metrics) and prints each message's log time
and payload as it comes, or with --summary one line of JSON at the end (the server closes the
connection when the run ends): how many messages, the wall times of the first and the last, and
the last payload.

  foxglove_client.py [--addr 127.0.0.1:8765] [--topic /metrics] [--summary] [--timeout S]
"""

import argparse
import asyncio
import json
import struct
import sys
import time

import websockets

SUBPROTOCOL = "foxglove.websocket.v1"


async def connect(url, timeout):
    deadline = time.monotonic() + timeout
    while True:
        try:
            return await websockets.connect(url, subprotocols=[SUBPROTOCOL], max_size=None)
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.05)


async def watch(a):
    ws = await connect(f"ws://{a.addr}", a.timeout)
    if ws.subprotocol != SUBPROTOCOL:
        sys.exit(f"foxglove_client.py: server chose subprotocol {ws.subprotocol!r}")
    channels, sub_id, got = {}, 7, []
    async with ws:
        async for frame in ws:
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "serverInfo" and not a.summary:
                    print(f"server: {msg['name']}", file=sys.stderr)
                if msg["op"] == "advertise":
                    for ch in msg["channels"]:
                        channels[ch["topic"]] = ch
                    if a.topic not in channels:
                        sys.exit(f"foxglove_client.py: no channel {a.topic}; have {sorted(channels)}")
                    json.loads(channels[a.topic]["schema"])  # a JSON Schema
                    sub = {"id": sub_id, "channelId": channels[a.topic]["id"]}
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": [sub]}))
                continue
            op, sid, log_time = struct.unpack_from("<BIQ", frame)
            if op != 0x01 or sid != sub_id:
                sys.exit(f"foxglove_client.py: frame op {op}, subscription {sid}")
            payload = bytes(frame[13:]).decode()
            got.append((time.time(), log_time, payload))
            if not a.summary:
                print(log_time, payload, flush=True)
    if a.summary:
        print(json.dumps({
            "channels": sorted(channels),
            "messages": len(got),
            "first_unix_s": got[0][0] if got else None,
            "last_unix_s": got[-1][0] if got else None,
            "last": got[-1][2] if got else None,
            "last_log_time": got[-1][1] if got else None,
        }))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--addr", default="127.0.0.1:8765")
    ap.add_argument("--topic", default="/metrics")
    ap.add_argument("--summary", action="store_true")
    ap.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for the server")
    asyncio.run(watch(ap.parse_args()))


if __name__ == "__main__":
    main()
