"""The :class:`~torchlip.synthesis.LipSynthesizer` of neural model directories (``kind = "neural"``)."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional, Sequence

import torch
from torch import Tensor, nn

from torchlip.functional.paramgen import mlpg_variance
from torchlip.nn.model import MLPG_ENGINE, NeuralLipModel
from torchlip.synthesis import FrameSynthesizer, Synthesis, load_module_files

__all__ = ["NeuralLipSynthesizer"]


def _build(ncfg, meta: dict, fc) -> NeuralLipModel:
    """The empty network of a neural model folder (its weights are loaded into it)."""
    return NeuralLipModel(len(meta["lip_names"]), ncfg, fc.windows, fc.speech_dim, fc.lf0_dim)


class NeuralLipSynthesizer(FrameSynthesizer):
    """:class:`~torchlip.synthesis.LipSynthesizer` for ``kind = "neural"`` model directories.

    ``synth(waveform, sr)`` runs the shared speech front end (:func:`torchlip.corpus.waveform_features`), the
    network on the padded batch and the MLPG head (with GV when the model was configured so). ``variance``
    is the MLPG posterior variance ``diag((WᵀPW)⁻¹)`` in the data's units² (``None`` for the regression head;
    with GV it is still the plain MLPG posterior's).

    ``LipSynthesizer.load(dir, global_variance=..., threads=...)`` overrides the model's ``[neural]``
    ``global_variance`` and ``threads`` (torch threads during ``synth``; ``0``: leave torch's setting).
    """

    kind = "neural"

    def __init__(self, model: NeuralLipModel, feature_config, lip_names: Sequence[str], frame_rate: float,
                 meta: Optional[dict] = None, global_variance: Optional[bool] = None, threads: Optional[int] = None):
        self.model = model.eval()
        self.feature_config = feature_config
        self.lip_names = tuple(lip_names)
        self.frame_rate = float(frame_rate)
        self.meta = meta or {}
        self.global_variance = model.config.global_variance if global_variance is None else bool(global_variance)
        self.threads = model.config.threads if threads is None else int(threads)

    @classmethod
    def _load(cls, model_dir: Path, meta: dict, global_variance: Optional[bool] = None, threads: Optional[int] = None,
              **kwargs) -> "NeuralLipSynthesizer":
        if kwargs:
            raise TypeError(f"NeuralLipSynthesizer.load: unexpected argument(s) {sorted(kwargs)}")
        model, fc = load_module_files(model_dir, meta, "neural", _build)
        return cls(model.eval(), fc, meta["lip_names"], meta["frame_rate"], meta, global_variance, threads)

    @torch.no_grad()
    def synth_features(self, speech: List[Tensor], lf0: List[Tensor], voiced: List[Tensor]) -> List[Synthesis]:
        """Synthesis from precomputed speech streams (lists of ``(T_i, 39)``, ``(T_i, 3)``, ``(T_i, 3)``)."""
        lengths = torch.tensor([s.shape[0] for s in speech], dtype=torch.int64)
        if bool((lengths < 1).any()):
            raise ValueError("waveform: too short for a single feature frame")
        pad = nn.utils.rnn.pad_sequence
        sp = pad([s.float() for s in speech], batch_first=True)
        f0 = pad([x.float() for x in lf0], batch_first=True)
        vo = pad([x.bool() for x in voiced], batch_first=True)
        gv = self.global_variance and self.model.config.head == "mlpg"
        out = self.model(sp, f0, vo, lengths, gv=gv)
        var = None
        if out.precision is not None:
            var = mlpg_variance(out.precision, self.model.windows, lengths=lengths, engine=MLPG_ENGINE)
        res = []
        for i, T in enumerate(lengths.tolist()):
            res.append(Synthesis(trajectory=out.trajectory[i, :T].float().clone(), lip_names=self.lip_names,
                                 frame_rate=self.frame_rate,
                                 variance=None if var is None else var[i, :T].float().clone()))
        return res
