"""Corpora: lazy utterances from real recordings (STEM-E2VA, MOCHA-TIMIT, Haskins IEEE, XRMB, generic),
label files (HTK .lab, TextGrid), C3D motion, manifests and a content-keyed feature cache."""

from torchlip.corpus.base import Corpus, CorpusError, LipSpec, Motion, Utterance, file_digest
from torchlip.corpus.labels import (
    HTK_UNITS_PER_SECOND,
    LabelError,
    Segment,
    frame_labels,
    merge_segments,
    read_lab,
    read_textgrid,
    segments_from_frames,
    write_htk_lab,
    write_textgrid,
)
from torchlip.corpus.readers import (
    DEMO_CORPUS,
    open_demo_corpus,
    open_corpus,
    read_generic,
    read_haskins,
    read_mocha,
    read_mocha_ema,
    read_stem_e2va,
    read_xrmb,
    read_xrmb_txy,
)
from torchlip.corpus.c3d import read_c3d, write_c3d
from torchlip.corpus.screen import (Finding, ScreenError, ScreenPolicy, ScreenReport, Splits, judge, screen_features,
                                    screened_splits)
from torchlip.corpus.frames import frame_items
from torchlip.corpus.cache import (CACHE_VERSION, FeatureCache, FeatureConfig, SpeechStreams, UtteranceFeatures,
                                   extract_features, waveform_features)

__all__ = [
    "Corpus", "CorpusError", "LipSpec", "Motion", "Utterance", "file_digest",
    "HTK_UNITS_PER_SECOND", "LabelError", "Segment", "frame_labels", "merge_segments", "read_lab", "read_textgrid",
    "segments_from_frames", "write_htk_lab", "write_textgrid",
    "open_corpus", "read_generic", "read_haskins", "read_mocha", "read_mocha_ema", "read_stem_e2va", "read_xrmb",
    "read_xrmb_txy", "read_c3d", "write_c3d",
    "DEMO_CORPUS", "open_demo_corpus", "SpeechStreams", "waveform_features",
    "Finding", "ScreenError", "ScreenPolicy", "ScreenReport", "judge", "screen_features", "screened_splits",
    "Splits", "frame_items",
    "CACHE_VERSION", "FeatureCache", "FeatureConfig", "UtteranceFeatures", "extract_features",
]
