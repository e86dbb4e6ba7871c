// Small SVG plots: rates with confidence intervals, line traces, and a control-source
// timeline. Each returns an <svg> sized by viewBox, so CSS decides the width.

const NS = "http://www.w3.org/2000/svg";
export const SOURCE_COLOURS = { 0: "#9aa3ad", 1: "#2f6fd6", 2: "#e0761a", 3: "#c9a227" };
// 3: a hand-over's blend, the action a mix of the two (contract.episode.Source.BLEND)
export const SOURCE_NAMES = { 0: "nobody", 1: "policy", 2: "human", 3: "blend" };
// A take-over's parts (contract.episode.Segment): undoing the policy's mistake, then the task.
export const SEGMENT_COLOURS = { 1: "#c0392b", 2: "#2a9d5c" };
export const SEGMENT_NAMES = { 1: "recovery", 2: "correction" };
const PALETTE = ["#2f6fd6", "#e0761a", "#2a9d5c", "#c0392b", "#8e44ad", "#16a2b8",
                 "#b8860b", "#5d6d7e"];

function s(tag, attrs = {}, ...children) {
  const el = document.createElementNS(NS, tag);
  for (const [k, v] of Object.entries(attrs)) el.setAttribute(k, v);
  el.append(...children);
  return el;
}

function title(text) {
  return s("title", {}, text);
}

const PAD = { left: 44, right: 12, top: 22, bottom: 30 };

function frame(width, height, heading) {
  const svg = s("svg", { viewBox: `0 0 ${width} ${height}`, class: "plot", role: "img",
                         "aria-label": heading });
  svg.append(s("text", { x: PAD.left, y: 14, class: "plot-title" }, heading));
  return svg;
}

function yAxis(svg, y, ticks, width, format) {
  for (const v of ticks) {
    svg.append(s("line", { x1: PAD.left, x2: width - PAD.right, y1: y(v), y2: y(v),
                           class: "gridline" }),
               s("text", { x: PAD.left - 6, y: y(v) + 4, class: "tick", "text-anchor": "end" },
                 format(v)));
  }
}

function niceTicks(lo, hi, count = 4) {
  if (hi <= lo) return [lo];
  const step = 10 ** Math.floor(Math.log10((hi - lo) / count));
  const mult = [1, 2, 5, 10].find((m) => (hi - lo) / (m * step) <= count) ?? 10;
  const inc = mult * step;
  const out = [];
  for (let v = Math.ceil(lo / inc) * inc; v <= hi + 1e-12; v += inc) out.push(+v.toPrecision(6));
  return out;
}

// points: [{label, value, low, high}] with values in 0..1; null values are skipped.
export function rateChart(heading, points, { width = 360, height = 200 } = {}) {
  const svg = frame(width, height, heading);
  const n = points.length;
  const x = (i) => PAD.left + (n <= 1 ? 0.5 : i / (n - 1)) * (width - PAD.left - PAD.right);
  const y = (v) => height - PAD.bottom - v * (height - PAD.top - PAD.bottom);
  yAxis(svg, y, [0, 0.25, 0.5, 0.75, 1], width, (v) => `${v * 100}%`);
  let path = "";
  points.forEach((p, i) => {
    svg.append(s("text", { x: x(i), y: height - 10, class: "tick", "text-anchor": "middle" },
                 p.label));
    if (p.value === null || p.value === undefined) return;
    if (p.low !== undefined && p.high !== undefined) {
      svg.append(s("line", { x1: x(i), x2: x(i), y1: y(p.low), y2: y(p.high), class: "ci" }),
                 s("line", { x1: x(i) - 5, x2: x(i) + 5, y1: y(p.low), y2: y(p.low), class: "ci" }),
                 s("line", { x1: x(i) - 5, x2: x(i) + 5, y1: y(p.high), y2: y(p.high),
                             class: "ci" }));
    }
    path += `${path ? "L" : "M"}${x(i)},${y(p.value)}`;
    const dot = s("circle", { cx: x(i), cy: y(p.value), r: 4, class: "dot" });
    dot.append(title(`${p.label}: ${(100 * p.value).toFixed(1)} %` + (p.low !== undefined
      ? ` (95 % interval ${(100 * p.low).toFixed(1)}–${(100 * p.high).toFixed(1)} %)` : "")
      + (p.n !== undefined ? `, n = ${p.n}` : "")));
    svg.append(dot);
  });
  if (path) svg.insertBefore(s("path", { d: path, class: "line" }), svg.querySelector("circle"));
  if (!points.some((p) => p.value !== null && p.value !== undefined)) {
    svg.append(s("text", { x: width / 2, y: height / 2, class: "empty", "text-anchor": "middle" },
                 "no data yet"));
  }
  return svg;
}

// series: [{name, xs, ys}] where ys may hold nulls (gaps).
export function lineChart(heading, series, { width = 720, height = 200, xLabel = "" } = {}) {
  const svg = frame(width, height, heading);
  const xsAll = series.flatMap((d) => d.xs);
  const ysAll = series.flatMap((d) => d.ys).filter((v) => v !== null && Number.isFinite(v));
  if (!xsAll.length || !ysAll.length) {
    svg.append(s("text", { x: width / 2, y: height / 2, class: "empty", "text-anchor": "middle" },
                 "no data"));
    return svg;
  }
  const [x0, x1] = [Math.min(...xsAll), Math.max(...xsAll)];
  let [y0, y1] = [Math.min(...ysAll), Math.max(...ysAll)];
  if (y0 === y1) { y0 -= 1; y1 += 1; }
  const x = (v) => PAD.left + (x1 === x0 ? 0.5 : (v - x0) / (x1 - x0))
    * (width - PAD.left - PAD.right);
  const y = (v) => height - PAD.bottom - (v - y0) / (y1 - y0) * (height - PAD.top - PAD.bottom);
  yAxis(svg, y, niceTicks(y0, y1), width, (v) => String(+v.toPrecision(3)));
  for (const v of niceTicks(x0, x1, 6)) {
    svg.append(s("text", { x: x(v), y: height - 12, class: "tick", "text-anchor": "middle" },
                 String(+v.toPrecision(4))));
  }
  if (xLabel) {
    svg.append(s("text", { x: width - PAD.right, y: height - 1, class: "tick",
                           "text-anchor": "end" }, xLabel));
  }
  series.forEach((d, k) => {
    let path = "";
    let pen = false;
    d.ys.forEach((v, i) => {
      if (v === null || !Number.isFinite(v)) { pen = false; return; }
      path += `${pen ? "L" : "M"}${x(d.xs[i]).toFixed(1)},${y(v).toFixed(1)}`;
      pen = true;
    });
    const line = s("path", { d: path, class: "trace", stroke: PALETTE[k % PALETTE.length] });
    line.append(title(d.name));
    svg.append(line);
  });
  return svg;
}

// runs: [{start, end, source}] over numSteps steps; who drove when. segments: [{start, end,
// segment}], the take-overs' recovery and correction, as a band under the runs.
export function sourceTimeline(runs, numSteps, fps,
                               { width = 720, height = 64, segments = [] } = {}) {
  const svg = frame(width, height, "Who was in control");
  const x = (step) => PAD.left + step / Math.max(numSteps, 1) * (width - PAD.left - PAD.right);
  const band = segments.length ? 8 : 0;
  const steps = (r) => `steps ${r.start}–${r.end - 1} `
    + `(${(r.start / fps).toFixed(1)}–${(r.end / fps).toFixed(1)} s)`;
  for (const r of runs) {
    const rect = s("rect", { x: x(r.start), y: PAD.top, width: Math.max(x(r.end) - x(r.start), 1),
                             height: height - PAD.top - 22 - band, fill: SOURCE_COLOURS[r.source],
                             class: `run source-${SOURCE_NAMES[r.source]}` });
    rect.append(title(`${SOURCE_NAMES[r.source]}: ${steps(r)}`));
    svg.append(rect);
  }
  for (const r of segments) {
    const rect = s("rect", { x: x(r.start), y: height - 22 - band + 1,
                             width: Math.max(x(r.end) - x(r.start), 1), height: band - 1,
                             fill: SEGMENT_COLOURS[r.segment],
                             class: `segment segment-${SEGMENT_NAMES[r.segment]}` });
    rect.append(title(`${SEGMENT_NAMES[r.segment]}: ${steps(r)}`));
    svg.append(rect);
  }
  for (const v of niceTicks(0, numSteps / fps, 8)) {
    svg.append(s("text", { x: x(v * fps), y: height - 6, class: "tick", "text-anchor": "middle" },
                 `${v} s`));
  }
  // The replay's step, as a line across the runs (hidden until a replay moves it).
  const cursor = s("line", { x1: x(0), x2: x(0), y1: PAD.top - 4, y2: height - 18,
                             class: "cursor", visibility: "hidden" });
  svg.append(cursor);
  svg.setCursor = (step) => {
    const at = x(step + 0.5);
    cursor.setAttribute("x1", at);
    cursor.setAttribute("x2", at);
    cursor.setAttribute("visibility", "visible");
  };
  return svg;
}

export function legend(entries) {
  const div = document.createElement("div");
  div.className = "legend";
  for (const [name, colour] of entries) {
    const item = document.createElement("span");
    const swatch = document.createElement("i");
    swatch.style.background = colour;
    item.append(swatch, name);
    div.append(item);
  }
  return div;
}

export { PALETTE };
