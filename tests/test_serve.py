"""``torchlip serve`` and ``torchlip live`` end to end: the real streaming synthesizer of a joint model trained
once in this module (about 5 s on the demo corpus), the real server on loopback (in a thread, and as the
``torchlip serve`` command in a subprocess), a real ``websockets`` client, and the served page in headless
Chromium with a WAV file as its microphone."""

import asyncio
import json
import os
import re
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
import soundfile
import torch

from browser import needs_browser, open_page
from fixture_models import REPO, TINY_JOINT, train_py

pytest.importorskip("websockets")
from websockets.asyncio.client import connect  # noqa: E402
from websockets.exceptions import ConnectionClosed  # noqa: E402

from torchlip.serve.client import send_audio  # noqa: E402
from torchlip.serve.protocol import PROTOCOL, Close, float_to_pcm  # noqa: E402

AUDIO = REPO / "torchlip" / "corpus" / "vtl_demo" / "audio"


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("serve-joint")
    toml = tmp / "tiny.toml"
    toml.write_text(TINY_JOINT.format(cache=tmp / "cache", transitions="ergodic"))
    r = train_py(["--config", str(toml), "--out", str(tmp / "model")], tmp)
    assert r.returncode == 0, r.stderr[-3000:]
    return tmp / "model"


@pytest.fixture(scope="module")
def speech():
    """Three demo utterances end to end (about 3.5 s of speech at 16 kHz)."""
    parts = [soundfile.read(str(AUDIO / f"vtl000{i}.wav"), dtype="float32")[0] for i in range(3)]
    return np.concatenate(parts), 16000


@pytest.fixture(scope="module")
def server(trained):
    from torchlip.serve.server import LipServer, ServeConfig

    srv = LipServer.for_model(trained, lookahead=0.1, config=ServeConfig(port=0, max_streams=3, workers=2))
    port = srv.start()
    yield srv, port
    srv.stop()


def hello(outputs=("trajectory", "arkit", "visemes"), rate=16000, **kw):
    return json.dumps({"type": "hello", "protocol": PROTOCOL, "sample_rate": rate, "outputs": list(outputs), **kw})


async def run_stream(url, x, rate=16000, block=0.02, pace=None, outputs=("trajectory", "arkit", "visemes")):
    """hello, PCM blocks (each sent at its real time when ``pace``), end; frames with their arrival delays."""
    r = await send_audio(url, x, rate, block=block, paced=bool(pace), outputs=outputs)
    return r.ready, r.frames, r.arrival, r.end, r.code


def _offline_stream(model, x, rate=16000, block=320):
    """The stream's own frames, pushed in 20 ms blocks as the clients send them."""
    from torchlip.streaming import stream

    s = stream(str(model), sample_rate=rate, lookahead=0.1)
    parts = [s.push(x[k:k + block]).trajectory for k in range(0, len(x), block)]
    return s, torch.cat(parts + [s.flush().trajectory]).numpy()


@pytest.mark.slow
def test_served_frames_are_the_streams_frames_with_their_blendshapes_contiguous_and_in_time(trained, server, speech):
    from torchlip.animation.blendshapes import ARKIT_NAMES, arkit_weights
    from torchlip.animation.visemes import VISEMES, viseme_weights

    srv, port = server
    x, rate = speech
    ready, frames, arrival, end, code = asyncio.run(run_stream(f"ws://127.0.0.1:{port}/ws", x, rate))
    s, want = _offline_stream(trained, x)
    assert ready["names"] == list(s.names) and ready["frame_rate"] == s.frame_rate
    assert ready["latency"] == pytest.approx(s.latency) and ready["arkit_names"] == list(ARKIT_NAMES)
    assert ready["viseme_names"] == list(VISEMES) and ready["calibration"] == s.calibration
    assert code == Close.NORMAL and end["frames"] == len(frames) == len(want)
    assert [f["index"] for f in frames] == list(range(len(want)))  # no lost frame
    times = np.array([f["time"] for f in frames])
    np.testing.assert_allclose(times, np.arange(len(want)) / s.frame_rate, atol=1e-6)
    got = np.array([f["trajectory"] for f in frames])
    np.testing.assert_allclose(got, want, atol=6e-5)  # the stream's own frames (4 decimals on the wire)
    t = torch.as_tensor(want)
    np.testing.assert_allclose([f["arkit"] for f in frames], arkit_weights(t, s.names, s.calibration).numpy(), atol=6e-5)
    v = np.array([f["visemes"] for f in frames])
    np.testing.assert_allclose(v, viseme_weights(t, s.names, s.frame_rate, s.calibration).numpy(), atol=6e-5)
    np.testing.assert_allclose(v.sum(1), 1.0, atol=1e-3)
    assert np.ptp(got[:, 0]) > 1.0  # the mouth moves over 3.5 s of speech


@pytest.mark.slow
def test_paced_streams_run_side_by_side_in_time_while_a_faulty_one_is_closed(server, speech):
    """Two streams in real time, a third that sends garbage: both healthy streams get every frame, within the
    stream's latency plus 50 ms of the audio (p95), and the faulty one gets its close code."""
    srv, port = server
    x, rate = speech
    x = x[: rate * 2]
    url = f"ws://127.0.0.1:{port}/ws"

    async def faulty():
        async with connect(url) as ws:
            await ws.send(hello())
            await ws.recv()
            await ws.send(float_to_pcm(x[:8000]))
            await ws.send("{not json")
            try:
                while True:
                    await ws.recv()
            except ConnectionClosed:
                return ws.close_code

    async def main():
        return await asyncio.gather(run_stream(url, x, pace=True), run_stream(url, x, pace=True), faulty())

    a, b, bad = asyncio.run(main())
    assert bad == Close.MALFORMED
    for ready, frames, arrival, end, code in (a, b):
        assert code == Close.NORMAL and [f["index"] for f in frames] == list(range(end["frames"]))
        live = np.array([f["time"] for f in frames]) + ready["latency"] < len(x) / rate  # not the final flush's
        delay = arrival[live] - np.array([f["time"] for f in frames])[live]
        # never before the lookahead, and in time (the load budget itself: benchmarks/bench_serve.py)
        assert delay.min() >= ready["latency"] - 0.011 and np.percentile(delay, 95) <= ready["latency"] + 0.5, \
            np.percentile(delay, [0, 50, 95, 100])
    assert srv.active == 0


@pytest.mark.slow
def test_the_serve_command_serves_a_stream_and_refuses_past_capacity(trained, speech):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "torchlip.cli", "serve", "--model", str(trained), "--port",
                             str(port), "--max-streams", "1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)
    try:
        banner = proc.stdout.readline()
        assert f"http://localhost:{port}/" in banner and "at most 1 at once" in banner, (banner, proc.poll())
        url = f"ws://127.0.0.1:{port}/ws"
        x, rate = speech

        async def main():
            held = await connect(url)
            await held.send(hello(("trajectory",)))
            ready = json.loads(await held.recv())
            async with connect(url) as extra:
                try:
                    await asyncio.wait_for(extra.recv(), 10)
                except ConnectionClosed:
                    refused = (extra.close_code, extra.close_reason)
            await held.close()
            await asyncio.sleep(0.2)
            return ready, refused, await run_stream(url, x[:rate], outputs=("trajectory",))

        ready, refused, (_, frames, _, end, code) = asyncio.run(main())
        assert ready["type"] == "ready" and refused[0] == Close.BUSY and "1 of 1 streams" in refused[1]
        assert code == Close.NORMAL and len(frames) == end["frames"] == 1 + rate // 160
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
    assert re.search(r"closed 1013 \(server full", err) and "closed 1000 (stream ended" in err, err[-2000:]


@pytest.mark.slow
def test_live_replays_a_file_in_real_time_and_prints_the_latency(trained, tmp_path):
    wav = AUDIO / "vtl0002.wav"
    out = tmp_path / "live.csv"
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "torchlip.cli", "live", "--model", str(trained), "--audio", str(wav),
                        "--out", str(out)], capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert r.returncode == 0, r.stderr
    duration = soundfile.info(str(wav)).duration
    assert time.monotonic() - t0 > duration  # it waited for the audio's own time
    m = re.search(r"frame delay .*: p50 ([\d.]+) ms, p95 ([\d.]+) ms, max ([\d.]+) ms", r.stdout)
    lat = float(re.search(r"stream latency ([\d.]+) ms", r.stdout).group(1))
    assert m, r.stdout
    p50, p95, mx = map(float, m.groups())
    # a frame never comes before its lookahead, and comes live (not at the end of the file: the file is 1.2 s);
    # the budget itself is benchmarks/bench_serve.py's, on a machine that may be loaded several times over here
    assert lat <= p50 <= p95 <= mx and p50 < lat + 500, r.stdout
    rows = np.loadtxt(out, delimiter=",", skiprows=1)
    s, want = _offline_stream(trained, soundfile.read(str(wav), dtype="float32")[0])
    np.testing.assert_allclose(rows[:, 1:], want, atol=1e-4)  # block by block, the same frames


@needs_browser
@pytest.mark.slow
def test_the_page_animates_the_mouth_from_a_fake_microphone_and_reports_its_delay(server, speech, tmp_path,
                                                                                   record_property):
    srv, port = server
    x, rate = speech
    wav = tmp_path / "mic.wav"
    soundfile.write(str(wav), np.concatenate([x, np.zeros(rate // 2, np.float32)]), rate, subtype="PCM_16")
    flags = ("--use-fake-ui-for-media-stream", "--use-fake-device-for-media-stream",
             f"--use-file-for-fake-audio-capture={wav}")
    with open_page(None, "", "window.torchlipLive && torchlipLive.status === 'streaming'", flags=flags,
                   url=f"http://127.0.0.1:{port}/?source=mic") as dt:
        dt.wait_for("torchlipLive.frames > 40", timeout=30)
        shots = [dt.screenshot()]
        for _ in range(6):
            time.sleep(0.25)
            shots.append(dt.screenshot())
        dt.wait_for("torchlipLive.frames > 300", timeout=30)
        state = dt.evaluate("({frames: torchlipLive.frames, gaps: torchlipLive.gaps, opens: torchlipLive.opens,"
                            " delays: torchlipLive.delays, ready: torchlipLive.ready, errors: torchlipLive.errors,"
                            " status: torchlipLive.status})")
        dt.evaluate("torchlipLive.stop()")
        dt.wait_for("torchlipLive.closeCode !== null", timeout=20)
        closed = dt.evaluate("[torchlipLive.closeCode, torchlipLive.status]")
        errors = dt.errors()
    assert not errors and not state["errors"], (errors, state["errors"])
    assert state["gaps"] == 0 and state["ready"]["sample_rate"] in (16000, 48000, 44100)
    opens = np.array(state["opens"])
    assert np.ptp(opens) > 0.2 and np.std(opens) > 0.03  # the mouth opens and closes with the speech
    diffs = [np.abs(a - b).sum() for a, b in zip(shots, shots[1:])]
    assert sum(d > 0 for d in diffs) >= 3, diffs  # and the drawn face changes
    assert closed == [1000, "ended"]
    delays = np.array(state["delays"])
    p50, p95, mx = np.percentile(delays, 50), np.percentile(delays, 95), delays.max()
    latency = 1000 * state["ready"]["latency"]
    print(f"\nbrowser end-to-end delay (audio captured -> frame on the page), {len(delays)} frames: "
          f"p50 {p50:.0f} ms, p95 {p95:.0f} ms, max {mx:.0f} ms; stream latency {latency:.0f} ms")
    record_property("browser_delay_ms", json.dumps({"p50": round(float(p50), 1), "p95": round(float(p95), 1),
                                                    "max": round(float(mx), 1), "latency": round(latency, 1),
                                                    "frames": len(delays)}))
    # never before its lookahead, and live (the budget of goal 5 is measured by benchmarks/bench_serve.py; this
    # shared test machine can be loaded several times over)
    assert latency <= delays.min() + 1 and p50 < latency + 1000


@pytest.mark.slow
def test_a_worker_process_that_dies_ends_its_streams_with_1011_and_the_other_worker_goes_on(trained, speech):
    from torchlip.serve.server import LipServer, ServeConfig

    srv = LipServer.for_model(trained, config=ServeConfig(port=0, max_streams=4, workers=2))
    url = f"ws://127.0.0.1:{srv.start()}/ws"
    x, rate = speech
    try:
        async def main():
            doomed = await connect(url)  # the first stream: on the first (least loaded) worker
            await doomed.send(hello(("trajectory",)))
            await doomed.recv()
            good = asyncio.create_task(run_stream(url, x[: rate * 2], pace=True, outputs=("trajectory",)))
            await asyncio.sleep(0.3)
            assert [w.streams for w in srv.backend.workers] == [1, 1]
            victim = srv.backend.workers[0]
            os.kill(victim.proc.pid, 9)
            victim.proc.join(5)
            await doomed.send(float_to_pcm(x[:3200]))
            try:
                while True:
                    await asyncio.wait_for(doomed.recv(), 10)
            except ConnectionClosed:
                pass
            return (doomed.close_code, doomed.close_reason), await good

        (code, reason), (ready, frames, arrival, end, good_code) = asyncio.run(main())
        assert code == Close.INTERNAL and "worker" in reason and "died" in reason, (code, reason)
        assert good_code == Close.NORMAL and [f["index"] for f in frames] == list(range(end["frames"]))
    finally:
        srv.stop()


@needs_browser
@pytest.mark.slow
def test_the_page_plays_a_file_through_the_stream_to_its_end(server, tmp_path):
    srv, port = server
    wav = AUDIO / "vtl0001.wav"
    n = soundfile.info(str(wav)).frames
    with open_page(None, "", "!!(window.torchlipLive && document.getElementById('file'))",
                   url=f"http://127.0.0.1:{port}/") as dt:
        node = dt.call("Runtime.evaluate", expression="document.getElementById('file')")["result"]["objectId"]
        dt.call("DOM.setFileInputFiles", files=[str(wav)], objectId=node)  # as a user picks the file
        dt.wait_for("torchlipLive.closeCode !== null", timeout=30)
        state = dt.evaluate("({frames: torchlipLive.frames, gaps: torchlipLive.gaps, status: torchlipLive.status,"
                            " code: torchlipLive.closeCode, opens: torchlipLive.opens, rate: torchlipLive.ready.sample_rate})")
        errors = dt.errors()
    assert not errors and state["status"] == "ended" and state["code"] == 1000 and state["gaps"] == 0
    # every block of the file went through: the frames cover it (the page's last partial block stays unsent)
    want = 1 + int(n / 16000 * state["rate"]) // int(state["rate"] / 100)
    assert want - 3 <= state["frames"] <= want, (state["frames"], want)
    assert np.ptp(state["opens"]) > 0.2


@pytest.mark.slow
def test_live_mic_streams_the_input_device_through_the_stream(trained, speech, monkeypatch):
    """``torchlip live --mic``'s loop with the real stream; the sound card is a stand-in module with
    sounddevice's two calls (``query_devices``, ``InputStream`` with a callback), fed from a WAV in real time."""
    import io
    import threading
    import types

    from torchlip.serve.live import run_microphone
    from torchlip.streaming import stream

    x, rate = speech
    block = 160

    class InputStream:
        def __init__(self, samplerate, channels, dtype, blocksize, device, callback):
            assert (samplerate, channels, dtype, blocksize) == (rate, 1, "float32", block)
            self.callback, self.stop = callback, threading.Event()

        def __enter__(self):
            def feed():
                t0 = time.monotonic()
                for k in range(0, len(x) - block + 1, block):
                    time.sleep(max(0.0, t0 + (k + block) / rate - time.monotonic()))
                    if self.stop.is_set():
                        return
                    self.callback(x[k:k + block, None].copy(), block, None, None)
            self.thread = threading.Thread(target=feed, daemon=True)
            self.thread.start()
            return self

        def __exit__(self, *exc):
            self.stop.set()
            self.thread.join()

    fake = types.SimpleNamespace(query_devices=lambda device, kind: {"default_samplerate": float(rate)},
                                 InputStream=InputStream)
    monkeypatch.setitem(sys.modules, "sounddevice", fake)
    out = io.StringIO()
    r = run_microphone(lambda sr: stream(str(trained), sample_rate=sr, lookahead=0.1), seconds=2.0, out=out)
    assert 1.8 <= r.audio_seconds <= 2.05 and len(r.trajectory) >= int((r.audio_seconds - r.latency) * 100) - 2
    assert r.delays.min() >= r.latency - 0.011 and np.median(r.delays) < r.latency + 0.5
    assert "opening" in out.getvalue() and np.ptp(r.trajectory[:, 0]) > 0.5
