"""Scores of a test set from (reference, synthesis) pairs, and the report directory that holds them.

:func:`evaluate_pairs` is pure: a list of :class:`UtterancePair` in, a JSON-able dict out. Definitions
(``R``/``S``/``M``: original, synthesised and matched closings, see :mod:`torchlip.metrics`):

* ``closure_score = 100 * ΣM / ΣR`` (percent), ``closure_recall = ΣM / ΣR``, ``closure_precision = ΣM / ΣS``,
  ``closure_f1 = 2 ΣM / (ΣR + ΣS)`` (fractions): counts summed over utterances at ``±tolerance`` frames,
  then the ratios; ``closure_by_tolerance`` holds the same at ``±0 … ±8`` frames (and ``±tolerance``).
  Each utterance's thresholds come from its own reference opening.
* ``rmse[f] = sqrt(mean_t (r_t - s_t)²)``, ``correlation[f]`` = Pearson r, ``dynamic_range_ratio[f] =
  std(s) / std(r)``: per lip feature ``f``, over all valid reference frames of all utterances pooled;
  ``per_utterance_mean`` holds the means over utterances of the per-utterance values (NaN values skipped).
* ``recognition``: HResults-style ``%Corr = 100 H / N`` and ``%Acc = 100 (H - I) / N`` with counts summed
  over the utterances that have reference units and recognised units (``None`` otherwise, with the reason).

:func:`write_report` writes ``report.json``, ``utterances.csv``, ``report.md`` and the figures into one
directory, atomically (:func:`torchlip.io.atomic_dir`): a failed run leaves no half-written report.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import torch

from torchlip.corpus.labels import Segment
from torchlip.io import atomic_dir
from torchlip.metrics import (ClosureScore, RecognitionScore, closure_events, closure_scores, closure_thresholds,
                              correlation, dynamic_range_ratio, recognition_accuracy, rmse)

__all__ = ["REPORT_FORMAT", "CURVE_TOLERANCES", "EvaluationError", "UtterancePair", "align_pair",
           "evaluate_pairs", "write_report", "report_markdown", "read_report", "to_json"]

REPORT_FORMAT = "torchlip.evaluation-report"
CURVE_TOLERANCES = tuple(range(0, 9))
OPENING = "opening"


class EvaluationError(ValueError):
    """Inputs an evaluation cannot use (named in the message)."""


@dataclass
class UtterancePair:
    """One test utterance: ``reference (T, D)`` and ``synthesised (T, D)`` static lip features (columns
    ``names``, one of them ``"opening"``) on one frame grid at ``frame_rate`` frames/s; ``valid (T,)``: the
    reference's valid frames (``None``: all); ``reference_units``/``recognized_units``: timed unit
    sequences for %Corr/%Acc and the figures (``None``: not available)."""

    id: str
    reference: torch.Tensor
    synthesised: torch.Tensor
    names: tuple
    frame_rate: float
    valid: Optional[torch.Tensor] = None
    reference_units: Optional[list] = None
    recognized_units: Optional[list] = None

    def __post_init__(self):
        self.reference = torch.as_tensor(self.reference, dtype=torch.float64)
        self.synthesised = torch.as_tensor(self.synthesised, dtype=torch.float64)
        self.names = tuple(self.names)
        if self.reference.dim() != 2 or self.reference.shape != self.synthesised.shape:
            raise EvaluationError(f"{self.id}: reference {tuple(self.reference.shape)} and synthesis "
                                  f"{tuple(self.synthesised.shape)} must both be (T, D) of one shape")
        if self.reference.shape[1] != len(self.names):
            raise EvaluationError(f"{self.id}: {self.reference.shape[1]} lip features but names {self.names}")
        if OPENING not in self.names:
            raise EvaluationError(f"{self.id}: no 'opening' lip feature (features {self.names}); closures need it")
        if self.valid is None:
            self.valid = torch.ones(self.reference.shape[0], dtype=torch.bool)
        self.valid = torch.as_tensor(self.valid, dtype=torch.bool)
        if self.valid.shape != (self.reference.shape[0],):
            raise EvaluationError(f"{self.id}: valid mask {tuple(self.valid.shape)} for {self.reference.shape[0]} frames")

    @property
    def n_frames(self) -> int:
        return int(self.reference.shape[0])

    def opening(self):
        k = self.names.index(OPENING)
        return self.reference[:, k], self.synthesised[:, k]


def align_pair(uid: str, reference: torch.Tensor, reference_names: Sequence[str], synthesised: torch.Tensor,
               synthesised_names: Sequence[str], frame_rate: float, valid: Optional[torch.Tensor] = None,
               reference_units=None, recognized_units=None) -> UtterancePair:
    """Put a synthesis on its reference: the reference's columns named like the synthesis's, and both cut
    to the shorter length when they differ by one frame (more raises :class:`EvaluationError`)."""
    reference_names, synthesised_names = tuple(reference_names), tuple(synthesised_names)
    missing = [n for n in synthesised_names if n not in reference_names]
    if missing:
        raise EvaluationError(f"{uid}: the model's lip features {list(missing)} are not in the reference "
                              f"({list(reference_names)})")
    ref = torch.as_tensor(reference)[:, [reference_names.index(n) for n in synthesised_names]]
    syn = torch.as_tensor(synthesised)
    T_r, T_s = ref.shape[0], syn.shape[0]
    if abs(T_r - T_s) > 1:
        raise EvaluationError(f"{uid}: the synthesis has {T_s} frames, the reference {T_r}: more than one frame "
                              "apart, so they are not on one frame grid")
    T = min(T_r, T_s)
    v = None if valid is None else torch.as_tensor(valid, dtype=torch.bool)[:T]
    return UtterancePair(uid, ref[:T], syn[:T], synthesised_names, frame_rate, v, reference_units, recognized_units)


def _num(x) -> Optional[float]:
    x = float(x)
    return None if math.isnan(x) or math.isinf(x) else x


def to_json(obj):
    """JSON-able copy with NaN/inf as ``None`` (strict JSON has no NaN)."""
    if isinstance(obj, dict):
        return {str(k): to_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_json(v) for v in obj]
    if isinstance(obj, float):
        return _num(obj)
    if isinstance(obj, torch.Tensor):
        return to_json(obj.tolist())
    return obj


def _closure_dict(s: ClosureScore) -> dict:
    return {"tolerance": s.tolerance, "score": s.score, "precision": s.precision, "recall": s.recall, "f1": s.f1,
            "reference_closings": s.reference_events, "synthesised_closings": s.synthesised_events,
            "matched": s.matched}


def _labels(units) -> Optional[list]:
    if units is None:
        return None
    return [u.label if isinstance(u, Segment) else str(u) for u in units]


def _nanmean(values) -> float:
    v = [x for x in values if not math.isnan(x)]
    return sum(v) / len(v) if v else float("nan")


def evaluate_pairs(pairs: Sequence[UtterancePair], tolerance: int = 2, min_frames: int = 2,
                   close_fraction: float = 0.15, open_fraction: float = 0.3, thresholds: str = "utterance") -> dict:
    """The report of a test set (see the module docstring): ``{"summary": {...}, "utterances": [rows],
    "details": [per-utterance events and thresholds, for the figures]}``."""
    pairs = list(pairs)
    if not pairs:
        raise EvaluationError("no utterances to evaluate")
    if int(tolerance) != tolerance or tolerance < 0:
        raise EvaluationError(f"--tolerance must be a whole number of frames >= 0, got {tolerance}")
    tolerance = int(tolerance)
    names = pairs[0].names
    for p in pairs:
        if p.names != names:
            raise EvaluationError(f"{p.id}: lip features {p.names} differ from {pairs[0].id}'s {names}")
    tols = sorted(set(CURVE_TOLERANCES) | {tolerance})
    pooled = {t: ClosureScore(0, 0, 0, t) for t in tols}
    rows, details = [], []
    refs, syns = [], []
    per_utt = {"rmse": [], "correlation": [], "dynamic_range_ratio": []}
    rec_total, rec_utts, rec_reason = RecognitionScore(0, 0, 0, 0), 0, None
    if thresholds not in ("utterance", "set"):
        raise EvaluationError(f"thresholds: expected 'utterance' or 'set', got {thresholds!r}")
    shared = None
    if thresholds == "set":  # one pair of thresholds from every valid reference frame of the set
        openings = [p.opening()[0] for p in pairs]
        masks = [p.valid if p.valid is not None else torch.ones(len(o), dtype=torch.bool) for p, o in zip(pairs, openings)]
        shared = closure_thresholds(torch.cat(openings), close_fraction, open_fraction, torch.cat(masks))
    for p in pairs:
        r_open, s_open = p.opening()
        try:
            th = shared or closure_thresholds(r_open, close_fraction, open_fraction, p.valid)
        except ValueError as e:
            raise EvaluationError(f"{p.id}: {e}") from None
        scores = closure_scores(r_open, s_open, tols, min_frames, close_fraction, open_fraction, p.valid, th)
        for t in tols:
            pooled[t] = pooled[t] + scores[t]
        ok = p.valid
        if int(ok.sum()) < 2:
            raise EvaluationError(f"{p.id}: fewer than two valid reference frames")
        r, s = p.reference[ok], p.synthesised[ok]
        refs.append(r)
        syns.append(s)
        u_rmse, u_r, u_drr = rmse(r, s), correlation(r, s), dynamic_range_ratio(r, s)
        per_utt["rmse"].append(u_rmse)
        per_utt["correlation"].append(u_r)
        per_utt["dynamic_range_ratio"].append(u_drr)
        sc = scores[tolerance]
        row = {"utterance": p.id, "frames": p.n_frames, "valid_frames": int(ok.sum()),
               "reference_closings": sc.reference_events, "synthesised_closings": sc.synthesised_events,
               "matched": sc.matched, "closure_score": sc.score, "closure_precision": sc.precision,
               "closure_recall": sc.recall, "closure_f1": sc.f1}
        for k, n in enumerate(p.names):
            row[f"rmse_{n}"] = float(u_rmse[k])
            row[f"correlation_{n}"] = float(u_r[k])
            row[f"dynamic_range_ratio_{n}"] = float(u_drr[k])
        ref_l, rec_l = _labels(p.reference_units), _labels(p.recognized_units)
        if ref_l is not None and rec_l is not None:
            rs = recognition_accuracy(ref_l, rec_l)
            rec_total, rec_utts = rec_total + rs, rec_utts + 1
            row.update(units_corr=rs.correct, units_acc=rs.accuracy)
        else:
            rec_reason = ("the reference has no unit labels" if ref_l is None else "the model returns no units")
            row.update(units_corr=float("nan"), units_acc=float("nan"))
        rows.append(row)
        details.append({"id": p.id, "thresholds": th,
                        "reference_events": closure_events(r_open, th, min_frames),
                        "synthesised_events": closure_events(s_open, th, min_frames)})
    R, S = torch.cat(refs), torch.cat(syns)
    main = pooled[tolerance]

    def named(t):
        return {n: float(t[k]) for k, n in enumerate(names)}

    def mean_named(ts):
        return {n: _nanmean([float(t[k]) for t in ts]) for k, n in enumerate(names)}

    recognition = None
    if rec_utts:
        recognition = {"correct": rec_total.correct, "accuracy": rec_total.accuracy, "hits": rec_total.hits,
                       "deletions": rec_total.deletions, "substitutions": rec_total.substitutions,
                       "insertions": rec_total.insertions, "n": rec_total.n, "n_utterances": rec_utts}
    summary = {
        "n_utterances": len(pairs),
        "n_frames": int(sum(p.n_frames for p in pairs)),
        "n_valid_frames": int(R.shape[0]),
        "frame_rate": float(pairs[0].frame_rate),
        "lip_names": list(names),
        "tolerance": tolerance,
        "closure_thresholds": thresholds,
        "closure_score": main.score,
        "closure_precision": main.precision,
        "closure_recall": main.recall,
        "closure_f1": main.f1,
        "closure_counts": {"reference_closings": main.reference_events,
                           "synthesised_closings": main.synthesised_events, "matched": main.matched},
        "closure_by_tolerance": {str(t): _closure_dict(pooled[t]) for t in tols},
        "closure_detector": {"thresholds_from": "reference", "low_percentile": 5, "high_percentile": 95,
                             "close_fraction": close_fraction, "open_fraction": open_fraction,
                             "min_frames": min_frames},
        "rmse": named(rmse(R, S)),
        "correlation": named(correlation(R, S)),
        "dynamic_range_ratio": named(dynamic_range_ratio(R, S)),
        "per_utterance_mean": {k: mean_named(v) for k, v in per_utt.items()},
        "recognition": recognition,
    }
    if recognition is None:
        summary["recognition_unavailable"] = rec_reason
    return {"summary": summary, "utterances": rows, "details": details}


def _fmt(x, digits=3) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    if isinstance(x, float):
        return f"{x:.{digits}f}"
    return str(x)


def report_markdown(report: dict, figures: Sequence[str] = ()) -> str:
    """``report.md``: the tables of a ``report.json`` dict (and links to its figures)."""
    m = report.get("model") or {}
    tol = report["tolerance"]
    lines = [f"# Evaluation: {m.get('name', 'model')}", ""]
    lines += ["| | |", "|---|---|"]
    for k, v in (("model", m.get("dir")), ("kind", m.get("kind")), ("units", m.get("inventory")),
                 ("test data", report.get("data")), ("utterances", report["n_utterances"]),
                 ("frames", f"{report['n_valid_frames']} valid of {report['n_frames']} at {report['frame_rate']:g} fps")):
        if v is not None:
            lines.append(f"| {k} | {v} |")
    c = report["closure_counts"]
    lines += ["", f"## Lip closures (±{tol} frames)", "",
              "Score = 100 × matched / original closings (the seed's score); precision = matched / synthesised "
              "closings; F1 = 2 matched / (original + synthesised). Counts pooled over utterances; thresholds "
              + ("from all reference frames of the set" if report.get("closure_thresholds") == "set"
                 else "from each reference opening") + " (P5 + 15 % / 30 % of P5–P95).", "",
              "| score (%) | precision | recall | F1 | original | synthesised | matched |",
              "|---:|---:|---:|---:|---:|---:|---:|",
              f"| {_fmt(report['closure_score'], 1)} | {_fmt(report['closure_precision'])} | "
              f"{_fmt(report['closure_recall'])} | {_fmt(report['closure_f1'])} | {c['reference_closings']} | "
              f"{c['synthesised_closings']} | {c['matched']} |", "",
              "## Closure score against tolerance", "",
              "| tolerance (frames) | score (%) | precision | F1 | matched |", "|---:|---:|---:|---:|---:|"]
    for t, s in sorted(report["closure_by_tolerance"].items(), key=lambda kv: int(kv[0])):
        lines.append(f"| ±{t} | {_fmt(s['score'], 1)} | {_fmt(s['precision'])} | {_fmt(s['f1'])} | {s['matched']} |")
    lines += ["", "## Trajectories", "",
              "Pooled over all valid frames; in brackets the mean of the per-utterance values. "
              "Dynamic range ratio = std(synthesis) / std(original).", "",
              "| feature | RMSE | r | dynamic range ratio |", "|---|---:|---:|---:|"]
    pu = report["per_utterance_mean"]
    for n in report["lip_names"]:
        lines.append(f"| {n} | {_fmt(report['rmse'][n])} ({_fmt(pu['rmse'][n])}) | "
                     f"{_fmt(report['correlation'][n])} ({_fmt(pu['correlation'][n])}) | "
                     f"{_fmt(report['dynamic_range_ratio'][n])} ({_fmt(pu['dynamic_range_ratio'][n])}) |")
    lines += ["", "## Unit recognition", ""]
    rec = report.get("recognition")
    if rec:
        lines += ["| %Corr | %Acc | H | D | S | I | N |", "|---:|---:|---:|---:|---:|---:|---:|",
                  f"| {_fmt(rec['correct'], 2)} | {_fmt(rec['accuracy'], 2)} | {rec['hits']} | {rec['deletions']} | "
                  f"{rec['substitutions']} | {rec['insertions']} | {rec['n']} |"]
    else:
        lines.append(f"Not available: {report.get('recognition_unavailable') or 'no units'}.")
    tr = report.get("training_utterances")
    if tr:
        lines += ["", "## Training utterances (scored apart)", "",
                  f"{tr['n_utterances']} utterances the model was trained on; not part of the scores above.", "",
                  "| score (%) | precision | recall | F1 | " + " | ".join(f"r {n}" for n in tr["lip_names"]) + " |",
                  "|---:|---:|---:|---:|" + "---:|" * len(tr["lip_names"]),
                  f"| {_fmt(tr['closure_score'], 1)} | {_fmt(tr['closure_precision'])} | {_fmt(tr['closure_recall'])} | "
                  f"{_fmt(tr['closure_f1'])} | " + " | ".join(_fmt(tr["correlation"][n]) for n in tr["lip_names"]) + " |"]
    scr = report.get("screening")
    if scr and (scr.get("excluded") or scr.get("masked") or scr.get("warnings")):
        lines += ["", "## Data screening", "",
                  f"{scr.get('used', '?')} of {scr.get('utterances', '?')} utterances scored.", "",
                  "| utterance | decision | reason |", "|---|---|---|"]
        for key, word in (("excluded", "not scored"), ("masked", "scored, motion masked"),
                          ("warnings", "scored, warning")):
            for f in scr.get(key, []):
                reason = str(f["reason"]).replace("|", "\\|").replace("\n", " ")
                lines.append(f"| {f['id']} | {word} | {reason} |")
    if figures:
        lines += ["", "## Figures", ""]
        lines += [f"![{Path(f).stem}]({f})" for f in figures]
    return "\n".join(lines) + "\n"


def _csv(rows: list) -> str:
    buf = io.StringIO()
    cols = list(rows[0])
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow(["" if (isinstance(r[c], float) and math.isnan(r[c])) else
                    (f"{r[c]:.6g}" if isinstance(r[c], float) else r[c]) for c in cols])
    return buf.getvalue()


def write_report(out_dir, evaluation: dict, pairs: Sequence[UtterancePair], model: Optional[dict] = None,
                 data: Optional[str] = None, n_figures: int = 3, screening: Optional[dict] = None,
                 training: Optional[dict] = None) -> Path:
    """Write the report directory ``out_dir`` (replacing an old one only when everything is written):
    ``report.json`` (the summary, ``model``, ``figures`` and ``screening``: what could not be scored, what was
    masked or warned about, :meth:`torchlip.corpus.ScreenReport.to_dict`), ``utterances.csv``, ``report.md``,
    ``closure_vs_tolerance.png`` and ``utterance_<id>.png`` for the first ``n_figures`` utterances."""
    from torchlip.evaluation.figures import plot_tolerance_curve, plot_utterance

    out_dir = Path(out_dir)
    report = {"format": REPORT_FORMAT, "version": 1, "model": model or {}, "data": data, **evaluation["summary"]}
    if screening is not None:
        report["screening"] = screening
    if training is not None:  # utterances the model was trained on, scored apart (never pooled with the test)
        report["training_utterances"] = training
    with atomic_dir(out_dir) as tmp:
        figures = ["closure_vs_tolerance.png"]
        plot_tolerance_curve(tmp / figures[0], report["closure_by_tolerance"], report["tolerance"],
                             title=(model or {}).get("name"))
        for p, d in list(zip(pairs, evaluation["details"]))[: max(0, n_figures)]:
            name = f"utterance_{_safe(p.id)}.png"
            plot_utterance(tmp / name, p, d, report["tolerance"])
            figures.append(name)
        report["figures"] = figures
        (tmp / "report.json").write_text(json.dumps(to_json(report), indent=1, allow_nan=False) + "\n")
        (tmp / "utterances.csv").write_text(_csv(evaluation["utterances"]))
        (tmp / "report.md").write_text(report_markdown(report, figures))
    return out_dir


def _safe(uid: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in uid)


def read_report(path) -> dict:
    """``report.json`` of a report directory (or the file itself), checked."""
    path = Path(path)
    f = path / "report.json" if path.is_dir() else path
    if not f.is_file():
        raise EvaluationError(f"{path}: no report.json (not an evaluation report directory)")
    try:
        report = json.loads(f.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise EvaluationError(f"{f}: not valid JSON ({e})") from None
    if not isinstance(report, dict) or report.get("format") != REPORT_FORMAT:
        raise EvaluationError(f"{f}: not a torchlip evaluation report")
    return report
