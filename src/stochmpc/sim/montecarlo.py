"""Monte Carlo campaigns, executor-agnostic and deterministic.

Run k draws its noise from the k-th child of ``numpy.random.SeedSequence(seed)``, so the
result is the same whatever executes the runs: in-process, local worker processes, or any
executor with ``submit`` (a Dask ``Client`` included). Runs travel in batches; each batch
returns reduced records only.
"""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from .._checks import as_int
from .closed_loop import RunRecord, Scenario, simulate
from .stats import clopper_pearson


def run_batch(scenario: Scenario, seeds: list, keep: list[bool]) -> list[RunRecord]:
    """Simulate the runs of one batch (executed on a worker)."""
    return [simulate(scenario, s, k) for s, k in zip(seeds, keep)]


@dataclass
class MonteCarloResult:
    """All runs of a campaign, reduced."""

    scenario: Scenario
    seed: int
    records: list[RunRecord]

    @property
    def runs(self) -> int:
        return len(self.records)

    def violation_matrix(self) -> np.ndarray:
        """(runs, n_constraints, steps) bool."""
        return np.array([r.violations for r in self.records])

    def constraint_rows(self) -> list[dict]:
        sc, V = self.scenario, self.violation_matrix()
        rows = []
        for i, c in enumerate(sc.constraints):
            first = sc.constraints_from if c.kind != "input" else 0
            counted = V[:, i, first:]
            k, n = int(counted.sum()), int(counted.size)
            rate = k / n if n else float("nan")
            lo, hi = clopper_pearson(k, n)
            rows.append({"name": c.name, "kind": c.kind, "p": c.p, "violation_rate": rate,
                         "violation_ci95": [lo, hi], "violations": k, "counted": n,
                         "violation_rate_by_step": V[:, i, :].mean(axis=0).tolist()})
        return rows

    def totals(self) -> dict:
        keys = ("reset", "predict", "fallback", "infeasible", "softened")
        return {k: int(sum(r.counts[k] for r in self.records)) for k in keys}

    def step_times(self) -> np.ndarray:
        return np.concatenate([r.step_times for r in self.records]) if self.records else np.zeros(0)

    def document(self, case: str, method: str, strategies: bool = True, softened: bool = False) -> dict:
        """The result document of the contract (section 3)."""
        tot = self.totals()
        times = self.step_times() * 1e3
        return {
            "case": case, "method": method, "runs": self.runs, "steps": self.scenario.steps, "seed": self.seed,
            "constraints": self.constraint_rows(),
            "infeasible_steps": tot["infeasible"],
            "fallback_steps": tot["fallback"],
            "softened_steps": tot["softened"] if softened else None,   # soft-constrained methods only
            "strategy_counts": {"reset": tot["reset"], "predict": tot["predict"]} if strategies else None,
            "step_time_ms": {"median": float(np.median(times)), "p95": float(np.percentile(times, 95)),
                             "max": float(times.max())} if times.size else None,
            "cost_mean": float(np.mean([r.cost for r in self.records])),
            "input_abs_sum_mean": float(np.mean([r.input_abs_sum for r in self.records])),
            "mean_square_state": float(np.mean([r.mean_square_state for r in self.records])),
        }


def _batches(runs: int, parts: int) -> list[range]:
    size = max(1, -(-runs // parts))
    return [range(i, min(i + size, runs)) for i in range(0, runs, size)]


def monte_carlo(scenario: Scenario, runs: int, seed: int = 0, *, workers: int | None = None,
                executor=None, keep_trajectories: int = 0, progress: bool = False) -> MonteCarloResult:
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
        Keep the state/input trajectories of the first this-many runs (for plots).
    progress : bool
        Show a tqdm progress bar.
    """
    runs = as_int("runs", runs, minimum=1)
    seeds = np.random.SeedSequence(as_int("seed", seed, minimum=0)).spawn(runs)
    keep = [k < keep_trajectories for k in range(runs)]
    workers = (os.cpu_count() or 1) if workers is None else as_int("workers", workers, minimum=1)
    bar = _progress(runs, progress)
    records: list[RunRecord] = []
    if executor is None and (workers == 1 or runs < 4):
        for b in _batches(runs, max(1, runs // 20)):
            records += run_batch(scenario, [seeds[i] for i in b], [keep[i] for i in b])
            bar.update(len(b))
    else:
        own = executor is None
        pool = ProcessPoolExecutor(max_workers=workers) if own else executor
        try:
            parts = (workers if own else 8) * 4
            batches = _batches(runs, parts)
            futures = [pool.submit(run_batch, scenario, [seeds[i] for i in b], [keep[i] for i in b]) for b in batches]
            for b, fut in zip(batches, futures):
                records += fut.result()
                bar.update(len(b))
        finally:
            if own:
                pool.shutdown()
    bar.close()
    return MonteCarloResult(scenario, int(seed), records)


class _NoBar:
    def update(self, n):
        pass

    def close(self):
        pass


def _progress(total: int, enabled: bool):
    if not enabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, unit="run", leave=False)
