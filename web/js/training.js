// The training queue (live over SSE) and the policies with lineage, data and metrics.

import { api, on } from "./api.js";
import { fmtTime, h, pct, shortId, showError } from "./dom.js";
import { lineChart } from "./plot.js";
import { chooseRobot, rememberRobot, sendCommand } from "./robot.js";

const FINISHED = ["succeeded", "failed", "cancelled"];

// The rate and the time left, from the newest points of the curve the worker reports
// (step, total, loss, val_loss, elapsed_s): over the last minute of training, so a
// slow start (data loading, compilation) does not linger in the estimate.
export function pace(curve) {
  if (curve.length < 2) return null;
  const last = curve[curve.length - 1];
  const window = curve.filter((p) => p.elapsed_s >= last.elapsed_s - 60);
  const first = window.length >= 2 ? window[0] : curve[curve.length - 2];
  const seconds = last.elapsed_s - first.elapsed_s;
  if (seconds <= 0 || last.step <= first.step) return null;
  const rate = (last.step - first.step) / seconds;
  return { step: last.step, total: last.total, rate, eta: (last.total - last.step) / rate };
}

function fmtDuration(seconds) {
  if (seconds < 90) return `${Math.round(seconds)} s`;
  if (seconds < 5400) return `${Math.round(seconds / 60)} min`;
  return `${(seconds / 3600).toFixed(1)} h`;
}

export function paceText(job) {
  const p = pace(job.curve ?? []);
  if (!p) return "";
  const left = FINISHED.includes(job.status) ? "" : ` · ${fmtDuration(p.eta)} left`;
  return `step ${p.step}/${p.total} · ${p.rate.toFixed(p.rate < 10 ? 2 : 0)} steps/s${left}`;
}

export async function trainingPage(view, { onLeave }) {
  const [sessions, initialPolicies, presets] = await Promise.all([
    api("/sessions"), api("/policies"), api("/training/presets")]);
  let policies = initialPolicies;
  let jobs = await api("/jobs");
  let openJob = null;
  const message = h("div");
  const jobBody = h("tbody");
  const detail = h("section", { class: "card", id: "job-detail" });
  const policyBody = h("tbody");
  const policyDetail = h("section", { class: "card", id: "policy-detail" });
  const { robots, robot } = await chooseRobot();
  let deployTo = robot;

  const act = (fn) => async () => {
    try {
      await fn();
      showError(message, null);
    } catch (err) {
      showError(message, err);
    }
  };
  const enqueue = (body) => api("/jobs", { method: "POST", body });
  // The queue retries failures by itself; "retry" here runs a finished job again as a new one.
  const retry = (j) => enqueue({ kind: j.kind, session_id: j.session_id,
                                 base_policy_id: j.base_policy_id, params: j.params,
                                 priority: j.priority, max_attempts: j.max_attempts });

  const drawDetail = () => {
    const j = jobs.find((x) => x.id === openJob);
    if (!j) {
      detail.replaceChildren(h("p", { class: "muted" }, "Select a job to see its loss and log."));
      return;
    }
    const curve = j.curve ?? [];
    const val = curve.filter((p) => p.val_loss !== null);
    detail.replaceChildren(...[h("h2", {}, `Job ${shortId(j.id)} · ${j.kind} · ${j.status}`),
      h("p", { class: "muted", id: "job-pace" }, paceText(j) || "no training step reported yet"),
      lineChart("Training loss",
        [{ name: "loss", xs: curve.map((p) => p.step), ys: curve.map((p) => p.loss) },
         ...(val.length ? [{ name: "validation loss", xs: val.map((p) => p.step),
                             ys: val.map((p) => p.val_loss) }] : [])],
        { width: 1200, height: 220, xLabel: "step" }),
      j.error ? h("p", { class: "error" }, j.error) : null,
      j.result ? h("pre", { class: "log" }, JSON.stringify(j.result, null, 2)) : null,
      h("pre", { class: "log", id: "job-log" }, j.log_tail || "no log yet")].filter(Boolean));
  };
  const drawJobs = () => {
    jobBody.replaceChildren(...jobs.map((j) => h("tr", {
      class: j.id === openJob ? "selected" : "", dataset: { id: j.id },
      onclick: () => { openJob = j.id; drawJobs(); drawDetail(); },
    },
      h("td", {}, shortId(j.id)), h("td", {}, j.kind),
      h("td", {}, h("span", { class: `badge job-${j.status}` },
        j.cancel_requested && !FINISHED.includes(j.status) ? "cancelling" : j.status)),
      h("td", {}, h("progress", { max: 1, value: j.progress }), ` ${pct(j.progress)}`,
        h("div", { class: "muted pace" }, paceText(j))),
      h("td", { class: "num" }, `${j.attempts}/${j.max_attempts}`),
      h("td", {}, j.worker ?? "—"), h("td", {}, shortId(j.base_policy_id)),
      h("td", {}, fmtTime(j.created_at)),
      h("td", {},
        FINISHED.includes(j.status) ? null : h("button", { class: "op cancel",
          disabled: j.cancel_requested, onclick: act(async () => {
            upsert(await api(`/jobs/${j.id}/cancel`, { method: "POST" }));
          }) }, "Cancel"),
        ["failed", "cancelled"].includes(j.status) ? h("button", { class: "op retry",
          onclick: act(async () => upsert(await retry(j))) }, "Retry") : null))));
    if (!jobs.length) {
      jobBody.append(h("tr", {}, h("td", { colspan: 9, class: "muted" }, "The queue is empty.")));
    }
  };
  const upsert = (job) => {
    const i = jobs.findIndex((x) => x.id === job.id);
    if (i < 0) jobs.unshift(job);
    else jobs[i] = job;
    drawJobs();
    if (job.id === openJob) drawDetail();
  };

  const policyOptions = () => policies.map((p) => h("option", { value: p.id },
    `${p.name} · ${shortId(p.id)}`));
  const kind = h("select", { id: "job-kind", name: "kind" },
    h("option", { value: "finetune" }, "fine-tune (Continual DAgger)"),
    h("option", { value: "from_scratch" }, "from scratch (Batched DAgger)"),
    h("option", { value: "evaluate" }, "evaluate"));
  const session = h("select", { id: "job-session" }, h("option", { value: "" }, "—"),
    ...sessions.map((s) => h("option", { value: s.id }, s.name)));
  const base = h("select", { id: "job-base" }, h("option", { value: "" }, "none"),
    ...policyOptions());
  const params = h("input", { id: "job-params", value: "{}", size: 24,
                              title: "training parameters as JSON, e.g. {\"epochs\": 50}" });
  // The lab's named settings fill the parameters (a fine-tune's shorter step count
  // included): nobody needs to know their JSON; it stays editable for what they lack.
  const preset = h("select", { id: "job-preset" },
    h("option", { value: "" }, "— (parameters as typed)"),
    ...presets.map((p) => h("option", { value: p.name, title: p.description }, p.name)));
  const fill = () => {
    const chosen = presets.find((p) => p.name === preset.value);
    if (!chosen) return;
    const filled = { ...chosen.params };
    if (kind.value === "finetune" && chosen.finetune_steps) filled.steps = chosen.finetune_steps;
    params.value = JSON.stringify(filled);
  };
  preset.addEventListener("change", fill);
  kind.addEventListener("change", fill);
  const form = h("form", { class: "card op", id: "enqueue" },
    h("h2", {}, "Enqueue a job"),
    h("div", { class: "row" }, h("label", {}, "Kind", kind), h("label", {}, "Session", session),
      h("label", {}, "Base policy", base), h("label", {}, "Preset", preset),
      h("label", {}, "Parameters", params),
      h("button", { type: "submit", class: "primary" }, "Enqueue")));
  form.addEventListener("submit", (e) => {
    e.preventDefault();
    act(async () => {
      let parsed;
      try {
        parsed = JSON.parse(params.value || "{}");
      } catch {
        throw new Error("Parameters must be JSON, e.g. {\"epochs\": 50}");
      }
      upsert(await enqueue({ kind: kind.value, session_id: session.value || null,
                             base_policy_id: base.value || null, params: parsed }));
    })();
  });

  const lineage = (p) => {
    const chain = [];
    for (let cur = p; cur; cur = policies.find((x) => x.id === cur.parent_id)) {
      chain.unshift(cur);
      if (chain.length > policies.length) break; // a malformed cycle must not hang the page
    }
    return chain;
  };
  const drawPolicy = async (p) => {
    const evaluations = await api(`/policies/${p.id}/evaluations`);
    const sessionName = sessions.find((s) => s.id === p.session_id)?.name ?? "—";
    policyDetail.replaceChildren(h("h2", {}, `Policy ${p.name}`),
      h("p", { class: "lineage" }, ...lineage(p).flatMap((x, i) => [i ? " → " : "",
        h("span", { class: x.id === p.id ? "current" : "" }, x.name)])),
      h("dl", { class: "facts wide" },
        h("dt", {}, "Session"), h("dd", {}, sessionName),
        h("dt", {}, "Training data"), h("dd", {}, `${p.episode_ids.length} episodes`),
        h("dt", {}, "Trained by job"), h("dd", {}, shortId(p.job_id)),
        h("dt", {}, "Checkpoint"), h("dd", { class: "mono" }, p.checkpoint_sha256.slice(0, 16)),
        ...Object.entries(p.metrics).flatMap(([k, v]) => [h("dt", {}, k),
          h("dd", {}, typeof v === "number" ? String(+v.toPrecision(4)) : JSON.stringify(v))])),
      h("h3", {}, "Evaluations"),
      evaluations.length ? h("table", { class: "table" },
        h("thead", {}, h("tr", {}, h("th", {}, "Split"), h("th", {}, "Success"),
                         h("th", {}, "Subtasks"), h("th", {}, "When"))),
        h("tbody", {}, ...evaluations.map((e) => h("tr", {}, h("td", {}, e.split),
          h("td", {}, `${e.successes}/${e.episodes} (${pct(e.episodes ? e.successes / e.episodes
            : null)})`),
          h("td", {}, Object.entries(e.subtask_successes).map(([k, v]) => `${k} ${v}`)
            .join(", ")),
          h("td", {}, fmtTime(e.created_at))))))
        : h("p", { class: "muted" }, "Not evaluated yet."));
  };
  const robotSelect = robots.length ? h("select", { id: "deploy-robot", onchange: (e) => {
    deployTo = robots.find((r) => r.id === e.target.value);
    rememberRobot(deployTo.id);
  } }, ...robots.map((r) => h("option", { value: r.id, selected: r.id === robot?.id }, r.name)))
    : h("span", { class: "muted" }, "no robot registered");
  const drawPolicies = () => {
    policyBody.replaceChildren(...policies.slice().reverse().map((p) => h("tr", {
      dataset: { id: p.id }, onclick: () => drawPolicy(p).catch((err) => showError(message, err)),
    },
      h("td", {}, p.name), h("td", {}, p.parent_id
        ? policies.find((x) => x.id === p.parent_id)?.name ?? shortId(p.parent_id) : "—"),
      h("td", { class: "num" }, p.episode_ids.length),
      h("td", {}, Object.entries(p.metrics).slice(0, 3)
        .map(([k, v]) => `${k} ${typeof v === "number" ? +v.toPrecision(3) : v}`).join(", ")),
      h("td", {}, fmtTime(p.created_at)),
      h("td", {}, h("button", { class: "op deploy", disabled: !deployTo,
        onclick: (e) => {
          e.stopPropagation();
          act(() => sendCommand(deployTo, "load_policy", { policy_id: p.id }))();
        } }, "Deploy")))));
    if (!policies.length) {
      policyBody.append(h("tr", {}, h("td", { colspan: 6, class: "muted" }, "No policies yet.")));
    }
  };

  view.append(h("h1", {}, "Training queue"), message, form,
    h("section", { class: "card" }, h("div", { class: "scroll" },
      h("table", { class: "table", id: "jobs" },
        h("thead", {}, h("tr", {}, ...["Job", "Kind", "Status", "Progress", "Attempts",
                                       "Worker", "Base", "Created", ""]
          .map((t) => h("th", {}, t)))), jobBody))),
    detail,
    h("h1", {}, "Policies"),
    h("div", { class: "grid" },
      h("section", { class: "card" },
        h("div", { class: "card-head" }, h("h2", {}, "All policies"),
          h("label", { class: "op" }, "Deploy to ", robotSelect)),
        h("table", { class: "table", id: "policies" },
          h("thead", {}, h("tr", {}, ...["Name", "Parent", "Episodes", "Metrics", "Created", ""]
            .map((t) => h("th", {}, t)))), policyBody)),
      policyDetail));
  onLeave(on("job", upsert));
  // Policies are registered by workers when a job succeeds; no event says so directly.
  onLeave(on("job", (j) => {
    if (j.status === "succeeded") {
      api("/policies").then((list) => { policies = list; drawPolicies(); },
                            (err) => showError(message, err));
    }
  }));
  drawJobs();
  drawDetail();
  drawPolicies();
  policyDetail.append(h("p", { class: "muted" }, "Select a policy for its lineage and metrics."));
}
