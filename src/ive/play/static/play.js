// ive play / ive view: the page. Plain JavaScript, no build step, nothing from the network.
//
// It reads /api/info once, then follows /api/timeline (long polls) for the run's positions (each scene:
// an episode's start or the scene after an interaction) and, while a person plays, the live session's
// state. A skill is typed (with completion of verbs, objects, relations and cells) or made by clicks on
// the views (/api/locate says what a click falls on); in hand mode an object is dragged. When a scene is
// fully on screen (both frames decoded, both graphs drawn) body[data-shown] is its index and
// window.ivePlay.rendered records when, for tests and the benchmark.
//
// A person's session opens on the mode's start screen (the protocol's instructions, the participant id,
// the consent line, the budget and the time limit) and closes on an end screen that says what was
// recorded. In a study session (info.shown "study") the server sends nothing an evaluation oracle computes,
// and the page draws none of it: no unique-graph counts, no new-graph tags, no evaluation graph; the
// perceived graph only where the mode's protocol shows it (info.perceived_graph). Interactions are numbered
// from 1 everywhere (the header, the slider, the history, the outcome).
"use strict";

const ivePlay = { rendered: [], submittedAt: null, errors: [], readyAt: null, thinks: [], refused: [] };
window.ivePlay = ivePlay;

const $ = (id) => document.getElementById(id);
const SVG = "http://www.w3.org/2000/svg";
const VIEWS = ["top", "front"];
// The session's token, written into the page by the server: every POST carries it (X-IVE-Token), so no
// other page the person has open can issue skills or finish the session.
const TOKEN = document.querySelector('meta[name="ive-token"]')?.content || "";

let info = null;
let positions = [];
let live = null;
let shown = -1;
let follow = true;
let selected = null; // {object, view, x, y}
let drag = null; // hand mode: {object, view, x0, y0, x, y}
let pendingRender = 0;
let completion = { items: [], index: -1, start: 0, end: 0, navigated: false };
let ended = false; // the end screen is up: the server may go, and that is no error
let begun = false; // the person pressed Start on this page
let clockTimer = null;

// --- helpers -------------------------------------------------------------------------------------------

function el(tag, attrs = {}, text = null, ns = null) {
  const node = ns ? document.createElementNS(ns, tag) : document.createElement(tag);
  for (const [key, value] of Object.entries(attrs)) node.setAttribute(key, value);
  if (text !== null) node.textContent = text;
  return node;
}

async function getJSON(url) {
  const response = await fetch(url, { cache: "no-store" });
  if (!response.ok) throw new Error(`${url}: HTTP ${response.status}`);
  return response.json();
}

async function postJSON(url, body) {
  const response = await fetch(url, {
    method: "POST",
    headers: { "Content-Type": "application/json", "X-IVE-Token": TOKEN },
    body: JSON.stringify(body),
  });
  let data = {};
  try { data = await response.json(); } catch (error) { data = { errors: [`HTTP ${response.status}`] }; }
  if (!response.ok && !data.errors) data.errors = [`HTTP ${response.status}`];
  return data;
}

function showErrors(messages) {
  $("errors").textContent = messages.join("\n");
  if (messages.length) ivePlay.errors.push(...messages);
}

function playing() {
  return info && !info.readonly && live && live.started && ["waiting", "executing"].includes(live.status);
}

function study() {
  return info && info.shown === "study";
}

// An interaction's number as a person reads it, everywhere on the page: the first one is 1.
function number(position) {
  return position.step + 1;
}

// --- start ---------------------------------------------------------------------------------------------

async function start() {
  info = await getJSON("/api/info");
  document.title = `${info.readonly ? "ive view" : "ive play"}: ${info.name}`;
  $("title-mode").textContent = info.readonly ? "view" : "play";
  $("run-name").textContent = info.name;
  $("method").textContent = info.method || "";
  $("vocabulary").textContent = info.vocabulary;
  for (const view of VIEWS) drawGrid(view);
  if (!info.readonly) setUpCommands();
  if (info.objectives.length) $("objectives-panel").hidden = false;
  $("graph-panel").hidden = !info.perceived_graph;
  if (!study()) addEvaluationPanel();
  $("slider").addEventListener("input", () => {
    const index = Number($("slider").value);
    follow = index === positions.length - 1;
    $("follow").checked = follow;
    show(index);
  });
  $("follow").addEventListener("change", () => {
    follow = $("follow").checked;
    if (follow && positions.length) show(positions.length - 1);
  });
  poll();
}

function addEvaluationPanel() {
  // demo sessions and `ive view` only: a study's page never holds the evaluation oracle's graph
  const panel = el("details", { id: "eval-panel" });
  panel.append(el("summary", {}, "Evaluation graph (the oracle's; never shown to an agent)"));
  panel.append(el("svg", { id: "eval-graph", class: "graph", viewBox: "0 0 320 210", role: "img",
    "aria-label": "evaluation scene graph" }, null, SVG));
  panel.append(el("pre", { id: "eval-graph-text", class: "graph-text" }));
  $("demo-slot").replaceWith(panel);
}

async function poll() {
  while (!ended) {
    try {
      const version = live ? live.version : -1;
      const answer = await getJSON(`/api/timeline?after=${positions.length}&version=${version}&wait=15`);
      take(answer);
    } catch (error) {
      if (ended || over()) { showEnd(); return; }
      $("status").textContent = info.readonly ? "the server stopped" : "paused: the server stopped (nothing recorded is lost)";
      $("status").className = "badge done";
      for (const node of $("command").querySelectorAll("input, button")) node.disabled = true;
      await new Promise((resolve) => setTimeout(resolve, 2000));
    }
  }
}

function over() {
  // the session is over as far as the page knows: finished, or the last answer spent the budget or the time
  if (!live || info.readonly) return false;
  if (live.status === "finished") return true;
  return live.steps_done >= live.cap || (live.time_left !== null && live.time_left <= 0);
}

function take(answer) {
  for (const position of answer.positions) {
    if (position.index === positions.length) positions.push(position);
  }
  if (answer.live && (!live || answer.live.version >= live.version)) live = answer.live; // never an older state
  document.body.dataset.total = String(positions.length);
  $("slider").max = String(Math.max(0, positions.length - 1));
  updateStatus(answer.finished);
  updateHistory();
  if (follow && positions.length && shown !== positions.length - 1) show(positions.length - 1);
  else if (positions.length) updateObjectives(shown);
  if (!info.readonly && live) {
    if (live.status === "finished") showEnd();
    else if (!live.started && ["waiting", "executing"].includes(live.status)) showStart();
  }
}

function updateStatus(finished) {
  const status = $("status");
  if (live) {
    const words = { waiting: live.started ? "your turn" : "not started", executing: "moving\u2026" };
    status.textContent = words[live.status] || live.status;
    status.className = "badge " + (playing() ? "live" : live.status === "failed" ? "failed" : "done");
    if (live.status === "failed" && live.message) showErrors([live.message]);
  } else {
    status.textContent = finished ? "finished" : "read-only: following the store";
    status.className = "badge " + (finished ? "done" : "live");
  }
  const last = positions[positions.length - 1];
  const steps = positions.filter((p) => p.kind === "step").length;
  const noun = steps === 1 ? "interaction" : "interactions";
  const parts = [info.readonly ? `${steps} ${noun}` : `${steps} ${noun} so far`];
  if (!info.readonly) parts.push(`budget: at most ${info.cap}, finish whenever you like`);
  if (last) parts.push(`episode ${last.episode + 1}`);
  if (last && !study() && last.unique_eval !== undefined) {
    parts.push(`${last.unique_eval} unique graphs`, `${last.unique_agent} perceived`);
  }
  $("counts").textContent = parts.join(" \u00b7 ");
  updateClock();
  if (!info.readonly) {
    for (const node of document.querySelectorAll("#command input, #command button, #command-more input, #command-more button")) {
      node.disabled = !playing();
    }
  }
}

function updateClock() {
  const clock = $("clock");
  if (info.readonly || !live || live.time_left === null || live.time_left === undefined) { clock.hidden = true; return; }
  clock.hidden = false;
  if (!clockTimer) clockTimer = setInterval(tick, 1000);
  clock.dataset.left = String(live.time_left);
  clock.dataset.since = String(performance.now());
  tick();
}

function tick() {
  const clock = $("clock");
  const running = live && live.started && ["waiting", "executing"].includes(live.status);
  const since = running ? (performance.now() - Number(clock.dataset.since)) / 1000 : 0;
  const left = Math.max(0, Number(clock.dataset.left) - since);
  const minutes = Math.floor(left / 60), seconds = Math.floor(left % 60);
  clock.textContent = `${minutes}:${String(seconds).padStart(2, "0")} left`;
  clock.classList.toggle("low", left < 60);
}

// --- the start and end screens ---------------------------------------------------------------------------

function budgetText() {
  const parts = [`You have at most ${info.cap} interactions (an interaction is one move of one object); `
    + "there is no number to reach, and you may finish whenever you like with \u201cFinish the session\u201d."];
  if (info.time_limit) parts.push(`The session ends by itself after ${info.time_limit} minutes of play.`);
  return parts.join(" ");
}

function showStart() {
  const screen = $("start-screen");
  if (!screen.hidden || ended || begun) return;
  const protocol = info.protocol || { title: "Explore", instructions: [] };
  const again = positions.some((p) => p.kind === "step");
  $("start-title").textContent = again ? `${protocol.title}: welcome back` : protocol.title;
  const instructions = $("start-instructions");
  instructions.replaceChildren(...protocol.instructions.map((text) => el("p", {}, text)));
  const objectives = $("start-objectives");
  objectives.hidden = !info.objectives.length;
  objectives.replaceChildren(...info.objectives.map((o) => el("li", {}, o.text)));
  $("start-budget").textContent = budgetText();
  $("start-participant").textContent = info.participant || "(none)";
  $("consent-row").hidden = !info.consent;
  $("consent-text").textContent = info.consent || "";
  $("start-button").textContent = again ? "Continue" : "Start";
  $("start-button").disabled = false;
  screen.hidden = false;
  $("start-button").focus();
}

async function pressStart() {
  if (info.consent && !$("consent").checked) {
    $("start-errors").textContent = "Please tick the box above to agree first.";
    return;
  }
  $("start-button").disabled = true;
  const answer = await postJSON("/api/start", { consented: Boolean(info.consent && $("consent").checked) });
  const errors = answer.errors || (answer.reply.accepted ? [] : answer.reply.errors);
  if (errors.length) {
    $("start-errors").textContent = errors.join("\n");
    $("start-button").disabled = false;
    return;
  }
  begun = true;
  $("start-screen").hidden = true;
  take(answer);
  ivePlay.readyAt = performance.now();
  $("skill-input").focus();
}

function showEnd() {
  if (ended && !$("end-screen").hidden) return;
  ended = true;
  $("start-screen").hidden = true;
  const record = (live && live.record) || {};
  const steps = live ? live.steps_done : positions.filter((p) => p.kind === "step").length;
  $("end-reason").textContent = live && live.message
    ? `The session is over (${live.message}).` : "The session is over.";
  const minutes = (record.active_s || 0) / 60;
  const items = [
    `${steps} interaction${steps === 1 ? "" : "s"}: each move, its outcome and both camera views`,
    `${record.attempts ?? steps} attempt${record.attempts === 1 ? "" : "s"} typed or clicked, `
      + `${record.rejected ?? 0} of them not understood (kept with the message you saw)`,
    "the time you took before each move",
    `${minutes.toFixed(1)} minutes of play, with every start and pause`,
    `under the participant id ${record.participant || info.participant || "(none)"}, nothing else about you`,
  ];
  $("end-recorded").replaceChildren(...items.map((text) => el("li", {}, text)));
  $("end-screen").hidden = false;
  $("status").textContent = "finished";
  $("status").className = "badge done";
  for (const node of document.querySelectorAll("#command input, #command button, #command-more button")) node.disabled = true;
  if (clockTimer) { clearInterval(clockTimer); clockTimer = null; }
}

// --- showing a scene -----------------------------------------------------------------------------------

async function show(index) {
  const position = positions[index];
  if (!position) return;
  shown = index;
  const ticket = ++pendingRender;
  $("slider").value = String(index);
  const label = position.kind === "start"
    ? `episode ${position.episode + 1} starts (a new layout)` : `after interaction ${number(position)}`;
  const unique = !study() && position.unique_eval !== undefined ? ` \u00b7 ${position.unique_eval} unique graphs so far` : "";
  $("position-label").textContent = `${label}${unique}`;
  const loads = VIEWS.map((view) => loadFrame(view, `/views/${position.frame}_${view}.png`));
  if (position.agent_graph) {
    drawGraph($("agent-graph"), position.agent_graph);
    $("agent-graph-text").textContent = position.agent_graph.text;
  }
  if (position.eval_graph && $("eval-graph")) {
    drawGraph($("eval-graph"), position.eval_graph);
    $("eval-graph-text").textContent = position.eval_graph.text;
  }
  markHistory(index);
  updateObjectives(index);
  showOutcome(position);
  await Promise.all(loads);
  if (ticket !== pendingRender) return;
  document.body.dataset.shown = String(index);
  ivePlay.rendered.push({ index, t: performance.now() });
  if (index === positions.length - 1 && playing()) ivePlay.readyAt = performance.now();
  document.dispatchEvent(new CustomEvent("ive:shown", { detail: { index } }));
}

function showOutcome(position) {
  // the result of the move shown, where the eye is after issuing it (under the skill box): failures in red
  const outcome = $("outcome");
  const failed = position.kind === "step" && !position.succeeded;
  $("scene").classList.toggle("failed", failed);
  if (position.kind === "step") {
    const mark = position.succeeded ? "\u2713 done" : `\u2717 failed (${position.failure}): ${position.message}`;
    const fresh = !study() && position.new ? " \u00b7 a new scene graph" : "";
    outcome.textContent = `Interaction ${number(position)}: ${position.skill} \u2014 ${mark}${fresh}`;
    outcome.className = position.succeeded ? "ok" : "bad";
  } else {
    outcome.textContent = `Episode ${position.episode + 1}: a new layout`;
    outcome.className = "";
  }
}

function loadFrame(view, url) {
  const img = $(`view-${view}`);
  if (img.dataset.src === url && img.complete) return Promise.resolve();
  img.dataset.src = url;
  return new Promise((resolve) => {
    const probe = new Image();
    probe.onload = async () => {
      try { await probe.decode(); } catch (error) { /* decoded on paint */ }
      if (img.dataset.src === url) img.src = url;
      resolve();
    };
    probe.onerror = () => resolve();
    probe.src = url;
  });
}

async function updateObjectives(index) {
  if (!info.objectives.length) return;
  let statuses = null;
  if (live && index === positions.length - 1) statuses = live.objectives;
  else statuses = (await getJSON(`/api/objectives?index=${index}`)).objectives;
  const list = $("objectives");
  list.replaceChildren();
  for (const status of statuses) {
    const item = el("li", {}, status.text + (status.holds ? " (holds now)" : ""));
    item.className = `${status.kind}${status.reached ? " reached" : ""}${status.holds ? " holds" : ""}`;
    list.append(item);
  }
}

function updateHistory() {
  const list = $("history");
  const have = list.children.length;
  const steps = positions.filter((p) => p.kind === "step" || p.index === 0 || p.kind === "start");
  for (const position of steps.slice(have)) {
    const item = el("li", { "data-index": String(position.index) });
    if (position.kind === "start") {
      item.className = "start";
      item.append(el("span", { class: "number" }, ""), `episode ${position.episode + 1}: new layout`);
    } else {
      item.append(el("span", { class: "number" }, String(number(position))), el("code", {}, position.skill), " ");
      item.append(el("span", { class: position.succeeded ? "ok" : "bad" },
        position.succeeded ? "\u2713 ok" : `\u2717 ${position.failure}: ${position.message}`));
      if (!study() && position.new) item.append(" ", el("span", { class: "new" }, "new graph"));
    }
    item.addEventListener("click", () => {
      follow = position.index === positions.length - 1;
      $("follow").checked = follow;
      show(position.index);
    });
    list.prepend(item);
  }
}

function markHistory(index) {
  for (const item of $("history").children) item.classList.toggle("current", Number(item.dataset.index) === index);
}

// --- the grid and clicks on the views ------------------------------------------------------------------

function drawGrid(view) {
  const svg = $(`overlay-${view}`);
  const geometry = info.views[view];
  svg.replaceChildren();
  if (!geometry) return;
  svg.setAttribute("viewBox", `0 0 ${geometry.width} ${geometry.height}`);
  svg.setAttribute("preserveAspectRatio", "none");
  for (const [x1, y1, x2, y2] of geometry.lines) svg.append(el("line", { class: "grid", x1, y1, x2, y2 }, null, SVG));
  for (const label of geometry.labels) {
    svg.append(el("text", { class: "cell", x: label.x, y: label.y + label.size, "font-size": label.size }, label.cell, SVG));
  }
  svg.append(el("g", { class: "marks" }, null, SVG));
}

function imagePoint(view, event) {
  const svg = $(`overlay-${view}`);
  const box = svg.getBoundingClientRect();
  const geometry = info.views[view];
  return {
    x: ((event.clientX - box.left) / box.width) * geometry.width,
    y: ((event.clientY - box.top) / box.height) * geometry.height,
  };
}

function marks(view) {
  return $(`overlay-${view}`).querySelector("g.marks");
}

function clearMarks() {
  for (const view of VIEWS) marks(view)?.replaceChildren();
}

function markPoint(view, x, y, label) {
  const group = marks(view);
  group.append(el("circle", { class: "marker", cx: x, cy: y, r: 5 }, null, SVG));
  if (label) group.append(el("text", { class: "marker-label", x: x + 6, y: y - 5 }, label, SVG));
}

async function locate(view, point) {
  return postJSON("/api/locate", { view, x: point.x, y: point.y });
}

function setUpCommands() {
  $("command").hidden = false;
  $("command-more").hidden = false;
  const hand = info.mode === "hand";
  $("hand-controls").hidden = !hand;
  $("skill-input").placeholder = info.examples.length ? `e.g. ${info.examples[0]}` : "";
  setUpSelectionText();
  $("start-button").addEventListener("click", pressStart);
  $("skill-form").addEventListener("submit", (event) => {
    event.preventDefault();
    if (completionOpen() && completion.navigated) { accept(completion.index); return; }
    submit($("skill-input").value, "typed");
  });
  const input = $("skill-input");
  input.addEventListener("input", complete);
  input.addEventListener("keydown", keys);
  input.addEventListener("blur", () => setTimeout(closeCompletion, 150));
  $("finish").addEventListener("click", () => { $("finish-confirm").hidden = false; });
  $("finish-no").addEventListener("click", () => { $("finish-confirm").hidden = true; });
  $("finish-yes").addEventListener("click", finish);
  for (const view of VIEWS) {
    const svg = $(`overlay-${view}`);
    svg.addEventListener("pointerdown", (event) => pointerDown(view, event));
    svg.addEventListener("pointermove", (event) => pointerMove(view, event));
    svg.addEventListener("pointerup", (event) => pointerUp(view, event));
  }
}

function atLatest(view, point) {
  if (shown === positions.length - 1) return true;
  refuse(`${info.mode === "hand" ? "press" : "click"} on the ${view} view ${at(point)} of an earlier scene`,
    "you are looking at an earlier scene: tick \u201cfollow the latest\u201d to act on the table as it is",
    info.mode === "hand" ? "drag" : "click");
  return false;
}

function at(point) {
  return `at (${Math.round(point.x)}, ${Math.round(point.y)})`;
}

function thinkTime() {
  // the think time: from the latest scene on screen (or the last answer) to now, in ms (null before Start)
  return ivePlay.readyAt === null ? null : Math.max(0, Math.round(performance.now() - ivePlay.readyAt));
}

async function refuse(input, message, via) {
  // an input the page refuses itself (a click off the grid, a drag of nothing): shown, and recorded as an
  // attempt like the parser's refusals, so a study has every attempt
  showErrors([message]);
  const body = { input, error: message, via };
  const think = thinkTime();
  if (think !== null) body.think_ms = think;
  ivePlay.readyAt = performance.now();
  try {
    ivePlay.refused.push({ input, message, answer: await postJSON("/api/rejected", body) });
  } catch (error) { /* the server is gone: the poll says so */ }
}

async function pointerDown(view, event) {
  if (!playing()) return;
  event.preventDefault();
  const point = imagePoint(view, event);
  if (!atLatest(view, point)) return;
  if (info.mode === "hand") {
    $(`overlay-${view}`).setPointerCapture(event.pointerId);
    drag = { view, x0: point.x, y0: point.y, x: point.x, y: point.y, object: null, pending: locate(view, point) };
    drag.pending.then((found) => { if (drag) drag.object = found.object; });
    return;
  }
  const found = await locate(view, point);
  if (found.errors) { showErrors(found.errors); return; }
  clickedAt(view, point, found);
}

function pointerMove(view, event) {
  if (!drag || drag.view !== view) return;
  const point = imagePoint(view, event);
  drag.x = point.x;
  drag.y = point.y;
  const group = marks(view);
  group.replaceChildren();
  group.append(el("line", { class: "drag-line", x1: drag.x0, y1: drag.y0, x2: point.x, y2: point.y }, null, SVG));
  group.append(el("circle", { class: "marker", cx: point.x, cy: point.y, r: 5 }, null, SVG));
}

async function pointerUp(view, event) {
  if (!drag || drag.view !== view) return;
  const current = drag;
  drag = null;
  const point = imagePoint(view, event);
  const picked = await current.pending;
  clearMarks();
  const from = `from (${Math.round(current.x0)}, ${Math.round(current.y0)})`;
  const gesture = `drag on the ${view} view ${from} to (${Math.round(point.x)}, ${Math.round(point.y)})`;
  if (!picked.object) {
    refuse(`${gesture}, from no object`, "nothing there to take: press on an object and drag it", "drag");
    return;
  }
  if (Math.hypot(point.x - current.x0, point.y - current.y0) < 2) {
    refuse(`${gesture}: the ${picked.object}, not moved`, `drag the ${picked.object} to where it should go`, "drag");
    return;
  }
  const target = await locate(view, point);
  if (target.errors) { showErrors(target.errors); return; }
  if (!target.cell) {
    refuse(`${gesture}: the ${picked.object}, off the grid`, "that spot is off the grid: let go inside A1..E10", "drag");
    return;
  }
  const degrees = Number($("rotation").value) || 0;
  const [right, down] = target.hand; // cm to the right and down in the top view, as hand(obj, X, Y, DEGREES) reads
  submit(`hand(${picked.object}, ${right}, ${down}, ${degrees})`, "drag");
}

function clickedAt(view, point, found) {
  showErrors([]);
  if (!selected) {
    if (!found.object) {
      refuse(`click on the ${view} view ${at(point)}: ${found.cell ? `cell ${found.cell}` : "off the grid"}, no object`,
        "click an object first (it is what the robot will move)", "click");
      return;
    }
    selected = { object: found.object };
    clearMarks();
    markPoint(view, point.x, point.y, found.object);
    $("selection").textContent = `Move the ${found.object}: click a target object (then a relation) or a spot of the table.`;
    offerRelations(null);
    return;
  }
  if (found.object === selected.object) { cancelSelection(); return; }
  if (found.object) {
    markPoint(view, point.x, point.y, found.object);
    offerRelations(found.object);
    return;
  }
  if (!found.cell) {
    refuse(`click on the ${view} view ${at(point)} for the ${selected.object}: off the grid`,
      "that spot is off the grid: click inside A1..E10", "click");
    return;
  }
  const text = `move(${selected.object}, ${found.cell})`;
  cancelSelection();
  submit(text, "click");
}

function relationsOf() {
  const form = info.forms.find((f) => f.params.length === 3 && f.params[1].kind === "choice");
  return form ? form.params[1].choices : [];
}

function offerRelations(target) {
  const box = $("relations");
  box.replaceChildren();
  box.hidden = false;
  if (target) {
    for (const relation of relationsOf()) {
      const button = el("button", { type: "button", "data-relation": relation }, relation);
      button.addEventListener("click", () => {
        const text = `move(${selected.object}, ${relation}, ${target})`;
        cancelSelection();
        submit(text, "click");
      });
      box.append(button);
    }
    box.append(el("span", { class: "muted" }, ` the ${target}`));
  } else if (info.forms.some((f) => f.verb === "arrange")) {
    const button = el("button", { type: "button", "data-action": "arrange" }, "arrange (free spot)");
    button.addEventListener("click", () => {
      const text = `arrange(${selected.object})`;
      cancelSelection();
      submit(text, "click");
    });
    box.append(button);
  }
  const cancel = el("button", { type: "button", "data-action": "cancel" }, "cancel");
  cancel.addEventListener("click", cancelSelection);
  box.append(cancel);
}

function cancelSelection() {
  selected = null;
  clearMarks();
  $("relations").hidden = true;
  $("relations").replaceChildren();
  setUpSelectionText();
}

function setUpSelectionText() {
  const examples = info.examples.join(" or ");
  $("selection").textContent = info.mode === "hand"
    ? `Drag an object in a view and let go where it should go, or type e.g. ${examples} `
      + "(X cm to the right, Y cm down in the top view)."
    : `Click an object, then a target object (and a relation) or a free spot (its cell); or type e.g. ${examples}.`;
}

// --- issuing -------------------------------------------------------------------------------------------

async function submit(text, via) {
  text = text.trim();
  if (!text) return;
  closeCompletion();
  const think = thinkTime(); // from the latest scene on screen (or the last answer) to this command
  ivePlay.submittedAt = performance.now();
  ivePlay.lastSkill = text;
  ivePlay.thinks.push(think);
  showErrors([]);
  $("outcome").textContent = `${text} \u2026`;
  $("outcome").className = "pending";
  const body = { text, known: positions.length, via };
  if (think !== null) body.think_ms = think;
  const answer = await postJSON("/api/skill", body);
  ivePlay.readyAt = performance.now();
  if (answer.errors) { showErrors(answer.errors); $("outcome").textContent = ""; return; }
  const reply = answer.reply;
  if (!reply.accepted) {
    showErrors(reply.errors);
    $("outcome").textContent = `\u2717 not understood, nothing was done: ${reply.errors.join("; ")}`;
    $("outcome").className = "bad";
    take(answer);
    return;
  }
  // Clear what was submitted, not what was typed since: the history can show this skill (a poll) before
  // its answer arrives, and a person may already be typing the next one.
  if ($("skill-input").value.trim() === text) $("skill-input").value = "";
  if (reply.dropped.length) showErrors([`not executed (an earlier skill failed, or the episode ended): ${reply.dropped.join("; ")}`]);
  follow = true;
  $("follow").checked = true;
  take(answer);
}

async function finish() {
  $("finish-confirm").hidden = true;
  const answer = await postJSON("/api/finish", {});
  if (answer.errors) { showErrors(answer.errors); return; }
  if (!answer.reply.accepted) { showErrors(answer.reply.errors); return; }
  take(answer);
  showEnd();
}

// --- completion of the paper's syntax ------------------------------------------------------------------

function completionOpen() {
  return !$("completions").hidden;
}

function closeCompletion() {
  $("completions").hidden = true;
  completion = { items: [], index: -1, start: 0, end: 0, navigated: false };
}

function suggestions(before) {
  // what may come at the end of `before`: a verb, or the argument of an open call
  const open = before.match(/([A-Za-z_]\w*)\s*\(([^()]*)$/);
  if (!open) {
    const word = before.match(/([A-Za-z_]\w*)$/);
    const prefix = word ? word[1].toLowerCase() : "";
    if (!prefix && !/(^|[;,]|\bthen|\band)\s*$/i.test(before)) return { start: before.length, items: [] };
    const verbs = [...new Set(info.forms.map((f) => f.verb))].filter((v) => v.startsWith(prefix));
    return { start: before.length - prefix.length, items: verbs.map((v) => ({ label: `${v}(`, insert: `${v}(` })) };
  }
  const verb = open[1].toLowerCase();
  const args = open[2].split(",");
  const index = args.length - 1;
  const typed = args[index].replace(/^\s+/, "");
  const start = before.length - typed.length;
  const done = args.slice(0, index).map((a) => a.trim().toLowerCase());
  const forms = info.forms.filter((f) => f.verb === verb && f.params.length > index && fits(f, done));
  const items = [];
  const seen = new Set();
  for (const form of forms) {
    const param = form.params[index];
    let values = [];
    if (param.kind === "object") values = info.objects.filter((o) => !done.includes(o.toLowerCase()));
    else if (param.kind === "choice") values = param.choices;
    else if (param.kind === "cell") values = info.cells;
    const last = index === form.params.length - 1;
    for (const value of values) {
      if (!value.toLowerCase().startsWith(typed.toLowerCase()) || seen.has(value)) continue;
      seen.add(value);
      const closes = forms.every((f) => !fits(f, [...done, value.toLowerCase()]) || f.params.length === index + 1);
      items.push({ label: value, insert: value + (last && closes ? ")" : ", ") });
    }
  }
  return { start, items: items.slice(0, 60) };
}

function fits(form, done) {
  // whether the arguments written so far can belong to this form
  return done.every((value, i) => {
    const param = form.params[i];
    if (!param) return false;
    if (param.kind === "object") return info.objects.some((o) => o.toLowerCase() === value);
    if (param.kind === "choice") return param.choices.some((c) => c.toLowerCase() === value);
    if (param.kind === "cell") return /^[a-e]\s*\d+$/.test(value);
    return true;
  });
}

function complete() {
  const input = $("skill-input");
  const before = input.value.slice(0, input.selectionStart);
  const { start, items } = suggestions(before);
  const list = $("completions");
  list.replaceChildren();
  if (!items.length || (items.length === 1 && before.slice(start) === items[0].insert)) { closeCompletion(); return; }
  completion = { items, index: 0, start, end: input.selectionStart, navigated: false };
  items.forEach((item, i) => {
    const option = el("li", { role: "option", "aria-selected": String(i === 0), "data-value": item.label }, item.label);
    option.addEventListener("mousedown", (event) => { event.preventDefault(); accept(i); });
    list.append(option);
  });
  list.hidden = false;
}

function keys(event) {
  if (!completionOpen()) return;
  const count = completion.items.length;
  if (event.key === "ArrowDown" || event.key === "ArrowUp") {
    event.preventDefault();
    completion.index = (completion.index + (event.key === "ArrowDown" ? 1 : count - 1)) % count;
    completion.navigated = true;
    [...$("completions").children].forEach((li, i) => li.setAttribute("aria-selected", String(i === completion.index)));
    $("completions").children[completion.index]?.scrollIntoView({ block: "nearest" });
  } else if (event.key === "Tab") {
    event.preventDefault();
    accept(completion.index);
  } else if (event.key === "Escape") {
    closeCompletion();
  }
}

function accept(index) {
  const item = completion.items[index];
  if (!item) return;
  const input = $("skill-input");
  const value = input.value;
  const after = value.slice(completion.end);
  input.value = value.slice(0, completion.start) + item.insert + after;
  const caret = completion.start + item.insert.length;
  input.setSelectionRange(caret, caret);
  input.focus();
  complete();
}

// --- drawing a scene graph -----------------------------------------------------------------------------

function drawGraph(svg, graph) {
  svg.replaceChildren();
  const defs = el("defs", {}, null, SVG);
  const marker = el("marker", { id: `${svg.id}-arrow`, viewBox: "0 0 10 10", refX: "10", refY: "5",
    markerWidth: "7", markerHeight: "7", orient: "auto-start-reverse" }, null, SVG);
  marker.append(el("path", { d: "M 0 0 L 10 5 L 0 10 z", fill: "#444" }, null, SVG));
  defs.append(marker);
  svg.append(defs);
  const nodes = graph.nodes.length ? graph.nodes : info.objects.slice().sort();
  const width = 320, height = 210, radius = 16;
  const cx = width / 2, cy = height / 2 - 6, ring = Math.min(cx, cy) - 26;
  const place = {};
  nodes.forEach((name, i) => {
    const angle = -Math.PI / 2 + (2 * Math.PI * i) / nodes.length;
    place[name] = { x: cx + ring * Math.cos(angle) * 1.35, y: cy + ring * Math.sin(angle) };
  });
  svg.dataset.edges = JSON.stringify(graph.edges.map((e) => e.join(" | ")));
  for (const [subject, relation, object] of graph.edges) {
    const a = place[subject], b = place[object];
    if (!a || !b) continue;
    const dx = b.x - a.x, dy = b.y - a.y, length = Math.hypot(dx, dy) || 1;
    const ux = dx / length, uy = dy / length;
    const near = relation === "Near";
    const group = el("g", { class: `edge${near ? " near" : ""}`, "data-relation": relation }, null, SVG);
    const line = el("line", { x1: a.x + ux * radius, y1: a.y + uy * radius, x2: b.x - ux * (radius + 2),
      y2: b.y - uy * (radius + 2) }, null, SVG);
    if (!near) line.setAttribute("marker-end", `url(#${svg.id}-arrow)`);
    group.append(line);
    group.append(el("text", { x: (a.x + b.x) / 2, y: (a.y + b.y) / 2 - 3 }, near ? "near" : relation === "Stacked On" ? "on" : relation, SVG));
    svg.append(group);
  }
  for (const name of nodes) {
    const { x, y } = place[name];
    const group = el("g", { class: "node", "data-node": name }, null, SVG);
    group.append(el("circle", { cx: x, cy: y, r: radius, fill: info.colours[name] || "#999" }, null, SVG));
    group.append(el("text", { x, y: y + radius + 11 }, name, SVG));
    svg.append(group);
  }
}

start().catch((error) => showErrors([`the page could not start: ${error.message}`]));
