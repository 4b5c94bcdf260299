"""``python evaluate.py``: evaluate a model, compare reports, build and analyse the perceptual A/B test.

    python evaluate.py --model MODEL_DIR [--data DIR] [--out REPORT_DIR] [--tolerance 2] [--figures 3]
    python evaluate.py --compare REPORT_DIR... [--out FILE.md]
    python evaluate.py --ab-kit OUT_DIR --models A B [--original] [--inputs 6] [--seed 0] [--fps 25] [--size 320x280]
    python evaluate.py --ab-results answers.json... [--kit OUT_DIR] [--out results.json] [--plot results.png]

``--model`` writes REPORT_DIR (default ``out/reports/<model dir name>``) as one directory: report.json,
utterances.csv, report.md and PNG figures. Errors print ``evaluate.py: message`` and exit with status 2; an
output that cannot be written (``FOLDER: cannot write (reason)``) is found before the work where it can be,
and leaves nothing half-written.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from torchlip.evaluation.report import EvaluationError
from torchlip.io import OutputError, check_writable, writing

PROG = "evaluate.py"


def _size(text: str):
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 320x280, got {text!r}") from None
    return w, h


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--model", help="trained model directory to evaluate on its test split")
    mode.add_argument("--compare", nargs="+", metavar="REPORT_DIR", help="report directories to put side by side")
    mode.add_argument("--ab-kit", metavar="OUT_DIR", help="write a perceptual A/B test kit into OUT_DIR")
    mode.add_argument("--ab-results", nargs="+", metavar="ANSWERS", help="answers.json file(s) from the test page")
    p.add_argument("--data", help="evaluate the utterances of this corpus folder instead (those the model was trained "
                                  "on are left out, see --include-training)")
    p.add_argument("--include-training", action="store_true",
                   help="with --data: also score the utterances the model was trained on, reported apart")
    p.add_argument("--out", help="report directory (--model), markdown file (--compare), results JSON (--ab-results)")
    p.add_argument("--tolerance", type=int, default=2, help="closure matching tolerance in frames (default %(default)s)")
    p.add_argument("--thresholds", choices=("utterance", "set"), default="utterance",
                   help="closure thresholds from each reference utterance (default) or from all reference frames "
                        "of the evaluated set (one speaker)")
    p.add_argument("--figures", type=int, default=3, help="utterance figures in the report (default %(default)s)")
    p.add_argument("--cache", help="feature cache folder (default: the model's features.cache)")
    p.add_argument("--models", nargs="+", help="model directories of the A/B conditions")
    p.add_argument("--original", action="store_true", help="add the recorded motion as a condition")
    p.add_argument("--inputs", type=int, default=6, help="test utterances in the kit (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the input choice and trial order (default %(default)s)")
    p.add_argument("--fps", type=float, default=25.0, help="video frame rate (default %(default)s)")
    p.add_argument("--size", type=_size, default=(320, 280), help="video WIDTHxHEIGHT, multiples of 8 (default 320x280)")
    p.add_argument("--plot", help="--ab-results: PNG of the positive scores with their intervals (the seed's Fig. 6)")
    p.add_argument("--kit", help="the kit directory (names the conditions, checks the answers belong to it)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def run_model(args) -> int:
    from torchlip.evaluation.data import load_synthesizer, model_info, split_seen, synthesize_pairs, test_corpus
    from torchlip.evaluation.report import evaluate_pairs, write_report

    if args.tolerance < 0:
        raise EvaluationError(f"--tolerance must be >= 0, got {args.tolerance}")
    model_dir = Path(args.model)
    out = Path(args.out) if args.out else Path("out/reports") / model_dir.resolve().name
    check_writable(out, folder=True)  # before the evaluation, not after it
    synth, meta = load_synthesizer(model_dir)
    info = model_info(model_dir)
    from torchlip.corpus import ScreenReport

    corpus = test_corpus(meta, args.data, model_dir)
    seen = None
    if args.data is not None:
        corpus, seen = split_seen(meta, corpus)
        if len(seen):
            n = len(corpus) + len(seen)
            print(f"{PROG}: NOTE: {len(seen)} of the {n} utterances in {args.data} were used to train {model_dir}; "
                  + ("they are scored apart from the other " if args.include_training else "scoring only the other ")
                  + f"{len(corpus)}" + ("" if args.include_training else " (--include-training scores them apart)"),
                  file=sys.stderr)
        if not len(corpus):
            raise EvaluationError(f"{args.data}: every utterance was used to train {model_dir}; nothing is held out "
                                  "(--include-training scores them anyway, as training data)")
    screening = ScreenReport("test")
    pairs = list(synthesize_pairs(synth, meta, corpus, args.cache, progress=not args.no_progress, report=screening))
    if screening.findings:
        print(f"{PROG}: {screening.summary()}", file=sys.stderr)
    if not pairs:
        raise EvaluationError(f"{corpus.root}: none of the {len(corpus)} utterances can be scored:\n"
                              + "\n".join(f"  {f.id}: {f.reason}" for f in screening.of("exclude")))
    evaluation = evaluate_pairs(pairs, args.tolerance, thresholds=args.thresholds)
    training = None
    if seen is not None and len(seen) and args.include_training:
        train_pairs = list(synthesize_pairs(synth, meta, seen, args.cache, progress=not args.no_progress,
                                            report=ScreenReport("train")))
        if train_pairs:
            training = evaluate_pairs(train_pairs, args.tolerance, thresholds=args.thresholds)["summary"]
    if args.data:
        data = f"{args.data} ({len(corpus)} utterances not used in training"
        data += f"; {len(seen)} training utterances left out)" if seen is not None and len(seen) and training is None \
            else ")"
    else:
        data = f"{corpus.root} ({len(corpus)} test utterances)"
    with writing(out, folder=True):
        write_report(out, evaluation, pairs, info, data, args.figures, screening=screening.to_dict(),
                     training=training)
    s = evaluation["summary"]
    score = "–" if s["closure_score"] != s["closure_score"] else f"{s['closure_score']:.1f} %"
    print(f"wrote {out}: {s['n_utterances']} utterances, closure score {score} at ±{s['tolerance']} frames")
    return 0


def run_compare(args) -> int:
    from torchlip.evaluation.compare import compare_reports
    from torchlip.io import atomic_write_text

    if args.out:
        check_writable(args.out)
    table = compare_reports(args.compare)
    sys.stdout.write(table)
    if args.out:
        with writing(args.out):
            atomic_write_text(args.out, table)
    return 0


def run_ab_kit(args) -> int:
    from torchlip.evaluation.abkit import build_kit

    if not args.models:
        raise EvaluationError("--ab-kit needs --models MODEL_DIR... (one condition per model)")
    if len(args.models) + args.original < 2:
        raise EvaluationError("an A/B test needs two conditions: two --models, or one with --original")
    with writing(args.ab_kit, folder=True):  # checked before the rendering
        kit = build_kit(args.ab_kit, args.models, args.original, args.inputs, args.seed, args.data, args.fps,
                        args.size, progress=not args.no_progress)
    print(f"wrote {args.ab_kit}: {len(kit['conditions'])} conditions, {len(kit['inputs'])} inputs, "
          f"{len(kit['trials'])} trials; participants get index.html and videos/ (kit.json and trials.csv "
          "name the conditions)")
    return 0


def run_ab_results(args) -> int:
    from torchlip.evaluation.abkit import ab_results, plot_results, read_answers, read_kit, results_markdown
    from torchlip.evaluation.report import to_json
    from torchlip.io import atomic_write_text

    for path in (args.out, args.plot):
        if path:
            check_writable(path)
    kit = read_kit(args.kit) if args.kit else None
    res = ab_results([read_answers(a) for a in args.ab_results], kit)
    sys.stdout.write(results_markdown(res))
    if args.out:
        with writing(args.out):
            atomic_write_text(args.out, json.dumps(to_json(res), indent=1, allow_nan=False) + "\n")
    if args.plot:
        with writing(args.plot):
            plot_results(args.plot, res)
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.model:
            return run_model(args)
        if args.compare:
            return run_compare(args)
        if args.ab_kit:
            return run_ab_kit(args)
        return run_ab_results(args)
    except (EvaluationError, OutputError) as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        return 2
