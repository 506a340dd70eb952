"""Experiment context and result rows (the ``results.json`` schema of the contract)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


@dataclass
class Context:
    out: Path
    quick: bool = False
    workers: int | None = None
    executor: object = None
    progress: bool = False
    cache: dict = field(default_factory=dict)

    def runs(self, full: int, quick: int) -> int:
        return quick if self.quick else full


def row(quantity: str, ours, thesis=None, *, method=None, unit=None, ci=None, **keys) -> dict:
    """One result row: ours beside the thesis' value."""
    out = {"quantity": quantity, "method": method, "ours": _num(ours), "thesis": _num(thesis), "unit": unit}
    if ci is not None:
        out["ours_ci95"] = [float(ci[0]), float(ci[1])]
    out.update(keys)
    return out


def _num(v):
    if v is None:
        return None
    if isinstance(v, bool):
        return int(v)
    return float(v)


def experiment(id_: str, title: str, rows: list, figures: list, notes: str = "") -> dict:
    return {"id": id_, "title": title, "rows": rows, "figures": figures, "notes": notes}


def save_figure(fig, path) -> None:
    """Lay out, write (PNG, 110 dpi) and release a figure."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def finish_axes(ax, xlabel: str, ylabel: str) -> None:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.legend()
    ax.grid(alpha=0.3)
