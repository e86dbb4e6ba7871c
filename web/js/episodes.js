// The episodes table: filters, labelling, and keyboard shortcuts for the common labels.

import { api, auth, on } from "./api.js";
import { h, pct, shortId, showError } from "./dom.js";

export const SHORTCUTS = [
  ["j / k", "next / previous episode"], ["s", "success"], ["f", "failure"],
  ["u", "clear the outcome"], ["d", "discard / keep"], ["n", "notes"],
  ["1–9", "cycle subtask: ✓ → ✗ → unset"], ["Enter", "open the episode"],
];

function outcome(e) {
  if (e.success === true) return h("span", { class: "badge ok" }, "success");
  if (e.success === false) return h("span", { class: "badge bad" }, "failure");
  return h("span", { class: "badge" }, "unlabelled");
}

function subtaskCells(e) {
  return Object.entries(e.subtasks).map(([name, ok], i) => h("span", {
    class: `subtask ${ok === true ? "ok" : ok === false ? "bad" : ""}`,
    title: `${i + 1}: ${name}`,
  }, `${i + 1} ${name} ${ok === true ? "✓" : ok === false ? "✗" : "·"}`));
}

export function episodesTable(sessionId, rounds, onLeave, onChange) {
  let episodes = [];
  let selected = 0;
  const roundFilter = h("select", { id: "filter-round" },
    h("option", { value: "" }, "all rounds"),
    ...rounds().map((r) => h("option", { value: r.id }, `round ${r.index} (${r.kind})`)));
  const labelFilter = h("select", { id: "filter-label" },
    ...[["", "any label"], ["unlabelled", "unlabelled"], ["success", "success"],
        ["failure", "failure"], ["intervened", "with interventions"],
        ["discarded", "discarded"], ["kept", "kept"]]
      .map(([v, t]) => h("option", { value: v }, t)));
  const body = h("tbody");
  const message = h("div");
  const notes = h("form", { class: "notes", hidden: true },
    h("label", { for: "notes-text" }, "Notes"),
    h("textarea", { id: "notes-text", rows: 2, maxlength: 4000 }),
    h("button", { type: "submit", class: "primary" }, "Save notes (Enter)"),
    h("button", { type: "button", class: "quiet", onclick: () => { notes.hidden = true; } },
      "Cancel (Esc)"));

  const roundName = (id) => {
    const r = rounds().find((x) => x.id === id);
    return r ? `R${r.index} ${r.kind}` : "—";
  };
  const visible = () => episodes.filter((e) => {
    if (roundFilter.value && e.round_id !== roundFilter.value) return false;
    switch (labelFilter.value) {
      case "unlabelled": return e.success === null;
      case "success": return e.success === true;
      case "failure": return e.success === false;
      case "intervened": return e.interventions.length > 0;
      case "discarded": return e.discarded;
      case "kept": return !e.discarded;
      default: return true;
    }
  });

  const draw = () => {
    const rows = visible();
    selected = Math.min(selected, Math.max(rows.length - 1, 0));
    body.replaceChildren(...rows.map((e, i) => h("tr", {
      class: `${i === selected ? "selected" : ""} ${e.discarded ? "discarded" : ""}`,
      dataset: { id: e.id }, onclick: () => { selected = i; draw(); },
      ondblclick: () => { location.hash = `#/episodes/${e.id}`; },
    },
      h("td", {}, h("a", { href: `#/episodes/${e.id}` }, shortId(e.id))),
      h("td", {}, roundName(e.round_id)), h("td", { class: "num" }, e.num_steps),
      h("td", { class: "num" }, pct(e.num_steps ? e.num_human_steps / e.num_steps : null)),
      h("td", { class: "num" }, e.interventions.length),
      h("td", { class: "label-cell" }, outcome(e)), h("td", {}, subtaskCells(e)),
      h("td", {}, e.discarded ? h("span", { class: "badge bad" }, "discarded") : "kept"),
      h("td", { class: "notes-cell" }, e.notes),
      h("td", { class: "muted" }, e.labelled_by ?? ""))));
    if (!rows.length) {
      body.append(h("tr", {}, h("td", { colspan: 10, class: "muted" }, "No episodes match.")));
    }
    body.querySelector("tr.selected")?.scrollIntoView({ block: "nearest" });
  };

  const current = () => visible()[selected];
  const label = async (changes) => {
    const e = current();
    if (!e || !auth.canAct) return;
    try {
      const updated = await api(`/episodes/${e.id}/labels`, { method: "PATCH", body: changes });
      episodes[episodes.findIndex((x) => x.id === e.id)] = updated;
      showError(message, null);
      draw();
      onChange();
    } catch (err) {
      showError(message, err);
    }
  };
  const cycleSubtask = (index) => {
    const e = current();
    const names = e ? Object.keys(e.subtasks) : [];
    if (index >= names.length) return;
    const next = { true: false, false: null, null: true }[String(e.subtasks[names[index]])];
    label({ subtasks: { ...e.subtasks, [names[index]]: next } });
  };

  notes.addEventListener("submit", (ev) => {
    ev.preventDefault();
    notes.hidden = true;
    label({ notes: notes.querySelector("textarea").value });
  });
  notes.addEventListener("keydown", (ev) => {
    if (ev.key === "Escape") notes.hidden = true;
    if (ev.key === "Enter" && !ev.shiftKey) { ev.preventDefault(); notes.requestSubmit(); }
  });

  const onKey = (ev) => {
    if (ev.target.closest("input, textarea, select") || ev.ctrlKey || ev.metaKey || ev.altKey) {
      return;
    }
    const rows = visible();
    const actions = {
      j: () => { selected = Math.min(selected + 1, rows.length - 1); draw(); },
      k: () => { selected = Math.max(selected - 1, 0); draw(); },
      s: () => label({ success: true }),
      f: () => label({ success: false }),
      u: () => label({ success: null }),
      d: () => current() && label({ discarded: !current().discarded }),
      n: () => {
        if (!current() || !auth.canAct) return;
        notes.hidden = false;
        notes.querySelector("textarea").value = current().notes;
        notes.querySelector("textarea").focus();
      },
      Enter: () => { if (current()) location.hash = `#/episodes/${current().id}`; },
    };
    const action = actions[ev.key] ?? (/^[1-9]$/.test(ev.key)
      ? () => cycleSubtask(Number(ev.key) - 1) : null);
    if (action) {
      ev.preventDefault();
      action();
    }
  };
  document.addEventListener("keydown", onKey);
  onLeave(() => document.removeEventListener("keydown", onKey));

  const load = async () => {
    episodes = await api(`/episodes?session_id=${sessionId}`);
    draw();
  };
  roundFilter.addEventListener("change", () => { selected = 0; draw(); });
  labelFilter.addEventListener("change", () => { selected = 0; draw(); });
  onLeave(on("episode", (e) => {
    if (e.session_id !== sessionId) return;
    episodes.push(e);
    draw();
    onChange();
  }));

  const card = h("section", { class: "card", id: "episodes" },
    h("div", { class: "card-head" }, h("h2", {}, "Episodes"),
      h("div", { class: "row compact" }, roundFilter, labelFilter)),
    message,
    h("div", { class: "scroll" }, h("table", { class: "table", id: "episodes-table" },
      h("thead", {}, h("tr", {}, ...["Episode", "Round", "Steps", "Human", "Interv.", "Outcome",
                                     "Subtasks", "Keep", "Notes", "Labelled by"]
        .map((t) => h("th", {}, t)))), body)),
    notes,
    h("p", { class: "shortcuts op" },
      ...SHORTCUTS.map(([k, what]) => h("span", {}, h("kbd", {}, k), ` ${what}`))));
  return { card, load, refreshRounds: (list) => {
    const value = roundFilter.value;
    roundFilter.replaceChildren(h("option", { value: "" }, "all rounds"),
      ...list.map((r) => h("option", { value: r.id }, `round ${r.index} (${r.kind})`)));
    roundFilter.value = value;
    draw();
  } };
}
