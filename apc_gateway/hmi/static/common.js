// apc-gateway HMI: what every page shares (session, header, requests, the live stream).
"use strict";

const ROLES = ["viewer", "operator", "engineer"];

const APC = {
  session: null,

  // The session (user, role, CSRF token); to the login page without one.
  async init(here) {
    const r = await fetch("/api/session", { credentials: "same-origin" });
    if (r.status === 401) {
      location.href = "/login?next=" + encodeURIComponent(location.pathname);
      return null;
    }
    this.session = await r.json();
    this.header(here);
    this.setFabric(this.session.fabric);
    return this.session;
  },

  can(role) {
    return !!this.session && ROLES.indexOf(this.session.role) >= ROLES.indexOf(role);
  },

  header(here) {
    const bar = document.getElementById("bar");
    bar.replaceChildren(
      this.el("span", { class: "brand" }, "apc-gateway HMI"),
      this.el("a", { href: "/", class: here === "overview" ? "here" : "" }, "Overview"),
      this.el("a", { href: "/audit", class: here === "audit" ? "here" : "" }, "Audit log"),
      this.el("span", { id: "fabric" }, ""),
      this.el("span", { class: "spacer" }),
      this.el("span", { id: "whoami" }, `${this.session.user} (${this.session.role})`),
      this.el(
        "form",
        { method: "post", action: "/logout" },
        this.el("input", { type: "hidden", name: "csrf", value: this.session.csrf }),
        this.el("button", { type: "submit", id: "logout" }, "Log out"),
      ),
    );
  },

  setFabric(status) {
    const f = document.getElementById("fabric");
    if (!f) return;
    f.textContent = status === "connected" ? "fabric connected" : `fabric ${status}`;
    f.className = status === "connected" ? "connected" : "down";
  },

  // A JSON POST with the session's CSRF token: {status, data}.
  async post(url, body) {
    const r = await fetch(url, {
      method: "POST",
      credentials: "same-origin",
      headers: { "Content-Type": "application/json", "X-CSRF-Token": this.session.csrf },
      body: JSON.stringify(body || {}),
    });
    let data = {};
    try { data = await r.json(); } catch (e) { data = { error: `HTTP ${r.status}` }; }
    if (r.status === 401) location.href = "/login?next=" + encodeURIComponent(location.pathname);
    return { status: r.status, data };
  },

  async get(url) {
    const r = await fetch(url, { credentials: "same-origin" });
    if (r.status === 401) {
      location.href = "/login?next=" + encodeURIComponent(location.pathname);
      throw new Error("not logged in");
    }
    const data = await r.json();
    if (!r.ok) throw new Error(data.error || `HTTP ${r.status}`);
    return data;
  },

  // Server-Sent Events: handlers by message kind; reconnects by itself.
  stream(params, handlers) {
    const q = new URLSearchParams(params || {}).toString();
    const es = new EventSource("/api/stream" + (q ? "?" + q : ""));
    for (const [kind, fn] of Object.entries(handlers)) {
      es.addEventListener(kind, (e) => fn(JSON.parse(e.data), e));
    }
    es.addEventListener("fabric", (e) => this.setFabric(JSON.parse(e.data).status));
    es.addEventListener("end", () => { es.close(); location.reload(); });
    es.onerror = () => this.setFabric("stream interrupted: reconnecting");
    es.onopen = () => this.setFabric(this.session.fabric === "connected" ? "connected" : this.session.fabric);
    return es;
  },

  el(tag, attrs, ...children) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (v === null || v === undefined || v === false) continue;
      if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
      else if (k === "dataset") Object.assign(e.dataset, v);
      else e.setAttribute(k, v === true ? "" : String(v));
    }
    for (const c of children.flat()) {
      if (c === null || c === undefined) continue;
      e.append(c instanceof Node ? c : document.createTextNode(String(c)));
    }
    return e;
  },

  fmt(v, digits) {
    if (v === null || v === undefined || Number.isNaN(v)) return "-";
    if (typeof v !== "number") return String(v);
    const d = digits === undefined ? 3 : digits;
    return Math.abs(v) >= 1e4 || (v !== 0 && Math.abs(v) < 1e-3) ? v.toExponential(2) : v.toFixed(d);
  },

  clock(t) {
    if (!t) return "-";
    const d = new Date(t * 1000);
    return d.toLocaleTimeString([], { hour12: false });
  },

  stamp(t) {
    if (!t) return "-";
    const d = new Date(t * 1000);
    return d.toLocaleDateString([], { month: "2-digit", day: "2-digit" }) + " " + this.clock(t);
  },

  toast(message) {
    let t = document.getElementById("toast");
    if (!t) { t = this.el("div", { id: "toast" }); document.body.append(t); }
    t.textContent = message;
    t.classList.add("show");
    clearTimeout(this._toast);
    this._toast = setTimeout(() => t.classList.remove("show"), 5000);
  },

  // One line for a command's answer (the loop's outcome).
  outcome(res) {
    if (res.status !== 200) return { ok: false, text: `refused: ${res.data.error || "HTTP " + res.status}` };
    const d = res.data;
    const ok = d.outcome === "applied";
    return { ok, text: `${ok ? "applied" : (d.outcome || "").toUpperCase()}: ${d.reason || ""}` };
  },

  // Acknowledge alarms by id.
  async ackAlarms(ids) {
    const res = await this.post("/api/alarms/ack", { ids });
    if (res.status !== 200) this.toast(`acknowledgement refused: ${res.data.error || JSON.stringify(res.data.skipped)}`);
    return res;
  },
};
