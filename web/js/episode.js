// One episode: its labels, who drove when, the policy/human disagreement and joint traces.

import { api, auth } from "./api.js";
import { fmtTime, h, pct, shortId, showError } from "./dom.js";
import { SOURCE_COLOURS, SOURCE_NAMES, legend, lineChart, sourceTimeline } from "./plot.js";

// Wide plots: the episode page spans the window, and a narrow viewBox would blow the text up.
const WIDE = { width: 1200, height: 220, xLabel: "s" };
// Joints per plot: beyond this the lines are too many to tell apart.
const JOINTS_PER_PLOT = 8;

export async function episodePage(view, { params: [episodeId] }) {
  const [episode, trace] = await Promise.all([
    api(`/episodes/${episodeId}`), api(`/console/episodes/${episodeId}/trace`)]);
  const message = h("div");
  const labels = h("div", { class: "buttons" });
  const drawLabels = (e) => {
    const set = async (changes) => {
      try {
        drawLabels(await api(`/episodes/${e.id}/labels`, { method: "PATCH", body: changes }));
        showError(message, null);
      } catch (err) {
        showError(message, err);
      }
    };
    labels.replaceChildren(
      h("span", { class: "muted" }, `outcome: ${e.success === null ? "unlabelled"
        : e.success ? "success" : "failure"}${e.discarded ? ", discarded" : ""}`),
      h("button", { class: "op", onclick: () => set({ success: true }) }, "Success"),
      h("button", { class: "op", onclick: () => set({ success: false }) }, "Failure"),
      h("button", { class: "op", onclick: () => set({ discarded: !e.discarded }) },
        e.discarded ? "Keep" : "Discard"));
  };
  drawLabels(episode);

  const xs = trace.steps.map((i) => i / trace.fps);
  const plots = [];
  if (trace.disagreement) {
    plots.push(lineChart("Disagreement |action − proposal| (gaps: no proposal)",
      [{ name: "disagreement", xs, ys: trace.disagreement }], WIDE));
  }
  for (const [field, rows] of Object.entries(trace.traces)) {
    const joints = rows[0]?.length ?? 0;
    for (let first = 0; first < joints; first += JOINTS_PER_PLOT) {
      const series = [];
      for (let j = first; j < Math.min(first + JOINTS_PER_PLOT, joints); j++) {
        series.push({ name: `${field}[${j}]`, xs, ys: rows.map((r) => r[j]) });
      }
      const range = joints > JOINTS_PER_PLOT
        ? ` joints ${first}–${Math.min(first + JOINTS_PER_PLOT, joints) - 1}` : "";
      plots.push(lineChart(`${field}${range}`, series, WIDE));
    }
  }
  view.append(
    h("div", { class: "page-head" },
      h("h1", {}, `Episode ${shortId(episode.id)}`),
      h("a", { href: `#/sessions/${episode.session_id}` }, "← back to the session")),
    h("section", { class: "card" },
      h("dl", { class: "facts wide" },
        h("dt", {}, "Task"), h("dd", {}, episode.task),
        h("dt", {}, "Operator"), h("dd", {}, episode.operator),
        h("dt", {}, "Recorded"), h("dd", {}, fmtTime(episode.recorded_at)),
        h("dt", {}, "Steps"), h("dd", {}, `${episode.num_steps} at ${trace.fps} Hz`),
        h("dt", {}, "Human steps"), h("dd", {}, pct(episode.num_steps
          ? episode.num_human_steps / episode.num_steps : null, 1)),
        h("dt", {}, "Interventions"), h("dd", {}, episode.interventions.length),
        h("dt", {}, "Policy"), h("dd", {}, shortId(episode.policy_id)),
        h("dt", {}, "Notes"), h("dd", {}, episode.notes || "—"),
        h("dt", {}, "State"), h("dd", {}, episode.partial ? "partial (recording cut short)"
          : "complete")),
      labels, message,
      auth.canAct ? null : h("p", { class: "muted" }, "Viewer: labelling needs an operator.")),
    h("section", { class: "card", id: "control-timeline" },
      sourceTimeline(trace.sources, trace.num_steps, trace.fps, { width: 1200, height: 70 }),
      legend([0, 1, 2].map((k) => [SOURCE_NAMES[k], SOURCE_COLOURS[k]]))),
    h("section", { class: "card plots-wide" }, ...plots));
}
