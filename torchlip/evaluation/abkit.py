"""The perceptual A/B test (the seed's §6, Fig. 6): a kit of videos, a trial list and a web page, and the
analysis of the answers.

Kit (:func:`build_kit`, one directory written atomically)::

    OUT_DIR/index.html    self-contained page: plays each pair side by side, records the choices,
                          saves them as a downloadable answers.json
    OUT_DIR/kit.json      conditions (code → model or the original motion), inputs, videos, trials
    OUT_DIR/trials.csv    the trial list for the experimenter (trial, input, left, right, with names)
    OUT_DIR/videos/*.mp4  one clip per (input, condition), all with the input's audio

Conditions are coded ``c1, c2, …`` in the page and in the answers, so the page does not tell a
participant which model made which clip; ``kit.json`` and ``trials.csv`` hold the key: give participants
``index.html`` and ``videos/`` only.

Trials (:func:`trial_list`): for every input every ordered pair ``(a, b)`` of distinct conditions, ``a``
on the left and ``b`` on the right, so every unordered pair is shown twice per input, once in each order;
``n_inputs * k * (k - 1)`` trials for ``k`` conditions, in an order shuffled by ``random.Random(seed)``.

Analysis (:func:`ab_results`), over all answered trials of all answer files:

* positive score of condition ``c`` = ``100 * P_c / N_c`` (percent), ``N_c`` = answered trials showing
  ``c``, ``P_c`` = those in which ``c`` was preferred; with the Wilson 95 % interval of ``P_c / N_c``
  (:func:`torchlip.metrics.wilson_interval`);
* pairwise: for each unordered pair, how often each side was preferred;
* consistency = share of repeated pairs (one participant, one input, one unordered pair, both orders
  answered) in which the same condition was preferred both times.
"""

from __future__ import annotations

import hashlib
import html
import itertools
import json
import random
import tempfile
from pathlib import Path
from typing import Optional, Sequence

from torchlip.evaluation.report import EvaluationError

__all__ = ["KIT_FORMAT", "ANSWERS_FORMAT", "condition_codes", "choose_inputs", "trial_list", "kit_page",
           "read_kit", "read_answers", "ab_results", "results_markdown", "plot_results", "build_kit", "render_clip"]

KIT_FORMAT = "torchlip.ab-kit"
ANSWERS_FORMAT = "torchlip.ab-answers"


def condition_codes(n: int) -> list:
    """``["c1", …, "cn"]``."""
    if n < 2:
        raise EvaluationError(f"an A/B test needs at least two conditions, got {n}")
    return [f"c{i + 1}" for i in range(n)]


def choose_inputs(ids: Sequence[str], n: int, seed: int) -> list:
    """``n`` of ``ids`` drawn without replacement by ``random.Random(seed)`` (from the sorted ids), sorted."""
    ids = sorted(ids)
    if n < 1:
        raise EvaluationError(f"--inputs must be >= 1, got {n}")
    if n > len(ids):
        raise EvaluationError(f"--inputs {n}: only {len(ids)} test utterances")
    return sorted(random.Random(seed).sample(ids, n))


def trial_list(codes: Sequence[str], inputs: Sequence[str], seed: int) -> list:
    """Every ordered pair of distinct ``codes`` for every input, shuffled by ``random.Random(seed)``:
    ``[{"trial": 1-based position, "input", "left", "right"}]``."""
    codes, inputs = list(codes), list(inputs)
    if len(set(codes)) != len(codes) or len(set(inputs)) != len(inputs):
        raise EvaluationError("conditions and inputs must be distinct")
    trials = [{"input": u, "left": a, "right": b} for u in inputs for a, b in itertools.permutations(codes, 2)]
    random.Random(seed).shuffle(trials)
    return [{"trial": i + 1, **t} for i, t in enumerate(trials)]


def _kit_id(trials) -> str:
    return hashlib.sha256(json.dumps(trials, sort_keys=True).encode()).hexdigest()[:16]


_PAGE = """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<link rel="icon" href="data:,">
<title>__TITLE__</title>
<style>
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 60em; color: #222; }
.pair { display: flex; gap: 2em; justify-content: center; }
figure { margin: 0; text-align: center; }
video { width: 100%; max-width: 26em; background: #000; }
.controls { text-align: center; margin: 1.2em 0; }
button { font-size: 1.05em; padding: 0.5em 1.2em; margin: 0 0.4em; }
#progress { text-align: center; color: #555; }
[hidden] { display: none !important; }
</style>
</head>
<body>
<h1>__TITLE__</h1>
<section id="intro">
<p>Each trial shows two videos of the same sentence side by side. Press <b>Play both</b> (as often as you
like), then choose the video whose mouth movement fits the speech better. There are __N__ trials.</p>
<p><label>Participant code (optional): <input id="participant" autocomplete="off"></label></p>
<p><button id="start">Start</button></p>
</section>
<section id="stage" hidden>
<p id="progress"></p>
<div class="pair">
<figure><video id="left" preload="auto" playsinline></video><figcaption>Left</figcaption></figure>
<figure><video id="right" preload="auto" playsinline muted></video><figcaption>Right</figcaption></figure>
</div>
<div class="controls">
<button id="play">Play both</button>
<button id="choose-left">Left is better</button>
<button id="choose-right">Right is better</button>
</div>
</section>
<section id="done" hidden>
<p>Thank you. Please download your answers and send the file to the experimenter.</p>
<p><a id="download" download="answers.json" href="#">Download answers.json</a></p>
</section>
<script>
"use strict";
const KIT = __KIT__;
(function () {
  const $ = (id) => document.getElementById(id);
  const store = "torchlip-ab-" + KIT.kit_id;
  let state = { participant: "", answers: [] };
  try { const s = JSON.parse(localStorage.getItem(store) || "null"); if (s && Array.isArray(s.answers)) state = s; }
  catch (e) { /* private mode: answers are kept in memory only */ }
  let plays = 0, shownAt = 0;
  const left = $("left"), right = $("right");
  for (const v of [left, right]) {
    v.addEventListener("error", () => console.error("cannot load video " + v.getAttribute("src")));
  }
  function save() { try { localStorage.setItem(store, JSON.stringify(state)); } catch (e) { } }
  function current() { return state.answers.length < KIT.trials.length ? KIT.trials[state.answers.length] : null; }
  function answersJSON() {
    return JSON.stringify({ format: "__ANSWERS_FORMAT__", version: 1, kit_id: KIT.kit_id,
                            participant: state.participant, answers: state.answers }, null, 1);
  }
  function show() {
    const t = current();
    if (!t) {
      $("stage").hidden = true; $("intro").hidden = true; $("done").hidden = false;
      const url = URL.createObjectURL(new Blob([answersJSON()], { type: "application/json" }));
      $("download").href = url;
      return;
    }
    $("intro").hidden = true; $("stage").hidden = false;
    $("progress").textContent = "Trial " + t.trial + " of " + KIT.trials.length;
    left.src = KIT.videos[t.input][t.left];
    right.src = KIT.videos[t.input][t.right];
    plays = 0; shownAt = performance.now();
  }
  function play() {
    plays += 1;
    for (const v of [left, right]) { v.pause(); v.currentTime = 0; }
    return Promise.all([left.play(), right.play()]).catch((e) => console.warn("playback: " + e));
  }
  function choose(side) {
    const t = current();
    if (!t || (side !== "left" && side !== "right")) return false;
    for (const v of [left, right]) v.pause();
    state.answers.push({ trial: t.trial, input: t.input, left: t.left, right: t.right, choice: side,
                         plays: plays, seconds: Math.round((performance.now() - shownAt) / 100) / 10 });
    save(); show();
    return true;
  }
  $("start").addEventListener("click", () => { state.participant = $("participant").value.trim(); save(); show(); });
  $("play").addEventListener("click", play);
  $("choose-left").addEventListener("click", () => choose("left"));
  $("choose-right").addEventListener("click", () => choose("right"));
  $("participant").value = state.participant || "";
  if (state.answers.length) show();
  window.abTest = { kit: KIT, ready: true, current: current, choose: choose, play: play,
                    answers: () => state.answers.slice(), answersJSON: answersJSON };
})();
</script>
</body>
</html>
"""


def kit_page(kit_id: str, trials: Sequence[dict], videos: dict, title: str = "Lip motion: which fits the speech better?") -> str:
    """The self-contained test page: ``videos[input][code]`` are paths relative to the page."""
    payload = {"kit_id": kit_id, "trials": list(trials), "videos": videos}
    js = json.dumps(payload, sort_keys=True).replace("</", "<\\/")
    return (_PAGE.replace("__TITLE__", html.escape(title)).replace("__N__", str(len(trials)))
            .replace("__ANSWERS_FORMAT__", ANSWERS_FORMAT).replace("__KIT__", js))


def _read_json(path, what):
    path = Path(path)
    if not path.is_file():
        raise EvaluationError(f"{path}: no such {what} file")
    try:
        return json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise EvaluationError(f"{path}: not valid JSON ({e})") from None


def read_kit(path) -> dict:
    """``kit.json`` of a kit directory (or the file), checked."""
    path = Path(path)
    f = path / "kit.json" if path.is_dir() else path
    kit = _read_json(f, "kit.json")
    if not isinstance(kit, dict) or kit.get("format") != KIT_FORMAT:
        raise EvaluationError(f"{f}: not a torchlip A/B kit")
    return kit


def read_answers(path) -> dict:
    """An ``answers.json`` saved by the test page, checked (each answer names its trial, input, left and
    right condition codes and ``choice`` ``"left"`` or ``"right"``; no trial answered twice)."""
    a = _read_json(path, "answers")
    if not isinstance(a, dict) or a.get("format") != ANSWERS_FORMAT or not isinstance(a.get("answers"), list):
        raise EvaluationError(f"{path}: not an answers file of the torchlip A/B test page")
    seen = set()
    for i, x in enumerate(a["answers"]):
        if not isinstance(x, dict) or not all(k in x for k in ("trial", "input", "left", "right", "choice")):
            raise EvaluationError(f"{path}: answer {i} lacks trial/input/left/right/choice")
        if x["choice"] not in ("left", "right"):
            raise EvaluationError(f"{path}: answer {i}: choice {x['choice']!r} is not 'left' or 'right'")
        if x["left"] == x["right"]:
            raise EvaluationError(f"{path}: answer {i}: the same condition on both sides")
        if x["trial"] in seen:
            raise EvaluationError(f"{path}: trial {x['trial']} answered twice")
        seen.add(x["trial"])
    a["_path"] = str(path)
    return a


def ab_results(answer_sets: Sequence[dict], kit: Optional[dict] = None, confidence: float = 0.95) -> dict:
    """Positive scores with Wilson intervals, pairwise preferences and consistency (module docstring).
    With ``kit``, answers must belong to it (kit id, trial contents) and conditions get their names."""
    from torchlip.metrics import wilson_interval

    names = {}
    if kit is not None:
        names = {c: v["name"] for c, v in kit["conditions"].items()}
        by_trial = {t["trial"]: t for t in kit["trials"]}
    total = {}
    preferred = {}
    pairs = {}
    repeats = {}
    n_answers = 0
    for a in answer_sets:
        where = a.get("_path", "answers")
        if kit is not None:
            if a.get("kit_id") != kit["kit_id"]:
                raise EvaluationError(f"{where}: answers to kit {a.get('kit_id')!r}, not to this kit ({kit['kit_id']})")
        for x in a["answers"]:
            if kit is not None:
                t = by_trial.get(x["trial"])
                if t is None or (t["input"], t["left"], t["right"]) != (x["input"], x["left"], x["right"]):
                    raise EvaluationError(f"{where}: trial {x['trial']} does not match the kit's trial list")
            win = x["left"] if x["choice"] == "left" else x["right"]
            lose = x["right"] if win == x["left"] else x["left"]
            n_answers += 1
            for c in (win, lose):
                total[c] = total.get(c, 0) + 1
                preferred.setdefault(c, 0)
            preferred[win] += 1
            key = tuple(sorted((win, lose)))
            p = pairs.setdefault(key, {key[0]: 0, key[1]: 0})
            p[win] += 1
            repeats.setdefault((where, a.get("participant", ""), x["input"], key), []).append(win)
    if not n_answers:
        raise EvaluationError("no answers to analyse")
    codes = sorted(total, key=lambda c: (len(c), c))
    conditions = {}
    for c in codes:
        k, n = preferred[c], total[c]
        lo, hi = wilson_interval(k, n, confidence)
        conditions[c] = {"name": names.get(c, c), "preferred": k, "trials": n, "percent": 100.0 * k / n,
                         "ci_low": 100.0 * lo, "ci_high": 100.0 * hi}
    doubles = [v for v in repeats.values() if len(v) == 2]
    consistent = sum(v[0] == v[1] for v in doubles)
    return {
        "n_answers": n_answers,
        "n_answer_files": len(answer_sets),
        "confidence": confidence,
        "conditions": conditions,
        "pairs": [{"a": a, "b": b, "a_name": names.get(a, a), "b_name": names.get(b, b), "a_preferred": v[a],
                   "b_preferred": v[b], "trials": v[a] + v[b]} for (a, b), v in sorted(pairs.items())],
        "repeated_pairs": len(doubles),
        "consistent_pairs": consistent,
        "consistency": (100.0 * consistent / len(doubles)) if doubles else None,
    }


def results_markdown(res: dict) -> str:
    pc = int(round(100 * res["confidence"]))
    lines = [f"Positive scores: share of each condition's trials in which it was preferred ({res['n_answers']} "
             f"answers, {res['n_answer_files']} answer file(s)); Wilson {pc} % interval.", "",
             f"| condition | preferred | trials | positive (%) | {pc} % CI (%) |", "|---|---:|---:|---:|---:|"]
    for c, v in res["conditions"].items():
        label = v["name"] if v["name"] == c else f"{v['name']} ({c})"
        lines.append(f"| {label} | {v['preferred']} | {v['trials']} | {v['percent']:.1f} | "
                     f"{v['ci_low']:.1f}–{v['ci_high']:.1f} |")
    lines += ["", "| pair | first preferred | second preferred |", "|---|---:|---:|"]
    for p in res["pairs"]:
        lines.append(f"| {p['a_name']} vs {p['b_name']} | {p['a_preferred']} | {p['b_preferred']} |")
    cons = res["consistency"]
    lines += ["", f"Consistency: {res['consistent_pairs']} of {res['repeated_pairs']} repeated pairs answered the same "
              f"way" + (f" ({cons:.1f} %)." if cons is not None else " (no repeated pair answered in both orders).")]
    return "\n".join(lines) + "\n"


def _csv_cell(text: str) -> str:
    text = str(text)
    return '"' + text.replace('"', '""') + '"' if any(c in text for c in ',"\n') else text


def plot_results(path, res: dict) -> None:
    """The seed's Fig. 6: positive score (%) per condition with its Wilson interval, as a PNG."""
    from torchlip.evaluation.figures import _figure
    from torchlip.io import atomic_path

    items = list(res["conditions"].values())
    fig = _figure(max(3.5, 1.2 * len(items) + 1.5), 3.4)
    ax = fig.add_axes([0.14, 0.16, 0.82, 0.72])
    x = list(range(len(items)))
    pct = [v["percent"] for v in items]
    err = [[p - v["ci_low"] for p, v in zip(pct, items)], [v["ci_high"] - p for p, v in zip(pct, items)]]
    ax.bar(x, pct, color="0.7", edgecolor="k", yerr=err, capsize=4)
    ax.axhline(50, color="0.4", lw=0.7, ls=":")
    ax.set_xticks(x)
    ax.set_xticklabels([v["name"] for v in items], fontsize=8)
    ax.set_ylim(0, 100)
    ax.set_ylabel("positive scores (%)", fontsize=8)
    ax.tick_params(labelsize=7)
    pc = int(round(100 * res["confidence"]))
    ax.set_title(f"Preference ({res['n_answers']} answers, {pc} % Wilson intervals)", fontsize=9)
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(str(tmp), format="png")


# --- rendering -----------------------------------------------------------------------------------------------


class _Renderer:
    """The built-in face and its rig, built once for all clips of a kit."""

    def __init__(self, fps: float, size: tuple):
        from torchlip.animation import LipRig, default_face

        self.mesh, self.spec = default_face()
        self.rig = LipRig(self.mesh.vertices, self.mesh.faces, self.spec)
        self.fps, self.size = float(fps), tuple(int(v) for v in size)

    def frames(self, values, names, frame_rate):
        import numpy as np
        import torch

        from torchlip.animation.export import Trajectory, align_features
        from torchlip.animation.rig import resample

        traj = Trajectory(np.asarray(values, dtype=np.float64), tuple(names), float(frame_rate))
        feats = align_features(traj, self.spec.features, self.spec.calibrated_neutral())
        feats = resample(torch.as_tensor(feats), traj.fps, self.fps)
        with torch.no_grad():
            return self.rig(feats).double().numpy()


def render_clip(path, renderer: _Renderer, values, names, frame_rate: float, audio_path) -> None:
    """Write an H.264 MP4 of the face (front view, whole frame) moved by ``values (T, D)`` (mm, columns
    ``names``, at ``frame_rate``) with ``audio_path`` muxed as AAC."""
    import numpy as np

    try:
        import imageio_ffmpeg
    except ImportError as e:
        raise ImportError("the A/B kit's videos need imageio-ffmpeg: pip install imageio-ffmpeg") from e
    from torchlip.animation.video import _Figure
    from torchlip.io import atomic_path

    frames = renderer.frames(values, names, frame_rate)
    fig = _Figure(renderer.mesh, renderer.mesh.vertices, None, (), renderer.fps, size=renderer.size)
    try:
        fig.ax.set_position([0, 0, 1, 1])
        h, w = fig.draw(frames[0]).shape[:2]
        with atomic_path(path) as tmp:
            writer = imageio_ffmpeg.write_frames(str(tmp), (w, h), fps=renderer.fps, codec="libx264",
                                                 pix_fmt_out="yuv420p", macro_block_size=8,
                                                 audio_path=str(audio_path), audio_codec="aac",
                                                 output_params=["-shortest"])
            writer.send(None)
            for f in frames:
                writer.send(np.ascontiguousarray(fig.draw(f)))
            writer.close()
    finally:
        fig.close()


def build_kit(out_dir, model_dirs: Sequence[str], original: bool = False, n_inputs: int = 6, seed: int = 0,
              data: Optional[str] = None, fps: float = 25.0, size=(320, 280), progress: bool = True) -> dict:
    """Render the kit (module docstring) into ``out_dir``; returns ``kit.json``'s content.

    Inputs are drawn from the first model's test split (or every utterance with motion in ``data``); the
    original condition is the recorded motion's static lip features (the first model's front end)."""
    from torchlip.corpus import FeatureCache
    from torchlip.evaluation.data import config_of, feature_config, load_synthesizer, model_info, test_corpus
    from torchlip.features.audio import save_audio
    from torchlip.io import atomic_dir
    from torchlip.progress import progress as show_progress

    if not model_dirs:
        raise EvaluationError("--ab-kit needs --models")
    if int(size[0]) % 8 or int(size[1]) % 8 or min(size) < 16:
        raise EvaluationError(f"--size {size[0]}x{size[1]}: width and height must be multiples of 8 (H.264 blocks)")
    if not fps > 0:
        raise EvaluationError(f"--fps must be > 0, got {fps}")
    models = [load_synthesizer(d) for d in model_dirs]
    infos = [model_info(d) for d in model_dirs]
    labels = [i["name"] for i in infos]
    labels = [f"{l} ({d})" if labels.count(l) > 1 else l for l, d in zip(labels, model_dirs)]
    meta0 = models[0][1]
    corpus = test_corpus(meta0, data, model_dirs[0])
    inputs = choose_inputs([u.id for u in corpus if u.has_motion], n_inputs, seed)
    codes = condition_codes(len(models) + bool(original))
    conditions = {c: {"name": l, "kind": "model", "model_dir": str(d)} for c, l, d in zip(codes, labels, model_dirs)}
    if original:
        conditions[codes[-1]] = {"name": "original", "kind": "original"}
    trials = trial_list(codes, inputs, seed)
    kit_id = _kit_id(trials)
    cache = FeatureCache(config_of(meta0).features.cache, feature_config(meta0))
    renderer = _Renderer(fps, size)
    videos = {u: {} for u in inputs}
    with atomic_dir(out_dir) as tmp, tempfile.TemporaryDirectory() as scratch:
        (tmp / "videos").mkdir()
        jobs = [(u, c) for u in inputs for c in codes]
        bar = show_progress(total=len(jobs), desc="render", unit="clip", enabled=progress)
        for u in inputs:
            utt = corpus[u]
            audio = utt.load_audio()
            wav = Path(scratch) / f"{u}.wav"
            save_audio(wav, audio.waveform, audio.sample_rate)
            for c in codes:
                if conditions[c]["kind"] == "original":
                    feats = cache.get(utt)
                    D = len(feats.lip_names) // 3
                    values, names, rate = feats.lips[:, :D].numpy(), feats.lip_names[:D], 1.0 / feats.frame_shift
                else:
                    synth = models[codes.index(c)][0]
                    out = synth.synth(audio.waveform, audio.sample_rate)
                    values, names, rate = out.trajectory.detach().cpu().numpy(), out.lip_names, out.frame_rate
                rel = f"videos/{u}_{c}.mp4"
                render_clip(tmp / rel, renderer, values, names, rate, wav)
                videos[u][c] = rel
                bar.update()
        bar.close()
        kit = {"format": KIT_FORMAT, "version": 1, "kit_id": kit_id, "seed": seed, "fps": fps,
               "size": list(size), "conditions": conditions, "inputs": inputs, "videos": videos, "trials": trials,
               "models": infos}
        (tmp / "kit.json").write_text(json.dumps(kit, indent=1) + "\n")
        rows = ["trial,input,left,right,left_name,right_name"]
        rows += [f"{t['trial']},{t['input']},{t['left']},{t['right']},{_csv_cell(conditions[t['left']]['name'])},"
                 f"{_csv_cell(conditions[t['right']]['name'])}" for t in trials]
        (tmp / "trials.csv").write_text("\n".join(rows) + "\n")
        (tmp / "index.html").write_text(kit_page(kit_id, trials, videos))
    return kit
