"""Networks of dynamically coupled subsystems (thesis Part II, (6.1)-(6.3)).

Subsystem i evolves as x+_i = A_ii x_i + B_i u_i + sum_{j in N_i} A_ij x_j + Bw_i w_i (6.1), with its
own noise law and local chance constraints (6.2). ``N_i`` (the *dynamic neighbours* of i) are the j
with A_ij != 0: the states that enter i's dynamics. The collective system (6.3) stacks the states,
inputs and noises; its matrices are built here once and used by the centralised baseline and by
the simulator of the physical network. Controllers never see it (see :mod:`stochmpc.sim.network`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from ._checks import InputError, as_matrix, as_scalar, as_vector
from .constraints import ChanceConstraint
from .model import Dimensions, LinearSystem
from .noise import NoiseModel


@dataclass(frozen=True, eq=False)
class Subsystem(Dimensions):
    """One agent's plant: A_ii, B_i, Bw_i of (6.1), its noise law W_i and its local chance constraints (6.2).

    Parameters
    ----------
    name : str
        Agent name, unique in its network.
    A, B : array_like
        A_ii (n_i x n_i) and B_{u,i} (n_i x m_i).
    noise : NoiseModel
        The law of w_i (dimension = columns of ``Bw``).
    constraints : sequence of ChanceConstraint
        Local state and input chance constraints on x_i, u_i.
    Bw : array_like, optional
        B_{w,i}; identity by default.
    """

    name: str
    A: np.ndarray
    B: np.ndarray
    noise: NoiseModel
    constraints: tuple[ChanceConstraint, ...] = ()
    Bw: np.ndarray | None = None

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise InputError("name", "must be a non-empty string")
        system = LinearSystem(self.A, self.B, self.Bw)   # validates shapes
        for k in ("A", "B", "Bw"):
            object.__setattr__(self, k, getattr(system, k))
        if not isinstance(self.noise, NoiseModel):
            raise InputError("noise", "must be a noise model (stochmpc.make_noise)")
        if not isinstance(self.constraints, (list, tuple)) or not all(
                isinstance(c, ChanceConstraint) for c in self.constraints):
            raise InputError("constraints", "must be a list of ChanceConstraint (stochmpc.box_constraints, ...)")
        if self.noise.dim != system.nw:
            raise InputError("noise.cov", f"must be {system.nw}x{system.nw} (columns of Bw), is "
                             f"{self.noise.dim}x{self.noise.dim}")
        cons = tuple(self.constraints)
        for i, c in enumerate(cons):
            if c.kind == "output":
                raise InputError(f"constraints[{i}].kind", "a subsystem takes state and input constraints")
            size = system.n if c.kind == "state" else system.m
            if c.a.size != size:
                raise InputError(f"constraints[{i}].a", f"must have {size} entries for a {c.kind} constraint, "
                                 f"has {c.a.size}")
        object.__setattr__(self, "constraints", cons)

    @property
    def system(self) -> LinearSystem:
        """The decoupled local model (A_ii, B_i, Bw_i): the nominal dynamics (6.5)."""
        return LinearSystem(self.A, self.B, self.Bw)



@dataclass(frozen=True, eq=False)
class Coupling:
    """A_ij: how the state of ``source`` (j) enters the dynamics of ``target`` (i)."""

    target: str
    source: str
    A: np.ndarray


class _Agents:
    """What both network kinds share: their agents in order, by name, and the agents' blocks of a collective vector."""

    def _indexed_agents(self) -> tuple[tuple, dict]:
        """The agents as a tuple and name -> position; at least one agent, names unique."""
        agents = tuple(self.agents)
        if not agents:
            raise InputError("agents", "a network needs at least one agent")
        kind = TrackingSubsystem if isinstance(self, InteractionNetwork) else Subsystem
        for k, a in enumerate(agents):
            if not isinstance(a, kind):
                raise InputError(f"agents[{k}]", f"must be a {kind.__name__}, got {type(a).__name__}")
        index = {}
        for k, a in enumerate(agents):
            if a.name in index:
                raise InputError(f"agents[{k}].name", f"duplicate agent name {a.name!r}")
            index[a.name] = k
        return agents, index

    @property
    def M(self) -> int:
        """Number of subsystems."""
        return len(self.agents)

    @property
    def names(self) -> list[str]:
        return [a.name for a in self.agents]

    def index(self, name: str) -> int:
        return self._index[name]

    def offsets(self, dim: str = "n") -> np.ndarray:
        """Start of each agent's block in the collective vector of ``dim`` (``n``, ``m``, ``nw``, ``p``)."""
        sizes = [getattr(a, dim) for a in self.agents]
        return np.concatenate([[0], np.cumsum(sizes)]).astype(int)

    def split(self, x: np.ndarray, dim: str = "n") -> list[np.ndarray]:
        """A collective vector cut into the agents' blocks."""
        if dim not in ("n", "m", "nw", "p"):
            raise InputError("dim", f"must be one of n, m, nw, p, got {dim!r}")
        off = self.offsets(dim)
        x = as_vector("x", x, int(off[-1]))
        return [x[off[i]:off[i + 1]] for i in range(self.M)]


@dataclass(frozen=True, eq=False)
class Network(_Agents):
    """M subsystems and their dynamic couplings; the collective system (6.3) on demand.

    Parameters
    ----------
    agents : sequence of Subsystem
    couplings : sequence of Coupling
        At most one per (target, source) pair, target != source, both names of ``agents``.
    """

    agents: tuple[Subsystem, ...]
    couplings: tuple[Coupling, ...] = ()
    _index: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        agents, index = self._indexed_agents()
        seen = set()
        checked = []
        for k, c in enumerate(self.couplings):
            for key, name in (("to", c.target), ("from", c.source)):
                if name not in index:
                    raise InputError(f"couplings[{k}].{key}", f"unknown agent {name!r}; agents: {', '.join(index)}")
            if c.target == c.source:
                raise InputError(f"couplings[{k}].from", "a coupling joins two different agents (A_ii is the "
                                 "agent's own A)")
            if (c.target, c.source) in seen:
                raise InputError(f"couplings[{k}]", f"a second coupling from {c.source!r} to {c.target!r}")
            seen.add((c.target, c.source))
            ti, si = agents[index[c.target]], agents[index[c.source]]
            Aij = as_matrix(f"couplings[{k}].A", c.A, ti.n, si.n)
            Aij.setflags(write=False)
            if np.any(Aij):   # an all-zero block is no coupling (N_i is defined by A_ij != 0)
                checked.append(Coupling(c.target, c.source, Aij))
        object.__setattr__(self, "agents", agents)
        object.__setattr__(self, "couplings", tuple(checked))
        object.__setattr__(self, "_index", index)
        # adjacency, built once: the design asks for neighbours and blocks O(M) times
        blocks = {(index[c.target], index[c.source]): c.A for c in checked}
        into = [[] for _ in agents]
        out = [[] for _ in agents]
        for (i, j) in blocks:
            into[i].append(j)
            out[j].append(i)
        object.__setattr__(self, "_blocks", blocks)
        object.__setattr__(self, "_into", [sorted(v) for v in into])
        object.__setattr__(self, "_out", [sorted(v) for v in out])

    # ------------------------------------------------------------------ structure
    def neighbours(self, i: int) -> list[int]:
        """N_i = {j : A_ij != 0}: the agents whose states enter agent i's dynamics (6.1)."""
        return list(self._into[i])

    def influenced(self, j: int) -> list[int]:
        """{i : A_ij != 0}: the agents whose dynamics agent j's state enters (j's out-neighbours)."""
        if isinstance(j, (bool, np.bool_)) or not isinstance(j, (int, np.integer)) or not 0 <= j < self.M:
            raise InputError("j", f"must be an agent index 0..{self.M - 1}, got {j!r}")
        return list(self._out[j])

    def block(self, i: int, j: int) -> np.ndarray:
        """A_ij (A_ii on the diagonal; zeros where there is no coupling)."""
        if i == j:
            return self.agents[i].A
        blk = self._blocks.get((i, j))
        return blk if blk is not None else np.zeros((self.agents[i].n, self.agents[j].n))

    # ------------------------------------------------------------------ the collective system (6.3)
    def collective_A(self, sparse: bool = False):
        """The collective A of (6.3), dense or as a CSR matrix."""
        off = self.offsets("n")
        blocks = [sp.coo_matrix(a.A) for a in self.agents]
        A = sp.block_diag(blocks, format="coo")
        rows, cols, vals = [A.row], [A.col], [A.data]
        for (i, j), blk in self._blocks.items():
            r, c = np.nonzero(blk)
            rows.append(r + off[i]), cols.append(c + off[j]), vals.append(blk[r, c])
        n = off[-1]
        A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
        return A if sparse else A.toarray()

    def collective_B(self, sparse: bool = False):
        B = sp.block_diag([sp.coo_matrix(a.B) for a in self.agents], format="csr")
        return B if sparse else B.toarray()

    def collective_Bw(self, sparse: bool = False):
        Bw = sp.block_diag([sp.coo_matrix(a.Bw) for a in self.agents], format="csr")
        return Bw if sparse else Bw.toarray()

    def collective_system(self) -> LinearSystem:
        """(6.3) as a :class:`LinearSystem` (the centralised baseline's plant)."""
        return LinearSystem(self.collective_A(), self.collective_B(), self.collective_Bw())

    def collective_noise(self) -> BlockNoise:
        """w = (w_1, ..., w_M) with independent blocks, W = diag(W_1, ..., W_M)."""
        return BlockNoise([a.noise for a in self.agents])

    def collective_constraints(self) -> tuple[list[ChanceConstraint], list[int]]:
        """Every local constraint embedded in the collective state/input, and the agent each came from."""
        offn, offm = self.offsets("n"), self.offsets("m")
        out, owner = [], []
        for i, a in enumerate(self.agents):
            for c in a.constraints:
                size, off = (offn[-1], offn[i]) if c.kind == "state" else (offm[-1], offm[i])
                v = np.zeros(size)
                v[off:off + c.a.size] = c.a
                out.append(ChanceConstraint(c.kind, v, c.b, c.p, f"{a.name}: {c.name}"))
                owner.append(i)
        return out, owner

class BlockNoise(NoiseModel):
    """Independent noise blocks w = (w_1, ..., w_M), each with its own law (the collective w of (6.3)).

    Draws take the blocks in order from one generator, so a network and its collective system see
    the same numbers from the same seed.
    """

    kind = "block"

    def __init__(self, parts: Sequence[NoiseModel]) -> None:
        self.parts = list(parts)
        if not self.parts or not all(isinstance(p, NoiseModel) for p in self.parts):
            raise InputError("parts", "must be a non-empty list of noise models (stochmpc.make_noise)")
        self.cov = sla.block_diag(*[p.cov for p in self.parts])
        self._cuts = np.cumsum([0] + [p.dim for p in self.parts])

    @property
    def bound(self) -> float:
        return float(max(p.bound for p in self.parts))

    def _draw(self, rng, size):
        return np.hstack([p.sample(rng, size) for p in self.parts])

    def projection_terms(self, a):
        out = []
        for k, p in enumerate(self.parts):
            seg = a[self._cuts[k]:self._cuts[k + 1]]
            if np.any(seg):
                out += p.projection_terms(seg)
        return out

    def component_bounds(self):
        return np.concatenate([p.component_bounds() for p in self.parts])

    def scaled(self, factor):
        return BlockNoise([p.scaled(factor) for p in self.parts])

    def to_dict(self):
        return {"distribution": "block", "parts": [p.to_dict() for p in self.parts]}


# ---------------------------------------------------------------------- Chapter 7: interaction-oriented models
@dataclass(frozen=True, eq=False)
class TrackingSubsystem(Dimensions):
    """Subsystem i of the interaction-oriented model (7.1), with box constraints X_i, U_i.

    x+ = A x + B u + E s (7.1a), y = C x (7.1b), z = Cz x + Dz u (7.1c); the coupling input s is
    sum_j L_ij z_j (7.2). ``E`` has as many columns as the agent's coupling inputs (0 when nothing
    enters it); ``Cz``/``Dz`` as many rows as its coupling outputs.
    """

    name: str
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    x_lower: np.ndarray
    x_upper: np.ndarray
    u_lower: np.ndarray
    u_upper: np.ndarray
    Cz: np.ndarray | None = None
    Dz: np.ndarray | None = None
    E: np.ndarray | None = None

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise InputError("name", "must be a non-empty string")
        A = as_matrix("A", self.A)
        n = A.shape[0]
        if A.shape != (n, n):
            raise InputError("A", f"must be square, is {A.shape[0]}x{A.shape[1]}")
        B = as_matrix("B", self.B, n)
        m = B.shape[1]
        C = as_matrix("C", self.C, None, n)
        if C.shape[0] > m:
            raise InputError("C", f"has {C.shape[0]} outputs for {m} inputs: (7.1b) needs p_i <= m_i")
        Cz = as_matrix("Cz", C if self.Cz is None else self.Cz, None, n)
        Dz = as_matrix("Dz", np.zeros((Cz.shape[0], m)) if self.Dz is None else self.Dz, Cz.shape[0], m)
        E = as_matrix("E", np.zeros((n, 0)) if self.E is None else self.E, n)
        lo = {}
        for key, size in (("x", n), ("u", m)):
            low = np.asarray(getattr(self, f"{key}_lower"), dtype=float).reshape(-1)
            up = np.asarray(getattr(self, f"{key}_upper"), dtype=float).reshape(-1)
            for side, v in (("lower", low), ("upper", up)):
                if v.size != size:
                    raise InputError(f"{key}_{side}", f"must have {size} entries, has {v.size}")
                if np.isnan(v).any():
                    raise InputError(f"{key}_{side}", "must not be NaN")
            if np.any(low >= up):
                raise InputError(f"{key}_lower", f"must lie below {key}_upper in every entry")
            lo[key] = (low, up)
        for k, v in (("A", A), ("B", B), ("C", C), ("Cz", Cz), ("Dz", Dz), ("E", E),
                     ("x_lower", lo["x"][0]), ("x_upper", lo["x"][1]), ("u_lower", lo["u"][0]),
                     ("u_upper", lo["u"][1])):
            v.setflags(write=False)
            object.__setattr__(self, k, v)

    @property
    def p(self) -> int:
        return self.C.shape[0]

    @property
    def nz(self) -> int:
        return self.Cz.shape[0]

    @property
    def ns(self) -> int:
        return self.E.shape[1]


@dataclass(frozen=True, eq=False)
class OutputCoupling:
    """L_ij of (7.2): the coupling output z_j of ``source`` entering the coupling input s_i of ``target``."""

    target: str
    source: str
    L: np.ndarray


@dataclass(frozen=True, eq=False)
class CouplingConstraint:
    """One coupling output constraint (7.3): sum_j H[j] y_j <= l over the agents of ``H`` (S_h)."""

    H: dict          # agent name -> row H_h^[j] (p_j,)
    l: float
    name: str = ""
    p: float = 0.0   # Chapter 8: the allowed violation probability p_l^c of (8.3c) (0: a hard constraint, Ch. 7)

    def __post_init__(self):
        p = as_scalar("p", self.p)
        if not 0.0 <= p < 1.0:
            raise InputError("p", f"must lie in [0, 1) (0: a hard constraint), got {p:g}")
        object.__setattr__(self, "p", p)


@dataclass(frozen=True, eq=False)
class CollisionPair:
    """Keep the discs of two agents (robots, outputs = positions) apart: ||y_i - y_j|| >= r_i + r_j.

    The non-convex constraint enters as a coupling constraint (7.3) whose row is the tangent half-plane of
    Fig. 7.4, renewed every step (see :mod:`stochmpc.control.tracking`).
    """

    first: str
    second: str


@dataclass(frozen=True, eq=False)
class InteractionNetwork(_Agents):
    """M subsystems (7.1) coupled through (7.2), with coupling constraints (7.3); the collective model (7.5).

    ``radii`` (agent name -> disc radius) and ``pairs`` describe robots whose outputs are positions.
    """

    agents: tuple[TrackingSubsystem, ...]
    couplings: tuple[OutputCoupling, ...] = ()
    constraints: tuple[CouplingConstraint, ...] = ()
    pairs: tuple[CollisionPair, ...] = ()
    radii: dict | None = None

    def __post_init__(self):
        agents, index = self._indexed_agents()

        def agent(where, name):
            if name not in index:
                raise InputError(where, f"unknown agent {name!r}; agents: {', '.join(index)}")
            return index[name]

        L = {}
        for k, c in enumerate(self.couplings):
            i, j = agent(f"couplings[{k}].to", c.target), agent(f"couplings[{k}].from", c.source)
            if i == j:
                raise InputError(f"couplings[{k}].from", "a coupling joins two different agents")
            if (i, j) in L:
                raise InputError(f"couplings[{k}]", f"a second coupling from {c.source!r} to {c.target!r}")
            Lij = as_matrix(f"couplings[{k}].L", c.L, agents[i].ns, agents[j].nz)
            if np.any(Lij):
                Lij.setflags(write=False)
                L[(i, j)] = Lij
        cons = []
        for k, c in enumerate(self.constraints):
            if not isinstance(c.H, dict) or len(c.H) < 1:
                raise InputError(f"constraints[{k}].H", "give one row per agent the constraint involves")
            rows = {}
            for name, row in c.H.items():
                j = agent(f"constraints[{k}].H", name)
                r = np.asarray(row, dtype=float).reshape(-1)
                if r.size != agents[j].p or not np.all(np.isfinite(r)):
                    raise InputError(f"constraints[{k}].H", f"the row of {name!r} must have {agents[j].p} finite "
                                     f"entries (its outputs), has {r.size}")
                if np.any(r):
                    rows[j] = r
            l_h = float(c.l)
            if not np.isfinite(l_h):
                raise InputError(f"constraints[{k}].l", "must be finite")
            cons.append((rows, l_h, c.name or f"coupling {k}"))
        pairs = []
        for k, c in enumerate(self.pairs):
            i, j = agent(f"pairs[{k}]", c.first), agent(f"pairs[{k}]", c.second)
            if i == j or agents[i].p != 2 or agents[j].p != 2:
                raise InputError(f"pairs[{k}]", "a collision pair joins two different agents with planar outputs")
            pairs.append((min(i, j), max(i, j)))
        radii = {}
        if pairs:
            for i in {a for p in pairs for a in p}:
                r = (self.radii or {}).get(agents[i].name)
                if r is None or not np.isfinite(r) or r <= 0:
                    raise InputError(f"robots[{i}].radius", f"agent {agents[i].name!r}: a robot radius must be > 0")
                radii[i] = float(r)
        object.__setattr__(self, "agents", agents)
        object.__setattr__(self, "_index", index)
        object.__setattr__(self, "_L", L)
        object.__setattr__(self, "_cons", cons)
        object.__setattr__(self, "_pairs", sorted(set(pairs)))
        object.__setattr__(self, "_radii", radii)

    # ------------------------------------------------------------------ structure (7.2)-(7.4)
    def L(self, i: int, j: int) -> np.ndarray | None:
        return self._L.get((i, j))

    def dynamic_neighbours(self, i: int) -> list[int]:
        """N_i = {j : L_ij != 0} (7.2)."""
        return sorted(j for (a, j) in self._L if a == i)

    def dynamic_influenced(self, j: int) -> list[int]:
        return sorted(i for (i, b) in self._L if b == j)

    @property
    def coupling_constraints(self) -> list[tuple[dict, float, str]]:
        """(rows {j: H_h^[j]}, l_h, name) for h = 1..n_c; S_h is the set of keys (7.3)."""
        return list(self._cons)

    @property
    def collision_pairs(self) -> list[tuple[int, int]]:
        return list(self._pairs)

    def radius(self, i: int) -> float:
        return self._radii[i]

    def constraint_neighbours(self, i: int) -> list[int]:
        """Agents sharing a coupling constraint or a collision pair with i."""
        out = {j for rows, _, _ in self._cons if i in rows for j in rows}
        out |= {j for p in self._pairs if i in p for j in p}
        out.discard(i)
        return sorted(out)

    def talks_to(self, j: int) -> list[int]:
        """Everyone j sends to: its dynamic out-neighbours and its constraint neighbours."""
        return sorted(set(self.dynamic_influenced(j)) | set(self.constraint_neighbours(j)))

    # ------------------------------------------------------------------ the collective model (7.5)
    def block(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        """(A_ij, B_ij): A_ii, B_ii on the diagonal, E_i L_ij Cz_j and E_i L_ij Dz_j off it."""
        a = self.agents[i]
        if i == j:
            return a.A, a.B
        L = self._L.get((i, j))
        b = self.agents[j]
        if L is None:
            return np.zeros((a.n, b.n)), np.zeros((a.n, b.m))
        return a.E @ L @ b.Cz, a.E @ L @ b.Dz

    def collective(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, C) of (7.5), dense."""
        rows_A, rows_B = [], []
        for i in range(self.M):
            blocks = [self.block(i, j) for j in range(self.M)]
            rows_A.append(np.hstack([b[0] for b in blocks]))
            rows_B.append(np.hstack([b[1] for b in blocks]))
        return np.vstack(rows_A), np.vstack(rows_B), sla.block_diag(*[a.C for a in self.agents])

