// WebSocket with automatic reconnection (exponential backoff with jitter, 0.25 s .. 5 s) and the binary
// volume message decoder (format documented in echoguide/web/hub.py).

export class ReconnectingSocket {
  constructor(path, { binary = false, onMessage, onOpen, onClose, minDelayMs = 250, maxDelayMs = 5000 } = {}) {
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    this.url = `${proto}//${location.host}${path}`;
    this.binary = binary;
    this.onMessage = onMessage;
    this.onOpen = onOpen;
    this.onClose = onClose;
    this.minDelayMs = minDelayMs;
    this.maxDelayMs = maxDelayMs;
    this.delayMs = minDelayMs;
    this.connected = false;
    this.connects = 0;
    this.nextRetryAt = null;
    this.ws = null;
    this._timer = null;
    this._connect();
  }

  _connect() {
    this._timer = null;
    this.nextRetryAt = null;
    let ws;
    try {
      ws = new WebSocket(this.url);
    } catch (err) {
      this._schedule();
      return;
    }
    if (this.binary) ws.binaryType = "arraybuffer";
    this.ws = ws;
    ws.onopen = () => {
      this.connected = true;
      this.connects += 1;
      this.delayMs = this.minDelayMs;
      if (this.onOpen) this.onOpen(this);
    };
    ws.onmessage = (ev) => this.onMessage && this.onMessage(ev.data, this);
    ws.onclose = () => {
      const was = this.connected;
      this.connected = false;
      this.ws = null;
      if (this.onClose) this.onClose(this, was);
      this._schedule();
    };
    ws.onerror = () => {}; // followed by close
  }

  _schedule() {
    if (this._timer !== null) return;
    const delay = Math.min(this.delayMs, this.maxDelayMs) * (0.8 + 0.4 * Math.random());
    this.delayMs = Math.min(this.delayMs * 2, this.maxDelayMs);
    this.nextRetryAt = performance.now() + delay;
    this._timer = setTimeout(() => this._connect(), delay);
  }

  send(obj) {
    if (this.ws && this.ws.readyState === WebSocket.OPEN) {
      this.ws.send(typeof obj === "string" ? obj : JSON.stringify(obj));
      return true;
    }
    return false;
  }
}

const MAGIC = [0x45, 0x47, 0x56, 0x4c]; // "EGVL"

/** Decode a binary volume message: {header, voxels: Uint8Array (view into the buffer)}. */
export function decodeVolume(buffer) {
  if (!(buffer instanceof ArrayBuffer) || buffer.byteLength < 12) throw new Error("volume message too short");
  const bytes = new Uint8Array(buffer);
  for (let i = 0; i < 4; i++) if (bytes[i] !== MAGIC[i]) throw new Error("not a volume message (bad magic)");
  const view = new DataView(buffer);
  const version = view.getUint16(4, true);
  if (version !== 1) throw new Error(`unsupported volume message version ${version}`);
  const headerLength = view.getUint32(8, true);
  if (headerLength < 12 || headerLength > buffer.byteLength) throw new Error("bad header length");
  const header = JSON.parse(new TextDecoder().decode(bytes.subarray(12, headerLength)));
  const [nz, ny, nx] = header.shape;
  const n = nz * ny * nx;
  if (buffer.byteLength - headerLength !== n) throw new Error(`voxel payload ${buffer.byteLength - headerLength} != ${n}`);
  if (header.dtype !== "uint8") throw new Error(`unsupported dtype ${header.dtype}`);
  return { header, voxels: new Uint8Array(buffer, headerLength, n) };
}
