"""Recognition of real English by both engines, on the labelled recordings in ``../shared/data``.

    python experiments/english_recognition.py [--model models/default] [--data ../shared/data]

For MOCHA-TIMIT (``.lab``, MOCHA phones), X-ray microbeam (``.lab``) and the two Haskins IEEE sentences
(PHONES tables, ARPAbet) it prints, per recording and pooled:

* **PER** (pocketsphinx): the phone error rate ``100 − %Acc = 100 (S + D + I) / N`` (HResults' alignment,
  :func:`torchlip.metrics.recognition_accuracy`) of the recognised ARPAbet phones against the reference
  phones mapped to ARPAbet (:func:`torchlip.units.map_phone`), silence left out; ``pocketsphinx+text``
  aligns the transcript with the CMU dictionary instead (where a transcript is known);
  ``pocketsphinx/rhubarb`` uses Rhubarb 1.14's phonetic-recogniser settings;
* **UER** (both engines): the same error rate in the model's own units — reference phones and pocketsphinx's
  phones mapped to the model's units (:func:`torchlip.recognition.phones_to_units`), the HMM engine's units
  as they are; equal neighbours merged, silence left out;
* **boundaries**: % of reference boundaries (between consecutive different labels, silence included, in the
  label space of the row) with a recognised boundary within 20 ms.

The closure check on the same speakers is ``benchmarks/bench_english.py``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# the phone set of each folder's labels, and the words spoken where they are known (the Haskins files carry
# theirs in the SENTENCE field)
CORPORA = {"mocha-timit": ("mocha", {"fsew0_001": "This was easy for us."}),
           "xrmb": ("mocha", {}),
           "haskins-ieee": ("arpabet", {})}  # the Haskins files carry their sentence: Utterance.load_text()
TOLERANCE = 0.02  # s


def boundaries(segs) -> list:
    """Inner boundaries (s) of a segment list after merging equal neighbours."""
    from torchlip.corpus.labels import merge_segments

    m = merge_segments(sorted(segs, key=lambda s: s.start))
    return [s.end for s in m[:-1]]


def boundary_hits(ref, rec, tol: float = TOLERANCE) -> tuple:
    rb, hb = boundaries(ref), boundaries(rec)
    return sum(any(abs(b - h) <= tol for h in hb) for b in rb), len(rb)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default=str(ROOT / "models" / "default"))
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    args = ap.parse_args(argv)
    import torch

    from torchlip import LipSynthesizer
    from torchlip.corpus import open_corpus
    from torchlip.corpus.labels import Segment
    from torchlip.metrics import RecognitionScore, recognition_accuracy
    from torchlip.recognition import PocketSphinxRecognizer, Speech, phones_to_units
    from torchlip.units import map_phone

    torch.set_num_threads(1)
    if not (Path(args.model) / "model.json").is_file():
        print(f"no model at {args.model}; train one with python train.py", file=sys.stderr)
        return 2
    hmm = LipSynthesizer.load(args.model, recognizer="hmm")
    meta = hmm.system.meta
    to_units = dict(model_phone_set=meta.get("phone_set") or "arpabet", inventory=meta["config"]["units"]["inventory"],
                    silence=hmm.system.silence, units=hmm.system.units)
    from torchlip.recognition.pocketsphinx import RHUBARB_PHONETIC

    ps = PocketSphinxRecognizer()
    ps_rhubarb = PocketSphinxRecognizer(**RHUBARB_PHONETIC)
    zero = RecognitionScore(0, 0, 0, 0)
    pooled: dict = {}

    def add(row, score, hits, n):
        s, h, k = pooled.get(row, (zero, 0, 0))
        pooled[row] = (s + score, h + hits, k + n)
        return f"{row:23s} {'PER' if 'units' not in row else 'UER'} {100 - score.accuracy:5.1f} " \
               f"(%Corr {score.correct:5.1f}, N {score.n:3d}), boundaries {100 * hits / max(n, 1):5.1f} % of {n}"

    def speech_only(segs, sil):
        return [s.label for s in segs if s.label != sil]

    for folder, (phone_set, texts) in CORPORA.items():
        root = Path(args.data) / folder
        if not root.is_dir():
            print(f"{root}: not present, left out")
            continue
        for utt in open_corpus(root):
            a = utt.load_audio()
            ref = [Segment(s.start, s.end, map_phone(s.label, phone_set, "arpabet")) for s in utt.load_labels()]
            ref_units = phones_to_units(ref, "arpabet", **to_units)
            text = utt.load_text() or (texts or {}).get(utt.id)
            print(f"{folder}/{utt.id} ({a.waveform.shape[-1] / a.sample_rate:.2f} s; {len(ref)} labelled phones"
                  + (f"; text {text!r})" if text else ")"))
            out = hmm.synth(a.waveform, a.sample_rate)
            rec_units = out.units
            sil = hmm.system.silence
            print("  " + add("hmm units", recognition_accuracy(speech_only(ref_units, sil), speech_only(rec_units, sil)),
                             *boundary_hits(ref_units, rec_units)))
            for mode in ("phones", "rhubarb", "text"):
                if mode == "text" and not text:
                    continue
                sp = Speech(a.waveform[0], a.sample_rate, text if mode == "text" else None)
                phones = (ps_rhubarb if mode == "rhubarb" else ps).recognize(sp)
                row = "pocketsphinx" + {"phones": "", "rhubarb": "/rhubarb", "text": "+text"}[mode]
                print("  " + add(row, recognition_accuracy(speech_only(ref, "sil"), speech_only(phones, "sil")),
                                 *boundary_hits(ref, phones)))
                units = phones_to_units(phones, "arpabet", **to_units)
                print("  " + add(row + " units", recognition_accuracy(speech_only(ref_units, sil), speech_only(units, sil)),
                                 *boundary_hits(ref_units, units)))
    print("pooled")
    for row, (score, hits, n) in pooled.items():
        print(f"  {row:23s} {'PER' if 'units' not in row else 'UER'} {100 - score.accuracy:5.1f} "
              f"(%Corr {score.correct:5.1f}, N {score.n:3d}), boundaries within 20 ms {100 * hits / max(n, 1):5.1f} % of {n}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
