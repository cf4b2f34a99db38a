// apc-gateway HMI: the audit log (the loops' audit events and the HMI's own records).
"use strict";

let records = [];

function show(v) {
  if (v === null || v === undefined) return "";
  return typeof v === "object" ? JSON.stringify(v) : String(v);
}

function render() {
  const needle = document.getElementById("filter").value.trim().toLowerCase();
  const refused = document.getElementById("refused-only").checked;
  const list = records.filter((r) => (!refused || r.outcome === "refused")
    && (!needle || JSON.stringify(r).toLowerCase().includes(needle)));
  document.querySelector("#audit tbody").replaceChildren(...list.slice(0, 2000).map((r) => APC.el(
    "tr",
    { class: r.outcome === "refused" ? "alarm warning" : "", dataset: { kind: r.kind, outcome: r.outcome || "", who: r.who || "" } },
    APC.el("td", {}, APC.stamp(r.time)),
    APC.el("td", {}, r.site ? `${r.site}/${r.loop}` : "HMI"),
    APC.el("td", {}, r.kind),
    APC.el("td", {}, show(r.who)),
    APC.el("td", {}, show(r.what)),
    APC.el("td", { class: "num" }, show(r.old)),
    APC.el("td", { class: "num" }, show(r.new)),
    APC.el("td", {}, show(r.outcome)),
    APC.el("td", {}, show(r.reason)),
    APC.el("td", { class: "dim" }, r.source),
  )));
  document.getElementById("count").textContent = `${list.length} of ${records.length}`;
}

async function load() {
  const seconds = document.getElementById("window").value;
  records = (await APC.get(`/api/audit?seconds=${seconds}`)).records;
  render();
}

function onEvent(e) {
  if (e.audit) { records.unshift({ ...e.audit, source: "loop" }); render(); }
}

function onAudit(r) { records.unshift({ ...r, source: "hmi" }); render(); }

async function main() {
  if (!(await APC.init("audit"))) return;
  for (const id of ["filter", "refused-only"]) document.getElementById(id).addEventListener("input", render);
  document.getElementById("window").addEventListener("change", load);
  APC.stream({}, { event: onEvent, audit: onAudit });
  await load();
}

document.addEventListener("DOMContentLoaded", main);
