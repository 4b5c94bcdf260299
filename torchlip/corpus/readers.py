"""Corpus readers, one function per layout; each returns a lazy :class:`~torchlip.corpus.base.Corpus`.

=============  ===================================================================================  ==========
layout         files                                                                                lips
=============  ===================================================================================  ==========
``stem-e2va``  ``wavfiles/<id>.wav`` (48 kHz) + ``matfiles/<id>.mat`` (one variable ``<id>``, 250 Hz,   width
               7 sensors x (x, y, z, phi, theta, rms): UL, LL, left, right corner, tongue root/mid/tip)
``mocha``      ``<id>.wav`` + ``<id>.ema`` (ASCII rows ``time flag ch1..ch20`` or EST ``Track``,       protrusion
               500 Hz, 1/100 mm) + optional ``<id>.lab`` (seconds)                                  (vs UI)
``haskins``    ``<id>.mat`` MVIEW struct array: AUDIO (44.1 kHz) and sensors at 100 Hz, ARPAbet       protrusion
               ``PHONES`` with ``OFFS = [start, end]`` s                                            (head frame)
``xrmb``       ``<id>.wav`` + ``<id>.txy`` (time us, x/y um for UL LL T1-T4 MNI MNM; ``1000000`` =     protrusion
               missing) + optional ``<id>.lab`` (seconds)                                           (head frame)
``generic``    ``audio/<id>.wav`` + ``motion/<id>.{csv,npy,c3d}`` + optional                         from
               ``labels/<id>.{lab,TextGrid}``; ``corpus.json`` gives rate, marker names, lip markers  corpus.json
=============  ===================================================================================  ==========

``.mat`` files are read with :func:`scipy.io.loadmat` (SciPy is imported on use).
"""

from __future__ import annotations

import json
import os
import re
from functools import partial
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from torchlip.corpus.base import Corpus, CorpusError, LipSpec, Motion, Utterance
from torchlip.corpus.labels import Segment, read_lab, read_textgrid
from torchlip.features.audio import Audio, AudioError, check_audio, load_audio

__all__ = [
    "read_stem_e2va",
    "read_mocha",
    "read_haskins",
    "read_xrmb",
    "read_generic",
    "open_corpus",
    "DEMO_CORPUS",
    "open_demo_corpus",
    "read_mocha_ema",
    "read_xrmb_txy",
    "STEM_SENSORS",
    "MOCHA_CHANNELS",
    "XRMB_PELLETS",
]


def _loadmat(path, **kw):
    try:
        import scipy.io
    except ImportError:
        raise ImportError("reading .mat files needs SciPy: pip install scipy") from None
    try:
        return scipy.io.loadmat(str(path), **kw)
    except Exception as e:
        raise CorpusError(f"{path}: unreadable MATLAB file ({e})") from None


def _corpus_audio(path) -> Audio:
    """A corpus recording: unreadable, empty, silent or non-finite audio raises :class:`AudioError`; clipping
    does not (clipped speech is still speech: :func:`torchlip.corpus.screen_features` measures and reports it)."""
    return load_audio(path, max_clipped_fraction=None)


def _missing(path: Path, partner: Path):
    """Loader of a file that is not there: the utterance is listed, and excluded when its data is read."""
    raise CorpusError(f"{partner}: no matching {path} (the utterance's other half is missing)")


def _require_dir(root: Path, what: str) -> Path:
    root = Path(root)
    if not root.is_dir():
        raise CorpusError(f"{root}: not a directory ({what} corpus root)")
    return root


# ------------------------------------------------------------------------------------------------ STEM-E2VA

STEM_SENSORS = ("UL", "LL", "LC", "RC", "TR", "TM", "TT")
STEM_FIELDS = ("x", "y", "z", "phi", "theta", "rms")
STEM_RATE = 250.0


def _stem_motion(path: Path) -> Motion:
    m = _loadmat(path)
    keys = [k for k in m if not k.startswith("__")]
    key = path.stem if path.stem in m else (keys[0] if len(keys) == 1 else None)
    if key is None:
        raise CorpusError(f"{path}: expected one variable named {path.stem!r}, found {keys}")
    a = np.asarray(m[key], dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 6 * len(STEM_SENSORS):
        raise CorpusError(f"{path}: expected an array (frames, 42), got shape {a.shape}")
    markers = {s: torch.from_numpy(np.ascontiguousarray(a[:, 6 * i : 6 * i + 3])) for i, s in enumerate(STEM_SENSORS)}
    return Motion(markers, STEM_RATE, LipSpec("UL", "LL", left="LC", right="RC"))


def read_stem_e2va(root) -> Corpus:
    """STEM-E2VA layout: ``wavfiles/*.wav`` + ``matfiles/*.mat``; ids like ``CXYFIA01`` (speaker = first 3)."""
    root = _require_dir(root, "stem-e2va")
    wdir, mdir = root / "wavfiles", root / "matfiles"
    if not wdir.is_dir() or not mdir.is_dir():
        raise CorpusError(f"{root}: expected wavfiles/ and matfiles/ folders")
    utts = []
    for wav in sorted(wdir.glob("*.wav")):
        mat = mdir / (wav.stem + ".mat")
        uid = wav.stem
        meta = {}
        mm = re.fullmatch(r"([A-Z]{3})([FM])([A-Z]{2})(\d+)", uid)
        if mm:
            meta = {"gender": mm.group(2), "emotion": mm.group(3), "text": mm.group(4)}
        if mat.exists():
            utts.append(Utterance(uid, uid[:3], (wav, mat), partial(_corpus_audio, wav), partial(_stem_motion, mat),
                                  None, meta))
        else:
            utts.append(Utterance(uid, uid[:3], (wav,), partial(_corpus_audio, wav), partial(_missing, mat, wav),
                                  None, meta))
    if not utts:
        raise CorpusError(f"{wdir}: no .wav files")
    return Corpus("stem-e2va", root, utts, "stem-e2va")


# ------------------------------------------------------------------------------------------------ MOCHA

# 0-based channel index (after the time and flag columns) of (x, y) per coil
MOCHA_CHANNELS = {"UI": (0, 5), "LI": (1, 6), "UL": (2, 7), "LL": (3, 8), "TT": (4, 9), "TB": (10, 15),
                  "TD": (11, 16), "V": (12, 17), "BN": (14, 19)}
MOCHA_RATE = 500.0


def read_mocha_ema(path) -> tuple[np.ndarray, float]:
    """MOCHA ``.ema`` (ASCII rows, or EST ``Track`` header + ASCII/binary frames).

    Returns ``(channels (T, 20) float64 in 1/100 mm, rate)``; the rate comes from the time column.
    """
    path = Path(path)
    raw = path.read_bytes()
    if raw.startswith(b"EST_File"):
        end = raw.find(b"EST_Header_End")
        if end < 0:
            raise CorpusError(f"{path}: EST header without EST_Header_End")
        header = {}
        for line in raw[:end].decode("latin-1").splitlines()[1:]:
            parts = line.split(None, 1)
            if len(parts) == 2:
                header[parts[0]] = parts[1].strip()
        body = raw[raw.index(b"\n", end) + 1 :]
        try:
            nf, nc = int(header["NumFrames"]), int(header["NumChannels"])
        except (KeyError, ValueError):
            raise CorpusError(f"{path}: EST header lacks NumFrames/NumChannels") from None
        if header.get("DataType", "ascii") == "binary":
            dt = ">f4" if header.get("ByteOrder", "10") == "10" else "<f4"
            need = nf * (nc + 2) * 4
            if len(body) < need:
                raise CorpusError(f"{path}: truncated EST data ({len(body)} of {need} bytes)")
            a = np.frombuffer(body[:need], dtype=dt).astype(np.float64).reshape(nf, nc + 2)
        else:
            a = np.loadtxt(body.decode("latin-1").splitlines(), dtype=np.float64, ndmin=2)
    else:
        try:
            a = np.loadtxt(path, dtype=np.float64, ndmin=2)
        except ValueError as e:
            raise CorpusError(f"{path}: not an ASCII EMA table ({e})") from None
    if a.shape[0] < 2 or a.shape[1] < 22:
        raise CorpusError(f"{path}: expected rows 'time flag' + 20 channels, got shape {a.shape}")
    dt = np.median(np.diff(a[:, 0]))
    rate = float(np.round(1.0 / dt, 1)) if dt > 0 else MOCHA_RATE  # float32 EST times: 0.1 Hz
    return a[:, 2:22], rate


def _mocha_motion(path: Path) -> Motion:
    ch, rate = read_mocha_ema(path)
    ch = ch / 100.0  # mm
    markers = {k: torch.from_numpy(np.ascontiguousarray(ch[:, [x, y]])) for k, (x, y) in MOCHA_CHANNELS.items()}
    # x grows towards the back of the mouth (tongue dorsum > tip > incisor > lips): forward is -x
    return Motion(markers, rate, LipSpec("UL", "LL", reference="UI", forward_axis=0, forward_sign=-1.0))


def read_mocha(root) -> Corpus:
    """MOCHA-TIMIT: ``<id>.wav`` + ``<id>.ema`` (+ ``<id>.lab``) in one folder; speaker = id before ``_``."""
    root = _require_dir(root, "mocha")
    utts = []
    for ema in sorted(root.glob("*.ema")):
        wav = ema.with_suffix(".wav")
        audio = partial(_corpus_audio, wav) if wav.exists() else partial(_missing, wav, ema)
        lab = ema.with_suffix(".lab")
        files = ((wav,) if wav.exists() else ()) + (ema,) + ((lab,) if lab.exists() else ())
        labels = partial(read_lab, lab, "seconds") if lab.exists() else None
        utts.append(Utterance(ema.stem, ema.stem.split("_")[0], files, audio, partial(_mocha_motion, ema), labels))
    if not utts:
        raise CorpusError(f"{root}: no .ema files")
    return Corpus("mocha", root, utts, "mocha")


# ------------------------------------------------------------------------------------------------ Haskins

def _haskins_records(path: Path) -> dict:
    m = _loadmat(path, squeeze_me=True, struct_as_record=False)
    keys = [k for k in m if not k.startswith("__")]
    if len(keys) != 1:
        raise CorpusError(f"{path}: expected one MVIEW struct array, found variables {keys}")
    recs = np.atleast_1d(m[keys[0]])
    out = {}
    for r in recs:
        if not hasattr(r, "NAME") or not hasattr(r, "SIGNAL"):
            raise CorpusError(f"{path}: records lack NAME/SIGNAL fields")
        out[str(r.NAME)] = r
    if "AUDIO" not in out:
        raise CorpusError(f"{path}: no AUDIO record (have {sorted(out)})")
    return out


def _haskins_audio(path: Path) -> Audio:
    r = _haskins_records(path)["AUDIO"]
    w = torch.as_tensor(np.asarray(r.SIGNAL, dtype=np.float32).reshape(1, -1))
    sr = int(round(float(r.SRATE)))
    peak = float(w.abs().max()) if w.numel() else 0.0
    if peak > 1.0:  # integer-scaled samples
        w = w / 32768.0 if peak <= 32768 else w / peak
    check_audio(w, sr, f"{path}:AUDIO", max_clipped_fraction=None)
    return Audio(w, sr)


HASKINS_SENSORS = ("TR", "TB", "TT", "UL", "LL", "ML", "JAW", "JAWL")


def _haskins_motion(path: Path) -> Motion:
    recs = _haskins_records(path)
    markers, rate = {}, None
    for name, r in recs.items():
        if name == "AUDIO":
            continue
        sig = np.asarray(r.SIGNAL, dtype=np.float64)
        if sig.ndim != 2 or sig.shape[1] < 3:
            continue
        sr = float(r.SRATE)
        if rate is None:
            rate = sr
        elif sr != rate:
            raise CorpusError(f"{path}: sensors at different rates ({rate} and {sr} Hz)")
        markers[name] = torch.from_numpy(np.ascontiguousarray(sig[:, :3]))
    if "UL" not in markers or "LL" not in markers:
        raise CorpusError(f"{path}: no UL/LL sensors (have {sorted(markers)})")
    # head-corrected coordinates, x anterior (lips at +x, tongue root at -x); one corner sensor (ML) only
    return Motion(markers, rate, LipSpec("UL", "LL", reference=None, forward_axis=0, forward_sign=1.0))


def _haskins_labels(path: Path, field: str = "PHONES") -> list[Segment]:
    r = _haskins_records(path)["AUDIO"]
    items = np.atleast_1d(getattr(r, field, []))
    out = []
    for p in items:
        offs = np.atleast_1d(np.asarray(p.OFFS, dtype=np.float64))
        if offs.size < 2:
            raise CorpusError(f"{path}: {field} entry {p.LABEL!r} has no [start, end]")
        out.append(Segment(float(offs[0]), float(offs[1]), str(p.LABEL)))
    return out


def _haskins_text(path: Path) -> Optional[str]:
    """The AUDIO record's SENTENCE field (the prompt read), or ``None`` when it is absent or empty."""
    text = str(getattr(_haskins_records(path)["AUDIO"], "SENTENCE", "") or "").strip()
    return text or None


def read_haskins(root) -> Corpus:
    """Haskins IEEE (MVIEW ``.mat`` per utterance); speaker = id before the first ``_``."""
    root = _require_dir(root, "haskins")
    utts = []
    for mat in sorted(root.glob("*.mat")):
        utts.append(Utterance(mat.stem, mat.stem.split("_")[0], (mat,), partial(_haskins_audio, mat),
                              partial(_haskins_motion, mat), partial(_haskins_labels, mat),
                              _text=partial(_haskins_text, mat)))
    if not utts:
        raise CorpusError(f"{root}: no .mat files")
    return Corpus("haskins", root, utts, "haskins")


# ------------------------------------------------------------------------------------------------ XRMB

XRMB_PELLETS = ("UL", "LL", "T1", "T2", "T3", "T4", "MNI", "MNM")
XRMB_MISSING = 1000000


def read_xrmb_txy(path) -> tuple[dict, float]:
    """``.txy`` -> ``({pellet: (T, 2) mm, NaN where missing}, rate)``; rate from the time column (us)."""
    path = Path(path)
    try:
        a = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise CorpusError(f"{path}: not a tab-separated .txy table ({e})") from None
    if a.shape[1] != 1 + 2 * len(XRMB_PELLETS) or a.shape[0] < 2:
        raise CorpusError(f"{path}: expected {1 + 2 * len(XRMB_PELLETS)} columns, got shape {a.shape}")
    step = np.median(np.diff(a[:, 0]))
    if step <= 0:
        raise CorpusError(f"{path}: time column is not increasing")
    xy = a[:, 1:].copy()
    xy[xy == XRMB_MISSING] = np.nan
    xy /= 1000.0
    markers = {p: torch.from_numpy(np.ascontiguousarray(xy[:, 2 * i : 2 * i + 2])) for i, p in enumerate(XRMB_PELLETS)}
    return markers, 1e6 / step


def _xrmb_motion(path: Path) -> Motion:
    markers, rate = read_xrmb_txy(path)
    # coordinates relative to the maxillary occlusal plane with the origin at the incisors, x anterior
    return Motion(markers, rate, LipSpec("UL", "LL", reference=None, forward_axis=0, forward_sign=1.0))


def read_xrmb(root) -> Corpus:
    """XRMB: ``<id>.wav`` + ``<id>.txy`` (+ ``<id>.lab``); speaker = id before ``_``."""
    root = _require_dir(root, "xrmb")
    utts = []
    for txy in sorted(root.glob("*.txy")):
        wav = txy.with_suffix(".wav")
        audio = partial(_corpus_audio, wav) if wav.exists() else partial(_missing, wav, txy)
        lab = txy.with_suffix(".lab")
        files = ((wav,) if wav.exists() else ()) + (txy,) + ((lab,) if lab.exists() else ())
        labels = partial(read_lab, lab, "seconds") if lab.exists() else None
        utts.append(Utterance(txy.stem, txy.stem.split("_")[0], files, audio, partial(_xrmb_motion, txy), labels))
    if not utts:
        raise CorpusError(f"{root}: no .txy files")
    return Corpus("xrmb", root, utts, "xrmb")


# ------------------------------------------------------------------------------------------------ generic

GENERIC_CONFIG = "corpus.json"


def _generic_config(root: Path) -> dict:
    p = root / GENERIC_CONFIG
    if not p.exists():
        return {}
    try:
        cfg = json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise CorpusError(f"{p}: invalid JSON ({e})") from None
    if not isinstance(cfg, dict):
        raise CorpusError(f"{p}: expected a JSON object")
    return cfg


def _lipspec(cfg: dict, path: Path) -> LipSpec:
    lips = dict(cfg.get("lips", {}))
    allowed = {"ul", "ll", "left", "right", "reference", "forward_axis", "forward_sign"}
    bad = set(lips) - allowed
    if bad:
        raise CorpusError(f"{path}: unknown keys in 'lips': {sorted(bad)}")
    return LipSpec(**lips)


def _generic_motion(path: Path, cfg: dict, cfg_path: Path) -> Motion:
    spec = _lipspec(cfg, cfg_path)
    suffix = path.suffix.lower()
    if suffix == ".c3d":
        from torchlip.corpus.c3d import read_c3d

        markers, rate = read_c3d(path)
        if "motion_rate" in cfg and abs(float(cfg["motion_rate"]) - rate) > 1e-3 * rate:
            raise CorpusError(f"{path}: C3D rate {rate} Hz disagrees with corpus.json motion_rate {cfg['motion_rate']}")
        return Motion(markers, rate, spec)
    if "motion_rate" not in cfg:
        raise CorpusError(f"{cfg_path}: 'motion_rate' (frames per second) is required for {suffix} motion files")
    rate = float(cfg["motion_rate"])
    if suffix == ".npy":
        a = np.load(path, allow_pickle=False)
        names = cfg.get("markers")
        if a.ndim != 3 or not names or len(names) != a.shape[1]:
            raise CorpusError(f"{path}: expected (frames, markers, coords) with corpus.json 'markers' naming "
                              f"each marker, got shape {a.shape} and markers {names}")
        a = a.astype(np.float64)
        return Motion({n: torch.from_numpy(np.ascontiguousarray(a[:, i])) for i, n in enumerate(names)}, rate, spec)
    if suffix == ".csv":
        with open(path, encoding="utf-8") as f:
            header = f.readline().strip().split(",")
        try:
            a = np.genfromtxt(path, delimiter=",", skip_header=1, dtype=np.float64, ndmin=2, missing_values="", filling_values=np.nan)
        except ValueError as e:
            raise CorpusError(f"{path}: unreadable CSV ({e})") from None
        cols = {}
        for j, h in enumerate(header):
            mm = re.fullmatch(r"\s*(.+?)[_.]([xyzXYZ])\s*", h)
            if mm is None:
                if h.strip().lower() in ("time", "t", "frame"):
                    continue
                raise CorpusError(f"{path}: column {h!r} is not '<marker>_x|y|z' (or time/frame)")
            cols.setdefault(mm.group(1), {})[mm.group(2).lower()] = j
        markers = {}
        for name, axes in cols.items():
            order = [axes[k] for k in "xyz" if k in axes]
            if [k for k in "xyz" if k in axes] not in (["x", "y"], ["x", "y", "z"]):
                raise CorpusError(f"{path}: marker {name!r} needs x,y or x,y,z columns, has {sorted(axes)}")
            markers[name] = torch.from_numpy(np.ascontiguousarray(a[:, order]))
        return Motion(markers, rate, spec)
    raise CorpusError(f"{path}: unsupported motion format {suffix!r} (csv, npy, c3d)")


def read_generic(root) -> Corpus:
    """Generic layout: ``audio/*.wav``, ``motion/<id>.{csv,npy,c3d}``, optional ``labels/<id>.{lab,TextGrid}``.

    ``corpus.json`` (optional for C3D) holds ``motion_rate``, ``markers`` (for ``.npy``), ``lips``
    (:class:`~torchlip.corpus.base.LipSpec` fields), ``speaker`` (default: the corpus folder name) and
    ``label_units`` (``auto``/``htk``/``seconds``). CSV columns are ``<marker>_x``, ``<marker>_y``
    (``_z``), optionally ``time``; empty cells and NaN are missing samples.
    """
    root = _require_dir(root, "generic")
    adir, mdir, ldir = root / "audio", root / "motion", root / "labels"
    if not adir.is_dir():
        raise CorpusError(f"{root}: expected an audio/ folder")
    cfg = _generic_config(root)
    cfg_path = root / GENERIC_CONFIG
    speaker = str(cfg.get("speaker", root.name))
    units = cfg.get("label_units", "auto")
    utts = []
    for wav in sorted(p for p in adir.iterdir() if p.suffix.lower() in (".wav", ".flac")):
        uid = wav.stem
        motion = [p for p in (mdir / f"{uid}.{e}" for e in ("csv", "npy", "c3d")) if p.exists()] if mdir.is_dir() else []
        if len(motion) > 1:
            raise CorpusError(f"{uid}: several motion files {motion}")
        labs = [p for p in (ldir / f"{uid}.{e}" for e in ("lab", "TextGrid")) if p.exists()] if ldir.is_dir() else []
        files = (wav,) + tuple(motion) + tuple(labs[:1]) + ((cfg_path,) if cfg_path.exists() else ())
        mload = partial(_generic_motion, motion[0], cfg, cfg_path) if motion else None
        lload = None
        if labs:
            lload = partial(read_lab, labs[0], units) if labs[0].suffix == ".lab" else partial(read_textgrid, labs[0])
        utts.append(Utterance(uid, speaker, files, partial(_corpus_audio, wav), mload, lload))
    if not utts:
        raise CorpusError(f"{adir}: no audio files")
    return Corpus(str(cfg.get("name", root.name)), root, utts, "generic")


DEMO_CORPUS = Path(__file__).resolve().parent / "vtl_demo"
"""The shipped demo corpus: 150 utterances generated by :func:`torchlip.corpus.vtl.generate_corpus` with seed 0."""


def open_demo_corpus() -> Corpus:
    """The shipped VocalTractLab demo corpus as a :class:`~torchlip.corpus.base.Corpus` (no VTL needed)."""
    if not (DEMO_CORPUS / "corpus.json").exists():
        raise FileNotFoundError(f"{DEMO_CORPUS}: demo corpus missing; regenerate it with python -m torchlip.corpus.vtl {DEMO_CORPUS}")
    return read_generic(DEMO_CORPUS)


LAYOUTS = {"stem-e2va": read_stem_e2va, "mocha": read_mocha, "haskins": read_haskins, "xrmb": read_xrmb,
           "generic": read_generic}


def open_corpus(root, layout: Optional[str] = None) -> Corpus:
    """Open ``root`` with the reader for ``layout``, or guess the layout from the files present.

    ``root = "demo"`` opens the shipped VocalTractLab demo corpus (:func:`torchlip.corpus.open_demo_corpus`).
    """
    if str(root) == "demo" and not Path("demo").exists():
        return open_demo_corpus()
    root = _require_dir(root, layout or "a")
    if layout is None:
        if (root / "wavfiles").is_dir() and (root / "matfiles").is_dir():
            layout = "stem-e2va"
        elif (root / "audio").is_dir():
            layout = "generic"
        elif any(root.glob("*.ema")):
            layout = "mocha"
        elif any(root.glob("*.txy")):
            layout = "xrmb"
        elif any(root.glob("*.mat")):
            layout = "haskins"
        else:
            raise CorpusError(f"{root}: cannot tell the corpus layout; pass layout= one of {sorted(LAYOUTS)}")
    if layout not in LAYOUTS:
        raise CorpusError(f"unknown layout {layout!r}; expected one of {sorted(LAYOUTS)}")
    return LAYOUTS[layout](root)


def open_corpora(roots, layout: Optional[str] = None) -> Corpus:
    """Several corpus folders as one :class:`~torchlip.corpus.base.Corpus` (``train.py --data A --data B``): the
    utterances of each folder in order, each with the speaker its reader names (STEM-E2VA: the first three
    letters of the id; the generic layout: ``corpus.json`` ``speaker``, else the folder name; MOCHA, Haskins,
    XRMB: the id before ``_``); ``.folders`` maps every id to its folder. ``layout`` applies to every folder (``None``: guessed per folder). One folder
    is :func:`open_corpus`; an utterance id in two folders is an error naming both."""
    roots = [roots] if isinstance(roots, (str, os.PathLike)) else list(roots)
    if not roots:
        raise CorpusError("no corpus folders given")
    if len(roots) == 1:
        return open_corpus(roots[0], layout)
    corpora = [open_corpus(r, layout) for r in roots]
    seen, utts = {}, []
    for c in corpora:
        for u in c:
            if u.id in seen:
                raise CorpusError(f"utterance {u.id!r} is in both {seen[u.id]} and {c.root}: pooled corpora need "
                                  "distinct utterance ids")
            seen[u.id] = c.root
            utts.append(u)
    layouts = sorted({c.layout for c in corpora})
    pooled = Corpus("+".join(c.name for c in corpora), corpora[0].root, utts, layouts[0] if len(layouts) == 1 else "")
    pooled.folders = {k: str(v) for k, v in seen.items()}  # utterance id -> its folder (max_utterances per folder)
    return pooled
