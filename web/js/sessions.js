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
  const task = h("input", { id: "new-session-task", required: true, value: "pick",
                            pattern: "[a-z][a-z0-9_]*", maxlength: 64 });
  const form = h("form", { class: "card op", id: "create-session" },
    h("h2", {}, "New teaching session"),
    h("div", { class: "row" },
      h("label", {}, "Name", name), h("label", {}, "Task", task),
      h("button", { type: "submit", class: "primary" }, "Create session")));
  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    try {
      const created = await api("/sessions", { method: "POST",
                                               body: { name: name.value, task: task.value } });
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
  await draw();
}
