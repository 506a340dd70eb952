"""The closed loop of a network of agents: the physical plant (6.3), message routing, and agent runtimes.

The simulator is the only place that holds the collective state. Each step it hands agent i its own
measured state x_t^[i] and the messages addressed to it at the previous step, and nothing else; the
:class:`Router` delivers a message only along an edge of the neighbour graph (j -> i when A_ij != 0),
so the information pattern of Chapter 6 is enforced here rather than promised by the agents.

Agents run in-process, or each as its own Dask actor (:class:`DaskAgents`); the numbers are the same.
In-process ``dpsmpc`` agents are stepped together by default
(:class:`~stochmpc.control.distributed_stacked.StackedDPSMPC`: one array computation per shared structure,
each agent's row still reading only its own state and its neighbours' bounds); ``NetworkScenario(stacked=False)``
steps them one by one through the router. Both give the same decisions and the same message counts.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .._checks import InputError, as_state
from ..constraints import ChanceConstraint
from ..network import BlockNoise, Network
from .closed_loop import VIOLATION_TOL, RunRecord


class Router:
    """Delivers messages along the neighbour graph only.

    Parameters
    ----------
    allowed : sequence of sets
        ``allowed[j]``: the agents j may send to (those whose dynamics j's state enters).
    """

    def __init__(self, allowed: Sequence[Iterable[int]]) -> None:
        self.allowed = [frozenset(int(h) for h in a) for a in allowed]
        M = len(self.allowed)
        for j, a in enumerate(self.allowed):
            if any(not 0 <= h < M or h == j for h in a):
                raise InputError(f"allowed[{j}]", f"agent {j} may send only to other agents 0..{M - 1}, got "
                                 f"{sorted(a)}")
        self.messages = 0
        self.floats = 0

    def route(self, outboxes) -> list[list]:
        """Inboxes of the next step from this step's outboxes (refusing any message off the graph)."""
        inboxes = [[] for _ in self.allowed]
        count = floats = 0
        if len(outboxes) != len(self.allowed):
            raise InputError("outboxes", f"one per agent: {len(self.allowed)} expected, got {len(outboxes)}")
        for j, (out, allowed) in enumerate(zip(outboxes, self.allowed)):
            for msg in out:
                if msg.sender != j:
                    raise InputError("outbox", f"agent {j} sent a message signed by agent {msg.sender}")
                if msg.receiver not in allowed:
                    raise InputError("outbox", f"agent {j} may not send to agent {msg.receiver}: not an edge of the "
                                     "neighbour graph")
                inboxes[msg.receiver].append(msg)
                floats += len(msg.values)
            count += len(out)
        self.messages += count
        self.floats += floats
        return inboxes


class InProcessAgents:
    """Agents as plain objects in this process."""

    def __init__(self, factories):
        self.agents = [f() for f in factories]

    def reset(self):
        for a in self.agents:
            a.reset()

    def initial_outboxes(self):
        return [a.initial_outbox() for a in self.agents]

    def step_all(self, xs, inboxes):
        clock = time.perf_counter
        out = []
        for a, x, inbox in zip(self.agents, xs, inboxes):
            t0 = clock()
            u, outbox = a.step(x, inbox)
            dt = clock() - t0
            i = a.info
            out.append((u, outbox, (i.strategy, i.fallback, i.infeasible, i.cost), dt))
        return out

    def close(self):
        pass


class DaskAgents:
    """Every agent as its own Dask actor (``--agents-on-dask``); a step calls all of them, then waits."""

    def __init__(self, factories, client):
        futures = [client.submit(_make_agent, f, actor=True, pure=False) for f in factories]
        self.agents = [f.result() for f in futures]
        self.client = client

    def reset(self):
        for f in [a.reset() for a in self.agents]:
            f.result()

    def initial_outboxes(self):
        futs = [a.initial_outbox() for a in self.agents]
        return [f.result() for f in futs]

    def step_all(self, xs, inboxes):
        futs = [a.step_record(x, inbox) for a, x, inbox in zip(self.agents, xs, inboxes)]
        return [f.result() for f in futs]

    def close(self):
        self.agents = []


def _make_agent(factory):
    return factory()


@dataclass(frozen=True, eq=False)
class NetworkScenario:
    """A network closed loop: plant, agents, constraints and horizon; picklable (without ``actors``).

    ``agent_factories[i]()`` builds agent i; ``constraints`` are the agents' local constraints, in agent
    order, ``constraint_owner[k]`` the agent of constraint k. ``stacked``: step in-process ``dpsmpc`` agents
    together (:meth:`stacks_agents`); ``False`` steps every agent on its own, with messages through the router.
    """

    network: Network
    agent_factories: tuple
    x0: np.ndarray
    steps: int
    Q: np.ndarray
    R: np.ndarray
    constraints: tuple[ChanceConstraint, ...]
    constraint_owner: tuple[int, ...]
    constraints_from: int = 0
    noise: BlockNoise | None = None
    actors: object = field(default=None, repr=False)      # a Dask client: agents as actors (in-process MC only)
    measurement_noise: object = None
    preview: object = None
    stacked: bool = True

    def __post_init__(self):
        # the collective start: a (n, 1) column is the same state; another shape is refused naming x0
        object.__setattr__(self, "x0", as_state("x0", self.x0, int(self.network.offsets("n")[-1])))

    def run(self, seed: np.random.SeedSequence, keep_trajectory: bool = False) -> RunRecord:
        return simulate_network(self, seed, keep_trajectory)

    def stacks_agents(self) -> bool:
        """True when :func:`simulate_network` steps the agents together: ``stacked``, in-process (no actors), and
        every agent a :class:`~stochmpc.control.distributed.DPSMPCAgent`. Then each agent's step time in the
        record is the network step's divided by M (amortised), not measured per agent."""
        if not self.stacked or self.actors is not None:
            return False
        cached = self.__dict__.get("_stacks")
        if cached is None:
            from ..control.distributed import DPSMPCAgent

            cached = all(getattr(f, "func", None) is DPSMPCAgent for f in self.agent_factories) or all(
                type(f()) is DPSMPCAgent for f in self.agent_factories)
            object.__setattr__(self, "_stacks", cached)
        return cached

    def constraint_matrices(self):
        """(C_x, C_u, b): the scalar constraints as sparse rows on the collective x and u (built once)."""
        cached = self.__dict__.get("_rows")
        if cached is None:
            offn, offm = self.network.offsets("n"), self.network.offsets("m")
            n, m = int(offn[-1]), int(offm[-1])
            rx, cx, vx, ru, cu, vu = [], [], [], [], [], []
            for k, (c, i) in enumerate(zip(self.constraints, self.constraint_owner)):
                nz = np.flatnonzero(c.a)     # local rows, placed at the owner's block
                state = c.kind == "state"
                (rx if state else ru).extend([k] * nz.size)
                (cx if state else cu).extend((nz + (offn[i] if state else offm[i])).tolist())
                (vx if state else vu).extend(c.a[nz].tolist())
            K = len(self.constraints)
            cached = (sp.csr_matrix((vx, (rx, cx)), shape=(K, n)), sp.csr_matrix((vu, (ru, cu)), shape=(K, m)),
                      np.array([c.b for c in self.constraints]))
            object.__setattr__(self, "_rows", cached)
        return cached


def simulate_network(sc: NetworkScenario, seed: np.random.SeedSequence, keep_trajectory: bool = False) -> RunRecord:
    """One closed loop of the network: the same noise draws as the centralised run of the same seed.

    When :meth:`NetworkScenario.stacks_agents` the agents are stepped together
    (:class:`~stochmpc.control.distributed_stacked.StackedDPSMPC`); the record's ``step_times`` are then the
    stacked network steps, its ``agent_step_times`` each network step divided by M (amortised: the agents
    are not timed one by one), and its message counts those the router counts on the per-agent path.
    """
    net = sc.network
    rng = np.random.default_rng(seed)
    noise = sc.noise if sc.noise is not None else net.collective_noise()
    w = noise.sample(rng, sc.steps)              # collective w, drawn as the centralised Scenario draws it
    A, B, Bw = net.collective_A(sparse=True), net.collective_B(sparse=True), net.collective_Bw(sparse=True)
    offn, offm = net.offsets("n"), net.offsets("m")
    allowed = [net.influenced(j) for j in range(net.M)]
    if sc.stacks_agents():
        return _simulate_stacked(sc, w, A, B, Bw, allowed, keep_trajectory)
    router = Router(allowed)
    runtime = DaskAgents(sc.agent_factories, sc.actors) if sc.actors is not None else InProcessAgents(sc.agent_factories)
    try:
        inboxes = Router(allowed).route(runtime.initial_outboxes())    # 'step -1': the initial windows
        n, m, M = offn[-1], offm[-1], net.M
        x = np.zeros((sc.steps + 1, n))
        u = np.zeros((sc.steps, m))
        x[0] = sc.x0
        net_times = np.zeros(sc.steps)
        agent_times = np.zeros((sc.steps, M))
        counts = {"reset": 0, "predict": 0, "fallback": 0, "infeasible": 0, "softened": 0}
        clock = time.perf_counter
        cuts = offn[1:-1]
        for t in range(sc.steps):
            t0 = clock()
            results = runtime.step_all(np.split(x[t], cuts), inboxes)
            us, outboxes, infos, dts = zip(*results)
            inboxes = router.route(outboxes)
            net_times[t] = clock() - t0
            u[t] = np.concatenate(us)
            agent_times[t] = dts
            for strategy, fallback, infeasible, _ in infos:
                if strategy in counts:
                    counts[strategy] += 1
                if fallback:
                    counts["fallback"] += 1
                if infeasible:
                    counts["infeasible"] += 1
            x[t + 1] = A @ x[t] + B @ u[t] + Bw @ w[t]          # (6.3): the physical network
    finally:
        runtime.close()
    rec = _record(sc, x, u, counts, net_times, keep_trajectory)
    rec.agent_step_times = agent_times.ravel()
    rec.messages = router.messages
    rec.message_floats = router.floats
    return rec


def _simulate_stacked(sc: NetworkScenario, w, A, B, Bw, allowed, keep_trajectory: bool) -> RunRecord:
    """:func:`simulate_network` with the agents stepped together; the same record, step for step."""
    from ..control.distributed_stacked import StackedDPSMPC

    net = sc.network
    engine = StackedDPSMPC([f() for f in sc.agent_factories], allowed)
    n, m, M = int(net.offsets("n")[-1]), int(net.offsets("m")[-1]), net.M
    x = np.zeros((sc.steps + 1, n))
    u = np.zeros((sc.steps, m))
    x[0] = sc.x0
    net_times = np.zeros(sc.steps)
    counts = {"reset": 0, "predict": 0, "fallback": 0, "infeasible": 0, "softened": 0}
    clock = time.perf_counter
    for t in range(sc.steps):
        t0 = clock()
        u[t], tally = engine.step(x[t])
        net_times[t] = clock() - t0
        for k, c in tally.items():
            counts[k] += c
        x[t + 1] = A @ x[t] + B @ u[t] + Bw @ w[t]          # (6.3): the physical network
    rec = _record(sc, x, u, counts, net_times, keep_trajectory)
    # amortised: one stacked step times all M agents at once; each agent is given the M-th part of it
    rec.agent_step_times = np.repeat(net_times / M, M)
    rec.messages = engine.messages_per_step * sc.steps             # what the router counts on the per-agent path
    rec.message_floats = engine.floats_per_step * sc.steps
    return rec


def _record(sc: NetworkScenario, x, u, counts, net_times, keep_trajectory: bool) -> RunRecord:
    viol = _violations(sc, x[:-1], u)
    cost = float(np.sum((x[:-1] @ sc.Q) * x[:-1]) + np.sum((u @ sc.R) * u))
    half = sc.steps // 2
    mss = float(np.mean(np.sum(x[half:sc.steps] ** 2, axis=1)))
    return RunRecord(viol, counts, net_times, cost, float(np.abs(u).sum()), mss,
                     x if keep_trajectory else None, u if keep_trajectory else None)


def _violations(sc: NetworkScenario, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(constraints, steps) flags, from two sparse products (one row per scalar constraint)."""
    Cx, Cu, b = sc.constraint_matrices()
    vals = Cx @ x.T + Cu @ u.T
    return vals > (b + VIOLATION_TOL * np.maximum(1.0, np.abs(b)))[:, None]
