#!/usr/bin/env python3
"""Independent reference solution of a ptbc scenario with SciPy, written from the spec alone
(docs/model.md).

It shares no code with ptbc: the right-hand side, the gains, the time transformation and the
metrics are re-implemented here with NumPy, and integrated by SciPy's DOP853 (an 8th-order
Dormand–Prince method with error control) at tight tolerances, or with `--tight` by Radau (implicit,
5th order) at rtol 1e-13, which holds its error control where DOP853's does not. Each output time
is an end point of an integration, never an interpolated one. Before T it integrates in
τ = ln(T / (T + t0 − t)), where (T + t0 − t)·c(t) stays bounded, up to τ_max; then it restarts
at t0 + T with μ = 1, exactly as docs/model.md §8 prescribes.

With networked links or switching edges (docs/model.md §10–§11: a `[links]` section with a
sample period or an `active` interval) it integrates piecewise: it lists the sampling, arrival
and switch instants by the rules of §10.3, restarts DOP853 at every one of them, and holds the
sampled neighbour values and the edge weights constant in between; loss decisions use the hash
of §10.4. Heterogeneous agents (`[[dynamics.agents]]`, §11.2) get their own f either way.

Input: a ptbc results directory (its scenario.toml has every initial value written out).
Output (stdout, JSON): the metrics of docs/model.md §7 at the requested times.

    python3 tools/reference.py results/paper-example-1 --times 1 2 2.9 2.99 2.999 T- 3.5 5 10

With `--fixture FILE` it also writes FILE: the same values with the command, this tool's
version and SHA-256, and the digest of the scenario (`scenario_digest`), for tests that hold a
run to a reference without paying for it on every run (tests/tests/reference.rs).
"""

import argparse
import hashlib
import json
import math
import re
import sys
import tomllib

import numpy as np
from scipy.integrate import solve_ivp

FUNCS = {
    "sin": np.sin, "cos": np.cos, "tan": np.tan, "exp": np.exp, "ln": np.log, "log": np.log,
    "sqrt": np.sqrt, "abs": np.abs, "tanh": np.tanh, "sinh": np.sinh, "cosh": np.cosh,
    "asin": np.arcsin, "acos": np.arccos, "atan": np.arctan, "PI": math.pi, "E": math.e,
}


def compile_f(exprs):
    """Each expression in x1..xn becomes a NumPy function of an (N, n) array."""
    code = []
    for e in exprs:
        py = re.sub(r"\bx(\d+)\b", lambda m: f"X[:, {int(m.group(1)) - 1}]", e).replace("^", "**")
        code.append(compile(py, "<f>", "eval"))

    def f(X):
        env = dict(FUNCS, X=X)
        return np.stack([np.broadcast_to(eval(c, {"__builtins__": {}}, env), X.shape[:1]) for c in code], axis=1)

    return f


class Problem:
    def __init__(self, scenario):
        s = scenario
        net = s["network"]
        self.N = net["agents"]
        self.f = compile_f(s["dynamics"]["f"])
        # Agents with their own f (docs/model.md §11.2), by 0-based index.
        self.f_own = {}
        for a in s["dynamics"].get("agents", []):
            if len(a["f"]) != len(s["dynamics"]["f"]):
                raise SystemExit(f"reference.py: dynamics.agents id {a['id']}: f needs "
                                 f"{len(s['dynamics']['f'])} entries")
            self.f_own[a["id"] - 1] = compile_f(a["f"])
        self.C = np.array(s["dynamics"]["C"], dtype=float)
        self.Q = np.array(s["exosystem"]["Q"], dtype=float)
        self.K = np.array(s["exosystem"]["K"], dtype=float)
        self.m, self.n = self.C.shape
        self.l = self.Q.shape[0]
        p = s["protocol"]
        self.kind = p.get("kind", "prescribed")
        if p.get("after_T", "hold_k1") != "hold_k1":
            raise SystemExit(f"reference.py: protocol.after_T = {p['after_T']!r} is not "
                             "implemented here (only \"hold_k1\", docs/model.md §3)")
        self.T, self.t0, self.h = p["T"], p.get("t0", 0.0), p["h"]
        self.k1, self.k2, self.alpha = p["k1"], p["k2"], p["alpha"]
        A = np.zeros((self.N, self.N))
        edges = net["edges"]
        for e in edges:
            i, j = e["between"][0] - 1, e["between"][1] - 1
            A[i, j] = A[j, i] = e.get("weight", 1.0)
        self.A = A
        sgn = np.ones(self.N)
        if "groups" in net:
            for i in net["groups"][1]:
                sgn[i - 1] = -1.0
        else:
            # 2-colouring from the edge signs (BFS from agent 1).
            sgn[:] = 0
            sgn[0] = 1
            adj = {i: [] for i in range(self.N)}
            for e in edges:
                i, j = e["between"][0] - 1, e["between"][1] - 1
                adj[i].append((j, e.get("sign", 1)))
                adj[j].append((i, e.get("sign", 1)))
            queue = [0]
            while queue:
                v = queue.pop(0)
                for w, sg in adj[v]:
                    if sgn[w] == 0:
                        sgn[w] = sgn[v] * sg
                        queue.append(w)
        self.s = sgn
        self.Sij = np.outer(sgn, sgn)  # s_ij
        L = np.diag(A.sum(axis=1)) - A
        ev = np.linalg.eigvalsh(L)
        lmax_L = ev[-1]
        cct = np.linalg.eigvalsh(self.C @ self.C.T)
        ctc = np.linalg.eigvalsh(self.C.T @ self.C)
        kkt = np.linalg.eigvalsh(self.K @ self.K.T)
        self.g0 = (cct[0] + lmax_L**2 * ctc[-1]) / (2 * kkt[0])
        init = {a["id"] - 1: a for a in s["initial"]["agents"]}
        dist = {a["id"] - 1: a for a in s.get("disturbance", {}).get("agents", [])}
        self.x0 = np.array([init[i]["x0"] for i in range(self.N)])
        self.xh0 = np.array([init[i].get("xhat0", [0.0] * self.n) for i in range(self.N)])
        self.d0 = np.array([init[i]["d0"] for i in range(self.N)])
        self.dh0 = np.array([init[i].get("dhat0", [0.0] * self.l) for i in range(self.N)])
        enabled = s.get("disturbance", {}).get("enabled", True)
        self.onset = []
        for i in range(self.N):
            a = dist.get(i)
            if a is None:
                self.onset.append(self.t0 if enabled else None)
            elif a.get("sigma", True):
                self.onset.append(a.get("onset", self.t0))
            else:
                self.onset.append(None)
        if any(o is not None and o > self.t0 for o in self.onset):
            raise SystemExit("reference.py: onsets after t0 are not supported here")
        self.sigma = np.array([1.0 if o is not None else 0.0 for o in self.onset])
        self.t_end = s.get("solver", {}).get("t_end", 10.0)
        self.tau_max = s.get("solver", {}).get("tau_max", 25.0)
        self.links = Links.of(s, self)

    def F(self, X):
        """f_i(x_i) for every row; the common f unless the agent has its own."""
        out = self.f(X)
        if self.f_own:
            out = out.copy()
            for i, fi in self.f_own.items():
                out[i] = fi(X[i:i + 1])[0]
        return out

    def unpack(self, z):
        N, n, l = self.N, self.n, self.l
        z = z.reshape(N, 2 * n + 2 * l)
        return z[:, :n], z[:, n:2 * n], z[:, 2 * n:2 * n + l], z[:, 2 * n + l:]

    def signals(self, z, c, net=None):
        x, xh, d, dh = self.unpack(z)
        sig = self.sigma[:, None]
        w = sig * (d @ self.K.T)
        wh = sig * (dh @ self.K.T)
        # Σ_j a_ij (x̂_i − s_ij x̂_j)
        if net is None:
            cons = self.A.sum(axis=1)[:, None] * xh - (self.A * self.Sij) @ xh
        else:
            # Σ_j a_ij(t) (x̂_i − s_ij v_ij): v_ij = x̂_j from continuous senders, the held value
            # from sampled ones (constant over the piece, so folded into net.held_term).
            cons = net.degree[:, None] * xh - net.live @ xh - net.held_term
        u = -self.alpha * c * cons - wh
        y = x @ self.C.T
        yh = xh @ self.C.T
        return x, xh, d, dh, w, wh, u, y, yh

    def rhs_t(self, z, c, g, net=None):
        x, xh, d, dh, w, wh, u, y, yh = self.signals(z, c, net)
        sig = self.sigma[:, None]
        dx = self.F(x) + u + w
        dxh = u + self.F(xh) + wh + c * ((y - yh) @ self.C)
        dd = sig * (d @ self.Q.T)
        ddh = sig * (dh @ self.Q.T + g * ((w - wh) @ self.K))
        return np.concatenate([dx, dxh, dd, ddh], axis=1).ravel()

    def metrics(self, z, c, net=None):
        x, xh, d, dh, w, wh, u, y, yh = self.signals(z, c, net)
        s1j = self.s[0] * self.s
        e_yhat = np.linalg.norm(yh[0] - s1j[1:, None] * yh[1:], axis=1).sum()
        e_y = np.linalg.norm(y[0] - s1j[1:, None] * y[1:], axis=1).sum()
        return {
            "E_yhat": float(e_yhat),
            "E_y": float(e_y),
            "observer_error": float(np.linalg.norm(y - yh, axis=1).max()),
            "disturbance_error": float(np.linalg.norm(w - wh, axis=1).max()),
            "control_max": float(np.linalg.norm(u, axis=1).max()),
        }


def solve(p, times, rtol, atol, method="DOP853"):
    z0 = np.concatenate([p.x0, p.xh0, p.d0, p.dh0], axis=1).ravel()
    T, t0 = p.T, p.t0
    out = {}
    if p.kind == "asymptotic":
        def f(t, z):
            return p.rhs_t(z, 1.0, p.g0)
        # Without the singular gain "T−" is simply t0 + T.
        as_float = [t0 + T if t == "T-" else t for t in times]
        ts = sorted(set(as_float))
        at = {t: p.metrics(z, 1.0) for t, z in march(f, t0, ts, z0, rtol, atol, method)}
        return {
            ("T-" if t == "T-" else repr(t)): at[min(at, key=lambda k: abs(k - v))]
            for t, v in zip(times, as_float)
        }

    def c_of_r(r):  # r = T + t0 − t
        return p.k1 + p.k2 * p.h / r

    # Before T, in τ: dz/dτ = r·F(t, z), r = T·e^{−τ}.
    def f_tau(tau, z):
        r = T * math.exp(-tau)
        c = c_of_r(r)
        return r * p.rhs_t(z, c, p.g0 * c)

    pre = [t for t in times if t != "T-" and t < t0 + T]
    taus = sorted(math.log(T / (T + t0 - t)) for t in pre if t > t0)
    taus.append(p.tau_max)
    zT = z0
    for tau, z in march(f_tau, 0.0, taus, z0, rtol, atol, method):
        r = T * math.exp(-tau)
        key = "T-" if tau == p.tau_max else t0 + T - r
        out[key] = p.metrics(z, c_of_r(r))
        zT = z
    post = sorted(t for t in times if t != "T-" and t >= t0 + T)
    if post:
        def f_post(t, z):
            return p.rhs_t(z, p.k1, p.g0 * p.k1)
        for t, z in march(f_post, t0 + T, post, zT, rtol, atol, method):
            out[t] = p.metrics(z, p.k1)
    # Map the grid's floating-point checkpoint times back onto the requested ones.
    result = {}
    for t in times:
        if t == "T-":
            result["T-"] = out["T-"]
        else:
            key = min((k for k in out if k != "T-"), key=lambda k: abs(k - t))
            result[repr(t)] = out[key]
    return result


def march(f, start, points, z, rtol, atol, method):
    """(point, state) at each of the sorted `points`, integrating up to each one exactly and
    restarting there: the dense-output interpolant between steps is not held to the tolerance,
    and at rtol 1e-13 its error showed (1e-6 relative in E_yhat at t = 2.999)."""
    a = start
    for b in points:
        if b > a:
            sol = solve_ivp(f, (a, b), z, method=method, rtol=rtol, atol=atol)
            if not sol.success:
                raise SystemExit(f"reference.py: integration failed on [{a}, {b}]: {sol.message}")
            z = sol.y[:, -1]
            a = b
        yield b, z


MASK = (1 << 64) - 1
GAMMA = 0x9E3779B97F4A7C15


def mix(z):
    """SplitMix64's output function (docs/model.md §10.4)."""
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK
    return z ^ (z >> 31)


def loss_u(seed, i, j, k):
    """The uniform number of the loss decision for sample k on link j → i (1-based ids)."""
    h = mix((seed + GAMMA) & MASK)
    for v in (i, j, k):
        h = mix(((h ^ v) + GAMMA) & MASK)
    return (h >> 11) * 2.0**-53


class Links:
    """The link settings of docs/model.md §10.1 resolved per directed link, and the instants."""

    @staticmethod
    def of(s, p):
        """None when the scenario has no sampled sender and no switching edge."""
        sec = s.get("links")
        if sec is None:
            return None
        links = Links(s, sec, p)
        if not any(ts > 0 for ts in links.ts) and not links.active:
            return None
        return links

    def __init__(self, s, sec, p):
        N = p.N
        self.seed = int(sec.get("seed", s.get("initial", {}).get("seed", 1)))
        self.ts = [float(sec.get("sample_period", 0.0))] * N
        for a in sec.get("agents", []):
            self.ts[a["id"] - 1] = float(a["sample_period"])
        edges = [(e["between"][0] - 1, e["between"][1] - 1) for e in s["network"]["edges"]]
        index = {frozenset(e): k for k, e in enumerate(edges)}
        both, one, self.active = {}, {}, {}
        for e in sec.get("edges", []):
            if "between" in e:
                pair = frozenset(v - 1 for v in e["between"])
                if pair not in index:
                    raise SystemExit(f"reference.py: links.edges between {e['between']}: no such edge")
                both[index[pair]] = e
                if "active" in e:
                    self.active[index[pair]] = [(float(a), float(b)) for a, b in e["active"]]
            else:
                if frozenset((e["from"] - 1, e["to"] - 1)) not in index:
                    raise SystemExit(f"reference.py: links.edges from {e['from']} to {e['to']}: no such edge")
                one[(e["to"] - 1, e["from"] - 1)] = e
        # (receiver i, sender j) -> (delay, loss); precedence from/to > between > default.
        self.link = {}
        for k, (a, b) in enumerate(edges):
            for i, j in ((b, a), (a, b)):
                vals = []
                for key in ("delay", "loss"):
                    v = float(sec.get(key, 0.0))
                    if key in both.get(k, {}):
                        v = float(both[k][key])
                    if key in one.get((i, j), {}):
                        v = float(one[(i, j)][key])
                    vals.append(v)
                if self.ts[j] == 0 and (vals[0] > 0 or vals[1] > 0):
                    raise SystemExit(f"reference.py: link {j + 1} -> {i + 1}: delay/loss need a sample period")
                self.link[(i, j)] = tuple(vals)
        self.edges = edges
        self.t0, self.t_end = p.t0, p.t_end
        self.skip = None
        if p.kind == "prescribed":
            t_minus = p.t0 + p.T * (1.0 - math.exp(-p.tau_max))
            if p.t_end >= t_minus:
                self.skip = (t_minus, p.t0 + p.T)

    def eff(self, t):
        """An instant inside the skipped interval (T−, t0 + T) takes effect at t0 + T."""
        if self.skip is not None and self.skip[0] < t < self.skip[1]:
            return self.skip[1]
        return t

    def events(self):
        """{instant: [("sample", j, k) ..., ("arrive", i, j, k) ...]} within [t0, t_end]."""
        ev = {}
        for j, ts in enumerate(self.ts):
            if ts <= 0:
                continue
            k = 0
            while True:
                t = self.eff(self.t0 + k * ts)
                if t > self.t_end:
                    break
                ev.setdefault(t, []).append(("sample", j, k))
                k += 1
        for (i, j), (d, loss) in self.link.items():
            ts = self.ts[j]
            if ts <= 0:
                continue
            k = 0
            while True:
                a = self.eff((self.t0 + k * ts) + d)
                if a > self.t_end:
                    break
                if not loss_u(self.seed, i + 1, j + 1, k) < loss:
                    ev.setdefault(a, []).append(("arrive", i, j, k))
                k += 1
        for intervals in self.active.values():
            for bound in (x for iv in intervals for x in iv):
                t = self.eff(bound)
                if self.t0 <= t <= self.t_end:
                    ev.setdefault(t, [])
        return ev

    def weights(self, A, t):
        """a_ij(t): the weight while one of the edge's intervals [a, b) contains t."""
        W = A.copy()
        for k, intervals in self.active.items():
            if not any(self.eff(a) <= t < self.eff(b) for a, b in intervals):
                a, b = self.edges[k]
                W[a, b] = W[b, a] = 0.0
        return W


class Piece:
    """What is constant between two instants: weights and held values."""

    def __init__(self, p, W, held):
        sampled = np.array([ts > 0 for ts in p.links.ts])
        WS = W * p.Sij
        self.degree = W.sum(axis=1)
        self.live = np.where(sampled[None, :], 0.0, WS)
        # Σ_{j sampled} a_ij s_ij x̄_ij
        self.held_term = np.einsum("ij,ijk->ik", np.where(sampled[None, :], WS, 0.0), held)


def solve_links(p, times, rtol, atol, method="DOP853"):
    """Piecewise integration between the instants of docs/model.md §10.3."""
    L = p.links
    T, t0 = p.T, p.t0
    t_star = t0 + T
    prescribed = p.kind != "asymptotic"
    ev = L.events()
    outputs = {}
    for t in times:
        if t == "T-":
            outputs["T-"] = L.skip[0] if (prescribed and L.skip) else t_star
        else:
            outputs[repr(t)] = t
    grid = set(ev) | {t0} | set(outputs.values())
    if L.skip:
        grid |= set(L.skip)
    grid = sorted(t for t in grid if t0 <= t <= p.t_end)

    def c_at(t):
        if not prescribed:
            return 1.0
        if t >= t_star:
            return p.k1
        r = p.T * math.exp(-p.tau_max) if (L.skip and t == L.skip[0]) else t_star - t
        return p.k1 + p.k2 * p.h / r

    z = np.concatenate([p.x0, p.xh0, p.d0, p.dh0], axis=1).ravel()
    held = np.broadcast_to(p.xh0[None, :, :], (p.N, p.N, p.n)).copy()  # held[i, j] = x̄_ij
    taken = {}
    at = {}
    for step, t in enumerate(grid):
        acts = ev.get(t, [])
        xh = p.unpack(z)[1]
        for a in acts:
            if a[0] == "sample":
                taken[(a[1], a[2])] = xh[a[1]].copy()
        for a in sorted((a for a in acts if a[0] == "arrive"), key=lambda a: a[3]):
            _, i, j, k = a
            held[i, j] = taken[(j, k)]
        net = Piece(p, L.weights(p.A, t), held)
        at[t] = p.metrics(z, c_at(t), net)
        if step + 1 == len(grid):
            break
        tb = grid[step + 1]
        if L.skip and t == L.skip[0]:
            continue  # T− to t0 + T: the state is carried over (§8)
        z = integrate_piece(p, net, z, t, tb, prescribed, rtol, atol, method)
    return {key: at[t] for key, t in outputs.items()}


def integrate_piece(p, net, z, ta, tb, prescribed, rtol, atol, method):
    T, t_star = p.T, p.t0 + p.T
    if prescribed and tb <= t_star:
        # In τ = ln(T/r), r = t0 + T − t (docs/model.md §8); T− is τ_max exactly.
        def tau(t):
            if p.links.skip and t == p.links.skip[0]:
                return p.tau_max
            return math.log(T / (t_star - t))

        def f(tau_, z_):
            r = T * math.exp(-tau_)
            c = p.k1 + p.k2 * p.h / r
            return r * p.rhs_t(z_, c, p.g0 * c, net)

        a, b = tau(ta), tau(tb)
    else:
        c = p.k1 if prescribed else 1.0

        def f(t_, z_):
            return p.rhs_t(z_, c, p.g0 * c, net)

        a, b = ta, tb
    if not b > a:
        return z  # instants one ulp apart in t can be equal in τ
    sol = solve_ivp(f, (a, b), z, method=method, rtol=rtol, atol=atol)
    if not sol.success:
        raise SystemExit(f"reference.py: integration failed on [{ta}, {tb}]: {sol.message}")
    return sol.y[:, -1]


# Bumped whenever a change may move the values (the fixtures under tests/reference/ record it).
VERSION = "1"


def scenario_digest(path):
    """SHA-256 of a results directory's scenario.toml without its `step_scale`,
    `post_T_step_scale` and `tolerance` lines: what the reference depends on (the run's step
    choice is not). The same rule as tests/tests/reference.rs."""
    with open(path, encoding="utf-8") as fh:
        lines = [l for l in fh.read().splitlines()
                 if not re.match(r"\s*(step_scale|post_T_step_scale|tolerance)\s*=", l)]
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()


def write_fixture(path, results, values):
    with open(__file__, "rb") as fh:
        tool_sha = hashlib.sha256(fh.read()).hexdigest()
    # The directories are scratch ones: the command names them by role.
    args = ["RESULTS" if x == results else
            f"tests/reference/{x.rsplit('/', 1)[-1]}" if x == path else x for x in sys.argv[1:]]
    doc = {
        "command": "python3 tools/reference.py " + " ".join(args),
        "results": "RESULTS: the variant's `ptbc simulate` with default settings, as "
                   "tests/tests/reference.rs makes it; rewrite every fixture with "
                   "PTBC_BLESS_REFERENCE=1 cargo test --release -p ptbc-tests --test reference "
                   "tolerance_and",
        "tool": {"version": VERSION, "sha256": tool_sha},
        "scenario_digest": scenario_digest(f"{results}/scenario.toml"),
        "reference": values,
    }
    with open(path, "w", encoding="utf-8") as fh:
        json.dump(doc, fh, indent=1)
        fh.write("\n")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", help="a ptbc results directory (reads its scenario.toml)")
    ap.add_argument("--times", nargs="+", default=["1", "2", "2.9", "2.99", "2.999", "T-", "3.5", "5", "10"])
    ap.add_argument("--rtol", type=float, default=1e-12)
    ap.add_argument("--atol", type=float, default=1e-14)
    ap.add_argument("--method", default="DOP853",
                    help="scipy solve_ivp method (DOP853, LSODA, Radau, ...); LSODA is for "
                         "timing comparisons")
    ap.add_argument("--tight", action="store_true",
                    help="Radau at rtol 1e-13, atol 1e-18 (overrides --method, --rtol, --atol): "
                         "the reference the accuracy-on-request tests hold a run to. Measured on "
                         "the paper example without disturbance: it moves by at most 1.1e-11 "
                         "relative (checkpoints but T-) against Radau at rtol 3e-14, where "
                         "DOP853 at rtol 1e-13 moves by 1e-7; about a minute a scenario")
    ap.add_argument("--fixture", metavar="FILE",
                    help="also write the values to FILE with the command, this tool's version "
                         "and the scenario's digest (tests/reference/)")
    a = ap.parse_args()
    if a.tight:
        a.method, a.rtol, a.atol = "Radau", 1e-13, 1e-18
    with open(f"{a.results}/scenario.toml", "rb") as fh:
        scenario = tomllib.load(fh)
    p = Problem(scenario)
    times = [t if t == "T-" else float(t) for t in a.times]
    run = solve if p.links is None else solve_links
    values = run(p, times, a.rtol, a.atol, a.method)
    if a.fixture:
        write_fixture(a.fixture, a.results, values)
    json.dump(values, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
