// arm label: the labelling page. Keyboard first; every change is saved at once (PUT, one at a time).
// Labels belong to intervals (tick i, tick i+1]; the server knows the tick times, the page sends only
// the labels and the success flag. Reads carry the token in the URL, saves in the X-Arm-Token header
// with the revision they change (If-Match: the episode's etag); a 409 means the file changed elsewhere
// (another tab or program), and the person chooses in a dialog: take theirs, keep mine, or merge.
// With a model the server lists the episodes in `arm queue`'s order and each suggestion carries the
// intervals' uncertainty order and which ones the model is sure of: an episode opens at its most
// uncertain unlabelled interval, j jumps to the next one, a accepts every sure interval at once.
"use strict";

const TOKEN = new URLSearchParams(location.search).get("token") || "";
const KEY_LABELS = { "+": 1, "=": 1, "0": 0, " ": 0, "-": -1 };
const NAMES = { 1: "progressive", 0: "stagnant", "-1": "regressive" };
const SIGNS = { 1: "+", 0: "0", "-1": "\u2212" };
const COLORS = { 1: "#3fb950", 0: "#8b949e", "-1": "#f85149" };
const JOINT_COLORS = ["#58a6ff", "#d2a8ff", "#56d4dd", "#e3b341", "#ff7b72", "#7ee787", "#f0f6fc"];
const CAMERA_TITLES = { high: "high", left_wrist: "left wrist", right_wrist: "right wrist" };
const PAD = 14; // px left and right of the timeline and the joint plot (they share their x axis)
const SVG_NS = "http://www.w3.org/2000/svg";

let summaries = [];          // one per episode, from /api/episodes
let ep = null;               // the episode shown (from /api/episodes/i)
const opened = new Map();    // episode index -> its state here, the newest (saves may still be in flight)
let cursor = 0;              // interval index
let anchor = null;           // range selection anchor (interval index) or null
const undoStacks = new Map(); // episode index -> [{labels, success, cursor}]
const dirty = new Map();     // episode index -> body not yet saved
let saving = false;
let conflict = null;         // {index, theirs: {labels, success, etag}} while the conflict dialog is open
const tally = { count: 0, first: null }; // labels given since the page opened

function withToken(path) {
  return path + (path.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(TOKEN);
}

async function getJson(path) {
  const r = await fetch(withToken(path));
  if (!r.ok) throw new Error(`${path}: ${r.status} ${await r.text()}`);
  return r.json();
}

function $(id) { return document.getElementById(id); }

function el(tag, attrs = {}, text = null) {
  const node = tag.startsWith("svg:") ? document.createElementNS(SVG_NS, tag.slice(4)) : document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
  if (text !== null) node.textContent = text;
  return node;
}

function frameUrl(tick, camera, index = ep.index) {
  return withToken(`/api/episodes/${index}/frames/${tick}/${camera}.png?v=${ep.key}`);
}

// ---- state changes -------------------------------------------------------------------------------

function range() {
  return anchor === null ? [cursor, cursor] : [Math.min(anchor, cursor), Math.max(anchor, cursor)];
}

function targets() {
  const [a, b] = range();
  const out = [];
  for (let i = a; i <= b; i++) if (ep.labelable[i]) out.push(i);
  return out;
}

function snapshot() {
  if (!undoStacks.has(ep.index)) undoStacks.set(ep.index, []);
  undoStacks.get(ep.index).push({ labels: ep.labels.slice(), success: ep.success, cursor });
}

function finishEdit(advanceTo) {
  anchor = null;
  if (advanceTo !== null) cursor = Math.min(advanceTo, ep.labels.length - 1);
  queueSave();
  render();
}

function setLabels(valueOf, what) {
  const idx = targets();
  if (!idx.length) return say("this interval touches a skipped tick: training ignores it, so it stays unlabelled");
  const values = idx.map(valueOf);
  if (values.every((v) => v === undefined)) return say(`no ${what} here`);
  snapshot();
  let given = 0;
  idx.forEach((i, k) => {
    if (values[k] === undefined) return;
    ep.labels[i] = values[k];
    if (values[k] !== null) given++;
  });
  count(given);
  finishEdit(values.some((v) => v !== null) ? range()[1] + 1 : null);
}

function applyLabel(value) { setLabels(() => value, "label"); }

function mostUncertain() {
  // the most uncertain interval still unlabelled (the model's order), or null when none is left
  if (!ep.suggestion || !ep.suggestion.order) return null;
  const i = ep.suggestion.order.find((k) => ep.labels[k] === null && ep.labelable[k]);
  return i === undefined ? null : i;
}

function jumpUncertain() {
  const i = mostUncertain();
  if (i === null) return say(ep.suggestion && ep.suggestion.order ? "no unlabelled interval left" :
                                                                    "no model ranking (start arm label with --model)");
  anchor = null;
  cursor = i;
  render();
}

function acceptSure() {
  // one edit: the model's label on every unlabelled interval it is sure of (all its views agree)
  const sug = ep.suggestion;
  if (!sug || !sug.sure) return say("no model suggestions (start arm label with --model)");
  const idx = sug.sure.flatMap((ok, i) => (ok && ep.labels[i] === null && ep.labelable[i] ? [i] : []));
  if (!idx.length) return say("no unlabelled interval the model is sure of");
  snapshot();
  idx.forEach((i) => { ep.labels[i] = sug.labels[i]; });
  count(idx.length);
  anchor = null;
  const next = mostUncertain();
  if (next !== null) cursor = next;
  queueSave();
  render();
  say(`accepted ${idx.length} interval${idx.length > 1 ? "s" : ""} the model is sure of`);
}

function acceptSuggestion() {
  if (!ep.suggestion) return say("no model suggestions (start arm label with --model)");
  setLabels((i) => (ep.suggestion.labels[i] === null ? undefined : ep.suggestion.labels[i]), "suggestion");
}

function toggleSuccess() {
  snapshot();
  ep.success = !ep.success;
  finishEdit(null);
}

function undo() {
  const stack = undoStacks.get(ep.index) || [];
  if (!stack.length) return say("nothing to undo");
  const last = stack.pop();
  ep.labels = last.labels;
  ep.success = last.success;
  cursor = last.cursor;
  finishEdit(null);
}

function move(delta, extend) {
  if (extend && anchor === null) anchor = cursor;
  if (!extend) anchor = null;
  cursor = Math.max(0, Math.min(ep.labels.length - 1, cursor + delta));
  render();
}

function count(n) {
  if (n && tally.first === null) tally.first = Date.now();
  tally.count += n;
}

function say(text) {
  $("message").textContent = text;
}

// ---- saving --------------------------------------------------------------------------------------

function queueSave(state = ep) {
  dirty.set(state.index, { labels: state.labels.slice(), success: state.success });
  flush();
}

function setStatus(state, text) {
  const s = $("save-status");
  s.dataset.state = state;
  s.textContent = text;
}

function put(index, body) {
  return fetch(`/api/episodes/${index}/labels`, {
    method: "PUT", body: JSON.stringify(body),
    headers: { "Content-Type": "application/json", "X-Arm-Token": TOKEN, "If-Match": `"${opened.get(index).etag}"` },
  }).catch((err) => ({ ok: false, status: 0, text: async () => String(err) }));
}

async function flush() {
  // one loop at a time, so saves reach the server in the order they were made
  if (saving || conflict) return;
  saving = true;
  try {
    while (dirty.size) {
      const [index, body] = dirty.entries().next().value;
      dirty.delete(index);
      setStatus("saving", "saving\u2026");
      const r = await put(index, body);
      if (r.status === 409) {
        showConflict(index, await r.json());
        return setStatus("error", "not saved: changed elsewhere; choose what to keep");
      }
      if (!r.ok) {
        const why = await r.text();
        if (r.status === 0 || r.status >= 500) {  // the server or the disk: keep it and try again
          if (!dirty.has(index)) dirty.set(index, body);
          setTimeout(flush, 2000);
        }
        return setStatus("error", `not saved (${r.status || "no connection"}): ${why}`);
      }
      const res = await r.json();
      Object.assign(opened.get(index), { etag: res.etag, base: body });
      Object.assign(summaries[index], { labelled: res.labelled, success: res.success });
      renderEpisodeList();
    }
    setStatus("saved", `saved ${new Date().toLocaleTimeString()}`);
  } finally {
    saving = false;
  }
}

// ---- a save refused with 409: the labels file changed since this page loaded it ------------------

function changedByMe(state) {
  // intervals (and the success flag) this page changed since the server last confirmed them
  return { labels: state.labels.map((v, i) => v !== state.base.labels[i]), success: state.success !== state.base.success };
}

function showConflict(index, theirs) {
  conflict = { index, theirs };
  const state = opened.get(index);
  const mine = changedByMe(state);
  const differ = state.labels.filter((v, i) => v !== theirs.labels[i]).length;
  $("conflict-text").textContent = `${summaries[index].name}: the labels file was saved elsewhere (another tab or ` +
    `program) since this page loaded it. ${differ} of ${state.labels.length} intervals differ; you changed ` +
    `${mine.labels.filter(Boolean).length} of them since loading.`;
  $("conflict").showModal();
  $("conflict-merge").focus();
}

function resolveConflict(choice) {
  if (!conflict) return;
  const { index, theirs } = conflict;
  const state = opened.get(index);
  const mine = changedByMe(state);
  const taken = { labels: theirs.labels.slice(), success: theirs.success };
  if (choice === "merge") {
    state.labels = state.labels.map((v, i) => (mine.labels[i] ? v : theirs.labels[i]));
    state.success = mine.success ? state.success : theirs.success;
  } else if (choice === "reload") {
    Object.assign(state, { labels: taken.labels.slice(), success: taken.success });
  }
  Object.assign(state, { etag: theirs.etag, base: taken });
  summaries[index].labelled = state.labels.filter((v) => v !== null).length;
  conflict = null;
  $("conflict").close();
  say({ merge: "merged: yours where you labelled, theirs elsewhere", reload: "took the labels saved elsewhere",
        overwrite: "kept yours over the labels saved elsewhere" }[choice]);
  if (choice === "reload") setStatus("saved", "reloaded");
  else queueSave(state);
  flush();
  if (ep) render();
}

function onConflictKey(e) {
  const choice = { m: "merge", r: "reload", o: "overwrite" }[e.key.toLowerCase()];
  if (!choice) return;
  e.preventDefault();
  e.stopPropagation();
  resolveConflict(choice);
}

function setupConflictDialog() {
  const box = $("conflict");
  box.addEventListener("keydown", onConflictKey);
  box.addEventListener("cancel", (e) => e.preventDefault());  // Escape: a choice is needed
  box.addEventListener("close", () => { if (conflict) box.showModal(); });
  box.querySelectorAll("button[data-choice]").forEach((b) => b.addEventListener("click", () => resolveConflict(b.dataset.choice)));
}

// ---- rendering -----------------------------------------------------------------------------------

function render() {
  renderFrames();
  renderTimeline();
  renderStrip();
  renderJoints();
  renderSide();
  renderRate();
  prefetch();
}

function buildFrames() {
  const box = $("frames");
  box.replaceChildren();
  box.style.setProperty("--aspect", ep.image_size[0] / ep.image_size[1]);
  box.append(el("div", { class: "corner" }));
  for (const cam of ep.cameras) box.append(el("div", { class: "cam-title" }, CAMERA_TITLES[cam] || cam));
  for (const end of ["start", "end"]) {
    const head = el("div", { class: "row-title", id: `row-${end}` });
    box.append(head);
    for (const cam of ep.cameras) {
      const cell = el("div", { class: "frame" });
      cell.append(el("img", { id: `img-${end}-${cam}`, alt: `${cam} at the interval's ${end}`,
                              width: ep.image_size[0], height: ep.image_size[1] }));
      cell.append(el("div", { class: "skipped", id: `skip-${end}-${cam}` }, "tick skipped"));
      box.append(cell);
    }
  }
}

function renderFrames() {
  [["start", cursor], ["end", cursor + 1]].forEach(([end, tick]) => {
    $(`row-${end}`).replaceChildren(el("b", {}, end), el("span", {}, `tick ${tick}`),
                                    el("span", {}, `${ep.t_s[tick].toFixed(1)} s`));
    for (const cam of ep.cameras) {
      const img = $(`img-${end}-${cam}`);
      img.hidden = !ep.valid[tick];
      $(`skip-${end}-${cam}`).hidden = ep.valid[tick];
      if (ep.valid[tick]) img.src = frameUrl(tick, cam);
    }
  });
}

function scale(n, width) {
  const cw = (width - 2 * PAD) / Math.max(1, n - 1);
  return { cw, x: (tick) => PAD + tick * cw };
}

function renderTimeline() {
  const svg = $("timeline");
  const width = svg.clientWidth || 800;
  const height = 44;
  const n = ep.t_s.length;
  const { cw, x } = scale(n, width);
  svg.setAttribute("viewBox", `0 0 ${width} ${height}`);
  svg.replaceChildren();
  const [a, b] = anchor === null ? [-1, -2] : range();
  if (a >= 0) svg.append(el("svg:rect", { x: x(a), y: 0, width: x(b + 1) - x(a), height: 34, class: "sel" }));
  ep.labels.forEach((label, i) => svg.append(timelineCell(i, label, x(i) + 1, Math.max(1, cw - 2))));
  const c = el("svg:rect", { x: x(cursor) - 0.5, y: 1, width: cw + 1, height: 32, class: "cursor" });
  svg.append(c);
  const every = Math.max(1, Math.ceil(40 / cw));
  for (let t = 0; t < n; t += every) svg.append(el("svg:text", { x: x(t), y: 43, class: "axis" }, `${ep.t_s[t].toFixed(0)}s`));
}

function timelineCell(i, label, x, w) {
  const g = el("svg:g", { "data-interval": i, "data-label": label === null ? "none" : label, class: "cell" });
  const sug = ep.suggestion && ep.suggestion.labels[i];
  if (!ep.labelable[i]) {
    g.append(el("svg:rect", { x, y: 4, width: w, height: 26, class: "locked" }));
  } else if (label !== null) {
    g.append(el("svg:rect", { x, y: 4, width: w, height: 26, fill: COLORS[label], rx: 2 }));
    if (w >= 12) g.append(el("svg:text", { x: x + w / 2, y: 22, class: "glyph" }, SIGNS[label]));
  } else if (sug !== null && sug !== undefined) {
    const conf = ep.suggestion.confidence[i];
    g.append(el("svg:rect", { x, y: 4, width: w, height: 26, fill: COLORS[sug], rx: 2, class: "suggested",
                              "fill-opacity": (0.12 + 0.6 * Math.max(0, (conf - 1 / 3) / (2 / 3))).toFixed(2) }));
  } else {
    g.append(el("svg:rect", { x, y: 4, width: w, height: 26, rx: 2, class: "empty" }));
  }
  g.addEventListener("click", () => { anchor = null; cursor = i; render(); });
  return g;
}

function renderStrip() {
  const strip = $("strip");
  if (strip.dataset.episode !== String(ep.index)) {
    strip.dataset.episode = ep.index;
    strip.replaceChildren();
    ep.t_s.forEach((t, tick) => {
      const cell = el("div", { class: "thumb", "data-tick": tick });
      if (ep.valid[tick]) cell.append(el("img", { src: frameUrl(tick, ep.cameras[0]), loading: "lazy", alt: `tick ${tick}` }));
      cell.append(el("span", {}, `${t.toFixed(0)}s`));
      cell.addEventListener("click", () => { anchor = null; cursor = Math.min(tick, ep.labels.length - 1); render(); });
      strip.append(cell);
    });
  }
  strip.querySelectorAll(".thumb").forEach((cell) => {
    const tick = Number(cell.dataset.tick);
    cell.classList.toggle("at", tick === cursor || tick === cursor + 1);
  });
  const at = strip.children[cursor];
  if (at) strip.scrollLeft = at.offsetLeft - strip.clientWidth / 2 + at.clientWidth;
}

function renderJoints() {
  const svg = $("joints");
  const width = svg.clientWidth || 800;
  const height = svg.clientHeight || 150;
  const panel = (height - 30) / 2;
  const { cw, x } = scale(ep.t_s.length, width);
  svg.setAttribute("viewBox", `0 0 ${width} ${height}`);
  svg.replaceChildren();
  svg.append(el("svg:rect", { x: x(cursor), y: 0, width: cw, height: 2 * panel + 8, class: "band" }));
  ["left arm", "right arm"].forEach((arm, k) => {
    const top = k * (panel + 8);
    const dims = [...Array(7).keys()].map((j) => 7 * k + j);
    const values = ep.state.filter((_, t) => ep.valid[t]).flatMap((s) => dims.map((d) => s[d]));
    const lo = Math.min(...values), hi = Math.max(...values);
    const y = (v) => top + panel - 4 - ((v - lo) / Math.max(1e-6, hi - lo)) * (panel - 8);
    svg.append(el("svg:text", { x: PAD + 2, y: top + 11, class: "panel-title" }, arm));
    dims.forEach((d, j) => {
      for (const run of validRuns()) {
        const points = run.map((t) => `${x(t).toFixed(1)},${y(ep.state[t][d]).toFixed(1)}`).join(" ");
        svg.append(el("svg:polyline", { points, stroke: JOINT_COLORS[j], class: j === 6 ? "joint gripper" : "joint" }));
      }
    });
  });
  const names = ep.joint_names.slice(0, 7).map((n) => n.replace(/^left /, ""));
  let lx = PAD;
  names.forEach((name, j) => {
    svg.append(el("svg:rect", { x: lx, y: height - 12, width: 10, height: 3, fill: JOINT_COLORS[j] }));
    const t = el("svg:text", { x: lx + 14, y: height - 7, class: "legend" }, name);
    svg.append(t);
    lx += 18 + 7 * name.length;
  });
}

function validRuns() {
  // runs of consecutive valid ticks: the joint lines break where a tick was skipped
  const runs = [[]];
  ep.valid.forEach((ok, t) => {
    if (ok) runs[runs.length - 1].push(t);
    else if (runs[runs.length - 1].length) runs.push([]);
  });
  return runs.filter((r) => r.length);
}

function renderSide() {
  const n = ep.labels.length;
  const label = ep.labels[cursor];
  $("interval-title").textContent = `interval ${cursor + 1} of ${n}`;
  $("interval-times").textContent = `${ep.t_s[cursor].toFixed(1)} s \u2192 ${ep.t_s[cursor + 1].toFixed(1)} s`;
  const box = $("interval-label");
  box.dataset.label = label === null ? "none" : label;
  box.textContent = !ep.labelable[cursor] ? "skipped tick: not labelled"
    : label === null ? "unlabelled" : `${NAMES[label]} (${SIGNS[label]})`;
  const [a, b] = range();
  $("selection").textContent = anchor === null ? "" : `selected ${b - a + 1} intervals (${a + 1}\u2013${b + 1}): press a label key`;
  renderSuggestion();
  const s = $("success");
  s.dataset.success = ep.success;
  s.textContent = ep.success ? "success: yes" : "success: no";
  const done = ep.labels.filter((v) => v !== null).length;
  const open = ep.labelable.filter((v) => v).length;
  $("episode-progress").textContent = `${done} of ${open} intervals labelled`;
  const warn = $("warnings");
  warn.replaceChildren(...ep.warnings.map((w) => el("li", {}, w)));
  $("warnings-card").hidden = !ep.warnings.length;
  $("legend-model").hidden = !ep.suggestion;
  $("episode-name").textContent = ep.name;
  $("episode-dest").textContent = `\u2192 ${ep.dest}`;
  renderEpisodeList();
}

function renderSuggestion() {
  const box = $("suggestion");
  box.replaceChildren();
  const sug = ep.suggestion;
  if (!sug) return;
  const probs = sug.probs[cursor];
  box.append(el("div", { class: "sub" }, `model ${ep.model || ""}`));
  if (!probs) return box.append(el("div", { class: "dim" }, "no prediction for this interval"));
  [[1, 2], [0, 1], [-1, 0]].forEach(([label, j]) => {
    const row = el("div", { class: "prob" });
    row.append(el("span", {}, NAMES[label]));
    const bar = el("div", { class: "bar" });
    const fill = el("div", { class: `fill l${label + 1}` });
    fill.style.width = `${Math.round(100 * probs[j])}%`;
    bar.append(fill);
    row.append(bar, el("span", { class: "pct" }, `${Math.round(100 * probs[j])}%`));
    box.append(row);
  });
  const c = sug.completion[cursor + 1];
  box.append(el("div", { class: "dim" }, `completion ${c === null ? "\u2013" : c.toFixed(2)} \u00b7 progress ${
    (sug.progress[cursor + 1] ?? 0).toFixed(2)} \u00b7 episode ${sug.success ? "successful" : "failed"}`));
}

function renderEpisodeList() {
  const list = $("episode-list");
  list.replaceChildren(...summaries.map((s) => {
    const li = el("li", { class: [s.index === (ep && ep.index) ? "current" : "", s.score !== null ? "scored" : ""].join(" ").trim() });
    const complete = s.labelled >= s.labelable;
    li.append(el("span", { class: "ep-name", title: s.reason ? `${s.name}: ${s.reason}` : s.name }, s.name));
    if (s.score !== null) li.append(el("span", { class: "ep-score", title: s.reason }, s.score.toFixed(1)));
    li.append(el("span", { class: complete ? "ep-count complete" : "ep-count" }, `${s.labelled}/${s.labelable}`));
    li.append(el("span", { class: s.success ? "ep-success yes" : "ep-success", title: "success" }, s.success ? "\u2713" : ""));
    li.addEventListener("click", () => openEpisode(s.index));
    return li;
  }));
}

function renderRate() {
  const hours = tally.first === null ? 0 : Math.max(60000, Date.now() - tally.first) / 3.6e6;
  $("rate").textContent = tally.count ? `${tally.count} labels \u00b7 ${Math.round(tally.count / hours)} / h` : "0 labels";
}

function prefetch() {
  const tick = cursor + 2;
  if (tick < ep.t_s.length && ep.valid[tick]) for (const cam of ep.cameras) new Image().src = frameUrl(tick, cam);
}

// ---- start ---------------------------------------------------------------------------------------

async function openEpisode(index) {
  if (!opened.has(index)) {
    const loaded = await getJson(`/api/episodes/${index}`);
    loaded.base = { labels: loaded.labels.slice(), success: loaded.success };  // as the server has them
    opened.set(index, loaded);
  }
  ep = opened.get(index);
  const first = ep.labels.findIndex((v, i) => v === null && ep.labelable[i]);
  const uncertain = mostUncertain();
  cursor = uncertain !== null ? uncertain : first < 0 ? 0 : first;
  anchor = null;
  history.replaceState(null, "", `${location.pathname}${location.search}#${index}`);
  buildFrames();
  say("");
  render();
}

function onKey(e) {
  if (!ep || conflict || e.ctrlKey || e.metaKey || e.altKey) return;
  const k = e.key;
  if (k in KEY_LABELS) applyLabel(KEY_LABELS[k]);
  else if (k === "ArrowRight" || k === "ArrowLeft") move(k === "ArrowRight" ? 1 : -1, e.shiftKey);
  else if (k === "Home" || k === "End") move(k === "End" ? ep.labels.length : -ep.labels.length, e.shiftKey);
  else if (k === "Enter") acceptSuggestion();
  else if (k === "a" || k === "A") acceptSure();
  else if (k === "j" || k === "J") jumpUncertain();
  else if (k === "Backspace" || k === "Delete") applyLabel(null);
  else if (k === "s" || k === "S") toggleSuccess();
  else if (k === "u" || k === "U") undo();
  else if (k === "n" || k === "p") openEpisode((ep.index + (k === "n" ? 1 : summaries.length - 1)) % summaries.length);
  else if (k === "Escape") { anchor = null; render(); }
  else return;
  e.preventDefault();
}

async function start() {
  summaries = await getJson("/api/episodes");
  const fromHash = Number(location.hash.slice(1));
  const unfinished = summaries.findIndex((s) => s.labelled < s.labelable);
  const index = location.hash && fromHash >= 0 && fromHash < summaries.length ? fromHash : Math.max(0, unfinished);
  document.addEventListener("keydown", onKey);
  setupConflictDialog();
  $("success").addEventListener("click", () => ep && toggleSuccess());
  window.addEventListener("resize", () => ep && render());
  window.addEventListener("beforeunload", (e) => { if (dirty.size || saving) e.preventDefault(); });
  setInterval(() => ep && renderRate(), 10000);
  await openEpisode(index);
  document.body.dataset.ready = "true";
}

start().catch((err) => { setStatus("error", String(err.message || err)); });
