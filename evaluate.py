"""Evaluate trained torchlip models: lip-closure scores, RMSE, correlation, unit recognition; compare
reports; build and analyse the perceptual A/B test (see ``python evaluate.py --help``)."""

from torchlip.evaluation.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
