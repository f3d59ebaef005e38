// ctx dashboard, studies page: every study, newest first, refreshed while any is active.
"use strict";

(() => {
  const { el } = ctx;
  const PAGE = 200;

  function row(s) {
    const p = s.progress;
    const best = s.best_value === null ? "—" : ctx.fmt(s.best_value);
    return el("tr", { "data-id": s.id },
      el("td", {}, el("a", { href: `/ui/studies/${encodeURIComponent(s.id)}` }, s.name),
        el("div", { class: "muted" }, el("code", {}, s.id.slice(0, 8)))),
      el("td", {}, s.spec.objective.name),
      el("td", { class: "status" }, ctx.badge(s.status)),
      el("td", { class: "progress" }, ctx.bar("outer", p.outer, p.outer_total),
        ctx.bar("inner", p.inner, p.inner_total)),
      el("td", { class: "num runs" }, `${p.simulations}/${p.simulations_total}`),
      el("td", {}, ctx.fmtDate(s.created_at)),
      el("td", { class: "num best" }, best));
  }

  async function refresh() {
    const page = await ctx.api(`/studies?limit=${PAGE}`);
    const body = document.querySelector("#studies tbody");
    body.replaceChildren(...page.data.map(row));
    document.getElementById("empty").hidden = page.count > 0;
    document.getElementById("count").textContent = page.count > page.data.length
      ? `(newest ${page.data.length} of ${page.count})` : `(${page.count})`;
    ctx.stamp();
    return page.data.some((s) => ctx.ACTIVE.has(s.status));
  }

  ctx.poll(refresh);
})();
