"""Off-line design of robust distributed predictive control for tracking (thesis Chapter 7, §7.3 steps 1-4).

Built once, centrally, for an :class:`~stochmpc.network.InteractionNetwork`; the result is one
:class:`DPCAgentDesign` per subsystem, which is all its agent ever reads.

Choices where the chapter leaves them open (each said again where it is made):

* the norm of the rate ball B_{q,eps} (7.6) is q = inf, so (7.30) is a box and the reference disturbance
  W~ of (7.12) a zonotope;
* Delta^chi is the minimal RPI set of (7.12), used through its support function (a rigorous upper bound:
  a truncated series plus a geometric tail), never as a vertex list; Delta_i^chi are its projections;
* E_i (7.18) is a parallelotope (real modes) or polygon-prism (complex pairs) in the modal coordinates of
  F_ii, which is RPI by construction and has 2 n_i (or a few more) facets, so (7.35a) stays small;
* Z_i are boxes; their half-widths are the least fixed point of zeta = h((Cz+DzK)E(zeta)) + delta_z,
  which exists exactly when the network-wide small-gain condition of Assumption 9 holds;
* Sigma_i is the maximal positively invariant set of F_ii inside Delta_i^z and a share of X_hat x U_hat;
* Y_i are boxes, the largest (in relative width) for which (7.25b) holds, found by one LP.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
from numpy.typing import ArrayLike
from scipy.optimize import linprog

from .._checks import MAGNITUDE_LIMIT, WEIGHT_LIMIT, InputError, as_int, as_scalar, horizon_alias, strict_numbers, weight_matrix
from ..network import InteractionNetwork
from ..sets.invariant import maximal_positive_invariant
from ..sets.polytope import Polytope
from .io import PersistentDesign

DIRECTIONS = 64          # directions sampled to bound the radius of a planar set (Fig. 7.4 margins)
TAIL_NORM = 1e-6         # the RPI series is summed until ||F^s|| <= this, then bounded geometrically


class AssumptionFailed(InputError):
    """An assumption of Chapter 7 does not hold on the given network; ``where`` names the agent or field."""


# ---------------------------------------------------------------------- step 1: gains (Assumptions 6-8)
def _lq(A, B, Q, R):
    P = sla.solve_discrete_are(A, B, Q, R)
    return -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


def _rho(M) -> float:
    return float(max(abs(np.linalg.eigvals(M)))) if M.size else 0.0


def block_diagonal_gain(A, B, dims_x, dims_u, Q=None, margin: float = 0.999):
    """A block-diagonal K with A + BK Schur by a block-diagonal Lyapunov LMI (Remark 4, [11]).

    With S = diag(S_i) > 0 and Y = diag(Y_i): [[S, (AS + BY)'], [AS + BY, S]] > 0 gives K = Y S^-1 and
    (A+BK)' S^-1 (A+BK) < S^-1, so A+BK and every diagonal block F_ii are Schur (the diagonal blocks of the
    inequality). The objective keeps K small: min tr(S^-1)-proxy via max log det S with ||Y|| bounded.
    """
    import cvxpy as cp

    n = A.shape[0]
    S_blocks = [cp.Variable((k, k), symmetric=True) for k in dims_x]
    Y_blocks = [cp.Variable((mu, k)) for mu, k in zip(dims_u, dims_x)]
    S = cp.bmat([[S_blocks[i] if i == j else np.zeros((dims_x[i], dims_x[j])) for j in range(len(dims_x))]
                 for i in range(len(dims_x))])
    Y = cp.bmat([[Y_blocks[i] if i == j else np.zeros((dims_u[i], dims_x[j])) for j in range(len(dims_x))]
                 for i in range(len(dims_x))])
    AS = A @ S + B @ Y
    lmi = cp.bmat([[margin * S, AS.T], [AS, S]])
    cons = [0.5 * (lmi + lmi.T) >> 1e-7 * np.eye(2 * n), S >> 1e-4 * np.eye(n), S << 1e4 * np.eye(n)]
    prob = cp.Problem(cp.Minimize(cp.norm(Y, "fro") - 1e-3 * cp.log_det(S)), cons)
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            prob.solve(solver=cp.CLARABEL)
    except cp.error.SolverError:
        return None
    if prob.status not in ("optimal", "optimal_inaccurate"):
        return None
    K = Y.value @ np.linalg.inv(S.value)
    return sla.block_diag(*[K[sum(dims_u[:i]):sum(dims_u[:i + 1]), sum(dims_x[:i]):sum(dims_x[:i + 1])]
                            for i in range(len(dims_x))])


def _augmented(net: InteractionNetwork):
    """(A_chi, B_chi, G) of (7.7e) for the collective chi = (x~_1, e~_1, ..., x~_M, e~_M)."""
    A, B, _ = net.collective()
    dx = [a.n for a in net.agents]
    dp = [a.p for a in net.agents]
    offx = np.concatenate([[0], np.cumsum(dx)])
    offu = net.offsets("m")
    dims = [a.n + a.p for a in net.agents]
    off = np.concatenate([[0], np.cumsum(dims)])
    nchi, m, p = off[-1], offu[-1], sum(dp)
    Ac, Bc, G = np.zeros((nchi, nchi)), np.zeros((nchi, m)), np.zeros((nchi, p))
    offp = np.concatenate([[0], np.cumsum(dp)])
    for i, a in enumerate(net.agents):
        ri = slice(off[i], off[i] + a.n)
        for j, b in enumerate(net.agents):
            Ac[ri, off[j]:off[j] + b.n] = A[offx[i]:offx[i + 1], offx[j]:offx[j + 1]]
        Bc[ri] = B[offx[i]:offx[i + 1]]
        re = slice(off[i] + a.n, off[i + 1])
        Ac[re, off[i]:off[i] + a.n] = -a.C                     # (7.7b): e+ = e + y~+ - C x~
        Ac[re, re] = np.eye(a.p)
        G[re, offp[i]:offp[i + 1]] = np.eye(a.p)               # G_i = [0; I]
    return Ac, Bc, G, off


# ---------------------------------------------------------------------- sets through support functions
class SeriesRPI:
    """The minimal RPI set of d+ = F d + G xi, |xi|_inf <= 1 (a zonotope series), by its support function.

    h(c) = sum_{k<s} ||G' F^k' c||_1 + ||c|| R_s theta / (1 - theta), with theta = ||F^s|| <= TAIL_NORM and
    R_s the radius of the partial sum: an upper bound of the exact support, so tightenings are safe.
    """

    def __init__(self, F: np.ndarray, G: np.ndarray, max_terms: int = 200000):
        gens = []
        Fk = np.eye(F.shape[0])
        for s in range(max_terms):
            gens.append(Fk @ G)
            Fk = F @ Fk
            if s % 16 == 15 and np.linalg.norm(Fk, 2) <= TAIL_NORM:
                break
        else:
            raise InputError("controller.gain", "the reference dynamics (7.12) converge too slowly for an RPI set "
                             "(F_chi nearly unstable)")
        self.generators = np.hstack(gens)
        theta = np.linalg.norm(Fk, 2)
        radius = float(np.linalg.norm(self.generators, axis=0).sum())
        self.tail = radius * theta / (1 - theta)

    def support(self, c: np.ndarray) -> np.ndarray:
        """h(c) for the rows of ``c`` (or one vector)."""
        c = np.atleast_2d(c)
        return np.abs(c @ self.generators).sum(axis=1) + self.tail * np.linalg.norm(c, axis=1)


def planar_radius(support) -> float:
    """An upper bound of max ||v|| over a planar convex set given by its support function."""
    ang = 2 * np.pi * np.arange(DIRECTIONS) / DIRECTIONS
    dirs = np.column_stack([np.cos(ang), np.sin(ang)])
    return float(np.max(support(dirs)) / np.cos(np.pi / DIRECTIONS))


class ModalRPI:
    """An RPI set of e+ = F e + w for w in the zonotope {W xi : |xi|_inf <= 1}: a box (or polygon prism) in
    the modal coordinates of F, scaled so that the modes' own contraction absorbs the disturbance (7.18)."""

    def __init__(self, F: np.ndarray, where: str):
        lam, V = np.linalg.eig(F)
        n = F.shape[0]
        cols, blocks, k = [], [], 0
        order = np.argsort(-np.abs(lam))
        used = np.zeros(n, dtype=bool)
        for idx in order:
            if used[idx]:
                continue
            used[idx] = True
            if abs(lam[idx].imag) < 1e-12:
                cols.append(V[:, idx].real)
                blocks.append(("real", abs(lam[idx].real), k, 1))
                k += 1
            else:
                partner = int(np.argmin(np.abs(lam - np.conj(lam[idx])) + used * 1e9))
                used[partner] = True
                cols += [V[:, idx].real, V[:, idx].imag]
                rho = abs(lam[idx])
                sides = next(s for s in (8, 16, 32, 64, 128, 256) if rho / np.cos(np.pi / s) <= (1 + rho) / 2)
                blocks.append(("pair", rho / np.cos(np.pi / sides), k, sides))
                k += 2
        T = np.column_stack(cols)
        if np.linalg.cond(T) > 1e8:
            raise InputError(where, "the closed-loop matrix F_ii is (nearly) defective: no modal RPI set for (7.18); "
                             "change the local gain (controller.Q/R)")
        self.T, self.Tinv, self.blocks = T, np.linalg.inv(T), blocks
        self.rows, self.owner = [], []     # facet normals in modal coordinates, and their block
        for b, (kind, _, start, sides) in enumerate(blocks):
            if kind == "real":
                for sgn in (1.0, -1.0):
                    r = np.zeros(n)
                    r[start] = sgn
                    self.rows.append(r)
                    self.owner.append(b)
            else:
                for a in 2 * np.pi * np.arange(sides) / sides:
                    r = np.zeros(n)
                    r[start], r[start + 1] = np.cos(a), np.sin(a)
                    self.rows.append(r)
                    self.owner.append(b)
        self.rows, self.owner = np.array(self.rows), np.array(self.owner)
        self.rates = np.array([b[1] for b in blocks])

    def scales(self, W: np.ndarray) -> np.ndarray:
        """Per block, the size b with rate * b + (gauge of T^-1 W) <= b."""
        h = np.abs(self.rows @ self.Tinv @ W).sum(axis=1) if W.size else np.zeros(len(self.rows))
        need = np.zeros(len(self.blocks))
        np.maximum.at(need, self.owner, h)
        return need / (1 - self.rates)

    def polytope(self, scales: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(H, h) of the set in the original coordinates."""
        return self.rows @ self.Tinv, scales[self.owner]

    def support(self, c: np.ndarray, scales: np.ndarray) -> np.ndarray:
        """h(c) of the set: per block, the support of its box or polygon in T' c."""
        c = np.atleast_2d(c)
        d = c @ self.T
        out = np.zeros(c.shape[0])
        for b, (kind, _, start, sides) in enumerate(self.blocks):
            if kind == "real":
                out += scales[b] * np.abs(d[:, start])
            else:
                a = 2 * np.pi * (np.arange(sides) + 0.5) / sides
                verts = np.column_stack([np.cos(a), np.sin(a)]) / np.cos(np.pi / sides)
                out += scales[b] * np.max(d[:, start:start + 2] @ verts.T, axis=1)
        return out


# ---------------------------------------------------------------------- the design
@dataclass(frozen=True, eq=False)
class DPCAgentDesign(PersistentDesign):
    """Agent i's share of the Chapter 7 design: everything its two on-line problems need, nothing else."""

    FORMAT = "stochmpc.dpc-agent/1"
    SCALAR_FIELDS = ("index", "name", "N", "gamma", "neighbours", "influenced", "constraint_neighbours",
                     "pair_partner", "pair_leader", "e_zero", "neighbour_nz", "neighbour_p", "pair_rotation")
    ROW_FIELDS = {}

    index: int
    name: str
    N: int
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    Cz: np.ndarray
    Dz: np.ndarray
    E: np.ndarray
    K: np.ndarray                 # Assumption 6
    Kx: np.ndarray                # K_i^x, K_i^e of (7.7f), Assumption 8
    Ke: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    P: np.ndarray                 # (7.37)
    T: np.ndarray                 # (7.32)
    gamma: float
    epsilon: np.ndarray           # half-widths of the rate box (7.30)
    x_hat_lower: np.ndarray       # X_hat_i (7.35c)
    x_hat_upper: np.ndarray
    u_hat_lower: np.ndarray       # U_hat_i (7.35d)
    u_hat_upper: np.ndarray
    delta_z: np.ndarray           # half-widths of the box Delta_i^z (7.22), (7.35b)
    zeta: np.ndarray              # half-widths of the box Z_i (7.21)
    e_zero: bool                  # E_i = {0}: nothing enters the agent, x_hat_t = x_t
    E_H: np.ndarray               # E_i = {e : E_H e <= E_h} (7.35a)
    E_h: np.ndarray
    sigma_H: np.ndarray           # Sigma_i (7.24)-(7.25a), (7.36)
    sigma_h: np.ndarray
    y_lower: np.ndarray           # Y_i (7.25b), (7.31)
    y_upper: np.ndarray
    neighbours: list              # N_i: dynamic neighbours, their z~ enter s~ (7.7d)
    neighbour_nz: list
    L: np.ndarray                 # [L_ij for j in N_i], so s~ = L @ concat(z~_j)
    influenced: list              # the agents whose s depends on this agent's z
    constraint_neighbours: list   # agents sharing a coupling constraint or a collision pair
    neighbour_p: list
    cons_own: np.ndarray          # rows H_h^[i] of h in C_i
    cons_others: np.ndarray       # H_h^[j] over the concatenated y~ of the constraint neighbours
    cons_ltilde: np.ndarray       # l~_h (7.26)
    cons_nh: np.ndarray           # n_h
    pair_partner: list            # collision pairs of this agent
    pair_leader: list             # True where this agent is the lower index (its point anchors the tangent)
    pair_margin: np.ndarray       # r_i + r_j + inter-sample margin + (7.26)-type tightening
    pair_rotation: float = 1.0    # share of the tangent's angle used by the pair's row (see control.tracking)

    @classmethod
    def _fix_shapes(cls, kw: dict) -> None:
        n, m, p = len(kw["A"]), np.shape(kw["B"])[1], np.shape(kw["C"])[0]
        kw["E"] = kw["E"].reshape(n, -1)
        kw["E_H"] = kw["E_H"].reshape(-1, n)
        kw["cons_own"] = kw["cons_own"].reshape(-1, p)
        kw["cons_others"] = kw["cons_others"].reshape(len(kw["cons_own"]), int(sum(kw["neighbour_p"])))
        kw["L"] = kw["L"].reshape(kw["E"].shape[1], int(sum(kw["neighbour_nz"])))
        kw["Dz"] = kw["Dz"].reshape(-1, m)
        kw["Cz"] = kw["Cz"].reshape(-1, n)

    def nearest_feasible(self, y_set) -> np.ndarray:
        """y_feas.set-point of (7.39): argmin over Y_i of ||y - y_set||_T (a box: a small QP, or a clip if T is diagonal)."""
        y_set = np.asarray(y_set, dtype=float)
        if np.allclose(self.T, np.diag(np.diag(self.T))):
            return np.clip(y_set, self.y_lower, self.y_upper)
        import daqp

        H = 2 * self.T
        x, _, flag, _ = daqp.solve(H, -2 * self.T @ y_set, np.eye(len(y_set)), self.y_upper.copy(),
                                   self.y_lower.copy(), np.zeros(len(y_set), dtype=np.int32))
        return np.asarray(x)


@dataclass(frozen=True, eq=False)
class DPCDesign:
    """The whole Chapter 7 design: one :class:`DPCAgentDesign` per agent, and what the checks found."""

    agents: tuple
    chi_F: np.ndarray             # F of Assumption 8 (collective chi dynamics)
    chi_G: np.ndarray
    chi_offsets: np.ndarray
    rho_F: float                  # spectral radii: Assumption 6 (collective and worst local), 8
    rho_F_local: float
    rho_chi: float
    small_gain: float             # Assumption 9: largest share of a Z_i taken by (Cz + Dz K) E_i (< 1)
    gain: str

    def steady_state(self, y: np.ndarray) -> np.ndarray:
        """chi^ss of (7.9) for the collective reference output y: (I - F)^-1 G y."""
        return np.linalg.solve(np.eye(self.chi_F.shape[0]) - self.chi_F, self.chi_G @ y)

    def start(self, y0: np.ndarray) -> list[dict]:
        """Every agent's initial windows (y~, x~, e~, u~, s~ over the horizon): the steady state chi^ss (7.9) of the
        initial outputs, held; computed once, centrally, like the design."""
        chi = self.steady_state(np.asarray(y0, dtype=float))
        off = self.chi_offsets
        parts, z = [], []
        for i, a in enumerate(self.agents):
            c = chi[off[i]:off[i + 1]]
            x, e = c[:a.n], c[a.n:]
            u = a.Kx @ x + a.Ke @ e
            parts.append((x, e, u))
            z.append(a.Cz @ x + a.Dz @ u)
        offp = np.concatenate([[0], np.cumsum([a.C.shape[0] for a in self.agents])])
        out = []
        for i, a in enumerate(self.agents):
            x, e, u = parts[i]
            zn = np.concatenate([z[j] for j in a.neighbours]) if a.neighbours else np.zeros(0)
            s = a.L @ zn if a.L.size else np.zeros(a.E.shape[1])
            N = a.N
            out.append({"y": np.tile(y0[offp[i]:offp[i + 1]], (N, 1)), "x": np.tile(x, (N + 1, 1)),
                        "e": np.tile(e, (N, 1)), "u": np.tile(u, (N, 1)), "s": np.tile(s, (N, 1))})
        return out

    def to_dict(self) -> dict:
        return {"format": "stochmpc.dpc/1", "agents": [a.to_dict() for a in self.agents],
                "chi_F": self.chi_F.tolist(), "chi_G": self.chi_G.tolist(), "chi_offsets": self.chi_offsets.tolist(),
                "rho_F": self.rho_F, "rho_F_local": self.rho_F_local, "rho_chi": self.rho_chi,
                "small_gain": self.small_gain, "gain": self.gain}

    @classmethod
    def from_dict(cls, d: dict) -> DPCDesign:
        from .io import checked_build

        if not isinstance(d, dict) or d.get("format") != "stochmpc.dpc/1":
            raise InputError("design", "not a stochmpc.dpc/1 document")
        return checked_build("stochmpc.dpc/1", lambda: cls(
            tuple(DPCAgentDesign.from_dict(a) for a in d["agents"]), np.array(d["chi_F"]),
            np.array(d["chi_G"]).reshape(len(d["chi_F"]), -1), np.array(d["chi_offsets"], dtype=int),
            d["rho_F"], d["rho_F_local"], d["rho_chi"], d["small_gain"], d["gain"]))

    def save(self, path) -> None:
        from .io import write_json_document

        write_json_document(path, self.to_dict())

    @classmethod
    def load(cls, path) -> DPCDesign:
        from .io import read_json_document

        return cls.from_dict(read_json_document(path, "stochmpc.dpc/1"))


def _per_agent(name: str, value, net: InteractionNetwork, dim: str, definite: bool) -> list[np.ndarray]:
    """A weight given once for all agents (scalar or matrix) or as a list with one entry per agent."""
    if isinstance(value, (list, tuple)) and len(value) == net.M and not np.isscalar(value[0]) \
            and np.ndim(value[0]) == 2:
        return [weight_matrix(f"{name}[{i}]", v, getattr(a, dim), definite=definite)
                for i, (v, a) in enumerate(zip(value, net.agents))]
    return [weight_matrix(name, value, getattr(a, dim), definite=definite) for a in net.agents]


@horizon_alias
def design_dpc(net: InteractionNetwork, Q: ArrayLike | Sequence[ArrayLike] = 1.0,
               R: ArrayLike | Sequence[ArrayLike] = 1.0, T: ArrayLike | Sequence[ArrayLike] = 1.0, *, N: int = 3,
               gamma: float = 1e-6, epsilon: float | Sequence[float] = 0.1, reference_weight: float = 1.0,
               z_fraction: float = 0.02, terminal_share: float = 0.1, tau: float | None = None, gain: str = "auto",
               gain_R: ArrayLike | Sequence[ArrayLike] | None = None, pair_rotation: float = 1.0) -> DPCDesign:
    """The off-line design of §7.3 (steps 1-4) for ``net``.

    Parameters
    ----------
    net : InteractionNetwork
    Q, R, T : float, matrix, or one per agent
        Weights of (7.34) (Q_i, R_i) and of (7.29) (T_i); Q_i, R_i also give the local LQ gains K_i.
    N : int
        Horizon of (7.33).
    horizon : int, optional
        Another name for ``N`` (the case files' ``[controller] horizon``), keyword only; giving both with
        different values is a ``ValueError`` naming both.
    gamma : float
        The small weight of (7.29); T_i > gamma I is checked (7.32).
    epsilon : float or per-agent sequence
        Rate bound of (7.6)/(7.30) (q = inf: per output component).
    reference_weight : float
        Weight on e~ in the LQ design of K_i^x, K_i^e (Assumption 8); larger: faster reference states.
    z_fraction : float
        Half-widths of Delta_i^z as a fraction of the range of z_i over X_i x U_i.
    terminal_share : float
        Share of the room of X_hat_i x U_hat_i (the distance from the working point to the nearer bound) that
        Sigma_i may use (7.25b).
    tau : float, optional
        Sample time; with collision pairs it sizes the inter-sample margin.
    gain : {"auto", "lq", "lmi"}
        Local LQ gains (checked against Assumptions 6 and 8) or the block-diagonal LMI of Remark 4.
    pair_rotation : float
        In (0, 1]: the share of the Fig. 7.4 tangent's angle (from the line of centres) used by the row of a
        collision pair; 1 is the tangent itself.
    gain_R : float, matrix or per agent, optional
        Input weight of the LQ design of K_i (with Q_i); R_i by default. A smaller one gives faster local
        loops, smaller RPI sets E_i and more room for Assumption 9.

    Returns
    -------
    DPCDesign
        One :class:`~stochmpc.design.tracking.DPCAgentDesign` per agent (``design.agents``) and what the checks
        of Assumptions 6-9 found; each agent runs as a :class:`DPCAgent`.

    Examples
    --------
    >>> import stochmpc as sm
    >>> net = sm.builtin_case("four-tank-tracking").tracking.network      # an InteractionNetwork (§7.6)
    >>> design = sm.design_dpc(net, horizon=3, epsilon=0.02, gain_R=0.1)
    >>> len(design.agents), design.gain, bool(design.small_gain < 1)       # Assumption 9 holds
    (2, 'lq', True)
    """
    if not isinstance(net, InteractionNetwork):
        raise InputError("network", "must be an InteractionNetwork")
    N = as_int("controller.horizon", N, minimum=1, maximum=10_000)
    gamma = as_scalar("controller.gamma", gamma, positive=True)
    z_fraction = as_scalar("controller.z_fraction", z_fraction, positive=True)
    terminal_share = as_scalar("controller.terminal_share", terminal_share, positive=True)
    reference_weight = as_scalar("controller.reference_weight", reference_weight, positive=True)
    if z_fraction >= 1 or terminal_share >= 1:
        raise InputError("controller.z_fraction" if z_fraction >= 1 else "controller.terminal_share",
                         "must lie in (0, 1)")
    pair_rotation = as_scalar("robots.pair_rotation", pair_rotation, positive=True)
    if pair_rotation > 1:
        raise InputError("robots.pair_rotation", "must lie in (0, 1]")
    if gain not in ("auto", "lq", "lmi"):
        raise InputError("controller.gain", f"must be 'auto', 'lq' or 'lmi', got {gain!r}")
    if reference_weight > WEIGHT_LIMIT:
        raise InputError("controller.reference_weight", f"must be <= {WEIGHT_LIMIT:g}, got {reference_weight:g}")
    strict_numbers("controller.epsilon", epsilon, "must be > 0 (one value, or one per agent)")
    eps = np.broadcast_to(np.asarray(epsilon, dtype=float).reshape(-1), (net.M,)) \
        if np.ndim(epsilon) == 0 or np.size(epsilon) == 1 else np.asarray(epsilon, dtype=float)
    if eps.size != net.M or not np.all(np.isfinite(eps)) or np.any(eps <= 0):
        raise InputError("controller.epsilon", "must be > 0 (one value, or one per agent)")
    if np.any(eps > MAGNITUDE_LIMIT):
        raise InputError("controller.epsilon", f"a rate bound beyond {MAGNITUDE_LIMIT:g} overflows the design, got "
                         f"{eps.max():g}")
    Qs = _per_agent("controller.Q", Q, net, "n", True)
    Rs = _per_agent("controller.R", R, net, "m", True)
    Ts = _per_agent("controller.T", T, net, "p", True)
    Rk = Rs if gain_R is None else _per_agent("controller.gain_R", gain_R, net, "m", True)
    for i, Ti in enumerate(Ts):
        if np.linalg.eigvalsh(Ti - gamma * np.eye(Ti.shape[0])).min() <= 0:          # (7.32)
            raise InputError("controller.T", f"agent {net.agents[i].name!r}: T_i must exceed gamma I (7.32)")
    A, B, _ = net.collective()
    dx, du = [a.n for a in net.agents], [a.m for a in net.agents]
    # ---- step 1: K (Assumption 6), K_chi (Assumption 8), rank (Assumption 7)
    _check_assumption7(net, A, B)
    K, used = _gain(net, A, B, Qs, Rk, gain)
    F = A + B @ K
    Ks = [K[sum(du[:i]):sum(du[:i + 1]), sum(dx[:i]):sum(dx[:i + 1])] for i in range(net.M)]
    Fii = [a.A + a.B @ k for a, k in zip(net.agents, Ks)]
    Achi, Bchi, G, off = _augmented(net)
    Kchi = _chi_gain(net, Achi, Bchi, off, Qs, Rs, reference_weight, gain)
    Fchi = Achi + Bchi @ Kchi
    rho_chi = _rho(Fchi)
    if rho_chi >= 1:
        raise AssumptionFailed("controller.gain", f"Assumption 8 fails: F_chi has spectral radius {rho_chi:.4g}")
    # ---- step 3: E_i, Z_i (Assumption 9), Delta_i^z
    modal, zeta, dz, small_gain = _coupling_sets(net, Ks, Fii, z_fraction)
    # ---- step 2: Delta^chi (7.12) through its support function
    offp = np.concatenate([[0], np.cumsum([a.p for a in net.agents])])
    eps_full = np.concatenate([np.full(a.p, e) for a, e in zip(net.agents, eps)])
    I = np.eye(Fchi.shape[0])
    Wt = -np.linalg.solve(I - Fchi, Fchi @ G) * eps_full               # generators of W~ (7.12)
    delta_chi = SeriesRPI(Fchi, Wt)
    # ---- step 4: X_hat, U_hat, Sigma_i, Y_i; then l~_h, the collision margins and P_i
    agents = []
    tight = []
    for i, a in enumerate(net.agents):
        if modal[i] is None:
            hx, hu = np.zeros(a.n), np.zeros(a.m)
        else:
            md, sc = modal[i]
            eye = np.eye(a.n)
            hx = np.maximum(md.support(eye, sc), md.support(-eye, sc))
            hu = np.maximum(md.support(Ks[i], sc), md.support(-Ks[i], sc))
        xl, xu = a.x_lower + hx, a.x_upper - hx                                # X_hat = X (-) E_i
        ul, uu = a.u_lower + hu, a.u_upper - hu                                # U_hat = U (-) K E_i
        if np.any(xl >= xu) or np.any(ul >= uu):
            raise AssumptionFailed(f"agents[{i}]", f"agent {a.name!r}: the RPI set E_i leaves no room in X_i or U_i "
                                   "(X_hat or U_hat empty); lower z_fraction or change the gains")
        tight.append((xl, xu, ul, uu))
    sigmas = [_terminal_set(net.agents[i], Ks[i], Fii[i], dz[i], tight[i], terminal_share) for i in range(net.M)]
    ylo, yhi = _output_boxes(net, Ks, Kchi, Fchi, G, off, offp, delta_chi, sigmas, tight)
    radius_bound = []
    for j, b in enumerate(net.agents):
        sel = np.zeros((b.p, Fchi.shape[0]))
        sel[:, off[j]:off[j] + b.n] = b.C                      # [C_j 0] of chi_j
        radius_bound.append(sel)
    cons = net.coupling_constraints
    pairs = net.collision_pairs
    inter_sample = {}
    for i, j in pairs:
        if tau is None:
            raise InputError("robots.tau", "collision pairs need the sample time (robots.tau)")
        amax = [np.sqrt(2) * np.max(np.maximum(np.abs(tight[k][2]), np.abs(tight[k][3]))) for k in (i, j)]
        inter_sample[(i, j)] = (amax[0] + amax[1]) * tau ** 2 / 8      # bulge of a ZOH-acceleration path over its chord
    for i, a in enumerate(net.agents):
        P = sla.solve_discrete_lyapunov(Fii[i].T, Qs[i] + Ks[i].T @ Rs[i] @ Ks[i])       # (7.37)
        nbrs = net.dynamic_neighbours(i)
        Lcat = np.hstack([net.L(i, j) for j in nbrs]) if nbrs else np.zeros((a.ns, 0))
        cn = net.constraint_neighbours(i)
        offc = np.concatenate([[0], np.cumsum([net.agents[j].p for j in cn])]).astype(int)
        own, others, lt, nh = [], [], [], []
        for rows, l_h, _ in cons:
            if i not in rows:
                continue
            lt.append(l_h - sum(_tightening(net, j, rows[j], radius_bound[j], delta_chi, zeta[j], Ks[j])
                                for j in rows))                                            # (7.26)
            own.append(rows[i])
            o = np.zeros(offc[-1])
            for j, r in rows.items():
                if j != i:
                    o[offc[cn.index(j)]:offc[cn.index(j) + 1]] = r
            others.append(o)
            nh.append(len(rows))
        partners = [q for p in pairs if i in p for q in p if q != i]
        margins = []
        for q in partners:
            key = (min(i, q), max(i, q))
            r_sets = sum(planar_radius(lambda d, k=k: delta_chi.support(d @ radius_bound[k]) +
                                       np.abs(d @ _output_to_z(net.agents[k])) @ zeta[k]) for k in key)
            margins.append(net.radius(i) + net.radius(q) + inter_sample[key] + r_sets)
        xl, xu, ul, uu = tight[i]
        eH, eh = (np.zeros((0, a.n)), np.zeros(0)) if modal[i] is None else modal[i][0].polytope(modal[i][1])
        kx = Kchi[sum(du[:i]):sum(du[:i + 1]), off[i]:off[i] + a.n]
        ke = Kchi[sum(du[:i]):sum(du[:i + 1]), off[i] + a.n:off[i + 1]]
        agents.append(DPCAgentDesign(
            index=i, name=a.name, N=N, A=a.A, B=a.B, C=a.C, Cz=a.Cz, Dz=a.Dz, E=a.E, K=Ks[i], Kx=kx, Ke=ke,
            Q=Qs[i], R=Rs[i], P=0.5 * (P + P.T), T=Ts[i], gamma=gamma, epsilon=np.full(a.p, eps[i]),
            x_hat_lower=xl, x_hat_upper=xu, u_hat_lower=ul, u_hat_upper=uu, delta_z=dz[i], zeta=zeta[i],
            e_zero=modal[i] is None, E_H=eH, E_h=eh, sigma_H=sigmas[i].H, sigma_h=sigmas[i].h,
            y_lower=ylo[offp[i]:offp[i + 1]], y_upper=yhi[offp[i]:offp[i + 1]], neighbours=nbrs,
            neighbour_nz=[net.agents[j].nz for j in nbrs], L=Lcat, influenced=net.dynamic_influenced(i),
            constraint_neighbours=cn, neighbour_p=[net.agents[j].p for j in cn],
            cons_own=np.array(own).reshape(-1, a.p), cons_others=np.array(others).reshape(len(own), offc[-1]),
            cons_ltilde=np.array(lt), cons_nh=np.array(nh, dtype=float), pair_partner=partners,
            pair_leader=[i < q for q in partners], pair_margin=np.array(margins), pair_rotation=pair_rotation))
    rho_local = max(_rho(f) for f in Fii)
    return DPCDesign(tuple(agents), Fchi, G, off, _rho(F), rho_local, rho_chi, small_gain, used)


def _check_assumption7(net, A, B) -> None:
    n, p = A.shape[0], sum(a.p for a in net.agents)
    _, _, C = net.collective()
    M = np.block([[np.eye(n) - A, -B], [C, np.zeros((p, B.shape[1]))]])
    if np.linalg.matrix_rank(M) < n + p:
        raise AssumptionFailed("network", f"Assumption 7 fails: rank [[I - A, -B], [C, 0]] < n + p = {n + p} "
                               "(some outputs cannot be held at an arbitrary constant)")


def _gain(net, A, B, Qs, Rs, gain):
    """K = diag(K_i) of Assumption 6: the local LQ gains, else (or if asked) the LMI of Remark 4."""
    dx, du = [a.n for a in net.agents], [a.m for a in net.agents]
    if gain in ("auto", "lq"):
        try:
            K = sla.block_diag(*[_lq(a.A, a.B, q, r) for a, q, r in zip(net.agents, Qs, Rs)])
        except (np.linalg.LinAlgError, ValueError):
            K = None
            if gain == "lq":
                raise AssumptionFailed("controller.gain", "a local pair (A_ii, B_ii) is not stabilisable by LQ") from None
        if K is not None and _rho(A + B @ K) < 1:
            return K, "lq"
        if gain == "lq":
            raise AssumptionFailed("controller.gain", f"Assumption 6 fails with the local LQ gains: A + BK has "
                                   f"spectral radius {_rho(A + B @ K):.4g}; try gain = 'lmi'")
    K = block_diagonal_gain(A, B, dx, du)
    if K is None or _rho(A + B @ K) >= 1:
        raise AssumptionFailed("controller.gain", "Assumption 6 fails: no block-diagonal stabilising gain found by "
                               "the LMI of Remark 4")
    return K, "lmi"


def _chi_gain(net, Achi, Bchi, off, Qs, Rs, weight, gain):
    """K_chi = diag(K_i^x, K_i^e) of (7.7f) (Assumption 8): local LQ on (A_chi,ii, B_chi,ii), else the LMI."""
    du = [a.m for a in net.agents]
    offu = np.concatenate([[0], np.cumsum(du)])
    Kchi = np.zeros((offu[-1], Achi.shape[0]))
    ok = gain != "lmi"
    if ok:
        for i, a in enumerate(net.agents):
            blk = slice(off[i], off[i + 1])
            Qc = sla.block_diag(Qs[i], weight * np.eye(a.p))
            try:
                Kchi[offu[i]:offu[i + 1], blk] = _lq(Achi[blk, blk], Bchi[blk, offu[i]:offu[i + 1]], Qc, Rs[i])
            except (np.linalg.LinAlgError, ValueError):
                raise AssumptionFailed(f"agents[{i}]", f"agent {a.name!r}: the reference pair (7.7e) is not "
                                       "stabilisable (Assumption 7 fails locally)") from None
        if _rho(Achi + Bchi @ Kchi) < 1:
            return Kchi
    K = block_diagonal_gain(Achi, Bchi, [a.n + a.p for a in net.agents], du)
    if K is None:
        raise AssumptionFailed("controller.gain", "Assumption 8 fails: no block-diagonal K_chi found")
    return K


def _z_output_map(a, K) -> np.ndarray:
    return a.Cz + a.Dz @ K


def _coupling_sets(net, Ks, Fii, z_fraction):
    """E_i (7.18)-(7.20), Z_i with Assumption 9 (7.21), Delta_i^z (7.22): the least zeta with
    zeta_i = h((Cz_i + Dz_i K_i) E_i(zeta)) + delta_z,i, where E_i is RPI for W_i = E_i (+)_j L_ij Z_j."""
    M = net.M
    dz = []
    for a in net.agents:
        hw_x, hw_u = (a.x_upper - a.x_lower) / 2, (a.u_upper - a.u_lower) / 2
        dz.append(z_fraction * (np.abs(a.Cz) @ hw_x + np.abs(a.Dz) @ hw_u))
    for i, d in enumerate(dz):
        if np.any(d <= 0):
            raise InputError(f"agents[{i}].Cz", f"agent {net.agents[i].name!r}: a coupling output has no range over "
                             "X_i x U_i (a zero row of [Cz Dz])")
    modal = [None] * M
    maps = [_z_output_map(a, K) for a, K in zip(net.agents, Ks)]
    for i, a in enumerate(net.agents):
        if net.dynamic_neighbours(i) and np.any(a.E):
            modal[i] = ModalRPI(Fii[i], f"agents[{i}]")

    def step(zeta):
        out, scales = [], []
        for i, a in enumerate(net.agents):
            if modal[i] is None:
                out.append(dz[i].copy())
                scales.append(None)
                continue
            W = np.hstack([a.E @ net.L(i, j) * zeta[j] for j in net.dynamic_neighbours(i)])   # (7.20)
            sc = modal[i].scales(W)
            h = np.maximum(modal[i].support(maps[i], sc), modal[i].support(-maps[i], sc))
            out.append(h + dz[i])
            scales.append(sc)
        return out, scales

    zeta = [d.copy() for d in dz]
    for _ in range(5000):
        new, scales = step(zeta)
        change = max(float(np.max(np.abs(z1 - z0) / d)) for z1, z0, d in zip(new, zeta, dz))
        ratios = [float(np.max(z1 / d)) for z1, d in zip(new, dz)]
        if max(ratios) > 1e6:
            worst = int(np.argmax(ratios))
            raise AssumptionFailed(f"agents[{worst}]", f"Assumption 9 fails at agent {net.agents[worst].name!r}: the "
                                   "network-wide small-gain condition (7.21) does not hold (the coupling sets Z grow "
                                   "without bound); weaken the couplings or use faster local gains")
        zeta = new
        if change < 1e-12:
            break
    else:
        raise AssumptionFailed("network", "Assumption 9: the fixed point of (7.21) was not reached in 5000 iterations")
    sets = [None if modal[i] is None else (modal[i], scales[i]) for i in range(M)]
    # how much of Z_i the image (Cz + Dz K) E_i takes: Assumption 9 holds with rho_i = delta_z,i
    usage = max(float(np.max((z - d) / z)) for z, d in zip(zeta, dz))
    return sets, zeta, dz, usage


def _terminal_set(a, K, F, dz, tight, share) -> Polytope:
    """Sigma_i (7.24)-(7.25a): the maximal PI set of F_ii with (Cz + Dz K) d in Delta^z and [I; K] d within
    ``share`` of the X_hat x U_hat half-widths (the rest of (7.25b)'s budget goes to Y_i and Delta^chi)."""
    xl, xu, ul, uu = tight
    Zm = _z_output_map(a, K)
    rows = np.vstack([Zm, -Zm, np.eye(a.n), -np.eye(a.n), K, -K])
    hx, hu = share * _room(xl, xu), share * _room(ul, uu)
    rhs = np.concatenate([dz, dz, hx, hx, hu, hu])
    return maximal_positive_invariant(F, Polytope(rows, rhs))


def _room(lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Distance from the working point (0 when inside the box, else its centre) to the nearer bound."""
    c = np.where((lower <= 0) & (upper >= 0), 0.0, 0.5 * (lower + upper))
    return np.minimum(upper - c, c - lower)


def _output_boxes(net, Ks, Kchi, Fchi, G, off, offp, delta_chi, sigmas, tight):
    """Y_i (7.25b) as boxes, by one LP: for every agent and every row of X_hat_i x U_hat_i,
    max over prod Y_j of the steady state + h(Delta_i^chi) + h(Sigma_i) <= the bound."""
    p = offp[-1]
    Mss = np.linalg.solve(np.eye(Fchi.shape[0]) - Fchi, G)           # chi^ss = Mss y (7.9)
    offu = net.offsets("m")
    A_ub, b_ub = [], []
    for i, a in enumerate(net.agents):
        sel = np.zeros((a.n + a.m, Fchi.shape[0]))
        sel[:a.n, off[i]:off[i] + a.n] = np.eye(a.n)
        sel[a.n:, off[i]:off[i + 1]] = Kchi[offu[i]:offu[i + 1], off[i]:off[i + 1]]   # [I 0; Kx Ke] Gamma_i
        Mi = sel @ Mss
        IK = np.vstack([np.eye(a.n), Ks[i]])
        xl, xu, ul, uu = tight[i]
        upper, lower = np.concatenate([xu, uu]), np.concatenate([xl, ul])
        for r in range(a.n + a.m):
            slacks = []
            for sgn, bound in ((1.0, upper[r]), (-1.0, -lower[r])):
                c = sgn * Mi[r]
                slack = bound - delta_chi.support(sgn * sel[r])[0] - sigmas[i].support(sgn * IK[r])
                slacks.append((slack, np.abs(c).max() <= 1e-12))
                # max over the box of c'y = c+' hi + c-' lo (c- <= 0, lo below hi)
                A_ub.append(np.concatenate([np.minimum(c, 0), np.maximum(c, 0)]))
                b_ub.append(slack)
            # the row pair leaves no room whatever Y is: the transients alone exceed the bounds
            if slacks[0][0] + slacks[1][0] <= 0 or any(sl < 0 and flat for sl, flat in slacks):
                what = f"state {r + 1}" if r < a.n else f"input {r - a.n + 1}"
                raise AssumptionFailed(f"agents[{i}]", f"agent {a.name!r}: (7.25b) has no Y_i: the reference "
                                       f"transients (Delta^chi, rate epsilon) alone exceed the {what} bounds; "
                                       "lower controller.epsilon")
    A_ub = np.array(A_ub)
    # variables (lo, hi, w): lo <= anchor <= hi, hi - lo >= w * scale, maximise w + small total width
    scale = np.concatenate([np.abs(a.C) @ (a.x_upper - a.x_lower) for a in net.agents])
    scale = np.where(scale > 0, scale, 1.0)
    A1 = np.hstack([A_ub, np.zeros((len(A_ub), 1))])
    A2 = np.hstack([np.eye(p), -np.eye(p), scale[:, None]])           # lo - hi + w scale <= 0
    cost = np.concatenate([np.ones(p) / scale, -np.ones(p) / scale, [-10.0]]) * 1.0
    # Y_i contains the working point 0 when the output's range over X_i does, else the range's centre
    lo_y = np.concatenate([np.minimum(a.C, 0) @ a.x_upper + np.maximum(a.C, 0) @ a.x_lower for a in net.agents])
    hi_y = np.concatenate([np.maximum(a.C, 0) @ a.x_upper + np.minimum(a.C, 0) @ a.x_lower for a in net.agents])
    anchor = np.where((lo_y <= 0) & (hi_y >= 0), 0.0, 0.5 * (lo_y + hi_y))
    bounds = [(None, float(c)) for c in anchor] + [(float(c), None) for c in anchor] + [(0.0, None)]
    res = linprog(cost, A_ub=np.vstack([A1, A2]), b_ub=np.concatenate([b_ub, np.zeros(p)]), bounds=bounds,
                  method="highs")
    if res.status != 0 or res.x[-1] <= 0:
        raise AssumptionFailed("network", "(7.25b) admits no output boxes Y_i with interior; lower controller.epsilon "
                               "or widen the constraints")
    return res.x[:p], res.x[p:2 * p]


def _output_to_z(b) -> np.ndarray:
    """The p x nz matrix M with H y = (H M) z for every row H (7.4): outputs must be coupling outputs."""
    Mz = np.vstack([b.Cz.T, b.Dz.T])
    target = np.vstack([b.C.T, np.zeros((b.m, b.p))])
    X, *_ = np.linalg.lstsq(Mz, target, rcond=None)
    if np.linalg.norm(Mz @ X - target) > 1e-9 * max(1.0, np.linalg.norm(target)):
        raise InputError("constraints.H", f"agent {b.name!r}: an output in a coupling constraint must be a coupling "
                         "output, H_h y = H_h^z z (7.4); add it to Cz")
    return X.T


def _tightening(net, j, row, sel, delta_chi, zeta, K) -> float:
    """Agent j's term of (7.26): max over Delta_j^chi of H [C_j 0] chi plus max over Z_j of H^z z."""
    del K
    Hz = row @ _output_to_z(net.agents[j])
    return float(delta_chi.support(row @ sel)[0] + np.abs(Hz) @ zeta)
