"""``[joint]``: the joint-density GMM / ergodic joint HMM lip model (read by :func:`torchlip.config.load_config`).

Every key has a default; the ``stem-e2va`` recipe (``torchlip/recipes/stem-e2va.toml``) documents each one. The
config loader (:meth:`torchlip.config.Section.from_dict`) checks the types against the defaults and rejects unknown
keys; :meth:`JointConfig.validate` checks the values.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from torchlip.config import Section

__all__ = ["JointConfig", "TRANSITIONS", "MIXTURE"]

TRANSITIONS = ("none", "ergodic")
NORMALIZE = ("none", "utterance")
MIXTURE = ("weighted", "em")
REFINE_PARAMETERS = ("means", "variances", "regression")  # torchlip.joint.refine.PARAMETERS


@dataclass
class JointConfig(Section):
    # speech input z: standardised statics (mel-cepstra + energy, interpolated log F0, voicing) with context, PCA
    context: int = 5  # +-frames stacked around each frame
    context_stride: int = 1  # frames between the stacked frames (the window spans +-context * context_stride)
    pca: int = 40  # principal components of the stacked, standardised frames (whitened)
    normalize: str = "none"  # "utterance": each utterance's mean taken out of its cepstra, energy and log F0
    position: int = 0  # > 0: frames to the next / since the last voiced frame (clipped at this) as two more statics
    # the mixture on [z; y], y = lips static + delta + delta-delta (standardised)
    components: int = 32
    covariance_floor: float = 1e-3  # added to every covariance diagonal (standardised units; sklearn's reg_covar)
    iterations: int = 200  # at most this many EM iterations
    tolerance: float = 1e-3  # stop when the mean log-likelihood per frame gains less than this
    kmeans_iterations: int = 50  # Lloyd iterations after the k-means++ seeding
    seed: int = 0  # k-means++ seeding
    # HMM form
    transitions: str = "none"  # none: per-frame posteriors P(m | z_t); ergodic: forward-backward over the states
    hmm_iterations: int = 5  # Baum-Welch iterations after the GMM EM (transitions = "ergodic")
    hmm_emissions: bool = False  # Baum-Welch re-estimates the emission Gaussians too
    transition_floor: float = 1e-5  # floor of every transition probability (kept ergodic)
    # minimum generation error refinement of the conditionals (torchlip.joint.refine), after the ML training
    refine_epochs: int = 0  # full-batch Adam steps through MLPG (0: the ML mixture as it is)
    refine_lr: float = 0.01
    # which conditionals are refined: "means" (mu^y_m), "variances" (diag D_m, by scales), "regression" (A_m)
    refine_parameters: list = field(default_factory=lambda: ["means", "variances", "regression"])
    # generation
    mixture: str = "weighted"  # weighted: MLPG of the posterior-weighted statistics; em: MLPG over the mixture by EM
    em_iterations: int = 10  # mixture = "em"
    global_variance: bool = True  # MLPG with the training utterances' global variance (mlpg_gv)
    gv_weight: float = 1.0
    gv_iterations: int = 20
    threads: int = 1  # torch intra-op threads while training and synthesising (0: leave as set)

    def validate(self) -> None:
        def need(cond: bool, key: str, msg: str) -> None:
            if not cond:
                raise ValueError(f"{key} = {getattr(self, key)!r}: {msg}")

        need(self.context >= 0, "context", "must be >= 0")
        need(self.context_stride >= 1, "context_stride", "must be >= 1")
        need(self.pca >= 1, "pca", "must be >= 1")
        need(self.position >= 0, "position", "must be >= 0 (0: off)")
        need(self.components >= 1, "components", "must be >= 1")
        need(0.0 < self.covariance_floor < 1.0, "covariance_floor", "must be in (0, 1)")
        need(self.iterations >= 1, "iterations", "must be >= 1")
        need(self.tolerance >= 0.0, "tolerance", "must be >= 0")
        need(self.kmeans_iterations >= 1, "kmeans_iterations", "must be >= 1")
        need(self.transitions in TRANSITIONS, "transitions", f"expected one of {list(TRANSITIONS)}")
        need(self.normalize in NORMALIZE, "normalize", f"expected one of {list(NORMALIZE)}")
        need(self.hmm_iterations >= 0, "hmm_iterations", "must be >= 0")
        need(0.0 < self.transition_floor < 0.1, "transition_floor", "must be in (0, 0.1)")
        need(self.refine_epochs >= 0, "refine_epochs", "must be >= 0")
        need(self.refine_lr > 0.0, "refine_lr", "must be > 0")
        need(bool(self.refine_parameters) and set(self.refine_parameters) <= set(REFINE_PARAMETERS),
             "refine_parameters", f"expected a non-empty subset of {list(REFINE_PARAMETERS)}")
        need(self.mixture in MIXTURE, "mixture", f"expected one of {list(MIXTURE)}")
        need(self.em_iterations >= 1, "em_iterations", "must be >= 1")
        need(self.gv_weight >= 0.0, "gv_weight", "must be >= 0")
        need(self.gv_iterations >= 0, "gv_iterations", "must be >= 0")
        need(self.threads >= 0, "threads", "must be >= 0")
