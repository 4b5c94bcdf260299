"""The neural model directory: ``model.json`` (configuration, feature settings, lip names) and
``model.safetensors`` (the state dict, plain tensors); written atomically, checked when read."""

from __future__ import annotations

from pathlib import Path

from torchlip.nn.config import NeuralConfig
from torchlip.nn.model import NeuralLipModel
from torchlip.synthesis import ModelFormatError, meta_field, save_module_files

__all__ = ["save_model_files", "load_model_files", "feature_config_from_dict"]


def feature_config_from_dict(d: dict):
    """:meth:`FeatureConfig.from_dict <torchlip.features.FeatureConfig.from_dict>` (kept for callers of this name)."""
    from torchlip.features.frontend import FeatureConfig

    return FeatureConfig.from_dict(d)


def save_model_files(model_dir: Path, model: NeuralLipModel, meta: dict) -> None:
    """Write ``model.safetensors`` (the state dict) and ``model.json`` (``meta``) into ``model_dir``."""
    save_module_files(model_dir, model, meta, "neural")


def _need(meta: dict, key: str, typ, path: Path):
    return meta_field(meta, key, typ, path, "neural")


def load_model_files(model_dir: Path, meta: dict) -> tuple[NeuralLipModel, object]:
    """Rebuild the :class:`NeuralLipModel` (eval mode) and the feature config of a checked model directory."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    model_dir = Path(model_dir)
    js = model_dir / "model.json"
    cfg = _need(meta, "config", dict, js)
    ncfg_d = _need(cfg, "neural", dict, js)
    feats = _need(meta, "features", dict, js)
    names = _need(meta, "lip_names", list, js)
    _need(meta, "frame_rate", (int, float), js)
    if not names or not all(isinstance(n, str) for n in names):
        raise ModelFormatError(f"{js}: 'lip_names' must be a non-empty list of names")
    try:
        ncfg = NeuralConfig.from_dict(ncfg_d, f"{js}: config.neural")
        fc = feature_config_from_dict(feats)
    except (TypeError, ValueError) as e:
        raise ModelFormatError(f"{js}: {e}") from None
    wpath = model_dir / "model.safetensors"
    if not wpath.is_file():
        raise ModelFormatError(f"{model_dir}: neural model without model.safetensors")
    try:
        state = load_file(str(wpath))
    except (SafetensorError, OSError, ValueError) as e:
        raise ModelFormatError(f"{wpath}: not a readable safetensors file ({e})") from None
    model = NeuralLipModel(len(names), ncfg, fc.windows, fc.speech_dim, fc.lf0_dim)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise ModelFormatError(f"{wpath}: weights do not fit the model in model.json ({e})") from None
    model.eval()
    return model, fc
