"""Live lip sync: ``torchlip serve`` (a WebSocket server and its web page) and ``torchlip live`` (a file or the
microphone through the streaming synthesizer, with its latency figures).

* :mod:`torchlip.serve.protocol`: the wire protocol (hello, PCM in, JSON frames out, close codes);
* :mod:`torchlip.serve.session`: one stream's synchronous work (decode, push, blendshapes, encode);
* :mod:`torchlip.serve.server`: the asyncio server (capacity, faults, backpressure) and the page in ``static/``;
* :mod:`torchlip.serve.live`: ``torchlip live``.

Nothing here is imported by ``import torchlip``; the server needs the ``serve`` extra (``websockets``).
"""
