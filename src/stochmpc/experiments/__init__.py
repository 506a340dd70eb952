"""Thesis experiments (``stochmpc reproduce``): each returns rows of ours beside the thesis' values."""

from __future__ import annotations

import platform
import time
from pathlib import Path

from .._checks import InputError
from ..cases.runner import collecting_documents
from . import building, chapter2, chapter3, chapter4, chapter5, chapter6, chapter7, chapter8, closed_loop, performance
from .audit import exceedances, ordered
from .base import Context
from .report import write_results

EXPERIMENTS = {**chapter2.EXPERIMENTS, **chapter3.EXPERIMENTS, **chapter4.EXPERIMENTS, **building.EXPERIMENTS,
               **chapter5.EXPERIMENTS, **chapter6.EXPERIMENTS, **chapter7.EXPERIMENTS, **chapter8.EXPERIMENTS,
               **closed_loop.EXPERIMENTS, **performance.EXPERIMENTS}


def reproduce(ids=None, *, quick: bool = False, out="out", workers=None, executor=None, progress=False) -> Path:
    """Run experiments (all by default) and write report.md, report.html, results.json and figures to ``out``."""
    ids = list(ids) if ids else list(EXPERIMENTS)
    for i in ids:
        if i not in EXPERIMENTS:
            raise InputError("EXPERIMENT", f"unknown experiment {i!r}; one of {', '.join(EXPERIMENTS)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ctx = Context(out, quick, workers, executor, progress)
    started = time.perf_counter()
    results = {"experiments": [], "exceedances": []}
    for i in ids:
        with collecting_documents() as documents:
            results["experiments"].append(EXPERIMENTS[i](ctx))
        results["exceedances"] += exceedances(i, documents)
    results["exceedances"] = ordered(results["exceedances"])
    header = (f"{'Quick' if quick else 'Full'} reproduction of {len(ids)} experiment(s) in "
              f"{time.perf_counter() - started:.0f} s on {platform.machine()} / Python {platform.python_version()}. "
              "'thesis' is the value printed in the thesis (— where it gives a figure only).")
    return write_results(results, out, header)


__all__ = ["reproduce", "EXPERIMENTS"]
