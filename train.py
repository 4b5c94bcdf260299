"""Train the multi-stream lip-motion HMM system (see README)."""

import sys


def main() -> int:
    print(
        "train.py: HMM system training is not yet available in this version of torchlip.\n"
        "The MLPG layer and the HMM engine are; see `python -m torchlip.demo` for trajectory generation\n"
        "on a generated example.",
        file=sys.stderr,
    )
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
