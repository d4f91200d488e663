#!/usr/bin/env python3
"""Live view of a running ptbc network from Python, through iceoryx2 shared memory.

Subscribes to the coordinator's ``metrics`` stream (one sample per grid point: E_yhat, E_y,
observer error, disturbance-estimate error, largest control input) and to the telemetry stream
of one agent (y, yhat, x, xhat, u, w, what), and prints E(t) while the run goes. Exits when the
sample of the run's final grid point arrives, or when the coordinator is gone (run failed or
interrupted), after deleting every iceoryx2 object it created so that no dead node and no file
is left behind.

Usage (see README.md next to this file):

    ptbc run --out results/live &
    python3 examples/python/live_metrics.py results/live --agent 3

With ``ptbc run --wait-for-readers 1`` the run waits for this reader before its first grid
point and never overwrites a sample it has not read: with ``--every 0`` it prints every row of
metrics.csv (``--exact``: bit for bit).

RUN is the results directory of the run (the coordinator writes DIR/run.json with the run id
as soon as its services exist) or the run id itself (16 hex digits; then the total number of
grid points is unknown and the script ends when the coordinator leaves).

Requires ``iceoryx2==0.10.0`` (``pip install -r tools/requirements.txt``; the tests' environment
target/py-venv has it). Exit codes: 0 the final grid point was received
(given only a run id: the run ended), 1 the run ended before its final grid point (or an
iceoryx2 error), 2 bad arguments or the run did not appear within --timeout, 130 interrupted.
"""

import argparse
import ctypes
import gc
import json
import math
import os
import re
import stat
import sys
import time

try:
    import iceoryx2 as iox2
except ImportError:  # pragma: no cover - message for users without the package
    sys.stderr.write(
        "live_metrics.py: the Python package iceoryx2 is missing; install it with\n"
        "    python3 -m pip install -r tools/requirements.txt   (iceoryx2==0.10.0)\n"
        "or run this script with target/py-venv/bin/python (made by `cargo test`)\n"
    )
    sys.exit(2)


# --------------------------------------------------------------------------------------------
# Wire types. They must match runtime/src/ipc/messages.rs exactly: iceoryx2 compares the type
# name, size and alignment of payload and user header when a port is opened (IncompatibleTypes
# otherwise). All are repr(C), little-endian, natural alignment; ctypes.Structure lays them out
# the same way.


class SeqHeader(ctypes.Structure):
    """User header of `metrics`: `ptbc::SeqHeader`, 8 bytes, alignment 8."""

    _fields_ = [("seq", ctypes.c_uint64)]

    @staticmethod
    def type_name():
        return "ptbc::SeqHeader"


class MetricsSample(ctypes.Structure):
    """Payload of `metrics`: `ptbc::MetricsSample`, 56 bytes, alignment 8 (fixed size)."""

    _fields_ = [
        ("step", ctypes.c_uint64),
        ("t", ctypes.c_double),
        ("e_yhat", ctypes.c_double),
        ("e_y", ctypes.c_double),
        ("observer_error", ctypes.c_double),
        ("disturbance_error", ctypes.c_double),
        ("control_max", ctypes.c_double),
    ]

    @staticmethod
    def type_name():
        return "ptbc::MetricsSample"


class TelemetryHeader(ctypes.Structure):
    """User header of `agent/<i>/telemetry`: `ptbc::TelemetryHeader`, 24 bytes, alignment 8."""

    _fields_ = [
        ("seq", ctypes.c_uint64),
        ("step", ctypes.c_uint64),
        ("agent", ctypes.c_uint32),
        ("status", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name():
        return "ptbc::TelemetryHeader"


# The telemetry payload is a slice of f64: iox2.Slice[ctypes.c_double] gives type name "f64",
# size 8, alignment 8, dynamic (slice) variant - exactly what Rust's `[f64]` registers.
TelemetryPayload = iox2.Slice[ctypes.c_double]

for _t, _size, _align in ((SeqHeader, 8, 8), (MetricsSample, 56, 8), (TelemetryHeader, 24, 8)):
    assert ctypes.sizeof(_t) == _size and ctypes.alignment(_t) == _align, _t

METRICS_SERVICE = "metrics"
COORDINATOR_NODE = "ptbc-coordinator"
RUN_ID = re.compile(r"^[0-9a-f]{16}$")
METRIC_NAMES = ("t", "e_yhat", "e_y", "observer_error", "disturbance_error", "control_max")


def telemetry_service(agent_index):
    return f"agent/{agent_index}/telemetry"


# --------------------------------------------------------------------------------------------
# Finding the run


class RunInfo:
    """What the reader needs to know about the run (from DIR/run.json, or the id alone)."""

    def __init__(self, run_id, grid_points=None, n=None, m=None, agents=None, root=None):
        self.run_id = run_id
        self.prefix = f"ptbc_{run_id}_"
        # The run's iceoryx2 root (a folder per user); run.json has it, else the same rule
        # ptbc uses (runtime/src/ipc/root.rs) gives it.
        self.root = root if root else default_iceoryx2_root()
        self.grid_points = grid_points
        self.n = n
        self.m = m
        self.agents = agents


def read_run_info(target):
    """RunInfo for a run id or a results directory; None while DIR/run.json does not exist."""
    if RUN_ID.match(target):
        return RunInfo(target)
    path = os.path.join(target, "run.json")
    try:
        with open(path, encoding="utf-8") as f:
            info = json.load(f)
        run_id = info["run_id"]
        telemetry = info.get("telemetry", {})
    except (OSError, ValueError, KeyError, AttributeError):
        # Missing (the run has not started yet) or not a run.json of this format. The
        # coordinator writes it atomically (temp file + rename): never half a file.
        return None
    if not RUN_ID.match(str(run_id)):
        return None
    return RunInfo(
        run_id,
        grid_points=info.get("grid_points"),
        n=telemetry.get("n"),
        m=telemetry.get("m"),
        agents=info.get("agents"),
        root=info.get("iceoryx2_root"),
    )


# Longest event-socket name in the root (ptbc_<16 hex>_, a u128 in decimal, .event) and the
# room a Unix socket path has.
LONGEST_SOCKET_NAME = 22 + 39 + 6
SOCKET_PATH_MAX = 107


def default_iceoryx2_root():
    """This user's iceoryx2 root as ptbc chooses it: $XDG_RUNTIME_DIR/iceoryx2/ when that is a
    private folder of this user (and short enough for socket paths), else
    /dev/shm/iceoryx2-<uid>/ when /dev/shm is a tmpfs, else /tmp/iceoryx2-<uid>/."""
    uid = os.geteuid()
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    if xdg and os.path.isabs(xdg):
        try:
            st = os.lstat(xdg)
        except OSError:
            st = None
        root = os.path.join(xdg, "iceoryx2") + "/"
        private = (
            st is not None
            and stat.S_ISDIR(st.st_mode)
            and st.st_uid == uid
            and st.st_mode & 0o077 == 0
        )
        if private and len(os.fsencode(root)) + LONGEST_SOCKET_NAME <= SOCKET_PATH_MAX:
            return root
    if _is_tmpfs("/dev/shm"):
        return f"/dev/shm/iceoryx2-{uid}/"
    return f"/tmp/iceoryx2-{uid}/"


def _is_tmpfs(path):
    """Whether `path` is on a tmpfs: the type of the last-mounted of the mounts holding it
    (the statfs f_type check of ptbc, from /proc/mounts)."""
    kind = None
    try:
        with open("/proc/mounts", encoding="utf-8") as mounts:
            best = -1
            for fields in (line.split() for line in mounts):
                if len(fields) < 3:
                    continue
                point = fields[1].rstrip("/") + "/"
                if (path + "/").startswith(point) and len(point) >= best:
                    best, kind = len(point), fields[2]
    except OSError:
        return False
    return kind == "tmpfs"


def run_config(info):
    """The iceoryx2 config of the run: default values with the run's prefix and root.

    iceoryx2 0.10's Python binding exposes `Config.global_cfg.prefix` and `.root_path` as
    writable properties (upstream example examples/python/domains): the same namespace the Rust
    processes get from `cfg.global.prefix = FileName::new(b"ptbc_<id>_")` and
    `cfg.global.set_root_path(...)`.
    """
    cfg = iox2.config.default()
    cfg.global_cfg.prefix = iox2.FileName.new(info.prefix)
    cfg.global_cfg.root_path = iox2.Path.new(info.root)
    return cfg


def coordinator_alive(cfg):
    """Is a node called ptbc-coordinator alive in this namespace? Lists nodes only; creates
    nothing (so it is safe before our own node exists)."""
    for state in iox2.Node.list(iox2.ServiceType.Ipc, cfg):
        if isinstance(state, iox2.NodeState.Alive):
            details = state._0.details
            if details is not None and details.name.as_str() == COORDINATOR_NODE:
                return True
    return False


def metrics_exists(cfg):
    return iox2.Service.does_exist(
        iox2.ServiceName.new(METRICS_SERVICE),
        cfg,
        iox2.MessagingPattern.PublishSubscribe,
        iox2.ServiceType.Ipc,
    )


def wait_for_run(target, timeout):
    """Waits until the run's coordinator is alive and its metrics service exists.

    Our own node is only created after that: creating a node in the namespace of a run that is
    already over would leave that namespace's iceoryx2 management segment behind. A stale
    run.json (an earlier run in the same directory) names a run without a live coordinator, so
    the loop keeps re-reading the file until the new run has written it.
    """
    deadline = time.monotonic() + timeout
    while True:
        info = read_run_info(target)
        if info is not None:
            cfg = run_config(info)
            if metrics_exists(cfg) and coordinator_alive(cfg):
                return info, cfg
        if time.monotonic() > deadline:
            what = "run.json" if info is None else f"run {info.run_id}"
            raise TimeoutError(f"{target}: no live ptbc run ({what}) within {timeout:g} s")
        time.sleep(0.01)


# --------------------------------------------------------------------------------------------
# Reading


def copy_struct(ctype, address):
    """Copies a struct out of shared memory, so nothing refers to the sample afterwards."""
    value = ctype()
    ctypes.memmove(ctypes.addressof(value), address, ctypes.sizeof(ctype))
    return value


def fmt(v):
    """Short text for humans (the `last` line uses repr: the exact double)."""
    return f"{v:.6g}" if math.isfinite(v) else str(v)


def norm(a):
    return math.sqrt(sum(x * x for x in a))


class Telemetry:
    """Latest record of one agent: y (m), yhat (m), x, xhat, u, w, what (n each)."""

    def __init__(self, header, values, n, m):
        self.step = header.step
        self.agent = header.agent
        self.values = values
        self.n, self.m = n, m

    def part(self, k):
        n, m = self.n, self.m
        if k < 2:
            return self.values[k * m : (k + 1) * m]
        o = 2 * m + (k - 2) * n
        return self.values[o : o + n]

    def describe(self):
        if self.n is None or self.m is None:
            return f"agent {self.agent + 1} step={self.step} ({len(self.values)} values)"
        y, yhat, _, _, u, w, what = (self.part(k) for k in range(7))
        err_y = norm([a - b for a, b in zip(y, yhat)])
        err_w = norm([a - b for a, b in zip(w, what)])
        yh = ",".join(fmt(v) for v in yhat)
        return (
            f"agent {self.agent + 1} step={self.step} yhat=[{yh}] |y-yhat|={fmt(err_y)} "
            f"|w-what|={fmt(err_w)} |u|={fmt(norm(u))}"
        )


class LiveReader:
    def __init__(self, info, cfg, agent):
        self.info = info
        self.node = (
            iox2.NodeBuilder.new()
            .name(iox2.NodeName.new(f"py-live-metrics-{os.getpid()}"))
            .config(cfg)
            .create(iox2.ServiceType.Ipc)
        )
        self.cfg = cfg
        # `open()` without limits: only the type is checked against the Rust creator (limits an
        # opener does not set are not verified). The run reserves one spare subscriber and node
        # slot per service for outside tools like this one.
        self.metrics_service = (
            self.node.service_builder(iox2.ServiceName.new(METRICS_SERVICE))
            .publish_subscribe(MetricsSample)
            .user_header(SeqHeader)
            .open()
        )
        self.metrics = self.metrics_service.subscriber_builder().create()
        self.telemetry_service = None
        self.telemetry = None
        if agent > 0:
            try:
                self.telemetry_service = (
                    self.node.service_builder(iox2.ServiceName.new(telemetry_service(agent - 1)))
                    .publish_subscribe(TelemetryPayload)
                    .user_header(TelemetryHeader)
                    .open()
                )
                self.telemetry = self.telemetry_service.subscriber_builder().create()
            except (iox2.PublishSubscribeOpenError, iox2.SubscriberCreateError) as e:
                # Each telemetry stream has one reader slot for outside tools; another reader
                # of the same agent holds it. The metrics stream has room for two.
                self.telemetry_service = None
                print(
                    f"live_metrics.py: agent {agent}'s telemetry: {type(e).__name__}: {e} "
                    "(its one reader slot for outside tools is taken?); showing metrics only",
                    file=sys.stderr,
                )
        self.received = 0
        self.lost = 0
        self.first_seq = None
        self.next_seq = None
        self.telemetry_received = 0
        self.latest_telemetry = None
        self.last = None  # (seq, MetricsSample) of the newest sample received

    def next_metrics(self):
        """(seq, MetricsSample) of the next pending sample, or None."""
        sample = self.metrics.receive()
        if sample is None:
            return None
        header = copy_struct(SeqHeader, sample.user_header_ptr)
        value = copy_struct(MetricsSample, sample.payload_ptr)
        sample.delete()
        del sample
        seq = header.seq
        # Unless started with --wait-for-readers, the run does not wait for outside readers:
        # the first number seen is the start, and a slow reader loses samples (counted).
        if self.first_seq is None:
            self.first_seq = seq
        elif seq != self.next_seq:
            self.lost += max(0, seq - self.next_seq)
        self.next_seq = seq + 1
        self.received += 1
        self.last = (seq, value)
        return seq, value

    def drain_telemetry(self):
        """Keeps only the newest pending telemetry record of the agent."""
        if self.telemetry is None:
            return
        while True:
            sample = self.telemetry.receive()
            if sample is None:
                return
            header = copy_struct(TelemetryHeader, sample.user_header_ptr)
            # iceoryx2 0.10.0: Slice.len() / payload().number_of_elements count *bytes*
            # (upstream issue #1533); the header's number_of_elements is the element count.
            count = sample.header.number_of_elements
            values = list((ctypes.c_double * count).from_address(sample.payload_ptr))
            sample.delete()
            del sample
            self.telemetry_received += 1
            self.latest_telemetry = Telemetry(header, values, self.info.n, self.info.m)

    def publisher_gone(self):
        return self.metrics_service.dynamic_config.number_of_publishers == 0

    def close(self):
        """Deletes ports, services and the node in that order, then collects: iceoryx2's
        Python objects release their shared memory only when they are destroyed, and a node
        still referenced at interpreter exit is left behind as a dead node."""
        for port in (self.telemetry, self.metrics):
            if port is not None:
                port.delete()
        self.telemetry = None
        self.metrics = None
        self.telemetry_service = None
        self.metrics_service = None
        self.node = None
        gc.collect()


def metrics_line(seq, m, telemetry, exact=False):
    f = repr if exact else fmt
    line = (
        f"seq={seq} step={m.step} t={m.t!r} E_y={f(m.e_y)} E_yhat={f(m.e_yhat)} "
        f"obs_err={f(m.observer_error)} dist_err={f(m.disturbance_error)} "
        f"u_max={f(m.control_max)}"
    )
    if telemetry is not None:
        line += " | " + telemetry.describe()
    return line


def follow(reader, every, out, exact=False):
    """Prints the stream until the run ends; returns True when the final point was seen."""
    info = reader.info
    final_step = info.grid_points - 1 if info.grid_points else None
    last_print = -math.inf
    last_liveness = time.monotonic()
    idle_wait = iox2.Duration.from_millis(1)
    while True:
        got = reader.next_metrics()
        if got is None:
            reader.drain_telemetry()
            now = time.monotonic()
            if reader.publisher_gone():
                # Nothing pending and the coordinator closed its publisher: the run is over.
                return False
            if now - last_liveness > 0.5:
                # A coordinator killed with SIGKILL leaves its publisher registered.
                last_liveness = now
                if not coordinator_alive(reader.cfg):
                    return False
            # Sleeps 1 ms; raises NodeWaitFailure on SIGINT/SIGTERM.
            reader.node.wait(idle_wait)
            continue
        seq, m = got
        final = final_step is not None and m.step >= final_step
        now = time.monotonic()
        if final or reader.received == 1 or now - last_print >= every:
            reader.drain_telemetry()
            print(metrics_line(seq, m, reader.latest_telemetry, exact), file=out, flush=True)
            last_print = now
        if final:
            return True


def main(argv=None):
    parser = argparse.ArgumentParser(
        description="Print E(t) of a running ptbc network (iceoryx2 shared memory).",
        epilog="Example:\n  ptbc run --out results/live &\n"
        "  python3 examples/python/live_metrics.py results/live --agent 3",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("run", help="results directory of the run (DIR/run.json) or its run id")
    parser.add_argument(
        "--agent",
        type=int,
        default=1,
        help="agent (1-based, as in the result files) whose telemetry is shown; 0: none",
    )
    parser.add_argument(
        "--every",
        type=float,
        default=0.1,
        metavar="SECONDS",
        help="at most one line per SECONDS (default 0.1); 0 prints every sample received",
    )
    parser.add_argument(
        "--exact",
        action="store_true",
        help="print the values as exact doubles (repr: shortest text that reads back bit for "
        "bit, as in metrics.csv) instead of 6 digits",
    )
    parser.add_argument(
        "--timeout",
        type=float,
        default=60.0,
        metavar="SECONDS",
        help="how long to wait for the run to appear (default 60)",
    )
    args = parser.parse_args(argv)
    if args.agent < 0:
        parser.error("--agent must be >= 0")

    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    print(f"# waiting for the run {args.run}", flush=True)
    try:
        info, cfg = wait_for_run(args.run, args.timeout)
    except TimeoutError as e:
        print(f"live_metrics.py: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    if info.agents is not None and args.agent > info.agents:
        print(f"live_metrics.py: --agent {args.agent}: the run has {info.agents} agents",
              file=sys.stderr)
        return 2

    print(
        f"# run {info.run_id}: "
        + (f"{info.agents} agents, " if info.agents else "")
        + (f"{info.grid_points} grid points" if info.grid_points else "grid points unknown")
        + (f"; telemetry of agent {args.agent}" if args.agent else ""),
        flush=True,
    )
    reader = None
    outcome = "run ended before its final grid point"
    code = 1
    try:
        reader = LiveReader(info, cfg, args.agent)
        if follow(reader, max(args.every, 0.0), sys.stdout, args.exact):
            outcome, code = "final grid point reached", 0
        elif info.grid_points is None:
            # Given only the run id, the reader cannot tell a finished run from a failed one.
            outcome, code = "run ended (see its summary.json for how)", 0
    except (KeyboardInterrupt, iox2.NodeWaitFailure):
        outcome, code = "interrupted", 130
    except Exception as e:  # iceoryx2 errors: wrong types, missing services, limits
        print(f"live_metrics.py: {type(e).__name__}: {e}", file=sys.stderr)
        outcome, code = "failed", 1
    finally:
        stats = None
        if reader is not None:
            stats = (reader.last, reader.received, reader.lost, reader.first_seq,
                     reader.telemetry_received)
            reader.close()
            reader = None
        # Also collects a LiveReader whose construction failed half-way (its node).
        gc.collect()
    if stats is None:
        return code
    last, received, lost, first, telemetry = stats
    if last is not None:
        seq, m = last
        # Exact doubles: repr is the shortest text that reads back bit for bit (the same
        # rule metrics.csv is written with).
        values = " ".join(f"{k}={getattr(m, k)!r}" for k in METRIC_NAMES)
        print(f"last seq={seq} step={m.step} {values}", flush=True)
    print(
        f"# {outcome}; received {received} metrics samples (first seq {first}, {lost} lost)"
        f", {telemetry} telemetry samples",
        flush=True,
    )
    return code


if __name__ == "__main__":
    sys.exit(main())
