"""Data-driven motion units for corpora without phone labels (e.g. STEM-E2VA).

:class:`MotionUnits` discovers ``K`` lip-motion units from lip features alone:

1. frames (static + delta lip features, standardised over the corpus) are clustered with k-means++ /
   Lloyd iterations (torch, seeded);
2. the clusters seed a hidden semi-Markov-like HMM: unit ``k`` is a left-to-right chain of
   ``states_per_unit`` states sharing one diagonal Gaussian ``N(mu_k, diag(s_k^2))`` (so a unit lasts at
   least ``states_per_unit`` frames), with unit-to-unit transition probabilities;
3. hard-EM (segmental k-means): Viterbi re-segmentation of every utterance
   (:func:`torchlip.functional.viterbi`), then means, variances, self-loop and unit transition
   probabilities re-estimated from the segmentation, until it no longer changes.

Units are numbered by increasing mean mouth opening (unit 0 is the most closed), so results are stable
across runs and comparable across ``K``; with ``K = 2`` they approximate ``2vis``, which
:func:`two_vis_from_opening` also derives directly from mouth opening (a two-means threshold).
Invalid (masked) frames carry no evidence: their emission log-likelihood is 0 for every unit.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import torch

from torchlip.corpus.labels import Segment, segments_from_frames

__all__ = ["two_vis_from_opening", "kmeans", "MotionUnits"]


def _two_means_1d(x: torch.Tensor, iters: int = 50) -> tuple[float, float]:
    lo, hi = torch.quantile(x, 0.1).item(), torch.quantile(x, 0.9).item()
    for _ in range(iters):
        thr = 0.5 * (lo + hi)
        a, b = x[x <= thr], x[x > thr]
        if len(a) == 0 or len(b) == 0:
            break
        nlo, nhi = a.mean().item(), b.mean().item()
        if abs(nlo - lo) < 1e-9 and abs(nhi - hi) < 1e-9:
            break
        lo, hi = nlo, nhi
    return lo, hi


def two_vis_from_opening(
    opening: torch.Tensor, valid: Optional[torch.Tensor] = None, threshold: Optional[float] = None
) -> tuple[torch.Tensor, float]:
    """``2vis`` from mouth opening ``(..., T)``: 1 (open) where ``opening > threshold``, else 0 (closed).

    ``threshold`` defaults to the midpoint of the two cluster means of a 1-D two-means over the valid
    frames (over all leading dims together, so one threshold per speaker when given a speaker's data).
    Returns ``(labels (..., T) long, threshold)``.
    """
    x = opening.detach().double()
    sel = x[valid.bool()] if valid is not None else x.reshape(-1)
    if threshold is None:
        if sel.numel() < 2:
            raise ValueError("two_vis_from_opening: need at least two valid frames to set a threshold")
        lo, hi = _two_means_1d(sel)
        threshold = 0.5 * (lo + hi)
    return (x > threshold).long(), float(threshold)


def kmeans(x: torch.Tensor, k: int, iters: int = 50, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """k-means++ initialisation + Lloyd iterations on ``x`` ``(N, D)``; returns ``(centres (k, D), labels (N,))``."""
    n = x.shape[0]
    if n < k:
        raise ValueError(f"kmeans: {n} points for {k} clusters")
    g = torch.Generator().manual_seed(seed)
    centres = [x[torch.randint(n, (1,), generator=g)].squeeze(0)]
    d2 = ((x - centres[0]) ** 2).sum(-1)
    for _ in range(1, k):
        p = d2 / d2.sum() if d2.sum() > 0 else torch.full_like(d2, 1.0 / n)
        i = torch.multinomial(p, 1, generator=g)
        centres.append(x[i].squeeze(0))
        d2 = torch.minimum(d2, ((x - centres[-1]) ** 2).sum(-1))
    c = torch.stack(centres)
    labels = torch.zeros(n, dtype=torch.long)
    for it in range(iters):
        new = torch.cdist(x, c).argmin(-1)
        if it > 0 and torch.equal(new, labels):
            break
        labels = new
        for j in range(k):
            m = labels == j
            if m.any():
                c[j] = x[m].mean(0)
    return c, labels


class MotionUnits:
    """K data-driven lip-motion units (see the module docstring).

    ``fit(features, valid)`` with a list of ``(T_i, D)`` lip-feature tensors (e.g. ``[opening, width]`` with
    deltas, as :func:`torchlip.features.lip_features` gives) and optional ``(T_i,)`` masks; then
    ``predict(x, valid) -> (T,)`` unit indices and ``segments(...)`` labelled ``mu0 .. mu{K-1}``.
    """

    def __init__(self, n_units: int, states_per_unit: int = 2, n_iter: int = 10, seed: int = 0, min_std: float = 1e-2):
        if n_units < 1:
            raise ValueError("n_units must be >= 1")
        self.K, self.n, self.n_iter, self.seed, self.min_std = int(n_units), int(states_per_unit), int(n_iter), seed, min_std
        self.mean = self.std = None
        self.mu = self.sd = None
        self.stay = None  # (K,) self-loop probability per state
        self.trans = None  # (K, K) unit-to-unit, zero diagonal

    @property
    def names(self) -> list[str]:
        return [f"mu{k}" for k in range(self.K)]

    # -------------------------------------------------------------------------------------- helpers
    def _norm(self, x):
        return (x.double() - self.mean) / self.std

    def _log_emissions(self, z, valid):
        ll = -0.5 * (((z[:, None, :] - self.mu) / self.sd) ** 2 + 2 * torch.log(self.sd) + math.log(2 * math.pi)).sum(-1)
        if valid is not None:
            ll = torch.where(valid[:, None].bool(), ll, torch.zeros_like(ll))
        return ll.repeat_interleave(self.n, dim=-1)  # (T, K*n)

    def _log_transitions(self):
        K, n = self.K, self.n
        S = K * n
        A = torch.full((S, S), -math.inf, dtype=torch.float64)
        ls, lm = torch.log(self.stay), torch.log1p(-self.stay)
        for k in range(K):
            for j in range(n):
                s = k * n + j
                A[s, s] = ls[k]
                if j + 1 < n:
                    A[s, s + 1] = lm[k]
                else:
                    for k2 in range(K):
                        if k2 != k:
                            A[s, k2 * n] = lm[k] + torch.log(self.trans[k, k2])
                    if K == 1:
                        A[s, s] = 0.0
        init = torch.full((S,), -math.inf, dtype=torch.float64)
        init[:: n] = -math.log(K)
        return A, init

    def _decode(self, zs, valids):
        from torchlip.functional.hmm import viterbi

        A, init = self._log_transitions()
        T = max(z.shape[0] for z in zs)
        S = self.K * self.n
        em = torch.zeros(len(zs), T, S, dtype=torch.float64)
        for i, (z, v) in enumerate(zip(zs, valids)):
            em[i, : z.shape[0]] = self._log_emissions(z, v)
        lengths = torch.tensor([z.shape[0] for z in zs])
        paths = viterbi(em, A, init, lengths).paths
        return [paths[i, : zs[i].shape[0]] // self.n for i in range(len(zs))]

    def _estimate(self, zs, valids, units):
        K, D = self.K, zs[0].shape[-1]
        z = torch.cat(zs)
        v = torch.cat([vv.bool() for vv in valids])
        u = torch.cat(units)
        for k in range(K):
            m = (u == k) & v
            if int(m.sum()) >= 2:
                self.mu[k] = z[m].mean(0)
                self.sd[k] = z[m].std(0, unbiased=False).clamp_min(self.min_std)
        counts = torch.ones(K, K, dtype=torch.float64)  # add-one smoothing
        counts.fill_diagonal_(0)
        frames = torch.zeros(K, dtype=torch.float64)
        segs = torch.zeros(K, dtype=torch.float64)
        for uu in units:
            frames += torch.bincount(uu, minlength=K).double()
            change = torch.nonzero(uu[1:] != uu[:-1]).reshape(-1)
            starts = torch.cat([uu[:1], uu[1:][change]])
            segs += torch.bincount(starts, minlength=K).double()
            if len(change):
                a, b = uu[change], uu[change + 1]
                counts.index_put_((a, b), torch.ones(len(a), dtype=torch.float64), accumulate=True)
        self.trans = counts / counts.sum(-1, keepdim=True)
        per_state = (frames / segs.clamp_min(1) / self.n).clamp_min(1.0)
        self.stay = (1 - 1 / per_state).clamp(0.05, 0.99)

    # -------------------------------------------------------------------------------------- API
    def fit(self, features: Sequence[torch.Tensor], valid: Optional[Sequence[torch.Tensor]] = None) -> "MotionUnits":
        if not features:
            raise ValueError("MotionUnits.fit: no utterances")
        valids = [torch.ones(f.shape[0], dtype=torch.bool) for f in features] if valid is None else [v.bool() for v in valid]
        allx = torch.cat([f.double()[v] for f, v in zip(features, valids)])
        if allx.shape[0] < self.K * 4:
            raise ValueError(f"MotionUnits.fit: {allx.shape[0]} valid frames are too few for {self.K} units")
        if not torch.isfinite(allx).all():
            raise ValueError("MotionUnits.fit: non-finite lip features")
        self.mean = allx.mean(0)
        self.std = allx.std(0, unbiased=False).clamp_min(1e-8)
        zall = self._norm(allx)
        sub = zall
        if sub.shape[0] > 20000:
            g = torch.Generator().manual_seed(self.seed)
            sub = sub[torch.randperm(sub.shape[0], generator=g)[:20000]]
        c, lab = kmeans(sub, self.K, seed=self.seed)
        order = torch.argsort(c[:, 0])  # by mean opening
        self.mu = c[order].clone()
        self.sd = torch.stack([sub[lab == order[k]].std(0, unbiased=False) if (lab == order[k]).sum() > 1
                               else torch.ones(sub.shape[1], dtype=torch.float64) for k in range(self.K)]).clamp_min(self.min_std)
        self.stay = torch.full((self.K,), 0.7, dtype=torch.float64)
        self.trans = torch.full((self.K, self.K), 1.0 / max(1, self.K - 1), dtype=torch.float64)
        self.trans.fill_diagonal_(0)
        if self.K == 1:
            self.trans = torch.ones(1, 1, dtype=torch.float64)
        zs = [self._norm(f) for f in features]
        zs = [torch.where(v[:, None], z, torch.zeros_like(z)) for z, v in zip(zs, valids)]
        units = None
        self.n_iter_run = 0
        for _ in range(self.n_iter):
            new = self._decode(zs, valids)
            self.n_iter_run += 1
            if units is not None and all(torch.equal(a, b) for a, b in zip(units, new)):
                break
            units = new
            self._estimate(zs, valids, units)
        # keep units ordered by opening after re-estimation
        order = torch.argsort(self.mu[:, 0])
        if not torch.equal(order, torch.arange(self.K)):
            inv = torch.argsort(order)
            self.mu, self.sd, self.stay = self.mu[order], self.sd[order], self.stay[order]
            self.trans = self.trans[order][:, order]
        return self

    def predict(self, x: torch.Tensor, valid: Optional[torch.Tensor] = None) -> torch.Tensor:
        """``(T, D) -> (T,)`` unit index per frame (Viterbi)."""
        if self.mu is None:
            raise RuntimeError("MotionUnits: call fit() first")
        v = torch.ones(x.shape[0], dtype=torch.bool) if valid is None else valid.bool()
        z = torch.where(v[:, None], self._norm(x), torch.zeros_like(x, dtype=torch.float64))
        return self._decode([z], [v])[0]

    def segments(self, x: torch.Tensor, valid: Optional[torch.Tensor] = None, frame_shift: float = 0.01) -> list[Segment]:
        """Run-length :class:`~torchlip.corpus.labels.Segment` s labelled ``mu<k>``."""
        u = self.predict(x, valid)
        return segments_from_frames([self.names[i] for i in u.tolist()], frame_shift)

    def state_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("mean", "std", "mu", "sd", "stay", "trans")}
