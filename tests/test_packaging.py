"""pyproject.toml declares what the package imports: every third-party import in torchlip/, experiments/ and
benchmarks/ names a declared
distribution, and what the README's main commands run (train.py, evaluate.py with its report figures,
synthesis) imports only core dependencies, so that ``pip install -e .`` is enough for them."""

from __future__ import annotations

import ast
import re
import sys
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# import name -> distribution name, where they differ
DISTRIBUTION = {"PIL": "pillow", "imageio_ffmpeg": "imageio-ffmpeg", "vocaltractlab_cython": "vocaltractlab-cython",
                "yaml": "pyyaml", "sklearn": "scikit-learn", "parselmouth": "praat-parselmouth"}
# distributions that come with a declared one (pillow: a dependency of matplotlib)
BUNDLED = {"pillow": "matplotlib"}
# the packages and modules that train.py, evaluate.py and LipSynthesizer run with the default settings
CORE_PATHS = ("torchlip/config.py", "torchlip/synthesis.py", "torchlip/metrics.py", "torchlip/io.py",
              "torchlip/system", "torchlip/hmm", "torchlip/joint", "torchlip/nn", "torchlip/ensemble",
              "torchlip/features", "torchlip/functional", "torchlip/units", "torchlip/corpus/base.py",
              "torchlip/corpus/readers.py", "torchlip/corpus/cache.py", "torchlip/evaluation/cli.py",
              "torchlip/evaluation/report.py", "torchlip/evaluation/figures.py", "torchlip/evaluation/data.py")


def _names(requirements) -> set:
    return {re.split(r"[<>=!~\[; ]", r, maxsplit=1)[0].strip().lower() for r in requirements}


def _declared():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    core = _names(project["dependencies"])
    extras = set().union(*(_names(v) for v in project["optional-dependencies"].values()))
    return core, extras


def _imports(path: Path) -> set:
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
    return {m for m in out if m not in sys.stdlib_module_names and m != "torchlip"}


def _distribution(module: str) -> str:
    return DISTRIBUTION.get(module, module).lower()


def test_every_third_party_import_is_declared():
    core, extras = _declared()
    missing = {}
    paths = [p for folder in ("torchlip", "experiments", "benchmarks") for p in sorted((REPO / folder).rglob("*.py"))]
    scripts = {p.stem for p in paths if p.parent.name in ("experiments", "benchmarks")}  # imported beside each other
    for path in paths:
        for m in _imports(path) - scripts:
            d = _distribution(m)
            if d not in core | extras and BUNDLED.get(d) not in core:
                missing.setdefault(d, []).append(str(path.relative_to(REPO)))
    assert not missing, f"imported but not declared in pyproject.toml: {missing}"


def test_main_commands_need_only_core_dependencies():
    core, _ = _declared()
    files = []
    for p in CORE_PATHS:
        q = REPO / p
        assert q.exists(), p
        files += sorted(q.rglob("*.py")) if q.is_dir() else [q]
    files += [REPO / "train.py", REPO / "evaluate.py"]
    optional = {}
    for path in files:
        for m in _imports(path):
            d = _distribution(m)
            if d not in core and BUNDLED.get(d) not in core:
                optional.setdefault(d, []).append(str(path.relative_to(REPO)))
    # pocketsphinx: only [recognition] engine = "pocketsphinx" / [units] labels = "pocketsphinx" (the english extra)
    optional.pop("pocketsphinx", None)
    assert not optional, f"the main commands import these, which pip install -e . does not install: {optional}"
    assert "matplotlib" in core  # evaluate.py's report always draws its tolerance curve
