// torchlip live: the page's half of the protocol (torchlip.serve.protocol): microphone or file → AudioWorklet →
// 16-bit PCM over the WebSocket; JSON frames back → a mouth drawn on a canvas.
// window.torchlipLive holds the page state: status, ready (the server's ready message), frames, lastIndex,
// gaps, sent (samples sent), mouth {open, width}, delays (ms, audio time → frame arrival), closeCode, closeReason, errors.
"use strict";
(function () {
  const S = window.torchlipLive = {status: "idle", ready: null, frames: 0, lastIndex: -1, gaps: 0, lastTime: -1,
    mouth: {open: 0, width: 1}, opens: [], sent: 0, delays: [], closeCode: null, closeReason: "", errors: []};
  const q = new URLSearchParams(location.search), h = new URLSearchParams(location.hash.slice(1));
  const token = h.get("token") || q.get("token");
  const $ = (id) => document.getElementById(id);
  let ctx = null, ws = null, node = null, media = null, source = null, blocks = [], rate = 16000, frame = null;

  function fail(msg) { S.errors.push(String(msg)); S.status = "error"; show(); }

  function percentile(a, p) {
    if (!a.length) return NaN;
    const s = a.slice().sort((x, y) => x - y);
    return s[Math.min(s.length - 1, Math.floor(p / 100 * s.length))];
  }

  function show() {
    const d = S.delays.slice(-500);
    const lat = S.ready ? ` latency ${(S.ready.latency * 1000).toFixed(0)} ms` : "";
    $("status").textContent = `${S.status}${lat}  frames ${S.frames}` +
      (d.length ? `  delay p50 ${percentile(d, 50).toFixed(0)} ms p95 ${percentile(d, 95).toFixed(0)} ms` : "") +
      (S.closeCode ? `\nclosed ${S.closeCode} ${S.closeReason}` : "") + (S.errors.length ? `\n${S.errors.join("\n")}` : "");
  }

  // The wall time (performance.now(), ms) at which the audio sample `s` was captured: its block reached the
  // page at `wall`, `end - s` samples after it was recorded.
  function captured(s) {
    for (let i = blocks.length - 1; i >= 0; i--) {
      const b = blocks[i];
      if (b.end - b.n <= s && s < b.end) return b.wall - (b.end - s) / rate * 1000;
      if (b.end <= s) break;
    }
    return null;
  }

  // Features → the drawn mouth: opening from closed (0) to open (1) by the model's calibration, width about rest.
  function mouthOf(f) {
    const names = S.ready.names, cal = S.ready.calibration || {}, tr = f.trajectory;
    let open = null, width = 1;
    if (tr) {
      names.forEach((n, k) => {
        const c = cal[n];
        if (n === "opening") open = c ? (tr[k] - c.closed) / Math.max(1e-6, c.open - c.closed) : tr[k] / 20;
        if (n === "width" && c && c.rest > 0) width = tr[k] / c.rest;
      });
    }
    if (open === null && f.arkit && S.ready.arkit_names) open = f.arkit[S.ready.arkit_names.indexOf("jawOpen")] || 0;
    return {open: Math.max(0, Math.min(1.5, open || 0)), width: Math.max(0.6, Math.min(1.4, width))};
  }

  function draw() {
    const c = $("face"), g = c.getContext("2d"), m = S.mouth;
    g.clearRect(0, 0, c.width, c.height);
    g.fillStyle = "#3b2a20";
    for (const x of [120, 240]) { g.beginPath(); g.ellipse(x, 110, 16, 10, 0, 0, 2 * Math.PI); g.fill(); }
    const cx = 180, cy = 215, w = 70 * m.width, o = 3 + 55 * m.open;
    g.beginPath();  // the lips' outline: upper and lower curves between the corners
    g.moveTo(cx - w, cy);
    g.quadraticCurveTo(cx, cy - o / 2 - 14, cx + w, cy);
    g.quadraticCurveTo(cx, cy + o / 2 + 18, cx - w, cy);
    g.fillStyle = "#b5524f"; g.fill();
    g.beginPath();  // the opening
    g.moveTo(cx - w + 8, cy);
    g.quadraticCurveTo(cx, cy - o / 2, cx + w - 8, cy);
    g.quadraticCurveTo(cx, cy + o / 2, cx - w + 8, cy);
    g.fillStyle = "#2a0f0f"; g.fill();
    requestAnimationFrame(draw);
  }

  function onFrame(f) {
    if (f.index !== S.lastIndex + 1) S.gaps++;
    S.lastIndex = f.index; S.lastTime = f.time; S.frames++;
    const t = captured(Math.round(f.time * rate));
    if (t !== null) S.delays.push(performance.now() - t);
    if (S.delays.length > 6000) S.delays.splice(0, 1000);
    S.mouth = mouthOf(f);
    S.opens.push(S.mouth.open);
    if (S.opens.length > 6000) S.opens.splice(0, 1000);
    if (S.frames % 10 === 0) show();
  }

  async function outputs() {
    try { return (await (await fetch("status")).json()).outputs; } catch (e) { return ["trajectory"]; }
  }

  async function start(kind, file) {
    if (ws) return;
    S.status = "connecting"; show();
    try {
      try { ctx = new AudioContext({sampleRate: 16000}); } catch (e) { ctx = new AudioContext(); }
      rate = ctx.sampleRate;
      await ctx.audioWorklet.addModule("pcm-worklet.js");
      node = new AudioWorkletNode(ctx, "pcm-capture", {processorOptions: {block: Math.round(rate * 0.02)}});
      if (kind === "mic") {
        media = await navigator.mediaDevices.getUserMedia({audio: {echoCancellation: false, noiseSuppression: false,
                                                                   autoGainControl: false, channelCount: 1}});
        source = ctx.createMediaStreamSource(media);
        const mute = ctx.createGain(); mute.gain.value = 0;   // pulled by the graph, not heard (no feedback)
        node.connect(mute).connect(ctx.destination);
      } else {
        const buf = await ctx.decodeAudioData(await file.arrayBuffer());
        source = ctx.createBufferSource(); source.buffer = buf;
        node.connect(ctx.destination);
        source.onended = () => stop();
      }
    } catch (e) { fail(`audio: ${e}`); return; }
    const wanted = await outputs();
    ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
    ws.binaryType = "arraybuffer";
    ws.onopen = () => ws.send(JSON.stringify(Object.assign({type: "hello", protocol: "torchlip.live/1",
      sample_rate: rate, outputs: wanted}, token ? {token} : {})));
    ws.onmessage = (ev) => {
      const m = JSON.parse(ev.data);
      if (m.type === "frame") onFrame(m);
      else if (m.type === "ready") {
        S.ready = m; S.status = "streaming"; show();
        node.port.onmessage = (e) => {
          blocks.push({end: e.data.end, n: e.data.pcm.byteLength / 2, wall: performance.now()});
          if (blocks.length > 1000) blocks.splice(0, 200);
          if (ws && ws.readyState === WebSocket.OPEN) { ws.send(e.data.pcm); S.sent = e.data.end; }
        };
        source.connect(node);
        if (source.start) source.start();
        ctx.resume();
        $("stop").disabled = false;
      } else if (m.type === "end") { S.status = "ended"; show(); }
    };
    ws.onclose = (ev) => {
      S.closeCode = ev.code; S.closeReason = ev.reason;
      if (S.status !== "ended") S.status = "closed";
      teardown(); show();
    };
    ws.onerror = () => S.errors.push("WebSocket error");
  }

  function teardown() {
    if (media) media.getTracks().forEach((t) => t.stop());
    if (ctx) ctx.close();
    ws = null; ctx = null; media = null; node = null; source = null; blocks = [];
    $("stop").disabled = true;
  }

  function stop() {
    if (ws && ws.readyState === WebSocket.OPEN) { S.status = "flushing"; ws.send(JSON.stringify({type: "end"})); }
    if (node) node.port.onmessage = null;
    show();
  }

  S.start = start; S.stop = stop;
  $("mic").onclick = () => start("mic");
  $("file").onchange = (e) => e.target.files[0] && start("file", e.target.files[0]);
  $("stop").onclick = stop;
  window.addEventListener("error", (e) => S.errors.push(String(e.message)));
  requestAnimationFrame(draw);
  if (q.get("source") === "mic") start("mic");
})();
