// loopwatch web: what the three pages share (no framework, no external script).
"use strict";

const lw = {
  info: null,

  // an element with attributes and children; text children are text nodes (never parsed as HTML)
  el(tag, attrs, ...children) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (v === null || v === undefined || v === false) continue;
      if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
      else if (k === "cls") e.className = v;
      else e.setAttribute(k, v === true ? "" : v);
    }
    for (const c of children.flat()) {
      if (c === null || c === undefined) continue;
      e.append(c instanceof Node ? c : document.createTextNode(String(c)));
    }
    return e;
  },

  async get(url) {
    const r = await fetch(url, {cache: "no-store"});
    const body = await r.json();
    if (!r.ok) throw new Error(body.error || r.statusText);
    return body;
  },

  async post(url) {
    // the header a cross-site page cannot send without a preflight the server never grants
    const r = await fetch(url, {method: "POST", headers: {"X-Loopwatch-Command": "loopwatch"}});
    const body = await r.json();
    if (!r.ok) throw new Error(body.error || r.statusText);
    return body;
  },

  // fn (async) run one at a time: a call while one is under way makes one more run after it,
  // so that no update is lost and none piles up
  serialized(fn) {
    let running = false, again = false;
    const run = async () => {
      if (running) { again = true; return; }
      running = true;
      again = false;
      try { await fn(); } finally { running = false; if (again) run(); }
    };
    return run;
  },

  num(v, digits = 2) {
    return typeof v === "number" && isFinite(v) ? v.toFixed(digits) : "-";
  },

  when(epoch) {
    return epoch ? new Date(epoch * 1000).toLocaleTimeString() : "-";
  },

  badge(text, cls) {
    return lw.el("span", {cls: "badge " + (cls || text)}, text);
  },

  loopLink(loop) {
    return lw.el("a", {href: "/loop/" + loop}, loop);
  },

  // the page header: navigation, the server's role, the event stream's state
  async header(here) {
    const nav = [["/", "Bad actors"], ["/alarms", "Alarms"], ["/metrics", "Metrics"]];
    const h = lw.el("header", {},
      lw.el("span", {cls: "brand"}, "loopwatch"),
      nav.map(([href, text]) => lw.el("a", {href, cls: href === here ? "here" : null}, text)),
      lw.el("span", {cls: "role", id: "role"}, ""),
      lw.el("span", {cls: "conn", id: "conn"}, "connecting"));
    document.body.prepend(h);
    lw.info = await lw.get("/api/info");
    document.getElementById("role").textContent = "role: " + (lw.info.role || "open site") +
      (lw.info.read_only ? " (read-only)" : " (may acknowledge and shelve)");
    return lw.info;
  },

  // the server-sent event stream; handlers by event name (alarm, event, tick)
  events(handlers) {
    const conn = () => document.getElementById("conn");
    const source = new EventSource("/api/events");
    source.onopen = () => { if (conn()) conn().textContent = "live"; };
    source.onerror = () => { if (conn()) conn().textContent = "reconnecting"; };
    for (const [name, fn] of Object.entries(handlers)) {
      source.addEventListener(name, (e) => fn(JSON.parse(e.data)));
    }
    return source;
  },

  // acknowledge, shelve and unshelve buttons of one alarm (disabled on a read-only server)
  commandButtons(loop, test, row, done) {
    const off = lw.info && lw.info.read_only;
    const title = off ? "read-only server: its Zenoh identity may not command" : null;
    const send = async (command, extra) => {
      try {
        await lw.post(`/api/command/${command}/${loop}?test=${test}${extra || ""}`);
        done(null);
      } catch (err) {
        done(err);
      }
    };
    const minutes = lw.el("select", {cls: "minutes", disabled: off, "aria-label": "shelve minutes"},
      [15, 30, 60, 240, 480].map((m) => lw.el("option", {value: m, selected: m === 60}, m + " min")));
    return [
      lw.el("button", {cls: "cmd ack", disabled: off || !row.active || row.acknowledged, title,
                       onclick: () => send("ack")}, "Acknowledge"),
      " ", minutes, " ",
      lw.el("button", {cls: "cmd shelve", disabled: off, title,
                       onclick: () => send("shelve", "&minutes=" + minutes.value)}, "Shelve"),
      " ",
      lw.el("button", {cls: "cmd unshelve", disabled: off || !row.shelved_until, title,
                       onclick: () => send("unshelve")}, "Unshelve"),
    ];
  },
};
