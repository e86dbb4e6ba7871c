// Login, the hash router and the live-events indicator.

import { api, auth, connectEvents, disconnectEvents, on } from "./api.js";
import { h, showError } from "./dom.js";
import { episodePage } from "./episode.js";
import { sessionPage } from "./session.js";
import { sessionsPage } from "./sessions.js";
import { trainingPage } from "./training.js";

const app = document.getElementById("app");
const ROUTES = [
  [/^#\/sessions\/([\w-]+)$/, sessionPage],
  [/^#\/episodes\/([\w-]+)$/, episodePage],
  [/^#\/training$/, trainingPage],
  [/^#\/sessions$/, sessionsPage],
];

// What the current view must undo when it is left (SSE handlers, key handlers, timers).
let cleanups = [];

function leave() {
  for (const fn of cleanups) fn();
  cleanups = [];
}

async function render() {
  leave();
  if (!auth.whoami) return loginPage();
  const hash = location.hash || "#/sessions";
  const [pattern, page] = ROUTES.find(([re]) => re.test(hash)) ?? ROUTES.at(-1);
  const match = hash.match(pattern) ?? [];
  for (const a of document.querySelectorAll("[data-nav]")) {
    a.classList.toggle("current", hash.startsWith(`#/${a.dataset.nav}`));
  }
  const view = h("div", { class: "view" });
  app.replaceChildren(view);
  try {
    await page(view, { params: match.slice(1), onLeave: (fn) => cleanups.push(fn) });
  } catch (err) {
    showError(view, err);
  }
}

function setLive(state) {
  const el = document.getElementById("live");
  el.textContent = state;
  el.className = `live is-${state}`;
}

function loginPage() {
  const input = h("input", { type: "password", id: "token", name: "token", required: true,
                             autocomplete: "current-password", placeholder: "rcp_…" });
  const form = h("form", { class: "card login", id: "login" },
    h("h1", {}, "Log in"),
    h("p", { class: "muted" }, "Paste an API token (robocopilot token create). Viewer tokens "
      + "can look; operator tokens can also act."),
    h("label", { for: "token" }, "Token"), input,
    h("button", { type: "submit", class: "primary" }, "Log in"));
  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    try {
      auth.whoami = await api("/whoami", { token: input.value.trim() });
      auth.token = input.value.trim();
      start();
    } catch (err) {
      showError(form, err.status === 401 ? "That token is unknown or revoked." : err);
    }
  });
  app.replaceChildren(h("div", { class: "view" }, form));
  input.focus();
}

function start() {
  document.body.classList.toggle("can-act", auth.canAct);
  document.getElementById("who").textContent = `${auth.whoami.name} · ${auth.whoami.role}`;
  document.getElementById("logout").hidden = false;
  connectEvents(setLive);
  render();
}

document.getElementById("logout").addEventListener("click", () => {
  auth.token = null;
  auth.whoami = null;
  disconnectEvents();
  setLive("offline");
  document.body.classList.remove("can-act");
  document.getElementById("who").textContent = "";
  document.getElementById("logout").hidden = true;
  render();
});

window.addEventListener("hashchange", render);
// Events were dropped for this tab: what is on screen may be stale, so draw it afresh.
on("lagged", () => render());

if (auth.token) {
  api("/whoami").then((who) => { auth.whoami = who; start(); },
                      () => { auth.token = null; render(); });
} else {
  render();
}
