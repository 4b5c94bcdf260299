"""Evaluation of trained models: lip-closure scores, trajectory errors and unit recognition on a test set
(:mod:`.report`, :mod:`.data`, :mod:`.figures`), side-by-side comparison of reports (:mod:`.compare`),
and the perceptual A/B test kit and its analysis (:mod:`.abkit`). ``python evaluate.py`` drives them
(:mod:`.cli`)."""

from torchlip.evaluation.report import (CURVE_TOLERANCES, REPORT_FORMAT, EvaluationError, UtterancePair, align_pair,
                                        evaluate_pairs, read_report, report_markdown, write_report)
from torchlip.evaluation.compare import compare_reports
from torchlip.evaluation.abkit import ab_results, choose_inputs, kit_page, results_markdown, trial_list

__all__ = [
    "CURVE_TOLERANCES", "REPORT_FORMAT", "EvaluationError", "UtterancePair", "align_pair", "evaluate_pairs",
    "read_report", "report_markdown", "write_report", "compare_reports", "ab_results", "choose_inputs", "kit_page",
    "results_markdown", "trial_list",
]
