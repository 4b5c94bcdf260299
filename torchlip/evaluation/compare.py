"""Side-by-side table of several evaluation reports (one column per report, one row per measure)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

from torchlip.evaluation.report import EvaluationError, read_report

__all__ = ["compare_reports", "comparison_rows"]


def _fmt(v, digits):
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    if isinstance(v, (int,)) and not isinstance(v, bool):
        return str(v)
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def comparison_rows(reports: Sequence[dict]) -> list:
    """``[(measure, [value per report])]`` for the measures every report type has; lip features are the
    union over the reports (``None`` where a report lacks one)."""
    rows = [
        ("kind", [r.get("model", {}).get("kind") for r in reports], 0),
        ("units", [r.get("model", {}).get("inventory") for r in reports], 0),
        ("utterances", [r.get("n_utterances") for r in reports], 0),
        ("tolerance (± frames)", [r.get("tolerance") for r in reports], 0),
        ("closure score (%)", [r.get("closure_score") for r in reports], 1),
        ("closure precision", [r.get("closure_precision") for r in reports], 3),
        ("closure recall", [r.get("closure_recall") for r in reports], 3),
        ("closure F1", [r.get("closure_f1") for r in reports], 3),
    ]
    tols = sorted({int(t) for r in reports for t in (r.get("closure_by_tolerance") or {})} & {1, 2, 4, 8})
    for t in tols:
        rows.append((f"score at ±{t} (%)", [((r.get("closure_by_tolerance") or {}).get(str(t)) or {}).get("score")
                                            for r in reports], 1))
    rows.append(("%Corr", [(r.get("recognition") or {}).get("correct") for r in reports], 2))
    rows.append(("%Acc", [(r.get("recognition") or {}).get("accuracy") for r in reports], 2))
    names = []
    for r in reports:
        names += [n for n in r.get("lip_names", []) if n not in names]
    for key, label in (("rmse", "RMSE"), ("correlation", "r"), ("dynamic_range_ratio", "dynamic range ratio")):
        for n in names:
            rows.append((f"{label} {n}", [(r.get(key) or {}).get(n) for r in reports], 3))
    return [(m, vals, d) for m, vals, d in rows]


def compare_reports(dirs: Sequence[str]) -> str:
    """Markdown table comparing the reports in ``dirs`` (report directories or ``report.json`` files)."""
    if not dirs:
        raise EvaluationError("--compare needs at least one report directory")
    reports = [read_report(d) for d in dirs]
    heads = []
    for d, r in zip(dirs, reports):
        name = (r.get("model") or {}).get("name") or Path(d).resolve().name
        heads.append(name.replace("|", "/"))
    # identical names (two evaluations of one model) are told apart by their folder
    heads = [f"{h} ({dirs[i]})" if heads.count(h) > 1 else h for i, h in enumerate(heads)]
    lines = ["| measure | " + " | ".join(heads) + " |", "|---|" + "---:|" * len(heads)]
    for measure, vals, digits in comparison_rows(reports):
        lines.append(f"| {measure} | " + " | ".join(_fmt(v, digits) for v in vals) + " |")
    return "\n".join(lines) + "\n"
