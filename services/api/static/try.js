// ctx dashboard, try the policy: a context in, the adapted variables out, from the same
// GET /policy/{id}?context=a,b endpoint a controller uses.
"use strict";

(() => {
  const { el, fmt } = ctx;
  const id = ctx.studyId();
  const enc = encodeURIComponent(id);
  let spec = null;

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
  }

  document.getElementById("study-link").href = `/ui/studies/${enc}`;
  document.getElementById("try-form").addEventListener("submit", submit);
  load().catch((err) => ctx.showError(err.message));
})();
