// The live robot panel: status from heartbeats over SSE, and the operator's commands.

import { api, apiBlob, auth, on } from "./api.js";
import { fmtTime, h, shortId, showError } from "./dom.js";

const ROBOT_KEY = "robocopilot.robot";
const VISER_KEY = "robocopilot.viserUrl";
// A robot that has not sent a heartbeat for this long is shown as silent.
const STALE_MS = 5000;

export async function chooseRobot() {
  const robots = await api("/robots");
  const wanted = localStorage.getItem(ROBOT_KEY);
  return { robots, robot: robots.find((r) => r.id === wanted) ?? robots[0] ?? null };
}

export function rememberRobot(id) {
  localStorage.setItem(ROBOT_KEY, id);
}

export async function sendCommand(robot, kind, payload = {}) {
  return api(`/robots/${robot.id}/commands`, { method: "POST", body: { kind, payload } });
}

// The control process reports alerts as "kind: detail" (control/core/controller.py).
const ALERT_TITLES = {
  comms: "The control process cannot reach the server",
  safe: "Robot in SAFE mode",
  policy_fallback: "Policy fell back to holding position",
  help: "The policy is asking for help",
  // These say it all in their detail ("operator grabbed the leader").
  take_over: "",
  release: "",
  correction: "",
  refused: "Command refused",
  upload: "Episode upload",
  error: "Error",
};

function parseAlert(text) {
  const at = text.indexOf(": ");
  const kind = at > 0 ? text.slice(0, at) : text;
  const detail = at > 0 ? text.slice(at + 2) : "";
  const title = ALERT_TITLES[kind] ?? kind;
  return { kind, title: title || detail ? title : kind, detail };
}

function alertItem({ kind, title, detail }) {
  const cls = `alert alert-${kind.replace(/[^a-z_]/g, "")}`;
  if (!title) return h("li", { class: cls }, detail.charAt(0).toUpperCase() + detail.slice(1));
  return h("li", { class: cls }, h("strong", {}, title), detail ? ` — ${detail}` : "");
}

export async function robotPanel(onLeave, { onRobot } = {}) {
  const card = h("section", { class: "card robot", id: "robot-panel" });
  let { robots, robot } = await chooseRobot();
  let deployed = null;
  const status = h("div", { class: "status" });
  const alerts = h("ul", { class: "alerts", id: "robot-alerts" });
  // The copilot's help request stands apart from the other alerts: it asks for a person.
  const helpBanner = h("div", { class: "help-banner", id: "help-request", hidden: true });
  const message = h("div");
  const cameras = cameraStrip();

  const button = (kind, label, cls) => h("button", {
    class: `op ${cls}`, id: `cmd-${kind}`, disabled: !robot,
    onclick: async () => {
      try {
        await sendCommand(robot, kind);
        showError(message, null);
      } catch (err) {
        showError(message, err);
      }
    },
  }, label);

  const draw = () => {
    if (!robot) {
      status.replaceChildren(h("p", { class: "muted" },
        "No robot has registered. Start the control process to see it here."));
      alerts.replaceChildren();
      return;
    }
    const st = robot.state ?? {};
    const age = robot.last_heartbeat_at ? Date.now() - Date.parse(robot.last_heartbeat_at)
      : Infinity;
    const silent = age > STALE_MS;
    status.replaceChildren(
      h("dl", { class: "facts" },
        h("dt", {}, "Robot"), h("dd", {}, `${robot.name} (${robot.backend})`),
        h("dt", {}, "Mode"), h("dd", { id: "robot-mode", class: `mode mode-${st.mode ?? "none"}` },
                               st.mode ?? "unknown"),
        h("dt", {}, "In control"), h("dd", { id: "robot-in-control",
                                              class: `who-${st.in_control ?? "none"}` },
                                     st.in_control ?? "unknown"),
        h("dt", {}, "Loop"), h("dd", {}, st.loop_hz ? `${st.loop_hz.toFixed(1)} Hz` : "—"),
        h("dt", {}, "Episode"), h("dd", {}, st.episode_id ? shortId(st.episode_id) : "none"),
        h("dt", {}, "Heartbeat"), h("dd", { class: silent ? "bad" : "" },
          silent ? `silent since ${fmtTime(robot.last_heartbeat_at)}` : "live"),
        h("dt", {}, "Deployed policy"), h("dd", { id: "deployed-policy" },
          deployed ? shortId(deployed) : "none sent")));
    const items = (st.alerts ?? []).map(parseAlert);
    if (silent && robot.last_heartbeat_at) {
      items.unshift({ kind: "silent", title: "No heartbeat from the control process", detail: "" });
    }
    // Asking while the policy still drives: once a person holds the robot, it is answered.
    const asking = st.mode === "policy" && items.some((a) => a.kind === "help");
    // While the banner shows the request, the list keeps the other alerts.
    alerts.replaceChildren(...items.filter((a) => !asking || a.kind !== "help").map(alertItem));
    helpBanner.hidden = !asking;
    if (asking) {
      const help = items.filter((a) => a.kind === "help").at(-1);
      helpBanner.replaceChildren(h("strong", {}, "The copilot asks for help"),
        h("span", {}, help.detail ? ` — ${help.detail}. ` : ". "),
        auth.canAct ? "Take over at the leader arm or with the button below." : "");
    }
  };

  const loadDeployed = async () => {
    if (!robot) return;
    const commands = await api(`/robots/${robot.id}/commands`);
    deployed = commands.find((c) => c.kind === "load_policy")?.payload?.policy_id ?? null;
  };

  const picker = robots.length > 1 ? h("select", {
    id: "robot-select",
    onchange: async (e) => {
      robot = robots.find((r) => r.id === e.target.value);
      rememberRobot(robot.id);
      cameras.clear();
      await loadDeployed();
      draw();
      onRobot?.(robot);
    },
  }, ...robots.map((r) => h("option", { value: r.id, selected: r.id === robot?.id }, r.name)))
    : null;

  card.append(h("div", { class: "card-head" }, h("h2", {}, "Robot"), picker), helpBanner,
    status, cameras.element, alerts,
    h("div", { class: "buttons" },
      button("take_over", "Take over", ""),
      // In a take-over: the policy's mistake is undone, the person carries on with the task.
      button("mark_correction", "Recovered: correcting", ""),
      button("release", "Release to policy", ""),
      button("estop", "E-STOP", "danger")),
    message);
  if (!auth.canAct) card.append(h("p", { class: "muted" }, "Viewer: commands need an operator."));

  onLeave(on("robot", (r) => {
    const known = robots.findIndex((x) => x.id === r.id);
    if (known < 0) robots.push(r);
    else robots[known] = r;
    if (!robot) robot = r;
    if (r.id !== robot.id) return;
    robot = r;
    for (const b of card.querySelectorAll("button.op")) b.disabled = false;
    draw();
    onRobot?.(robot);
  }));
  onLeave(on("command", (c) => {
    if (robot && c.robot_id === robot.id && c.kind === "load_policy") {
      deployed = c.payload.policy_id ?? null;
      draw();
    }
  }));
  onLeave(on("frame", (f) => { if (robot && f.robot_id === robot.id) cameras.show(f); }));
  onLeave(() => cameras.clear());
  // Re-judge "silent" even when no event arrives.
  const timer = setInterval(draw, 2000);
  onLeave(() => clearInterval(timer));
  await loadDeployed();
  draw();
  return { card, robot: () => robot };
}

// The wrist cameras, live: each "frame" event says a camera has a new frame at the server,
// which is fetched unless one is still on its way (then the next event fetches the newest).
function cameraStrip() {
  const element = h("div", { class: "cameras", id: "robot-cameras" });
  const shown = new Map();  // camera -> { img, url, busy }
  const show = async ({ robot_id: robotId, camera, seq }) => {
    let slot = shown.get(camera);
    if (!slot) {
      const img = h("img", { id: `camera-${camera}`, alt: `${camera} camera`, title: camera });
      slot = { img, url: null, busy: false, seq: 0 };
      shown.set(camera, slot);
      element.append(h("figure", {}, img, h("figcaption", {}, camera.replace(/_/g, " "))));
    }
    if (slot.busy || seq <= slot.seq) return;
    slot.busy = true;
    try {
      const blob = await apiBlob(`/robots/${robotId}/frames/${camera}`);
      const url = URL.createObjectURL(blob);
      if (slot.url) URL.revokeObjectURL(slot.url);
      slot.url = url;
      slot.seq = seq;
      slot.img.src = url;
    } catch {
      // The frame was replaced or the robot went away: the next event tries again.
    } finally {
      slot.busy = false;
    }
  };
  const clear = () => {
    for (const slot of shown.values()) if (slot.url) URL.revokeObjectURL(slot.url);
    shown.clear();
    element.replaceChildren();
  };
  return { element, show, clear };
}

// The Viser 3D view in an iframe. The URL comes from the robot's state when the control
// process reports one, else from what this browser was told; absent, the slot says so.
// An operator's view opens with a short-lived login from the server (its websocket at
// /login/<token>), without which the view's buttons are refused, all but the E-stop.
export function viserSlot(getRobot, onLeave) {
  const frameBox = h("div", { class: "viser-frame" });
  const login = h("p", { class: "muted", id: "viser-login" });
  const input = h("input", { id: "viser-url", type: "url", placeholder: "http://127.0.0.1:8080",
                             value: localStorage.getItem(VISER_KEY) ?? "" });
  let shown = null;
  const open = async (url) => {
    const robotId = getRobot()?.id;
    let src = url;
    if (url && robotId && auth.canAct) {
      try {
        const grant = await api(`/robots/${robotId}/view-token`, { method: "POST" });
        src = withLogin(url, grant.token);
        login.textContent = `Logged in to the 3D view as ${grant.operator}.`;
      } catch (e) {
        login.textContent = `Watching only: ${e.message}`;
      }
    } else {
      login.textContent = url ? "Watching only: the 3D view's buttons need an operator." : "";
    }
    if (url !== shown) return; // another URL arrived while the login was on its way
    frameBox.replaceChildren(url
      ? h("iframe", { src, title: "3D view of the robot", id: "viser" })
      : h("p", { class: "no-view", id: "no-viser" }, "No 3D view"));
  };
  const draw = (force = false) => {
    const url = getRobot()?.state?.viser_url || localStorage.getItem(VISER_KEY) || "";
    if (url === shown && !force) return;
    shown = url;
    open(url);
  };
  const form = h("form", { class: "row compact", onsubmit: (e) => {
    e.preventDefault();
    if (input.value) localStorage.setItem(VISER_KEY, input.value);
    else localStorage.removeItem(VISER_KEY);
    draw();
  } }, input, h("button", { type: "submit", class: "quiet" }, "Set 3D view URL"),
     h("button", { type: "button", class: "quiet", id: "viser-relogin",
                   onclick: () => draw(true) }, "Log in again"));
  onLeave(on("robot", () => draw()));  // not draw(event): that would force a reload
  draw();
  return h("section", { class: "card viser" }, h("h2", {}, "3D view"), frameBox, login,
           form);
}

// The view's page with its websocket pointed at /login/<token> on the same host (Viser's
// page takes its websocket's address from the `websocket` search parameter).
export function withLogin(url, token) {
  const page = new URL(url);
  const scheme = page.protocol === "https:" ? "wss:" : "ws:";
  const base = page.pathname.replace(/\/$/, "");
  page.searchParams.set("websocket", `${scheme}//${page.host}${base}/login/${token}`);
  return page.toString();
}
