// apc-gateway HMI: the fleet overview (every loop: liveliness, mode, health, alarms, values).
"use strict";

const rows = new Map();   // "site/loop" -> summary
const alarms = new Map(); // alarm id -> decorated event
const rowEls = new Map(); // "site/loop" -> its <tr> ("a-b"/"c" and "a"/"b-c" share an id)

function key(site, loop) { return `${site}/${loop}`; }

function values(y, ysp) {
  return Object.keys(y || {}).map((k) =>
    ysp && k in ysp ? `${k} ${APC.fmt(y[k], 2)} / ${APC.fmt(ysp[k], 2)}` : `${k} ${APC.fmt(y[k], 2)}`,
  ).join("   ");
}

function renderRow(s) {
  const id = key(s.site, s.loop);
  const tr = APC.el(
    "tr",
    { id: `row-${s.site}-${s.loop}`, class: s.alive ? "" : "gone", dataset: { loop: id, mode: s.mode || "", health: s.health, alarms: s.alarms } },
    APC.el("td", {}, APC.el("a", { href: `/loop/${encodeURIComponent(s.site)}/${encodeURIComponent(s.loop)}` }, id)),
    APC.el("td", { class: "alive" }, s.alive ? "alive" : "gone"),
    APC.el("td", {}, APC.el("span", { class: `badge mode mode-${s.mode}` }, s.mode || "-")),
    APC.el("td", { class: `health health-${s.health}`, title: s.health_reason || "" }, s.health + (s.health_reason ? `: ${s.health_reason}` : "")),
    APC.el("td", { class: "alarms" }, s.alarms ? APC.el("span", { class: `alarm-count ${s.alarm_severity || ""}` }, s.alarms) : "0"),
    APC.el("td", { class: "num" }, values(s.y, s.ysp)),
    APC.el("td", { class: "num" }, values(s.u)),
    APC.el("td", { class: "dim updated", dataset: { time: s.time || "" } }, APC.clock(s.time)),
  );
  const old = rowEls.get(id);
  rowEls.set(id, tr);
  if (old) old.replaceWith(tr);
  else {
    const body = document.querySelector("#fleet tbody");
    const after = [...body.children].find((r) => r.dataset.loop > id);
    body.insertBefore(tr, after || null);
  }
  document.getElementById("empty").hidden = rows.size > 0;
  document.getElementById("count").textContent = `${rows.size} loop${rows.size === 1 ? "" : "s"}`;
}

function onSummary(s) { rows.set(key(s.site, s.loop), s); renderRow(s); }

function renderAlarms() {
  const body = document.querySelector("#alarms tbody");
  const active = [...alarms.values()].filter((e) => e.alarm && !e.ack).sort((a, b) => b.time - a.time);
  body.replaceChildren(...active.map((e) => APC.el(
    "tr",
    { class: `alarm ${e.severity}`, dataset: { id: e.id } },
    APC.el("td", {}, APC.stamp(e.time)),
    APC.el("td", {}, APC.el("a", { href: `/loop/${encodeURIComponent(e.site)}/${encodeURIComponent(e.loop)}` }, `${e.site}/${e.loop}`)),
    APC.el("td", { class: `sev-${e.severity}` }, e.severity),
    APC.el("td", {}, e.kind),
    APC.el("td", {}, e.message),
    APC.el("td", {}, APC.can("operator") ? APC.el("button", { class: "act ack", onclick: () => APC.ackAlarms([e.id]) }, "Ack") : ""),
  )));
  document.getElementById("alarm-total").textContent = active.length ? `(${active.length})` : "(none)";
  const all = document.getElementById("ack-all");
  all.disabled = !APC.can("operator") || active.length === 0;
  all.onclick = () => APC.ackAlarms(active.map((e) => e.id).slice(0, 500));
}

function onEvent(e) { if (e.alarm) { alarms.set(e.id, e); renderAlarms(); } }

function onAck(a) {
  const e = alarms.get(a.id);
  if (e) { e.ack = { by: a.by, at: a.at }; renderAlarms(); }
}

async function main() {
  if (!(await APC.init("overview"))) return;
  APC.stream({}, { summary: onSummary, event: onEvent, ack: onAck });
  const fleet = await APC.get("/api/fleet");
  for (const s of fleet.loops) onSummary(s);
  for (const e of (await APC.get("/api/alarms")).alarms) if (!alarms.has(e.id)) alarms.set(e.id, e);
  renderAlarms();
  setInterval(() => {
    for (const td of document.querySelectorAll("td.updated")) {
      const t = Number(td.dataset.time);
      td.title = t ? `${(Date.now() / 1000 - t).toFixed(1)} s ago` : "";
    }
  }, 1000);
}

document.addEventListener("DOMContentLoaded", main);
