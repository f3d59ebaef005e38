// ctx dashboard, try the policy: a context in, the adapted variables out, from the same
// GET /policy/{id}?context=a,b endpoint a controller uses.
"use strict";

(() => {
  const { el, fmt } = ctx;
  const id = ctx.studyId();
  const enc = encodeURIComponent(id);
  let spec = null;
  let grid = null;    // the policy on a grid, for the plot (null before the first policy)
  let answer = null;  // the last /policy answer

  async function load() {
    const s = await ctx.api(`/studies/${enc}`);
    spec = s.spec;
    document.title = `ctx · try ${s.name}`;
    document.getElementById("name").textContent = s.name;
    document.getElementById("status").replaceChildren(ctx.badge(s.status));
    document.getElementById("study-link").textContent = s.name;
    document.getElementById("inputs").replaceChildren(...spec.contexts.map((c, i) =>
      el("label", { for: `ctx-${i}` }, `${c.name} ∈ [${fmt(c.low)}, ${fmt(c.high)}]`,
        el("input", { type: "number", step: "any", required: true, id: `ctx-${i}`,
                      name: c.name, value: (c.low + c.high) / 2 }))));
    document.getElementById("plot-variable").replaceChildren(...spec.variables.map((v, i) =>
      el("option", { value: i }, v.name)));
    try {
      grid = await ctx.api(`/studies/${enc}/policy/grid?n=41`);
    } catch (err) {
      if (err.status !== 409) throw err;  // 409: no policy yet, no plot
    }
  }

  function plot() {
    if (!grid) return;
    document.getElementById("plot-card").hidden = false;
    const i = Number(document.getElementById("plot-variable").value || 0);
    const extra = [];
    if (answer) {
      const theta = spec.contexts.map((c) => answer.context[c.name]);
      const z = spec.variables.map((v) => answer.variables[v.name]);
      extra.push(ctxPolicy.pointTrace(grid, i, theta, z,
        `θ = (${theta.map((t) => fmt(t)).join(", ")}) → ${spec.variables[i].name} = ` +
        `${fmt(z[i])}`));
    }
    // sized after the result card is shown beside it
    ctxPolicy.plot("try-plot", grid, i, extra).then(() => Plotly.Plots.resize("try-plot"));
  }

  async function submit(event) {
    event.preventDefault();
    const values = spec.contexts.map((_, i) => document.getElementById(`ctx-${i}`).value);
    const path = `/policy/${enc}?context=${values.map(encodeURIComponent).join(",")}`;
    try {
      const ans = await ctx.api(path, { auth: "policy" });
      ctx.showError(null);
      render(ans, path);
    } catch (err) {
      document.getElementById("result").hidden = true;
      ctx.showError(err.message);
    }
  }

  function render(ans, path) {
    document.getElementById("result").hidden = false;
    document.getElementById("result-meta").textContent = `— policy v${ans.policy_version}`;
    const inDomain = document.getElementById("in-domain");
    inDomain.dataset.value = String(ans.in_domain);
    inDomain.replaceChildren(ans.in_domain
      ? el("span", {}, "θ is inside the context box (", el("code", {}, "in_domain: true"), ")")
      : el("span", { class: "error" }, "θ is outside the context box: the policy extrapolates (",
        el("code", {}, "in_domain: false"), ")"));
    document.querySelector("#try-table tbody").replaceChildren(...spec.variables.map((v) =>
      el("tr", { "data-variable": v.name }, el("td", {}, v.name),
        el("td", { class: "num value", "data-value": ans.variables[v.name] },
          fmt(ans.variables[v.name], 6)),
        el("td", { class: "num std", "data-value": ans.std[v.name] }, fmt(ans.std[v.name], 4)),
        el("td", { class: "num" }, `[${fmt(v.low)}, ${fmt(v.high)}]`))));
    document.getElementById("request").textContent = `GET ${path}`;
    answer = ans;
    plot();
  }

  document.getElementById("study-link").href = `/ui/studies/${enc}`;
  document.getElementById("try-form").addEventListener("submit", submit);
  document.getElementById("plot-variable").addEventListener("change", plot);
  load().catch((err) => ctx.showError(err.message));
})();
