// The legend of the overlay colours, built from the colours the overlays are drawn with (renderer.js STYLE,
// the CPU reference's OverlayStyle; slices.js SLICE_COLORS), so the two can never disagree.

import { STYLE } from "./renderer.js";
import { SLICE_COLORS } from "./slices.js";

/** [{overlay switch, mark, colour (0..255), label}] in the order shown. */
export const LEGEND = [
  { overlay: "instrument", mark: "line", color: STYLE.instrumentColor, label: "instrument axis and tip" },
  { overlay: "target", mark: "cross", color: STYLE.targetColor, label: "target (X fiducial)" },
  { overlay: "target", mark: "line", color: STYLE.normalColor, label: "target normal" },
  { overlay: "port", mark: "ring", color: STYLE.portColor, label: "robot port" },
  { overlay: "slices", mark: "cross", color: SLICE_COLORS.crosshair, label: "tip crosshair (slices)" },
  { overlay: null, mark: "line", color: STYLE.instrumentColor, alpha: STYLE.occludedAlpha, label: "faded: behind tissue" },
];

/** Fill the element with the legend's rows. */
export function buildLegend(el) {
  el.innerHTML = LEGEND.map((e) => `<li data-overlay="${e.overlay || ""}"><span class="swatch ${e.mark}" ` +
    `data-color="${e.color.join(",")}" style="--c: rgb(${e.color.join(", ")}); opacity: ${e.alpha ?? 1}"></span>` +
    `${e.label}</li>`).join("");
}

/** Show only the rows of the overlays that are switched on. */
export function updateLegend(el, overlays) {
  for (const li of el.querySelectorAll("li")) {
    const k = li.dataset.overlay;
    li.hidden = !!k && overlays[k] === false;
  }
}
