"""Monte Carlo campaigns, executor-agnostic and deterministic.

Run k draws its noise from the k-th child of ``numpy.random.SeedSequence(seed)``, so the
result is the same whatever executes the runs: in-process, local worker processes, or any
executor with ``submit`` (a Dask ``Client`` included).

Runs travel in batches and each batch is reduced on the worker that ran it: violation counts
per constraint and step, the joint (any state/output constraint) count per step, strategy
counts, a histogram of step times, and three scalars per run (cost, input energy, mean square
state). Memory and traffic therefore grow with runs + steps, not runs x steps, unless
trajectories are asked for. Every reduction is exact (integer counts, per-run scalars placed by
run index), so the document is bit-for-bit the same for any batching, worker count or executor.
Runs stepped together (``batch`` > 1, :mod:`stochmpc.sim.batch`) keep that for a given ``batch``; against
one run at a time they agree exactly in counts and strategies and to round-off in costs.

Batch size is measured, not guessed: one pilot run is timed in-process and batches are sized to
about ``TARGET_BATCH_S`` seconds of work (longer on an external cluster, whose per-task
overhead is larger), which keeps scheduling overhead at a few per cent, but never so large that
the workers run out of batches to share.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .._checks import as_int
from .closed_loop import RunRecord, Scenario, counted_from
from .stats import POOLED_CI_METHOD, clopper_pearson, clustered_interval, step_statistics

TARGET_BATCH_S = 0.25           # local worker processes
TARGET_BATCH_S_CLUSTER = 1.0    # Dask and other executors
BATCHES_PER_WORKER = 4          # at least this many batches per worker, for load balance
# step-time histogram: log-spaced bins from 0.1 us to 1000 s, 3 % wide
TIME_BINS = np.geomspace(1e-7, 1e3, 801)
COUNT_KEYS = ("reset", "predict", "fallback", "infeasible", "softened")
PILOT_CONFIRM_S = 60.0          # a projection above this after run 0 is confirmed by timing run 1 as well


@dataclass
class BatchSummary:
    """What one batch sends back: reduced counts, per-run scalars, and the kept trajectories."""

    indices: np.ndarray            # run indices of the batch
    violation_counts: np.ndarray   # (n_constraints, steps) int
    joint_counts: np.ndarray       # (steps,) int: runs with any state/output constraint violated at t
    counts: dict
    time_hist: np.ndarray          # (len(TIME_BINS) + 1,) int
    time_max: float
    cost: np.ndarray
    input_abs_sum: np.ndarray
    mean_square_state: np.ndarray
    kept: list = field(default_factory=list)   # [(run index, RunRecord)]
    agent_time_hist: np.ndarray | None = None   # networks: histogram of the agents' own steps
    agent_time_max: float = 0.0
    messages: int = 0
    message_floats: int = 0
    extras: list = field(default_factory=list)  # [(run index, small dict)]: per-run findings (collisions, goals)
    excess: np.ndarray | None = None            # (runs in batch, n_constraints): how far violations went
    violated: np.ndarray | None = None          # (runs in batch, n_constraints): violated counted steps
    saturated: np.ndarray | None = None         # (m,) int: steps at which the plant got a clipped input
    by_strategy: np.ndarray | None = None       # (2, 2, n_constraints, steps) int: see strategy_tallies


def strategy_tallies(V: np.ndarray, S: np.ndarray, kinds: list[str], agents: list | None = None) -> np.ndarray:
    """Runs, and violating runs, at every row and step split by the initialisation that decided the value.

    ``S`` is (runs, steps) for one controller, or (runs, steps, M) with one column per agent (fleets), whose rows
    then belong to ``agents[i]`` (rows of two agents, such as pairs, are not split). A state or output row at t
    (the state x_t) is decided by the strategy chosen at t - 1, every other row (the input u_t, a fleet's position
    after step t) by the one chosen at t. Returns T[s, 0] = runs whose deciding step used strategy s (0: S1 reset,
    1: S2 predict) and T[s, 1] = those of them violating the row, each (n_constraints, steps).
    """
    R, n_c, steps = V.shape
    deciding = np.zeros((R, n_c, steps), dtype=np.int8)
    for i, kind in enumerate(kinds):
        if S.ndim == 3:
            a = agents[i] if agents is not None else None
            if a is None:
                continue
            Si = S[:, :, a]
        else:
            Si = S
        if kind in ("state", "output"):
            deciding[:, i, 1:] = Si[:, :-1]
        else:
            deciding[:, i, :] = Si
    out = np.zeros((2, 2, n_c, steps), dtype=np.int64)
    for s, code in enumerate((1, 2)):
        chosen = deciding == code
        out[s, 0] = chosen.sum(axis=0)
        out[s, 1] = (chosen & V).sum(axis=0)
    return out


def _summarise(indices, records: list[RunRecord], keep: list[bool], joint_rows: np.ndarray,
               first: np.ndarray | None = None, kinds: list[str] | None = None,
               agents: list | None = None) -> BatchSummary:
    for i, r in zip(indices, records):
        r.run_index = int(i)
    V = np.array([r.violations for r in records])
    first = np.zeros(V.shape[1], dtype=int) if first is None else first
    counted = np.arange(V.shape[2])[None, :] >= first[:, None]
    # each run's violated counted steps, per row: what the run-clustered pooled interval is built from
    per_run = (V & counted[None]).sum(axis=2).astype(np.int64)
    saturated = [r.saturated for r in records if getattr(r, "saturated", None) is not None]
    strategies = [getattr(r, "strategy_steps", None) for r in records]
    by_strategy = (strategy_tallies(V, np.array(strategies), kinds, agents) if kinds is not None and strategies
                   and all(x is not None for x in strategies) else None)
    times = np.concatenate([r.step_times for r in records])
    agent_times = [r.agent_step_times for r in records if r.agent_step_times is not None]
    agent_times = np.concatenate(agent_times) if agent_times else None
    return BatchSummary(
        indices=np.asarray(indices, dtype=int),
        violation_counts=V.sum(axis=0).astype(np.int64),
        joint_counts=(V[:, joint_rows, :].any(axis=1).sum(axis=0).astype(np.int64) if joint_rows.size
                      else np.zeros(V.shape[2], dtype=np.int64)),
        counts={k: int(sum(r.counts[k] for r in records)) for k in COUNT_KEYS},
        time_hist=np.bincount(np.searchsorted(TIME_BINS, times), minlength=len(TIME_BINS) + 1),
        time_max=float(times.max()) if times.size else 0.0,
        cost=np.array([r.cost for r in records]),
        input_abs_sum=np.array([r.input_abs_sum for r in records]),
        mean_square_state=np.array([r.mean_square_state for r in records]),
        kept=[(int(i), r) for i, r, k in zip(indices, records, keep) if k],
        agent_time_hist=(None if agent_times is None
                         else np.bincount(np.searchsorted(TIME_BINS, agent_times), minlength=len(TIME_BINS) + 1)),
        agent_time_max=float(agent_times.max()) if agent_times is not None and agent_times.size else 0.0,
        messages=int(sum(r.messages for r in records)), message_floats=int(sum(r.message_floats for r in records)),
        extras=[(int(i), _small(r.extras)) for i, r in zip(indices, records) if getattr(r, "extras", None) is not None],
        excess=(np.array([r.excess for r in records]) if all(r.excess is not None for r in records) else None),
        violated=per_run,
        saturated=np.sum(saturated, axis=0).astype(np.int64) if saturated else None,
        by_strategy=by_strategy)


def _small(extras: dict) -> dict:
    """The per-run findings that travel back (trajectories stay with the kept records)."""
    return {k: v for k, v in extras.items() if not isinstance(v, np.ndarray) and v is not None or k == "deadlocks"}


def run_seed(seed: int, k: int) -> np.random.SeedSequence:
    """The k-th child of ``SeedSequence(seed)``, made directly (``spawn`` would build all the others)."""
    return np.random.SeedSequence(seed, spawn_key=(k,))


def run_batch(scenario: Scenario, seed: int, start: int, stop: int, keep_first: int, batch: int = 1) -> BatchSummary:
    """Simulate and reduce runs start..stop-1 (executed on a worker; only six numbers travel there).

    ``batch`` > 1: the runs are stepped ``batch`` at a time as arrays (:mod:`stochmpc.sim.batch`) and reduced from
    those arrays (:func:`_summarise_outcomes`), to the same summary.
    """
    indices = range(start, stop)
    keep = [k < keep_first for k in indices]
    joint = np.array([i for i, c in enumerate(scenario.constraints) if c.kind != "input"], dtype=int)
    kinds, agents = [c.kind for c in scenario.constraints], [getattr(c, "agent", None) for c in scenario.constraints]
    if batch > 1 and stop > start:
        from .batch import simulate_outcomes

        outcomes = simulate_outcomes(scenario, seed, indices, keep, batch)
        return _summarise_outcomes(list(indices), outcomes, joint, counted_from(scenario), kinds, agents)
    records = [scenario.run(run_seed(seed, k), kk) for k, kk in zip(indices, keep)]
    return _summarise(list(indices), records, keep, joint, counted_from(scenario), kinds, agents)


def _summarise_outcomes(indices, outcomes: list, joint_rows: np.ndarray, first: np.ndarray, kinds: list[str],
                        agents: list) -> BatchSummary:
    """:func:`_summarise` of the runs stepped together (:class:`~stochmpc.sim.batch.BatchOutcome`s, in run order),
    from their arrays: the same summary as of their RunRecords, without building one per run."""
    V = np.concatenate([o.violations for o in outcomes])
    counted = np.arange(V.shape[2])[None, :] >= first[:, None]
    per_run = (V & counted[None]).sum(axis=2).astype(np.int64)
    S = np.concatenate([o.strategy for o in outcomes])
    by_strategy = strategy_tallies(V, S, kinds, agents) if S.shape[0] and S.any(axis=1).all() else None
    hist = np.zeros(len(TIME_BINS) + 1, dtype=np.int64)
    for o in outcomes:                 # every run of a batch has its step times: the batched step's over B
        hist += len(o) * np.bincount(np.searchsorted(TIME_BINS, o.step_times), minlength=len(TIME_BINS) + 1)
    time_max = max((float(o.step_times.max()) for o in outcomes if o.step_times.size and len(o)), default=0.0)
    kept, at = [], 0
    for o in outcomes:
        for b in np.flatnonzero(o.keep):
            r = o.record(int(b))
            r.run_index = int(indices[at + b])
            kept.append((r.run_index, r))
        at += len(o)
    saturated = [o.saturated for o in outcomes if o.saturated is not None and len(o)]
    return BatchSummary(
        indices=np.asarray(indices, dtype=int),
        violation_counts=V.sum(axis=0).astype(np.int64),
        joint_counts=(V[:, joint_rows, :].any(axis=1).sum(axis=0).astype(np.int64) if joint_rows.size
                      else np.zeros(V.shape[2], dtype=np.int64)),
        counts={k: int(sum(int(o.counts[k].sum()) for o in outcomes)) for k in COUNT_KEYS},
        time_hist=hist, time_max=time_max,
        cost=np.concatenate([o.cost for o in outcomes]),
        input_abs_sum=np.concatenate([o.input_abs_sum for o in outcomes]),
        mean_square_state=np.concatenate([o.mean_square_state for o in outcomes]),
        kept=kept,
        excess=np.concatenate([o.excess for o in outcomes]),
        violated=per_run,
        saturated=np.concatenate(saturated).sum(axis=0).astype(np.int64) if saturated else None,
        by_strategy=by_strategy)


@dataclass
class MonteCarloResult:
    """A campaign, reduced: counts, per-run scalars, step-time histogram, and kept trajectories."""

    scenario: Scenario
    seed: int
    runs: int
    violation_counts: np.ndarray
    joint_counts: np.ndarray
    counts: dict
    time_hist: np.ndarray
    time_max: float
    cost: np.ndarray
    input_abs_sum: np.ndarray
    mean_square_state: np.ndarray
    records: list[RunRecord]       # the kept runs (``keep_trajectories``), in run order
    batches: int = 0
    agent_time_hist: np.ndarray | None = None     # networks only
    agent_time_max: float = 0.0
    messages: int = 0
    message_floats: int = 0
    extras: list = field(default_factory=list)    # per run (by index): the scenario's findings, if any
    excess: np.ndarray | None = None              # (runs, n_constraints): sum of max(0, a'v - b_t) per run
    violated: np.ndarray | None = None            # (runs, n_constraints): violated counted steps per run
    saturated: np.ndarray | None = None           # (m,): steps at which the plant received a clipped input
    by_strategy: np.ndarray | None = None         # (2, 2, n_constraints, steps): see strategy_tallies
    stepped: int = 1                              # runs stepped together (``batch``): step times are shares of it

    @classmethod
    def empty(cls, scenario: Scenario, seed: int, runs: int) -> MonteCarloResult:
        n_c = len(scenario.constraints)
        return cls(scenario, seed, runs, np.zeros((n_c, scenario.steps), dtype=np.int64),
                   np.zeros(scenario.steps, dtype=np.int64), dict.fromkeys(COUNT_KEYS, 0),
                   np.zeros(len(TIME_BINS) + 1, dtype=np.int64), 0.0, np.zeros(runs), np.zeros(runs),
                   np.zeros(runs), [], 0)

    def add(self, b: BatchSummary) -> None:
        """Fold one batch in (exact: integer sums, per-run values placed by index)."""
        self.violation_counts += b.violation_counts
        self.joint_counts += b.joint_counts
        for k in COUNT_KEYS:
            self.counts[k] += b.counts[k]
        self.time_hist += b.time_hist
        self.time_max = max(self.time_max, b.time_max)
        self.cost[b.indices] = b.cost
        self.input_abs_sum[b.indices] = b.input_abs_sum
        self.mean_square_state[b.indices] = b.mean_square_state
        if b.kept:
            in_order = not self.records or self.records[-1].run_index < b.kept[0][0]
            self.records.extend(r for _, r in b.kept)
            if not in_order:                  # batches from an executor may arrive out of order
                self.records.sort(key=lambda r: r.run_index)
        self.batches += 1
        if b.agent_time_hist is not None:
            self.agent_time_hist = b.agent_time_hist if self.agent_time_hist is None else self.agent_time_hist + b.agent_time_hist
            self.agent_time_max = max(self.agent_time_max, b.agent_time_max)
        self.messages += b.messages
        self.message_floats += b.message_floats
        if b.excess is not None:
            if self.excess is None:
                self.excess = np.zeros((self.runs, b.excess.shape[1]))
            self.excess[b.indices] = b.excess
        if b.violated is not None:
            if self.violated is None:
                self.violated = np.zeros((self.runs, b.violated.shape[1]), dtype=np.int64)
            self.violated[b.indices] = b.violated
        if b.by_strategy is not None:
            self.by_strategy = b.by_strategy.copy() if self.by_strategy is None else self.by_strategy + b.by_strategy
        if b.saturated is not None:
            self.saturated = b.saturated.copy() if self.saturated is None else self.saturated + b.saturated
        if b.extras:
            if len(self.extras) < self.runs:
                self.extras.extend([None] * (self.runs - len(self.extras)))
            for i, e in b.extras:
                self.extras[i] = e

    def constraint_rows(self) -> list[dict]:
        """Contract sections 3 and 7: per row the pooled rate (run-clustered interval) and the per-step statistics."""
        sc = self.scenario
        rows = []
        first_of = counted_from(sc)
        for i, c in enumerate(sc.constraints):
            first = int(first_of[i])
            T = max(sc.steps - first, 0)
            k, n = int(self.violation_counts[i, first:].sum()), self.runs * T
            rate = k / n if n else float("nan")
            per_run = self.violated[:, i] if self.violated is not None else None
            lo, hi = (clustered_interval(k, int(np.sum(per_run.astype(np.int64) ** 2)), self.runs, T)
                      if per_run is not None else clopper_pearson(k, n))
            rows.append({"name": c.name, "kind": c.kind, "p": c.p, "violation_rate": rate,
                         "violation_ci95": [lo, hi],
                         "violation_ci95_method": POOLED_CI_METHOD if per_run is not None else
                         "Clopper-Pearson on (run, step) pairs as independent draws",
                         "violation_ci95_naive": list(clopper_pearson(k, n)),
                         "violations": k, "counted": n,
                         "violation_rate_by_step": (self.violation_counts[i] / self.runs).tolist(),
                         **self._step_statistics(i, c.p, first),
                         "violation_magnitude_mean": (float(self.excess[:, i].mean()) if self.excess is not None
                                                      else None)})
        return rows

    def _step_statistics(self, i: int, p: float, first: int) -> dict:
        """step_statistics of row i, the worst step split by the initialisation that decided it (p-SMPC family)."""
        out = step_statistics(self.violation_counts[i], self.runs, p, first)
        worst = out["worst_step"]
        if worst is not None and self.by_strategy is not None:
            t = worst["step"]
            worst["by_strategy"] = {}
            for s, label in enumerate(("reset", "predict")):
                n, k = int(self.by_strategy[s, 0, i, t]), int(self.by_strategy[s, 1, i, t])
                worst["by_strategy"][label] = {"runs": n, "rate": k / n if n else None,
                                               "ci95": list(clopper_pearson(k, n)) if n else None}
        return out

    def joint_violation(self) -> tuple[int, int]:
        """(violated, counted) (run, step) pairs with any state/output constraint violated, t >= constraints_from."""
        first = self.scenario.constraints_from
        return int(self.joint_counts[first:].sum()), self.runs * max(self.scenario.steps - first, 0)

    def totals(self) -> dict:
        return dict(self.counts)

    def step_time_quantile(self, q: float, hist: np.ndarray | None = None) -> float:
        """Quantile of the step times from the histogram (bin centre, within 3 %), seconds."""
        hist = self.time_hist if hist is None else hist
        total = int(hist.sum())
        if total == 0:
            return float("nan")
        k = int(np.searchsorted(np.cumsum(hist), q * total, side="left"))
        edges = np.concatenate([[TIME_BINS[0]], TIME_BINS, [TIME_BINS[-1]]])
        return float(np.sqrt(edges[k] * edges[k + 1]))

    def _step_time_ms(self) -> dict:
        """Median, p95 and max of the controller's step time. Runs stepped together (``batch`` > 1) share one
        batched step: each run's step time is then that step's wall time over B, an amortised cost, not the
        latency of one controller (``stochmpc bench`` or ``--batch 1`` measure that); ``batch`` says so."""
        times = {"median": 1e3 * self.step_time_quantile(0.5), "p95": 1e3 * self.step_time_quantile(0.95),
                 "max": 1e3 * self.time_max}
        return {**times, "batch": self.stepped} if self.stepped > 1 else times

    def document(self, case: str, method: str, strategies: bool = True, softened: bool = False) -> dict:
        """The result document of the contract (section 3)."""
        tot = self.totals()
        timed = int(self.time_hist.sum()) > 0
        return {
            "case": case, "method": method, "runs": self.runs, "steps": self.scenario.steps, "seed": self.seed,
            "constraints": self.constraint_rows(),
            "infeasible_steps": tot["infeasible"],
            "fallback_steps": tot["fallback"],
            "softened_steps": tot["softened"] if softened else None,   # soft-constrained methods only
            "strategy_counts": {"reset": tot["reset"], "predict": tot["predict"]} if strategies else None,
            "step_time_ms": self._step_time_ms() if timed else None,
            "cost_mean": float(np.mean(self.cost)),
            "input_abs_sum_mean": float(np.mean(self.input_abs_sum)),
            "mean_square_state": float(np.mean(self.mean_square_state)),
            "saturated_steps": self.saturated.tolist() if self.saturated is not None else None,
        }


def batch_size(run_seconds: float, runs: int, workers: int, target: float) -> int:
    """Runs per batch: about ``target`` seconds of work, and at least BATCHES_PER_WORKER batches per worker."""
    by_time = max(1, int(target / max(run_seconds, 1e-6)))
    by_balance = max(1, math.ceil(runs / (BATCHES_PER_WORKER * workers)))
    return min(by_time, by_balance)


def monte_carlo(scenario: Scenario, runs: int, seed: int = 0, *, workers: int | None = None,
                executor: Any | None = None, keep_trajectories: int = 0, progress: bool | str = False,
                on_estimate: Callable[[float], None] | None = None,
                clock: Callable[[], float] = time.perf_counter, batch: int = 1) -> MonteCarloResult:
    """Closed-loop Monte Carlo of ``runs`` runs.

    Parameters
    ----------
    scenario : Scenario
    runs : int
    seed : int
        Master seed: run k uses ``SeedSequence(seed).spawn(runs)[k]``.
    workers : int, optional
        Local worker processes (default: number of cores; 1 runs in-process).
    executor : object with ``submit``, optional
        Any executor (e.g. a Dask ``Client``); overrides ``workers``.
    keep_trajectories : int
        Keep the full records (trajectories, per-step flags and times) of the first this-many runs.
    progress : bool or str
        Show a tqdm progress bar (runs done, rate, ETA); a string is its label (the method's name).
    on_estimate : callable, optional
        Called once, before the runs after the pilot are started (``batch`` > 1: after the first batch, since a
        batched run costs a fraction of the pilot's lone one), with the projected wall time of the whole
        campaign in seconds (see :func:`projected_seconds`), so that a caller can warn about a long one.
    clock : callable
        The clock the pilot is timed with (seconds); tests inject a fake one.
    batch : int
        Runs stepped together as arrays (``--batch``; see :mod:`stochmpc.sim.batch`, which says which
        scenarios can be); 1 steps one run at a time. The numbers do not depend on it (costs to round-off).

    Returns
    -------
    MonteCarloResult
        The campaign reduced exactly (integer counts, per-run scalars, a step-time histogram) and the kept
        runs; ``result.document(case, method)`` is the JSON result document of the contract, with each
        constraint's ``violation_rate``, its run-clustered ``violation_ci95``, the per-step rates and
        ``worst_step``. The numbers do not depend on ``workers`` or ``executor``.

    Examples
    --------
    >>> import numpy as np
    >>> import stochmpc as sm
    >>> plant = sm.LinearSystem(A=[[1.6, 1.1], [-0.7, 1.2]], B=[[1.0], [1.0]])
    >>> noise = sm.make_noise("uniform", cov=np.eye(2) / 144)
    >>> cons = [sm.ChanceConstraint("state", a=[1.0, 0.1364], b=0.5, p=0.2)]
    >>> design = sm.design_psmpc(plant, noise, cons, Q=1.0, R=1.0, N=5, tightening="quantile")
    >>> scenario = sm.Scenario(plant, noise, tuple(cons), lambda: sm.FixedGainPSMPC(design),
    ...                        x0=[0.3, -0.2], steps=20, Q=np.eye(2), R=np.eye(1))
    >>> result = sm.monte_carlo(scenario, runs=20, seed=0, workers=1)
    >>> row = result.document("academic", "psmpc-fixed")["constraints"][0]
    >>> row["name"], row["p"], len(row["violation_ci95"]), len(row["violation_rate_by_step"])
    ('x0 + 0.1364 x1 <= 0.5', 0.2, 2, 20)
    >>> again = sm.monte_carlo(scenario, runs=20, seed=0, workers=1)
    >>> bool((again.violation_counts == result.violation_counts).all())     # same seed, same numbers
    True
    """
    runs = as_int("runs", runs, minimum=1)
    seed = as_int("seed", seed, minimum=0)
    keep = as_int("keep_trajectories", keep_trajectories, minimum=0)
    batch = as_int("batch", batch, minimum=1)
    workers = (os.cpu_count() or 1) if workers is None else as_int("workers", workers, minimum=1)
    bar = _progress(runs, progress)
    result = MonteCarloResult.empty(scenario, seed, runs)
    result.stepped = max(1, int(batch))
    # the pilot: run 0 in-process, timed; its summary is part of the result
    started = clock()
    result.add(run_batch(scenario, seed, 0, 1, keep))
    run_seconds = clock() - started
    bar.update(1)
    done = 1
    serial = executor is None and (workers == 1 or runs < 4)
    n_workers = 1 if serial else (workers if executor is None else _executor_workers(executor))
    if on_estimate is not None and batch <= 1:
        if runs > 2 and projected_seconds(clock() - started, run_seconds, runs - 1, n_workers) > PILOT_CONFIRM_S:
            # run 0 pays the one-off costs (compiling, caches): a long projection is confirmed by a second run
            t1 = clock()
            result.add(run_batch(scenario, seed, 1, 2, keep))
            run_seconds = min(run_seconds, clock() - t1)
            bar.update(1)
            done = 2
        on_estimate(projected_seconds(clock() - started, run_seconds, runs - done, n_workers))
    rest = range(done, runs)
    stepped = (batch,) if batch > 1 else ()           # B = 1: the call of one run at a time, as it always was
    # batched runs cost a fraction of the pilot's lone run: they are projected from the first batch instead
    estimate = on_estimate if batch > 1 else None
    if estimate is not None and not rest:
        estimate(clock() - started)
    if serial:
        for b in _chunks(rest, _batched_size(batch_size(run_seconds, runs, 1, TARGET_BATCH_S), batch, len(rest), 1)):
            t1 = clock()
            result.add(run_batch(scenario, seed, b.start, b.stop, keep, *stepped))
            bar.update(len(b))
            if estimate is not None:
                estimate(projected_seconds(clock() - started, (clock() - t1) / len(b), rest.stop - b.stop, 1))
                estimate = None
    else:
        own = executor is None
        pool = ProcessPoolExecutor(max_workers=workers) if own else executor
        size = _batched_size(batch_size(run_seconds, runs, n_workers, TARGET_BATCH_S if own else TARGET_BATCH_S_CLUSTER),
                             batch, len(rest), n_workers)
        try:
            batches = _chunks(rest, size)
            futures = [pool.submit(run_batch, scenario, seed, b.start, b.stop, keep, *stepped) for b in batches]
            for b, fut in zip(batches, futures):
                result.add(fut.result())
                bar.update(len(b))
                if estimate is not None:      # the first batch back: its wall time was shared by the workers
                    estimate(projected_seconds(clock() - started, (clock() - started) / len(b), len(rest) - len(b),
                                               n_workers))
                    estimate = None
        finally:
            if own:
                pool.shutdown()
    bar.close()
    return result


def _batched_size(size: int, batch: int, remaining: int, workers: int) -> int:
    """Runs stepped together: a unit of work is a whole number of batches, so that the batches (runs 1..B,
    B+1..2B, ...; run 0 is the pilot) are the same whichever worker gets them, and so is the document."""
    if batch <= 1:
        return size
    return batch * max(1, min(size // batch, math.ceil(remaining / (batch * max(1, workers)))))


def projected_seconds(elapsed: float, run_seconds: float, remaining: int, workers: int) -> float:
    """The campaign's projected wall time: ``elapsed`` so far plus ``remaining`` runs of ``run_seconds`` each,
    shared by ``workers`` (a lower estimate where the runs cannot keep every worker busy)."""
    return elapsed + run_seconds * remaining / max(1, min(workers, max(remaining, 1)))


def _chunks(indices: range, size: int) -> list[range]:
    return [indices[i:i + size] for i in range(0, len(indices), size)]


def _executor_workers(executor) -> int:
    """Worker count of a Dask client (its threads), else 8."""
    try:
        info = executor.scheduler_info()
        return max(1, sum(w.get("nthreads", 1) for w in info["workers"].values()))
    except Exception:  # noqa: BLE001 - any executor without Dask's introspection
        return 8


class _NoBar:
    def update(self, n):
        pass

    def close(self):
        pass


def _progress(total: int, enabled: bool | str):
    if not enabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, unit="run", leave=False, desc=enabled if isinstance(enabled, str) else None)
