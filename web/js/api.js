// The REST client: the token lives in sessionStorage, so it is gone when the tab closes.

const BASE = "/api/v1";
const TOKEN_KEY = "robocopilot.token";

export const auth = {
  get token() { return sessionStorage.getItem(TOKEN_KEY); },
  set token(value) {
    if (value) sessionStorage.setItem(TOKEN_KEY, value);
    else sessionStorage.removeItem(TOKEN_KEY);
  },
  whoami: null,
  // Viewers see everything; only operators (and admins) act.
  get canAct() { return ["operator", "admin"].includes(this.whoami?.role); },
};

export class ApiError extends Error {
  constructor(status, detail) {
    super(typeof detail === "string" ? detail : JSON.stringify(detail));
    this.status = status;
  }
}

export async function api(path, { method = "GET", body, token = auth.token } = {}) {
  const headers = { Accept: "application/json" };
  if (token) headers.Authorization = `Bearer ${token}`;
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const response = await fetch(BASE + path, {
    method, headers, body: body === undefined ? undefined : JSON.stringify(body),
  });
  if (response.status === 204) return null;
  const data = await response.json().catch(() => null);
  if (!response.ok) throw new ApiError(response.status, data?.detail ?? response.statusText);
  return data;
}

// A binary resource (a camera frame) as a Blob: an <img src> cannot carry the token.
export async function apiBlob(path, { token = auth.token } = {}) {
  const headers = token ? { Authorization: `Bearer ${token}` } : {};
  const response = await fetch(BASE + path, { headers, cache: "no-store" });
  if (!response.ok) {
    const data = await response.json().catch(() => null);
    throw new ApiError(response.status, data?.detail ?? response.statusText);
  }
  return response.blob();
}

// One EventSource for the whole console; views subscribe per event kind and unsubscribe
// when they are left, so a long-open tab never piles up handlers.
const listeners = new Map();
let source = null;

export function connectEvents(onState) {
  source?.close();
  source = new EventSource(`${BASE}/events?token=${encodeURIComponent(auth.token)}`);
  source.onopen = () => onState("live");
  source.onerror = () => onState(source.readyState === EventSource.CLOSED ? "offline"
                                                                          : "reconnecting");
  for (const kind of ["robot", "job", "episode", "round", "session", "statistics",
                      "command", "frame", "lagged"]) {
    source.addEventListener(kind, (e) => {
      const data = JSON.parse(e.data);
      for (const fn of listeners.get(kind) ?? []) fn(data);
    });
  }
}

export function disconnectEvents() {
  source?.close();
  source = null;
}

export function on(kind, fn) {
  if (!listeners.has(kind)) listeners.set(kind, new Set());
  listeners.get(kind).add(fn);
  return () => listeners.get(kind).delete(fn);
}
