"""The model folder, the one way a trained model is stored::

    MODEL_DIR/model.json          {"format": "torchlip.model", "version": 1, "kind": <a registered kind>,
                                   "config": {...}, "features": {...}, "lip_names": [...], "frame_rate": ..., ...}
    MODEL_DIR/*.safetensors       plain tensors (never pickles)

:func:`model_meta` assembles the ``model.json`` fields every kind records (the kind's own go in ``extra``);
:func:`save_module_files` writes a single-module folder atomically; :func:`read_model_json` checks a folder
before any loader reads it. The kinds' readers and writers are their synthesizers' ``_load`` and ``save``
(:mod:`torchlip.synthesis`, :mod:`torchlip.kinds`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Optional, Sequence, Union

from torchlip.kinds import kind_names

__all__ = ["MODEL_FORMAT", "MODEL_VERSION", "ModelFormatError", "read_model_json", "meta_field", "model_meta",
           "save_module_files", "write_model_json"]

MODEL_FORMAT = "torchlip.model"
MODEL_VERSION = 1


class ModelFormatError(ValueError):
    """A model directory that torchlip did not write (or a newer, unknown version)."""


def meta_field(meta: dict, key: str, typ, path, kind: str):
    """``meta[key]``, or :class:`ModelFormatError` naming ``path`` when it is missing or not of ``typ``."""
    if key not in meta:
        raise ModelFormatError(f"{path}: {kind} model without {key!r}")
    if not isinstance(meta[key], typ):
        raise ModelFormatError(f"{path}: {key!r} has the wrong type ({type(meta[key]).__name__})")
    return meta[key]


def read_model_json(model_dir: Union[str, os.PathLike]) -> dict:
    """``model.json`` of a model directory, checked: a torchlip model of a version and kind this code reads."""
    model_dir = Path(model_dir)
    path = model_dir / "model.json"
    if not model_dir.is_dir():
        raise FileNotFoundError(f"{model_dir}: no such model directory")
    if not path.is_file():
        raise ModelFormatError(f"{model_dir}: not a torchlip model directory (no model.json)")
    try:
        meta = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ModelFormatError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != MODEL_FORMAT:
        raise ModelFormatError(f"{path}: not a torchlip model (format is {meta.get('format') if isinstance(meta, dict) else None!r})")
    if meta.get("version") != MODEL_VERSION:
        raise ModelFormatError(f"{path}: model version {meta.get('version')!r}; this torchlip reads version {MODEL_VERSION}")
    if meta.get("kind") not in kind_names():
        raise ModelFormatError(f"{path}: unknown model kind {meta.get('kind')!r}; known kinds {sorted(kind_names())}")
    return meta


def model_meta(kind: str, cfg, *, features: dict, lip_names: Sequence[str], frame_rate: float,
               corpus: Optional[dict] = None, screening: Optional[dict] = None, training: Optional[dict] = None,
               metrics: Optional[dict] = None, lip_calibration: Optional[dict] = None, **extra: Any) -> dict:
    """The ``model.json`` of a model of ``kind`` trained with ``cfg`` (a :class:`torchlip.config.Config`).

    ``features``: the front end's settings (``json.loads(FeatureConfig.to_json())``); ``corpus``: the corpus and its
    split (:meth:`torchlip.corpus.Splits.record`); ``screening``: the screening reports; ``training``: the kind's
    training record; ``metrics``: ``{"test": summary}``; ``lip_calibration``: the speaker's closed / rest / open
    values; ``extra``: the kind's own fields (``input_dim``, ``members``, ...)."""
    from torchlip import __version__

    meta = {"format": MODEL_FORMAT, "version": MODEL_VERSION, "kind": kind, "torchlip_version": __version__,
            "config": cfg.to_dict(), "features": features, "lip_names": list(lip_names),
            "frame_rate": frame_rate}
    for key, value in (("corpus", corpus), ("screening", screening), ("training", training), ("metrics", metrics),
                       ("lip_calibration", lip_calibration)):
        if value is not None:
            meta[key] = value
    meta.update(extra)
    return meta


def write_model_json(model_dir: Union[str, os.PathLike], meta: dict) -> None:
    """Write ``model.json`` atomically (sorted keys, one trailing newline)."""
    from torchlip.io import atomic_write_text

    atomic_write_text(Path(model_dir) / "model.json", json.dumps(meta, indent=2, sort_keys=True) + "\n")


def save_module_files(model_dir: Union[str, os.PathLike], module, meta: dict, kind: str) -> None:
    """Write a single-module model directory atomically: ``model.safetensors`` (``module``'s state dict, plain
    tensors) and ``model.json`` (``meta``)."""
    from safetensors.torch import save_file

    from torchlip.io import atomic_path

    model_dir = Path(model_dir)
    model_dir.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().contiguous().clone() for k, v in module.state_dict().items()}
    with atomic_path(model_dir / "model.safetensors") as tmp:
        save_file(tensors, str(tmp), metadata={"format": MODEL_FORMAT, "kind": kind})
    write_model_json(model_dir, meta)
