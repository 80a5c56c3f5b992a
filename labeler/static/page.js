// The labeling page: join with a name (and the token when the labeler asks for one), then label
// pairs of looping clips with the buttons or the keys  <-  ->  =  s;  r replays both clips from the
// start, and the speed buttons slow them down.
"use strict";

const $ = (id) => document.getElementById(id);
const store = window.sessionStorage;
const nowMs = () => performance.timeOrigin + performance.now();  // wall clock, sub-ms

const SPEEDS = [0.25, 0.5, 1];
// where both clips are: seconds of clip time since the start (they play in step), at what speed
const playback = { speed: SPEEDS.includes(Number(store.getItem("pbrl.speed")))
  ? Number(store.getItem("pbrl.speed")) : 1, position_s: 0, last_ms: null };

// Read by tests and the benchmark: the query on screen and when each one became ready.
window.pbrl = { labelerId: null, current: null, timings: [], lastAnswerMs: null, playback };

let key = store.getItem("pbrl.key");
let busy = false;
let transientStatus = false;  // a waiting or retrying note, cleared when clips arrive

function note(text) { $("status").textContent = text; transientStatus = true; }
let animation = null;

class HttpError extends Error {
  constructor(status, text) { super(text); this.status = status; }
}

async function api(path, body) {
  const headers = {};
  const token = store.getItem("pbrl.token");
  if (token) headers["X-Pbrl-Token"] = token;
  const init = { headers, cache: "no-store" };
  if (body !== undefined) {
    init.method = "POST";
    headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  let response = await fetch(path, init);
  for (let busyTries = 0; response.status === 503 && busyTries < 10; busyTries++) {
    await new Promise((done) => setTimeout(done, 1000));  // the labeler is at its limit of connections
    response = await fetch(path, init);
  }
  if (response.status === 401 || response.status === 403) {
    store.removeItem("pbrl.token");
    showJoin("This labeler needs its token.", true);
  }
  if (!response.ok) {
    let text = response.statusText;
    try { text = (await response.json()).error || text; } catch (e) { /* not JSON */ }
    throw new HttpError(response.status, text);
  }
  return path.startsWith("/api/clip") ? response.blob() : response.json();
}

function showJoin(message, needToken) {
  $("work").hidden = true;
  $("join").hidden = false;
  if (needToken) $("token-row").hidden = false;
  $("join-error").textContent = message || "";
}

function setProgress(p) {
  if (!p) return;
  let service = "run: no labels acknowledged yet";
  if (p.labels_total !== null) {
    const budget = p.budget_total
      ? ` / ${p.budget_total} labels (${Math.floor((100 * p.labels_total) / p.budget_total)}%)` : " labels";
    service = `run: ${p.labels_total}${budget}, ${p.queue_length} queries waiting`;
  }
  $("progress").textContent = `you: ${p.given} labels · ${service}`;
  const bar = $("budget-bar");
  bar.hidden = !p.budget_total;
  if (p.budget_total) {
    bar.max = p.budget_total;
    bar.value = Math.min(p.labels_total, p.budget_total);
  }
}

function setInstructions(text) {
  $("instructions").textContent = text ? `Task: ${text}` : "";  // text, never markup
  $("instructions").hidden = !text;
}

function setSpeed(speed) {
  playback.speed = speed;
  store.setItem("pbrl.speed", String(speed));
  for (const b of document.querySelectorAll(".speed")) {
    b.setAttribute("aria-pressed", String(Number(b.dataset.speed) === speed));
  }
}

function replay() { playback.position_s = 0; }

function setButtons(enabled) {
  for (const b of document.querySelectorAll(".buttons button")) b.disabled = !enabled;
}

async function join(name) {
  setInstructions((await api("/api/status")).instructions);
  const r = await api("/api/join", { name, key });
  key = r.key;
  store.setItem("pbrl.key", key);
  store.setItem("pbrl.name", r.name);
  window.pbrl.labelerId = r.labeler_id;
  $("join").hidden = true;
  $("work").hidden = false;
  nextQuery();
}

async function nextQuery() {
  setButtons(false);
  while (true) {
    let r;
    try {
      r = await api(`/api/next?key=${encodeURIComponent(key)}&wait=10`);
    } catch (e) {
      if (e.status === 404) { showJoin(e.message); return; }
      if (e.status === 401 || e.status === 403) return;
      note(`Cannot reach the labeler (${e.message}); retrying…`);
      await new Promise((done) => setTimeout(done, 2000));
      continue;
    }
    setProgress(r.progress);
    if (r.render_error) { $("status").textContent = r.render_error; transientStatus = false; }
    if (r.query) { await show(r.query); return; }
    if (!r.render_error) note("Waiting for the next query…");
  }
}

async function show(q) {
  const clip = (side) => api(`/api/clip?key=${encodeURIComponent(key)}` +
    `&query=${encodeURIComponent(q.query_id)}&side=${side}`).then((b) => createImageBitmap(b));
  const [left, right] = await Promise.all([clip("left"), clip("right")]);
  const readyMs = nowMs();
  window.pbrl.timings.push({ query_id: q.query_id, arrived_ms: q.arrived_ms,
    ready_ms: readyMs, after_answer_ms: window.pbrl.lastAnswerMs === null ? null
      : readyMs - window.pbrl.lastAnswerMs });
  window.pbrl.current = q;
  play([[$("clip-left"), left, q.left], [$("clip-right"), right, q.right]], q.width, q.height);
  if (transientStatus) { $("status").textContent = ""; transientStatus = false; }  // keep an answer's result
  setButtons(true);
}

function play(clips, width, height) {
  if (animation !== null) cancelAnimationFrame(animation);
  playback.position_s = 0;
  playback.last_ms = null;
  for (const [canvas] of clips) { canvas.width = width; canvas.height = height; delete canvas.dataset.frame; }
  const draw = (now) => {
    if (playback.last_ms !== null) playback.position_s += ((now - playback.last_ms) / 1000) * playback.speed;
    playback.last_ms = now;
    for (const [canvas, bitmap, meta] of clips) {
      const frame = Math.floor(playback.position_s * meta.fps) % meta.frames;
      if (canvas.dataset.frame !== String(frame)) {
        canvas.getContext("2d").drawImage(bitmap, 0, frame * height, width, height, 0, 0, width, height);
        canvas.dataset.frame = String(frame);
      }
    }
    animation = requestAnimationFrame(draw);
  };
  animation = requestAnimationFrame(draw);
}

async function answer(choice) {
  const q = window.pbrl.current;
  if (busy || !q) return;
  busy = true;
  setButtons(false);
  window.pbrl.current = null;
  try {
    const r = await api("/api/label", { key, query_id: q.query_id, choice });
    window.pbrl.lastAnswerMs = nowMs();
    setProgress(r.progress);
    transientStatus = false;
    $("status").textContent = r.accepted === true ? (choice === "skip" ? "Skipped." : "Saved.")
      : r.accepted === false ? `Not counted: ${r.reason}.` : `Not confirmed: ${r.reason}.`;
  } catch (e) {
    $("status").textContent = `Not sent: ${e.message}.`;
  } finally {
    busy = false;
  }
  nextQuery();
}

const KEYS = { ArrowLeft: "left", ArrowRight: "right", "=": "equal", s: "skip", S: "skip" };

document.addEventListener("keydown", (event) => {
  if ($("work").hidden || event.target.tagName === "INPUT" || event.repeat) return;
  if (event.key === "r" || event.key === "R") { event.preventDefault(); replay(); return; }
  const choice = KEYS[event.key];
  if (choice) { event.preventDefault(); answer(choice); }
});

for (const button of document.querySelectorAll(".buttons button")) {
  button.addEventListener("click", () => answer(button.dataset.choice));
}
$("btn-replay").addEventListener("click", replay);
for (const button of document.querySelectorAll(".speed")) {
  button.addEventListener("click", () => setSpeed(Number(button.dataset.speed)));
}
setSpeed(playback.speed);

$("join").addEventListener("submit", async (event) => {
  event.preventDefault();
  const token = $("token").value.trim();
  if (token) store.setItem("pbrl.token", token);
  try {
    await join($("name").value.trim());
  } catch (e) {
    if (e.status !== 401 && e.status !== 403) $("join-error").textContent = e.message;
    else $("join-error").textContent = e.status === 403 ? "Wrong token." : "This labeler needs its token.";
  }
});

(async () => {
  $("name").value = store.getItem("pbrl.name") || "";
  try {
    await api("/api/status");
  } catch (e) {
    return;  // api() has shown the token field, or the error
  }
  if (key && $("name").value) join($("name").value).catch(() => showJoin());
})();
