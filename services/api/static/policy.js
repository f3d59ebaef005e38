// ctx dashboard: plotly figures of a policy grid (GET /studies/{id}/policy/grid), shared by
// the study page and the try page. A heat map per output over two context dimensions, or a
// line with its ±2σ band over one; the sampled contexts θ_j are marked.
"use strict";

const ctxPolicy = (() => {
  const CONFIG = { responsive: true, displaylogo: false };

  function heatmapTraces(grid, v, i) {
    const [cx, cy] = Object.keys(grid.axes);
    const samples = grid.samples;
    return [{
      type: "heatmap", name: v.name, x: grid.axes[cx], y: grid.axes[cy], z: grid.mean[v.name],
      customdata: grid.std[v.name], colorscale: "Viridis",
      colorbar: { title: { text: v.name }, thickness: 12 },
      hovertemplate: `${cx}=%{x:.4g}<br>${cy}=%{y:.4g}<br>μ=%{z:.4g}<br>σ=%{customdata:.4g}` +
        `<extra>${v.name}</extra>`,
    }, {
      type: "scatter", mode: "markers", name: "sampled θ_j",
      x: samples.contexts.map((t) => t[0]), y: samples.contexts.map((t) => t[1]),
      customdata: samples.variables.map((z) => z[i]),
      marker: { color: "white", size: 9, line: { color: "black", width: 1.2 } },
      hovertemplate: `θ_j: ${cx}=%{x:.4g}, ${cy}=%{y:.4g}<br>z*_j=%{customdata:.4g}` +
        "<extra>sample</extra>",
    }];
  }

  function bandTraces(grid, v, i) {
    const [cx] = Object.keys(grid.axes);
    const x = grid.axes[cx];
    const mu = grid.mean[v.name];
    const sd = grid.std[v.name];
    return [{
      type: "scatter", mode: "lines", x, y: mu.map((m, k) => m - 2 * sd[k]),
      line: { width: 0 }, hoverinfo: "skip", showlegend: false,
    }, {
      type: "scatter", mode: "lines", name: "±2σ", x, y: mu.map((m, k) => m + 2 * sd[k]),
      fill: "tonexty", fillcolor: "rgba(47,111,222,0.2)", line: { width: 0 }, hoverinfo: "skip",
    }, {
      type: "scatter", mode: "lines", name: "policy mean", x, y: mu, customdata: sd,
      line: { color: "#2f6fde", width: 2 },
      hovertemplate: `${cx}=%{x:.4g}<br>μ=%{y:.4g}<br>σ=%{customdata:.4g}<extra>${v.name}</extra>`,
    }, {
      type: "scatter", mode: "markers", name: "sampled (θ_j, z*_j)",
      x: grid.samples.contexts.map((t) => t[0]), y: grid.samples.variables.map((z) => z[i]),
      marker: { color: "#c53030", symbol: "x", size: 9 },
      hovertemplate: `θ_j=%{x:.4g}<br>z*_j=%{y:.4g}<extra>sample</extra>`,
    }];
  }

  // A marked point: the context θ on a heat map, (θ, z) on a line.
  function pointTrace(grid, i, theta, z, name) {
    const twoD = Object.keys(grid.axes).length === 2;
    return {
      type: "scatter", mode: "markers", name,
      x: [theta[0]], y: [twoD ? theta[1] : z[i]],
      marker: { color: "#e53e3e", symbol: "star", size: 16, line: { color: "white", width: 1.5 } },
      hovertemplate: `${name}<extra></extra>`,
    };
  }

  // Draw output i of the grid into div, with extra traces on top.
  function plot(div, grid, i, extra = []) {
    const v = grid.variables[i];
    const names = Object.keys(grid.axes);
    const twoD = names.length === 2;
    const layout = {
      height: 360, margin: { l: 60, r: 20, t: 35, b: 45 },
      title: { text: `${v.name}: policy v${grid.policy_version}`, font: { size: 14 } },
      xaxis: { title: { text: names[0] } },
      yaxis: { title: { text: twoD ? names[1] : v.name },
               range: twoD ? undefined : [v.low, v.high] },
      legend: { orientation: "h", y: -0.2 }, showlegend: !twoD,
    };
    const traces = twoD ? heatmapTraces(grid, v, i) : bandTraces(grid, v, i);
    return Plotly.react(div, traces.concat(extra), layout, CONFIG);
  }

  return { plot, pointTrace };
})();
