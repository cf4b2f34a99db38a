// apc-gateway HMI: one loop's faceplate (mode, CVs with setpoints and limits, MVs, trends,
// model health, events with acknowledgement). Every action is a POST that the HMI sends on
// the console path; the answer shown is the loop's own.
"use strict";

const [, , SITE, LOOP] = location.pathname.split("/").map(decodeURIComponent);
const BASE = `/api/loops/${encodeURIComponent(SITE)}/${encodeURIComponent(LOOP)}`;
const MODES = ["MONITOR", "MANUAL", "AUTO", "HOLD"];
const fp = { state: null, telemetry: null, events: new Map(), outputs: [], inputs: [], trends: {} };

function sig(kind, name) { return ((fp.state || {}).signals || {})[kind]?.[name] || {}; }

function setResult(id, res) {
  const o = APC.outcome(res);
  const el = document.getElementById(id);
  el.textContent = o.text;
  el.className = `result ${o.ok ? "ok" : "refused"}`;
}

async function command(path, body, resultId) {
  const el = document.getElementById(resultId);
  el.textContent = "sending...";
  el.className = "result";
  const res = await APC.post(`${BASE}/${path}`, body);
  setResult(resultId, res);
  return res;
}

// ------------------------------------------------------------------ building
function buildModes() {
  const allowed = ((fp.state || {}).commands || {}).allowed_modes || MODES;
  const enabled = ((fp.state || {}).commands || {}).enabled;
  const box = document.getElementById("modes");
  box.replaceChildren(...MODES.map((m) => APC.el("button", {
    class: "mode", id: `mode-${m}`, "data-mode": m,
    disabled: !APC.can("operator") || !enabled || !allowed.includes(m),
    title: !enabled ? "this loop takes no commands (telemetry.commands.enabled = false)" : "",
    onclick: () => command("mode", { mode: m }, "mode-result"),
  }, m)));
  if (!APC.can("operator")) box.append(APC.el("span", { class: "dim" }, "viewer: read only"));
}

function buildOutputs() {
  const box = document.getElementById("outputs");
  box.replaceChildren(...fp.outputs.map((name) => {
    const s = sig("outputs", name);
    const [lo, hi] = s.setpoint_range || s.range || [null, null];
    const lim = ((fp.state || {}).limits || {})[name] || [null, null];
    const can = APC.can("operator");
    const sp = APC.el("input", { type: "number", id: `sp-${name}`, step: "any", min: lo, max: hi, disabled: !can });
    const low = APC.el("input", { type: "number", id: `lo-${name}`, step: "any", placeholder: "none", disabled: !can });
    const high = APC.el("input", { type: "number", id: `hi-${name}`, step: "any", placeholder: "none", disabled: !can });
    if (lim[0] !== null) low.value = lim[0];
    if (lim[1] !== null) high.value = lim[1];
    const num = (el) => (el.value.trim() === "" ? null : Number(el.value));
    return APC.el("div", { class: "card", id: `cv-${name}` },
      APC.el("h3", {}, name, APC.el("span", { class: "dim", id: `q-${name}` }, "")),
      APC.el("div", {}, APC.el("span", { class: "big", id: `y-${name}` }, "-"), " ", s.unit || "",
        APC.el("span", { class: "dim" }, "  setpoint "), APC.el("b", { id: `ysp-${name}` }, "-")),
      APC.el("div", { class: "dim" }, `range [${s.range || "-"}], setpoint range [${lo}, ${hi}]`),
      APC.el("div", { class: "row" }, "Setpoint", sp,
        APC.el("button", { class: "act", id: `sp-apply-${name}`, disabled: !can,
          onclick: () => sp.value.trim() === "" ? APC.toast("enter a setpoint first")
            : command("setpoint", { output: name, value: Number(sp.value) }, `sp-result-${name}`) }, "Apply")),
      APC.el("div", { class: "result", id: `sp-result-${name}` }),
      APC.el("div", { class: "row" }, "Operator limits", low, high,
        APC.el("button", { class: "act", id: `lim-apply-${name}`, disabled: !can,
          onclick: () => command("limits", { output: name, low: num(low), high: num(high) }, `sp-result-${name}`) }, "Set")),
      APC.el("div", { class: "row" },
        APC.el("span", { class: "dim", id: `latched-${name}` }, ""),
        APC.el("button", { class: "act", id: `ackm-${name}`, disabled: !can, hidden: true,
          onclick: () => command("ack", { output: name }, `sp-result-${name}`) }, "Acknowledge measurement")),
    );
  }));
}

function buildInputs() {
  const box = document.getElementById("inputs");
  box.replaceChildren(...fp.inputs.map((name) => {
    const s = sig("inputs", name);
    return APC.el("div", { class: "card", id: `mv-${name}` },
      APC.el("h3", {}, name, APC.el("span", { class: "dim", id: `q-${name}` }, "")),
      APC.el("div", {}, APC.el("span", { class: "big", id: `u-${name}` }, "-"), " ", s.unit || ""),
      APC.el("div", { class: "dim" }, `range [${s.range || "-"}], rate ${s.rate_max ?? "-"} /s, safe ${s.safe ?? "-"}`));
  }));
}

function buildTrends() {
  const win = Number(document.getElementById("window").value);
  const cvs = [], mvs = [], model = [];
  fp.outputs.forEach((n, i) => {
    cvs.push({ key: `y:${n}`, label: n, color: PALETTE[i % 6] });
    cvs.push({ key: `ysp:${n}`, label: `${n} sp`, color: PALETTE[i % 6], dash: [6, 4] });
    model.push({ key: `e:${n}`, label: `e ${n}`, color: PALETTE[i % 6] });
    model.push({ key: `n:${n}`, label: `noise ${n}`, color: PALETTE[i % 6], dash: [2, 3], width: 1 });
  });
  fp.inputs.forEach((n, i) => mvs.push({ key: `u:${n}`, label: n, color: PALETTE[(i + 2) % 6] }));
  fp.trends.cv = new Trend(document.getElementById("cv-trend"), { window: win, series: cvs, unit: sig("outputs", fp.outputs[0]).unit });
  fp.trends.mv = new Trend(document.getElementById("mv-trend"), { window: win, series: mvs, unit: sig("inputs", fp.inputs[0]).unit });
  fp.trends.model = new Trend(document.getElementById("model-trend"), { window: win, series: model });
  setLimitLines();
}

function setLimitLines() {
  if (!fp.trends.cv) return;
  const lines = [];
  fp.outputs.forEach((n, i) => {
    const lim = ((fp.state || {}).limits || {})[n] || [];
    if (lim[0] !== null && lim[0] !== undefined) lines.push({ value: lim[0], color: PALETTE[i % 6], label: `${n} low limit` });
    if (lim[1] !== null && lim[1] !== undefined) lines.push({ value: lim[1], color: PALETTE[i % 6], label: `${n} high limit` });
  });
  fp.trends.cv.setLines(lines);
  const mv = [];
  fp.inputs.forEach((n) => {
    const r = sig("inputs", n).range;
    if (r) { mv.push({ value: r[0], color: "#9aa3ad" }); mv.push({ value: r[1], color: "#9aa3ad", label: `${n} range` }); }
  });
  fp.trends.mv.setLines(mv);
}

function pushPoint(p) {
  const cv = {}, mv = {}, md = {};
  for (const n of fp.outputs) {
    cv[`y:${n}`] = (p.y || {})[n]; cv[`ysp:${n}`] = (p.ysp || {})[n];
    md[`e:${n}`] = (p.prediction_error || {})[n]; md[`n:${n}`] = (p.noise_std || {})[n];
  }
  for (const n of fp.inputs) mv[`u:${n}`] = (p.u || {})[n];
  fp.trends.cv.push(p.time, cv);
  fp.trends.mv.push(p.time, mv);
  fp.trends.model.push(p.time, md);
}

// ----------------------------------------------------------------- updating
function showMode(mode) {
  const m = document.getElementById("mode");
  m.textContent = mode || "-";
  m.className = `badge mode-${mode}`;
  m.dataset.mode = mode || "";
  for (const b of document.querySelectorAll("button.mode")) b.classList.toggle("active", b.dataset.mode === mode);
}

function onTelemetry(t) {
  fp.telemetry = t;
  showMode(t.mode);
  for (const n of fp.outputs) {
    const y = document.getElementById(`y-${n}`), sp = document.getElementById(`ysp-${n}`);
    if (y) { y.textContent = APC.fmt((t.y || {})[n]); y.dataset.value = (t.y || {})[n]; }
    if (sp) { sp.textContent = APC.fmt((t.ysp || {})[n]); sp.dataset.value = (t.ysp || {})[n]; }
  }
  for (const n of fp.inputs) {
    const u = document.getElementById(`u-${n}`);
    if (u) { u.textContent = APC.fmt((t.u || {})[n]); u.dataset.value = (t.u || {})[n]; }
  }
  for (const [n, q] of Object.entries(t.quality || {})) {
    const el = document.getElementById(`q-${n}`);
    if (el) { el.textContent = q === "GOOD" ? "" : q; el.className = q === "GOOD" ? "dim" : "health-bad"; }
  }
  pushPoint(t);
  window.lastTelemetryAt = performance.timeOrigin + performance.now();
  window.lastTelemetry = t;
  showModel();
}

function showModel() {
  const st = fp.state || {}, t = fp.telemetry || {}, d = st.diagnostics || {};
  const per = (o) => fp.outputs.map((n) => `${n} ${APC.fmt((o || {})[n], 4)}`).join(", ");
  const rows = [
    ["prediction error", per(t.prediction_error)],
    ["noise estimate (std)", per(t.noise_std)],
    ["trace(P)", APC.fmt(t.trace_p ?? d.trace_p, 3)],
    ["covariance resets", t.resets ?? d.resets ?? "-"],
    ["adapting", d.adapted === undefined ? "-" : d.adapted ? "yes" : "no"],
    ["law", d.law_status || "-"],
    ["rcond(H)", APC.fmt(d.h_rcond, 3)],
    ["cycle latency", `${APC.fmt(t.latency_ms ?? st.latency_ms, 2)} ms`],
    ["overruns / missed", `${st.overruns ?? "-"} / ${st.missed ?? "-"}`],
  ];
  document.getElementById("model").replaceChildren(...rows.flatMap(([k, v]) => [APC.el("dt", {}, k), APC.el("dd", {}, v)]));
  document.getElementById("reset-cov").disabled = !APC.can("engineer") || !(st.commands || {}).enabled;
}

function onState(msg) {
  const first = !fp.state;
  fp.state = msg.state || fp.state;
  if (!fp.state) return;
  const outs = Object.keys(fp.state.signals?.outputs || fp.state.y || {});
  const ins = Object.keys(fp.state.signals?.inputs || fp.state.u || {});
  if (first || outs.join() !== fp.outputs.join() || ins.join() !== fp.inputs.join()) {
    fp.outputs = outs; fp.inputs = ins;
    buildModes(); buildOutputs(); buildInputs();
    if (!fp.trends.cv) { buildTrends(); loadHistory(); }
  }
  setLimitLines();
  for (const n of fp.outputs) {
    const latched = (fp.state.latched || {})[n];
    const el = document.getElementById(`latched-${n}`), b = document.getElementById(`ackm-${n}`);
    if (el) el.textContent = latched ? `latched: ${latched}` : "";
    if (b) b.hidden = !latched;
  }
  if (!fp.telemetry) showMode(fp.state.mode);
  showModel();
}

function showHealth(s) {
  const h = document.getElementById("health");
  h.textContent = s.health + (s.health_reason ? `: ${s.health_reason}` : "");
  h.className = `health health-${s.health}`;
  document.getElementById("alive").textContent = s.alive ? "alive" : "gone";
}

function renderEvents() {
  const only = document.getElementById("only-alarms").checked;
  const list = [...fp.events.values()].filter((e) => !only || e.alarm).sort((a, b) => b.time - a.time).slice(0, 300);
  const can = APC.can("operator");
  document.querySelector("#events tbody").replaceChildren(...list.map((e) => APC.el("tr",
    { class: e.alarm ? (e.ack ? "acked" : `alarm ${e.severity}`) : "", dataset: { id: e.id, kind: e.kind } },
    APC.el("td", {}, APC.stamp(e.time)),
    APC.el("td", { class: `sev-${e.severity}` }, e.severity),
    APC.el("td", {}, e.kind),
    APC.el("td", {}, e.message),
    APC.el("td", {}, !e.alarm ? "" : e.ack ? `acknowledged by ${e.ack.by} ${APC.clock(e.ack.at)}`
      : can ? APC.el("button", { class: "act ack", onclick: () => APC.ackAlarms([e.id]) }, "Ack") : "active"),
  )));
  const active = [...fp.events.values()].filter((e) => e.alarm && !e.ack);
  const all = document.getElementById("ack-all");
  all.disabled = !can || active.length === 0;
  all.onclick = () => APC.ackAlarms(active.map((e) => e.id).slice(0, 500));
}

function onEvent(e) { fp.events.set(e.id, e); renderEvents(); }
function onAck(a) { const e = fp.events.get(a.id); if (e) { e.ack = { by: a.by, at: a.at }; renderEvents(); } }

async function loadHistory() {
  const win = Number(document.getElementById("window").value);
  try {
    const h = await APC.get(`${BASE}/history?seconds=${win}`);
    document.getElementById("history-source").textContent = `history: ${h.source}`;
    for (const t of Object.values(fp.trends)) { t.clear(); t.setWindow(win); }
    for (const p of h.points) pushPoint(p);
    if (fp.telemetry) pushPoint(fp.telemetry);
  } catch (err) {
    document.getElementById("history-source").textContent = `history unavailable: ${err.message}`;
  }
}

async function main() {
  if (!(await APC.init("faceplate"))) return;
  document.getElementById("title").textContent = `${SITE}/${LOOP}`;
  document.title = `apc-gateway HMI: ${SITE}/${LOOP}`;
  document.getElementById("window").addEventListener("change", loadHistory);
  document.getElementById("only-alarms").addEventListener("change", renderEvents);
  document.getElementById("reset-cov").addEventListener("click", () => command("reset-covariance", {}, "model-result"));
  APC.stream({ site: SITE, loop: LOOP }, {
    telemetry: (t) => { if (fp.trends.cv) onTelemetry(t); else fp.telemetry = t; },
    state: onState, event: onEvent, ack: onAck, summary: showHealth,
    alive: (a) => { document.getElementById("alive").textContent = a.alive ? "alive" : "gone"; },
  });
  try {
    const d = await APC.get(BASE);
    showHealth(d.summary);
    if (d.state) onState({ state: d.state });
    if (d.telemetry && fp.trends.cv) onTelemetry(d.telemetry);
    for (const e of d.events) fp.events.set(e.id, e);
    renderEvents();
  } catch (err) {
    document.getElementById("health").textContent = err.message;
  }
}

document.addEventListener("DOMContentLoaded", main);
