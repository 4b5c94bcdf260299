"""Label-free trajectory models on the MLPG engine: the joint-density GMM mapping of Toda, Black & Tokuda (2008)
and its HMM form, an ergodic joint HMM whose states are the mixture components.

:mod:`torchlip.joint.functional` holds the maths (float64 EM for a full-covariance GMM, PCA, conditioning,
Baum-Welch statistics); :class:`JointDensityModel` holds the parameters and calls it; :func:`train_joint`
trains it (``[model] kind = "joint"``, ``[joint]``: :class:`JointConfig`); model directories are loaded by
:class:`torchlip.synthesis.LipSynthesizer` (``kind = "joint"``, :class:`JointLipSynthesizer`)."""

from torchlip.joint.config import JointConfig
from torchlip.joint.model import JointDensityModel, JointOutput, speech_statics
from torchlip.joint.synthesizer import JointLipSynthesizer

__all__ = ["JointConfig", "JointDensityModel", "JointLipSynthesizer", "JointOutput", "speech_statics", "train_joint"]


def __getattr__(name):
    if name == "train_joint":
        from torchlip.joint.train import train_joint

        return train_joint
    raise AttributeError(f"module 'torchlip.joint' has no attribute {name!r}")
