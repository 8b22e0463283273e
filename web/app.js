// @ts-check
// The landing page: readiness and queue state, read from the same endpoints operators use.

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
  const text = await (await fetch("/metrics")).text();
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

refresh();
refreshTrips();
setInterval(refresh, 5000);
setInterval(refreshTrips, 5000);
