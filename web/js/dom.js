// A tiny element builder: the console's views are plain DOM, rebuilt from API data.

export function h(tag, attrs = {}, ...children) {
  const el = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs)) {
    if (value === null || value === undefined || value === false) continue;
    if (key.startsWith("on")) el.addEventListener(key.slice(2), value);
    else if (key === "class") el.className = value;
    else if (key === "dataset") Object.assign(el.dataset, value);
    else el.setAttribute(key, value === true ? "" : value);
  }
  el.append(...children.flat().filter((c) => c !== null && c !== undefined && c !== false));
  return el;
}

export function fmtTime(iso) {
  if (!iso) return "—";
  return new Date(iso).toLocaleString(undefined, { dateStyle: "short", timeStyle: "medium" });
}

export function pct(x, digits = 0) {
  return x === null || x === undefined ? "—" : `${(100 * x).toFixed(digits)} %`;
}

export function shortId(id) {
  return id ? id.slice(0, 8) : "—";
}

// An error box that replaces itself on the next call.
export function showError(where, err) {
  where.querySelector(":scope > .error")?.remove();
  if (err) where.prepend(h("p", { class: "error", role: "alert" }, String(err.message || err)));
}
