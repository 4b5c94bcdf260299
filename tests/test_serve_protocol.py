"""The protocol layer of ``torchlip serve``: message parsing, and the real server on loopback with a real
``websockets`` client, its fault handling and capacity refusal.

The server here streams from ``EnvelopeStream``, a TEST DOUBLE of ``torchlip.stream`` (its interface:
``push``/``flush``/``latency``/``frame_rate``/``names``/``calibration``), so that these protocol tests run in
well under a second each without a trained model. The end-to-end tests with the real streaming synthesizer
and a trained model are in ``tests/test_serve.py``.
"""

import asyncio
import json
import logging
import socket
import sys
import time
import urllib.request
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("websockets")
from websockets.asyncio.client import connect  # noqa: E402
from websockets.exceptions import ConnectionClosed  # noqa: E402

from torchlip.serve.client import send_audio  # noqa: E402
from torchlip.serve.protocol import (PROTOCOL, Close, ProtocolError, float_to_pcm, parse_control,  # noqa: E402
                                     parse_hello, pcm_to_float)
from torchlip.serve.server import LipServer, ServeConfig  # noqa: E402

RATE = 16000


class EnvelopeStream:
    """TEST DOUBLE of the streaming synthesizer (not the real one): frame ``k`` (centre ``k / 100`` s) is the
    RMS of its 10 ms of audio, final once ``latency`` s of audio after its end have arrived."""

    frame_rate = 100.0
    names = ("opening", "width")
    calibration = {"opening": {"closed": 0.0, "rest": 1.0, "open": 10.0}}

    def __init__(self, sample_rate, latency=0.05):
        self.rate, self.latency = sample_rate, latency
        self.audio = np.zeros(0, np.float32)
        self.done = 0

    def _frames(self, n):
        hop = int(self.rate / self.frame_rate)
        rows = [np.sqrt(np.mean(self.audio[k * hop:(k + 1) * hop] ** 2)) if (k + 1) * hop <= len(self.audio) else 0.0
                for k in range(self.done, self.done + n)]
        traj = np.stack([np.array(rows) * 100, np.full(n, 50.0)], -1) if n else np.zeros((0, 2))
        f = SimpleNamespace(start=self.done, trajectory=traj, times=(self.done + np.arange(n)) / self.frame_rate,
                            names=self.names)
        self.done += n
        return f

    def push(self, x):
        self.audio = np.concatenate([self.audio, np.asarray(x, np.float32)])
        final = int((len(self.audio) / self.rate - self.latency) * self.frame_rate)
        return self._frames(max(0, final - self.done))

    def flush(self):
        return self._frames(int(np.ceil(len(self.audio) / self.rate * self.frame_rate)) - self.done)


@pytest.fixture
def server():
    srv = LipServer(lambda rate: EnvelopeStream(rate), ServeConfig(port=0, max_streams=3, workers=2,
                                                                   hello_timeout=1.0, idle_timeout=1.0,
                                                                   send_queue=0.5, close_timeout=0.5),
                    outputs=("trajectory",))
    port = srv.start()
    yield srv, f"ws://127.0.0.1:{port}/ws"
    srv.stop()


def tone(seconds, rate=RATE):
    t = np.arange(int(seconds * rate)) / rate
    return 0.3 * np.sin(2 * np.pi * 220 * t) * (0.5 + 0.5 * np.sin(2 * np.pi * 3 * t))


def hello(**kw):
    return json.dumps({"type": "hello", "protocol": PROTOCOL, "sample_rate": RATE, "outputs": ["trajectory"], **kw})


async def healthy(url, seconds=1.0, block=0.02, paced=False):
    """A well-behaved client (torchlip.serve.client, on websockets): hello, PCM blocks, end; (ready, frames, end,
    close code)."""
    r = await send_audio(url, tone(seconds), RATE, block=block, paced=paced, outputs=("trajectory",))
    return r.ready, r.frames, r.end, r.code


async def closed_with(ws, timeout=10):
    try:
        while True:
            await asyncio.wait_for(ws.recv(), timeout)
    except ConnectionClosed:
        return ws.close_code, ws.close_reason


# --- the pure layer ------------------------------------------------------------------------------------------

def test_hello_parsing_names_each_problem_and_its_close_code():
    h = parse_hello(hello(outputs=["trajectory", "arkit"]), available=("trajectory", "arkit"))
    assert h.sample_rate == RATE and h.outputs == ("trajectory", "arkit")
    cases = [("{not json", Close.MALFORMED, "malformed JSON"), ("[1]", Close.MALFORMED, "JSON object"),
             (b"\x00\x01", Close.MALFORMED, "before any audio"),
             (json.dumps({"type": "frame"}), Close.MALFORMED, "must be a hello"),
             (hello(sample_rate=4000), Close.BAD_HELLO, "4000 Hz"), (hello(sample_rate=16000.5), Close.BAD_HELLO, "integer"),
             (hello(sample_rate=True), Close.BAD_HELLO, "integer"), (hello(protocol="x/9"), Close.BAD_HELLO, "x/9"),
             (hello(outputs=["visemes"]), Close.BAD_HELLO, "visemes"), (hello(outputs=[]), Close.BAD_HELLO, "non-empty")]
    for text, code, words in cases:
        with pytest.raises(ProtocolError) as e:
            parse_hello(text, available=("trajectory",))
        assert e.value.code == code and words in e.value.reason, (text, e.value)
    for given in (None, "wrong"):
        with pytest.raises(ProtocolError) as e:
            parse_hello(hello(**({} if given is None else {"token": given})), token="s3cret")
        assert e.value.code == Close.FORBIDDEN
    assert parse_hello(hello(token="s3cret"), token="s3cret").sample_rate == RATE
    assert parse_control('{"type": "end"}') == "end"
    with pytest.raises(ProtocolError, match="unknown message type"):
        parse_control('{"type": "pause"}')
    assert len(ProtocolError(4000, "é" * 200).reason.encode()) <= 123


def test_pcm_round_trip_is_little_endian_16_bit():
    x = np.array([0.0, 0.5, -0.5, 1.0, -1.0, 0.25])
    raw = float_to_pcm(x)
    assert raw[:4] == b"\x00\x00\x00\x40"  # 0 and 16384, little-endian
    np.testing.assert_allclose(pcm_to_float(raw), np.clip(x, -1, 32767 / 32768), atol=1 / 32768)
    with pytest.raises(ProtocolError, match="even count"):
        pcm_to_float(b"\x00\x01\x02")


# --- the server on loopback ------------------------------------------------------------------------------------

def test_hello_pcm_frames_contiguous_monotone_and_every_frame_sent(server):
    srv, url = server
    ready, frames, end, code = asyncio.run(healthy(url, seconds=1.0))
    assert ready["type"] == "ready" and ready["frame_rate"] == 100.0 and ready["names"] == ["opening", "width"]
    assert ready["latency"] == 0.05 and ready["calibration"]["opening"]["open"] == 10.0
    assert [f["index"] for f in frames] == list(range(len(frames))) == list(range(end["frames"]))
    assert len(frames) == 100 and code == Close.NORMAL
    times = [f["time"] for f in frames]
    assert all(b > a for a, b in zip(times, times[1:]))
    # the frames carry the double's envelope of the audio sent: the PCM arrived intact and in order
    x = tone(1.0)
    rms = np.sqrt((x.reshape(100, -1) ** 2).mean(-1)) * 100
    np.testing.assert_allclose([f["trajectory"][0] for f in frames], rms, atol=2e-3)


def _fault_cases():
    async def malformed(ws):
        await ws.send(hello())
        await ws.recv()
        await ws.send("{oops")

    async def oversized(ws):
        await ws.send(hello())
        await ws.recv()
        await ws.send(b"\x00" * 70000)

    async def wrong_rate(ws):
        await ws.send(hello(sample_rate=1000))

    async def odd_pcm(ws):
        await ws.send(hello())
        await ws.recv()
        await ws.send(b"\x00\x01\x02")

    async def pcm_first(ws):
        await ws.send(b"\x00\x00")

    async def no_hello(ws):
        await asyncio.sleep(1.5)

    async def silent(ws):
        await ws.send(hello())
        await ws.recv()
        await ws.send(float_to_pcm(tone(0.1)))
        await asyncio.sleep(1.5)

    return [(malformed, Close.MALFORMED, "malformed JSON"), (oversized, Close.TOO_BIG, ""),
            (wrong_rate, Close.BAD_HELLO, "1000 Hz"), (odd_pcm, Close.MALFORMED, "even count"),
            (pcm_first, Close.MALFORMED, "before any audio"), (no_hello, Close.IDLE, "no hello"),
            (silent, Close.IDLE, "no audio for 1 s")]


@pytest.mark.parametrize("fault,code,words", _fault_cases(), ids=lambda v: getattr(v, "__name__", None))
def test_each_fault_gets_its_close_code_and_a_log_line_while_a_healthy_stream_goes_on(server, fault, code, words,
                                                                                       caplog):
    srv, url = server

    async def main():
        good = asyncio.create_task(healthy(url, seconds=0.8, paced=True))
        async with connect(url) as ws:
            await fault(ws)
            got = await closed_with(ws)
        return got, await good

    with caplog.at_level(logging.INFO, logger="torchlip.serve"):
        (got_code, reason), (ready, frames, end, good_code) = asyncio.run(main())
    assert got_code == code and words in reason, (got_code, reason)
    assert good_code == Close.NORMAL and [f["index"] for f in frames] == list(range(80)) == list(range(end["frames"]))
    lines = [r.getMessage() for r in caplog.records if r.name == "torchlip.serve"]
    assert any(f"closed {int(code)} (" in m for m in lines), lines
    assert srv.active == 0


def test_a_client_that_disconnects_mid_stream_is_logged_and_the_others_go_on(server, caplog):
    srv, url = server

    async def main():
        good = asyncio.create_task(healthy(url, seconds=0.8, paced=True))
        ws = await connect(url)
        await ws.send(hello())
        await ws.recv()
        await ws.send(float_to_pcm(tone(0.3)))
        await asyncio.sleep(0.1)
        ws.transport.abort()  # the network drops: no close frame
        return await good

    with caplog.at_level(logging.INFO, logger="torchlip.serve"):
        ready, frames, end, good_code = asyncio.run(main())
        time.sleep(0.3)
    assert good_code == Close.NORMAL and len(frames) == 80
    lines = [r.getMessage() for r in caplog.records if r.name == "torchlip.serve"]
    assert any("closed 1006 (client disconnected without a close frame)" in m for m in lines), lines
    assert srv.active == 0


@pytest.mark.slow  # about 4 s: the client's kernel buffers fill first
def test_a_client_that_stops_reading_is_closed_with_too_slow(server, caplog):
    srv, url = server

    def never_reads():
        """A client that sends audio and never reads a byte: websockets' sans-I/O protocol on a raw socket with a
        small receive buffer (set before connecting, so the TCP window stays small)."""
        from websockets.client import ClientProtocol
        from websockets.uri import parse_uri

        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        sock.connect(("127.0.0.1", srv.port))
        proto = ClientProtocol(parse_uri(url))
        proto.send_request(proto.connect())
        sock.sendall(b"".join(proto.data_to_send()))
        head = b""
        while b"\r\n\r\n" not in head:  # the handshake's answer, then nothing more is read
            head += sock.recv(1)
        assert b" 101 " in head, head
        proto.receive_data(head)
        proto.send_text(hello().encode())
        sock.settimeout(5)
        pcm = float_to_pcm(tone(1.0))
        t0 = time.monotonic()
        try:
            while time.monotonic() - t0 < 20:
                proto.send_binary(pcm[:32000])  # 1 s of audio every 20 ms
                sock.sendall(b"".join(proto.data_to_send()))
                time.sleep(0.02)
        except OSError:  # the server closed the connection
            pass
        finally:
            sock.close()
        return time.monotonic() - t0

    async def main():
        good = asyncio.create_task(healthy(url, seconds=0.8, paced=True))
        took = await asyncio.to_thread(never_reads)
        return took, await good

    with caplog.at_level(logging.INFO, logger="torchlip.serve"):
        took, (ready, frames, end, good_code) = asyncio.run(main())
        time.sleep(0.3)
    assert good_code == Close.NORMAL and len(frames) == 80 and took < 20
    lines = [r.getMessage() for r in caplog.records if r.name == "torchlip.serve"]
    assert any("closed 4008 (client is not reading" in m for m in lines), lines


def test_past_capacity_new_streams_are_refused_with_busy_and_the_running_ones_keep_going(server):
    srv, url = server  # max_streams=3

    async def main():
        held = [await connect(url) for _ in range(2)]
        for ws in held:
            await ws.send(hello())
            await ws.recv()
        good = asyncio.create_task(healthy(url, seconds=0.6, paced=True))
        await asyncio.sleep(0.1)
        async with connect(url) as extra:
            refused = await closed_with(extra)
        r = await good
        for ws in held:
            await ws.close()
        return refused, r

    (code, reason), (ready, frames, end, good_code) = asyncio.run(main())
    assert code == Close.BUSY and "server full: 3 of 3 streams" in reason
    assert good_code == Close.NORMAL and len(frames) == 60


def test_token_is_checked_in_the_hello():
    srv = LipServer(lambda rate: EnvelopeStream(rate), ServeConfig(port=0, token="s3cret", max_streams=2),
                    outputs=("trajectory",))
    url = f"ws://127.0.0.1:{srv.start()}/ws"
    try:
        async def main():
            async with connect(url) as ws:
                await ws.send(hello(token="nope"))
                bad = await closed_with(ws)
            async with connect(url) as ws:
                await ws.send(hello(token="s3cret"))
                ok = json.loads(await ws.recv())["type"]
            return bad, ok

        (code, reason), ok = asyncio.run(main())
        assert code == Close.FORBIDDEN and "token" in reason and ok == "ready"
    finally:
        srv.stop()


def test_the_page_and_status_are_served_and_foreign_origins_refused(server):
    srv, url = server
    base = url.replace("ws://", "http://").removesuffix("/ws")
    page = urllib.request.urlopen(base + "/", timeout=5)
    assert page.headers["Content-Type"].startswith("text/html") and b"torchlip" in page.read()
    js = urllib.request.urlopen(base + "/pcm-worklet.js", timeout=5)
    assert js.headers["Content-Type"].startswith("text/javascript") and b"registerProcessor" in js.read()
    status = json.load(urllib.request.urlopen(base + "/status", timeout=5))
    assert status == {"streams": 0, "max_streams": 3, "outputs": ["trajectory"], "token": False}
    for bad in ("/../server.py", "/nothing.html", "/__init__.py"):
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(base + bad, timeout=5)
        assert e.value.code == 404

    async def main():
        async with connect(url, origin=base) as ws:  # the page's own origin
            await ws.send(hello())
            assert json.loads(await ws.recv())["type"] == "ready"
        with pytest.raises(Exception, match="403"):
            await connect(url, origin="http://evil.example")

    asyncio.run(main())


# --- the commands' own checks (before any model loads) ----------------------------------------------------------

def test_serve_off_loopback_needs_a_token_and_live_mic_names_what_is_missing(monkeypatch, capsys, tmp_path):
    from torchlip.cli import main

    monkeypatch.delenv("TORCHLIP_TOKEN", raising=False)
    assert main(["serve", "--model", str(tmp_path), "--host", "0.0.0.0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("torchlip: --host 0.0.0.0 opens the server to the network: pass --token") and err.count("\n") == 1
    monkeypatch.setitem(sys.modules, "sounddevice", None)  # as on a machine without the mic extra
    assert main(["live", "--model", str(tmp_path), "--mic"]) == 2
    err = capsys.readouterr().err
    assert "--mic needs the sounddevice package" in err and "pip install 'torchlip[mic]'" in err
    assert main(["live", "--model", str(tmp_path)]) == 2
    assert "give --audio FILE.wav or --mic" in capsys.readouterr().err
    assert main(["serve", "--model", str(tmp_path / "none")]) == 2
    assert "no trained model at" in capsys.readouterr().err
