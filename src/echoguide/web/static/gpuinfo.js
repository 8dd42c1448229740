// Which GL implementation draws the page, and whether it is a software one (SwiftShader, llvmpipe, ...):
// then every ray-cast frame runs on the CPU, at about 1 frame per second for a full-window view.

const SOFTWARE = /swiftshader|llvmpipe|softpipe|lavapipe|basic render|software/i;
const NAMES = { swiftshader: "SwiftShader", llvmpipe: "llvmpipe", softpipe: "softpipe", lavapipe: "lavapipe",
                "basic render": "Microsoft Basic Render", software: "a software renderer" };

/** {renderer, vendor, software, name} of a WebGL context (the unmasked strings where the browser gives them). */
export function glRendererInfo(gl) {
  let renderer = "", vendor = "";
  try {
    const ext = gl.getExtension("WEBGL_debug_renderer_info");
    renderer = String(gl.getParameter(ext ? ext.UNMASKED_RENDERER_WEBGL : gl.RENDERER) || "");
    vendor = String(gl.getParameter(ext ? ext.UNMASKED_VENDOR_WEBGL : gl.VENDOR) || "");
  } catch (err) { /* an unknown renderer is not reported as software */ }
  const m = SOFTWARE.exec(renderer) || SOFTWARE.exec(vendor);
  return { renderer, vendor, software: !!m, name: m ? NAMES[m[0].toLowerCase()] || m[0] : null };
}
