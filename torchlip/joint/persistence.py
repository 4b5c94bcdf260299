"""The joint model directory: ``model.json`` (configuration, feature settings, lip names, training record) and
``model.safetensors`` (the :class:`~torchlip.joint.model.JointDensityModel` buffers, float64 tensors); written
atomically, checked when read, never unpickled — the neural kind's format (:mod:`torchlip.nn.persistence`)."""

from __future__ import annotations

from pathlib import Path

from torchlip.joint.config import JointConfig
from torchlip.joint.model import JointDensityModel
from torchlip.synthesis import ModelFormatError, meta_field, save_module_files

__all__ = ["save_model_files", "load_model_files"]


def save_model_files(model_dir: Path, model: JointDensityModel, meta: dict) -> None:
    """Write ``model.safetensors`` (the state dict) and ``model.json`` (``meta``) into ``model_dir``."""
    save_module_files(model_dir, model, meta, "joint")


def _need(meta: dict, key: str, typ, path: Path):
    return meta_field(meta, key, typ, path, "joint")


def load_model_files(model_dir: Path, meta: dict) -> tuple[JointDensityModel, object]:
    """Rebuild the :class:`JointDensityModel` (eval mode, conditionals computed) and the feature config of a
    checked model directory."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from torchlip.features.frontend import FeatureConfig

    model_dir = Path(model_dir)
    js = model_dir / "model.json"
    cfg = _need(meta, "config", dict, js)
    jcfg_d = _need(cfg, "joint", dict, js)
    feats = _need(meta, "features", dict, js)
    names = _need(meta, "lip_names", list, js)
    n_inputs = _need(meta, "input_dim", int, js)
    _need(meta, "frame_rate", (int, float), js)
    if not names or not all(isinstance(n, str) for n in names):
        raise ModelFormatError(f"{js}: 'lip_names' must be a non-empty list of names")
    try:
        jcfg = JointConfig.from_dict(jcfg_d, f"{js}: config.joint")
        fc = FeatureConfig.from_dict(feats)
    except (TypeError, ValueError) as e:
        raise ModelFormatError(f"{js}: {e}") from None
    wpath = model_dir / "model.safetensors"
    if not wpath.is_file():
        raise ModelFormatError(f"{model_dir}: joint model without model.safetensors")
    try:
        state = load_file(str(wpath))
    except (SafetensorError, OSError, ValueError) as e:
        raise ModelFormatError(f"{wpath}: not a readable safetensors file ({e})") from None
    model = JointDensityModel(len(names), jcfg, n_inputs, fc.windows)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise ModelFormatError(f"{wpath}: parameters do not fit the model in model.json ({e})") from None
    try:
        model.refresh()
    except ValueError as e:
        raise ModelFormatError(f"{wpath}: {e}") from None
    return model.eval(), fc
