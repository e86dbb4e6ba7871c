// The teaching sessions: a list, and a form to create one.

import { api, on } from "./api.js";
import { fmtTime, h, showError } from "./dom.js";

export async function sessionsPage(view, { onLeave }) {
  const list = h("tbody");
  const draw = async () => {
    const sessions = await api("/sessions");
    list.replaceChildren(...sessions.reverse().map((s) => h("tr", {},
      h("td", {}, h("a", { href: `#/sessions/${s.id}` }, s.name)),
      h("td", {}, s.task), h("td", {}, s.created_by), h("td", {}, fmtTime(s.created_at)))));
    if (!sessions.length) {
      list.append(h("tr", {}, h("td", { colspan: 4, class: "muted" }, "No sessions yet.")));
    }
  };
  const name = h("input", { id: "new-session-name", required: true, maxlength: 128,
                            placeholder: "beam picking, week 3" });
  // The task is chosen from those the robots run (each control process registers its
  // own): a typed "pik" made a session no robot could teach.
  const task = h("select", { id: "new-session-task", required: true });
  // What follows each round: a preset trained by itself when the round closes, or
  // training by hand on the Training page.
  const preset = h("select", { id: "new-session-preset" },
    h("option", { value: "" }, "by hand (Training page)"));
  const method = h("select", { id: "new-session-method" },
    h("option", { value: "continual" }, "Continual DAgger (fine-tune)"),
    h("option", { value: "batched" }, "Batched DAgger (from scratch)"));
  // What the policies observe: a real robot has its wrist cameras, not the simulator's
  // object poses (its control process refuses a policy of those).
  const obs = h("select", { id: "new-session-obs" },
    h("option", { value: "state" }, "the simulator's state (simulation only)"),
    h("option", { value: "cameras" }, "the wrist cameras (what a real robot has)"));
  const create = h("button", { type: "submit", class: "primary" }, "Create session");
  const noRobot = h("p", { class: "muted", id: "no-robot-task" },
    "No robot has registered yet: start the control process (robocopilot up does) and its "
    + "task appears here.");
  let robots = [];
  const pickObs = () => {
    const real = robots.some((r) => r.task === task.value && r.backend === "hardware");
    obs.value = real ? "cameras" : "state";
  };
  task.addEventListener("change", pickObs);
  const drawTasks = async () => {
    robots = await api("/robots");
    const tasks = [...new Set(robots.map((r) => r.task).filter(Boolean))].sort();
    const chosen = task.value;
    task.replaceChildren(...tasks.map((t) => h("option", { value: t }, t)));
    if (tasks.includes(chosen)) task.value = chosen;
    if (task.value !== chosen) pickObs();
    create.disabled = !tasks.length;
    noRobot.hidden = tasks.length > 0;
  };
  const form = h("form", { class: "card op", id: "create-session" },
    h("h2", {}, "New teaching session"),
    h("div", { class: "row" },
      h("label", {}, "Name", name), h("label", {}, "Task", task), create),
    h("div", { class: "row" },
      h("label", {}, "Training after each round", preset),
      h("label", {}, "After a DAgger round", method),
      h("label", {}, "The policies observe", obs)),
    noRobot);
  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    try {
      const body = { name: name.value, task: task.value };
      if (preset.value) {
        body.training = { preset: preset.value, method: method.value, obs: obs.value };
      }
      const created = await api("/sessions", { method: "POST", body });
      location.hash = `#/sessions/${created.id}`;
    } catch (err) {
      showError(form, err);
    }
  });
  view.append(h("h1", {}, "Teaching sessions"), form,
    h("section", { class: "card" }, h("table", { class: "table", id: "sessions" },
      h("thead", {}, h("tr", {}, h("th", {}, "Name"), h("th", {}, "Task"),
                       h("th", {}, "Created by"), h("th", {}, "Created"))), list)));
  onLeave(on("session", () => draw().catch((err) => showError(view, err))));
  onLeave(on("robot", () => drawTasks().catch((err) => showError(view, err))));
  const drawPresets = async () => {
    for (const p of await api("/training/presets")) {
      preset.append(h("option", { value: p.name, title: p.description }, p.name));
    }
  };
  await Promise.all([draw(), drawTasks(), drawPresets()]);
}
