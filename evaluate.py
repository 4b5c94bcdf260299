"""Evaluate a trained torchlip model: lip-closure scores, RMSE, correlation (see README)."""

import sys


def main() -> int:
    print("evaluate.py: evaluation is not yet available in this version of torchlip.", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
