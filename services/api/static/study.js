// ctx dashboard, one study: progress, policy heat maps, convergence, solutions, evaluations,
// lifecycle buttons. Refreshed every 2 s while the study is queued or running.
"use strict";

(() => {
  const { el, fmt } = ctx;
  const id = ctx.studyId();
  const base = `/studies/${encodeURIComponent(id)}`;
  const PAGE = 10;
  const FETCH = 1000;
  const PLOT_CONFIG = { responsive: true, displaylogo: false };
  const state = { study: null, evals: [], count: 0, page: 0, policyVersion: -1 };

  // -- summary and lifecycle ---------------------------------------------------------------
  function dims(list) {
    return list.map((d) => `${d.name} ∈ [${fmt(d.low)}, ${fmt(d.high)}]`).join(", ");
  }

  function renderSummary(s) {
    state.study = s;
    const spec = s.spec;
    document.title = `ctx · ${s.name}`;
    document.getElementById("name").textContent = s.name;
    document.getElementById("status").replaceChildren(ctx.badge(s.status));
    const facts = [
      ["id", el("code", {}, s.id)],
      ["objective", `${spec.objective.name} (${spec.objective.simulations} ` +
                    `simulation${spec.objective.simulations === 1 ? "" : "s"} per J)`],
      ["sense", spec.sense],
      ["contexts θ", dims(spec.contexts)],
      ["variables z", dims(spec.variables)],
      ["loops", `outer ${spec.outer.iterations} (${spec.outer.sampling}), ` +
                `inner ${spec.inner.iterations} (+${spec.inner.initial} initial)`],
      ["created", ctx.fmtDate(s.created_at)],
      ["started", ctx.fmtDate(s.started_at)],
      ["finished", ctx.fmtDate(s.finished_at)],
      ["policy version", String(s.policy_version)],
      ["best J", s.best_value === null ? "—" : fmt(s.best_value, 6)],
    ];
    if (s.error) facts.push(["error", el("span", { class: "error" }, s.error)]);
    document.getElementById("facts").replaceChildren(
      ...facts.flatMap(([k, v]) => [el("dt", {}, k), el("dd", {}, v)]));
    const p = s.progress;
    document.getElementById("progress").replaceChildren(
      ctx.bar("outer j", p.outer, p.outer_total), ctx.bar("inner k", p.inner, p.inner_total),
      ctx.bar("evaluations", p.evaluations, p.evaluations_total),
      ctx.bar("runs", p.simulations, p.simulations_total));
    document.getElementById("pause").disabled = !ctx.ACTIVE.has(s.status);
    document.getElementById("resume").disabled = s.status !== "paused";
    document.getElementById("cancel").disabled =
      !(ctx.ACTIVE.has(s.status) || s.status === "paused");
  }

  async function lifecycle(action) {
    const msg = document.getElementById("action-msg");
    if (action === "cancel" && !window.confirm("Cancel this study? It cannot be resumed.")) {
      return;
    }
    msg.textContent = `${action}…`;
    try {
      const s = await ctx.api(`${base}/${action}`, { method: "POST", auth: "api" });
      renderSummary(s);
      msg.textContent = `${action}: now ${s.status}`;
      refreshNow();
    } catch (err) {
      msg.textContent = `${action} refused: ${err.message}`;
    }
  }

  // -- evaluations: fetched incrementally (only those not yet final are fetched again) ------
  async function loadEvaluations() {
    let settled = state.evals.findIndex((e) => e.status === "running");
    if (settled < 0) settled = state.evals.length;
    const fresh = [];
    for (let offset = settled; ; offset += FETCH) {
      const page = await ctx.api(`${base}/evaluations?limit=${FETCH}&offset=${offset}`);
      fresh.push(...page.data);
      state.count = page.count;
      if (page.data.length < FETCH || offset + page.data.length >= page.count) break;
    }
    state.evals = state.evals.slice(0, settled).concat(fresh);
  }

  function renderConvergence() {
    const minimize = state.study.spec.sense !== "maximize";
    const pts = state.evals.map((e, i) => ({ e, i: i + 1 })).filter(({ e }) => e.value !== null);
    // best so far within each outer iteration (each has its own context θ_j); gaps between
    const bestX = [];
    const bestY = [];
    let best = null;
    pts.forEach(({ e, i }, n) => {
      if (n > 0 && pts[n - 1].e.outer !== e.outer) {
        bestX.push(null);
        bestY.push(null);
        best = null;
      }
      best = best === null ? e.value : (minimize ? Math.min(best, e.value) : Math.max(best, e.value));
      bestX.push(i);
      bestY.push(best);
    });
    const outers = pts.map(({ e }) => e.outer + 1);
    const traces = [{
      type: "scatter", mode: "markers", name: "J(z, θ)",
      x: pts.map((p) => p.i), y: pts.map(({ e }) => e.value),
      text: pts.map(({ e }) => `j=${e.outer + 1} k=${e.inner + 1} (${e.kind})<br>` +
        `θ: ${ctx.fmtPoint(e.context)}<br>z: ${ctx.fmtPoint(e.variables)}`),
      hovertemplate: "#%{x}: J=%{y:.5g}<br>%{text}<extra></extra>",
      marker: { color: outers, colorscale: "Viridis", size: 8, cmin: 1,
                cmax: Math.max(2, state.study.progress.outer_total),
                colorbar: { title: { text: "outer j" }, thickness: 12 } },
    }, {
      type: "scatter", mode: "lines", name: `best so far in θ_j (${minimize ? "min" : "max"})`,
      x: bestX, y: bestY, line: { color: "#c53030", shape: "hv", width: 1.5 },
      hoverinfo: "skip",
    }];
    const layout = {
      height: 340, margin: { l: 60, r: 20, t: 10, b: 45 },
      xaxis: { title: { text: "evaluation" } }, yaxis: { title: { text: "J" } },
      legend: { orientation: "h", y: 1.08 },
    };
    Plotly.react("convergence", traces, layout, PLOT_CONFIG);
  }

  function renderEvaluationsTable() {
    const n = state.evals.length;
    const pages = Math.max(1, Math.ceil(n / PAGE));
    state.page = Math.min(state.page, pages - 1);
    const rows = state.evals.slice(state.page * PAGE, (state.page + 1) * PAGE);
    const first = state.page * PAGE;
    const metricNames = [...new Set(rows.flatMap((e) => Object.keys(e.metrics || {})))]
      .filter((m) => m !== "value").sort();
    const head = ["#", "j", "k", "kind", "context θ", "variables z", "J", ...metricNames,
                  "status", "runs", "seconds", "worker"];
    const numeric = new Set(["#", "j", "k", "J", "runs", "seconds", ...metricNames]);
    document.querySelector("#evaluations thead").replaceChildren(
      el("tr", {}, head.map((h) => el("th", { class: numeric.has(h) ? "num" : null }, h))));
    document.querySelector("#evaluations tbody").replaceChildren(...rows.map((e, i) => {
      const metricCells = metricNames.map((m) => {
        const s = e.metrics && e.metrics[m];
        return el("td", { class: "num", title: s ? `min ${fmt(s.min)}, max ${fmt(s.max)}` : null },
          s ? fmt(s.mean) : "—");
      });
      return el("tr", {},
        el("td", { class: "num" }, first + i + 1), el("td", { class: "num" }, e.outer + 1),
        el("td", { class: "num" }, e.inner + 1), el("td", {}, e.kind),
        el("td", {}, ctx.fmtPoint(e.context)), el("td", {}, ctx.fmtPoint(e.variables)),
        el("td", { class: "num", title: e.error }, fmt(e.value, 6)), metricCells,
        el("td", {}, e.status), el("td", { class: "num" }, e.runs),
        el("td", { class: "num" }, e.seconds === null ? "—" : e.seconds.toFixed(2)),
        el("td", {}, (e.workers || []).join(", ")));
    }));
    document.getElementById("evaluations-count").textContent = `(${state.count})`;
    document.getElementById("page-info").textContent = n
      ? `${first + 1}–${first + rows.length} of ${n} · page ${state.page + 1}/${pages}` : "none yet";
    document.getElementById("prev").disabled = state.page === 0;
    document.getElementById("next").disabled = state.page >= pages - 1;
  }

  // -- policy and solutions (fetched again only when the policy version changes) -----------
  async function loadPolicy(version) {
    const note = document.getElementById("policy-note");
    const box = document.getElementById("policy-plots");
    if (version === 0) {
      note.textContent = "— no policy yet (the first outer iteration has not finished)";
      box.replaceChildren();
      state.policyVersion = 0;
      return;
    }
    const grid = await ctx.api(`${base}/policy/grid?n=41`);
    const fixed = ctx.fmtPoint(grid.fixed);
    note.textContent = `— version ${grid.policy_version}, mean μ_s(θ) of each variable` +
      (fixed ? `; other contexts fixed at ${fixed}` : "");
    // every div first, so that each plot is sized in its final grid cell
    const divs = grid.variables.map((v, i) => document.getElementById(`policy-${i}`) ||
      box.appendChild(el("div", { class: "plot", id: `policy-${i}`, "data-variable": v.name })));
    grid.variables.forEach((v, i) => ctxPolicy.plot(divs[i], grid, i));
    state.policyVersion = grid.policy_version;
  }

  async function loadSolutions() {
    const sols = await ctx.api(`${base}/solutions`);
    const spec = state.study.spec;
    const ctxNames = spec.contexts.map((c) => c.name);
    const varNames = spec.variables.map((v) => v.name);
    document.querySelector("#solutions thead").replaceChildren(el("tr", {},
      el("th", { class: "num" }, "j"), ctxNames.map((n) => el("th", { class: "num" }, `θ ${n}`)),
      varNames.map((n) => el("th", { class: "num" }, `z* ${n}`))));
    document.querySelector("#solutions tbody").replaceChildren(...sols.data.map((s) =>
      el("tr", {}, el("td", { class: "num" }, s.outer + 1),
        ctxNames.map((n) => el("td", { class: "num" }, fmt(s.context[n]))),
        varNames.map((n) => el("td", { class: "num" }, fmt(s.variables[n]))))));
    document.getElementById("solutions-count").textContent = `(${sols.count})`;
  }

  // -- the loop ----------------------------------------------------------------------------
  async function refresh() {
    const s = await ctx.api(base);
    renderSummary(s);
    await loadEvaluations();
    renderConvergence();
    renderEvaluationsTable();
    if (s.policy_version !== state.policyVersion) {
      await loadPolicy(s.policy_version);
      await loadSolutions();
    }
    ctx.stamp();
    return ctx.ACTIVE.has(s.status);
  }

  document.getElementById("try-link").href = `/ui/studies/${encodeURIComponent(id)}/try`;
  document.getElementById("artifact-link").href = `${base}/policy`;
  document.getElementById("png-link").href = `${base}/plots/policy.png`;
  for (const action of ["pause", "resume", "cancel"]) {
    document.getElementById(action).addEventListener("click", () => lifecycle(action));
  }
  document.getElementById("prev").addEventListener("click", () => {
    state.page -= 1;
    renderEvaluationsTable();
  });
  document.getElementById("next").addEventListener("click", () => {
    state.page += 1;
    renderEvaluationsTable();
  });
  const refreshNow = ctx.poll(refresh);
})();
