// @ts-check
// The landing page: logging in with an API token (a session cookie, so that tile images
// load too), readiness and queue state from the endpoints operators use, and the trips.

/**
 * The value of cookie `name` in a `document.cookie` string, or "".
 * @param {string} cookies
 * @param {string} name
 * @returns {string}
 */
export function cookieValue(cookies, name) {
  for (const part of cookies.split(";")) {
    const [k, ...v] = part.trim().split("=");
    if (k === name) return v.join("=");
  }
  return "";
}

/** Headers of a state-changing request of this session: its CSRF token. */
function csrfHeaders() {
  return { "X-CSRF-Token": cookieValue(document.cookie, "sw_csrf") };
}

/**
 * Shows who the page acts as, or the login form.
 * @param {{label: string, role: string} | null} who
 */
function showSession(who) {
  const form = /** @type {HTMLFormElement} */ (document.getElementById("login"));
  const whoami = /** @type {HTMLElement} */ (document.getElementById("whoami"));
  form.hidden = who !== null;
  whoami.hidden = who === null;
  const out = /** @type {HTMLOutputElement} */ (document.getElementById("who"));
  out.textContent = who ? `${who.label} (${who.role})` : "";
}

/** @returns {Promise<{label: string, role: string} | null>} */
async function currentSession() {
  const r = await fetch("/api/v1/session");
  return r.ok ? r.json() : null;
}

async function logIn(/** @type {SubmitEvent} */ ev) {
  ev.preventDefault();
  const input = /** @type {HTMLInputElement} */ (document.getElementById("token"));
  const error = /** @type {HTMLOutputElement} */ (document.getElementById("login-error"));
  const r = await fetch("/api/v1/session", {
    method: "POST",
    headers: { "Content-Type": "application/json" },
    body: JSON.stringify({ token: input.value }),
  });
  input.value = "";
  if (!r.ok) {
    error.textContent = (await r.json()).detail ?? `${r.status}`;
    return;
  }
  error.textContent = "";
  showSession(await r.json());
  refresh();
  refreshTrips();
}

async function logOut() {
  await fetch("/api/v1/session", { method: "DELETE", headers: csrfHeaders() });
  showSession(null);
  const trips = /** @type {HTMLTableSectionElement} */ (document.querySelector("#trips tbody"));
  trips.replaceChildren();
}

/**
 * Parses `squatwatch_jobs{state="…"} N` samples from Prometheus text.
 * @param {string} text
 * @returns {Array<[string, number]>}
 */
export function jobCounts(text) {
  /** @type {Array<[string, number]>} */
  const out = [];
  for (const line of text.split("\n")) {
    const m = /^squatwatch_jobs\{state="([a-z]+)"\} (\d+)$/.exec(line);
    if (m) out.push([m[1], Number(m[2])]);
  }
  return out;
}

async function refresh() {
  const ready = /** @type {HTMLOutputElement} */ (document.getElementById("ready"));
  try {
    const r = await fetch("/readyz");
    ready.textContent = r.ok ? "ready" : `not ready: ${(await r.json()).detail}`;
    ready.className = r.ok ? "ok" : "bad";
  } catch (e) {
    ready.textContent = `unreachable (${e})`;
    ready.className = "bad";
  }
  const body = /** @type {HTMLTableSectionElement} */ (document.querySelector("#jobs tbody"));
  const m = await fetch("/metrics");
  if (!m.ok) return;
  const text = await m.text();
  body.replaceChildren(
    ...jobCounts(text).map(([state, n]) => {
      const tr = document.createElement("tr");
      const a = document.createElement("td");
      a.textContent = state;
      const b = document.createElement("td");
      b.textContent = String(n);
      tr.append(a, b);
      return tr;
    }),
  );
}

/**
 * One table row of the trip list.
 * @param {{id: number, recorded_at: string|null, line: string|null, start_km: number|null,
 *          end_km: number|null, orientation: string, duration_s: number, n_defects: number}} t
 * @returns {HTMLTableRowElement}
 */
export function tripRow(t) {
  const tr = document.createElement("tr");
  const cell = (/** @type {string|Node} */ v) => {
    const td = document.createElement("td");
    td.append(v);
    tr.append(td);
  };
  const link = document.createElement("a");
  link.href = `/api/v1/trips/${t.id}`;
  link.textContent = String(t.id);
  cell(link);
  cell(t.recorded_at ?? "");
  const km = (/** @type {number|null} */ v) => (v === null ? "?" : v.toFixed(3));
  cell(`${t.line ?? "?"}, km ${km(t.start_km)}–${km(t.end_km)}`);
  cell(t.orientation);
  cell(`${t.duration_s.toFixed(1)} s`);
  cell(String(t.n_defects));
  const img = document.createElement("img");
  img.src = `/api/v1/trips/${t.id}/channels/0/tiles/0/0.png`;
  img.alt = `spectrogram of trip ${t.id}, channel 0`;
  img.height = 64;
  cell(img);
  return tr;
}

async function refreshTrips() {
  const body = /** @type {HTMLTableSectionElement} */ (document.querySelector("#trips tbody"));
  const r = await fetch("/api/v1/trips");
  if (!r.ok) return;
  const list = await r.json();
  if (body.childElementCount === list.trips.length) return;
  body.replaceChildren(...list.trips.map(tripRow));
}

document.getElementById("login")?.addEventListener("submit", logIn);
document.getElementById("logout")?.addEventListener("click", logOut);
showSession(await currentSession());
refresh();
refreshTrips();
setInterval(refresh, 5000);
setInterval(refreshTrips, 5000);
