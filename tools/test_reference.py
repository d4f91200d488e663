#!/usr/bin/env python3
"""Tests of tools/reference.py on its own (no ptbc involved): the loss hash against the test
vectors of docs/model.md §10.4, the piecewise integration with sampled, delayed and lossy links
against an exact solution of a linear network, its limit as the sample period goes to 0, the
skipped interval before T, switching edges and heterogeneous agents.

    python3 tools/test_reference.py        (needs NumPy and SciPy)
"""

import importlib.util
import math
import pathlib
import sys
import tomllib
import unittest

import numpy as np
from scipy.linalg import expm

sys.dont_write_bytecode = True  # no __pycache__ in the repository
HERE = pathlib.Path(__file__).resolve().parent
spec = importlib.util.spec_from_file_location("reference", HERE / "reference.py")
ref = importlib.util.module_from_spec(spec)
spec.loader.exec_module(ref)


def scenario(agents, edges, f, C, Q, K, protocol, x0, xhat0, d0, extra="", t_end=2.0,
             disturbed=True):
    """A scenario.toml text with every initial value explicit, as in a results directory."""
    rows = lambda m: "[" + ", ".join("[" + ", ".join(repr(float(v)) for v in r) + "]" for r in m) + "]"
    vec = lambda v: "[" + ", ".join(repr(float(x)) for x in v) + "]"
    text = [f'name = "t"\n[network]\nagents = {agents}\nedges = [']
    text += [f"  {{ between = [{a}, {b}]{', sign = -1' if s < 0 else ''} }}," for a, b, s in edges]
    text += ["]", "[dynamics]", "f = [" + ", ".join(f'"{e}"' for e in f) + "]", f"C = {rows(C)}",
             "[exosystem]", f"Q = {rows(Q)}", f"K = {rows(K)}", "[protocol]"]
    text += [f"{k} = {v!r}" if not isinstance(v, str) else f'{k} = "{v}"' for k, v in protocol.items()]
    text += ["[disturbance]", f"enabled = {'true' if disturbed else 'false'}", "[solver]",
             f"t_end = {t_end!r}", "[initial]", "seed = 5"]
    for i in range(agents):
        text += ["[[initial.agents]]", f"id = {i + 1}", f"x0 = {vec(x0[i])}", f"xhat0 = {vec(xhat0[i])}",
                 f"d0 = {vec(d0[i])}"]
    return "\n".join(text) + "\n" + extra


def problem(text):
    return ref.Problem(tomllib.loads(text))


def run(text, times):
    p = problem(text)
    solve = ref.solve if p.links is None else ref.solve_links
    return solve(p, times, 1e-12, 1e-14)


def rel(a, b):
    return abs(a - b) / max(abs(b), 1e-300)


# A small nonlinear network: three agents on a path, agent 3 in the other group.
SMALL = dict(
    agents=3, edges=[(1, 2, 1), (2, 3, -1)],
    f=["0.5*sin(x2)", "0.2*cos(x1)"], C=[[1.4, 0.0], [0.0, 0.8]],
    Q=[[-0.4, 0.0], [0.0, -1.0]], K=[[0.6, 0.0], [0.0, 1.0]],
    protocol=dict(kind="prescribed", T=3.0, t0=0.0, h=3.0, k1=3.4, k2=0.8, alpha=2.97),
    x0=[[1.0, -2.0], [3.0, 0.5], [-1.5, 2.5]], xhat0=[[0.0, 0.0]] * 3,
    d0=[[2.0, -1.0], [0.5, 1.5], [-2.0, 0.3]],
)


class Hash(unittest.TestCase):
    def test_the_documented_test_vectors(self):
        cases = [
            (0, 1, 2, 0, 0.4975138992679691),
            (1, 1, 2, 0, 0.08128248455283438),
            (1, 2, 1, 0, 0.06266048611631447),
            (2025, 3, 8, 17, 0.008993907004951507),
            (2025, 8, 3, 17, 0.4242588743144511),
            (2**64 - 1, 10, 9, 123456789, 0.7070567652018052),
        ]
        for s, i, j, k, u in cases:
            self.assertEqual(ref.loss_u(s, i, j, k), u)

    def test_the_loss_rate(self):
        n, p = 100_000, 0.2
        drops = sum(ref.loss_u(3, 1, 2, k) < p for k in range(n))
        self.assertLess(abs(drops - n * p), 4 * math.sqrt(n * p * (1 - p)))


# --- a linear network with an exact solution ----------------------------------------------------

def mix(z):
    m = (1 << 64) - 1
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & m
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & m
    return z ^ (z >> 31)


def dropped(seed, i, j, k, p):
    """docs/model.md §10.4, written again so the test does not lean on the module's version."""
    m, g = (1 << 64) - 1, 0x9E3779B97F4A7C15
    h = mix((seed + g) & m)
    h = mix(((h ^ i) + g) & m)
    h = mix(((h ^ j) + g) & m)
    h = mix(((h ^ k) + g) & m)
    return (h >> 11) * 2.0**-53 < p


def exact_linear(alpha, x0, xh0, ts, links, seed, t_end, outputs):
    """Two agents, n = 1, f = 0, C = 1, c = 1, no disturbance: z = (x1, x̂1, x2, x̂2) obeys
    z' = M z + B v with v = (x̄_12, x̄_21) held, solved exactly by the matrix exponential between
    the instants. links[(i, j)] = (delay, loss) for the link j → i (1-based)."""
    M = np.array([[0, -alpha, 0, 0], [1, -alpha - 1, 0, 0],
                  [0, 0, 0, -alpha], [0, 0, 1, -alpha - 1]], dtype=float)
    B = np.array([[alpha, 0], [alpha, 0], [0, alpha], [0, alpha]], dtype=float)
    events = {}
    for j in (1, 2):
        k = 0
        while k * ts[j - 1] <= t_end:
            events.setdefault(k * ts[j - 1], []).append((0, j, k))
            k += 1
    for (i, j), (d, p) in links.items():
        k = 0
        while k * ts[j - 1] + d <= t_end:
            if not dropped(seed, i, j, k, p):
                events.setdefault(k * ts[j - 1] + d, []).append((1, i, j, k))
            k += 1
    z = np.array([x0[0], xh0[0], x0[1], xh0[1]], dtype=float)
    v = {(1, 2): xh0[1], (2, 1): xh0[0]}
    samples, out, t = {}, {}, 0.0
    for tn in sorted(set(events) | set(outputs)):
        aug = np.zeros((5, 5))
        aug[:4, :4] = M
        aug[:4, 4] = B @ np.array([v[(1, 2)], v[(2, 1)]])
        z = (expm(aug * (tn - t)) @ np.append(z, 1.0))[:4]
        t = tn
        for e in sorted(events.get(t, [])):
            if e[0] == 0:
                samples[(e[1], e[2])] = z[1] if e[1] == 1 else z[3]
            else:
                v[(e[1], e[2])] = samples[(e[2], e[3])]
        if t in outputs:
            u1 = -alpha * (z[1] - v[(1, 2)])
            u2 = -alpha * (z[3] - v[(2, 1)])
            out[t] = {"E_yhat": abs(z[1] - z[3]), "E_y": abs(z[0] - z[2]),
                      "observer_error": max(abs(z[0] - z[1]), abs(z[2] - z[3])),
                      "control_max": max(abs(u1), abs(u2))}
    return out


class LinearNetwork(unittest.TestCase):
    def test_sampled_delayed_lossy_links_match_the_exact_solution(self):
        alpha, seed = 1.5, 7
        ts = (0.1, 0.07)
        links = {(2, 1): (0.25, 0.3), (1, 2): (0.05, 0.3)}
        extra = f"""
[links]
seed = {seed}
sample_period = {ts[0]!r}
loss = 0.3
[[links.agents]]
id = 2
sample_period = {ts[1]!r}
[[links.edges]]
between = [1, 2]
delay = 0.05
[[links.edges]]
from = 1
to = 2
delay = 0.25
"""
        text = scenario(2, [(1, 2, 1)], ["0"], [[1.0]], [[-1.0]], [[1.0]],
                        dict(kind="asymptotic", T=1.0, h=3.0, k1=1.0, k2=0.5, alpha=alpha),
                        [[1.0], [-2.0]], [[0.5], [0.0]], [[0.0], [0.0]], extra, t_end=2.0,
                        disturbed=False)
        p = problem(text)
        self.assertEqual(p.links.link[(1, 0)], (0.25, 0.3))
        self.assertEqual(p.links.link[(0, 1)], (0.05, 0.3))
        outputs = [0.5, 1.0, 1.37, 2.0]
        ours = run(text, outputs)
        exact = exact_linear(alpha, [1.0, -2.0], [0.5, 0.0], ts, links, seed, 2.0, outputs)
        arrivals = [e for evs in p.links.events().values() for e in evs if e[0] == "arrive"]
        self.assertGreater(len(arrivals), 20)
        self.assertLess(len(arrivals), 2 * 2.0 / 0.07)  # some were dropped
        for t in outputs:
            for name, want in exact[t].items():
                self.assertLess(rel(ours[repr(t)][name], want), 1e-9, f"{name} at {t}")


class Limits(unittest.TestCase):
    def test_continuous_settings_reduce_to_the_plain_solver(self):
        # An `active` interval covering the run forces the piecewise path with nothing held.
        extra = "[links]\n[[links.edges]]\nbetween = [1, 2]\nactive = [[-1.0, 100.0]]\n"
        times = [0.5, 1.0, 2.0, 2.9, "T-", 3.5]
        plain = run(scenario(**SMALL, t_end=3.5), times)
        piecewise = run(scenario(**SMALL, extra=extra, t_end=3.5), times)
        for key in plain:
            for name in ("E_yhat", "E_y", "observer_error", "control_max"):
                ours, theirs = piecewise[key][name], plain[key][name]
                # The plain solver's own error at rtol 1e-12 (measured against rtol 1e-13)
                # reaches 1e-10 on E (a difference of values ~ 1) and 4e-9 on control_max at
                # t = 1, from its dense output; the piecewise one's is 20 times smaller. At T−,
                # E ~ 1e-11 is all cancellation (docs/model.md §8).
                tol = 1e-2 * abs(theirs) + 1e-13 if key == "T-" else 1e-8 * (1 + abs(theirs))
                self.assertLess(abs(ours - theirs), tol, f"{name} at {key}")

    def test_sampling_converges_to_continuous_links_at_first_order(self):
        times = [0.5, 1.0]
        plain = run(scenario(**SMALL, t_end=1.0), times)
        errors = []
        for ts in (0.02, 0.01, 0.005):
            extra = f"[links]\nsample_period = {ts!r}\n"
            got = run(scenario(**SMALL, extra=extra, t_end=1.0), times)
            errors.append(abs(got["1.0"]["E_yhat"] - plain["1.0"]["E_yhat"]))
        self.assertGreater(errors[0], 1e-6)
        for coarse, fine in zip(errors, errors[1:]):
            self.assertTrue(1.6 < coarse / fine < 2.5, errors)


class Instants(unittest.TestCase):
    def test_instants_in_the_skipped_interval_move_to_t0_plus_T(self):
        eps = 3.0 * math.exp(-25.0)
        ts = (3.0 - 0.5 * eps) / 2  # sample 2 falls inside (T−, T)
        extra = f"[links]\nsample_period = {ts!r}\n"
        p = problem(scenario(**SMALL, extra=extra, t_end=4.0))
        ev = p.links.events()
        t_minus, t_star = p.links.skip
        self.assertEqual(t_star, 3.0)
        self.assertAlmostEqual(t_star - t_minus, eps, delta=1e-15)
        self.assertIn(("sample", 0, 2), ev[3.0])
        self.assertIn(("arrive", 1, 0, 2), ev[3.0])
        self.assertFalse(any(t_minus < t < t_star for t in ev))
        got = run(scenario(**SMALL, extra=extra, t_end=4.0), ["T-", 3.5])
        self.assertTrue(all(math.isfinite(v) for r in got.values() for v in r.values()))

    def test_a_delay_that_is_a_multiple_of_the_period_keeps_both_instants(self):
        extra = "[links]\nsample_period = 1e-3\ndelay = 5e-3\n"
        p = problem(scenario(**SMALL, extra=extra, t_end=0.2))
        ev = p.links.events()
        for k in range(0, 150):
            a = k * 1e-3 + 5e-3
            self.assertIn(("arrive", 1, 0, k), ev[a])
            self.assertTrue(all(e[0] == "sample" or e[3] != k + 5 for e in ev[a]))


class Switching(unittest.TestCase):
    def test_an_outage_changes_the_run_and_only_from_its_start(self):
        extra = "[links]\n[[links.edges]]\nbetween = [2, 3]\nactive = [[0.0, 0.5], [0.8, 100.0]]\n"
        p = problem(scenario(**SMALL, extra=extra, t_end=1.0))
        self.assertEqual(p.links.weights(p.A, 0.5)[1, 2], 0.0)
        self.assertEqual(p.links.weights(p.A, 0.5 - 1e-12)[1, 2], 1.0)
        self.assertEqual(p.links.weights(p.A, 0.8)[2, 1], 1.0)
        times = [0.25, 0.5, 1.0]
        plain = run(scenario(**SMALL, t_end=1.0), times)
        out = run(scenario(**SMALL, extra=extra, t_end=1.0), times)
        self.assertLess(rel(out["0.25"]["E_y"], plain["0.25"]["E_y"]), 1e-9)
        # At 0.5 the state is the same, but u already has no 2–3 term.
        self.assertLess(rel(out["0.5"]["E_y"], plain["0.5"]["E_y"]), 1e-9)
        self.assertGreater(rel(out["0.5"]["control_max"], plain["0.5"]["control_max"]), 1e-3)
        self.assertGreater(rel(out["1.0"]["E_y"], plain["1.0"]["E_y"]), 1e-3)


class Heterogeneous(unittest.TestCase):
    def test_an_own_f_equal_to_the_common_one_changes_nothing(self):
        same = '[[dynamics.agents]]\nid = 2\nf = ["0.5*sin(x2) + 0", "0.2*cos(x1)"]\n'
        other = '[[dynamics.agents]]\nid = 2\nf = ["0.55*sin(x2)", "0.22*cos(x1)"]\n'
        times = [0.5, 1.0]
        plain = run(scenario(**SMALL, t_end=1.0), times)
        # dynamics.agents belongs to [dynamics]: splice it in before [exosystem].
        splice = lambda t, s: t.replace("[exosystem]", s + "[exosystem]")
        p = problem(splice(scenario(**SMALL, t_end=1.0), same))
        self.assertEqual(list(p.f_own), [1])
        a = run(splice(scenario(**SMALL, t_end=1.0), same), times)
        b = run(splice(scenario(**SMALL, t_end=1.0), other), times)
        for key in plain:
            self.assertLess(rel(a[key]["E_y"], plain[key]["E_y"]), 1e-12)
            self.assertGreater(rel(b[key]["E_y"], plain[key]["E_y"]), 1e-4)


if __name__ == "__main__":
    unittest.main()
