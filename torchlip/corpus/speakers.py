"""Per-speaker normalisation of the speech and lip features: one model trained on several speakers' corpora.

Every speaker ``s`` gets the moments of its own data: the speech statics (the front end's cepstra and energy,
``S`` columns) and log F0, over its **voiced** frames (so the amount of silence in a recording does not move
them; all frames if it has fewer than two voiced ones), and the static lip features (``D`` columns) over its
valid lip frames. The pooled reference is the frame-weighted mean of the speakers' means and the square root
of the frame-weighted mean of their variances (the within-speaker spread). A speaker's features are mapped
onto the reference column by column:

    a = σ_ref / σ_s,    b = μ_ref − a μ_s,    x_static' = a x_static + b,    x_window_k' = a x_window_k + b Σ w_k

where ``w_k`` are the coefficients of the ``k``-th window (Δ and Δ² windows sum to 0, so their columns are only
scaled: the mapped features are the windows of the mapped statics, exactly). Log F0 is mapped on its voiced
entries only (the unvoiced entries are placeholders). The models train on the mapped features as on one
speaker's; at synthesis the input speech is mapped with the stored moments of a known speaker, or with moments
computed from the input audio itself (an unseen voice), and the lip trajectory goes back to a chosen speaker's
range, ``y = (y' − b) / a``, its variance by ``1 / a²`` (or stays in the pooled range).

``model.json`` ``corpus.speakers`` holds :meth:`SpeakerNorm.to_dict` (plain lists of numbers).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence

import torch
from torch import Tensor

__all__ = ["SpeakerStats", "SpeakerNorm", "speech_moments", "lip_moments", "window_affine", "window_sums", "fit_speaker_norm", "speaker_stats",
           "NORM_CHOICES"]

NORM_CHOICES = ("auto", "speaker", "none")
_F64 = torch.float64


def _moments(x: Tensor, mask: Tensor) -> tuple[Tensor, Tensor, int]:
    """Mean, std (floored at 1e-5) and count of the rows of ``x (N, C)`` where ``mask (N,)``."""
    x = x[mask].to(_F64)
    n = int(x.shape[0])
    if n == 0:
        return torch.zeros(x.shape[1], dtype=_F64), torch.ones(x.shape[1], dtype=_F64), 0
    mean = x.mean(0)
    return mean, x.std(0, unbiased=False).clamp_min(1e-5), n


def speech_moments(speech: Sequence[Tensor], lf0: Sequence[Tensor], voiced: Sequence[Tensor], n_static: int):
    """``(mean (S+1,), std (S+1,), frames)``: the speech statics ``speech[:, :S]`` and the static log F0 ``lf0[:, 0]``
    over the voiced frames of the utterances (lists of ``(T_i, ·)``); all frames when fewer than two are voiced."""
    x = torch.cat([torch.cat([s[:, :n_static].to(_F64), f[:, :1].to(_F64)], 1) for s, f in zip(speech, lf0)])
    v = torch.cat([vo[:, 0].bool() for vo in voiced])
    if int(v.sum()) < 2:
        v = torch.ones_like(v)
    mean, std, n = _moments(x, v)
    return mean, std, n


def lip_moments(lips: Sequence[Tensor], valid: Sequence[Tensor], n_static: int):
    """``(mean (D,), std (D,), frames)`` of the static lip columns ``lips[:, :D]`` over the valid, finite frames."""
    x = torch.cat([y[:, :n_static].to(_F64) for y in lips])
    m = torch.cat([v.bool() for v in valid]) & torch.isfinite(x).all(-1)
    return _moments(torch.where(torch.isfinite(x), x, torch.zeros_like(x)), m)


def window_affine(x: Tensor, scale: Tensor, shift: Tensor, window_sums: Sequence[float]) -> Tensor:
    """``x (..., K·C)`` (``K`` windows of ``C`` columns: statics, Δ, Δ², ...) with its statics mapped to
    ``scale * x + shift`` (``(C,)`` each): window ``k``'s block becomes ``scale * x_k + shift * Σ w_k``."""
    K = len(window_sums)
    a = scale.to(x.dtype).repeat(K)
    b = torch.cat([shift.to(x.dtype) * float(s) for s in window_sums])
    return x * a + b


@dataclass
class SpeakerStats:
    """One speaker's moments: ``speech_mean``/``speech_std`` ``(S + 1,)`` (speech statics then log F0, voiced
    frames), ``speech_frames``; ``lip_mean``/``lip_std`` ``(D,)`` over ``lip_frames`` valid frames (``None``:
    no lips, e.g. a voice known only from its audio); ``lip_calibration``: its lips' percentiles
    (:func:`torchlip.features.lips.lip_calibration`, mm)."""

    speech_mean: Tensor
    speech_std: Tensor
    speech_frames: int = 0
    lip_mean: Optional[Tensor] = None
    lip_std: Optional[Tensor] = None
    lip_frames: int = 0
    lip_calibration: Optional[dict] = None

    def to_dict(self) -> dict:
        d = {"speech_mean": self.speech_mean.tolist(), "speech_std": self.speech_std.tolist(),
             "speech_frames": int(self.speech_frames)}
        if self.lip_mean is not None:
            d.update(lip_mean=self.lip_mean.tolist(), lip_std=self.lip_std.tolist(), lip_frames=int(self.lip_frames))
        if self.lip_calibration is not None:
            d["lip_calibration"] = self.lip_calibration
        return d

    @classmethod
    def from_dict(cls, d: dict, where: str = "") -> "SpeakerStats":
        try:
            t = lambda k: torch.tensor([float(v) for v in d[k]], dtype=_F64)  # noqa: E731
            s = cls(t("speech_mean"), t("speech_std"), int(d.get("speech_frames", 0)))
            if "lip_mean" in d:
                s.lip_mean, s.lip_std, s.lip_frames = t("lip_mean"), t("lip_std"), int(d.get("lip_frames", 0))
            s.lip_calibration = d.get("lip_calibration")
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{where}: malformed speaker statistics ({type(e).__name__}: {e})") from None
        if s.speech_mean.shape != s.speech_std.shape or (s.lip_mean is not None and s.lip_mean.shape != s.lip_std.shape):
            raise ValueError(f"{where}: speaker statistics of mismatched sizes")
        if not bool((s.speech_std > 0).all()) or (s.lip_std is not None and not bool((s.lip_std > 0).all())):
            raise ValueError(f"{where}: speaker statistics with a non-positive standard deviation")
        return s


def _pool(stats: Sequence[SpeakerStats]) -> SpeakerStats:
    """The reference: frame-weighted means of the speakers' means and variances."""
    def pool(means, stds, ns):
        w = torch.tensor([float(max(n, 1)) for n in ns], dtype=_F64)[:, None]
        m = torch.stack(means)
        v = torch.stack(stds) ** 2
        return (w * m).sum(0) / w.sum(), ((w * v).sum(0) / w.sum()).sqrt()

    sm, ss = pool([s.speech_mean for s in stats], [s.speech_std for s in stats], [s.speech_frames for s in stats])
    ref = SpeakerStats(sm, ss, sum(s.speech_frames for s in stats))
    lipped = [s for s in stats if s.lip_mean is not None]
    if lipped:
        ref.lip_mean, ref.lip_std = pool([s.lip_mean for s in lipped], [s.lip_std for s in lipped],
                                         [s.lip_frames for s in lipped])
        ref.lip_frames = sum(s.lip_frames for s in lipped)
    return ref


class SpeakerNorm:
    """The per-speaker maps onto the pooled reference (see the module docstring).

    ``speakers``: ``{name: SpeakerStats}``; ``reference``: the pooled moments; ``window_sums``: ``Σ w_k`` of
    the front end's windows (static first); ``lip_names``: the static lip columns the lip moments describe.
    """

    def __init__(self, speakers: Dict[str, SpeakerStats], reference: SpeakerStats, window_sums: Sequence[float],
                 lip_names: Sequence[str] = ()):
        self.speakers = dict(speakers)
        self.reference = reference
        self.window_sums = [float(s) for s in window_sums]
        self.lip_names = tuple(lip_names)

    # --------------------------------------------------------------------------------------------- the maps

    def _speech_map(self, st: SpeakerStats):
        a = self.reference.speech_std / st.speech_std
        return a, self.reference.speech_mean - a * st.speech_mean

    def normalize_streams(self, speech: Tensor, lf0: Tensor, voiced: Tensor, st: SpeakerStats) -> tuple[Tensor, Tensor]:
        """``(speech', lf0')`` of one utterance ``(T, K·S)``, ``(T, K)`` (``voiced (T, K)`` bool) of speaker ``st``."""
        a, b = self._speech_map(st)
        S = a.shape[0] - 1
        sp = window_affine(speech.to(_F64), a[:S], b[:S], self.window_sums).to(speech.dtype)
        K = lf0.shape[1]
        f = window_affine(lf0.to(_F64), a[S:], b[S:], self.window_sums[:K]).to(lf0.dtype)
        return sp, torch.where(voiced.bool(), f, lf0)

    def lip_map(self, st: SpeakerStats) -> tuple[Tensor, Tensor]:
        """``(a, b)`` ``(D,)``: speaker ``st``'s static lips ``y`` map to ``a y + b`` in the reference range."""
        if st.lip_mean is None or self.reference.lip_mean is None:
            D = len(self.lip_names)
            return torch.ones(D, dtype=_F64), torch.zeros(D, dtype=_F64)
        a = self.reference.lip_std / st.lip_std
        return a, self.reference.lip_mean - a * st.lip_mean

    def normalize_features(self, f, st: SpeakerStats, lips: bool = True):
        """A copy of :class:`~torchlip.corpus.cache.UtteranceFeatures` ``f`` in the reference's units (the lips
        too when ``lips`` and ``st`` has lip moments)."""
        sp, lf0 = self.normalize_streams(f.speech, f.lf0, f.lf0_voiced, st)
        out = dataclasses.replace(f, speech=sp, lf0=lf0)
        if lips and f.lips is not None and st.lip_mean is not None:
            a, b = self.lip_map(st)
            K = f.lips.shape[1] // a.shape[0]
            out.lips = window_affine(f.lips.to(_F64), a, b, self.window_sums[:K]).to(f.lips.dtype)
        return out

    def lips_back(self, trajectory: Tensor, variance: Optional[Tensor], st: Optional[SpeakerStats],
                  names: Optional[Sequence[str]] = None):
        """A static trajectory ``(T, D)`` of the lip columns ``names`` (default: all of :attr:`lip_names`), and
        its variance, from the reference range to speaker ``st``'s (``None``: stays in the reference range)."""
        if st is None or st.lip_mean is None:
            return trajectory, variance
        a, b = self.lip_map(st)
        if names is not None:
            missing = [n for n in names if n not in self.lip_names]
            if missing:
                raise ValueError(f"speaker statistics: no lip moments of {missing} (they describe {list(self.lip_names)})")
            idx = [self.lip_names.index(n) for n in names]
            a, b = a[idx], b[idx]
        y = ((trajectory.to(_F64) - b) / a).to(trajectory.dtype)
        v = None if variance is None else (variance.to(_F64) / a ** 2).to(variance.dtype)
        return y, v

    # --------------------------------------------------------------------------------------------- lookup

    def stats(self, name: Optional[str], where: str = "speaker") -> Optional[SpeakerStats]:
        if name is None:
            return None
        if name not in self.speakers:
            raise ValueError(f"{where} {name!r}: the model knows the speakers {sorted(self.speakers)}")
        return self.speakers[name]

    def from_audio(self, speech: Sequence[Tensor], lf0: Sequence[Tensor], voiced: Sequence[Tensor]) -> SpeakerStats:
        """The speech moments of an unseen voice from its own streams (every utterance given, together)."""
        S = self.reference.speech_mean.shape[0] - 1
        mean, std, n = speech_moments(speech, lf0, voiced, S)
        return SpeakerStats(mean, std, n)

    # --------------------------------------------------------------------------------------------- record

    def to_dict(self) -> dict:
        return {"reference": self.reference.to_dict(), "window_sums": self.window_sums,
                "lip_names": list(self.lip_names),
                "speakers": {k: v.to_dict() for k, v in sorted(self.speakers.items())}}

    @classmethod
    def from_dict(cls, d: dict, where: str = "model.json corpus.speakers") -> "SpeakerNorm":
        if not isinstance(d, dict) or not isinstance(d.get("speakers"), dict) or "reference" not in d:
            raise ValueError(f"{where}: expected {{'reference': ..., 'speakers': {{name: ...}}}}")
        ref = SpeakerStats.from_dict(d["reference"], f"{where} reference")
        spk = {str(k): SpeakerStats.from_dict(v, f"{where} {k}") for k, v in d["speakers"].items()}
        for k, s in spk.items():
            if s.speech_mean.shape != ref.speech_mean.shape:
                raise ValueError(f"{where} {k}: {s.speech_mean.shape[0]} speech moments, the reference has "
                                 f"{ref.speech_mean.shape[0]}")
        return cls(spk, ref, [float(x) for x in d.get("window_sums", [1.0, 0.0, 0.0])], d.get("lip_names", ()))

    def with_speaker(self, name: str, st: SpeakerStats) -> "SpeakerNorm":
        """The same reference with one more (or a replaced) speaker: an adapted model's record."""
        return SpeakerNorm({**self.speakers, name: st}, self.reference, self.window_sums, self.lip_names)


def speaker_stats(feats: Sequence, n_speech_static: int, lip_names: Sequence[str] = ()) -> SpeakerStats:
    """One speaker's :class:`SpeakerStats` from its :class:`~torchlip.corpus.cache.UtteranceFeatures` (lips
    from those that have them: the static columns, the first ``len(lip_names)``)."""
    from torchlip.features.lips import lip_calibration

    mean, std, n = speech_moments([f.speech for f in feats], [f.lf0 for f in feats], [f.lf0_voiced for f in feats],
                                  n_speech_static)
    st = SpeakerStats(mean, std, n)
    lipped = [f for f in feats if f.lips is not None]
    D = len(lip_names)
    if lipped and D:
        lm, ls, ln = lip_moments([f.lips for f in lipped], [f.lips_valid for f in lipped], D)
        if ln >= 2:
            st.lip_mean, st.lip_std, st.lip_frames = lm, ls, ln
            statics = [torch.where(f.lips_valid[:, None].bool(), f.lips[:, :D].to(_F64),
                                   torch.full_like(f.lips[:, :D].to(_F64), float("nan"))) for f in lipped]
            st.lip_calibration = lip_calibration(statics, list(lip_names))
    return st


def fit_speaker_norm(groups: Dict[str, List], windows, where: str = "") -> SpeakerNorm:
    """The :class:`SpeakerNorm` of training features grouped by speaker (``{name: [UtteranceFeatures]}``,
    ``windows``: the front end's); every speaker's lips must have the same static columns."""
    names = None
    for spk, feats in groups.items():
        for f in feats:
            if f.lips is None:
                continue
            K = len(windows)
            static = tuple(f.lip_names[: len(f.lip_names) // K])
            if names is None:
                names, first = static, (spk, f.id)
            elif static != names:
                raise ValueError(f"{where}: speaker {spk!r} ({f.id}) has the lip features {list(static)}, speaker "
                                 f"{first[0]!r} ({first[1]}) has {list(names)}: the pooled corpora must record the "
                                 "same lip features")
    sums = window_sums(windows)
    any_f = next(f for fs in groups.values() for f in fs)
    S = any_f.speech.shape[1] // len(sums)
    stats = {spk: speaker_stats(feats, S, names or ()) for spk, feats in groups.items()}
    return SpeakerNorm(stats, _pool(list(stats.values())), sums, names or ())


def window_sums(windows) -> List[float]:
    """``Σ w_k`` of every window (:mod:`torchlip.windows`): 1 for the statics, 0 for Δ and Δ²."""
    from torchlip.windows import as_windows

    return [float(sum(w.coefficients)) for w in as_windows(windows)]


def normalize_splits(splits, motion: Sequence[str], log=print) -> None:
    """Per-speaker normalisation of a :class:`~torchlip.corpus.screen.Splits`, in place: the moments of every
    speaker of the training split from its own training features, the training features mapped onto the
    pooled reference; a test utterance of a known speaker is mapped with that speaker's moments, one of a
    speaker the training split lacks with the speech moments of its own test utterances (its lips stay as
    recorded: the model's output is in the pooled range). ``splits.speakers`` becomes the
    :class:`SpeakerNorm`."""
    speaker = {u.id: u.speaker for u in list(splits.train_utterances) + list(splits.test_utterances)}
    groups: Dict[str, List] = {}
    for f in splits.train:
        groups.setdefault(speaker[f.id], []).append(f)
    where = " + ".join(str(r) for r in splits.roots) if splits.roots else str(splits.corpus.root)
    norm = fit_speaker_norm(groups, splits.feature_config.windows, where)
    missing = [m for m in motion if m not in norm.lip_names]
    if norm.lip_names and missing:
        raise ValueError(f"{where}: [features] motion {missing} are not among the lip features {list(norm.lip_names)}")
    unseen: Dict[str, List] = {}
    for f in splits.test:
        if speaker[f.id] not in norm.speakers:
            unseen.setdefault(speaker[f.id], []).append(f)
    own = {k: norm.from_audio([f.speech for f in fs], [f.lf0 for f in fs], [f.lf0_voiced for f in fs])
           for k, fs in unseen.items()}
    splits.train = [norm.normalize_features(f, norm.speakers[speaker[f.id]]) for f in splits.train]
    splits.test = [norm.normalize_features(f, norm.speakers.get(speaker[f.id]) or own[speaker[f.id]])
                   for f in splits.test]
    splits.speakers = norm
    parts = ", ".join(f"{k} ({len(v)} utterances)" for k, v in sorted(groups.items()))
    log(f"speakers: {len(groups)} normalised per speaker: {parts}"
        + (f"; test only: {sorted(unseen)} (speech normalised from their own audio)" if unseen else ""))


def synth_speaker_normalized(synth, streams: Sequence, run) -> list:
    """Synthesis through a model trained on normalised speakers (what
    :meth:`torchlip.synthesis.FrameSynthesizer._synth_batch` calls): the streams of every waveform mapped with
    ``synth.speaker``'s moments (``None``: the moments of these streams together, an unseen voice), ``run`` (the
    kind's synthesis of streams), the trajectories and variances mapped to ``synth.lip_speaker``'s range (see
    :meth:`~torchlip.synthesis.LipSynthesizer.set_speaker`) with that speaker's lip calibration."""
    from torchlip.features.frontend import SpeechStreams

    norm: SpeakerNorm = synth.speakers
    src = norm.stats(synth.speaker)
    if src is None:
        src = norm.from_audio([s.speech for s in streams], [s.lf0 for s in streams], [s.lf0_voiced for s in streams])
    lip = synth.lip_speaker
    target = None if lip == "pooled" else norm.stats(lip if lip is not None else synth.speaker, "lip_speaker")
    mapped = [SpeechStreams(*norm.normalize_streams(s.speech, s.lf0, s.lf0_voiced, src), s.lf0_voiced) for s in streams]
    res = run(mapped)
    for r in res:
        r.trajectory, r.variance = norm.lips_back(r.trajectory, r.variance, target, r.lip_names)
        if target is not None and target.lip_calibration:
            r.lip_calibration = {n: target.lip_calibration[n] for n in r.lip_names if n in target.lip_calibration}
    return res
