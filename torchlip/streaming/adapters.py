r"""Per-kind streaming: what each model kind does with the front end's frames, frame by frame.

:func:`adapter_for` maps a loaded synthesizer to its adapter, or raises :class:`NotStreamableError` saying why
the kind (or this model's configuration) cannot stream. An adapter has ``push(StaticFrames) → (m, D)``
float64 lip frames, ``flush()``, and ``lag_frames`` (the frames of lookahead its stages use beyond the front
end's). Every stage is frame-deterministic: frame ``t``'s value depends only on the frames up to ``t`` plus
the stage's lag (or on the end of the input, at the flush), never on how the audio was cut into blocks.

* ``joint`` (:class:`JointAdapter`): the speech statics of :func:`torchlip.joint.model.speech_statics` (log F0
  over unvoiced frames interpolated when the next voiced frame is within ``interp`` frames, else held at the
  last voiced value, or at the training mean before the first one), ``±context`` stacked frames (past the
  ``context`` lag, the last frame in is repeated, as at the end of an utterance), PCA, the component
  posteriors (per frame, or fixed-lag forward-backward for the ergodic HMM:
  :mod:`~torchlip.streaming.posteriors`), the conditional statistics and sliding-window MLPG with running
  global variance (:mod:`~torchlip.streaming.mlpg`).
* ``ensemble`` (:class:`EnsembleAdapter`): every member adapter on the same frames, fused per frame with the
  ensemble's weights; ``spread = "gv"`` / ``"members"`` rescale the fused mean with running statistics
  (:class:`~torchlip.streaming.mlpg.RunningScale`), ``fuse_trajectories`` itself when the whole utterance
  is in view before the first frame. An ensemble streams when all its members do.
* ``neural`` (:class:`~torchlip.streaming.neural.NeuralAdapter`): a unidirectional GRU/LSTM with a bounded
  lookahead, its state carried from block to block (:mod:`torchlip.streaming.neural`). The bidirectional
  recurrent and conformer encoders read the whole input for every output, and ``hmm`` recognises units over
  the whole utterance: those raise :class:`NotStreamableError`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional

import numpy as np
import torch
from torchlip.streaming.frontend import StaticFrames
from torchlip.streaming.mlpg import RunningScale, SlidingMLPG
from torchlip.streaming.posteriors import FixedLagPosteriors

__all__ = ["NotStreamableError", "StageLags", "JointAdapter", "EnsembleAdapter", "adapter_for", "check_streamable"]

_F64 = torch.float64


class NotStreamableError(ValueError):
    """A model (kind or configuration) that cannot be run as a stream; the message says why."""


@dataclass(frozen=True)
class StageLags:
    """Frames of lookahead per stage after the front end (see :func:`torchlip.streaming.stream.allocate_lags`)."""

    interp: int = 0
    context: int = 0
    smoothing: int = 0
    mlpg: int = 0
    tail: int = 0  # frames past the MLPG window's end that repeat its last statistics (0: the rows are cut)

    @property
    def total(self) -> int:
        return self.interp + self.context + self.smoothing + self.mlpg


_EMPTY = StaticFrames(np.zeros((0, 0), np.float32), np.zeros(0, np.float32), np.zeros(0, bool))


class JointAdapter:
    """The ``joint`` kind frame by frame (module docstring). NumPy float64 inside: the per-frame arrays are small,
    so the cost of a tensor operation would be its call, not its arithmetic."""

    kind = "joint"

    @staticmethod
    def check(synth) -> None:
        cfg = synth.model.config
        if cfg.normalize != "none":
            raise NotStreamableError(f"a joint model with [joint] normalize = {cfg.normalize!r} cannot stream: it "
                                     "subtracts each utterance's mean, which needs the whole utterance")
        if cfg.position > 0:
            raise NotStreamableError("a joint model with [joint] position > 0 cannot stream: the frames to the next "
                                     "voiced frame reach up to `position` frames into the future")
        if cfg.mixture != "weighted":
            raise NotStreamableError(f"a joint model with [joint] mixture = {cfg.mixture!r} cannot stream: its EM "
                                     "over the mixture is solved over the whole utterance")

    def __init__(self, synth, lags: StageLags, carry: Optional[dict] = None):
        import math

        self.check(synth)
        self.synth, self.model, self.lags = synth, synth.model, lags
        m, cfg = self.model, self.model.config
        npy = lambda t: np.asarray(t.detach().to(_F64)).copy()  # noqa: E731
        self.nc = synth.feature_config.n_ceps
        self.D = m.n_static
        self.C, self.stride = cfg.context, cfg.context_stride
        self.reach = self.C * self.stride
        self.ctx_lag = min(lags.context, self.reach)
        self.in_mean, self.in_std = npy(m.in_mean), npy(m.in_std)
        self.pca_mean, self.pca_t, self.pca_scale = npy(m.pca_mean), npy(m.pca_components).T.copy(), npy(m.pca_scale)
        c = m.conditional
        self.z_means, self.U = npy(c.z_means), npy(c.z_precision_cholesky)
        self.log_norm = np.log(np.diagonal(self.U, axis1=-2, axis2=-1)).sum(-1) - 0.5 * cfg.pca * math.log(2 * math.pi)
        self.A_t, self.y_means = npy(c.regression).transpose(0, 2, 1).copy(), npy(c.y_means)
        self.var_diag = np.diagonal(npy(c.covariances), axis1=-2, axis2=-1) * npy(m.out_std) ** 2  # (M, K*D)
        self.prec = 1.0 / self.var_diag
        self.out_mean, self.out_std = npy(m.out_mean), npy(m.out_std)
        self.log_weights = npy(m.log_weights)
        self.lf0_fallback = float(self.in_mean[self.nc + 1])
        # statics stage
        self._pend: List[tuple] = []  # (frame, ceps, lf0 or None)
        self._n_in = 0
        self._prev_voiced = None  # (frame, lf0) of the last voiced frame before the pending ones
        # context stage: standardised statics from frame _xs_start
        self._xs = np.zeros((0, m.n_inputs))
        self._xs_start = 0
        self._n_x = 0
        self._n_z = 0
        self._fb = FixedLagPosteriors(m.log_transitions, m.log_initial, lags.smoothing) if synth.transitions == "ergodic" else None
        self._z = np.zeros((0, cfg.pca))  # z of the frames whose posteriors are pending
        gv = None
        if synth.global_variance and cfg.gv_weight > 0:
            gv = (m.gv_mean, 1.0 / m.gv_variance, cfg.gv_weight, cfg.gv_iterations)
        # the MLPG window's future: cut (tail 0) or, for the ergodic HMM, `tail` frames of the statistics its
        # transitions predict from the last posterior (the components' marginal lips Gaussians, no speech yet)
        self._post_hist: List[np.ndarray] = []
        self._post_start = 0
        tail = None
        if lags.tail and self._fb is not None:
            F = m.covariances.shape[-1]
            P = cfg.pca
            self.marg_mean = npy(m.means)[:, P:] * self.out_std + self.out_mean  # (M, K*D)
            self.marg_prec = 1.0 / (np.diagonal(npy(m.covariances)[:, P:, P:], axis1=-2, axis2=-1) * self.out_std ** 2)
            A = np.exp(npy(m.log_transitions))
            self.trans_powers = np.stack([np.linalg.matrix_power(A, k) for k in range(1, int(lags.tail) + 1)])
            tail = self._predicted_tail
            del F
        self._mlpg = SlidingMLPG(self.D, m.windows, lags.mlpg, gv, tail=tail, scale=(carry or {}).get("gv"))

    def _predicted_tail(self, b: int):
        """``(mean, precision)`` ``(tail, K*D)``: the mixture statistics of frames ``b+1 .. b+tail`` under the
        component weights ``γ_b Aᵏ`` the HMM predicts from frame ``b``'s posterior."""
        i = b - self._post_start
        if not 0 <= i < len(self._post_hist):  # the windows' ends b only move forward (SlidingMLPG.push)
            raise RuntimeError(f"posterior of frame {b} is not held (frames {self._post_start}.."
                               f"{self._post_start + len(self._post_hist) - 1})")
        g = self._post_hist[i] @ self.trans_powers  # (tail, M): γ_b A, γ_b A², ...
        if i > 64:  # frames before b are never asked for again
            del self._post_hist[:i]
            self._post_start += i
        pbar = g @ self.marg_prec
        return (g @ (self.marg_prec * self.marg_mean)) / pbar, pbar

    def statistics(self) -> dict:
        """The running statistics a new utterance of the same session carries on with (:meth:`LipStream.reset`)."""
        return {"gv": self._mlpg.scale} if self._mlpg.scale is not None else {}

    @property
    def lag_frames(self) -> int:
        return self.lags.interp + self.ctx_lag + (self.lags.smoothing if self._fb is not None else 0) + self.lags.mlpg

    # ------------------------------------------------------------------------------------------------ statics

    def _statics(self, f: StaticFrames, final: bool) -> np.ndarray:
        voiced = f.voiced.tolist()
        lf0 = np.log(np.maximum(np.where(f.voiced, f.f0, np.float32(1.0)), np.float32(1e-6))).tolist()  # float32, as the MSD
        ceps = f.ceps.astype(np.float64)
        for k in range(len(f)):
            self._pend.append((self._n_in, ceps[k], lf0[k] if voiced[k] else None))
            self._n_in += 1
        out = []
        while self._pend:
            t, cep, val = self._pend[0]
            if not final and t + self.lags.interp >= self._n_in:
                break
            if val is None:  # unvoiced: log F0 interpolated as interpolate_unvoiced does, within the lag
                nxt = next(((u, w) for u, _, w in self._pend[1:] if w is not None and u <= t + self.lags.interp), None)
                prv = self._prev_voiced
                if prv is not None and nxt is not None:
                    t0, f0, t1, f1 = float(prv[0]), prv[1], float(nxt[0]), nxt[1]
                    v = f0 + (f1 - f0) * min(max((float(t) - t0) / (t1 - t0), 0.0), 1.0)
                elif prv is not None:
                    v = prv[1]
                elif nxt is not None:
                    v = nxt[1]
                else:  # nothing voiced yet: the training mean (offline: 0 when nothing in the utterance is voiced)
                    v = 0.0 if final else self.lf0_fallback
                flag = 0.0
            else:
                v = val
                self._prev_voiced = (t, val)
                flag = 1.0
            out.append(np.concatenate([cep[: self.nc + 1], [v, flag]]))
            self._pend.pop(0)
        return np.stack(out) if out else np.zeros((0, self.nc + 3))

    # ------------------------------------------------------------------------------------------------ context

    def _context(self, x: np.ndarray, final: bool) -> np.ndarray:
        self._xs = np.concatenate([self._xs, (x - self.in_mean) / self.in_std])
        self._n_x += x.shape[0]
        n = self._n_x
        t1 = n if final else max(self._n_z, n - self.ctx_lag)
        if t1 <= self._n_z:
            return np.zeros((0, self.pca_t.shape[1]))
        t = np.arange(self._n_z, t1)
        offs = np.arange(-self.C, self.C + 1) * self.stride
        hi = np.minimum(t + self.ctx_lag, n - 1)[:, None]  # past the lag, the last frame in is repeated
        idx = np.minimum(np.maximum(t[:, None] + offs[None, :], 0), hi) - self._xs_start
        stacked = self._xs[idx.reshape(-1)].reshape(len(t), -1)
        z = ((stacked - self.pca_mean) @ self.pca_t) / self.pca_scale
        self._n_z = t1
        drop = max(0, t1 - self.reach) - self._xs_start
        if drop > 256:
            self._xs = self._xs[drop:]
            self._xs_start += drop
        return z

    # ------------------------------------------------------------------------------------------------ model

    def _log_densities(self, z: np.ndarray) -> np.ndarray:
        """``log N(z_t; μ_m, Σ_m)`` ``(n, M)``: ``-½ ||U_mᵀ (z - μ_m)||² + Σ log U_m,ii - ½ P log 2π``."""
        d = z[None, :, :] - self.z_means[:, None, :]  # (M, n, P)
        y = np.matmul(d, self.U)  # (M, n, P): U_mᵀ (z - μ_m) as rows
        return (-0.5 * (y * y).sum(-1)).T + self.log_norm

    def _posteriors(self, z: np.ndarray, final: bool, le: Optional[np.ndarray] = None):
        if le is None:
            le = self._log_densities(z) if len(z) else np.zeros((0, self.z_means.shape[0]))
        if self._fb is None:
            lp = le + self.log_weights
            e = np.exp(lp - lp.max(-1, keepdims=True)) if len(lp) else lp
            return (e / e.sum(-1, keepdims=True) if len(lp) else lp), z
        self._z = np.concatenate([self._z, z])
        post = self._fb.push(le)
        if final:
            post = np.concatenate([post, self._fb.flush()])
        zz, self._z = self._z[: len(post)], self._z[len(post):]
        return post, zz

    def _statistics(self, post: np.ndarray, z: np.ndarray):
        """The posterior-weighted MLPG statistics (:func:`torchlip.joint.functional.mixture_statistics` of the
        conditional means and variances, in the data's units)."""
        d = z[None, :, :] - self.z_means[:, None, :]  # (M, n, P)
        means = (self.y_means[:, None, :] + np.matmul(d, self.A_t)) * self.out_std + self.out_mean  # (M, n, Q)
        pbar = post @ self.prec
        mbar = (post.T[:, :, None] * self.prec[:, None, :] * means).sum(0) / pbar
        return mbar, pbar

    def front_key(self) -> bytes:
        """What the statics and context stages depend on: adapters with equal keys compute the same ``z``
        (the members of an ensemble trained on one corpus share the standardisation and the PCA)."""
        parts = [self.in_mean, self.in_std, self.pca_mean, self.pca_t, self.pca_scale,
                 np.array([self.C, self.stride, self.ctx_lag, self.lags.interp, self.nc], dtype=np.float64)]
        return b"".join(np.ascontiguousarray(p).tobytes() for p in parts)

    def front(self, f: StaticFrames, final: bool) -> np.ndarray:
        """Front-end frames → the projected speech ``z`` of the frames that are final."""
        return self._context(self._statics(f, final), final)

    def statistics_of(self, z: np.ndarray, final: bool, le: Optional[np.ndarray] = None):
        """``z`` → the MLPG statistics ``(mean, precision)`` ``(n, K*D)`` of the frames whose posteriors are final
        (``le``: the log densities of ``z``, when computed already)."""
        post, zz = self._posteriors(z, final, le)
        if self._mlpg.tail is not None and len(post):
            self._post_hist.extend(post)  # pruned by _predicted_tail as the windows move on
        if len(post):
            return self._statistics(post, zz)
        KD = len(self.model.windows) * self.D
        return np.zeros((0, KD)), np.zeros((0, KD))

    def back(self, z: np.ndarray, final: bool) -> np.ndarray:
        """``z`` → the trajectory frames that are final (posteriors, statistics, MLPG)."""
        c = self._mlpg.push(*self.statistics_of(z, final))
        if final:
            c = np.concatenate([c, self._mlpg.flush()])
        return c

    def _run(self, f: StaticFrames, final: bool) -> np.ndarray:
        return self.back(self.front(f, final), final)

    def push(self, f: StaticFrames) -> np.ndarray:
        return self._run(f, False)

    def flush(self) -> np.ndarray:
        return self._run(_EMPTY, True)


class EnsembleAdapter:
    """The ``ensemble`` kind frame by frame (module docstring)."""

    kind = "ensemble"

    def __init__(self, synth, lags: StageLags, carry: Optional[dict] = None):
        carry = carry or {}
        self.synth = synth
        self.members = [adapter_for(m, lags, c) for m, c in zip(synth.members, carry.get("members", [None] * len(synth.members)))]
        w = np.asarray(synth.weights, dtype=np.float64)
        self.w = w / w.sum()
        self.spread = synth.spread
        self.D = len(synth.lip_names)
        self._buf = [np.zeros((0, self.D)) for _ in self.members]
        self._emitted = 0
        self._joint = [k for k, m in enumerate(self.members) if isinstance(m, JointAdapter)]
        self._mlpg = self._shared_mlpg(lags, carry.get("mlpg"))
        self._stacked = {}
        if self.spread == "gv":
            self._scale = carry.get("scale") or RunningScale(synth.target_std.double() ** 2)
        elif self.spread == "members":
            self._member_stats = carry.get("member_stats") or [RunningScale(np.ones(self.D), prior=0.0) for _ in self.members]
            self._own = carry.get("own") or RunningScale(np.ones(self.D), prior=0.0)

    def statistics(self) -> dict:
        """The running statistics a new utterance of the same session carries on with."""
        d = {"members": [m.statistics() for m in self.members]}
        if self._mlpg is not None and self._mlpg.scale is not None:
            d["mlpg"] = self._mlpg.scale
        for k in ("_scale", "_member_stats", "_own"):
            if hasattr(self, k):
                d[k.strip("_")] = getattr(self, k)
        return d

    @property
    def lag_frames(self) -> int:
        return max(m.lag_frames for m in self.members)

    def _shared_mlpg(self, lags: StageLags, scale):
        """One sliding MLPG over the joint members' dimensions side by side (every dimension is solved, and
        rescaled for GV, on its own: the same frames as one per member, at a third of the calls), when the
        joint members agree on the windows and the GV settings; else ``None`` (other members run alone)."""
        ms = [self.members[k] for k in self._joint]
        if not ms:
            return None
        first = ms[0]._mlpg
        if any(m._mlpg.windows != first.windows or (m._mlpg.gv is None) != (first.gv is None)
               or (first.gv is not None and tuple(m._mlpg.gv[2:]) != tuple(first.gv[2:])) for m in ms):
            return None
        gv = None
        if first.gv is not None:
            gv = (torch.cat([m._mlpg.gv[0] for m in ms]), torch.cat([m._mlpg.gv[1] for m in ms]), *first.gv[2:])
        if gv is not None and gv[2] <= 0:
            gv = None
        if (gv is None) != (first.scale is None):
            return None
        tail = first.tail
        if callable(tail):  # every member's predicted future, side by side
            def tail(b):
                parts = [m._predicted_tail(b) for m in ms]
                return self._side_by_side([p[0] for p in parts]), self._side_by_side([p[1] for p in parts])
        return SlidingMLPG(self.D * len(ms), first.windows, lags.mlpg, gv, tail=tail, scale=scale)

    def _densities(self, key: bytes, z: np.ndarray) -> dict:
        """The log densities of ``z`` under every member with this ``key``, one product for all their
        components: ``{id(member): (n, M)}``."""
        ms = [self.members[k] for k in self._joint if self.members[k].front_key() == key]
        if key not in self._stacked:
            self._stacked[key] = (np.concatenate([m.z_means for m in ms]), np.concatenate([m.U for m in ms]),
                                  np.concatenate([m.log_norm for m in ms]), np.cumsum([0] + [len(m.z_means) for m in ms]))
        zm, U, ln, cuts = self._stacked[key]
        if not len(z):
            return {}
        d = z[None, :, :] - zm[:, None, :]
        y = np.matmul(d, U)
        le = (-0.5 * (y * y).sum(-1)).T + ln
        return {id(m): le[:, cuts[i]: cuts[i + 1]] for i, m in enumerate(ms)}

    def _side_by_side(self, stats):
        """Member statistics ``[(n, K*D)]`` → ``(n, K * members * D)`` in window-major order."""
        K = len(self.members[self._joint[0]]._mlpg.windows)
        n = stats[0].shape[0]
        return np.concatenate([s.reshape(n, K, self.D) for s in stats], axis=2).reshape(n, K * len(stats) * self.D)

    def _members_spread(self, y: np.ndarray, mean: np.ndarray) -> np.ndarray:
        """``spread = "members"`` with running statistics: the fused mean rescaled, frame by frame, to the
        members' weighted running standard deviation (as ``fuse_trajectories`` does over the utterance)."""
        out = np.empty_like(mean)
        for i in range(mean.shape[0]):
            sds = []
            for k, st in enumerate(self._member_stats):
                st.update(y[k, i])
                sds.append(np.sqrt(st.m2 / st.n))
            target = self.w @ np.stack(sds)
            own_st = self._own
            own_st.update(mean[i])
            own = np.sqrt(own_st.m2 / own_st.n)
            moving = own > np.finfo(np.float64).eps * (1.0 + np.abs(own_st.mean))
            scale = np.where(moving, target / np.where(moving, own, 1.0), 1.0)
            out[i] = own_st.mean + (mean[i] - own_st.mean) * scale
        return out

    def _fuse(self, final: bool) -> np.ndarray:
        n = min(b.shape[0] for b in self._buf)
        y = np.stack([b[:n] for b in self._buf])  # (K, n, D)
        if final and self._emitted == 0 and self.spread != "none":  # the whole utterance in view: the offline fusion
            from torchlip.ensemble.functional import fuse_trajectories

            spread = "target" if self.spread == "gv" else self.spread
            out = fuse_trajectories(torch.from_numpy(y), torch.from_numpy(self.w), spread,
                                    self.synth.target_std.double() if self.spread == "gv" else None).numpy()
        else:
            mean = np.einsum("k,ktd->td", self.w, y)
            if self.spread == "gv":
                out = self._scale.push(mean)
            elif self.spread == "members":
                out = self._members_spread(y, mean)
            else:
                out = mean
        self._buf = [b[n:] for b in self._buf]
        self._emitted += n
        return out

    def _members(self, f: StaticFrames, final: bool) -> None:
        zs = {}  # joint members with the same standardisation and PCA: z once
        if self._mlpg is not None:
            stats = []
            les = {}
            for m in (self.members[k] for k in self._joint):
                key = m.front_key()
                if key not in zs:
                    zs[key] = m.front(f, final)
                    les[key] = self._densities(key, zs[key])
                stats.append(m.statistics_of(zs[key], final, les[key].get(id(m))))
            if len({s[0].shape[0] for s in stats}) != 1:
                raise AssertionError("ensemble: the members' statistics are out of step")
            c = self._mlpg.push(self._side_by_side([s[0] for s in stats]), self._side_by_side([s[1] for s in stats]))
            if final:
                c = np.concatenate([c, self._mlpg.flush()])
            for i, k in enumerate(self._joint):
                self._buf[k] = np.concatenate([self._buf[k], c[:, i * self.D: (i + 1) * self.D]])
            for k, m in enumerate(self.members):
                if k not in self._joint:
                    self._buf[k] = np.concatenate([self._buf[k], m.flush() if final else m.push(f)])
            return
        for k, m in enumerate(self.members):
            if isinstance(m, JointAdapter):
                key = m.front_key()
                if key not in zs:
                    zs[key] = m.front(f, final)
                out = m.back(zs[key], final)
            else:
                out = m.flush() if final else m.push(f)
            self._buf[k] = np.concatenate([self._buf[k], out])

    def push(self, f: StaticFrames) -> np.ndarray:
        self._members(f, False)
        return self._fuse(False)

    def flush(self) -> np.ndarray:
        self._members(_EMPTY, True)
        return self._fuse(True)


def check_streamable(synth) -> None:
    """Raise :class:`NotStreamableError` saying why ``synth`` cannot stream (nothing when it can)."""
    kind = getattr(synth, "kind", "")
    if getattr(synth, "speakers", None) is not None:
        raise NotStreamableError("this model was trained with per-speaker normalisation ([corpus] speaker_norm: "
                                 "model.json corpus.speakers); the stream does not apply the speakers' moments, so "
                                 "its frames would be in the pooled units, not the offline synthesizer's")
    if kind == "joint":
        JointAdapter.check(synth)
    elif kind == "ensemble":
        for m in synth.members:
            check_streamable(m)
    elif kind == "neural":
        from torchlip.streaming.neural import NeuralAdapter

        NeuralAdapter.check(synth)
    elif kind == "hmm":
        raise NotStreamableError("the hmm kind cannot stream: it recognises the unit sequence of the whole "
                                 "utterance before generating lip motion along it")
    else:
        raise NotStreamableError(f"a {kind or type(synth).__name__!r} model cannot stream: only the joint kind, "
                                 "neural models with a unidirectional encoder and ensembles of those can")


def adapter_for(synth, lags: StageLags, carry: Optional[dict] = None):
    """The adapter of a loaded synthesizer (module docstring); :class:`NotStreamableError` where it cannot stream.
    ``carry``: the running statistics of a previous utterance's adapter (its ``statistics()``)."""
    check_streamable(synth)
    if synth.kind == "joint":
        return JointAdapter(synth, lags, carry)
    if synth.kind == "neural":
        from torchlip.streaming.neural import NeuralAdapter

        return NeuralAdapter(synth, lags, carry)
    return EnsembleAdapter(synth, lags, carry)
