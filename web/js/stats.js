// Statistics per round with their intervals, and the stopping rule's recommendation.

import { api } from "./api.js";
import { h, pct } from "./dom.js";
import { rateChart } from "./plot.js";

const KIND = { warmup: "warm-up", dagger: "DAgger", evaluation: "eval" };

// Returns the statistics it drew (the session page counts each round's episodes by them).
export async function drawStatistics(card, sessionId) {
  const stats = await api(`/sessions/${sessionId}/statistics`);
  const rec = stats.recommendation;
  const label = (r) => `R${r.index} ${KIND[r.kind]}`;
  const rate = (r, key) => ({ label: label(r), value: r.stats[key].value,
                              low: r.stats[key].low, high: r.stats[key].high, n: r.stats[key].n });
  const total = stats.session;
  card.replaceChildren(
    h("div", { class: `recommendation ${rec.stop ? "stop" : "go"}`, id: "recommendation",
               role: "status" },
      h("strong", {}, rec.stop ? "Stop teaching" : "Keep teaching"),
      h("span", { id: "recommendation-reason" }, rec.reason),
      rec.criterion ? h("span", { class: "muted" }, ` (criterion: ${rec.criterion})`) : null),
    h("div", { class: "plots" },
      rateChart("Episodes with an intervention", stats.rounds.map((r) => rate(r, "intervened"))),
      rateChart("Human-step fraction", stats.rounds.map((r) => ({
        label: label(r), value: r.stats.human_step_fraction }))),
      rateChart("Success (labelled)", stats.rounds.map((r) => rate(r, "success")))),
    h("p", { class: "muted" },
      `${total.episodes} episodes, ${total.steps} steps, ${total.interventions} interventions; `
      + `human steps ${pct(total.human_step_fraction, 1)}; success ${pct(total.success.value)}`
      + ` of ${total.success.n} labelled. Bars: 95 % intervals. The stopping rule judges `
      + "DAgger rounds only."));
  return stats;
}
