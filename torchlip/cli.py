"""The ``torchlip`` command: ``torchlip animate`` (trajectories → animation files) and ``torchlip view``.

    torchlip animate --audio speech.wav --out talk.glb                 # with a trained model (models/default)
    torchlip animate --trajectory traj.csv --out talk.glb [--mesh face.obj --rig rig.json] [--fps 30]
    torchlip animate --trajectory traj.csv --audio speech.wav --out talk.mp4
    torchlip animate --audio speech.wav --out talk.json --format rhubarb-json [--text dialog.txt]
    torchlip animate --audio speech.wav --out talk.glb --recognizer pocketsphinx    # real English speech
    torchlip animate --audio speech.wav --avatar my.glb --out talking.glb         # your own avatar's morph targets
    torchlip animate --units speech.lab --audio speech.wav --out talk.json --format rhubarb-json
    torchlip animate --audio speech.wav --out talk.json --format arkit-json   # weights for engines (see below)
    torchlip animate --audio-dir clips/ --out-dir out/ --format livelink-csv [-j 2] [--shard 0/4] [--resume]
    torchlip view talk.glb --audio speech.wav [--out talk.html]
    torchlip serve --model M [--host 127.0.0.1] [--port 8765]          # live: WebSocket server + web page
    torchlip live --audio speech.wav [--model M]                       # a file in simulated real time; --mic

Output formats (by extension, or ``--format``): ``.glb``/``.gltf`` (skinned, animated glTF 2.0), a folder
of ``.obj`` frames (``--format obj`` or a name ending in ``/`` or ``.obj``), ``.npz``/``.csv`` (trajectory and
control-point tracks), ``.mp4``/``.gif`` (rendered preview), and Rhubarb Lip Sync's ``rhubarb-tsv``,
``rhubarb-json``, ``rhubarb-xml``, ``moho-dat``. With ``--avatar FILE`` (a ``.glb``/``.gltf`` with morph targets:
ARKit-named, Ready Player Me visemes, VRM expressions or any other set) the ``.glb``/``.gltf`` output is that avatar
with a morph-target animation added (:mod:`torchlip.animation.retargeting`; ``--landmarks U,L,LEFT,RIGHT``: vertex
ids of the lip midpoints and corners in its mouth mesh, instead of the ones found from the targets). Weights for engines (``--format``, at ``--fps``, 30 by default):
``arkit-json`` (Audio2Face's blendshape JSON), ``arkit-csv``, ``livelink-csv`` (Unreal Live Link Face take),
``azure-json`` (Azure TTS viseme events with 55 blend shapes at 60 fps), ``visemes-json``/``visemes-csv`` (OVR's
15), ``vrm-json`` (VRM's aa ih ou ee oh; ``--vrm 0.x``: A I U E O) (:mod:`torchlip.animation.engine_formats`).
``--audio-dir`` animates every audio file of a folder into ``--out-dir`` with a manifest
(:mod:`torchlip.animation.batch`: ``--text-dir``, ``-j``, ``--shard K/N``, ``--resume``; exit status 1 if any failed).

With a model, ``--recognizer`` picks the recogniser (default: the model's ``[recognition] engine``): ``hmm``
(the model's own), ``pocketsphinx`` (speaker-independent English; ``pip install 'torchlip[english]'``) or
``auto``: the model's own where the speech sounds like the voice it was trained on (its speech streams'
likelihood within ``[recognition] fit_margin`` of the training data's), pocketsphinx for other speech and
whenever ``--text`` is given; without pocketsphinx (or for a model of motion units) ``auto`` is ``hmm``.
``--text FILE`` gives the words spoken (like Rhubarb's ``--dialogFile``): pocketsphinx aligns them instead of
recognising phones; a transcript it cannot align is reported in one line and the phones are recognised.
Rhubarb cues from a model come from the recogniser's phones (pocketsphinx), else from the recognised units,
else (motion units) they are read off the generated trajectory (see :mod:`torchlip.animation.rhubarb`).
``.npz``/``.csv`` from a model hold the model's own lip features (its names; its speaker's mouth mapped onto the
mesh's, as animated) and the control-point tracks of the animated mesh. An output that cannot be written (a read-only folder, a file in
the way, a full disk) ends with one line naming its folder, exit status 2, and nothing half-written.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

from torchlip.io import OutputError, check_writable, writing

DEFAULT_MODEL = Path("models/default")
ENGINE_FORMATS = ("arkit-json", "arkit-csv", "livelink-csv", "azure-json", "visemes-json", "visemes-csv", "vrm-json")
FORMATS = ("glb", "gltf", "obj", "npz", "csv", "mp4", "gif", "rhubarb-tsv", "rhubarb-json", "rhubarb-xml",
           "moho-dat") + ENGINE_FORMATS
_RHUBARB_EXT = {".tsv": "rhubarb-tsv", ".json": "rhubarb-json", ".xml": "rhubarb-xml", ".dat": "moho-dat"}


class CLIError(Exception):
    """A user-facing error: printed as ``torchlip: message``, exit status 2."""


def _format_of(out: str, fmt: str | None) -> str:
    if fmt:
        return fmt
    p = Path(out)
    ext = p.suffix.lower()
    if out.endswith(("/", "\\")) or ext == ".obj":
        return "obj"
    if ext and ext[1:] in FORMATS:
        return ext[1:]
    if ext in _RHUBARB_EXT:
        return _RHUBARB_EXT[ext]
    raise CLIError(f"cannot tell the output format from {out!r}; pass --format ({', '.join(FORMATS)})")


def _audio_duration(path: str | None) -> float | None:
    if path is None:
        return None
    if not Path(path).is_file():
        raise CLIError(f"{path}: audio file not found")
    import soundfile

    try:
        info = soundfile.info(path)
    except Exception as e:
        raise CLIError(f"{path}: cannot read audio ({e})") from None
    return info.frames / info.samplerate


def _read_text(path: str | None) -> str | None:
    if path is None:
        return None
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise CLIError(f"{path}: cannot read the transcript ({e})") from None
    if not text.strip():
        raise CLIError(f"{path}: the transcript is empty")
    return text


def _load_synth(model_dir: Path, recognizer: str | None = None):
    """``LipSynthesizer.load(dir, recognizer=...)``, once per folder and recogniser (a batch animates many files)."""
    if not model_dir.is_dir():
        raise CLIError(
            f"no trained model at {model_dir}; run python train.py (or pass --trajectory FILE.csv|npz, "
            "or --units FILE for the Rhubarb formats)"
        )
    from torchlip.synthesis import LipSynthesizer, ModelFormatError

    key = (str(model_dir.resolve()), recognizer)
    if key in _SYNTHS:
        return _SYNTHS[key]
    kwargs = {} if recognizer is None else {"recognizer": recognizer}
    try:
        synth = LipSynthesizer.load(model_dir, **kwargs)
    except (ModelFormatError, FileNotFoundError) as e:
        raise CLIError(f"{e} (train one with python train.py --out {model_dir})") from None
    except TypeError as e:  # a model kind without a recogniser
        raise CLIError(f"{model_dir}: --recognizer does not apply to this model ({e})") from None
    except ValueError as e:  # RecognizerError: e.g. pocketsphinx not installed, motion units
        raise CLIError(str(e)) from None
    _SYNTHS[key] = synth
    return synth


_SYNTHS: dict = {}  # loaded models by (folder, recogniser)


def _synthesise(model_dir: Path, audio: str | None, recognizer: str | None = None, text_file: str | None = None):
    """``(synthesizer, Synthesis)`` of a trained model (``LipSynthesizer.load(dir, recognizer=...)``) on the audio."""
    synth = _load_synth(model_dir, recognizer)
    from torchlip.features.audio import AudioError
    from torchlip.recognition import TranscriptNotAligned

    if audio is None:
        raise CLIError("--audio is required to animate with a model")
    text = _read_text(text_file)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", TranscriptNotAligned)
            result = synth.synth_file(audio, text=text)
    except (AudioError, ValueError) as e:
        raise CLIError(str(e)) from None
    for w in caught:
        if issubclass(w.category, TranscriptNotAligned):  # one line, not a warning with its source line
            print(f"torchlip animate: {text_file}: the transcript could not be aligned ({w.message.reason}); "
                  f"recognised the phones of {audio} without it", file=sys.stderr)
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno, source=w.source)
    return synth, result


def _model_trajectory(model_dir: Path, audio: str | None, recognizer: str | None = None, text_file: str | None = None):
    """Trajectory from a trained model on the audio."""
    from torchlip.animation.export import Trajectory

    from torchlip.synthesis import read_model_json

    _, result = _synthesise(model_dir, audio, recognizer, text_file)
    traj = Trajectory(result.trajectory.detach().cpu().numpy(), tuple(result.feature_names), float(result.frame_rate))
    return traj, dict(read_model_json(model_dir).get("lip_calibration") or {})


def _face(args):
    from torchlip.animation import default_face, load_face

    if (args.mesh is None) != (args.rig is None):
        raise CLIError("--mesh and --rig go together (a mesh needs its control points)")
    try:
        return default_face() if args.mesh is None else load_face(args.mesh, args.rig)
    except (FileNotFoundError, ValueError) as e:
        raise CLIError(str(e)) from None


_FACES: dict = {}  # (mesh, rig) -> (mesh, spec, LipRig): a batch builds the face's skinning weights once


def _face_rig(args):
    from torchlip.animation import LipRig

    key = (args.mesh, args.rig)
    if key not in _FACES:
        mesh, spec = _face(args)
        _FACES[key] = (mesh, spec, LipRig(mesh.vertices, mesh.faces, spec))
    return _FACES[key]


def animate(args) -> int:
    if getattr(args, "audio_dir", None) is not None:
        return _animate_batch(args)
    if args.out is None:
        raise CLIError("--out is required (or --audio-dir with --out-dir)")
    fmt = _format_of(args.out, args.format)
    if fmt == "azure-json" and args.fps not in (None, 60.0):
        raise CLIError("azure-json is 60 fps (Azure's blend-shape frames): leave --fps out or pass 60")
    args.fps = (60.0 if fmt == "azure-json" else 30.0) if args.fps is None else args.fps
    if getattr(args, "avatar", None) is not None and fmt not in ("glb", "gltf"):
        raise CLIError(f"--avatar writes the avatar with its animation: --out must be .glb or .gltf, not {fmt}")
    if getattr(args, "landmarks", None) is not None and getattr(args, "avatar", None) is None:
        raise CLIError("--landmarks goes with --avatar (vertex ids of the avatar's lips)")
    check_writable(args.out, folder=fmt == "obj")  # before the work: an unwritable --out fails at once
    if getattr(args, "avatar", None) is not None:
        return _animate_avatar(args, fmt)
    if fmt in ENGINE_FORMATS:
        return _animate_engine(args, fmt)
    if fmt.startswith(("rhubarb", "moho")):
        return _animate_rhubarb(args, fmt)

    import numpy as np
    import torch

    from torchlip.animation.export import align_features, read_trajectory
    from torchlip.animation.rig import resample

    calibration = {}
    if args.trajectory is not None:
        try:
            traj = read_trajectory(args.trajectory, fps=args.trajectory_fps, columns=args.columns)
        except (FileNotFoundError, ValueError) as e:
            raise CLIError(str(e)) from None
    else:
        traj, calibration = _model_trajectory(Path(args.model), args.audio, args.recognizer, args.text)
    mesh, spec, rig = _face_rig(args)
    neutral = spec.calibrated_neutral()
    if calibration:  # the speaker's closed mouth -> the mesh's closed mouth (torchlip.animation.rig.speaker_to_mesh)
        from torchlip.animation.rig import speaker_to_mesh

        traj.values = speaker_to_mesh(torch.as_tensor(traj.values), traj.names, calibration, neutral).numpy()
    # what the .npz/.csv hold and the preview plots: the trajectory's own features (a model's lip features under
    # its names, mapped onto the mesh as above, so that the file animated again with --trajectory gives this
    # animation), at the output rate; a rig feature the trajectory lacks is held at rest on the mesh only
    own = resample(torch.as_tensor(traj.values), traj.fps, args.fps).numpy()
    own_names = tuple(traj.names)
    values = align_features(traj, spec.features, neutral)
    feats = resample(torch.as_tensor(values), traj.fps, args.fps)  # (T, D) at the output rate
    tracks = rig.control_point_tracks(feats).double().numpy()
    feats_np = feats.numpy()
    out = args.out
    extras = {"torchlip": {"fps": args.fps, "features": list(spec.features), "neutral_mm": [neutral[n] for n in spec.features], "units_per_mm": spec.units_per_mm}}
    with writing(out.rstrip("/\\") if fmt == "obj" else out, folder=fmt == "obj"):
        _write_animation(args, fmt, out, mesh, rig, spec, feats, tracks, own, own_names, extras)
    print(f"wrote {out} ({fmt}, {len(feats_np)} frames at {args.fps:g} fps, {np.round(len(feats_np) / args.fps, 2)} s)")
    return 0


def _write_animation(args, fmt, out, mesh, rig, spec, feats, tracks, own, own_names, extras) -> None:
    import torch

    from torchlip.animation.export import write_obj_sequence, write_trajectory

    if fmt in ("glb", "gltf"):
        from torchlip.animation.gltf import write_gltf

        write_gltf(out, mesh, rig.weights.double().numpy(), spec.control_points, tracks, args.fps, extras=extras)
    elif fmt in ("npz", "csv"):
        write_trajectory(out, own, own_names, args.fps, tracks, spec.units_per_mm)
    elif fmt == "obj":
        with torch.no_grad():
            frames = rig(feats).double().numpy()
        write_obj_sequence(out.rstrip("/\\"), mesh, frames, args.fps)
    elif fmt in ("mp4", "gif"):
        from torchlip.animation.video import write_preview

        with torch.no_grad():
            frames = rig(feats).double().numpy()
        audio = args.audio if fmt == "mp4" else None
        if audio is not None:
            _audio_duration(audio)
        try:
            write_preview(out, mesh, frames, args.fps, trajectory=own, names=own_names, audio=audio)
        except ImportError as e:  # an optional dependency of the preview (imageio-ffmpeg): say what to install
            raise CLIError(str(e)) from None
    else:  # pragma: no cover - _format_of only returns known formats
        raise CLIError(f"unknown format {fmt}")


def _animate_avatar(args, fmt: str) -> int:
    """``--avatar``: the user's own glTF with a morph-target animation added (:mod:`torchlip.animation.retargeting`)."""
    from torchlip.animation.avatar import AvatarError, load_avatar
    from torchlip.animation.retargeting import animate_avatar

    if args.mesh is not None or args.rig is not None:
        raise CLIError("--avatar takes the place of --mesh and --rig")
    try:  # before the model runs: a file that cannot be driven fails at once
        avatar = load_avatar(args.avatar, landmarks=args.landmarks)
    except (FileNotFoundError, ValueError) as e:
        raise CLIError(str(e)) from None
    values, names, rate, result = _trajectory_or_synthesis(args)
    calibration = None if result is None else result.lip_calibration
    try:
        with writing(args.out):
            frames = animate_avatar(avatar, values, names, rate, args.out, args.fps, calibration)
    except AvatarError as e:
        raise CLIError(str(e)) from None
    except ValueError as e:
        raise CLIError(f"{args.trajectory or args.audio}: {e}") from None
    print(f"wrote {args.out} ({avatar.path.name} with a morph-target animation of mesh {avatar.mouth_mesh.name!r}: "
          f"{frames} frames at {args.fps:g} fps)")
    return 0


def _landmark_ids(text: str) -> list[int]:
    try:
        ids = [int(x) for x in text.split(",")]
    except ValueError:
        ids = []
    if len(ids) != 4 or min(ids) < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: four vertex ids UPPER,LOWER,LEFT,RIGHT (e.g. 812,1904,2210,377)")
    return ids


def _trajectory_or_synthesis(args):
    """``(values (T, D) array, names, frame rate, Synthesis or None)``: the ``--trajectory`` file's, else the
    model's synthesis of ``--audio``."""
    from torchlip.animation.export import read_trajectory

    if args.trajectory is not None:
        try:
            t = read_trajectory(args.trajectory, fps=args.trajectory_fps, columns=args.columns)
        except (FileNotFoundError, ValueError) as e:
            raise CLIError(str(e)) from None
        return t.values, t.names, t.fps, None
    _, result = _synthesise(Path(args.model), args.audio, args.recognizer, args.text)
    return result.trajectory.detach().cpu().numpy(), result.lip_names, result.frame_rate, result


def _animate_engine(args, fmt: str) -> int:
    """Blendshape / viseme weights for engines (:mod:`torchlip.animation.engine_formats`)."""
    from torchlip.animation.engine_formats import write_engine

    duration = _audio_duration(args.audio)
    values, names, rate, result = _trajectory_or_synthesis(args)
    calibration = None if result is None else result.lip_calibration
    from torchlip.animation.visemes import synthesis_phones

    phones, table = (None, None) if result is None else synthesis_phones(result)
    sound = str(Path(args.audio).resolve()) if args.audio else ""
    try:
        with writing(args.out):
            frames = write_engine(args.out, fmt, values, names, rate, args.fps, calibration, phones, sound_file=sound,
                                  duration=duration, vrm=args.vrm, table=table)
    except ValueError as e:
        raise CLIError(f"{args.trajectory or args.audio}: {e}") from None
    source = ("the trajectory" if not phones else "the recognised units and the trajectory" if table
              else "the recognised phones and the trajectory")
    print(f"wrote {args.out} ({fmt}, {frames} frames at {60.0 if fmt == 'azure-json' else args.fps:g} fps, from {source})")
    return 0


def _animate_batch(args) -> int:
    """``--audio-dir``: every audio file once (:mod:`torchlip.animation.batch`)."""
    import copy

    from torchlip.animation.batch import BatchError, parse_shard, plan, run_batch, summary

    if args.out_dir is None or args.format is None:
        raise CLIError("--audio-dir needs --out-dir and --format")
    if args.out is not None or args.audio is not None or args.trajectory is not None:
        raise CLIError("--audio-dir takes no --out, --audio or --trajectory (each file is one --audio)")
    if args.format == "obj":
        raise CLIError("--audio-dir does not write OBJ frame folders; pick a file format")
    ext = {"rhubarb-tsv": ".tsv", "rhubarb-json": ".json", "rhubarb-xml": ".xml", "moho-dat": ".dat",
           "arkit-json": ".json", "azure-json": ".json", "visemes-json": ".json", "vrm-json": ".json",
           "arkit-csv": ".csv", "livelink-csv": ".csv", "visemes-csv": ".csv"}.get(args.format, "." + args.format)
    try:
        k, n = parse_shard(args.shard)
        jobs = plan(args.audio_dir, args.out_dir, ext, args.text_dir, k, n)
    except BatchError as e:
        raise CLIError(str(e)) from None
    check_writable(Path(args.out_dir) / "manifest.jsonl")
    if not (args.format.startswith(("rhubarb", "moho")) and args.units):  # load the model once, before the workers
        synth = _load_synth(Path(args.model), args.recognizer)
        if args.jobs != 1:  # warm up before the workers fork: what the first synthesis compiles, they inherit
            import torch

            t = torch.arange(8000) / 16000.0
            try:
                synth.synth(0.3 * torch.sin(2 * torch.pi * 140.0 * t) * torch.sin(torch.pi * t / 0.5), 16000)
            except Exception:  # noqa: BLE001 - only a warm-up: the files themselves report their errors
                pass

    def make_args(job):
        a = copy.copy(args)
        a.audio_dir, a.audio, a.out, a.text = None, job.audio, job.out, job.text
        return a

    result = run_batch(jobs, animate, make_args, args.out_dir, workers=args.jobs, resume=args.resume, k=k, n=n)
    print(summary(result, len(jobs), args.out_dir, args.shard))
    return 1 if result["failed"] else 0


def _animate_rhubarb(args, fmt: str) -> int:
    from torchlip.animation.rhubarb import RHUBARB_FORMATS, read_units, units_to_cues, write_rhubarb

    if args.units is None:
        return _animate_rhubarb_model(args, fmt)
    mapping = None
    if args.shape_map is not None:
        try:
            mapping = json.loads(Path(args.shape_map).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise CLIError(f"{args.shape_map}: cannot read the shape map ({e})") from None
        bad = {k: v for k, v in mapping.items() if v not in "ABCDEFGHX" or len(v) != 1}
        if bad:
            raise CLIError(f"{args.shape_map}: shapes must be one of A-H or X, got {bad}")
    try:
        units, file_duration = read_units(args.units)
        duration = _audio_duration(args.audio) or file_duration
        # Rhubarb's own files hold shapes; label files hold phones (or shapes, or --shape-map names)
        phones = None if Path(args.units).suffix.lower() in (".json", ".xml", ".tsv") else args.phone_set
        cues, dur = units_to_cues(units, duration, mapping, args.extended_shapes, where=str(args.units), phone_set=phones)
    except (FileNotFoundError, ValueError) as e:
        raise CLIError(str(e)) from None
    sound = str(Path(args.audio).resolve()) if args.audio else ""
    with writing(args.out):
        write_rhubarb(
            args.out, cues, dur, RHUBARB_FORMATS[fmt], sound_file=sound, extended_shapes=args.extended_shapes,
            dat_fps=args.dat_frame_rate, preston_blair=args.dat_use_preston_blair,
        )
    print(f"wrote {args.out} ({fmt}, {len(cues)} mouth cues, {dur / 100:.2f} s)")
    return 0


def _animate_rhubarb_model(args, fmt: str) -> int:
    """Rhubarb cues from a trained model: recognise, synthesise, read the cues off the result."""
    from torchlip.animation.rhubarb import RHUBARB_FORMATS, synthesis_cues, write_rhubarb

    if not Path(args.model).is_dir():
        raise CLIError(f"no trained model at {args.model}; run python train.py (or pass --units FILE with timed lip units)")
    if args.audio is None:
        raise CLIError("--audio is required to animate with a model")
    synth, result = _synthesise(Path(args.model), args.audio, args.recognizer, args.text)
    duration = _audio_duration(args.audio)
    try:
        cues, dur = synthesis_cues(result, duration, getattr(synth, "unit_shapes", None), args.extended_shapes)
    except ValueError as e:
        raise CLIError(str(e)) from None
    source = "phones" if result.phones else "units" if result.units and getattr(synth, "unit_shapes", None) else "trajectory"
    with writing(args.out):
        write_rhubarb(
            args.out, cues, dur, RHUBARB_FORMATS[fmt], sound_file=str(Path(args.audio).resolve()),
            extended_shapes=args.extended_shapes, dat_fps=args.dat_frame_rate, preston_blair=args.dat_use_preston_blair,
        )
    print(f"wrote {args.out} ({fmt}, {len(cues)} mouth cues from the recognised {source}, {dur / 100:.2f} s)"
          if source != "trajectory" else f"wrote {args.out} ({fmt}, {len(cues)} mouth cues read off the trajectory, {dur / 100:.2f} s)")
    return 0


def view(args) -> int:
    from torchlip.animation.viewer import viewer_page
    from torchlip.io import atomic_write_text

    glb = Path(args.animation)
    out = Path(args.out) if args.out else glb.with_suffix(".html")
    check_writable(out)
    try:
        if args.audio is not None:
            _audio_duration(args.audio)
        page = viewer_page(glb, audio=args.audio)
    except (FileNotFoundError, ValueError) as e:
        raise CLIError(str(e)) from None
    with writing(out):
        atomic_write_text(out, page)
    print(f"wrote {out}")
    return 0


def serve(args) -> int:
    from torchlip.serve.commands import CommandError, serve_command

    try:
        return serve_command(args)
    except CommandError as e:
        raise CLIError(str(e)) from None


def live(args) -> int:
    from torchlip.serve.commands import CommandError, live_command

    try:
        return live_command(args)
    except CommandError as e:
        raise CLIError(str(e)) from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="torchlip", description="torchlip: speech-driven lip animation")
    sub = p.add_subparsers(dest="command", required=True)
    a = sub.add_parser("animate", help="speech or a lip trajectory → animation files", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    a.add_argument("--model", default=str(DEFAULT_MODEL), help="trained model folder (default: %(default)s, made by python train.py)")
    a.add_argument("--audio", help="speech .wav (model input; muxed into .mp4; Rhubarb soundFile/duration)")
    a.add_argument("--trajectory", help="lip trajectory .csv/.npz (mm) to animate instead of running a model")
    a.add_argument("--trajectory-fps", type=float, default=None, help="frame rate of a trajectory file without times (default 100)")
    a.add_argument("--columns", type=lambda s: s.split(","), help="trajectory columns to use as features, e.g. mlpg_gv or opening,width")
    a.add_argument("--units", help="timed lip units (start end label) for the Rhubarb formats, instead of a model")
    a.add_argument("--recognizer", choices=("hmm", "pocketsphinx", "auto"),
                   help="recogniser of a model (default: its [recognition] engine): hmm, the model's own; "
                        "pocketsphinx: English, any speaker; auto: the model's own where the speech sounds like its "
                        "training voice, pocketsphinx otherwise and with --text (hmm when pocketsphinx is not installed)")
    a.add_argument("--text", help="transcript of --audio (plain text; like Rhubarb's --dialogFile): aligned by pocketsphinx")
    a.add_argument("--out", help="output file (format from the extension) or folder for --format obj")
    a.add_argument("--format", choices=FORMATS)
    a.add_argument("--mesh", help="face mesh (.obj/.ply/.glb); with --rig")
    a.add_argument("--rig", help="rig JSON: control points of --mesh (see torchlip.animation.rig)")
    a.add_argument("--avatar", help="your avatar (.glb/.gltf with morph targets): --out .glb/.gltf is it with the lip "
                                    "animation added (torchlip.animation.retargeting)")
    a.add_argument("--landmarks", type=_landmark_ids, metavar="U,L,LEFT,RIGHT",
                   help="with --avatar: vertex ids of the upper/lower lip midpoints and left/right corners in its mouth "
                        "mesh (default: found from the morph targets)")
    a.add_argument("--fps", type=float, default=None, help="output frame rate (default 30; azure-json: 60)")
    a.add_argument("--vrm", choices=("1.0", "0.x"), default="1.0", help="vrm-json: VRM 1.0 (aa ih ou ee oh) or 0.x (A I U E O) names")
    b = a.add_argument_group("batch (torchlip.animation.batch)")
    b.add_argument("--audio-dir", help="animate every audio file under this folder (with --out-dir and --format)")
    b.add_argument("--out-dir", help="folder of the outputs and manifest.jsonl")
    b.add_argument("--text-dir", help="transcripts: DIR/a/b.wav's is TEXT_DIR/a/b.txt where it exists")
    b.add_argument("-j", "--jobs", type=int, default=1, help="worker processes (default 1; 0: one per CPU)")
    b.add_argument("--shard", help="K/N: only the files whose index in sorted order is K modulo N (0 <= K < N)")
    b.add_argument("--resume", action="store_true", help="skip files the manifest records as done")
    a.add_argument("--shape-map", help="JSON object label → Rhubarb shape (A-H, X)")
    a.add_argument("--phone-set", default="arpabet", help="phone set of --units labels (torchlip.units; default %(default)s)")
    a.add_argument("--extended-shapes", default="GHX", help="Rhubarb extended shapes to use (default %(default)s; '' for A-F)")
    a.add_argument("--dat-frame-rate", type=int, default=24, help="Moho .dat frame rate (default %(default)s)")
    a.add_argument("--dat-use-preston-blair", action="store_true", help="Moho .dat with Preston Blair shape names")
    a.set_defaults(func=animate)
    v = sub.add_parser("view", help="write a self-contained HTML viewer for a .glb animation")
    v.add_argument("animation", help="a .glb written by torchlip animate")
    v.add_argument("--audio", help="speech .wav to play in sync")
    v.add_argument("--out", help="HTML file (default: the .glb's name with .html)")
    v.set_defaults(func=view)
    s = sub.add_parser("serve", help="live lip sync: a WebSocket server and its web page (docs/serving.md)")
    s.add_argument("--model", default=str(DEFAULT_MODEL), help="trained model folder of a streaming kind (default: %(default)s)")
    s.add_argument("--host", default="127.0.0.1", help="address to bind (default %(default)s: this machine only; "
                   "any other needs --token)")
    s.add_argument("--port", type=int, default=8765, help="port of the page and the streams (default %(default)s)")
    s.add_argument("--token", help="a secret every client sends in its hello (or set TORCHLIP_TOKEN)")
    s.add_argument("--lookahead", type=float, default=0.1, help="seconds of future audio a frame may wait for (default %(default)s)")
    s.add_argument("--max-streams", type=int, help="concurrent streams; more are refused (default: 4 per core)")
    s.add_argument("--workers", type=int, help="synthesis worker processes (default: the usable cores)")
    s.add_argument("--allow-origin", action="append", help="an origin (https://host:port) of another page that may open streams")
    s.set_defaults(func=serve)
    lv = sub.add_parser("live", help="stream a file in simulated real time (or the microphone); print the latency")
    lv.add_argument("--model", default=str(DEFAULT_MODEL), help="trained model folder of a streaming kind (default: %(default)s)")
    lv.add_argument("--audio", help="speech file to replay in real time, in --block blocks")
    lv.add_argument("--mic", action="store_true", help="the microphone instead (pip install 'torchlip[mic]')")
    lv.add_argument("--seconds", type=float, help="with --mic: stop after this long (default: Ctrl-C)")
    lv.add_argument("--device", help="with --mic: the input device (a sounddevice name or number)")
    lv.add_argument("--lookahead", type=float, default=0.1, help="seconds of future audio a frame may wait for (default %(default)s)")
    lv.add_argument("--block", type=float, default=0.01, help="seconds of audio per block (default %(default)s)")
    lv.add_argument("--fast", action="store_true", help="do not wait for real time (delays on a virtual clock)")
    lv.add_argument("--out", help="write the trajectory to a .csv or .npz")
    lv.set_defaults(func=live)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "fps", None) is not None and args.fps <= 0:
        print("torchlip: --fps must be > 0", file=sys.stderr)
        return 2
    try:
        return args.func(args)
    except (CLIError, OutputError) as e:
        print(f"torchlip: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
