"""Choose pocketsphinx's phone-recognition settings on real lip closures, not on the English test clips.

    python experiments/phonetic_settings.py [--model models/default] [--data ../shared/data/stem-e2va]
                                            [--limit 60] [--settings NAME ...]

The English check of the shipped model (``benchmarks/bench_english.py``: the two Haskins sentences, 6
bilabials) is too small to choose settings on without fitting them to it. This script scores each setting of
:class:`torchlip.recognition.PocketSphinxRecognizer` on a speaker with recorded lip motion that the model never
heard (STEM-E2VA speaker CXY: EMA upper/lower lip sensors, 100+ utterances): the model's trajectory, with the
recogniser's phones as units, against the recorded mouth opening.

* **closings**: onsets of the recorded opening (thresholds from all of the speaker's frames: ``close = P5 +
  0.15 (P95 − P5)``, ``open = P5 + 0.30 (P95 − P5)``, :func:`torchlip.metrics.closure_events`) and of the
  generated opening (the same rule with the *model* speaker's thresholds, because the trajectory is in that
  speaker's millimetres), matched one to one within ±5 frames (50 ms, the English check's tolerance);
  recall, precision and F1 over the whole set;
* **r**: Pearson correlation of the generated and recorded opening per utterance, averaged;
* **RTF**: recognition seconds per audio second (one torch thread, after a warm-up).

The speaker reads Mandarin, so this measures the timing of lip closings and openings from a phone loop on
real speech of an unknown speaker, which is what the English default relies on; it is not an English phone
error rate (``experiments/english_recognition.py`` reports that).

Measured (60 utterances, 199 s, the default model, every frame scored as pocketsphinx does by default): pocketsphinx's own phone-LM weight 6.5: closing F1 13.0
(recall 9.0, precision 23.0); 2.0: 15.4; **0.8 (Rhubarb's phonetic setting, torchlip's default): 18.8**
(14.5 / 26.8; Rhubarb's wider beams change nothing); 10: 10.8; a uniform phone loop: 17.9 (14.5 / 23.4).
Scoring every second frame (pocketsphinx's ``-ds 2``, now the default, ``PHONE_FRAME_STEP``): F1 **22.1**
(17.3 / 30.8) at recognition RTF 0.035 against 0.049 in the same run; ``topn`` 2: 19.1 (RTF 0.045); both: 16.6.
With ``-ds 2``, a stronger insertion penalty loses: ``wip`` 0.1 18.8, 0.01 20.1; ``pip`` changes nothing.
All of the above were measured with the synthesizer realigning the recognised units with the model's speech
streams. Keeping the recogniser's spans instead (``[recognition] realign = "transcript"``, now the default, for
speech without a transcript): default (``-ds 2``) F1 **27.6** (22.7 / 35.2), r 0.247, recognition RTF 0.035;
``ds1`` 31.1 (25.1 / 41.0), r 0.213, RTF 0.050. ``-ds 2`` stays: every frame scored takes the speech →
trajectory RTF past 0.05 (0.057 on the English clips of ``benchmarks/bench_english.py``).
The opening's r is near 0 for every setting on this speaker (Mandarin, emotional speech).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

# name -> PocketSphinxRecognizer keyword arguments ("default": torchlip's, phone-LM weight 0.8; "lw6.5":
# pocketsphinx's own)
SETTINGS = {
    "default": {},  # PHONE_LM_WEIGHT 0.8, PHONE_FRAME_STEP 2
    "ds1": {"ds": 1},  # every frame scored (the weight-0.8 figures above were measured so)
    "lw6.5": {"lw": 6.5},
    "rhubarb": {"allphone_ci": True, "lw": 0.8, "beam": 1e-20, "pbeam": 1e-20},
    "lw2": {"lw": 2.0},
    "lw10": {"lw": 10.0},
    "no-lm": {"phone_lm": False},
    "rhubarb-cd": {"allphone_ci": False, "lw": 0.8, "beam": 1e-20, "pbeam": 1e-20},
    "rhubarb-topn2": {"allphone_ci": True, "lw": 0.8, "beam": 1e-20, "pbeam": 1e-20, "topn": 2},
    "topn2": {"topn": 2},
    "ds2-topn2": {"ds": 2, "topn": 2},  # = default + topn 2
    "wip0.1": {"wip": 0.1},  # word/phone insertion penalties (pocketsphinx's defaults: wip 0.65, pip 1.0)
    "wip0.01": {"wip": 0.01},
    "pip0.1": {"pip": 0.1},
    "pip0.01": {"pip": 0.01},
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default=str(ROOT / "models" / "default"))
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "stem-e2va"))
    ap.add_argument("--limit", type=int, default=60, help="utterances (every k-th of the corpus; 0: all)")
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    ap.add_argument("--tolerance", type=int, default=5, help="frames (100 Hz)")
    args = ap.parse_args(argv)
    import torch

    from bench_english import model_thresholds
    from torchlip import LipSynthesizer
    from torchlip.corpus import open_corpus
    from torchlip.corpus.cache import extract_features
    from torchlip.features import FeatureConfig
    from torchlip.metrics import closure_events, closure_thresholds, correlation, match_events
    from torchlip.recognition import PocketSphinxRecognizer

    torch.set_num_threads(1)
    model = Path(args.model)
    if not (model / "model.json").is_file():
        print(f"no model at {model}; train one with python train.py", file=sys.stderr)
        return 2
    if not Path(args.data).is_dir():
        print(f"no recordings at {args.data}", file=sys.stderr)
        return 2
    utts = list(open_corpus(args.data))
    if args.limit and len(utts) > args.limit:
        step = len(utts) / args.limit
        utts = [utts[int(i * step)] for i in range(args.limit)]
    fc = FeatureConfig()  # lips[:, 0] is the opening
    data = []
    for u in utts:
        f = extract_features(u, fc)
        a = u.load_audio()
        data.append((u.id, a.waveform, a.sample_rate, f.lips[:, 0]))
    ref_th = closure_thresholds(torch.cat([o[torch.isfinite(o)] for *_, o in data]))
    syn_th = model_thresholds(model, None)
    audio_s = sum(w.shape[-1] / sr for _, w, sr, _ in data)
    print(f"{len(data)} utterances of {args.data} ({audio_s:.0f} s); recorded thresholds close {ref_th.close:.1f}, "
          f"open {ref_th.open:.1f} mm; model thresholds close {syn_th.close:.2f}, open {syn_th.open:.2f} mm")
    for name in args.settings:
        rec = PocketSphinxRecognizer(**SETTINGS[name])
        synth = LipSynthesizer.load(model, recognizer=rec)
        synth.synth(data[0][1], data[0][2])  # warm-up
        n_ref = n_syn = hits = 0
        rs, t_rec = [], 0.0
        for _, w, sr, ref in data:
            out = synth.synth(w, sr)
            t_rec += float((getattr(synth, "last_timings", {}) or {}).get("recognition", 0.0))
            syn = out.trajectory[:, 0]
            T = min(len(syn), len(ref))
            syn, r = syn[:T], ref[:T]
            ok = torch.isfinite(r)
            e_ref = closure_events(torch.where(ok, r, r[ok].max()), ref_th)
            e_syn = closure_events(syn, syn_th)
            n_ref, n_syn = n_ref + len(e_ref), n_syn + len(e_syn)
            hits += match_events(e_ref, e_syn, args.tolerance)
            if ok.sum() > 2:
                rs.append(float(correlation(r[ok, None].double(), syn[ok, None].double())[0]))
        rc, pr = 100 * hits / max(n_ref, 1), 100 * hits / max(n_syn, 1)
        f1 = 2 * rc * pr / max(rc + pr, 1e-9)
        print(f"{name:12s} closings F1 {f1:5.1f} (recall {rc:5.1f}, precision {pr:5.1f}; {n_ref} recorded, "
              f"{n_syn} generated), r {sum(rs) / max(len(rs), 1):.3f}, recognition RTF {t_rec / audio_s:.3f}",
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
