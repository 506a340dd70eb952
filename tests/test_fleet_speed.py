"""The fleet robots' certified active sets (SDPCAgent.CERTIFIES_GUESSES): before DAQP, a robot tries the active set
of its own last solves and takes it only when the KKT conditions certify it, and only when no row is ambiguous at
DAQP's tolerance, so that DAQP would stop at the same set. The documents must be the ones DAQP alone gives."""

from __future__ import annotations

import numpy as np
import pytest

from stochmpc.cases import builtin_case
from stochmpc.cases.runner import run_case
from stochmpc.control.fleet import SDPCAgent
from stochmpc.control.fleet.kernels import kkt_search
from test_fleet import _same_document as _same


@pytest.mark.parametrize("name, runs", [("fleet-swap-8", 2), ("robots-swap", 3)])
def test_certified_active_sets_give_the_document_daqp_gives(monkeypatch, name, runs):
    def document(certifies):
        monkeypatch.setattr(SDPCAgent, "CERTIFIES_GUESSES", certifies)
        doc = run_case(builtin_case(name), "dpsmpc-tracking", runs=runs, workers=1).document
        return {k: v for k, v in doc.items() if "time" not in k and k != "steps_per_second"}

    fast, plain = document(True), document(False)
    assert fast["strategy_counts"] == plain["strategy_counts"]
    assert _same(fast, plain)


def test_certified_sets_are_used_and_agree_with_daqp(monkeypatch):
    """On the 8-robot swap some QPs are answered by a certified set (else the test tests nothing), and every one of
    them is DAQP's solution to round-off."""
    import daqp

    import stochmpc.control.fleet.fixed as fixed

    seen = {"certified": 0, "checked": 0}
    real = fixed.kkt_search

    def checked(G, b, ft, act, na, neq, *rest):
        found = real(G, b, ft, act, na, neq, *rest)
        if found > 0:
            phi = rest[-3]
            lower = np.full(b.size, -1e30)
            lower[:neq] = b[:neq]
            sense = np.zeros(b.size, dtype=np.int32)
            sense[:neq] = fixed.EQUALITY
            sol, _, flag, _ = daqp.solve(np.eye(G.shape[1]), ft, G, b, lower, sense)
            assert flag == 1
            np.testing.assert_allclose(phi, sol, rtol=0, atol=1e-8)
            seen["certified"] += 1
        seen["checked"] += 1
        return found

    monkeypatch.setattr(fixed, "kkt_search", checked)
    run_case(builtin_case("fleet-swap-8"), "dpsmpc-tracking", runs=1, workers=1)
    assert seen["certified"] > 50


def test_kkt_search_finds_the_optimum_and_refuses_an_ambiguous_set():
    """A small QP in whitened form: min 0.5 |phi|^2 + f' phi, one equality, two inequalities; the search from the
    equality alone adds the violated row and returns the optimum; with a row that binds with a tiny multiplier it
    refuses (-2), since a solver of tolerance 1e-6 could stop without that row."""
    G = np.array([[1.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    f = np.array([-2.0, 0.0, -1.0])
    b = np.array([0.0, -1.0, 5.0])          # x0 + x1 = 0, x0 <= -1, x2 <= 5
    act = np.zeros(4, dtype=np.intp)
    phi = np.empty(3)
    na = kkt_search(G, b, f, act, 1, 1, 1e-9, 1e-10, 8, phi, 1e-9, 1e-5)
    # unconstrained on the equality: x0 = 1, x1 = -1 violates x0 <= -1, so it binds: x = (-1, 1, 1)
    assert na == 2 and sorted(act[:na]) == [0, 1]
    np.testing.assert_allclose(phi, [-1.0, 1.0, 1.0], atol=1e-12)
    b2 = np.array([0.0, 1.0 - 1e-7, 5.0])    # x0 <= 1 - 1e-7: binds, but dropping it misses it by 1e-7 only
    act[:1] = 0
    assert kkt_search(G, b2, f, act, 1, 1, 1e-9, 1e-10, 8, phi, 1e-9, 1e-5) == -2
