"""The :class:`~torchlip.synthesis.LipSynthesizer` of joint model directories (``kind = "joint"``)."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional, Sequence

import torch
from torch import Tensor

from torchlip.joint.model import JointDensityModel, speech_statics
from torchlip.modeldir import ModelFormatError, meta_field
from torchlip.runtime import torch_threads
from torchlip.synthesis import FrameSynthesizer, Synthesis, load_module_files

__all__ = ["JointLipSynthesizer"]


def _build(jcfg, meta: dict, fc) -> JointDensityModel:
    """The empty model of a joint model folder (its buffers are loaded into it)."""
    return JointDensityModel(len(meta["lip_names"]), jcfg, meta["input_dim"], fc.windows)


class JointLipSynthesizer(FrameSynthesizer):
    """:class:`~torchlip.synthesis.LipSynthesizer` for ``kind = "joint"`` model directories.

    ``synth(waveform, sr)`` runs the shared speech front end (:func:`torchlip.corpus.waveform_features`), the
    joint model's conversion (component or state posteriors, conditional means, MLPG with or without GV) per
    utterance. ``states`` is the most probable component per frame; ``variance`` the plain MLPG posterior
    variance ``diag((WᵀP̄W)⁻¹)`` of the posterior-weighted statistics (data units²).

    ``LipSynthesizer.load(dir, global_variance=..., transitions=..., threads=...)`` overrides the model's
    ``[joint]`` ``global_variance``, ``transitions`` (``"none"`` gives a trained ergodic model's per-frame
    posteriors) and ``threads``.
    """

    kind = "joint"

    def __init__(self, model: JointDensityModel, feature_config, lip_names: Sequence[str], frame_rate: float,
                 meta: Optional[dict] = None, global_variance: Optional[bool] = None,
                 transitions: Optional[str] = None, threads: Optional[int] = None):
        self.model = model.eval()
        self.feature_config = feature_config
        self.lip_names = tuple(lip_names)
        self.frame_rate = float(frame_rate)
        self.meta = meta or {}
        self.global_variance = model.config.global_variance if global_variance is None else bool(global_variance)
        if transitions not in (None, "none", "ergodic"):
            raise ValueError(f"transitions: expected 'none' or 'ergodic', got {transitions!r}")
        self.transitions = transitions or model.config.transitions
        self.threads = model.config.threads if threads is None else int(threads)

    @classmethod
    def _load(cls, model_dir: Path, meta: dict, global_variance: Optional[bool] = None,
              transitions: Optional[str] = None, threads: Optional[int] = None, **kwargs) -> "JointLipSynthesizer":
        if kwargs:
            raise TypeError(f"JointLipSynthesizer.load: unexpected argument(s) {sorted(kwargs)}")
        meta_field(meta, "input_dim", int, model_dir / "model.json", "joint")
        model, fc = load_module_files(model_dir, meta, "joint", _build)
        try:
            model.refresh()
        except ValueError as e:
            raise ModelFormatError(f"{model_dir / 'model.safetensors'}: {e}") from None
        return cls(model.eval(), fc, meta["lip_names"], meta["frame_rate"], meta, global_variance, transitions, threads)

    @torch.no_grad()
    def synth_features(self, speech: List[Tensor], lf0: List[Tensor], voiced: List[Tensor]) -> List[Synthesis]:
        """Synthesis from precomputed speech streams (lists of ``(T_i, 39)``, ``(T_i, 3)``, ``(T_i, 3)``)."""
        from torchlip.functional import mlpg_variance

        res = []
        with torch_threads(self.threads):
            for s, f, v in zip(speech, lf0, voiced):
                if s.shape[0] < 1:
                    raise ValueError("waveform: too short for a single feature frame")
                x = speech_statics(s, f, v, self.feature_config.n_ceps, self.model.config.normalize,
                                   self.model.config.position)
                out = self.model(x, global_variance=self.global_variance, transitions=self.transitions)
                var = mlpg_variance(out.precision[None], self.model.windows)[0]
                res.append(Synthesis(trajectory=out.trajectory.float().clone(), lip_names=self.lip_names,
                                     frame_rate=self.frame_rate, states=out.posteriors.argmax(-1),
                                     variance=var.float().clone()))
        return res
