"""torchlip: speech-driven lip motion with multi-stream trajectory HMMs in PyTorch.

Layout: :mod:`torchlip.functional` holds pure tensor functions (MLPG, HMM recursions, ...);
the modules here hold parameters and configuration and call them. The pipeline, one package each:
:mod:`torchlip.features` (the front end: :class:`~torchlip.features.FeatureConfig`, waveform → speech
streams, markers → lip features), :mod:`torchlip.corpus` (readers, the feature cache, per-utterance
screening), :mod:`torchlip.units`, :mod:`torchlip.hmm` (the HMM engine, decision trees),
:mod:`torchlip.synthesis` (one interface of every trained model), :mod:`torchlip.animation` (skinning, rig,
exports), :mod:`torchlip.evaluation`. The model kinds, one package each, registered in :mod:`torchlip.kinds`:
:mod:`torchlip.system` (the seed's HTS-style HMM recipe), :mod:`torchlip.joint` (the joint-density trajectory
HMM), :mod:`torchlip.nn` (the neural lip models), :mod:`torchlip.ensemble`; their recipes are
:mod:`torchlip.recipes`. ``train.py`` and ``evaluate.py`` are :mod:`torchlip.training` (:func:`train`,
:func:`fit`) and :mod:`torchlip.evaluation.cli`.
"""

from torchlip import functional
from torchlip.windows import DELTA_WINDOWS, Window
from torchlip.mlpg import MLPG, MLPGWithGV

__version__ = "0.1.0"

__all__ = ["functional", "DELTA_WINDOWS", "Window", "MLPG", "MLPGWithGV", "__version__"]

from torchlip import hmm
from torchlip.hmm import GaussianMixturePool, HMMSet, MSDPool, MultiStreamHMM

__all__ += ["hmm", "GaussianMixturePool", "HMMSet", "MSDPool", "MultiStreamHMM"]

from torchlip import animation
from torchlip.animation import LipRig, Skinning

__all__ += ["animation", "LipRig", "Skinning"]

from torchlip import corpus, features, units
from torchlip.features import FrontEnd, LipFeatureExtractor, MeanVarianceNorm, PitchTracker, SpeechFeatures
from torchlip.corpus import Corpus, FeatureCache, FeatureConfig, Utterance, open_corpus
from torchlip.units import MotionUnits

__all__ += [
    "corpus", "features", "units",
    "FrontEnd", "LipFeatureExtractor", "MeanVarianceNorm", "PitchTracker", "SpeechFeatures",
    "Corpus", "FeatureCache", "FeatureConfig", "Utterance", "open_corpus", "MotionUnits",
]

from torchlip.synthesis import FrameSynthesizer, LipSynthesizer, Synthesis

__all__ += ["FrameSynthesizer", "LipSynthesizer", "Synthesis"]

from torchlip.config import Config, load_config
from torchlip.kinds import ModelKind, get_kind, register_kind
from torchlip.training import fit, train

__all__ += ["Config", "load_config", "ModelKind", "get_kind", "register_kind", "fit", "train"]

from torchlip import nn
from torchlip.nn import NeuralLipModel

__all__ += ["nn", "NeuralLipModel"]

_STREAMING = ("LipStream", "StreamFrames", "StreamLags", "NotStreamableError")


def stream(model, sample_rate: int = 16000, lookahead=0.1, **kwargs):
    """A streaming synthesizer of ``model`` (a loaded synthesizer or a model folder): ``push(samples)`` and
    ``flush()`` give lip frames with a fixed latency (:func:`torchlip.streaming.stream`)."""
    from torchlip.streaming import stream as _stream

    return _stream(model, sample_rate, lookahead, **kwargs)


def __getattr__(name):  # the streaming classes, imported when first used
    if name in _STREAMING:
        import torchlip.streaming as _s

        return getattr(_s, name)
    raise AttributeError(f"module 'torchlip' has no attribute {name!r}")


__all__ += ["stream", *_STREAMING]


def adapt(model_dir, data, out, **kwargs):
    """Adapt a model trained on several speakers to the speaker of the corpus folder ``data``, written to ``out``
    (``train.py --adapt``; :func:`torchlip.adaptation.adapt`: ``tau``, ``iterations``, ``epochs``, ``lr_factor``)."""
    from torchlip.adaptation import adapt as _adapt

    return _adapt(model_dir, data, out, **kwargs)


__all__ += ["adapt"]
