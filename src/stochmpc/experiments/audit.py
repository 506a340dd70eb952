"""The report's audit of per-step promises: every constraint row of every run whose worst step lies above p.

A chance constraint promises a violation probability of at most p at each step. The experiments run many
campaigns; this module reads every result document they made (``collecting_documents``) and lists each row
whose worst counted step's rate over runs is above its p, with the step's interval, whether the excess is
statistically significant (``holds``) and its cause where one is measured.
"""

from __future__ import annotations

SELECTION = ("S1/S2 selection: the initialisation is chosen after the noise is seen, and S2's tightening does not "
             "condition on that choice (as measured in chance-closed-loop)")


# methods whose design makes no per-step promise of violation probability p
NO_PER_STEP_PROMISE = {
    "nominal": "certainty-equivalent MPC: the rows hold for the nominal prediction only, with no tightening",
    "avsmpc": "av-SMPC bounds the time-average of the violations (§4.1.2), not the probability at each step",
}


def _cause(row: dict, method: str) -> str:
    """What the document itself shows about why the worst step exceeds p."""
    if method in NO_PER_STEP_PROMISE:
        return NO_PER_STEP_PROMISE[method]
    w = row["worst_step"]
    by = w.get("by_strategy")
    if by and by["predict"]["runs"] and by["reset"]["runs"]:
        s1, s2 = by["reset"], by["predict"]
        if s2["rate"] > row["p"] >= s1["rate"] or (s2["rate"] > s1["rate"] and s2["ci95"][0] > row["p"]):
            return (f"{SELECTION}: at this step {s2['rate']:.3f} of the {s2['runs']} runs decided by S2 violate "
                    f"the row, {s1['rate']:.3f} of the {s1['runs']} decided by S1")
    if row.get("holds"):
        return (f"within sampling error: the simultaneous lower bound {w['lower_simultaneous']:.3f} is at or "
                "below p")
    if method == "dpsmpc-tracking" and not by:
        return ("a row of two robots, each choosing S1/S2 after seeing its state: the selection effect measured on "
                "the single-robot rows (not split for pairs)")
    return "not known"


def exceedances(experiment_id: str, documents: list[dict]) -> list[dict]:
    """One entry per (document, constraint row) whose worst step's rate is above p."""
    out = []
    for doc in documents:
        for row in doc.get("constraints") or []:
            w = row.get("worst_step")
            if w is None or w["rate"] <= row["p"]:
                continue
            out.append({"experiment": experiment_id, "case": doc["case"], "method": doc["method"],
                        "runs": doc["runs"], "constraint": row["name"], "p": row["p"], "step": w["step"],
                        "rate": w["rate"], "ci95": w["ci95"], "holds": row.get("holds"),
                        "pooled_rate": row["violation_rate"], "cause": _cause(row, doc["method"])})
    return out


def ordered(entries: list[dict]) -> list[dict]:
    """Significant exceedances (``holds`` false) first, then the rest; the experiments' order within each."""
    return sorted(entries, key=lambda x: x["holds"] is not False)
