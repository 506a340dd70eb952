"""Offline design of distributed p-SMPC for dynamically coupled subsystems (thesis Chapter 6, §6.1-6.3).

Built once, centrally, as §6.3 prescribes; the result is a :class:`DPSMPCDesign` holding one
:class:`AgentDesign` per subsystem, with nothing in it that an agent would need from the rest of
the network at run time except the neighbours' variance bounds, which travel as messages.

Steps (each a function below):

1. a decentralised gain K = diag(K_i) (Assumption 2), by an LMI in the covariance form of the line of
   work the thesis cites ([12]) with the coupling scaled as in Lemma 5, or the local LQ gains when they
   already satisfy every assumption (``gain = "auto"``);
2. the counts nu_j of Lemma 5 and the block-diagonal variance bound (6.12)-(6.13);
3. X_bar_i of (6.21) (Assumption 4), as one sparse linear system, after checking that the positive
   map of (6.13) contracts (otherwise no PSD solution exists);
4. the boxes X_hat_0^[i], D^[i] (6.20) and the rectangular RPI box Z (Assumption 3), by one LP, in
   coordinates T_i where a box can be invariant;
5. the tightened sets (6.15), (6.16), (6.22), (6.24), Assumption 5 checked agent by agent;
6. the terminal weights S_i (6.26) and terminal sets X_F^[i] (6.28);
7. Theorem 3's X_ss and tr X_ss.

Departures and choices, each stated in the report's notes:

* **nu in (6.13).** (6.13) scales A_ij by sqrt(nu_i), nu_i = |{j : A_ji != 0}|. The proof of Lemma 5
  (§6.4.1) bounds sum_{i,h} eta_i' F_ij X_j F_hj' eta_h by nu_j sum_i eta_i' F_ij X_j F_ij' eta_i
  (Cauchy-Schwarz over the non-zero blocks of *column j* of F = A + B K), so block (i, j) must be scaled
  by the count of its *source* j: X~_i+ = sum_j nu_j F_ij X~_j F_ij' + Bw_i W_i Bw_i', with
  nu_j = |{h : F_hj != 0}|, j itself included. With the printed index X~ >= X fails on networks whose
  agents influence different numbers of neighbours (a test exhibits one); we use the proof's count.
* **(6.20)** prints A_ij X_hat_0^[i]; the disturbance d_i = sum_j A_ij x_hat_j lives in A_ij X_hat_0^[j].
* **Sets are boxes.** X_hat_0^[i] and Z^[i] are origin-centred boxes, so the RPI condition of
  Assumption 3 is linear in their half-widths and the whole of step 4 is one LP (HiGHS), sparse in M.
  Z^[i] is a box in coordinates T_i (a parallelotope in the plant's; "rectangular" in Assumption 3 is the
  product over agents): the plant's own when the LP has a solution there (every network whose loops are
  element-wise stable, the four tanks), else the real Schur or modal basis of A_ii + B_i K_i, in which
  |T_i^-1 F_ii T_i| has the spectral radius of the modes' own, so a lightly damped but well controlled
  loop admits a box (see :func:`choose_coordinates`). The rows are tightened by the support of that
  parallelotope, |b' T_i| zeta_i. Axes without a constraint get no width unless a coupling reads them.
  X_hat_0^[i] = theta * s_i, s_i the largest box of agent i's stationary tightened set (6.24a);
  theta (``nominal_set_scale``) trades X_hat_0 against Z (§6.3). Its default maximises the smallest
  relative width of X_hat_0 cap (X_bar_inf (-) Z), the region the nominal state may use.
* **(6.26) by its least solution.** The least S_i satisfying the LMI (6.26) solves the Lyapunov equation
  with the same data (sqrt(nu_i) F_ii is Schur under Assumption 4), so it is computed in closed form.
* **Variance bound in time.** X~_0 = 0 (x_0 is measured); X~_t is the same sequence whatever the
  initialisation, as in §6.2.3 (S2 uses var = 0 <= X~_t). It increases monotonically to X_bar, so every
  tightened set shrinks monotonically to its (6.24) limit, which keeps the shifted plan admissible.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field, fields

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import ArrayLike
from scipy.optimize import linprog

from .._checks import MAX_HORIZON, InputError, as_int, horizon_alias, weight_matrix
from ..chance.ffunc import f_factor
from ..model import lqr_gain, spectral_radius
from ..network import Network
from ..sets import EmptyTerminalSet, Polytope, maximal_positive_invariant
from .io import PersistentDesign, checked_build, read_json_document, write_json_document

GAINS = ("auto", "lmi", "lq")
WEIGHTS = ("auto", "uniform", "proportional")
TIGHTENINGS = ("gaussian", "cantelli")
STRICT = 1e-6          # margin of the strict inequalities of the gain LMI, relative to the noise scale
RHO_MAX = 1 - 1e-9     # a contraction must be strict


# ============================================================================ the design objects
@dataclass(frozen=True, eq=False)
class AgentDesign(PersistentDesign):
    """What agent i holds: its model, gains, sets, tightening data and initial variance window.

    Attributes
    ----------
    A, B, Bw, W : ndarray
        A_ii, B_{u,i}, B_{w,i} and W_i of (6.1).
    K, S : ndarray
        K_i of Assumption 2 (u = K x) and the terminal weight S_i of (6.26).
    self_weight : float
        c_ii of the bound (6.13): the coefficient of F_ii X~_i F_ii' (nu_i with Lemma 5's uniform weights).
    neighbours : ndarray of int
        N_i (indices), in the order of ``coupling_blocks``.
    coupling_weights : ndarray
        c_ij, j in N_i (nu_j with Lemma 5's uniform weights: the *source's* count).
    coupling_blocks : list
        sqrt(c_ij) A_ij, the scaled couplings of (6.13), one (n_i x n_j) list of rows per neighbour.
    Xbar : ndarray
        X_bar_i of (6.21).
    Xtilde0 : ndarray, shape (N, n, n)
        X~_0 .. X~_{N-1} of (6.13) from X~_0 = 0: the window an agent starts with.
    state_rows, state_bounds, state_p, input_rows, input_bounds, input_p : ndarray
        b_r, x_r^max, p_r^x and c_s, u_s^max, p_s^u of (6.2).
    f_state, f_input : ndarray
        f(p) of every row (gaussian or cantelli).
    x_hat0 : ndarray
        Half-widths a_i of the box X_hat_0^[i] = {|x| <= a_i} (``inf`` on an axis that no constraint touches and
        no coupling reads: that axis of x_hat is not constrained).
    zeta : ndarray
        Half-widths of Z^[i] = {T_i xi : |xi| <= zeta_i} of Assumption 3 (a box in the coordinates T_i).
    z_state, z_input : ndarray
        h_Z(b_r) = |b_r' T_i| zeta_i and h_{K Z}(c_s) = |c_s' K_i T_i| zeta_i: what (6.22) subtracts from every row.
    terminal_H, terminal_h : ndarray
        X_F^[i] of (6.28).
    T : ndarray or None
        T_i: the coordinates in which Z^[i] is a box (a parallelotope in the plant's coordinates). ``None``
        (designs saved before it existed) and the identity: the plant's own.
    coordinates : str
        How T_i was chosen: ``"plant"`` (T_i = I), ``"schur"`` (the real Schur basis of A_ii + B_i K_i) or
        ``"modal"`` (its real modal form).
    """

    name: str
    index: int
    N: int
    tightening: str
    A: np.ndarray
    B: np.ndarray
    Bw: np.ndarray
    W: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    K: np.ndarray
    S: np.ndarray
    self_weight: float
    neighbours: np.ndarray
    coupling_weights: np.ndarray
    coupling_blocks: list
    Xbar: np.ndarray
    Xtilde0: np.ndarray
    state_rows: np.ndarray
    state_bounds: np.ndarray
    state_p: np.ndarray
    input_rows: np.ndarray
    input_bounds: np.ndarray
    input_p: np.ndarray
    f_state: np.ndarray
    f_input: np.ndarray
    x_hat0: np.ndarray
    zeta: np.ndarray
    z_state: np.ndarray
    z_input: np.ndarray
    terminal_H: np.ndarray
    terminal_h: np.ndarray
    influenced: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    T: np.ndarray | None = None
    coordinates: str = "plant"

    FORMAT = "stochmpc.AgentDesign/1"
    SCALAR_FIELDS = ("name", "index", "N", "tightening", "self_weight", "coupling_blocks", "coordinates")
    ROW_FIELDS = {"state_rows": "n", "input_rows": "m", "terminal_H": "n"}

    @property
    def F(self) -> np.ndarray:
        """A_ii + B_i K_i."""
        return self.A + self.B @ self.K

    @property
    def G(self) -> np.ndarray:
        """B_{w,i} W_i B_{w,i}'."""
        return self.Bw @ self.W @ self.Bw.T

    def couplings(self) -> list[np.ndarray]:
        """The scaled blocks sqrt(c_ij) A_ij, one per neighbour."""
        return [np.asarray(c, dtype=float).reshape(self.n, -1) for c in self.coupling_blocks]

    def state_rhs(self, X: np.ndarray) -> np.ndarray:
        """Right-hand sides of X_hat (6.22): x^max - f sqrt(b' X b) (6.15) - h_Z(b)."""
        sd = np.sqrt(np.maximum(np.einsum("ri,ij,rj->r", self.state_rows, X, self.state_rows), 0.0))
        return self.state_bounds - self.f_state * sd - self.z_state

    def input_rhs(self, X: np.ndarray) -> np.ndarray:
        """Right-hand sides of U_hat (6.22): u^max - f sqrt(c' K X K' c) (6.16) - h_{KZ}(c)."""
        KX = self.K @ X @ self.K.T
        sd = np.sqrt(np.maximum(np.einsum("ri,ij,rj->r", self.input_rows, KX, self.input_rows), 0.0))
        return self.input_bounds - self.f_input * sd - self.z_input

    @property
    def transform(self) -> np.ndarray:
        """T_i (the identity when the design has none)."""
        return np.eye(self.n) if self.T is None else self.T

    @classmethod
    def _fix_shapes(cls, kwargs: dict) -> None:
        super()._fix_shapes(kwargs)
        n = len(kwargs["A"])
        if kwargs.get("T") is not None:
            kwargs["T"] = np.asarray(kwargs["T"], dtype=float).reshape(n, n)
        if kwargs.get("coordinates") is None:
            kwargs["coordinates"] = "plant"
        kwargs["Xtilde0"] = np.asarray(kwargs["Xtilde0"]).reshape(-1, n, n)
        for k in ("neighbours", "influenced"):
            kwargs[k] = np.asarray(kwargs[k], dtype=int).reshape(-1)
        kwargs["coupling_weights"] = np.asarray(kwargs["coupling_weights"], dtype=float).reshape(-1)
        kwargs["coupling_blocks"] = [np.asarray(c, dtype=float).tolist() for c in kwargs["coupling_blocks"]]


@dataclass(frozen=True, eq=False)
class DPSMPCDesign:
    """The Chapter 6 design of a whole network: one :class:`AgentDesign` per subsystem plus network-level facts.

    Attributes
    ----------
    agents : tuple of AgentDesign
    names : tuple of str
    gain : str
        How K was obtained: ``"lmi"`` or ``"lq"``.
    variance_weights : str
        The weights of the bound (6.13): ``"uniform"`` (Lemma 5) or ``"proportional"``.
    nominal_set_scale : float
        theta: X_hat_0^[i] = theta * s_i (§6.3 trade-off).
    contraction : float
        Spectral radius of the positive map of (6.13) (< 1: Assumption 4).
    trace_Xss : float or None
        tr X_ss of Theorem 3 (None when the network is too large for the collective Lyapunov equation).
    design_seconds : float
        Wall time of the design.
    elementwise_radius : float or None
        Spectral radius of the non-negative matrix of Assumption 3's LP in the chosen coordinates,
        blockdiag|T_i^-1 F_ii T_i| + |T_i^-1 A_ij T_j| (< 1: a box Z exists); None above ``xss_limit`` states.
    """

    agents: tuple
    names: tuple
    N: int
    gain: str
    variance_weights: str
    nominal_set_scale: float
    contraction: float
    trace_Xss: float | None
    rho_closed_loop: float | None
    design_seconds: float = 0.0
    timings: dict = field(default_factory=dict)
    elementwise_radius: float | None = None

    FORMAT = "stochmpc.DPSMPCDesign/1"

    @property
    def M(self) -> int:
        return len(self.agents)

    def agent(self, name_or_index) -> AgentDesign:
        i = self.names.index(name_or_index) if isinstance(name_or_index, str) else int(name_or_index)
        return self.agents[i]

    def theorem3(self) -> dict:
        """Theorem 3: E||x_t||^2 -> tr X_ss (X_ss of the collective A + B K)."""
        return {"trace_Xss": self.trace_Xss, "rho_A_plus_BK": self.rho_closed_loop}

    def summary(self) -> str:
        lines = [f"distributed p-SMPC design (Chapter 6): M = {self.M} agents, N = {self.N}, gain by {self.gain}, "
                 f"{self.variance_weights} weights in (6.13)",
                 f"  positive map of (6.13): spectral radius {self.contraction:.4f} (< 1: Assumption 4)",
                 f"  X_hat_0 scale theta = {self.nominal_set_scale:.4g}"]
        moved = [f"{a.name} ({a.coordinates})" for a in self.agents if a.coordinates != "plant"]
        if moved:
            lines.append(f"  Z is a box in the coordinates of the local loop's modes of {', '.join(moved[:8])}"
                         f"{' ...' if len(moved) > 8 else ''}: a parallelotope in the plant's (Assumption 3)")
        if self.elementwise_radius is not None and any(len(a.neighbours) for a in self.agents):
            lines.append(f"  Assumption 3: element-wise spectral radius {self.elementwise_radius:.4f} in those coordinates "
                         "(< 1: a box Z exists)")
        if self.trace_Xss is not None:
            lines.append(f"  Theorem 3: tr X_ss = {self.trace_Xss:.4g}, rho(A + B K) = {self.rho_closed_loop:.4f}")
        for a in self.agents[:8]:
            lines.append(f"  {a.name}: K = {np.array2string(a.K, precision=3)}, c_ii = {a.self_weight:.3g}, "
                         f"|N_i| = {len(a.neighbours)}, Z half-widths {np.array2string(a.zeta, precision=3)}, "
                         f"X_F {a.terminal_H.shape[0]} half-spaces")
        if self.M > 8:
            lines.append(f"  ... and {self.M - 8} more agents")
        return "\n".join(lines)

    __str__ = summary

    def to_dict(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "agents"}
        out["names"] = list(self.names)
        out["agents"] = [a.to_dict() for a in self.agents]
        out["format"] = self.FORMAT
        return out

    @classmethod
    def from_dict(cls, data: dict) -> DPSMPCDesign:
        if not isinstance(data, dict) or data.get("format") != cls.FORMAT:
            raise InputError("design", f"not a {cls.FORMAT} document")

        def build():
            kwargs = {f.name: data.get(f.name) for f in fields(cls)}
            kwargs["agents"] = tuple(AgentDesign.from_dict(a) for a in data["agents"])
            kwargs["names"] = tuple(data["names"])
            kwargs["timings"] = dict(data.get("timings") or {})
            return cls(**kwargs)
        return checked_build(cls.FORMAT, build)

    def save(self, path) -> None:
        """Write JSON (no pickle)."""
        write_json_document(path, self.to_dict())

    @classmethod
    def load(cls, path) -> DPSMPCDesign:
        return cls.from_dict(read_json_document(path, cls.FORMAT))


# ============================================================================ step 1: the decentralised gain
def lemma5_weights(network: Network, F_blocks: list[np.ndarray], rule: str = "uniform") -> tuple[np.ndarray, dict]:
    """Coefficients c of the block-diagonal bound: X~_i+ = sum_j c_ij F_ij X~_j F_ij' + G_i.

    Lemma 5 rests on (sum_h a_h)' X (sum_h a_h) <= sum_h a_h' X a_h / alpha_h for alpha_h > 0 with
    sum_h alpha_h <= 1 over the non-zero blocks F_hj of column j (weighted Cauchy-Schwarz); c_hj = 1/alpha_hj.

    * ``"uniform"``: alpha = 1/nu_j, nu_j the number of non-zero blocks of column j, j included: Lemma 5 as
      its proof (§6.4.1) has it (block (i, j) scaled by the *source's* count).
    * ``"proportional"``: alpha_hj proportional to ||F_hj||_2, the minimiser of the scalar bound: weak couplings
      get large coefficients on small blocks, the agent's own F_jj a coefficient close to 1.
    * ``"printed"``: (6.13) as printed, block (i, j) scaled by nu_i = |{j : A_ji != 0}| (not a valid bound in
      general; kept to test that claim).

    Returns ``(c_self, c)``: c_self[i] = c_ii, c[(i, j)] = c_ij for j in N_i.
    """
    M = network.M
    c_self = np.ones(M)
    c = {}
    if rule == "printed":
        nu_col = np.array([len(network.influenced(i)) + (1 if np.any(network.agents[i].A) else 0) for i in range(M)])
        nu_col = np.maximum(nu_col, 1)
        for i in range(M):
            c_self[i] = nu_col[i]
            for j in network.neighbours(i):
                c[(i, j)] = float(nu_col[i])
        return c_self, c
    for j in range(M):
        members = [(j, np.linalg.norm(F_blocks[j], 2))] if np.any(F_blocks[j]) else []
        members += [(h, np.linalg.norm(network.block(h, j), 2)) for h in network.influenced(j)]
        if rule == "uniform":
            alpha = {h: 1.0 / max(len(members), 1) for h, _ in members}
        elif rule == "proportional":
            total = sum(w for _, w in members)
            alpha = {h: w / total for h, w in members}
        else:
            raise InputError("controller.variance_weights", f"must be one of {', '.join(WEIGHTS)}, got {rule!r}")
        for h, a in alpha.items():
            if h == j:
                c_self[j] = 1.0 / a
            else:
                c[(h, j)] = 1.0 / a
    return c_self, c


def bound_step(network: Network, F_blocks: list[np.ndarray], weights, X: list[np.ndarray],
               G: list[np.ndarray]) -> list[np.ndarray]:
    """One step of the block-diagonal bound (6.13) for the whole network (offline, and the tests of Lemma 5)."""
    c_self, c = weights[0], weights[1]
    out = []
    for i in range(network.M):
        Y = c_self[i] * F_blocks[i] @ X[i] @ F_blocks[i].T + G[i]
        for j in network.neighbours(i):
            Aij = network.block(i, j)
            Y = Y + c[(i, j)] * Aij @ X[j] @ Aij.T
        out.append(0.5 * (Y + Y.T))
    return out


def _noise_blocks(network: Network) -> list[np.ndarray]:
    return [a.Bw @ a.noise.cov @ a.Bw.T for a in network.agents]


def _local_lq_gains(network: Network, Q, R) -> list[np.ndarray]:
    out = []
    for i, a in enumerate(network.agents):
        try:
            K, _ = lqr_gain(a.A, a.B, Q[i], R[i])
        except (np.linalg.LinAlgError, ValueError):
            raise InputError(f"network.agents[{i}].B", f"(A_ii, B_i) of agent {a.name!r} is not stabilisable") from None
        out.append(K)
    return out


def lmi_gains(network: Network, Q, R, weights) -> list[np.ndarray]:
    """Decentralised K = diag(K_i) from one LMI in the covariance form (after [12], with Lemma 5's scaling).

    Variables Y_i > 0, L_i = K_i Y_i and Z_i; for every agent

        [ Y_i - sum_{j in N_i} c_ij A_ij Y_j A_ij' - G_i - eps I    sqrt(c_ii) (A_ii Y_i + B_i L_i) ]
        [ (.)'                                                      Y_i                             ] >= 0,

        [ Z_i  R_i^1/2 L_i ;  (.)'  Y_i ] >= 0,

    minimising sum_i tr(Q_i Y_i) + tr(Z_i). The first LMI says Y >= L(Y) + G + eps I for the positive
    map L of (6.13); hence L contracts (Assumption 4, with X_bar <= Y), every sqrt(c_ii) F_ii is Schur
    (so every A_ii + B_i K_i is, and (6.26) has a solution) and, by Lemma 5, F Y F' < Y (A + B K is Schur:
    Assumption 2(ii)). The objective is the bound on the stationary E[x'Qx + u'Ru] of the error
    feedback that the bound X~ implies, so the gain is chosen for the variance that tightens the constraints.
    """
    import cvxpy as cp

    G = _noise_blocks(network)
    scale = max(1e-12, max(float(np.abs(g).max()) for g in G))
    Ys, Ls, Zs, cons = [], [], [], []
    for a in network.agents:
        Ys.append(cp.Variable((a.n, a.n), symmetric=True))
        Ls.append(cp.Variable((a.m, a.n)))
        Zs.append(cp.Variable((a.m, a.m), symmetric=True))
    objective = 0
    for i, a in enumerate(network.agents):
        Y, L = Ys[i], Ls[i]
        top = Y - G[i] - STRICT * scale * np.eye(a.n)
        for j in network.neighbours(i):
            Aij = network.block(i, j)
            top = top - weights[1][(i, j)] * Aij @ Ys[j] @ Aij.T
        off = np.sqrt(weights[0][i]) * (a.A @ Y + a.B @ L)
        big = cp.bmat([[top, off], [off.T, Y]])
        cons.append(0.5 * (big + big.T) >> 0)
        Rh = sla.sqrtm(R[i]).real
        small = cp.bmat([[Zs[i], Rh @ L], [(Rh @ L).T, Y]])
        cons.append(0.5 * (small + small.T) >> 0)
        objective = objective + cp.trace(Q[i] @ Y) + cp.trace(Zs[i])
    prob = cp.Problem(cp.Minimize(objective / scale), cons)
    import warnings

    # cvxpy's "Solution may be inaccurate" says nothing to the user: the status is read below and the gain it gives
    # is checked against (6.13) by the caller
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Solution may be inaccurate", category=UserWarning)
        try:
            prob.solve(solver=cp.CLARABEL)
        except cp.error.SolverError:
            prob.solve(solver=cp.SCS, eps=1e-8, max_iters=20000)
    if prob.status not in ("optimal", "optimal_inaccurate") or Ys[0].value is None:
        raise InputError("controller.gain", f"the decentralised-gain LMI has no solution ({prob.status}): no "
                         "decentralised K makes the variance bound (6.13) contract (Assumptions 2 and 4)")
    return [np.linalg.solve(Ys[i].value.T, Ls[i].value.T).T for i in range(network.M)]


def _positive_map_operator(network: Network, F_blocks, weights) -> sp.csr_matrix:
    """The linear map X -> L(X) of (6.13) (coefficients ``weights``) on the stacked vec(X_i), as a sparse matrix."""
    sizes = [a.n * a.n for a in network.agents]
    off = np.concatenate([[0], np.cumsum(sizes)])
    rows, cols, vals = [], [], []

    def put(i, j, M):
        r, c = np.nonzero(M)        # the triplets coo_matrix(M) takes (same order), without its 100 us of checks
        rows.append(r + off[i])
        cols.append(c + off[j])
        vals.append(M[r, c])

    for i in range(network.M):
        Fi = F_blocks[i]
        put(i, i, weights[0][i] * np.kron(Fi, Fi))            # vec(F X F') = (F kron F) vec(X)
        for j in network.neighbours(i):
            Aij = network.block(i, j)
            put(i, j, weights[1][(i, j)] * np.kron(Aij, Aij))
    n = off[-1]
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))


def _spectral_radius_positive(L: sp.csr_matrix) -> float:
    """Spectral radius of a positive (cone-preserving) map, by power iteration from identity blocks' vec."""
    n = L.shape[0]
    if n <= 400:
        return spectral_radius(L.toarray())
    try:
        vals = spla.eigs(L, k=1, which="LM", return_eigenvectors=False, maxiter=5000, tol=1e-10)
        return float(np.abs(vals).max())
    except spla.ArpackNoConvergence:  # pragma: no cover - fall back to the Gelfand formula
        v = np.ones(n)
        r = 0.0
        for _ in range(2000):
            w = L @ v
            r = np.linalg.norm(w) / max(np.linalg.norm(v), 1e-300)
            v = w / max(np.linalg.norm(w), 1e-300)
        return float(r)


def _check_gain(network: Network, K: list[np.ndarray], rule: str):
    """(F blocks, weights, contraction, reason): reason is None when Assumptions 2 and 4 hold.

    ``rule = "auto"`` takes Lemma 5's uniform weights when the bound contracts with them, the
    proportional weights otherwise.
    """
    F = [a.A + a.B @ K[i] for i, a in enumerate(network.agents)]
    for i, f in enumerate(F):
        r = spectral_radius(f)
        if r >= RHO_MAX:
            return F, None, None, f"A_ii + B_i K_i of agent {network.agents[i].name!r} is not Schur (rho {r:.4g})"
    rho = np.inf
    weights = None
    for candidate in (("uniform", "proportional") if rule == "auto" else (rule,)):
        weights = lemma5_weights(network, F, candidate)
        rho = _spectral_radius_positive(_positive_map_operator(network, F, weights))
        if rho < RHO_MAX:
            return F, (weights[0], weights[1], candidate), rho, None
    return F, None, rho, (f"the variance bound (6.13) does not contract (spectral radius {rho:.4g} >= 1 with "
                          f"{candidate} weights): Assumption 4 has no PSD solution X_bar")


# ============================================================================ step 3: X_bar of (6.21)
def solve_xbar(network: Network, F_blocks, weights, G) -> list[np.ndarray]:
    """X_bar_i of (6.21): (I - L) vec(X_bar) = vec(G), one sparse solve (L contracts, so the solution is PSD)."""
    Lop = _positive_map_operator(network, F_blocks, weights)
    rhs = np.concatenate([g.reshape(-1) for g in G])
    x = spla.spsolve((sp.identity(Lop.shape[0], format="csc") - Lop.tocsc()), rhs)
    out, k = [], 0
    for i, a in enumerate(network.agents):
        X = x[k:k + a.n * a.n].reshape(a.n, a.n)
        k += a.n * a.n
        X = 0.5 * (X + X.T)
        if np.linalg.eigvalsh(X).min() < -1e-9 * max(1.0, np.abs(X).max()):
            raise InputError(f"network.agents[{i}].noise.cov", f"(6.21) has no PSD solution for agent {a.name!r}")
        out.append(X)
    return out


# ============================================================================ step 4: boxes X_hat_0 and Z
def _stationary_rows(a, K, Xbar, f_state, f_input):
    """(6.24): right-hand sides of the stationary tightened rows of one agent."""
    sb = np.array([c.b for c in a.constraints if c.kind == "state"])
    srows = np.array([c.a for c in a.constraints if c.kind == "state"]).reshape(-1, a.n)
    ib = np.array([c.b for c in a.constraints if c.kind == "input"])
    irows = np.array([c.a for c in a.constraints if c.kind == "input"]).reshape(-1, a.m)
    s_sd = np.sqrt(np.maximum(np.einsum("ri,ij,rj->r", srows, Xbar, srows), 0)) if len(sb) else np.zeros(0)
    KX = K @ Xbar @ K.T
    i_sd = np.sqrt(np.maximum(np.einsum("ri,ij,rj->r", irows, KX, irows), 0)) if len(ib) else np.zeros(0)
    return srows, sb - f_state * s_sd, irows, ib - f_input * i_sd


def _box_shape(srows: np.ndarray, beta: np.ndarray, n: int, bounded=None) -> np.ndarray:
    """s: half-widths of a box inside {x : b_r' x <= beta_r} (|b_r|' s <= beta_r), each axis as wide as its rows allow.

    An axis that no row touches is not constrained (``inf``), unless it is in ``bounded`` (default: every axis):
    that one gets the agent's widest constrained width (1 when the agent has none).
    """
    s = np.full(n, np.inf)
    for r, b in zip(srows, beta):
        w = np.abs(r)
        for c in np.flatnonzero(w):
            s[c] = min(s[c], max(b, 0.0) / w.sum())
    finite = s[np.isfinite(s)]
    fill = float(finite.max()) if finite.size else 1.0
    bounded = np.ones(n, dtype=bool) if bounded is None else np.asarray(bounded, dtype=bool)
    return np.where(np.isfinite(s) | ~bounded, np.where(np.isfinite(s), s, np.inf), fill)


def abs_dot(M: np.ndarray, w: np.ndarray) -> np.ndarray:
    """|M| w for half-widths w that may be ``inf``, with 0 inf = 0: the support of the box {|xi| <= w} in the rows of M."""
    Mabs = np.abs(M)
    fin = np.isfinite(w)
    if fin.all():
        return Mabs @ w
    out = Mabs[:, fin] @ w[fin]
    return np.where(Mabs[:, ~fin].max(axis=1, initial=0.0) > 0, np.inf, out)


# ---------------------------------------------------------------------------- the coordinates T_i of the boxes
COND_MAX = 1e8        # a modal basis worse conditioned than this (nearly defective modes) is not used


def elementwise_radius(M: np.ndarray) -> float:
    """rho(|M|). A box {|xi| <= zeta}, zeta > 0, with |M| zeta < zeta exists iff this is < 1 (Perron-Frobenius):
    the condition Assumption 3 puts on a local loop, in the coordinates of the box."""
    M = np.asarray(M, dtype=float)
    return spectral_radius(np.abs(M)) if M.size else 0.0


def modal_transform(F: np.ndarray) -> np.ndarray | None:
    """T with T^-1 F T in real modal (real Jordan, diagonalisable) form, or ``None`` when F is (nearly) defective.

    A real eigenvalue gets its eigenvector; a pair sigma +- i omega gets (Re v, Im v), the block
    [[sigma, omega], [-omega, sigma]] (up to the columns' scaling), whose element-wise spectral radius
    |sigma| + |omega| = r (|cos phi| + |sin phi|) is the least that any real basis of that plane gives
    (a 2 x 2 real similarity keeps trace and determinant, and rho(|M|) is then least with equal diagonal).
    The phase of v is chosen so that Re v and Im v are orthogonal; every column has unit length. As
    Chapter 7 builds E_i (7.18) in these coordinates; modes ordered by decreasing modulus.
    """
    F = np.asarray(F, dtype=float)
    n = F.shape[0]
    lam, V = np.linalg.eig(F)
    scale = max(1.0, float(np.abs(lam).max(initial=0.0)))
    order = sorted(range(n), key=lambda k: (-round(abs(lam[k]), 12), -lam[k].imag))
    used = np.zeros(n, dtype=bool)
    cols = []
    for k in order:
        if used[k]:
            continue
        used[k] = True
        if abs(lam[k].imag) <= 1e-12 * scale:
            cols.append(V[:, k].real)
            continue
        partner = min((q for q in range(n) if not used[q]), key=lambda q: abs(lam[q] - np.conj(lam[k])), default=None)
        if partner is None:
            return None
        used[partner] = True
        v = V[:, k] if lam[k].imag > 0 else V[:, partner]
        p, q = v.real, v.imag
        phi = 0.5 * np.arctan2(-2 * p @ q, p @ p - q @ q)       # Re(e^{i phi} v) orthogonal to Im(e^{i phi} v)
        w = np.exp(1j * phi) * v
        cols += [w.real, w.imag]
    T = np.column_stack(cols)
    norms = np.linalg.norm(T, axis=0)
    if np.any(norms == 0):
        return None
    T = T / norms
    if not np.all(np.isfinite(T)) or np.linalg.cond(T) > COND_MAX:
        return None
    return T


def schur_transform(F: np.ndarray) -> np.ndarray:
    """The orthogonal U of the real Schur form U' F U (LAPACK's standardised 2 x 2 blocks [[a, b], [c, a]], b c < 0).

    Upper block-triangular, so its element-wise spectral radius is that of its diagonal blocks: the same as
    the modal form's, with a perfectly conditioned T; used where the modal basis is nearly defective.
    """
    _, U = sla.schur(np.asarray(F, dtype=float), output="real")
    return U


def _transformed(network: Network, F_blocks, T) -> tuple[list, dict, dict]:
    """T_i^-1 F_ii T_i, T_i^-1 A_ij T_j (what Z^[j] does to agent i) and T_i^-1 A_ij (what the plant-coordinate box
    X_hat_0^[j] does), the plant's blocks where T_i is ``None``."""
    M = network.M
    T = [None] * M if T is None else T
    Tinv = [None if t is None else np.linalg.inv(t) for t in T]
    Ft = [F_blocks[i] if T[i] is None else Tinv[i] @ F_blocks[i] @ T[i] for i in range(M)]
    C, D = {}, {}
    for i in range(M):
        for j in network.neighbours(i):
            Aij = network.block(i, j)
            if Tinv[i] is not None:
                Aij = Tinv[i] @ Aij
            D[(i, j)] = Aij
            C[(i, j)] = Aij if T[j] is None else Aij @ T[j]
    return Ft, C, D


def _rpi_lp(network: Network, Ft, C, D, shapes) -> list[np.ndarray] | None:
    """The LP of :func:`rpi_boxes` in given coordinates; ``None`` when it has no solution."""
    off = np.concatenate([[0], np.cumsum([a.n for a in network.agents])])
    n = off[-1]
    rows, cols, vals = [], [], []
    c_rhs = np.zeros(n)
    for i in range(network.M):
        blk = np.abs(Ft[i]) - np.eye(network.agents[i].n)
        r, c = np.nonzero(blk)
        rows.append(r + off[i]), cols.append(c + off[i]), vals.append(blk[r, c])
        for j in network.neighbours(i):
            Aij = np.abs(C[(i, j)])
            r, c = np.nonzero(Aij)
            rows.append(r + off[i]), cols.append(c + off[j]), vals.append(Aij[r, c])
            c_rhs[off[i]:off[i + 1]] -= abs_dot(D[(i, j)], shapes[j])
    if not np.all(np.isfinite(c_rhs)):
        return None
    A_ub = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    res = linprog(np.ones(n), A_ub=A_ub, b_ub=c_rhs, bounds=[(0, None)] * n, method="highs")
    if res.status != 0:
        return None
    z = res.x
    return [z[off[i]:off[i + 1]] for i in range(network.M)]


def network_elementwise_radius(network: Network, Ft, C, limit: int = 4000) -> tuple[float | None, int | None]:
    """(rho, agent): the spectral radius of the non-negative matrix blockdiag|F~_ii| + |C_ij| of the LP, and the
    agent whose incoming couplings weigh most in it (left x right Perron vector); ``(None, None)`` above ``limit``."""
    off = np.concatenate([[0], np.cumsum([a.n for a in network.agents])])
    n = int(off[-1])
    if n > limit:
        return None, None
    P = np.zeros((n, n))
    for i in range(network.M):
        P[off[i]:off[i + 1], off[i]:off[i + 1]] = np.abs(Ft[i])
    Pc = np.zeros((n, n))
    for (i, j), Cij in C.items():
        Pc[off[i]:off[i + 1], off[j]:off[j + 1]] = np.abs(Cij)
    lam, R = np.linalg.eig(P + Pc)
    k = int(np.argmax(lam.real))
    rho = float(np.abs(lam).max())
    lamL, L = np.linalg.eig((P + Pc).T)
    right, left = np.abs(R[:, k].real), np.abs(L[:, int(np.argmax(lamL.real))].real)
    weight = left[:, None] * Pc * right[None, :]
    per_agent = [float(weight[off[i]:off[i + 1]].sum()) for i in range(network.M)]
    return rho, int(np.argmax(per_agent))


def rpi_boxes(network: Network, F_blocks, shapes: list[np.ndarray], T=None) -> list[np.ndarray]:
    """zeta_1: the smallest RPI set Z = Z^[1] x ... x Z^[M], Z^[i] = {T_i xi : |xi| <= zeta_i}, for the boxes
    X_hat_0^[i] = {|x| <= shapes_i} (Assumption 3).

    In the coordinates xi_i = T_i^-1 z_i the RPI condition of (6.19) row by row is
    |T_i^-1 F_ii T_i| zeta_i + sum_j (|T_i^-1 A_ij T_j| zeta_j + |T_i^-1 A_ij| a_j) <= zeta_i (the last term is
    the support of T_i^-1 D^[i] of (6.20)), linear in zeta; the LP minimises sum zeta over it (its optimum is the
    least fixed point). One sparse LP. ``T`` is one T_i (or ``None``: the plant's coordinates) per agent, or
    ``None`` for the plant's coordinates everywhere. With T_i = I it is the box condition
    |F_ii| zeta_i + sum_j |A_ij| (zeta_j + a_j) <= zeta_i.
    """
    Ft, C, D = _transformed(network, F_blocks, T)
    z = _rpi_lp(network, Ft, C, D, shapes)
    if z is None:
        raise InputError("network.couplings", _no_rpi_reason(network, F_blocks, Ft, C, None))
    return z


def _no_rpi_reason(network: Network, F_blocks, Ft, C, best_labels) -> str:
    """Why no box Z exists: the agent whose local loop no tried coordinates make element-wise stable, or the
    network's element-wise radius and the agent whose incoming couplings weigh most in it."""
    head = "no rectangular RPI set Z exists for (6.19) (Assumption 3): "
    names = [a.name for a in network.agents]
    where = "in the coordinates of its modes" if best_labels else "in the plant's coordinates"
    local = [elementwise_radius(f) for f in Ft]
    coupled = [i for i in range(network.M) if network.neighbours(i)]
    bad = [i for i in coupled if local[i] >= 1]
    if bad:
        i = max(bad, key=lambda k: local[k])
        moved = f" and {local[i]:.4g} in the coordinates of its modes (real Schur and modal form)" if best_labels else ""
        return (head + f"the loop A_ii + B_i K_i of agent {names[i]!r} is stable (spectral radius "
                f"{spectral_radius(F_blocks[i]):.4g}) but its element-wise spectral radius is "
                f"{elementwise_radius(F_blocks[i]):.4g} in the plant's coordinates{moved}, >= 1, so no box or "
                "parallelotope is invariant for it (a complex mode r e^(+-i phi) needs r (|cos phi| + |sin phi|) < 1); "
                "give that agent a better damped loop: a larger controller.Q or a smaller controller.R, or another "
                "controller.gain")
    rho, k = network_elementwise_radius(network, Ft, C)
    worst = max(coupled, key=lambda q: local[q]) if coupled else 0
    into = f"most of it from the couplings into agent {names[k]!r}" if k is not None else \
        f"largest local one: agent {names[worst]!r}"
    if rho is not None and rho < 1:          # only numerics can fail the LP then
        return head + f"the LP of the box Z failed although the network's element-wise spectral radius is {rho:.4g}"
    rtext = f"{rho:.4g}" if rho is not None else ">= 1"
    return (head + f"every local loop is element-wise stable {where} (largest: agent {names[worst]!r}, "
            f"{local[worst]:.4g}) but with the couplings the network's element-wise spectral radius in them is "
            f"{rtext} ({into}): the couplings are too strong for the decentralised gain; weaken the couplings "
            "(network.couplings A) or choose gains that contract faster (controller.Q/R, controller.gain)")


def choose_coordinates(network: Network, F_blocks, stationary) -> tuple[list, list, list, list]:
    """(T, labels, shapes, zeta_1): the boxes X_hat_0^[i] (half-widths ``shapes``) and coordinates T_i in which
    Z^[i] is a box and the LP of :func:`rpi_boxes` has a solution.

    The plant's coordinates everywhere first (so a network that designed in them keeps every number); then
    the real Schur basis of A_ii + B_i K_i (orthogonal, the least local element-wise radius: that of the
    modes) for each agent whose loop is not element-wise stable in the plant's, then for every agent; then
    the same with the real modal basis. The first assignment whose LP has a solution is taken. The Schur
    basis comes first because it is orthogonal: T_i^-1 A_ij T_j keeps the 2-norm of A_ij, where the modal
    basis of two close modes is ill-conditioned (condition number 8.7 on the coupled mass-spring-dampers)
    and can magnify the couplings by as much.

    X_hat_0^[i] stays a box in the plant's coordinates: (6.20) needs it bounded only, not invariant, and a
    box there keeps the constraints' own shape (on the coupled mass-spring-dampers with |p| <= 0.35 m and
    |u| <= 1.5 N, a box in the Schur coordinates refused x_0 = (0.3 m, 0): the nominal path from there leaves the
    rotated box; the plant's box admits it). An axis that no constraint touches gets no width (``inf``) unless
    it enters a neighbour's dynamics; then (6.20) needs it bounded and its half-width is the one at which it
    disturbs the neighbours as much as the agent's most disturbing constrained axis (column norms of A_hi).

    Raises
    ------
    ValueError (InputError)
        ``network.couplings``, naming the agent and the element-wise spectral radius (see :func:`_no_rpi_reason`).
    """
    M = network.M

    def shape(i):
        srows, sbeta = stationary[i][0], stationary[i][1]
        n = network.agents[i].n
        reach = np.zeros(n)             # how strongly each axis of agent i enters its neighbours' dynamics
        for h in network.influenced(i):
            reach += (network.block(h, i) ** 2).sum(axis=0)
        reach = np.sqrt(reach)
        s = _box_shape(srows, sbeta, n, reach > 0)
        free = np.isinf(_box_shape(srows, sbeta, n, np.zeros(n, dtype=bool))) & (reach > 0)
        known = ~free & np.isfinite(s) & (reach > 0)
        ref = float(np.max(reach[known] * s[known], initial=0.0))
        if free.any() and ref > 0:
            # an axis without a constraint that feeds a coupling must still be bounded ((6.20) needs D bounded): it
            # may disturb the neighbours as much as the agent's most disturbing constrained axis (units consistent)
            s = np.where(free, ref / np.where(free, reach, 1.0), s)
        return s

    shapes = [shape(i) for i in range(M)]          # X_hat_0 is a box in the plant's coordinates whatever T

    tried = []

    def attempt(choice):
        T = [c[1] for c in choice]
        if any(t is not None for t in T):
            key = tuple(c[0] for c in choice)
            if key in tried:
                return None
            tried.append(key)
        Ft, C, D = _transformed(network, F_blocks, None if all(t is None for t in T) else T)
        z = _rpi_lp(network, Ft, C, D, shapes)
        return None if z is None else (T, [c[0] for c in choice], shapes, z)

    plant = [("plant", None)] * M
    got = attempt(plant)
    if got is not None:
        return got
    schur = [("schur", schur_transform(F_blocks[i])) for i in range(M)]
    modal = []
    for i in range(M):
        T = modal_transform(F_blocks[i])
        modal.append(schur[i] if T is None else ("modal", T))
    weak = [elementwise_radius(F_blocks[i]) >= 1 for i in range(M)]      # plant's coordinates fail locally
    for basis in (schur, modal):
        for choice in ([basis[i] if weak[i] else plant[i] for i in range(M)], basis):
            got = attempt(choice)
            if got is not None:
                return got
    best = schur            # the least local element-wise radius (that of the modes), with the best conditioned T
    Ft, C, _ = _transformed(network, F_blocks, [c[1] for c in best])
    raise InputError("network.couplings", _no_rpi_reason(network, F_blocks, Ft, C, [c[0] for c in best]))


# ============================================================================ the design
def _per_agent(name: str, value, network: Network, dim: str, definite: bool) -> list[np.ndarray]:
    if isinstance(value, (list, tuple)) and value and all(np.ndim(v) == 2 for v in value) and len(value) == network.M:
        return [weight_matrix(f"{name}[{i}]", v, getattr(a, dim), definite=definite)
                for i, (v, a) in enumerate(zip(value, network.agents))]
    return [weight_matrix(name, value, getattr(a, dim), definite=definite) for a in network.agents]


def _gain_for(network: Network, Q, R, gain: str, variance_weights: str):
    """Step 1-2: (K, F blocks, weights, contraction, "lq" or "lmi")."""
    used = "lq"
    reason = None
    K = _local_lq_gains(network, Q, R)
    if gain in ("auto", "lq"):
        F, weights, rho, reason = _check_gain(network, K, variance_weights)
        if reason is not None and gain == "lq":
            raise InputError("controller.gain", f"the local LQ gains fail: {reason}; try gain = \"lmi\"")
    if gain == "lmi" or reason is not None:
        used = "lmi"
        # the LMI needs the weights before K: those of the LQ gains' F (uniform ones depend on the pattern only)
        F_lq = [a.A + a.B @ K[i] for i, a in enumerate(network.agents)]
        last = None
        for rule in (("uniform", "proportional") if variance_weights == "auto" else (variance_weights,)):
            try:
                K = lmi_gains(network, Q, R, lemma5_weights(network, F_lq, rule))
            except InputError as err:
                last = err
                continue
            F, weights, rho, reason = _check_gain(network, K, rule)
            if reason is None:
                break
        else:
            raise InputError("controller.gain", f"no decentralised stabilising gain makes the variance bound "
                             f"contract: {reason or (last.what if last else '')}")
    return K, F, weights, rho, used


def _variance_window(network: Network, F, weights, G, N: int):
    """Step 3: X_bar (6.21) and the variance window X~_0 .. X~_{N-1} (6.13) from X~_0 = 0."""
    Xbar = solve_xbar(network, F, weights, G)
    window = [[np.zeros((a.n, a.n))] for a in network.agents]
    for _ in range(N - 1):
        nxt = bound_step(network, F, weights, [w[-1] for w in window], G)
        for i in range(network.M):
            window[i].append(nxt[i])
    return Xbar, window


def _stationary(network: Network, tightening: str, K, Xbar):
    """Step 4a: f(p) of every row and the stationary tightened rows (6.24), Assumption 5's first half checked."""
    f_state, f_input, stationary = [], [], []
    for i, a in enumerate(network.agents):
        fs = np.array([f_factor(tightening, c.p) for c in a.constraints if c.kind == "state"])
        fi = np.array([f_factor(tightening, c.p) for c in a.constraints if c.kind == "input"])
        srows, sbeta, irows, ibeta = _stationary_rows(a, K[i], Xbar[i], fs, fi)
        for r, b in enumerate(sbeta):
            if b <= 0:
                raise InputError(f"network.agents[{i}].constraints",
                                 f"Assumption 5 fails for agent {a.name!r}: the stationary tightening (6.24a) of "
                                 f"state constraint {_cname(a, 'state', r)} leaves no room (right-hand side {b:.4g})")
        for r, b in enumerate(ibeta):
            if b <= 0:
                raise InputError(f"network.agents[{i}].constraints",
                                 f"Assumption 5 fails for agent {a.name!r}: the stationary tightening (6.24b) of "
                                 f"input constraint {_cname(a, 'input', r)} leaves no room (right-hand side {b:.4g})")
        f_state.append(fs), f_input.append(fi)
        stationary.append((srows, sbeta, irows, ibeta))
    return f_state, f_input, stationary


@horizon_alias
def design_dpsmpc(network: Network, Q: ArrayLike | Sequence[ArrayLike] = 1.0, R: ArrayLike | Sequence[ArrayLike] = 1.0,
                  N: int = 10, *, tightening: str = "gaussian",
                  gain: str = "auto", variance_weights: str = "auto", nominal_set_scale: float | None = None,
                  xss_limit: int = 600) -> DPSMPCDesign:
    """Offline design of distributed p-SMPC (Chapter 6) for a network of coupled subsystems.

    Parameters
    ----------
    network : Network
    Q, R : weight or list of per-agent weights
        Q_i >= 0, R_i > 0 of (6.25) (a number times identity, a diagonal list, a matrix, or one per agent).
    N : int
        Horizon.
    horizon : int, optional
        Another name for ``N`` (the case files' ``[controller] horizon``), keyword only; giving both with
        different values is a ``ValueError`` naming both.
    tightening : {"gaussian", "cantelli"}
        f(p) of (6.15)-(6.16): N^-1(1 - p) (Gaussian noise) or sqrt((1 - p)/p) (any law).
    gain : {"auto", "lmi", "lq"}
        K_i from the LMI (see :func:`lmi_gains`), the local LQ gains, or the LQ gains when they satisfy
        every assumption (Assumption 3 in the coordinates :func:`choose_coordinates` finds) and the LMI otherwise.
    variance_weights : {"auto", "uniform", "proportional"}
        Coefficients of the bound (6.13), see :func:`lemma5_weights`; ``auto``: Lemma 5's uniform count when
        the bound contracts with it, the proportional weights otherwise.
    nominal_set_scale : float, optional
        theta of X_hat_0 = theta * s (§6.3 trade-off); default: the value maximising the usable nominal region.
    xss_limit : int
        Largest collective state dimension for which tr X_ss (Theorem 3) is computed.

    Returns
    -------
    DPSMPCDesign
        One :class:`~stochmpc.design.distributed.AgentDesign` per subsystem (``design.agents``), in network
        order, with the network-level facts (how K was found, the variance-bound coefficients, Theorem 3's
        tr X_ss). Each agent runs as a :class:`DPSMPCAgent`; ``print(design)`` summarises.

    Raises
    ------
    ValueError (InputError)
        Naming the field: no decentralised stabilising gain, no PSD X_bar, no rectangular RPI set,
        Assumption 5 failing (agent and constraint named), no terminal set.

    Examples
    --------
    >>> import stochmpc as sm
    >>> net = sm.builtin_case("four-tank").network.network               # two coupled two-tank subsystems (§6.5)
    >>> design = sm.design_dpsmpc(net, Q=1.0, R=0.1, horizon=10)
    >>> design.N, design.names
    (10, ('tank12', 'tank34'))
    >>> agents = [sm.DPSMPCAgent(a) for a in design.agents]
    """
    if not isinstance(network, Network):
        raise InputError("network", "must be a stochmpc.Network of Subsystems")
    t_start = time.perf_counter()
    timings = {}
    N = as_int("controller.horizon", N, minimum=1, maximum=MAX_HORIZON)
    if tightening not in TIGHTENINGS:
        raise InputError("controller.tightening", f"distributed p-SMPC tightens with a variance bound, so it takes "
                         f"one of {', '.join(TIGHTENINGS)}, got {tightening!r}")
    if variance_weights not in WEIGHTS:
        raise InputError("controller.variance_weights", f"must be one of {', '.join(WEIGHTS)}, got {variance_weights!r}")
    if gain not in GAINS:
        raise InputError("controller.gain", f"must be one of {', '.join(GAINS)}, got {gain!r}")
    Q = _per_agent("controller.Q", Q, network, "n", definite=True)
    R = _per_agent("controller.R", R, network, "m", definite=True)
    for i, a in enumerate(network.agents):
        if not a.system.is_stabilisable():
            raise InputError(f"network.agents[{i}].B", f"(A_ii, B_i) of agent {a.name!r} is not stabilisable")

    # step 1-2: gain, Lemma 5 weights, contraction of (6.13)
    t0 = time.perf_counter()
    K, F, weights, rho, used = _gain_for(network, Q, R, gain, variance_weights)
    timings["gain_s"] = time.perf_counter() - t0

    # step 3: X_bar (6.21) and the variance window X~_0 .. X~_{N-1} (6.13) from X~_0 = 0
    t0 = time.perf_counter()
    G = _noise_blocks(network)
    Xbar, window = _variance_window(network, F, weights, G, N)
    timings["variance_s"] = time.perf_counter() - t0

    # step 4: coordinates T_i of Z, boxes X_hat_0 = box(theta s) and Z = T_i box(theta zeta_1)
    t0 = time.perf_counter()
    f_state, f_input, stationary = _stationary(network, tightening, K, Xbar)
    try:
        T, labels, shapes, zeta1 = choose_coordinates(network, F, stationary)
    except InputError as err:
        if gain != "auto" or used != "lq":
            raise
        # the local LQ gains meet Assumptions 2 and 4 but not 3: the LMI gain, faster and better damped, may
        try:
            K, F, weights, rho, used = _gain_for(network, Q, R, "lmi", variance_weights)
            Xbar, window = _variance_window(network, F, weights, G, N)
            f_state, f_input, stationary = _stationary(network, tightening, K, Xbar)
            T, labels, shapes, zeta1 = choose_coordinates(network, F, stationary)
        except InputError as second:
            raise InputError(err.where, f"{err.what} (with the local LQ gains; with the LMI gain: {second.where}: "
                             f"{second.what})") from None
    theta = (_scale(network, K, shapes, zeta1, stationary, T) if nominal_set_scale is None
             else float(nominal_set_scale))
    if not 0 < theta:
        raise InputError("controller.nominal_set_scale", f"must be > 0, got {theta:g}")
    timings["sets_s"] = time.perf_counter() - t0

    # steps 5-6: (6.22) margins, Assumption 5, S_i (6.26), X_F (6.28)
    t0 = time.perf_counter()
    agents = []
    for i, a in enumerate(network.agents):
        srows, sbeta, irows, ibeta = stationary[i]
        zeta = theta * zeta1[i]
        xhat0 = theta * shapes[i]
        Ti = np.eye(a.n) if T[i] is None else T[i]
        # h_Z(b) of Z = T box(zeta): |b' T| zeta (the support of a parallelotope)
        z_state = np.abs(srows) @ zeta if T[i] is None else np.abs(srows @ Ti) @ zeta
        z_input = np.abs(irows @ K[i]) @ zeta if T[i] is None else np.abs(irows @ K[i] @ Ti) @ zeta
        for kind, beta, marg in (("state", sbeta, z_state), ("input", ibeta, z_input)):
            for r in np.flatnonzero(beta - marg <= 0):
                raise InputError(f"network.agents[{i}].constraints",
                                 f"Assumption 5 fails for agent {a.name!r}: {kind} constraint {_cname(a, kind, r)} "
                                 f"is exhausted by X_bar_inf (-) Z (right-hand side {beta[r] - marg[r]:.4g}); "
                                 "lower controller.nominal_set_scale or the noise")
        Ftil = np.sqrt(weights[0][i]) * F[i]
        S = sla.solve_discrete_lyapunov(Ftil.T, Q[i] + K[i].T @ R[i] @ K[i])   # least S of (6.26)
        S = 0.5 * (S + S.T)
        box_H, box_h = nominal_box_rows(xhat0)
        H = np.vstack([srows, irows @ K[i], box_H])
        h = np.concatenate([sbeta - z_state, ibeta - z_input, box_h])
        try:
            XF = terminal_set(F[i], H, h, bounded=bool(np.all(np.isfinite(xhat0))))      # (6.28)
        except EmptyTerminalSet as err:
            raise InputError(f"network.agents[{i}].constraints", f"agent {a.name!r}: no terminal set (6.28): "
                             f"{err.what}") from None
        neigh = network.neighbours(i)
        agents.append(AgentDesign(
            name=a.name, index=i, N=N, tightening=tightening, A=a.A, B=a.B, Bw=a.Bw, W=a.noise.cov, Q=Q[i], R=R[i],
            K=K[i], S=S, self_weight=float(weights[0][i]), neighbours=np.array(neigh, dtype=int),
            coupling_weights=np.array([weights[1][(i, j)] for j in neigh], dtype=float),
            coupling_blocks=[(np.sqrt(weights[1][(i, j)]) * network.block(i, j)).tolist() for j in neigh],
            Xbar=Xbar[i], Xtilde0=np.array(window[i]),
            state_rows=srows, state_bounds=np.array([c.b for c in a.constraints if c.kind == "state"]),
            state_p=np.array([c.p for c in a.constraints if c.kind == "state"]),
            input_rows=irows, input_bounds=np.array([c.b for c in a.constraints if c.kind == "input"]),
            input_p=np.array([c.p for c in a.constraints if c.kind == "input"]),
            f_state=f_state[i], f_input=f_input[i], x_hat0=xhat0, zeta=zeta, z_state=z_state, z_input=z_input,
            terminal_H=XF.H, terminal_h=XF.h, influenced=np.array(network.influenced(i), dtype=int),
            T=Ti, coordinates=labels[i]))
    timings["terminal_s"] = time.perf_counter() - t0

    # step 7: Theorem 3
    t0 = time.perf_counter()
    trace, rho_cl = _theorem3(network, K, G, xss_limit)
    erad = network_elementwise_radius(network, *_transformed(network, F, T)[:2], limit=xss_limit)[0]
    timings["theorem3_s"] = time.perf_counter() - t0
    return DPSMPCDesign(agents=tuple(agents), names=tuple(network.names), N=N, gain=used,
                        variance_weights=weights[2], nominal_set_scale=theta,
                        contraction=float(rho), trace_Xss=trace, rho_closed_loop=rho_cl,
                        design_seconds=time.perf_counter() - t_start, timings=timings, elementwise_radius=erad)


def nominal_box_rows(half_widths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, h) of the box X_hat_0 = {|x| <= a}: x <= a and -x <= a, the rows of unconstrained axes (a = inf) left out."""
    eye = np.eye(len(half_widths))
    fin = np.isfinite(half_widths)
    return np.vstack([eye[fin], -eye[fin]]), np.concatenate([half_widths[fin], half_widths[fin]])


def terminal_set(F: np.ndarray, H: np.ndarray, h: np.ndarray, max_iter: int = 500, bounded: bool = True) -> Polytope:
    """The maximal positively invariant set of x+ = F x inside {H x <= h} (Gilbert and Tan), for (6.28).

    For small n the rows of the next k are tested for implication on the vertices of the current set
    (one Qhull call per iteration, exact for a bounded polytope); otherwise, or when the set may be unbounded
    (``bounded=False``), by LPs (:func:`~stochmpc.sets.maximal_positive_invariant`). The same set either way.
    No rows: the whole space.
    """
    n = F.shape[0]
    if H.shape[0] == 0:
        return Polytope(np.zeros((0, n)), np.zeros(0))
    if n > 4 or np.any(h <= 0) or not bounded:
        return maximal_positive_invariant(F, Polytope(H, h))
    from scipy.spatial import HalfspaceIntersection

    rows, rhs = H.copy(), h.copy()
    M = F.copy()
    for _ in range(max_iter):
        if n == 1:
            lo = -np.min(rhs[rows[:, 0] < 0] / -rows[rows[:, 0] < 0, 0]) if np.any(rows[:, 0] < 0) else -np.inf
            hi = np.min(rhs[rows[:, 0] > 0] / rows[rows[:, 0] > 0, 0]) if np.any(rows[:, 0] > 0) else np.inf
            V = np.array([[lo], [hi]])
        else:
            V = HalfspaceIntersection(np.hstack([rows, -rhs[:, None]]), np.zeros(n)).intersections
        new = H @ M
        if np.all(V @ new.T <= h + 1e-9 * np.maximum(1.0, np.abs(h))):
            return _hull(V) if n > 1 else Polytope(np.array([[1.0], [-1.0]]), np.array([hi, -lo]))
        rows, rhs = np.vstack([rows, new]), np.concatenate([rhs, h])
        M = F @ M
    raise InputError("terminal_set", f"not finitely determined within {max_iter} steps")


def _hull(V: np.ndarray) -> Polytope:
    """The H-form of conv(V) from Qhull's facets, coplanar (triangulated) duplicates merged: no LP needed."""
    from scipy.spatial import ConvexHull

    eq = ConvexHull(V).equations                     # rows (a, c) with a' x + c <= 0 inside, |a| = 1
    key = np.round(eq / np.maximum(np.abs(eq[:, -1:]), 1e-12), 9)
    _, first = np.unique(key, axis=0, return_index=True)
    eq = eq[np.sort(first)]
    return Polytope(eq[:, :-1], -eq[:, -1])


def _cname(a, kind: str, r: int) -> str:
    cons = [c for c in a.constraints if c.kind == kind]
    return f"{r} ({cons[r].name})"


def _scale(network, K, shapes, zeta1, stationary, T=None) -> float:
    """theta maximising min over agents and rows of the relative room left in X_hat_0 cap (X_bar_inf (-) Z).

    Relative to the box s_i (in the coordinates T_i), X_hat_0 has width theta; a state row r keeps
    (beta_r - theta h_Z1(b_r)) / (|b_r' T_i| s_i); the first grows and the second falls with theta, so the
    best theta is where the smallest of them meet. Input rows are kept at least half free of the K Z margin.
    """
    lo, hi = 0.0, np.inf
    T = [None] * network.M if T is None else T
    for i, _a in enumerate(network.agents):
        srows, sbeta, irows, ibeta = stationary[i]
        KT = K[i] if T[i] is None else K[i] @ T[i]
        fin = np.isfinite(shapes[i])
        for r, b in zip(srows, sbeta):
            w = np.abs(r)
            base = w @ shapes[i] if fin.all() else w[fin] @ shapes[i][fin]    # rows touch constrained axes only
            slope = w @ zeta1[i] if T[i] is None else np.abs(r @ T[i]) @ zeta1[i]
            if base > 0:
                hi = min(hi, b / (base + slope))     # theta = (b - theta slope) / base
        for r, b in zip(irows, ibeta):
            slope = np.abs(r @ KT) @ zeta1[i]
            if slope > 0:
                hi = min(hi, 0.5 * b / slope)
    return float(hi if np.isfinite(hi) else 1.0) if hi > lo else 1.0


def _theorem3(network: Network, K, G, limit: int):  # noqa: D401
    """tr X_ss of Theorem 3 and rho(A + B K); X_ss from the collective Lyapunov equation (dense, up to ``limit`` states)."""
    n = int(network.offsets("n")[-1])
    A = network.collective_A(sparse=True)
    B = network.collective_B(sparse=True)
    Kc = sp.block_diag([sp.coo_matrix(k) for k in K], format="csr")
    F = (A + B @ Kc).tocsr()
    if n > limit:
        return None, None
    Fd = F.toarray()
    Xss = sla.solve_discrete_lyapunov(Fd, sla.block_diag(*G))
    return float(np.trace(Xss)), spectral_radius(Fd)
