// torchlip live: the audio thread's half. Mono float samples in, 16-bit little-endian PCM blocks out to the page
// (which sends them over the WebSocket), with the index of the block's last sample for the delay measurement.
class PcmCapture extends AudioWorkletProcessor {
  constructor(options) {
    super();
    this.block = (options.processorOptions && options.processorOptions.block) || 320;
    this.buf = new Int16Array(this.block);
    this.fill = 0;
    this.samples = 0;
  }
  process(inputs, outputs) {
    const input = inputs[0];
    if (input && input.length) {
      const x = input[0];
      for (let i = 0; i < x.length; i++) {
        const v = Math.max(-1, Math.min(1, x[i]));
        this.buf[this.fill++] = v < 0 ? Math.round(v * 32768) : Math.round(v * 32767);
        if (this.fill === this.block) {
          this.samples += this.block;
          const out = this.buf.buffer.slice(0);  // Int16Array is little-endian on every platform browsers run on
          this.port.postMessage({pcm: out, end: this.samples}, [out]);
          this.fill = 0;
        }
      }
      const o = outputs[0];  // pass the audio through (heard when the page plays a file)
      for (let c = 0; c < o.length; c++) o[c].set(input[Math.min(c, input.length - 1)]);
    }
    return true;
  }
}
registerProcessor("pcm-capture", PcmCapture);
