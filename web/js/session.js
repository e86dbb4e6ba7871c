// One teaching session: rounds, the live robot, the 3D view, statistics and episodes.

import { api, on } from "./api.js";
import { fmtTime, h, shortId, showError } from "./dom.js";
import { episodesTable } from "./episodes.js";
import { robotPanel, sendCommand, viserSlot } from "./robot.js";
import { drawStatistics } from "./stats.js";

const ROUND_KINDS = [["warmup", "Start warm-up demonstrations"], ["dagger", "Start DAgger round"],
                     ["evaluation", "Start evaluation"]];

export async function sessionPage(view, { params: [sessionId], onLeave }) {
  const [session, allPolicies] = await Promise.all([api(`/sessions/${sessionId}`),
                                                    api("/policies")]);
  let policies = allPolicies;
  let rounds = await api(`/sessions/${sessionId}/rounds`);
  let kept = {};  // round id -> its episodes stored and not discarded (statistics)
  const statsCard = h("section", { class: "card", id: "statistics" });
  const roundsBox = h("div", { class: "timeline", id: "rounds" });
  const roundMessage = h("div");
  // A number: the round runs that many episodes one after another on the robot and
  // closes (a warm-up of K demonstrations, paper Algorithm 1); empty: each episode is
  // started by hand.
  const roundEpisodes = h("input", { id: "round-episodes", type: "number", min: 1, max: 10000,
                                     value: 10, placeholder: "by hand", class: "narrow" });
  // The policy for a DAgger round or an evaluation: the session's newest by default, so
  // the policy its last round trained is the next round's without a click. A DAgger round
  // without one would be demonstrations judged as a policy's, so it cannot start.
  const policySelect = h("select", { id: "round-policy", onchange: () => drawRounds() });
  const drawPolicies = (pick) => {
    const chosen = pick ?? policySelect.value;
    const newest = policies.slice().reverse();
    const own = newest.filter((p) => p.session_id === sessionId);
    const other = newest.filter((p) => p.session_id !== sessionId);
    const option = (p) => h("option", { value: p.id }, `${p.name} · ${shortId(p.id)}`);
    policySelect.replaceChildren(
      h("option", { value: "" }, own.length || other.length ? "choose a policy"
                                                            : "none yet: train on the warm-up"),
      ...own.map(option),
      other.length ? h("optgroup", { label: "from other sessions" }, ...other.map(option)) : null);
    const known = newest.some((p) => p.id === chosen);
    policySelect.value = known ? chosen : own[0]?.id ?? "";
  };
  const stopButton = h("button", { class: "op", id: "stop-round", onclick: async () => {
    const open = rounds.find((r) => r.status === "open");
    try {
      await api(`/rounds/${open.id}/close`, { method: "POST" });
      await reloadRounds();
    } catch (err) {
      showError(roundMessage, err);
    }
  } }, "Stop round");

  const refreshStats = () => drawStatistics(statsCard, sessionId)
    .then((stats) => {
      kept = Object.fromEntries(stats.rounds.map((r) => [r.round_id, r.stats.episodes]));
      drawRounds();
    })
    .catch((err) => showError(statsCard, err));
  const table = episodesTable(sessionId, () => rounds, onLeave, refreshStats);

  // On a real robot the round waits after each episode for the person to reset the scene.
  const resetBox = h("div", { class: "reset-request", id: "reset-request", role: "status",
                              hidden: true });
  const drawReset = (open) => {
    resetBox.hidden = !open?.awaiting_reset;
    if (resetBox.hidden) return;
    resetBox.replaceChildren(
      h("strong", {}, "Reset the scene"),
      h("span", {}, ` for episode ${(kept[open.id] ?? 0) + 1} of ${open.target_episodes}, `
                    + "then "),
      h("button", { class: "op primary", id: "next-episode", onclick: async () => {
        try {
          await api(`/rounds/${open.id}/next`, { method: "POST" });
          await reloadRounds();
        } catch (err) {
          showError(roundMessage, err);
        }
      } }, "Next episode"));
  };
  const drawRounds = () => {
    const open = rounds.find((r) => r.status === "open");
    drawReset(open);
    stopButton.disabled = !open;
    stopButton.textContent = open ? `Stop round ${open.index}` : "Stop round";
    for (const b of view.querySelectorAll("button.start-round")) {
      b.disabled = Boolean(open) || (b.dataset.kind !== "warmup" && !policySelect.value);
      b.title = b.disabled && !open ? "choose the policy that drives it" : "";
    }
    roundsBox.replaceChildren(...rounds.map((r) => h("div", {
      class: `round kind-${r.kind} ${r.status}`, dataset: { id: r.id },
    },
      h("strong", {}, `Round ${r.index}`), h("span", {}, r.kind),
      h("span", { class: "muted" }, r.status === "open" ? "running since" : "ran"),
      h("span", { class: "muted" }, fmtTime(r.started_at)),
      r.policy_id ? h("span", { class: "muted" }, `policy ${shortId(r.policy_id)}`) : null,
      r.target_episodes ? h("span", { class: "muted round-progress" },
                            `${kept[r.id] ?? 0} of ${r.target_episodes} episodes`)
                        : h("span", { class: "muted" }, `${kept[r.id] ?? 0} episodes`),
      r.training_job_id ? h("a", { href: "#/training", class: "muted" },
                            `trained by job ${shortId(r.training_job_id)}`) : null)));
    if (!rounds.length) roundsBox.append(h("p", { class: "muted" }, "No rounds yet."));
    table.refreshRounds(rounds);
  };
  const reloadRounds = async () => {
    rounds = await api(`/sessions/${sessionId}/rounds`);
    drawRounds();
    refreshStats();
  };

  const startButtons = ROUND_KINDS.map(([kind, text]) => h("button", {
    class: "op start-round", id: `start-${kind}`, dataset: { kind }, onclick: async () => {
      try {
        const policyId = kind === "warmup" ? null : policySelect.value || null;
        const body = { kind, policy_id: policyId };
        if (roundEpisodes.value) {
          const current = robot.robot();
          if (!current) throw new Error("no robot has registered to run the episodes");
          Object.assign(body, { episodes: Number(roundEpisodes.value), robot_id: current.id });
        }
        await api(`/sessions/${sessionId}/rounds`, { method: "POST", body });
        // The round's policy drives the robot from its next episode on.
        const current = robot.robot();
        if (policyId && current) await sendCommand(current, "load_policy", { policy_id: policyId });
        await reloadRounds();
        showError(roundMessage, null);
      } catch (err) {
        showError(roundMessage, err);
      }
    },
  }, text));

  const robot = await robotPanel(onLeave);
  // Episodes run on the robot; each belongs to the open round (or to none: free practice).
  const episodeButton = (id, text, kind, payload) => h("button", {
    class: "op", id, onclick: async () => {
      const current = robot.robot();
      if (!current) return showError(roundMessage, new Error("no robot has registered"));
      try {
        await sendCommand(current, kind, payload());
        showError(roundMessage, null);
      } catch (err) {
        showError(roundMessage, err);
      }
    },
  }, text);
  const episodeButtons = h("div", { class: "buttons op" },
    episodeButton("start-episode", "Start episode", "start_episode", () => {
      const open = rounds.find((r) => r.status === "open");
      return { session_id: sessionId, round_id: open?.id ?? null,
               policy_id: open?.policy_id ?? null };
    }),
    episodeButton("save-episode", "Save episode", "stop_episode", () => ({})));
  view.append(
    h("div", { class: "page-head" },
      h("h1", {}, session.name),
      h("span", { class: "muted" }, `task ${session.task} · created by ${session.created_by} `
        + fmtTime(session.created_at))),
    h("div", { class: "grid" },
      h("div", { class: "column" },
        robot.card,
        h("section", { class: "card" }, h("h2", {}, "Rounds"), roundsBox,
          resetBox,
          h("div", { class: "buttons op" }, ...startButtons, stopButton),
          episodeButtons,
          h("label", { class: "op" }, "Policy for DAgger / evaluation ", policySelect),
          h("label", { class: "op" }, "Episodes in the round ", roundEpisodes),
          roundMessage)),
      viserSlot(robot.robot, onLeave)),
    h("h2", { class: "section" }, "Statistics"), statsCard, table.card);

  onLeave(on("round", (r) => { if (r.session_id === sessionId) reloadRounds(); }));
  onLeave(on("statistics", (s) => { if (s.session_id === sessionId) refreshStats(); }));
  // A worker registers the policy when its job succeeds: the session's new policy is
  // chosen for its next round.
  onLeave(on("job", (j) => {
    if (j.status !== "succeeded" || j.session_id !== sessionId) return;
    api("/policies").then((list) => {
      const before = new Set(policies.map((p) => p.id));
      policies = list;
      const fresh = list.filter((p) => !before.has(p.id) && p.session_id === sessionId);
      drawPolicies(fresh.at(-1)?.id);
      drawRounds();
    }, (err) => showError(roundMessage, err));
  }));
  drawPolicies();
  drawRounds();
  await Promise.all([table.load(), refreshStats()]);
}
