"""Feature extraction: audio I/O, mel-cepstra + energy, F0 with MSD streams, lip features from markers."""

from torchlip.features.audio import (
    MODEL_SAMPLE_RATE,
    Audio,
    AudioError,
    Resample,
    check_audio,
    load_audio,
    resample,
    save_audio,
)
from torchlip.features.speech import (
    MEL_CEPSTRUM_NAMES,
    SpeechFeatures,
    frame_count,
    frame_energy,
    mel_cepstrum,
    speech_features,
)
from torchlip.features.f0 import (
    MSDStreams,
    Pitch,
    PitchTracker,
    f0_msd_streams,
    gross_pitch_error,
    track_pitch,
    voicing_decision_error,
    yin_difference,
)
from torchlip.features.lips import (
    LengthMismatchError,
    LipFeatureExtractor,
    LipFeatures,
    align_frames,
    fill_gaps,
    lip_features,
    lip_geometry,
    lip_opening,
    lip_protrusion,
    lip_width,
    resample_motion,
    window_mask,
)
from torchlip.features.normalize import MeanVarianceNorm, masked_moments, mean_variance_normalize
from torchlip.features.frontend import FeatureConfig, FrontEnd, SpeechStreams, waveform_features

__all__ = [
    "MODEL_SAMPLE_RATE", "Audio", "AudioError", "Resample", "check_audio", "load_audio", "resample", "save_audio",
    "MEL_CEPSTRUM_NAMES", "SpeechFeatures", "frame_count", "frame_energy", "mel_cepstrum", "speech_features",
    "MSDStreams", "Pitch", "PitchTracker", "f0_msd_streams", "gross_pitch_error", "track_pitch",
    "voicing_decision_error", "yin_difference",
    "LengthMismatchError", "LipFeatureExtractor", "LipFeatures", "align_frames", "fill_gaps", "lip_features",
    "lip_geometry", "lip_opening", "lip_protrusion", "lip_width", "resample_motion", "window_mask",
    "MeanVarianceNorm", "masked_moments", "mean_variance_normalize",
    "FeatureConfig", "FrontEnd", "SpeechStreams", "waveform_features",
]
