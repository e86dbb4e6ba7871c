// One episode: its labels, who drove when, the policy/human disagreement and joint traces.

import { api, apiBlob, auth, on } from "./api.js";
import { fmtTime, h, pct, shortId, showError } from "./dom.js";
import {
  SEGMENT_COLOURS, SEGMENT_NAMES, SOURCE_COLOURS, SOURCE_NAMES, legend, lineChart, sourceTimeline,
} from "./plot.js";
import { chooseRobot, sendCommand, viserSlot } from "./robot.js";

// Wide plots: the episode page spans the window, and a narrow viewBox would blow the text up.
const WIDE = { width: 1200, height: 220, xLabel: "s" };
// Joints per plot: beyond this the lines are too many to tell apart.
const JOINTS_PER_PLOT = 8;

export async function episodePage(view, { params: [episodeId], onLeave }) {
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
  const timeline = sourceTimeline(trace.sources, trace.num_steps, trace.fps,
                                  { width: 1200, height: 78, segments: trace.segments });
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
    trace.cameras.length ? replayCard(episode.id, trace, timeline) : null,
    h("section", { class: "card", id: "control-timeline" }, timeline,
      legend([0, 1, 2, 3].map((k) => [SOURCE_NAMES[k], SOURCE_COLOURS[k]]).concat(
        trace.segments.length ? [1, 2].map((k) => [`take-over: ${SEGMENT_NAMES[k]}`,
                                                    SEGMENT_COLOURS[k]]) : []))),
    ...await replay3d(episode, onLeave),
    h("section", { class: "card plots-wide" }, ...plots));
}

// The episode played in a robot's 3D view (the follower, the leader's ghost and the
// proposal's, with the view's own scrubber), on a robot that runs the episode's task: the
// one chosen in the robot panel if it does. The robot says there if it cannot replay it.
async function replay3d(episode, onLeave) {
  const { robots, robot: chosen } = await chooseRobot();
  const fits = robots.filter((r) => !r.task || r.task === episode.task);
  let robot = fits.find((r) => r.id === chosen?.id) ?? fits[0] ?? null;
  const message = h("p", { class: "muted", id: "replay-3d-message" });
  const card = h("section", { class: "card", id: "replay-3d" }, h("h2", {}, "3D replay"));
  if (!robot) {
    message.textContent = `No robot runs ${episode.task}: a replay needs one with its 3D view.`;
    card.append(message);
    return [card];
  }
  let before = null;  // the robot's alerts when the replay was sent: newer ones are news
  const button = h("button", { class: "op", id: "replay-3d-button", disabled: !auth.canAct,
                               onclick: async () => {
    try {
      await sendCommand(robot, "replay_episode", { episode_id: episode.id });
      before = new Set(robot.state?.alerts ?? []);
      message.textContent = `Sent to ${robot.name}: the 3D view below plays the episode; `
        + "its Replay panel scrubs, and Back to live (or the next episode) ends it.";
      // Into sight: the browser does not draw a view out of sight, the replay included.
      slot.scrollIntoView({ block: "center" });
    } catch (err) {
      showError(message, err);
    }
  } }, "Replay in the 3D view");
  onLeave(on("robot", (r) => {
    if (r.id !== robot.id) return;
    robot = r;
    const alerts = r.state?.alerts ?? [];
    const refused = before === null ? null : alerts.findLast(
      (a) => !before.has(a) && a.startsWith(`refused: replay_episode ${episode.id}`));
    if (refused) message.textContent = `${r.name} could not replay it: ${refused.slice(9)}`;
  }));
  const slot = viserSlot(() => robot, onLeave);
  card.append(h("div", { class: "row compact" }, button,
                h("span", { class: "muted" }, `on ${robot.name}`)), message);
  return [card, slot];
}

// Who drove at ``step``: the run-length encoded sources of the trace.
function sourceAt(runs, step) {
  const run = runs.find((r) => r.start <= step && step < r.end);
  return run ? SOURCE_NAMES[run.source] : "—";
}

// The recorded cameras, played together, with a scrubber over the episode's steps that
// moves the cursor on the timeline of who drove (frame i of each video is step i).
function replayCard(episodeId, trace, timeline) {
  const last = Math.max(trace.num_steps - 1, 0);
  const videos = trace.cameras.map((camera) => h("video", {
    id: `video-${camera}`, muted: true, playsinline: true, preload: "auto", title: camera }));
  const scrubber = h("input", { id: "replay-step", type: "range", min: 0, max: last, value: 0,
                                step: 1, class: "scrubber" });
  const readout = h("span", { id: "replay-readout", class: "muted" });
  const play = h("button", { id: "replay-play", class: "quiet" }, "Play");
  const message = h("div");
  const show = (step) => {
    scrubber.value = step;
    readout.textContent = `step ${step} · ${(step / trace.fps).toFixed(1)} s · `
      + `${sourceAt(trace.sources, step)} drove`;
    timeline.setCursor(step);
  };
  const seek = (step) => {
    for (const v of videos) v.currentTime = (step + 0.5) / trace.fps;  // inside frame ``step``
    show(step);
  };
  scrubber.addEventListener("input", () => {
    for (const v of videos) v.pause();
    seek(Number(scrubber.value));
  });
  // The first camera leads; the others follow it.
  videos[0].addEventListener("timeupdate", () => {
    const step = Math.min(last, Math.floor(videos[0].currentTime * trace.fps));
    for (const v of videos.slice(1)) {
      const lead = videos[0].currentTime;
      if (Math.abs(v.currentTime - lead) > 0.2) v.currentTime = lead;
    }
    show(step);
  });
  videos[0].addEventListener("play", () => { play.textContent = "Pause"; });
  videos[0].addEventListener("pause", () => { play.textContent = "Play"; });
  play.addEventListener("click", () => {
    if (videos[0].paused) for (const v of videos) v.play().catch(() => {});
    else for (const v of videos) v.pause();
  });
  Promise.all(trace.cameras.map((camera, i) =>
    apiBlob(`/console/episodes/${episodeId}/videos/${camera}`).then((blob) => {
      videos[i].src = URL.createObjectURL(blob);
    }))).then(() => seek(0), (err) => showError(message, err));
  return h("section", { class: "card", id: "replay" },
    h("h2", {}, "Replay"),
    h("div", { class: "videos" }, ...videos.map((v, i) => h("figure", {}, v,
      h("figcaption", {}, trace.cameras[i].replace(/_/g, " "))))),
    h("div", { class: "row compact" }, play, scrubber, readout), message);
}
