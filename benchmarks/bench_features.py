"""Front-end figures: extraction speed, F0 accuracy against Praat, STEM opening/energy correlation.

    python benchmarks/bench_features.py [--data ../shared/data] [--repeats 3] [--threads N] [--quick]

Speed is seconds of audio processed per second of wall time (higher is better) for the speech features
(resampling included), the F0 tracker, lip features and the whole per-utterance extraction. F0 accuracy
needs praat-parselmouth: Praat's autocorrelation tracker (60-600 Hz, 10 ms) on the same 70 Hz high-passed
input is the reference; GPE is the
fraction of frames voiced in both tracks with more than 20 % F0 error, VDE the fraction of frames whose
voicing decision differs.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import torch
import torchaudio

from torchlip.corpus import extract_features, open_corpus
from torchlip.features import PitchTracker, SpeechFeatures, gross_pitch_error, lip_features, track_pitch, voicing_decision_error
from torchlip.features.audio import resample

DEFAULT_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _timeit(fn, repeats):
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return min(out), statistics.median(out)


def speed(corpus, repeats, n_utts):
    utts = corpus.utterances[:n_utts]
    audios = [u.load_audio() for u in utts]
    motions = [u.load_motion() for u in utts]
    seconds = sum(a.waveform.shape[-1] / a.sample_rate for a in audios)
    sr = audios[0].sample_rate
    sf_mod, pt = SpeechFeatures(sr), PitchTracker(sr)
    # warm-up (kernel caches, numba compilation)
    sf_mod(audios[0].waveform[0]); pt(audios[0].waveform[0]); extract_features(utts[0])
    rows = {
        "speech features (39-dim, incl. resampling)": lambda: [sf_mod(a.waveform[0]) for a in audios],
        "F0 tracker (incl. resampling)": lambda: [pt(a.waveform[0]) for a in audios],
        "lip features (6-dim)": lambda: [lip_features(**m.lip_markers(), capture_rate=m.rate, frame_rate=100.0) for m in motions],
        "whole utterance (files -> all streams)": lambda: [extract_features(u) for u in utts],
    }
    print(f"\nspeed on {len(utts)} {corpus.name} utterances ({seconds:.1f} s of audio at {sr} Hz), "
          f"{torch.get_num_threads()} threads, best/median of {repeats}:")
    for name, fn in rows.items():
        best, med = _timeit(fn, repeats)
        print(f"  {name:45s} {seconds / best:8.1f} / {seconds / med:8.1f} s audio per s")
    # batched: equal-length crops, one call
    n = min(a.waveform.shape[-1] for a in audios)
    batch = torch.stack([a.waveform[0, :n] for a in audios])
    best, med = _timeit(lambda: sf_mod(batch), repeats)
    print(f"  {'speech features, one batched call':45s} {batch.shape[0] * n / sr / best:8.1f} / {batch.shape[0] * n / sr / med:8.1f} s audio per s")


def praat_accuracy(corpus, limit=None):
    try:
        import parselmouth
    except ImportError:
        print(f"\n{corpus.name}: praat-parselmouth not installed, F0 accuracy skipped")
        return
    gpe_err = gpe_n = vde_err = vde_n = 0
    per = []
    for u in corpus.utterances[:limit]:
        w = resample(u.load_audio().waveform[0], u.load_audio().sample_rate, 16000)
        p = track_pitch(w, 16000)
        wh = w.double()
        for _ in range(2):  # the tracker's hum-free input (some recordings carry 60 Hz mains hum)
            wh = torchaudio.functional.highpass_biquad(wh, 16000, 70.0)
        snd = parselmouth.Sound(wh.numpy(), sampling_frequency=16000)
        pitch = snd.to_pitch_ac(time_step=0.01, pitch_floor=60.0, pitch_ceiling=600.0)
        xs = np.asarray(pitch.xs())
        f = pitch.selected_array["frequency"]
        t = np.arange(p.f0.shape[0]) * 0.01
        idx = np.clip(np.round((t - xs[0]) / 0.01).astype(int), 0, len(xs) - 1)
        f = np.where(np.abs(xs[idx] - t) < 0.006, f[idx], 0.0)
        rf, rv = torch.from_numpy(f), torch.from_numpy(f > 0)
        both = int((p.voiced & rv).sum())
        g = gross_pitch_error(p.f0.double(), p.voiced, rf, rv)
        v = voicing_decision_error(p.voiced, rv)
        per.append((g, v))
        gpe_err += g * both
        gpe_n += both
        vde_err += v * p.f0.shape[0]
        vde_n += p.f0.shape[0]
    worst = max(per, key=lambda x: x[1])
    print(f"\nF0 vs Praat on {corpus.name} ({len(per)} utterances, {vde_n} frames): "
          f"GPE {100 * gpe_err / max(gpe_n, 1):.2f} %  VDE {100 * vde_err / vde_n:.2f} %  "
          f"(worst utterance VDE {100 * worst[1]:.1f} %)")


def vtl_truth():
    """GPE of the tracker against the F0 that was imposed on the shipped VocalTractLab corpus."""
    import json

    from torchlip.corpus import DEMO_CORPUS, open_demo_corpus
    from torchlip.features import load_audio

    demo = open_demo_corpus()
    rate = json.loads((DEMO_CORPUS / "corpus.json").read_text())["motion_rate"]
    err = n = 0
    for u in demo:
        p = track_pitch(load_audio(u.files[0]).waveform[0], 16000)
        truth = np.load(DEMO_CORPUS / "f0" / f"{u.id}.npy")
        ref = np.interp(np.arange(p.f0.shape[0]) * 0.01, np.arange(len(truth)) / rate, truth)
        v = p.voiced.numpy()
        err += int((np.abs(p.f0.numpy()[v] - ref[v]) > 0.2 * ref[v]).sum())
        n += int(v.sum())
    print(f"\nF0 vs the imposed contour of the VocalTractLab demo corpus ({len(demo)} utterances, {n} voiced frames): "
          f"GPE {100 * err / max(n, 1):.2f} %")


def opening_energy(corpus):
    rs, o_all, e_all = [], [], []
    for u in corpus:
        f = extract_features(u)
        o, e = f.lips[:, 0].numpy(), f.speech[:, 12].numpy()
        rs.append(np.corrcoef(o, e)[0, 1])
        o_all.append(o - o.mean())
        e_all.append(e - e.mean())
    pooled = np.corrcoef(np.concatenate(o_all), np.concatenate(e_all))[0, 1]
    print(f"\n{corpus.name}: correlation of mouth opening with log energy over {len(rs)} utterances: "
          f"pooled (per-utterance centred) r = {pooled:.3f}; per utterance mean {np.mean(rs):.3f}, "
          f"median {np.median(rs):.3f}, positive in {100 * np.mean(np.array(rs) > 0):.0f} %")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--quick", action="store_true", help="fewer utterances")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if not args.data.is_dir():
        raise SystemExit(f"{args.data}: real corpora not found")
    stem = open_corpus(args.data / "stem-e2va")
    speed(stem, args.repeats, 5 if args.quick else 20)
    for name in ("stem-e2va", "mocha-timit", "xrmb", "haskins-ieee"):
        if (args.data / name).is_dir():
            praat_accuracy(open_corpus(args.data / name), 20 if args.quick else None)
    opening_energy(stem[:20] if args.quick else stem)
    vtl_truth()


if __name__ == "__main__":
    main()
