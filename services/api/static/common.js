// ctx dashboard: helpers shared by every page (plain JavaScript, no build step).
"use strict";

const ctx = (() => {
  const ACTIVE = new Set(["queued", "running"]);
  const TOKEN_KEYS = { api: "ctx.token.api", policy: "ctx.token.policy" };
  const TOKEN_NAMES = { api: "CTX_API_TOKEN", policy: "CTX_POLICY_TOKEN" };

  class ApiError extends Error {
    constructor(status, detail) {
      super(detail);
      this.status = status;
    }
  }

  // el("td", {class: "num", title: "..."}, child, "text", ...): text is never parsed as HTML.
  function el(tag, attrs = {}, ...children) {
    const node = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs)) {
      if (v === null || v === undefined || v === false) continue;
      if (k === "class") node.className = v;
      else if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
      else node.setAttribute(k, v === true ? "" : String(v));
    }
    for (const c of children.flat()) {
      if (c === null || c === undefined) continue;
      node.append(c instanceof Node ? c : document.createTextNode(String(c)));
    }
    return node;
  }

  function tokenDialog() {
    let dlg = document.getElementById("token-dialog");
    if (dlg) return dlg;
    dlg = el("dialog", { id: "token-dialog" },
      el("form", { method: "dialog" },
        el("p", { class: "msg" }),
        el("label", {}, el("span", { class: "which muted" }),
          el("input", { type: "password", name: "token", id: "token-input",
                        autocomplete: "off", required: true })),
        el("menu", {},
          el("button", { value: "cancel", type: "submit", formnovalidate: true }, "Cancel"),
          el("button", { value: "ok", type: "submit", class: "primary", id: "token-ok" },
             "Use token"))));
    document.body.append(dlg);
    return dlg;
  }

  // Ask for a bearer token in a modal; resolves to the token, or null when cancelled.
  function askToken(kind, message) {
    const dlg = tokenDialog();
    const input = dlg.querySelector("input");
    dlg.querySelector(".msg").textContent = message;
    dlg.querySelector(".which").textContent = `Bearer token (${TOKEN_NAMES[kind]})`;
    input.value = "";
    dlg.returnValue = "";
    return new Promise((resolve) => {
      dlg.addEventListener("close", () => {
        resolve(dlg.returnValue === "ok" && input.value ? input.value : null);
      }, { once: true });
      dlg.showModal();
      input.focus();
    });
  }

  // fetch() a JSON endpoint. auth: "api" (write endpoints) or "policy" (/policy) sends the
  // stored bearer token and asks for one on a 401; errors throw ApiError with the detail.
  async function api(path, { method = "GET", body, auth = null } = {}) {
    const key = auth && TOKEN_KEYS[auth];
    for (let attempt = 0; ; attempt++) {
      const headers = { Accept: "application/json" };
      const token = key && sessionStorage.getItem(key);
      if (token) headers.Authorization = `Bearer ${token}`;
      if (body !== undefined) headers["Content-Type"] = "application/json";
      const resp = await fetch(path, {
        method, headers, body: body === undefined ? undefined : JSON.stringify(body),
      });
      let data = null;
      try { data = await resp.json(); } catch (_) { data = null; }
      if (resp.status === 401 && key && attempt < 3) {
        sessionStorage.removeItem(key);
        const asked = await askToken(auth, token
          ? "That token was refused. Enter the right one."
          : "This server requires a token for this action.");
        if (!asked) throw new ApiError(401, "a token is required (cancelled)");
        sessionStorage.setItem(key, asked);
        continue;
      }
      if (!resp.ok) {
        const detail = data && data.detail ? data.detail : resp.statusText;
        throw new ApiError(resp.status, typeof detail === "string" ? detail
          : JSON.stringify(detail));
      }
      return data;
    }
  }

  function fmt(v, digits = 4) {
    if (v === null || v === undefined || Number.isNaN(v)) return "—";
    if (typeof v !== "number") return String(v);
    if (v !== 0 && (Math.abs(v) >= 1e5 || Math.abs(v) < 1e-3)) return v.toExponential(digits - 1);
    return Number(v.toPrecision(digits)).toString();
  }

  function fmtDate(iso) {
    if (!iso) return "—";
    const d = new Date(iso);
    return d.toLocaleString(undefined, { year: "numeric", month: "2-digit", day: "2-digit",
                                         hour: "2-digit", minute: "2-digit", second: "2-digit" });
  }

  function fmtPoint(obj) {
    return Object.entries(obj || {}).map(([k, v]) => `${k}=${fmt(v)}`).join(", ");
  }

  function badge(status) {
    return el("span", { class: `badge status-${status}`, "data-status": status }, status);
  }

  function bar(label, done, total) {
    const pct = total > 0 ? Math.min(100, (100 * done) / total) : 0;
    return el("div", { class: "bar", title: `${label} ${done} of ${total}` },
      el("div", { class: "track" }, el("div", { class: "fill", style: `width:${pct}%` })),
      el("span", { class: "label" }, `${label} ${done}/${total}`));
  }

  // The study id of a /ui/studies/{id}[/try] page.
  function studyId() {
    const m = location.pathname.match(/\/ui\/studies\/([^/]+)/);
    return m ? decodeURIComponent(m[1]) : null;
  }

  // Call step() now and again: every fastMs while it returns true, every slowMs otherwise.
  function poll(step, fastMs = 2000, slowMs = 15000) {
    let timer = null;
    const run = async () => {
      clearTimeout(timer);
      let active = false;
      try {
        active = await step();
        showError(null);
      } catch (err) {
        showError(err.message || String(err));
      }
      timer = setTimeout(run, active ? fastMs : slowMs);
    };
    run();
    return run;  // call it to refresh at once
  }

  function showError(message) {
    const box = document.getElementById("error");
    if (!box) return;
    box.hidden = !message;
    box.textContent = message || "";
  }

  function stamp() {
    const node = document.getElementById("updated");
    if (node) node.textContent = `updated ${new Date().toLocaleTimeString()}`;
  }

  return { ACTIVE, ApiError, api, askToken, bar, badge, el, fmt, fmtDate, fmtPoint, poll,
           showError, stamp, studyId };
})();
