"""Prototypes and synthesis-time checks on the real-speech study's models (experiments/real.py), outside the
library; what they gave on the validation split is in the README (*Experiments*, the ensemble's list).

    python experiments/prototypes.py tandem val SEED [MODE ...]   # MODE: static | sd | all (default: all three)
    python experiments/prototypes.py kappa val K [K ...]           # emission scales of the joint HMMs' forward-backward
    python experiments/prototypes.py quantile val                 # the members' distribution instead of their spread
    python experiments/prototypes.py weights val                  # the shipped ensemble's kind weights, at synthesis
    python experiments/prototypes.py presilence test              # what the silence before the speech costs in r
    python experiments/prototypes.py auxiliary val [SEED ...]     # a BiLSTM with the other EMA sensors as extra targets
    python experiments/prototypes.py voices test [quiet | lower]  # the shipped recipe on CXY's voice made quieter / lower
    python experiments/prototypes.py dba val [BAND ...]           # the members averaged after aligning them in time

``tandem``: a joint-density GMM (sklearn, 32 full-covariance components, reg 0.01) whose speech input z is
[PCA-40 of +-5 frames of speech statics; BiLSTM lip predictions (statics, + deltas, + delta-deltas)], converted
with MLPG + GV. The predictions of training utterances are out of fold: three BiLSTMs (configs/bilstm.toml,
seed SEED), each trained on two of three groups of training texts and predicting the third; scored utterances
get the mean of the three. ``kappa``: the ergodic joint HMMs of real.py (joint-floor01-ergodic, seeds 0-2) with
kappa x log p(z_t | m) in the speech-only forward-backward at synthesis, alone and fused with the BiLSTMs (3 + 3).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import real  # noqa: E402


def tandem(split: str, seed: int, modes) -> None:
    import soundfile as sf
    from scipy.special import logsumexp
    from sklearn.decomposition import PCA
    from sklearn.mixture import GaussianMixture

    import torchlip
    from torchlip.ensemble import fuse_trajectories
    from torchlip.functional import mlpg_gv
    from torchlip.windows import DELTA_WINDOWS, apply_windows

    FOLDS = {"val": [["01", "02", "03", "04"], ["05", "06", "07", "08"], ["09", "10", "11"]],
             "test": [["01", "02", "03", "04"], ["05", "06", "07", "08", "09"], ["10", "11", "12", "13"]]}[split]
    score_texts = {"val": ["12", "13"], "test": ["14", "15", "16"]}[split]
    data = real.prepare() if split == "val" else real.STEM
    OUT = real.MODELS / "tandem"
    OUT.mkdir(exist_ok=True)

    def fold_model(k):
        out = OUT / f"{split}-bl-fold{k}-s{seed}"
        if (out / "model.json").exists():
            return out
        held = FOLDS[k] + score_texts  # the scored texts are never trained on
        globs = json.dumps([f"*{t}" for t in held])
        cmd = [real.PY, str(real.ROOT / "train.py"), "--config", str(real.ROOT / "configs/bilstm.toml"), "--out", str(out),
               "--quiet", "--no-eval", "--data", str(data), "--set", f"corpus.test_glob={globs}",
               "--set", 'features.motion=["opening","width"]', "--set", "neural.progress=false", "--set", f"neural.seed={seed}"]
        subprocess.run(cmd, check=True, cwd=real.ROOT, env={**os.environ, "OMP_NUM_THREADS": "1"})
        return out

    synths = [torchlip.LipSynthesizer.load(str(fold_model(k))) for k in range(len(FOLDS))]
    feats = real._gmm_features()
    train_ids, test_ids = real.names(split)
    cache = {}
    def pred(k, n):
        if (k, n) not in cache:
            x, sr = sf.read(str(real.STEM / "wavfiles" / f"{n}.wav"), dtype="float32")
            cache[(k, n)] = synths[k].synth(torch.from_numpy(x if x.ndim == 1 else x[:, 0]), sr).trajectory.detach().double().numpy()
        return cache[(k, n)]
    def tandem(n):
        T = len(feats[n][0])
        if n in train_ids:
            k = [i for i, f in enumerate(FOLDS) if n[-2:] in f][0]
            p = pred(k, n)
        else:
            ps = [pred(k, n) for k in range(len(FOLDS))]
            L = min(len(q) for q in ps); p = np.mean([q[:L] for q in ps], 0)
        if len(p) < T: p = np.concatenate([p, np.repeat(p[-1:], T - len(p), 0)])
        return p[:T]

    tand = {n: tandem(n) for n in train_ids + test_ids}
    sp = np.concatenate([feats[n][0] for n in train_ids]); mu, sd = sp.mean(0), sp.std(0) + 1e-8
    def zspeech(n): return real._context((feats[n][0] - mu) / sd, 5)
    Z = np.concatenate([zspeech(n) for n in train_ids]); pc = PCA(40, random_state=0).fit(Z)
    Zp = pc.transform(Z); zs = Zp.std(0)
    def tfeat(n, mode):
        p = apply_windows(torch.from_numpy(tand[n]), DELTA_WINDOWS).numpy()
        return {"static": p[:, :2], "sd": p[:, :4], "all": p}[mode]
    def yfeat(n): return apply_windows(torch.from_numpy(feats[n][1]), DELTA_WINDOWS).numpy()
    Y = np.concatenate([yfeat(n) for n in train_ids]); ym, ys = Y.mean(0), Y.std(0)
    gv_v = np.stack([feats[n][1].var(0) for n in train_ids]); gv_mean, gv_prec = torch.from_numpy(gv_v.mean(0)), torch.from_numpy(1.0 / gv_v.var(0))

    def run(mode, M=32, tw=1.0):
        if mode == "none":
            zf = lambda n: pc.transform(zspeech(n)) / zs
        else:
            Tt = np.concatenate([tfeat(n, mode) for n in train_ids]); tm, tsd = Tt.mean(0), Tt.std(0)
            zf = lambda n: np.column_stack([pc.transform(zspeech(n)) / zs, tw * (tfeat(n, mode) - tm) / tsd])
        Zt = np.concatenate([zf(n) for n in train_ids]); P = Zt.shape[1]
        J = np.column_stack([Zt, (Y - ym) / ys])
        g = GaussianMixture(M, covariance_type="full", reg_covar=1e-2, max_iter=200, random_state=seed).fit(J)
        mz, my = g.means_[:, :P], g.means_[:, P:]
        Szz, Syz, Syy = g.covariances_[:, :P, :P], g.covariances_[:, P:, :P], g.covariances_[:, P:, P:]
        Si = np.linalg.inv(Szz); A = np.einsum("myp,mpq->myq", Syz, Si); Dc = Syy - np.einsum("myq,mwq->myw", A, Syz)
        prec = 1.0 / (np.einsum("myy->my", Dc) * ys ** 2); _, ld = np.linalg.slogdet(Szz)
        out = {}
        for n in test_ids:
            z = zf(n); d = z[:, None] - mz[None]
            lp = np.log(g.weights_)[None] - 0.5 * (np.einsum("tmp,mpq,tmq->tm", d, Si, d) + ld[None])
            w = np.exp(lp - logsumexp(lp, 1, keepdims=True))
            cm = (my[None] + np.einsum("myp,tmp->tmy", A, d)) * ys + ym
            pbar = w @ prec; mbar = np.einsum("tm,my,tmy->ty", w, prec, cm) / pbar
            out[n] = mlpg_gv(torch.from_numpy(mbar)[None], torch.from_numpy(pbar)[None], gv_mean, gv_prec, DELTA_WINDOWS)[0].double().numpy()
        return out

    def report(trajs, label):
        o = {n: v[:, 0] for n, v in trajs.items()}
        s = real.stem_figures(split, lambda n: o[n]); m = real.metrics_figures(split, o)
        print(f"{split} s{seed} {label:30s} stem F1 {s['f1']:.1f} R {s['recall']:.1f} P {s['precision']:.1f} r {s['r_open']:.3f} rng {s['range_ratio']:.2f} | set F1 {100*m['closure_f1']:.1f} R {100*m['closure_recall']:.1f} {m['counts']}", flush=True)
        return o

    bl = {n: tand[n] for n in test_ids}
    report(bl, "BiLSTM folds mean")
    base = report(run("none"), "GMM (no tandem)")
    for mode in modes or ["static", "sd", "all"]:
        t = report(run(mode), f"tandem {mode}")
        fused = {}
        for n in test_ids:
            L = min(len(t[n]), len(bl[n][:, 0]))
            fused[n] = fuse_trajectories(torch.from_numpy(np.stack([t[n][:L], bl[n][:L, 0]]))[..., None])[:, 0].numpy()
        report({n: v[:, None] for n, v in fused.items()}, f"fuse tandem {mode} + BiLSTM folds")
    fused = {}
    for n in test_ids:
        L = min(len(base[n]), len(bl[n][:, 0]))
        fused[n] = fuse_trajectories(torch.from_numpy(np.stack([base[n][:L], bl[n][:L, 0]]))[..., None])[:, 0].numpy()
    report({n: v[:, None] for n, v in fused.items()}, "fuse GMM + BiLSTM folds")


def kappa(split: str, kappas) -> None:
    from torchlip.ensemble import fuse_trajectories
    from torchlip.functional import forward_backward
    from torchlip.joint.model import JointDensityModel

    KAPPA = [1.0]

    def post(self, z, transitions=None):
        le = self.speech_log_densities(z)
        return forward_backward(KAPPA[0] * le[None], self.log_transitions, self.log_initial).state_posteriors[0]

    JointDensityModel.posteriors = post
    S = real._SEEDS
    bil = [real._trajectories("bilstm" + s, split) for s in S]
    def score(trajs, label):
        s = real.stem_figures(split, lambda n: trajs[n]); m = real.metrics_figures(split, trajs)
        print(f"{label:26s} stem F1 {s['f1']:.1f} R {s['recall']:.1f} r {s['r_open']:.3f} rng {s['range_ratio']:.2f} | set F1 {100*m['closure_f1']:.1f} R {100*m['closure_recall']:.1f}", flush=True)
    for k in kappas:
        KAPPA[0] = k
        js = []
        for s in S:
            f = real.model_opening(real.MODELS / f"{split}-joint-floor01-ergodic{s}")
            js.append({n: f(n) for n in real.names(split)[1]})
        for i in range(3):
            score(js[i], f"k={k} joint s{i}")
        allm = js + bil
        fused = {}
        for n in real.names(split)[1]:
            T = min(len(p[n]) for p in allm)
            fused[n] = fuse_trajectories(torch.from_numpy(np.stack([p[n][:T] for p in allm]))[..., None])[:, 0].numpy()
        score(fused, f"k={k} 3+3")


def quantile(split: str) -> None:
    """The members' whole distribution restored instead of their spread: each frame of the mean is mapped by its
    rank onto the quantiles of all K x T member frames of the utterance ("quantile"), or half of that mixed into
    the members-spread fusion ("q-mix 0.5"); opening only, the GMM members (joint-floor01) and the BiLSTMs."""
    from torchlip.ensemble import fuse_trajectories

    def members(y):
        return fuse_trajectories(torch.from_numpy(y)[..., None], None, "members")[:, 0].numpy()

    def quant(y):
        K, T = y.shape
        q = (np.argsort(np.argsort(y.mean(0))) + 0.5) / T
        return np.interp(q, (np.arange(K * T) + 0.5) / (K * T), np.sort(y.reshape(-1)))

    def run(mem, f, label):
        parts = [real._trajectories(m, split) for m in mem]
        trajs = {}
        for n in real.names(split)[1]:
            T = min(len(p[n]) for p in parts)
            trajs[n] = f(np.stack([p[n][:T] for p in parts]))
        s, m = real.stem_figures(split, lambda n: trajs[n]), real.metrics_figures(split, trajs)
        print(f"{label:24s} stem F1 {s['f1']:.1f} r {s['r_open']:.3f} range {s['range_ratio']:.2f} | "
              f"set F1 {100 * m['closure_f1']:.1f} R {100 * m['closure_recall']:.1f}", flush=True)

    groups = {"3+3": [f"joint-floor01{s}" for s in real._SEEDS] + [f"bilstm{s}" for s in real._SEEDS]}
    for i, s in enumerate(real._SEEDS):
        groups[f"1+1 seed {i}"] = [f"joint-floor01{s}", f"bilstm{s}"]
    for g, mem in groups.items():
        run(mem, members, f"{g} members")
        run(mem, quant, f"{g} quantile")
        run(mem, lambda y: 0.5 * members(y) + 0.5 * quant(y), f"{g} q-mix 0.5")


def weights(split: str) -> None:
    """The shipped ensemble's kind weights again, at synthesis only: the trained ensembles of real.py
    (ensemble-ergodic-gv, 3 seeds) with the joint members weighing 0.3-0.7 in all."""
    import soundfile as sf

    import torchlip
    from torchlip.ensemble import EnsembleLipSynthesizer

    ids = real.names(split)[1]
    wav = {n: sf.read(str(real.STEM / "wavfiles" / f"{n}.wav"), dtype="float32") for n in ids}
    res = {}
    for sfx in real._SEEDS:
        base = torchlip.LipSynthesizer.load(str(real.MODELS / f"{split}-ensemble-ergodic-gv{sfx}"))
        for wj in (0.3, 0.4, 0.5, 0.6, 0.7):
            s = EnsembleLipSynthesizer(base.members, [wj / 3] * 3 + [(1 - wj) / 3] * 3, "gv")
            tr = {n: s.synth(torch.from_numpy(x), sr).trajectory[:, 0].double().numpy() for n, (x, sr) in wav.items()}
            st, m = real.stem_figures(split, lambda n: tr[n]), real.metrics_figures(split, tr)
            res.setdefault(wj, []).append((st["f1"], st["r_open"], 100 * m["closure_f1"]))
    for wj, v in res.items():
        v = np.array(v)
        print(f"joint weight {wj}: stem F1 {v[:, 0].mean():.1f}, r {v[:, 1].mean():.3f}, set F1 {v[:, 2].mean():.1f}")


def _auxiliary_data() -> dict:
    """id -> (inputs (T, 45): torchlip's speech front end as the neural model reads it — 39 speech features,
    log F0 (0 where unvoiced) and voicing of the 3 MSD streams; targets (T, 23): opening, width, then x, y, z
    of all seven EMA sensors, 250 -> 100 Hz), cropped to a common length. Cached in models/study/."""
    cache = real.MODELS / "auxiliary-features.pt"
    if cache.exists():
        return torch.load(cache, weights_only=True)
    import scipy.io as sio
    import scipy.signal as ss
    import soundfile as sf

    from torchlip.features.frontend import FeatureConfig, waveform_features

    cfg, out = FeatureConfig(), {}
    for p in sorted((real.STEM / "wavfiles").glob("*.wav")):
        n = p.stem
        x, sr = sf.read(str(p), dtype="float32")
        st = waveform_features(torch.from_numpy(x if x.ndim == 1 else x[:, 0]), sr, cfg)
        lf0 = torch.where(st.lf0_voiced, st.lf0, torch.zeros_like(st.lf0))
        inp = torch.cat([st.speech.float(), lf0.float(), st.lf0_voiced.float()], 1)
        a = sio.loadmat(str(real.STEM / "matfiles" / f"{n}.mat"))[n]
        cols = [np.linalg.norm(a[:, 0:3] - a[:, 6:9], axis=1), np.linalg.norm(a[:, 12:15] - a[:, 18:21], axis=1)]
        cols += [a[:, 6 * s + c] for s in range(7) for c in range(3)]
        y = np.column_stack([ss.resample_poly(c, 2, 5, padtype="line") for c in cols])
        T = min(len(inp), len(y))
        out[n] = (inp[:T].contiguous(), torch.from_numpy(y[:T]).float().contiguous())
    torch.save(out, cache)
    return out


def auxiliary(split: str, seeds) -> None:
    """Multi-task learning on the EMA's other channels: a BiLSTM regression (2 layers of 64 units, dropout 0.1,
    Adam 0.003, batches of 8 in 4 length buckets, gradient clip 1, early stopping with patience 10 on 10 % of
    the training utterances: configs/bilstm.toml's recipe, re-implemented here) of the standardised opening and
    width, against the same network that also regresses the x, y, z of all seven sensors (lips and tongue; the
    21 extra targets weigh as much as the two lip features together). Scored on the opening (stem figures)."""
    import torch.nn as nn

    data = _auxiliary_data()
    train_ids, test_ids = real.names(split)

    class Net(nn.Module):
        def __init__(self, d_in, d_out):
            super().__init__()
            self.rnn = nn.LSTM(d_in, 64, 2, batch_first=True, bidirectional=True, dropout=0.1)
            self.drop, self.head = nn.Dropout(0.1), nn.Linear(128, d_out)

        def forward(self, x, lengths):
            p = nn.utils.rnn.pack_padded_sequence(x, lengths, batch_first=True, enforce_sorted=False)
            h, _ = nn.utils.rnn.pad_packed_sequence(self.rnn(p)[0], batch_first=True, total_length=x.shape[1])
            return self.head(self.drop(h))

    def collate(items):
        L = torch.tensor([len(x) for x, _ in items])
        X = torch.zeros(len(items), int(L.max()), items[0][0].shape[1])
        Y = torch.zeros(len(items), int(L.max()), items[0][1].shape[1])
        for i, (x, y) in enumerate(items):
            X[i, : len(x)], Y[i, : len(y)] = x, y
        return X, Y, L, torch.arange(X.shape[1])[None] < L[:, None]

    def run(seed: int, extra: bool) -> dict:
        g = torch.Generator().manual_seed(seed)
        torch.manual_seed(seed)
        perm = torch.randperm(len(train_ids), generator=g).tolist()
        n_val = round(0.1 * len(train_ids))
        fit_ids, val_ids = [train_ids[i] for i in perm[n_val:]], [train_ids[i] for i in perm[:n_val]]
        X, Y = torch.cat([data[n][0] for n in fit_ids]), torch.cat([data[n][1] for n in fit_ids])
        xm, xs, ym, ys = X.mean(0), X.std(0).clamp_min(1e-5), Y.mean(0), Y.std(0).clamp_min(1e-5)
        cols = list(range(23 if extra else 2))
        w = torch.tensor([1.0, 1.0] + [2.0 / 21] * (len(cols) - 2))

        def prep(n):
            x, y = data[n]
            return (x - xm) / xs, ((y - ym) / ys)[:, cols]

        fit, val = [prep(n) for n in fit_ids], collate([prep(n) for n in val_ids])
        net = Net(X.shape[1], len(cols))
        opt = torch.optim.Adam(net.parameters(), 3e-3)
        order = np.array(sorted(range(len(fit)), key=lambda i: len(fit[i][0])))
        best, bad, state = float("inf"), 0, None
        for _ in range(80):
            net.train()
            batches = []
            for c in np.array_split(order, 4):
                c = c[torch.randperm(len(c), generator=g).numpy()]
                batches += [c[i: i + 8].tolist() for i in range(0, len(c), 8)]
            for j in torch.randperm(len(batches), generator=g).tolist():
                Xb, Yb, L, M = collate([fit[i] for i in batches[j]])
                loss = (((net(Xb, L) - Yb) ** 2) * w)[M].sum() / (M.sum() * w.sum())
                opt.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(net.parameters(), 1.0)
                opt.step()
            net.eval()
            with torch.no_grad():
                Xb, Yb, L, M = val
                v = float(((net(Xb, L) - Yb)[..., :2] ** 2)[M].mean())
            if v < best:
                best, bad, state = v, 0, {k: t.clone() for k, t in net.state_dict().items()}
            else:
                bad += 1
                if bad >= 10:
                    break
        net.load_state_dict(state)
        net.eval()
        with torch.no_grad():
            return {n: (net(prep(n)[0][None], torch.tensor([len(data[n][0])]))[0, :, 0] * ys[0] + ym[0]).double().numpy()
                    for n in test_ids}

    for extra in (False, True):
        res = []
        for seed in seeds:
            trajs = run(seed, extra)
            res.append(real.stem_figures(split, lambda n: trajs[n]))
            print(f"  seed {seed}, extra targets {extra}: {res[-1]}", flush=True)
        print(f"{'with' if extra else 'without'} the sensors as extra targets ({len(seeds)} seeds): stem F1 "
              f"{np.mean([r['f1'] for r in res]):.1f}, r {np.mean([r['r_open'] for r in res]):.3f}, range "
              f"{np.mean([r['range_ratio'] for r in res]):.3f}", flush=True)


def _dtw_path(a: np.ndarray, b: np.ndarray, band: int) -> list:
    """The DTW path (pairs (i, j), last first) of ``a (T, D)`` against ``b (T, D)``: squared Euclidean frame
    costs, steps (1, 1), (1, 0), (0, 1), |i - j| <= band."""
    T = len(a)
    C = np.full((T + 1, T + 1), np.inf)
    C[0, 0] = 0.0
    for i in range(1, T + 1):
        lo, hi = max(1, i - band), min(T, i + band)
        d = ((a[i - 1][None] - b[lo - 1: hi]) ** 2).sum(1)
        for jj, j in enumerate(range(lo, hi + 1)):
            C[i, j] = d[jj] + min(C[i - 1, j - 1], C[i - 1, j], C[i, j - 1])
    i, j, path = T, T, []
    while i > 0 and j > 0:
        path.append((i - 1, j - 1))
        k = int(np.argmin([C[i - 1, j - 1], C[i - 1, j], C[i, j - 1]]))
        i, j = (i - 1, j - 1) if k == 0 else (i - 1, j) if k == 1 else (i, j - 1)
    return path


def dba(split: str, bands) -> None:
    """DTW barycentre averaging (Petitjean et al. 2011) of the shipped ensembles' members (ensemble-ergodic-gv,
    3 seeds) instead of their frame-wise mean: each member aligned to the current centroid by a DTW within
    +-BAND frames (features scaled by the members' std), the centroid re-estimated as the weighted mean of the
    member frames aligned to each of its frames, twice from the plain mean; then the shipped spread (the
    training GV). BAND 0: the plain mean, i.e. the shipped fusion. The hope: dips that the members place a
    frame or two apart keep their depth instead of being averaged into a shallower, wider one."""
    import soundfile as sf

    import torchlip
    from torchlip.ensemble import fuse_trajectories

    ids = real.names(split)[1]
    cases = []
    for sfx in real._SEEDS:
        ens = torchlip.LipSynthesizer.load(str(real.MODELS / f"{split}-ensemble-ergodic-gv{sfx}"))
        for n in ids:
            x, sr = sf.read(str(real.STEM / "wavfiles" / f"{n}.wav"), dtype="float32")
            ys = [m.synth(torch.from_numpy(x), sr).trajectory.double() for m in ens.members]
            T = min(len(y) for y in ys)
            cases.append((sfx, n, np.stack([y[:T].numpy() for y in ys]), np.asarray(ens.weights, float),
                          ens.target_std.double()))
    for band in bands:
        trajs = {sfx: {} for sfx in real._SEEDS}
        for sfx, n, y, w, target in cases:
            K, T, D = y.shape
            w = w / w.sum()
            c = np.einsum("k,ktd->td", w, y)
            sd = y.reshape(-1, D).std(0) + 1e-9
            for _ in range(2 if band > 0 else 0):
                num, den = np.zeros((T, D)), np.zeros(T)
                for k in range(K):
                    for i, j in _dtw_path(c / sd, y[k] / sd, band):
                        num[i] += w[k] * y[k, j]
                        den[i] += w[k]
                c = num / den[:, None]
            trajs[sfx][n] = fuse_trajectories(torch.from_numpy(c)[None], None, "target", target)[:, 0].numpy()
        st = [real.stem_figures(split, lambda n: trajs[s][n]) for s in real._SEEDS]
        mf = [real.metrics_figures(split, trajs[s]) for s in real._SEEDS]
        print(f"band {band}: stem F1 {np.mean([x['f1'] for x in st]):.1f}, r {np.mean([x['r_open'] for x in st]):.3f}, "
              f"range {np.mean([x['range_ratio'] for x in st]):.3f}; set F1 "
              f"{100 * np.mean([m['closure_f1'] for m in mf]):.1f} (recall "
              f"{100 * np.mean([m['closure_recall'] for m in mf]):.1f})", flush=True)


VOICES = {"quiet": "the recordings 26 dB quieter (x 0.05)",
          "lower": "pitch-shifted 4 semitones down (torchaudio's phase vocoder, formants with it) and 26 dB quieter"}


def voices(split: str, which) -> None:
    """The shipped recipe (configs/stem-e2va.toml, as it is) trained and scored on a copy of CXY's corpus
    whose audio is changed (VOICES; 16-bit WAV, the EMA untouched): is the recipe level-invariant, and how much
    does it lose on a voice it was not tuned on. Corpora in models/study/voice-NAME/ (never in the repository),
    models in models/study/test-voice-NAME; figures by evaluate.py --thresholds set and stem_eval.py."""
    import soundfile as sf
    import torchaudio

    if split != "test":
        raise SystemExit("voices: the test split only (stem_eval.py scores texts 14-16)")
    for name in which or list(VOICES):
        data = real.MODELS / f"voice-{name}"
        wav = data / "wavfiles"
        if not (data / "done").exists():
            wav.mkdir(parents=True, exist_ok=True)
            (data / "matfiles").unlink(missing_ok=True)
            (data / "matfiles").symlink_to(real.STEM / "matfiles")
            for p in sorted((real.STEM / "wavfiles").glob("*.wav")):
                x, sr = sf.read(str(p), dtype="float32")
                if name == "lower":
                    x = torchaudio.functional.pitch_shift(torch.from_numpy(x)[None], sr, -4)[0].numpy()
                sf.write(str(wav / p.name), 0.05 * x, sr, subtype="PCM_16")
            (data / "done").write_text("")
        model = real.MODELS / f"test-voice-{name}"
        if not (model / "model.json").exists():
            subprocess.run([real.PY, str(real.ROOT / "train.py"), "--config", "configs/stem-e2va.toml", "--data",
                            str(data), "--out", str(model)], check=True, cwd=real.ROOT)
        ev = real.evaluate_set(model)
        judge = real.judge(model, data)
        print(f"{name} ({VOICES[name]}): evaluate.py set F1 {100 * ev['closure_f1']:.1f} (recall "
              f"{100 * ev['closure_recall']:.1f}, precision {100 * ev['closure_precision']:.1f}), per-utterance r "
              f"{ev['correlation_per_utterance']:.3f}, range {ev['dynamic_range_ratio']:.2f}; stem_eval F1 "
              f"{judge['f1']}, recall {judge['recall']}, r {judge['r_open']}, range {judge['range_ratio']}", flush=True)


def _speech_span(x: np.ndarray, sr: int) -> tuple:
    """First and last 10 ms frame whose RMS level (dB) lies above the midpoint of the recording's 10th and
    95th percentile levels: the speech, as the waveform shows it (the silence before it is at the noise floor)."""
    hop = sr // 100
    T = len(x) // hop
    e = 20 * np.log10(np.sqrt((x[: T * hop].reshape(T, hop) ** 2).mean(1)) + 1e-7)
    lo, hi = np.percentile(e, [10, 95])
    sp = np.flatnonzero(e > lo + 0.5 * (hi - lo))
    return int(sp[0]), int(sp[-1]) + 1


def presilence(split: str) -> None:
    """Where the shipped ensemble (ensemble-ergodic-gv, 3 seeds) loses per-utterance r: its opening as
    synthesised; r over the speech span only; the frames before the speech replaced by (a) the mean of the
    synthesis there, held (a synthesis-time rule), (b) the mean of the *reference* there (an oracle level: the
    best any flat prediction of the silence can do), (c) the reference itself (an oracle). Also the reference's
    movement before the speech (its std there, mm) against the synthesis's."""
    import soundfile as sf

    import torchlip

    ids = real.names(split)[1]
    wav = {n: sf.read(str(real.STEM / "wavfiles" / f"{n}.wav"), dtype="float32") for n in ids}
    rows = {k: [] for k in ("synthesised", "speech span only", "held at its mean before the speech",
                            "oracle level before the speech", "oracle before the speech")}
    sd_ref, sd_syn, pre = [], [], []
    for sfx in real._SEEDS:
        synth = torchlip.LipSynthesizer.load(str(real.MODELS / f"{split}-ensemble-ergodic-gv{sfx}"))
        for n, (x, sr) in wav.items():
            x = x if x.ndim == 1 else x[:, 0]
            y = synth.synth(torch.from_numpy(x), sr).trajectory[:, 0].double().numpy()
            ref = real._opening(n)
            T = min(len(y), len(ref))
            y, ref = y[:T], ref[:T]
            a, b = _speech_span(x, sr)
            a, b = min(a, T - 2), min(b, T)
            pre.append(a)
            sd_ref.append(ref[:a].std() if a > 1 else 0.0)
            sd_syn.append(y[:a].std() if a > 1 else 0.0)
            r = lambda s: float(np.corrcoef(ref, s)[0, 1])  # noqa: E731
            rows["synthesised"].append(r(y))
            rows["speech span only"].append(float(np.corrcoef(ref[a:b], y[a:b])[0, 1]))
            for key, fill in (("held at its mean before the speech", y[:a].mean() if a else 0.0),
                              ("oracle level before the speech", ref[:a].mean() if a else 0.0)):
                s = y.copy()
                s[:a] = fill
                rows[key].append(r(s))
            s = y.copy()
            s[:a] = ref[:a]
            rows["oracle before the speech"].append(r(s))
    print(f"{split}: {len(ids)} utterances x {len(real._SEEDS)} ensembles; the speech starts after "
          f"{np.median(pre) / 100:.2f} s (median); movement there (std of the opening): reference "
          f"{np.mean(sd_ref):.2f} mm, synthesis {np.mean(sd_syn):.2f} mm")
    for k, v in rows.items():
        print(f"  per-utterance r, {k}: {np.mean(v):.3f}")


if __name__ == "__main__":
    cmd, split = sys.argv[1], sys.argv[2]
    torch.set_num_threads(1)
    if cmd == "tandem":
        tandem(split, int(sys.argv[3]), sys.argv[4:])
    elif cmd == "kappa":
        kappa(split, [float(a) for a in sys.argv[3:]])
    elif cmd == "quantile":
        quantile(split)
    elif cmd == "weights":
        weights(split)
    elif cmd == "presilence":
        presilence(split)
    elif cmd == "dba":
        dba(split, [int(a) for a in sys.argv[3:]] or [0, 2, 3, 5])
    elif cmd == "voices":
        voices(split, sys.argv[3:])
    elif cmd == "auxiliary":
        auxiliary(split, [int(a) for a in sys.argv[3:]] or [0, 1, 2])
    else:
        raise SystemExit(f"unknown command {cmd!r} (tandem | kappa | quantile | weights | presilence | auxiliary | voices | dba)")
