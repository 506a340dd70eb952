"""Scenario MPC with disturbance feedback and greedy sample removal (s-SMPC, thesis §4.1.3; Schildbach et al. 2014).

At each step N_s disturbance sequences w^[k] are drawn. With the policy (4.8),
u = c + Theta w, the decision is z = (c, theta), and scenario k sees u^[k] = T_k z with
T_k = [I, D_k], D_k theta = Theta w^[k].
* The sampled cost (4.9) is (1/N_s) sum_k of the quadratic cost along scenario k: one QP Hessian
  averaged over the scenarios.
* The constraints (4.10) are g' x^[k]_i <= h for every kept scenario and step.
Then N_r scenarios are removed greedily: the one whose constraints carry the largest total
multiplier goes first, on the same DAQP workspace (only right-hand sides change). The problem is
rebuilt in its data every step, since the samples are new, but never re-modelled.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from .._checks import as_int, measured_state
from ..design.scenario import ScenarioDesign
from ..noise import make_noise
from .base import InfeasibleStart, StepInfo, accept_design
from .qp import INF, ParametricQP, prediction_matrices

REGULARISATION = 1e-8


class ScenarioMPC:
    """``ssmpc``: applies c_0 of the scenario program after N_r greedy removals.

    Randomised: the simulator seeds it per run (``seed``), so results depend only on the master seed.
    """

    method = "ssmpc"
    measures = "state"

    def __init__(self, design: ScenarioDesign, constraints_from: int = 0) -> None:
        self.design = accept_design(design, ScenarioDesign, "stochmpc.design.scenario.design_scenario")
        self.constraints_from = as_int("constraints_from", constraints_from, minimum=0)
        self._noise = make_noise(**design.noise)
        self._seed = np.random.SeedSequence(0)
        self._precompute()
        self.reset()

    def seed(self, seed: np.random.SeedSequence) -> None:
        """Use ``seed`` for the scenario draws (called by the simulator before ``reset``)."""
        self._seed = seed

    def _precompute(self):
        d = self.design
        n, m, nw, N = d.n, d.m, d.nw, d.N
        pred = prediction_matrices(d.A, d.B, np.zeros((m, n)), N)
        self._Ox, self._Gx = pred.Ox, pred.Gx
        Lam = np.zeros((N + 1, n, N * nw))
        for k in range(1, N + 1):
            Lam[k] = d.A @ Lam[k - 1]
            Lam[k][:, (k - 1) * nw:k * nw] += d.Bw
        self._Lam = Lam
        index = [(k, j, a, b) for k in range(1, N) for j in range(k) for a in range(m) for b in range(nw)]
        self._ntheta = len(index)
        self._Etheta = np.zeros((self._ntheta, N * m, N * nw))
        for p, (k, j, a, b) in enumerate(index):
            self._Etheta[p, k * m + a, j * nw + b] = 1.0
        Qt = [d.Q] * N + [d.S]
        G = pred.Gx.reshape((N + 1) * n, N * m)
        Qbig = np.zeros(((N + 1) * n,) * 2)
        for i, Qi in enumerate(Qt):
            Qbig[i * n:(i + 1) * n, i * n:(i + 1) * n] = Qi
        Rbig = np.kron(np.eye(N), d.R)
        self._GQ = G.T @ Qbig                       # (Nm, (N+1)n)
        self._Mcost = G.T @ Qbig @ G + Rbig         # cost of the inputs u
        self._Obig = pred.Ox.reshape((N + 1) * n, n)
        self._Lbig = Lam.reshape((N + 1) * n, N * nw)
        # state rows g' Gamma_i on the inputs, i = 1..N
        self._rows_u = np.einsum("ra,iab->irb", d.state_rows, pred.Gx[1:]).reshape(-1, N * m)
        self._rows_x0 = np.einsum("ra,iab->irb", d.state_rows, pred.Ox[1:]).reshape(-1, n)
        self._rows_w = np.einsum("ra,iab->irb", d.state_rows, Lam[1:]).reshape(-1, N * nw)
        self._rows_h = np.tile(d.state_bounds, N)
        self._rows_step = np.repeat(np.arange(1, N + 1), len(d.state_bounds))
        self._urows = np.zeros((N * len(d.input_bounds), N * m))
        for i in range(N):
            for s_, c in enumerate(d.input_rows):
                self._urows[i * len(d.input_bounds) + s_, i * m:(i + 1) * m] = c
        self._uh = np.tile(d.input_bounds, N)

    def reset(self) -> None:
        """Start a new closed loop: time 0, no previous plan, ``info`` cleared, the scenario draws restarted
        from ``seed``."""
        self.t = 0
        self._rng = np.random.default_rng(self._seed)
        self._prev = None
        self.info = StepInfo()

    def step(self, x: ArrayLike) -> np.ndarray:
        """One closed-loop step: draw the scenarios, solve the scenario program after the greedy removals
        at the measured state and apply its first input c_0 (§4.1.3).

        Parameters
        ----------
        x : array_like, shape (n,) or (n, 1)
            The measured state x_t.

        Returns
        -------
        numpy.ndarray, shape (m,)
            The input u_t to apply. Afterwards ``info`` (a :class:`~stochmpc.StepInfo`) says what the step did.

        Raises
        ------
        InfeasibleStart
            At time 0, when the method's problem has no solution at ``x``.
        """
        d = self.design
        x = measured_state("x", x, d.n)
        Ns, N, m, nw = d.n_samples, d.N, d.m, d.nw
        w = self._noise.sample(self._rng, Ns * N).reshape(Ns, N * nw)                   # scenarios w^[k]
        D = np.einsum("pab,kb->kap", self._Etheta, w)                                   # (Ns, Nm, ntheta)
        H, f = self._cost(x, w, D)                                                       # (4.9)
        G, b, owner = self._constraints(x, w, D)                                         # (4.10)
        qp = ParametricQP(H, G)
        z, _, status = qp.solve(f, b)
        removed = 0
        while status == "optimal" and removed < d.n_removed and owner.size:
            lam = self._multipliers(qp)
            score = np.bincount(owner[owner >= 0], weights=np.maximum(lam[owner >= 0], 0.0), minlength=Ns)
            k = int(np.argmax(score))
            if score[k] <= 0:
                break                                                                    # no scenario is active
            b = b.copy()
            b[owner == k] = INF
            owner = np.where(owner == k, -1, owner)
            z, _, status = qp.solve(f, b)
            removed += 1
        self.last_removed = removed
        if status == "optimal":
            c = z[: N * m].reshape(N, m)
            self._prev = {"c": c}
            self.info = StepInfo()
            u = c[0]
        elif self._prev is not None and len(self._prev["c"]) > 1:
            self._prev["c"] = self._prev["c"][1:]
            u = self._prev["c"][0]
            self.info = StepInfo(fallback=True, infeasible=True)
        else:
            raise InfeasibleStart(f"x0: the scenario problem is infeasible at {np.array2string(x, precision=4)}")
        self.t += 1
        return u

    @staticmethod
    def _multipliers(qp: ParametricQP) -> np.ndarray:
        return np.asarray(qp.last_duals, dtype=float)

    def _cost(self, x, w, D):
        """Averaged Hessian and linear term of the sampled cost (4.9) in z = (c, theta)."""
        Ns = w.shape[0]
        M = self._Mcost
        MD = np.einsum("ab,kbp->kap", M, D)
        H_cc = Ns * M
        H_ct = MD.sum(axis=0)
        H_tt = np.einsum("kap,kaq->pq", D, MD)
        H = 2.0 / Ns * np.block([[H_cc, H_ct], [H_ct.T, H_tt]])
        H[-self._ntheta:, -self._ntheta:] += REGULARISATION * np.eye(self._ntheta) if self._ntheta else 0.0
        a = self._Obig @ x + w @ self._Lbig.T                                            # (Ns, (N+1)n)
        g = a @ self._GQ.T                                                               # (Ns, Nm)
        f = 2.0 / Ns * np.concatenate([g.sum(axis=0), np.einsum("ka,kap->p", g, D)])
        return 0.5 * (H + H.T), f

    def _constraints(self, x, w, D):
        """Scenario rows (4.10) for every scenario and step, then the input rows (nominal part only)."""
        Ns = w.shape[0]
        rows_theta = np.einsum("ra,kap->krp", self._rows_u, D)                           # (Ns, rows, ntheta)
        rows_c = np.broadcast_to(self._rows_u, (Ns,) + self._rows_u.shape)
        G = np.concatenate([rows_c, rows_theta], axis=2).reshape(-1, self._rows_u.shape[1] + self._ntheta)
        rhs = (self._rows_h[None, :] - (self._rows_x0 @ x)[None, :] - w @ self._rows_w.T)
        if self.t < self.constraints_from:
            rhs = rhs.copy()
            rhs[:, self.t + self._rows_step < self.constraints_from] = INF
        owner = np.repeat(np.arange(Ns), self._rows_u.shape[0])
        b = rhs.reshape(-1)
        if len(self._uh):
            # inputs: nominal c only (the noise-dependent part is not bounded by the scenario program)
            Gu = np.hstack([self._urows, np.zeros((self._urows.shape[0], self._ntheta))])
            G = np.vstack([G, Gu])
            b = np.concatenate([b, self._uh])
            owner = np.concatenate([owner, -np.ones(len(self._uh), dtype=int)])
        return G, b, owner
