"""The ``torchlip serve`` and ``torchlip live`` commands (:mod:`torchlip.cli` parses, these run).

Every user error is a :class:`CommandError` (``torchlip.cli`` prints it as one ``torchlip: ...`` line, exit 2).
"""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path

__all__ = ["CommandError", "serve_command", "live_command", "TOKEN_ENV"]

TOKEN_ENV = "TORCHLIP_TOKEN"


class CommandError(Exception):
    """A user-facing error of ``torchlip serve`` / ``torchlip live``."""


def _load(model: str):
    from torchlip.synthesis import LipSynthesizer, ModelFormatError

    if not Path(model).is_dir():
        raise CommandError(f"no trained model at {model}; train a streaming kind (joint, ensemble) with "
                           "python train.py --out DIR")
    try:
        return LipSynthesizer.load(model)
    except (ModelFormatError, FileNotFoundError, ValueError) as e:
        raise CommandError(str(e)) from None


def _open(synth, model: str, rate: int, lookahead):
    from torchlip.streaming import stream

    try:
        return stream(synth, sample_rate=rate, lookahead=lookahead)
    except ValueError as e:  # NotStreamableError included
        raise CommandError(f"{model}: {e}") from None


def serve_command(args) -> int:
    from torchlip.serve.backends import ProcessBackend
    from torchlip.serve.server import LOOPBACK, LipServer, ServeConfig

    token = args.token or os.environ.get(TOKEN_ENV) or None
    if args.host not in LOOPBACK and token is None:
        raise CommandError(f"--host {args.host} opens the server to the network: pass --token SECRET (or set "
                           f"{TOKEN_ENV}); every client sends it in its hello")
    try:
        import websockets  # noqa: F401
    except ImportError:
        raise CommandError("torchlip serve needs the websockets package: pip install 'torchlip[serve]'") from None
    synth = _load(args.model)
    first = _open(synth, args.model, 16000, args.lookahead)  # a kind that cannot stream: one line, at once
    try:
        config = ServeConfig(host=args.host, port=args.port, token=token, max_streams=args.max_streams,
                             workers=args.workers, allow_origins=tuple(args.allow_origin or ()))
    except ValueError as e:
        raise CommandError(str(e)) from None
    try:
        server = LipServer.for_model(args.model, lookahead=args.lookahead, config=config)
    except RuntimeError as e:  # a worker process could not load the model
        raise CommandError(str(e)) from None
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", stream=sys.stderr)
    logging.getLogger("torchlip.serve.websockets").setLevel(logging.WARNING)
    shown = "localhost" if args.host in ("127.0.0.1", "::1") else args.host
    where = (f"{config.workers} synthesis processes" if isinstance(server.backend, ProcessBackend)
             else f"{config.workers} synthesis threads")

    def banner():
        page = f"http://{shown}:{server.port}/" + ("#token=TOKEN" if token else "")
        print(f"torchlip serve: {args.model} ({synth.kind}, latency {1000 * first.latency:.0f} ms, outputs "
              f"{', '.join(server.outputs)}) on {page} (streams: ws://{shown}:{server.port}/ws, at most "
              f"{config.max_streams} at once, {where}); Ctrl-C stops", flush=True)

    try:
        server.serve_forever(banner)
    except KeyboardInterrupt:
        pass
    except OSError as e:  # the port is taken, the address is not this machine's
        raise CommandError(f"cannot serve on {args.host}:{args.port} ({e.strerror or e})") from None
    return 0


def live_command(args) -> int:
    from torchlip.serve.live import MicrophoneUnavailable, run_microphone, simulate
    from torchlip.serve.session import warm_up

    if (args.audio is None) == (not args.mic):
        raise CommandError("give --audio FILE.wav or --mic")
    if args.block <= 0 or args.lookahead is not None and args.lookahead < 0:
        raise CommandError("--block must be > 0 and --lookahead >= 0")
    if args.out is not None and Path(args.out).suffix.lower() not in (".csv", ".npz"):
        raise CommandError(f"{args.out}: the trajectory is written as .csv or .npz")
    if args.mic:
        from torchlip.serve.live import _sounddevice

        try:
            _sounddevice()  # before the model loads: say at once what is missing
        except MicrophoneUnavailable as e:
            raise CommandError(str(e)) from None
    synth = _load(args.model)
    if args.mic:
        warm_up(_open(synth, args.model, 16000, args.lookahead))
        try:
            report = run_microphone(lambda rate: _open(synth, args.model, rate, args.lookahead), args.seconds,
                                    args.device, args.block)
        except MicrophoneUnavailable as e:
            raise CommandError(str(e)) from None
        source = "microphone"
    else:
        from torchlip.features.audio import AudioError, load_audio

        try:
            audio = load_audio(args.audio)
        except (AudioError, ValueError, FileNotFoundError) as e:
            raise CommandError(str(e)) from None
        wave = audio.waveform.reshape(-1)  # load_audio gives the mono mix
        warm_up(_open(synth, args.model, int(audio.sample_rate), args.lookahead))
        s = _open(synth, args.model, int(audio.sample_rate), args.lookahead)
        report = simulate(s, wave.numpy(), block=args.block, realtime=not args.fast)
        source = f"{args.audio} ({'simulated real time' if not args.fast else 'as fast as it computes'})"
    print(f"torchlip live: {source}, model {args.model} ({synth.kind})")
    for line in report.lines():
        print("  " + line)
    if report.gaps:
        raise CommandError(f"the stream skipped frames: {report.gaps[:3]}")
    if args.out is not None and len(report.trajectory):
        from torchlip.animation.export import write_trajectory

        write_trajectory(args.out, report.trajectory, report.names, report.frame_rate)
        print(f"wrote {args.out} ({len(report.trajectory)} frames)")
    return 0
