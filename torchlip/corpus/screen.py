"""Screening a corpus: one decision per utterance, all of them collected in one pass.

Real recordings are messy. As HTK's HERest warns about an utterance it cannot use and goes on, every check of
the front end decides for its utterance alone, and :func:`screen_features` returns the usable features with a
:class:`ScreenReport` of everything it decided:

==========  ==================================================================================================
action      when
==========  ==================================================================================================
``mask``    the data is partly good: the motion is shorter than the audio by more than
            ``[features] tolerance`` (the audio frames without motion become missing lip frames, which the
            Gaussian streams marginalise), or longer (the motion past the audio is cropped)
``warn``    nothing needs repair: clipped speech (more than ``warn_clipped`` of the samples in flat tops at
            full scale) still gives mel-cepstra and F0
``exclude`` the utterance cannot be used: unreadable, truncated or missing files, empty, silent or non-finite
            audio, shorter than ``min_duration``, clipped beyond ``max_clipped``, missing lip sensors,
            valid lip features in fewer than ``min_valid_motion`` of its frames, no motion at all; later
            stages add their own (no or unknown labels, too short for the unit topology)
==========  ==================================================================================================

``[corpus] on_error = "fail"`` (``train.py --strict``) turns any finding into one error that names every
utterance found at once (the all-or-nothing behaviour); with the default ``"exclude"``, :meth:`ScreenReport.require` fails only when
fewer than ``min_utterances`` usable utterances remain, and then names every one it rejected and why.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, List, Optional, Sequence, Tuple

from torchlip.corpus.base import Corpus, CorpusError, Utterance

__all__ = ["ScreenPolicy", "Finding", "ScreenReport", "ScreenError", "judge", "screen_features", "screened_splits", "Splits",
           "ACTIONS"]

ACTIONS = ("exclude", "mask", "warn")


class ScreenError(CorpusError):
    """Too few usable utterances, or any exclusion under ``on_error = "fail"``; names every rejected one."""


@dataclass(frozen=True)
class ScreenPolicy:
    """Thresholds of the per-utterance decisions (the ``[corpus]`` keys of the same names).

    Attributes:
        on_error: ``"exclude"`` (leave out, warn and go on) or ``"fail"`` (any exclusion is an error).
        min_utterances: the fewest usable utterances a training run accepts.
        min_duration: seconds; shorter recordings are excluded.
        warn_clipped: fraction of clipped samples above which the utterance is used with a warning.
        max_clipped: fraction of clipped samples above which it is excluded (the spectrum is mostly clipping).
        min_valid_motion: fraction of frames that must have valid lip features.
        tolerance: seconds of audio/motion length difference cropped or padded without a word
            (``[features] tolerance``); beyond it the difference is masked and reported.
    """

    on_error: str = "exclude"
    min_utterances: int = 2
    min_duration: float = 0.3
    warn_clipped: float = 0.001
    max_clipped: float = 0.25
    min_valid_motion: float = 0.5
    tolerance: float = 0.1

    def __post_init__(self):
        if self.on_error not in ("exclude", "fail"):
            raise ValueError(f"on_error must be 'exclude' or 'fail', got {self.on_error!r}")


@dataclass(frozen=True)
class Finding:
    """One decision about one utterance: ``action`` in :data:`ACTIONS`, ``reason`` in words."""

    id: str
    action: str
    reason: str
    files: Tuple[str, ...] = ()

    def describe(self) -> str:
        return f"{self.id} ({self.reason})"

    def to_dict(self) -> dict:
        return {"id": self.id, "reason": self.reason, "files": list(self.files)}


@dataclass
class ScreenReport:
    """All findings of one split (``"train"``, ``"test"``) of ``total`` utterances."""

    split: str
    total: int = 0
    findings: List[Finding] = field(default_factory=list)

    def add(self, utt_id: str, action: str, reason: str, files: Sequence = ()) -> None:
        if action not in ACTIONS:
            raise ValueError(f"action must be one of {ACTIONS}, got {action!r}")
        self.findings.append(Finding(utt_id, action, reason, tuple(str(f) for f in files)))

    def of(self, action: str) -> List[Finding]:
        return [f for f in self.findings if f.action == action]

    @property
    def excluded(self) -> List[str]:
        return list(dict.fromkeys(f.id for f in self.of("exclude")))

    @property
    def used(self) -> int:
        return self.total - len(self.excluded)

    def summary(self) -> str:
        """One line: ``"train: excluded 2 of 102 utterances: A (why); B (why); masked motion in 1: ..."``."""
        parts = []
        ex = self.of("exclude")
        if ex:
            parts.append(f"excluded {len(self.excluded)} of {self.total} utterances: "
                         + "; ".join(f.describe() for f in ex))
        mk = self.of("mask")
        if mk:
            parts.append(f"masked motion in {len(mk)}: " + "; ".join(f.describe() for f in mk))
        wn = self.of("warn")
        if wn:
            parts.append(f"warnings for {len(wn)}: " + "; ".join(f.describe() for f in wn))
        if not parts:
            return f"{self.split}: all {self.total} utterances used as recorded"
        return f"{self.split}: " + "; ".join(parts)

    def to_dict(self) -> dict:
        """JSON-able (``model.json`` ``screening``, the evaluation report)."""
        return {"split": self.split, "utterances": self.total, "used": self.used,
                "excluded": [f.to_dict() for f in self.of("exclude")],
                "masked": [f.to_dict() for f in self.of("mask")],
                "warnings": [f.to_dict() for f in self.of("warn")]}

    @classmethod
    def from_dict(cls, d: dict) -> "ScreenReport":
        r = cls(str(d.get("split", "")), int(d.get("utterances", 0)))
        for action, key in (("exclude", "excluded"), ("mask", "masked"), ("warn", "warnings")):
            for f in d.get(key, []):
                r.add(f["id"], action, f["reason"], f.get("files", ()))
        return r

    def require(self, policy: ScreenPolicy, where: str = "") -> None:
        """Raise :class:`ScreenError` if ``policy`` forbids what was found, or too few usable utterances remain.

        ``on_error = "fail"`` is the all-or-nothing behaviour: any finding (an exclusion, a masked length
        difference, a clipping warning) fails, and the message lists every one of them with its decision.
        """
        ex = self.of("exclude")
        where = f"{where}: " if where else ""
        listing = "\n".join(f"  {f.id}: {f.reason}" for f in ex)
        if self.findings and policy.on_error == "fail":
            bad = list(dict.fromkeys(f.id for f in self.findings))
            word = {"exclude": "excluded", "mask": "masked", "warn": "warning"}
            full = "\n".join(f"  {f.id}: {word[f.action]}: {f.reason}" for f in self.findings)
            raise ScreenError(f"{where}{len(bad)} of {self.total} {self.split} utterances are not usable as recorded "
                              f"([corpus] on_error = \"fail\" / --strict):\n{full}")
        if self.used < policy.min_utterances:
            raise ScreenError(f"{where}only {self.used} of {self.total} {self.split} utterances are usable "
                              f"(at least {policy.min_utterances} needed, [corpus] min_utterances)"
                              + (f"; rejected:\n{listing}" if ex else ""))


def _pct(x: float) -> str:
    return f"{100 * x:.1f} %"


def judge(quality: dict, policy: ScreenPolicy) -> List[Tuple[str, str]]:
    """``(action, reason)`` pairs for one utterance's ``quality`` facts (see the module docstring).

    ``quality`` holds ``audio_s``, ``clipped`` and, with motion, ``motion_s`` and ``lip_valid``
    (:attr:`~torchlip.corpus.UtteranceFeatures.quality`); a missing fact is not judged.
    """
    out = []
    audio_s = quality.get("audio_s")
    if audio_s is not None and audio_s < policy.min_duration:
        out.append(("exclude", f"{audio_s:.2f} s of audio, shorter than min_duration {policy.min_duration:g} s"))
    clipped = float(quality.get("clipped", 0.0))
    if clipped > policy.max_clipped:
        out.append(("exclude", f"{_pct(clipped)} of samples clipped, beyond max_clipped {_pct(policy.max_clipped)}"))
    elif clipped > policy.warn_clipped:
        out.append(("warn", f"{_pct(clipped)} of samples clipped; used as speech"))
    motion_s = quality.get("motion_s")
    if motion_s is not None and audio_s is not None:
        d = motion_s - audio_s
        if d < -policy.tolerance - 1e-9:
            out.append(("mask", f"motion ends {-1000 * d:.0f} ms before the audio: those frames are missing lip "
                                f"frames"))
        elif d > policy.tolerance + 1e-9:
            out.append(("mask", f"motion runs {1000 * d:.0f} ms past the audio: cropped"))
    valid = quality.get("lip_valid")
    if valid is not None and valid < policy.min_valid_motion:
        out.append(("exclude", f"valid lip features in {_pct(valid)} of frames, fewer than min_valid_motion "
                               f"{_pct(policy.min_valid_motion)}"))
    return out


def _files(utt: Utterance, root: Path) -> Tuple[str, ...]:
    out = []
    for f in utt.files:
        p = Path(f)
        out.append(os.path.relpath(p, root) if p.is_relative_to(root) else str(p))
    return tuple(out)


def _message(e: BaseException) -> str:
    msg = str(e).strip() or type(e).__name__
    return msg if isinstance(e, (ValueError, OSError)) else f"{type(e).__name__}: {msg}"


def screen_features(corpus: Corpus, get: Callable, policy: ScreenPolicy = ScreenPolicy(), *, split: str = "train",
                    need_motion: bool = True, progress: Optional[Callable[[Iterable], Iterable]] = None):
    """Features of every usable utterance of ``corpus`` and the :class:`ScreenReport` of all decisions.

    Args:
        corpus: the utterances to screen.
        get: ``utterance -> UtteranceFeatures`` (e.g. :meth:`FeatureCache.get`); any exception it raises
            excludes that utterance with the exception's message (a corrupt file, a missing marker, ...).
        policy: the thresholds.
        need_motion: exclude utterances without lip motion (training and evaluation need it).
        progress: optional wrapper of the iteration (a progress bar).

    Returns:
        ``(features, report)``: ``features`` in corpus order, excluded utterances left out. Call
        :meth:`ScreenReport.require` to enforce ``on_error`` / ``min_utterances``.
    """
    report = ScreenReport(split, len(corpus))
    feats = []
    it = progress(corpus) if progress is not None else corpus
    for utt in it:
        files = _files(utt, corpus.root)
        try:
            f = get(utt)
        except Exception as e:  # every front-end failure is this utterance's, named with its files
            report.add(utt.id, "exclude", _message(e), files)
            continue
        decisions = judge(f.quality, policy)
        if need_motion and f.lips is None:
            decisions.append(("exclude", "no lip motion"))
        for action, reason in decisions:
            report.add(utt.id, action, reason, files)
        if not any(a == "exclude" for a, _ in decisions):
            feats.append(f)
    return feats, report


@dataclass
class Splits:
    """A config's corpus split and the screened features of both parts (what :func:`screened_splits` returns).

    ``corpus``: the opened :class:`~torchlip.corpus.Corpus`; ``train_utterances`` / ``test_utterances``: the
    split (by ``[corpus] test_glob``, at most ``max_utterances`` training utterances); ``feature_config``: the
    front end's settings; ``train`` / ``test``: the usable utterances' features; ``screening``:
    ``{"train": report, "test": report}`` as dicts (what ``model.json`` records); ``root``, ``layout``,
    ``test_glob``: the config's ``[corpus]`` keys as given (``"demo"`` stays ``"demo"``)."""

    corpus: Corpus
    train_utterances: Corpus
    test_utterances: Corpus
    feature_config: object
    train: list
    test: list
    screening: dict
    root: str = ""
    layout: str = ""
    test_glob: tuple = ()
    roots: tuple = ()
    speakers: object = None

    def record(self) -> dict:
        """The ``corpus`` entry of ``model.json``: root, layout, test split and the utterance ids; with several
        folders their ``roots``; with per-speaker normalisation (``speakers``, a
        :class:`~torchlip.corpus.speakers.SpeakerNorm`) the speakers' moments and every utterance's speaker."""
        out = {"root": self.root or str(self.corpus.root), "layout": self.layout or self.corpus.layout,
               "test_glob": list(self.test_glob), "train_ids": [f.id for f in self.train],
               "test_ids": [u.id for u in self.test_utterances]}
        if self.roots:
            out["roots"] = list(self.roots)
        if self.speakers is not None:
            out["speakers"] = self.speakers.to_dict()
            out["utterance_speakers"] = {u.id: u.speaker for u in list(self.train_utterances) + list(self.test_utterances)}
        return out


def screened_splits(cfg, log: Callable[[str], None] = print, *, findings: bool = True) -> Splits:
    """The screened features of a config's training and test splits, for the trainers that need no labels
    (the frame-level kinds; the HMM recipe screens inside :class:`torchlip.system.recipe.Trainer`).

    ``cfg``: a :class:`torchlip.config.Config` (``[corpus]`` root, layout, ``test_glob``, ``max_utterances``,
    the screening keys; ``[features]``). Opens the corpus, splits it by ``test_glob``, computes or reads the
    cached features (:class:`torchlip.corpus.FeatureCache`) and screens both splits (:func:`screen_features`),
    logging one summary per split (``findings=False``: only the feature count line, for a caller that has
    logged them already); raises :class:`ScreenError` when too few training utterances are usable.
    """
    import time

    from torchlip.corpus.cache import FeatureCache
    from torchlip.corpus.readers import open_corpora

    roots = tuple(str(r) for r in cfg.corpus.roots)
    corpus = open_corpora(roots or [cfg.corpus.root], cfg.corpus.layout or None)
    if not cfg.corpus.test_glob:
        raise ValueError(f"{cfg.source}: [corpus] test_glob: name the held-out utterances (e.g. [\"vtl013?\"])")
    train_c, test_c = corpus.split(cfg.corpus.test_glob)
    if cfg.corpus.max_utterances > 0:  # per folder when several are pooled
        folder = getattr(corpus, "folders", None) or {u.id: "" for u in train_c}
        kept, n = [], {}
        for u in train_c:
            n[folder[u.id]] = n.get(folder[u.id], 0) + 1
            if n[folder[u.id]] <= cfg.corpus.max_utterances:
                kept.append(u)
        train_c = Corpus(train_c.name, train_c.root, kept, train_c.layout)
    fc = cfg.features.feature_config()
    policy = cfg.corpus.screen_policy(fc.tolerance)
    cache = FeatureCache(cfg.features.cache, fc)
    t0 = time.perf_counter()
    train_f, train_r = screen_features(train_c, cache.get, policy, split="train")
    test_f, test_r = screen_features(test_c, cache.get, policy, split="test")
    for r in (train_r, test_r):
        if r.findings and findings:
            log(r.summary())
    train_r.require(policy, str(corpus.root))
    log(f"features: {len(train_f)} training + {len(test_f)} test utterances of {corpus.name} "
        f"({cache.hits} cached, {cache.misses} computed, {time.perf_counter() - t0:.1f}s)")
    splits = Splits(corpus, train_c, test_c, fc, train_f, test_f, {"train": train_r.to_dict(), "test": test_r.to_dict()},
                    str(roots[0] if roots else cfg.corpus.root), cfg.corpus.layout, tuple(cfg.corpus.test_glob), roots)
    mode = getattr(cfg.corpus, "speaker_norm", "auto")
    if mode == "speaker" or (mode == "auto" and len({u.speaker for u in train_c}) > 1):
        from torchlip.corpus.speakers import normalize_splits

        normalize_splits(splits, list(cfg.features.motion), log)
    return splits
