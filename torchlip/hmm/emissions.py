"""Pools of tied emitting states for one stream: diagonal-covariance Gaussian mixtures.

A pool holds ``S`` states (after decision-tree tying: the distinct leaves of the stream's tree); it is
evaluated once per batch, ``(B, T, D) -> (B, T, S)``, and composite HMMs index into it; or, for training on a
pool larger than the composite HMMs, each sequence on its own states' entries only, ``(B, T, S_b)``
(:func:`sequence_gmm_log_likelihood`).

Missing observations: a frame whose values are all NaN (e.g. a lip-sensor dropout) is not observed in this
stream; it is marginalised out, ``log b_j = 0`` for every state (so the other streams alone decide the
alignment there), and it adds nothing to the statistics. A partially NaN frame is an error.
"""

from __future__ import annotations

import math
from typing import Optional

import torch
from torch import Tensor, nn

from torchlip.functional.hmm import diag_gmm_log_likelihood

__all__ = ["GaussianMixturePool", "MIN_VARIANCE", "sequence_gmm_log_likelihood"]

#: Absolute variance floor, applied beside the relative (HCompV ``-f``) one: ``floor = max(f * global
#: variance, MIN_VARIANCE)``. A constant feature column (a lip sensor that never moves, a clipped energy) has
#: global variance 0, so the relative floor alone is 0 and a state's variance can collapse to 0: an infinite
#: precision, whose likelihood is ``+inf`` on the constant value and ``-inf`` (``NaN`` in float32 products) a
#: hair away from it. ``1e-10`` is the value the flat start has always clamped the global variance to; it
#: is far below the variance of any real feature in float32 (e.g. 2.5e-6 for delta log F0 at 100 frames/s)
#: and well above float32's resolution of unit-scale values, so it only acts on (near-)constant columns.
MIN_VARIANCE = 1e-10

_LOG_2PI = math.log(2 * math.pi)


def _per_sequence(w: Tensor, states: Tensor) -> Tensor:
    """Pool weights ``(S_pool, M, D)`` -> per-sequence matrices ``(B, D, M S)`` (component-major columns ``m S + i``)."""
    B, S = states.shape
    _, M, D = w.shape
    return w[states].permute(0, 3, 2, 1).reshape(B, D, M * S)


def sequence_gmm_log_likelihood(
    observations: Tensor,
    means: Tensor,
    log_variances: Tensor,
    log_weights: Tensor,
    states: Tensor,
    *,
    return_components: bool = False,
):
    """:func:`~torchlip.functional.hmm.diag_gmm_log_likelihood` with each sequence scored on its own entries.

    Sequence ``b`` is scored on the pool entries ``states[b] (S,)`` only (e.g. those of its composite HMM's
    states, repeats and padding included), with the same expansion as the pool kernel::

        log c_jm + log N_jm(o) = const_jm + o^2 . (-prec_jm / 2) + o . (mu_jm prec_jm)

    as ``B`` products ``(T, D) @ (D, M S)`` of ``o^2`` and of ``o`` (``torch.baddbmm``) added to the
    constants: ``O(B T S M D)`` instead of ``O(B T S_pool M D)``, so the cost per frame does not grow with the
    pool (a tied pool grows with the data). Observations and means are centred on the mean of *all* the pool
    means, and ``const_jm`` / ``prec_jm`` are those of the full pool, gathered: every value is computed from the
    same floats as the full kernel's, which it equals to rounding (the products' blocking differs).

    Shapes: ``observations (B, T, D)``, ``means``/``log_variances (S_pool, M, D)``, ``log_weights (S_pool, M)``,
    ``states (B, S)`` long. Returns ``(B, T, S)``, and with ``return_components`` also ``(B, T, S, M)``
    (a transposed view of ``(B, T, M, S)`` storage). Differentiable in the parameters (through the gathers).
    """
    P, M, D = means.shape
    if observations.dim() != 3 or observations.shape[-1] != D:
        raise ValueError(f"observations: expected shape (B, T, {D}), got {tuple(observations.shape)}")
    B, T, _ = observations.shape
    S = states.shape[1]
    centre = means.detach().reshape(-1, D).mean(0)
    x = observations - centre
    mu = means - centre  # (P, M, D)
    prec = torch.exp(-log_variances)
    const = torch.log_softmax(log_weights, -1) - 0.5 * (D * _LOG_2PI + log_variances.sum(-1) + (mu * mu * prec).sum(-1))
    c0 = const[states].transpose(1, 2).reshape(B, 1, M * S)
    comp = torch.baddbmm(c0, x * x, _per_sequence(-0.5 * prec, states))
    comp = torch.baddbmm(comp, x, _per_sequence(mu * prec, states)).reshape(B, T, M, S)
    if M <= 4:
        out = comp[:, :, 0]
        for m in range(1, M):
            out = torch.logaddexp(out, comp[:, :, m])
    else:
        out = torch.logsumexp(comp, 2)
    return (out, comp.transpose(-1, -2)) if return_components else out


class GaussianMixturePool(nn.Module):
    """``S`` states, each a mixture of ``M`` diagonal-covariance Gaussians over ``D`` dimensions.

    Parameters: ``means (S, M, D)``, ``log_variances (S, M, D)``, ``log_weights (S, M)`` (log mixture weights;
    ``-inf`` marks an unused component). Buffer ``variance_floor (D,)``: absolute floor applied by the M-step
    (set it with :meth:`set_variance_floor`, HCompV ``-f`` style, a fraction of the global variance); the
    M-step never floors below :data:`MIN_VARIANCE`, even where ``variance_floor`` is 0.
    """

    kind = "gmm"

    def __init__(self, num_states: int, num_mixtures: int, dim: int, *, dtype=None, device=None):
        super().__init__()
        if num_states < 1 or num_mixtures < 1 or dim < 1:
            raise ValueError(
                f"num_states, num_mixtures, dim: must be >= 1, got {num_states}, {num_mixtures}, {dim}"
            )
        kw = dict(dtype=dtype, device=device)
        self.means = nn.Parameter(torch.zeros(num_states, num_mixtures, dim, **kw))
        self.log_variances = nn.Parameter(torch.zeros(num_states, num_mixtures, dim, **kw))
        self.log_weights = nn.Parameter(torch.full((num_states, num_mixtures), -math.log(num_mixtures), **kw))
        self.register_buffer("variance_floor", torch.zeros(dim, **kw))

    @property
    def num_states(self) -> int:
        return self.means.shape[0]

    @property
    def num_mixtures(self) -> int:
        return self.means.shape[1]

    @property
    def dim(self) -> int:
        return self.means.shape[2]

    def check_observations(self, name: str, x: Tensor) -> Tensor:
        """Validate ``x (B, T, D)``: a floating tensor with this pool's ``D``; no inf, NaN only as whole missing frames."""
        if not isinstance(x, Tensor) or x.dim() != 3:
            raise ValueError(f"{name}: expected a tensor of shape (B, T, {self.dim})")
        if x.shape[-1] != self.dim:
            raise ValueError(f"{name}: expected feature dimension {self.dim}, got {x.shape[-1]}")
        if not x.dtype.is_floating_point:
            raise ValueError(f"{name}: expected a floating dtype, got {x.dtype}")
        if not bool(torch.isfinite(x.sum())):
            nan = torch.isnan(x)
            if bool(torch.isinf(x).any()):
                raise ValueError(f"{name}: contains inf")
            if bool((nan.any(-1) & ~nan.all(-1)).any()):
                raise ValueError(f"{name}: frame partially NaN (a missing frame must be NaN in every dimension)")
        return x

    @staticmethod
    def missing(observations: Tensor) -> Optional[Tensor]:
        """``(...)`` bool: frames that are not observed (all NaN), or ``None`` when every frame is."""
        if bool(torch.isfinite(observations.sum())):
            return None
        return torch.isnan(observations).all(-1)

    def check_states(self, observations: Tensor, states: Optional[Tensor]) -> Optional[Tensor]:
        """Validate per-sequence pool entries ``states (B, S)`` (long, in ``[0, S_pool)``) for ``observations (B, T, D)``."""
        if states is None:
            return None
        states = torch.as_tensor(states, device=self.means.device)
        if states.dim() != 2 or states.dtype.is_floating_point or states.dtype == torch.bool:
            raise ValueError("states: expected a (B, S) integer tensor of pool entries")
        if observations.dim() != 3 or observations.shape[0] != states.shape[0]:
            raise ValueError(f"states: expected observations (B, T, D) with B = {states.shape[0]}, "
                             f"got {tuple(observations.shape)}")
        if states.numel() and (int(states.min()) < 0 or int(states.max()) >= self.num_states):
            raise ValueError(f"states: ids must be in [0, {self.num_states})")
        return states.long()

    def forward(self, observations: Tensor, *, return_components: bool = False, states: Optional[Tensor] = None):
        """``observations (..., D) -> log b_j(o) (..., S)`` (and ``(..., S, M)`` component terms if asked).

        With ``states (B, S)`` (observations ``(B, T, D)``) each sequence is scored on its own pool entries
        only, ``(B, T, S)`` [, ``(B, T, S, M)``], column ``i`` of sequence ``b`` being entry ``states[b, i]``
        (see :func:`sequence_gmm_log_likelihood`; equal to rounding to the full result gathered at ``states``).
        Missing frames (all NaN) give ``log b_j = 0``, and component terms equal to the log mixture weights.
        """
        if observations.shape[-1] != self.dim:
            raise ValueError(f"observations: expected feature dimension {self.dim}, got {observations.shape[-1]}")
        states = self.check_states(observations, states)
        miss = self.missing(observations)
        x = observations if miss is None else torch.where(miss[..., None], observations.new_zeros(()), observations)
        if states is None:
            out = diag_gmm_log_likelihood(
                x, self.means, self.log_variances, self.log_weights, return_components=return_components
            )
        else:
            out = sequence_gmm_log_likelihood(
                x, self.means, self.log_variances, self.log_weights, states, return_components=return_components
            )
        if miss is None:
            return out
        if return_components:
            ll, comp = out
            lw = torch.log_softmax(self.log_weights, -1).to(comp.dtype)
            lw = lw if states is None else lw[states][:, None]  # (B, 1, S, M)
            return (torch.where(miss[..., None], ll.new_zeros(()), ll),
                    torch.where(miss[..., None, None], lw, comp))
        return torch.where(miss[..., None], out.new_zeros(()), out)

    @torch.no_grad()
    def set_variance_floor(self, global_variance: Tensor, fraction: float = 0.01) -> None:
        """HCompV ``-f``: ``variance_floor = max(fraction * global_variance, MIN_VARIANCE)`` (``(D,)``).

        The absolute :data:`MIN_VARIANCE` keeps the floor positive for a constant column (global variance 0).
        """
        gv = torch.as_tensor(global_variance, dtype=self.variance_floor.dtype, device=self.variance_floor.device)
        if gv.shape != (self.dim,):
            raise ValueError(f"global_variance: expected shape ({self.dim},), got {tuple(gv.shape)}")
        if fraction < 0:
            raise ValueError(f"fraction: must be >= 0, got {fraction}")
        self.variance_floor.copy_((fraction * gv).clamp(min=MIN_VARIANCE))

    @torch.no_grad()
    def flat_start(self, mean: Tensor, variance: Tensor, *, floor_fraction: float = 0.01) -> None:
        """HCompV flat start: every state and component gets the global ``mean (D,)`` and ``variance (D,)``.

        Sets the variance floor (:meth:`set_variance_floor`); a column of global variance 0 (a constant
        feature) starts at the floor instead, ``max(variance, variance_floor)``, so that no state starts
        with an infinite precision (for any other column ``variance > floor`` and nothing changes).
        """
        mean = torch.as_tensor(mean, dtype=self.means.dtype)
        variance = torch.as_tensor(variance, dtype=self.means.dtype)
        if mean.shape != (self.dim,) or variance.shape != (self.dim,):
            raise ValueError(f"mean, variance: expected shape ({self.dim},)")
        if not (torch.isfinite(mean).all() and torch.isfinite(variance).all()) or not (variance >= 0).all():
            raise ValueError("mean, variance: must be finite, variance >= 0")
        self.set_variance_floor(variance, floor_fraction)
        self.means.copy_(mean.expand_as(self.means))
        variance = torch.maximum(variance, self.variance_floor.to(variance.dtype))
        self.log_variances.copy_(torch.log(variance).expand_as(self.log_variances))
        self.log_weights.copy_(torch.full_like(self.log_weights, -math.log(self.num_mixtures)))

    @torch.no_grad()
    def resize_mixtures(self, num_mixtures: int) -> None:
        """Grow the component capacity to ``num_mixtures``; new components are unused (weight 0)."""
        S, M, D = self.means.shape
        if num_mixtures < M:
            raise ValueError(f"num_mixtures: cannot shrink from {M} to {num_mixtures}")
        extra = num_mixtures - M
        if extra == 0:
            return
        self.means = nn.Parameter(torch.cat([self.means, self.means[:, :1].expand(S, extra, D)], 1))
        self.log_variances = nn.Parameter(
            torch.cat([self.log_variances, self.log_variances[:, :1].expand(S, extra, D)], 1)
        )
        self.log_weights = nn.Parameter(
            torch.cat([self.log_weights, self.log_weights.new_full((S, extra), float("-inf"))], 1)
        )
