// gipipe report: the summary tables and plots, and the two-image comparison viewer.
// Plain JavaScript, no libraries, nothing fetched: the data is window.GIPIPE_REPORT (report/data.js)
// and each image's pixels arrive in a side file (report/img/...js) that calls
// gipipeReport.loaded(path, payload) when the viewer inserts it as a <script> (file:// pages
// cannot fetch() or XHR, but can run scripts from their own folder).
"use strict";

const DATA = window.GIPIPE_REPORT;

// --------------------------------------------------------------------------------------------
// Helpers
// --------------------------------------------------------------------------------------------

function el(tag, attrs, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs || {})) {
    if (value === null || value === undefined) continue;
    if (key === "class") node.className = value;
    else if (key.startsWith("on")) node.addEventListener(key.slice(2), value);
    else node.setAttribute(key, value);
  }
  for (const child of children) {
    if (child === null || child === undefined) continue;
    node.append(child instanceof Node ? child : String(child));
  }
  return node;
}

function fmt(value) {
  if (value === null || value === undefined) return "";
  if (typeof value === "number") {
    if (Number.isInteger(value) && Math.abs(value) < 1e6) return String(value);
    return Number(value.toPrecision(4)).toString();
  }
  if (typeof value === "boolean") return value ? "yes" : "no";
  return String(value);
}

function median(values) {
  const v = values.filter((x) => typeof x === "number").sort((a, b) => a - b);
  if (!v.length) return null;
  const mid = v.length >> 1;
  return v.length % 2 ? v[mid] : 0.5 * (v[mid - 1] + v[mid]);
}

// A cell whose sort key is its number (or its text).
function cell(value, opts = {}) {
  const td = el("td", { class: opts.cls || (typeof value === "number" ? null : "l") },
                opts.node || fmt(value));
  td.dataset.sort = typeof value === "number" ? String(value) : (value === null || value === undefined ? "" : String(value));
  if (opts.title) td.title = opts.title;
  return td;
}

// Any table whose header cells are clicked sorts its body by that column (numbers as numbers,
// empty cells last), ascending first, then descending.
function sortable(table) {
  const heads = table.querySelectorAll("thead th");
  heads.forEach((th, index) => {
    th.addEventListener("click", () => {
      const ascending = th.getAttribute("aria-sort") !== "ascending";
      heads.forEach((h) => h.removeAttribute("aria-sort"));
      th.setAttribute("aria-sort", ascending ? "ascending" : "descending");
      const body = table.tBodies[0];
      const rows = Array.from(body.rows);
      const key = (row) => row.cells[index] ? row.cells[index].dataset.sort ?? row.cells[index].textContent : "";
      rows.sort((ra, rb) => {
        const a = key(ra), b = key(rb);
        if (a === "" || b === "") return (a === "") - (b === "");
        const na = Number(a), nb = Number(b);
        const order = !isNaN(na) && !isNaN(nb) ? na - nb : a.localeCompare(b);
        return ascending ? order : -order;
      });
      rows.forEach((row) => body.append(row));
    });
  });
  return table;
}

function table(cls, headers, rows) {
  const head = el("tr", {}, ...headers.map((h) => el("th", { class: h.left ? "l" : null, title: h.title || null }, h.label)));
  return sortable(el("table", { class: cls }, el("thead", {}, head), el("tbody", {}, ...rows)));
}

const runLabel = (run) => `${run.backend}/${run.preset}`;

// The rule of metrics.csv's `resolved` (docs/scoring.md, "Standard errors, resolved"): the
// reference's noise moves the error by under 10 %.
const UNRESOLVED_TEXT = "the reference's noise moves this error by 10 % or more (its standard error is at least a tenth of it): more spp to quote it";

function confidenceNode(entry) {
  if (entry.confident === true) return el("span", { class: "yes" }, "resolved");
  if (entry.confident === false) return el("span", { class: "no", title: UNRESOLVED_TEXT }, "unresolved");
  return "";
}

// An error within its standard error of zero (a debiased MSE may be below 0 when the error is
// under the reference's noise) reads as zero, not as its noisy value; the value stays its sort
// key and its title.
function errorCell(entry) {
  if (!entry) return cell(null);
  const value = entry.value ?? null, se = entry.stderr;
  if (typeof value === "number" && typeof se === "number" && se > 0 && Math.abs(value) <= se)
    return cell(value, { node: el("span", { class: "zero", title: `${entry.metric} ${fmt(value)}: 0 within its standard error ${fmt(se)}` }, `\u22480 \u00b1 ${fmt(se)}`) });
  return cell(value);
}

// --------------------------------------------------------------------------------------------
// Summary
// --------------------------------------------------------------------------------------------

function renderSummary() {
  const root = document.getElementById("summary");
  document.getElementById("meta").textContent =
    `${DATA.folder}: ${DATA.stages.length} stage(s), ${DATA.rows} metric rows; ranking from ${DATA.rank_source}`;
  root.append(el("h2", {}, "Ranking per stage and AOV"));
  root.append(el("p", { class: "dim" },
    "Best first, by the error against the path-traced reference (", rankingMetricText(), "). ",
    `\u201cunresolved\u201d: ${UNRESOLVED_TEXT}. \u201c\u22480 \u00b1 se\u201d: an error within its standard error of zero. `,
    "Click a header to sort, a row's view button to compare its images."));
  const overview = [];
  for (const stage of DATA.stages) {
    for (const aov of stage.aovs) {
      const ranking = stage.ranking[aov] || [];
      const best = ranking[0], second = ranking[1];
      overview.push(el("tr", { "data-stage": stage.name, "data-aov": aov },
        cell(stage.name, { node: el("a", { href: `#stage-${stage.name}` }, stage.name) }), cell(aov),
        cell(best ? `${best.backend}/${best.preset}` : null), errorCell(best),
        best ? cell(best.next ? best.next.verdict : String(best.confident), { node: best.next ? nextNode(best) : confidenceNode(best) }) : cell(null),
        cell(second ? `${second.backend}/${second.preset}` : null), errorCell(second),
        cell(stage.reference_spp), cell(stage.reference_rel_stderr[aov]),
        el("td", {}, el("button", { class: "view", type: "button",
          onclick: () => viewer.show({ stage: stage.name, aov, b: best ? `${best.backend}/${best.preset}:image` : null }) }, "view"))));
    }
  }
  root.append(table("overview", [
    { label: "stage", left: true }, { label: "aov", left: true }, { label: "best", left: true },
    { label: "error" }, { label: "confidence", left: true }, { label: "second", left: true },
    { label: "error" }, { label: "ref spp" }, { label: "ref rel. stderr", title: "relative standard error of the reference" },
    { label: "" }], overview));
  root.append(el("h2", {}, "Cost per backend"));
  root.append(el("p", { class: "dim" }, "Time per frame without any bake, and the one-off bake, over the stages each run scored (median)."));
  root.append(backendTable());
  if (DATA.sweep_plots.length) {
    root.append(el("h2", {}, "Sweep plots"));
    root.append(el("div", { class: "aov" }, ...DATA.sweep_plots.map((p) => el("img", { src: p, loading: "lazy", width: 420, alt: p }))));
  }
  root.append(el("h2", {}, "Stages"));
  // One placeholder per stage, filled when it scrolls near the viewport: a batch of 50 stages
  // builds 50 small boxes, not 50 x 6 tables, plots and thumbnails.
  const observer = new IntersectionObserver((entries) => {
    for (const entry of entries) {
      if (!entry.isIntersecting) continue;
      observer.unobserve(entry.target);
      fillStage(entry.target, DATA.stages[Number(entry.target.dataset.index)]);
    }
  }, { rootMargin: "600px" });
  DATA.stages.forEach((stage, index) => {
    const box = el("section", { class: "stage", id: `stage-${stage.name}`, "data-index": index, "data-stage": stage.name },
      el("h3", {}, stage.name));
    root.append(box);
    observer.observe(box);
  });
}

function rankingMetricText() {
  const metrics = new Set(), regions = new Set();
  for (const s of DATA.stages) for (const a of s.aovs) for (const r of s.ranking[a] || []) { metrics.add(r.metric); regions.add(r.region); }
  const what = `${Array.from(metrics).join(" / ") || "mse"} over ${Array.from(regions).join(" / ") || "all"} pixels, lowest first`;
  return DATA.rank_source === "rankings.csv" ? `${what}; \u201c<\u201d decided, \u201c~\u201d tied, from rankings.csv` : what;
}

function backendTable() {
  const runs = new Map();
  for (const stage of DATA.stages) {
    for (const run of stage.runs) {
      const key = runLabel(run);
      if (!runs.has(key)) runs.set(key, { run, times: [], bakes: [], stages: 0, wins: 0, places: [] });
      const entry = runs.get(key);
      entry.stages += 1;
      entry.times.push(run.time_ms);
      entry.bakes.push(run.bake_ms);
      for (const aov of stage.aovs) {
        const ranking = stage.ranking[aov] || [];
        const place = ranking.findIndex((r) => `${r.backend}/${r.preset}` === key);
        if (place >= 0) { entry.places.push(place + 1); if (place === 0) entry.wins += 1; }
      }
    }
  }
  const rows = Array.from(runs.values()).map((e) => el("tr", {},
    cell(e.run.backend), cell(e.run.preset), cell(e.stages), cell(median(e.times)), cell(median(e.bakes)),
    cell(e.wins), cell(e.places.length ? e.places.reduce((a, b) => a + b, 0) / e.places.length : null)));
  return table("backends", [
    { label: "backend", left: true }, { label: "preset", left: true }, { label: "stages" },
    { label: "time per frame ms" }, { label: "bake ms (one-off)" }, { label: "first places" },
    { label: "mean place" }], rows);
}

function fillStage(box, stage) {
  box.replaceChildren(el("h2", {}, stage.name));
  const noise = stage.aovs.map((a) => `${a} ${fmt(stage.reference_rel_stderr[a])}`).join(", ");
  box.append(el("p", { class: "dim" },
    `${stage.width}x${stage.height} px; reference ${fmt(stage.reference_spp)} spp, relative standard error per AOV: ${noise}`));
  for (const note of stage.notes || []) box.append(el("p", { class: "dim" }, note));
  const warnings = stage.warnings || [];
  if (warnings.length) {   // the scene's warnings qualify every number below
    const list = el("details", { class: "warnings", open: warnings.length <= 3 ? "" : null }, el("summary", {},
      `${warnings.length} scene warning${warnings.length > 1 ? "s" : ""} (what the images depart from in the stage)`));
    const items = el("ul", {});
    for (const warning of warnings) items.append(el("li", {}, warning));
    list.append(items);
    box.append(list);
  }
  const runsByLabel = new Map(stage.runs.map((r) => [runLabel(r), r]));
  for (const aov of stage.aovs) {
    box.append(el("h3", {}, aov));
    const wrap = el("div", { class: "aov" });
    wrap.append(rankingTable(stage, aov, runsByLabel));
    wrap.append(paretoPlot(stage, aov));
    if (stage.shot && stage.shot.series[aov]) wrap.append(framePlot(stage, aov));
    wrap.append(thumbnails(stage, aov));
    box.append(wrap);
  }
  const settingRows = stage.runs.map((run) => el("tr", {}, cell(run.backend), cell(run.preset),
    cell(run.time_ms), cell(run.bake_ms),
    el("td", { class: "l mono" }, Object.entries(run.settings).map(([k, v]) => `${k}=${typeof v === "object" ? JSON.stringify(v) : v}`).join("  "))));
  const details = el("details", {}, el("summary", {}, "settings of every run and of the reference"));
  details.append(table("settings", [{ label: "backend", left: true }, { label: "preset", left: true },
    { label: "time ms" }, { label: "bake ms" }, { label: "settings", left: true }], settingRows));
  details.append(el("pre", { class: "mono" }, "reference: " + JSON.stringify(stage.reference_settings)));
  box.append(details);
}

function nextNode(entry) {
  const next = entry.next;
  if (!next) return "";
  const z = typeof next.z === "number" ? ` (z ${fmt(next.z)})` : "";
  const heavy = next.heavy_tailed === true ? " heavy-tailed" : "";
  return next.verdict === "a_better"
    ? el("span", { class: "yes", title: "decided at the Sidak-corrected level of rankings.csv" }, `< next${z}${heavy}`)
    : el("span", { class: "no", title: "not decided: a tie at the level of rankings.csv" }, `~ next${z}${heavy}`);
}

function rankingTable(stage, aov, runsByLabel) {
  const ranking = stage.ranking[aov] || [];
  const rankMetric = ranking.length ? ranking[0].metric : "error";
  const region = ranking.length ? ranking[0].region : "all";
  // Every column over the ranking's region, so one row's numbers describe the same pixels.
  const regionMetrics = (run) => (((run.metrics[aov] || {})[region]) || {});
  const metricNames = [];
  for (const run of stage.runs) {
    const all = regionMetrics(run);
    for (const m of ["mse", "relmse", "flip_ldr", "flip_hdr", "ssim", "psnr"])
      if (m in all && !metricNames.includes(m) && m !== rankMetric) metricNames.push(m);
  }
  // The leak (docs/scoring.md, "Leak") has its own region, the surfaces the reference sees
  // dark: a column of its own, named with its region, on a stage that has one.
  const leakOf = (run) => ((((run || {}).metrics || {})[aov] || {}).dark || {}).leak_rel;
  const hasLeak = stage.runs.some((run) => leakOf(run) !== undefined);
  // The standard error and the pairwise verdicts exist only when the score computed them.
  const hasStderr = ranking.some((e) => e.stderr !== null && e.stderr !== undefined);
  const hasNext = ranking.some((e) => e.next);
  const headers = [{ label: "place" }, { label: "backend", left: true }, { label: "preset", left: true },
    { label: `${rankMetric} (${region})` }];
  if (hasStderr) headers.push({ label: "\u00b1 stderr" });
  headers.push({ label: "resolved", left: true });
  if (hasNext) headers.push({ label: "vs next", left: true, title: "rankings.csv: < decided, ~ tie" });
  metricNames.forEach((m) => headers.push({ label: m }));
  if (hasLeak) headers.push({ label: "leak_rel (dark)", title: "indirect light on surfaces the reference sees dark, over the stage's mean received light" });
  headers.push({ label: "time ms" }, { label: "bake ms" }, { label: "" });
  const rows = ranking.map((entry) => {
    const label = `${entry.backend}/${entry.preset}`;
    const run = runsByLabel.get(label);
    const all = run ? regionMetrics(run) : {};
    const cells = [cell(entry.rank), cell(entry.backend), cell(entry.preset), errorCell(entry)];
    if (hasStderr) cells.push(cell(entry.stderr));
    cells.push(cell(entry.confident === null ? null : String(entry.confident), { node: confidenceNode(entry) }));
    if (hasNext) cells.push(cell(entry.next ? `${entry.next.verdict} ${entry.next.z}` : null, { node: nextNode(entry) }));
    metricNames.forEach((m) => cells.push(cell(all[m] ?? null)));
    if (hasLeak) cells.push(cell(leakOf(run) ?? null));
    cells.push(cell(run ? run.time_ms : null), cell(run ? run.bake_ms : null));
    cells.push(el("td", {}, el("button", { class: "view", type: "button", onclick: () => viewer.show({ stage: stage.name, aov, b: `${label}:image` }) }, "view")));
    return el("tr", { "data-run": label }, ...cells);
  });
  const t = table("ranking", headers, rows);
  t.dataset.stage = stage.name;
  t.dataset.aov = aov;
  return t;
}

const PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22"];

// An SVG element with attributes (and text).
function svgNode(tag, attrs, text) {
  const n = document.createElementNS("http://www.w3.org/2000/svg", tag);
  for (const [k, v] of Object.entries(attrs)) n.setAttribute(k, v);
  if (text !== undefined) n.textContent = text;
  return n;
}

// Error against time per frame, log-log, one colour per backend, the Pareto front dashed.
function paretoPlot(stage, aov) {
  const svg = svgNode;
  const here = stage.pareto.filter((p) => p.aov === aov && p.error > 0 && p.time_ms > 0);
  const metrics = Array.from(new Set(here.map((p) => p.metric)));
  const metric = ["relmse", "flip_ldr", "flip_hdr", "mse"].find((m) => metrics.includes(m)) || metrics[0];
  const points = here.filter((p) => p.metric === metric);
  // A shot: flicker is the third quantity, as a translucent disc whose area is proportional
  // to the run's whole-shot flicker (the plot's largest: FLICKER_RADIUS px), named in a line
  // under the title.
  const FLICKER_RADIUS = 14;
  const flickers = points.map((p) => p.flicker).filter((v) => typeof v === "number" && v > 0);
  const mostFlicker = flickers.length ? Math.max(...flickers) : 0;
  const W = 380, H = mostFlicker > 0 ? 262 : 250, L = 52, R = 10, T = mostFlicker > 0 ? 30 : 18, B = 34;
  const root = svg("svg", { class: "pareto", width: W, height: H, viewBox: `0 0 ${W} ${H}`, "data-metric": metric || "" });
  if (points.length < 1) {
    root.append(svg("text", { x: 10, y: 20 }, "no timed points to plot"));
    return root;
  }
  const lx = points.map((p) => Math.log10(p.time_ms)), ly = points.map((p) => Math.log10(p.error));
  const pad = (lo, hi) => (hi - lo < 1e-9 ? [lo - 0.5, hi + 0.5] : [lo - 0.08 * (hi - lo), hi + 0.08 * (hi - lo)]);
  const [x0, x1] = pad(Math.min(...lx), Math.max(...lx)), [y0, y1] = pad(Math.min(...ly), Math.max(...ly));
  const X = (t) => L + (Math.log10(t) - x0) / (x1 - x0) * (W - L - R);
  const Y = (e) => H - B - (Math.log10(e) - y0) / (y1 - y0) * (H - T - B);
  root.append(svg("rect", { x: L, y: T, width: W - L - R, height: H - T - B, fill: "none", stroke: "#999" }));
  for (let d = Math.ceil(x0); d <= Math.floor(x1); d++) {
    root.append(svg("line", { x1: X(10 ** d), x2: X(10 ** d), y1: T, y2: H - B, stroke: "#eee" }));
    root.append(svg("text", { x: X(10 ** d), y: H - B + 12, "text-anchor": "middle" }, `1e${d}`));
  }
  for (let d = Math.ceil(y0); d <= Math.floor(y1); d++) {
    root.append(svg("line", { x1: L, x2: W - R, y1: Y(10 ** d), y2: Y(10 ** d), stroke: "#eee" }));
    root.append(svg("text", { x: L - 3, y: Y(10 ** d) + 3, "text-anchor": "end" }, `1e${d}`));
  }
  root.append(svg("text", { x: (L + W - R) / 2, y: H - 4, "text-anchor": "middle" }, "time per frame [ms]"));
  root.append(svg("text", { x: 10, y: (T + H - B) / 2, transform: `rotate(-90 10 ${(T + H - B) / 2})`, "text-anchor": "middle" }, `${metric}`));
  root.append(svg("text", { x: L, y: 12 }, `${stage.name} ${aov}: ${metric} vs time`));
  const front = points.filter((p) => p.on_front).sort((a, b) => a.time_ms - b.time_ms);
  if (front.length > 1) {
    let d = `M${X(front[0].time_ms)},${Y(front[0].error)}`;
    for (let i = 1; i < front.length; i++) d += ` H${X(front[i].time_ms)} V${Y(front[i].error)}`;
    root.append(svg("path", { d, fill: "none", stroke: "#777", "stroke-dasharray": "4 3" }));
  }
  const backends = Array.from(new Set(points.map((p) => p.backend))).sort();
  if (mostFlicker > 0) {
    root.append(svg("text", { x: L, y: 25, class: "flicker-note", "font-size": "10" },
                    `disc area ~ flicker over the shot (largest ${fmt(mostFlicker)})`));
  }
  for (const p of points) {
    const color = PALETTE[backends.indexOf(p.backend) % PALETTE.length];
    const flicker = typeof p.flicker === "number" ? p.flicker : null;
    if (flicker !== null && mostFlicker > 0) {
      const disc = svg("circle", { cx: X(p.time_ms), cy: Y(p.error), r: FLICKER_RADIUS * Math.sqrt(flicker / mostFlicker),
                                   fill: color, "fill-opacity": 0.25, class: "flicker", "data-run": `${p.backend}/${p.preset}`,
                                   "data-flicker": String(flicker) });
      root.append(disc);
    }
    const dot = svg("circle", { cx: X(p.time_ms), cy: Y(p.error), r: p.on_front ? 4.5 : 3.5, fill: color,
                                stroke: p.on_front ? "#000" : "none", "data-run": `${p.backend}/${p.preset}` });
    dot.append(svg("title", {}, `${p.backend}/${p.preset}: ${fmt(p.time_ms)} ms, ${metric} ${fmt(p.error)}${flicker !== null ? `, flicker ${fmt(flicker)}` : ""}${p.on_front ? " (on the front)" : ""}`));
    root.append(dot);
    const nearRight = X(p.time_ms) > W - R - 80;  // label to the left of points near the edge
    root.append(svg("text", { x: X(p.time_ms) + (nearRight ? -6 : 5), y: Y(p.error) - 4, fill: color,
                              "text-anchor": nearRight ? "end" : "start" },
                    p.preset === "default" ? p.backend : `${p.backend}/${p.preset}`));
  }
  return root;
}

// A shot: error and flicker per frame (two panels sharing the frame axis, log y), one line per
// run; flicker of frame i is that of the pair (i - 1, i), so the first frame has none.
function framePlot(stage, aov) {
  const svg = svgNode;
  const shot = stage.shot, series = shot.series[aov];
  const W = 400, panel = 130, L = 72, R = 10, T = 18, gap = 26, B = 30;
  const H = T + 2 * panel + gap + B;
  const root = svg("svg", { class: "frames", width: W, height: H, viewBox: `0 0 ${W} ${H}` });
  root.append(svg("text", { x: L, y: 12 }, `${stage.name} ${aov}: per frame (${series.region})`));
  const n = shot.frames.length;
  const X = (i) => L + (n > 1 ? i / (n - 1) : 0.5) * (W - L - R);
  const panels = [["error", series.metric, T], ["flicker", "flicker", T + panel + gap]];
  for (const [key, label, top] of panels) {
    const values = series.runs.flatMap((r) => r[key]).filter((v) => typeof v === "number" && v > 0);
    root.append(svg("rect", { x: L, y: top, width: W - L - R, height: panel, fill: "none", stroke: "#999" }));
    root.append(svg("text", { x: 10, y: top + panel / 2, transform: `rotate(-90 10 ${top + panel / 2})`, "text-anchor": "middle" }, label));
    if (!values.length) { root.append(svg("text", { x: L + 8, y: top + 20 }, "no values")); continue; }
    let y0 = Math.log10(Math.min(...values)), y1 = Math.log10(Math.max(...values));
    if (y1 - y0 < 1e-9) { y0 -= 0.5; y1 += 0.5; } else { const p = 0.08 * (y1 - y0); y0 -= p; y1 += p; }
    const Y = (v) => top + panel - (Math.log10(v) - y0) / (y1 - y0) * panel;
    // The range's ends as labels (a shot's values often stay within one decade).
    for (const v of [Math.min(...values), Math.max(...values)])
      root.append(svg("text", { x: L - 3, y: Y(v) + 3, "text-anchor": "end" }, fmt(v)));
    series.runs.forEach((run, k) => {
      const color = PALETTE[k % PALETTE.length];
      let d = "";
      run[key].forEach((v, i) => {
        if (typeof v !== "number" || v <= 0) return;
        d += `${d ? " L" : "M"}${X(i)},${Y(v)}`;
      });
      if (!d) return;
      const line = svg("path", { d, fill: "none", stroke: color, "stroke-width": 1.5, "data-run": run.label });
      line.append(svg("title", {}, `${run.label}: ${label} per frame`));
      root.append(line);
      if (key === "error") root.append(svg("text", { x: W - R - 2, y: top + 12 + 11 * k, fill: color, "text-anchor": "end" }, run.label));
    });
  }
  const ticks = Math.min(n, 6);
  for (let t = 0; t < ticks; t++) {
    const i = ticks > 1 ? Math.round(t * (n - 1) / (ticks - 1)) : 0;
    const anchor = t === 0 ? "start" : t === ticks - 1 ? "end" : "middle";
    root.append(svg("text", { x: X(i), y: H - B + 12, "text-anchor": anchor }, shot.frames[i]));
  }
  root.append(svg("text", { x: (L + W - R) / 2, y: H - 4, "text-anchor": "middle" }, "frame"));
  return root;
}

function thumbnails(stage, aov) {
  const box = el("div", { class: "thumbs" });
  for (const [label, src] of Object.entries(stage.thumbs[aov] || {})) {
    box.append(el("figure", { onclick: () => viewer.show({ stage: stage.name, aov, b: `${label}:image` }) },
      el("img", { src, loading: "lazy", alt: `${label} ${aov}` }), el("figcaption", {}, label)));
  }
  return box;
}

// --------------------------------------------------------------------------------------------
// Image data: side files, float16 decoding, display
// --------------------------------------------------------------------------------------------

const HALF = (() => {  // every float16 bit pattern -> its float32 value
  const table = new Float32Array(65536);
  for (let h = 0; h < 65536; h++) {
    const sign = h & 0x8000 ? -1 : 1, exp = (h >> 10) & 0x1f, frac = h & 0x3ff;
    table[h] = exp === 0 ? sign * 2 ** -14 * (frac / 1024)
      : exp === 31 ? (frac ? NaN : sign * Infinity) : sign * 2 ** (exp - 15) * (1 + frac / 1024);
  }
  return table;
})();

const pending = new Map();   // side-file path -> {resolve, reject}
const layers = new Map();    // side-file path -> Promise of {width, height, channels, values}

// Side-file pixels: base64 of deflated byte planes (report.py encode_pixels) -> Float32Array.
async function decode(payload) {
  const text = atob(payload.data);
  const packed = new Uint8Array(text.length);
  for (let i = 0; i < text.length; i++) packed[i] = text.charCodeAt(i);
  const stream = new Blob([packed]).stream().pipeThrough(new DecompressionStream("deflate"));
  const planes = new Uint8Array(await new Response(stream).arrayBuffer());
  const size = payload.dtype === "f4" ? 4 : 2, n = planes.length / size;
  const bytes = new Uint8Array(planes.length);
  for (let k = 0; k < size; k++) for (let i = 0; i < n; i++) bytes[i * size + k] = planes[k * n + i];
  let values;
  if (size === 4) values = new Float32Array(bytes.buffer);
  else {
    const half = new Uint16Array(bytes.buffer);
    values = new Float32Array(half.length);
    for (let i = 0; i < half.length; i++) values[i] = HALF[half[i]];
  }
  return { width: payload.width, height: payload.height, channels: payload.channels, values };
}

function loadLayer(path) {
  if (!layers.has(path)) {
    layers.set(path, new Promise((resolve, reject) => {
      pending.set(path, { resolve, reject });
      const script = el("script", { src: path });
      script.onerror = () => { pending.delete(path); layers.delete(path); reject(new Error(`cannot load ${path}`)); };
      document.head.append(script);
    }));
  }
  return layers.get(path);
}

const srgb = (x) => (x <= 0.0031308 ? 12.92 * x : 1.055 * Math.pow(x, 1 / 2.4) - 0.055);

// 8-bit display value of a linear value at `gain` (2^EV), as score's PNGs encode it.
function displayByte(value, gain) {
  const x = Math.min(Math.max(value * gain, 0), 1);
  return Math.floor(srgb(x) * 255 + 0.5);
}

// An offscreen canvas with the image as displayed: linear -> exposure -> sRGB, or the magma
// colour map for a FLIP map.
function rasterize(image, kind, ev) {
  const { width, height, channels, values } = image;
  const canvas = document.createElement("canvas");
  canvas.width = width; canvas.height = height;
  const ctx = canvas.getContext("2d");
  const out = ctx.createImageData(width, height);
  const gain = 2 ** ev;
  for (let i = 0, n = width * height; i < n; i++) {
    const o = 4 * i;
    if (kind === "flip") {
      const k = Math.min(255, Math.max(0, Math.round(values[i * channels] * 255)));
      out.data[o] = DATA.magma[3 * k]; out.data[o + 1] = DATA.magma[3 * k + 1]; out.data[o + 2] = DATA.magma[3 * k + 2];
    } else if (channels === 1) {
      const v = displayByte(values[i], gain);
      out.data[o] = v; out.data[o + 1] = v; out.data[o + 2] = v;
    } else {
      out.data[o] = displayByte(values[i * channels], gain);
      out.data[o + 1] = displayByte(values[i * channels + 1], gain);
      out.data[o + 2] = displayByte(values[i * channels + 2], gain);
    }
    out.data[o + 3] = 255;
  }
  ctx.putImageData(out, 0, 0);
  return canvas;
}

// --------------------------------------------------------------------------------------------
// Viewer
// --------------------------------------------------------------------------------------------

const viewer = (() => {
  const $ = (id) => document.getElementById(id);
  const state = { stage: null, aov: null, a: null, b: null, mode: "split", ev: 0, split: 0.5,
                  scale: 1, cx: 0, cy: 0, fitted: false, images: { a: null, b: null },
                  raster: { a: null, b: null }, mouse: null };
  const canvases = () => state.mode === "side" ? [$("v-canvas-a"), $("v-canvas-b")] : [$("v-canvas-a")];
  const stageData = () => DATA.stages.find((s) => s.name === state.stage);

  // Sources of the current stage and AOV: "<backend>/<preset>:image|error|flip".
  function sources() {
    const stage = stageData();
    const out = [];
    for (const [label, aovs] of Object.entries(stage.images)) {
      const files = aovs[state.aov];
      if (!files || !files.image) continue;
      out.push({ id: `${label}:image`, text: label });
      if (files.error) out.push({ id: `${label}:error`, text: `${label} |error|` });
      if (files.flip) out.push({ id: `${label}:flip`, text: `${label} FLIP` });
    }
    return out;
  }

  async function loadSource(id) {
    const stage = stageData();
    const [label, kind] = id.split(":");
    const files = stage.images[label][state.aov];
    return { kind, ...(await loadLayer(files[kind])) };
  }

  function fillSelect(select, options, value) {
    select.replaceChildren(...options.map((o) => el("option", { value: o.id ?? o }, o.text ?? o)));
    select.value = value;
  }

  async function show(opts = {}) {
    // The URL says which view is open; replaceState does not scroll to the section's anchor.
    if (location.hash !== "#viewer") history.pushState(null, "", "#viewer");
    activate("viewer");
    window.scrollTo(0, 0);
    const known = DATA.stages.some((s) => s.name === opts.stage);
    const stageChanged = known && opts.stage !== state.stage;
    state.stage = known ? opts.stage : (state.stage || DATA.stages[0].name);
    const stage = stageData();
    state.aov = opts.aov && stage.aovs.includes(opts.aov) ? opts.aov : (stage.aovs.includes(state.aov) ? state.aov : stage.aovs[0]);
    const ids = sources().map((s) => s.id);
    const refId = "reference/default:image";
    state.a = opts.a && ids.includes(opts.a) ? opts.a : (ids.includes(state.a) ? state.a : (ids.includes(refId) ? refId : ids[0]));
    const firstOther = ids.find((i) => i.endsWith(":image") && i !== state.a) || ids[0];
    state.b = opts.b && ids.includes(opts.b) ? opts.b : (ids.includes(state.b) ? state.b : firstOther);
    if (opts.mode) state.mode = opts.mode;
    if (opts.ev !== undefined) state.ev = opts.ev;
    else if (stageChanged || opts.aov) state.ev = stage.exposure[state.aov] ?? 0;
    fillSelect($("v-stage"), DATA.stages.map((s) => s.name), state.stage);
    fillSelect($("v-aov"), stage.aovs, state.aov);
    fillSelect($("v-a"), sources(), state.a);
    fillSelect($("v-b"), sources(), state.b);
    $("v-mode").value = state.mode;
    $("v-exposure").value = state.ev;
    $("v-exposure-out").textContent = state.ev.toFixed(1);
    $("v-status").textContent = "loading\u2026";
    try {
      const [a, b] = await Promise.all([loadSource(state.a), loadSource(state.b)]);
      state.images = { a, b };
      $("v-status").textContent = `${state.stage} ${state.aov}: A = ${state.a}, B = ${state.b} (${a.width}x${a.height})`;
    } catch (error) {
      $("v-status").textContent = String(error.message || error);
      console.warn(error);
      return;
    }
    state.raster = { a: null, b: null };
    if (!state.fitted || stageChanged) fit();
    draw();
  }

  function layout() {
    $("v-canvas-b").hidden = state.mode !== "side";
    for (const canvas of canvases()) {
      const dpr = window.devicePixelRatio || 1;
      const w = Math.max(1, Math.round(canvas.clientWidth * dpr)), h = Math.max(1, Math.round(canvas.clientHeight * dpr));
      if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
    }
  }

  function fit() {
    layout();
    const image = state.images.a;
    if (!image) return;
    const canvas = canvases()[0];
    const s = Math.min(canvas.width / image.width, canvas.height / image.height);
    state.scale = s >= 1 ? Math.floor(s) : s;
    state.cx = image.width / 2; state.cy = image.height / 2;
    state.fitted = true;
  }

  function raster(which) {
    if (!state.raster[which] || state.raster[which].ev !== state.ev) {
      const image = state.images[which];
      state.raster[which] = { ev: state.ev, canvas: rasterize(image, image.kind, state.ev) };
    }
    return state.raster[which].canvas;
  }

  function drawImage(ctx, canvas, which) {
    const image = state.images[which];
    ctx.setTransform(state.scale, 0, 0, state.scale,
                     canvas.width / 2 - state.cx * state.scale, canvas.height / 2 - state.cy * state.scale);
    ctx.drawImage(raster(which), 0, 0, image.width, image.height);
    ctx.setTransform(1, 0, 0, 1, 0, 0);
  }

  function draw() {
    if (!state.images.a || !state.images.b) return;
    layout();
    canvases().forEach((canvas, index) => {
      const ctx = canvas.getContext("2d");
      ctx.imageSmoothingEnabled = false;
      ctx.fillStyle = "#2a2a2a";
      ctx.fillRect(0, 0, canvas.width, canvas.height);
      if (state.mode === "side") drawImage(ctx, canvas, index ? "b" : "a");
      else if (state.mode === "a" || state.mode === "b") drawImage(ctx, canvas, state.mode);
      else {
        const x = Math.round(canvas.width * state.split);
        ctx.save(); ctx.beginPath(); ctx.rect(0, 0, x, canvas.height); ctx.clip(); drawImage(ctx, canvas, "a"); ctx.restore();
        ctx.save(); ctx.beginPath(); ctx.rect(x, 0, canvas.width - x, canvas.height); ctx.clip(); drawImage(ctx, canvas, "b"); ctx.restore();
        ctx.fillStyle = "#fff"; ctx.fillRect(x, 0, 1, canvas.height);
        ctx.fillStyle = "rgba(255,255,255,.8)"; ctx.font = "12px sans-serif";
        ctx.fillText("A", 6, 16); ctx.fillText("B", canvas.width - 14, 16);
      }
    });
    readout();
  }

  // Image pixel under a client point of a canvas (both canvases share the view).
  function imagePixel(canvas, clientX, clientY) {
    const rect = canvas.getBoundingClientRect();
    const dpr = canvas.width / rect.width;
    const px = (clientX - rect.left) * dpr, py = (clientY - rect.top) * dpr;
    return [Math.floor((px - canvas.width / 2) / state.scale + state.cx),
            Math.floor((py - canvas.height / 2) / state.scale + state.cy)];
  }

  // The client point at the centre of image pixel (x, y) on the first canvas (for tests and links).
  function clientPoint(x, y, which = 0) {
    const canvas = canvases()[which];
    const rect = canvas.getBoundingClientRect();
    const dpr = canvas.width / rect.width;
    return [rect.left + ((x + 0.5 - state.cx) * state.scale + canvas.width / 2) / dpr,
            rect.top + ((y + 0.5 - state.cy) * state.scale + canvas.height / 2) / dpr];
  }

  function valueAt(which, x, y) {
    const image = state.images[which];
    if (!image || x < 0 || y < 0 || x >= image.width || y >= image.height) return null;
    const i = (y * image.width + x) * image.channels;
    return Array.from(image.values.subarray(i, i + image.channels));
  }

  function readout() {
    const box = $("v-readout");
    if (!state.mouse) return;
    const [x, y] = state.mouse;
    const a = valueAt("a", x, y), b = valueAt("b", x, y);
    box.dataset.x = x; box.dataset.y = y;
    box.dataset.a = JSON.stringify(a); box.dataset.b = JSON.stringify(b);
    const text = (v) => (v ? v.map((c) => c.toPrecision(5)).join(" ") : "outside");
    box.textContent = `pixel (${x}, ${y})\nA ${state.a}: ${text(a)}\nB ${state.b}: ${text(b)}`;
  }

  function zoom(factor, canvas, clientX, clientY) {
    canvas = canvas || canvases()[0];
    const rect = canvas.getBoundingClientRect();
    const dpr = canvas.width / rect.width;
    const px = clientX === undefined ? canvas.width / 2 : (clientX - rect.left) * dpr;
    const py = clientY === undefined ? canvas.height / 2 : (clientY - rect.top) * dpr;
    const ix = (px - canvas.width / 2) / state.scale + state.cx, iy = (py - canvas.height / 2) / state.scale + state.cy;
    state.scale = Math.min(256, Math.max(1 / 64, state.scale * factor));
    state.cx = ix - (px - canvas.width / 2) / state.scale;
    state.cy = iy - (py - canvas.height / 2) / state.scale;
    draw();
  }

  function setExposure(ev) {
    state.ev = Math.round(Math.min(12, Math.max(-12, ev)) * 10) / 10;
    $("v-exposure").value = state.ev;
    $("v-exposure-out").textContent = state.ev.toFixed(1);
    draw();
  }

  // Flip: A only <-> B only; in the split and side-by-side views, A and B trade places.
  function flip() {
    if (state.mode === "a" || state.mode === "b") state.mode = state.mode === "a" ? "b" : "a";
    else {
      [state.a, state.b] = [state.b, state.a];
      [state.images.a, state.images.b] = [state.images.b, state.images.a];
      [state.raster.a, state.raster.b] = [state.raster.b, state.raster.a];
      $("v-a").value = state.a; $("v-b").value = state.b;
    }
    $("v-mode").value = state.mode;
    draw();
  }

  function install() {
    $("v-stage").addEventListener("change", (e) => show({ stage: e.target.value }));
    $("v-aov").addEventListener("change", (e) => show({ aov: e.target.value }));
    $("v-a").addEventListener("change", (e) => show({ a: e.target.value }));
    $("v-b").addEventListener("change", (e) => show({ b: e.target.value }));
    $("v-mode").addEventListener("change", (e) => { state.mode = e.target.value; fit(); draw(); });
    $("v-exposure").addEventListener("input", (e) => setExposure(Number(e.target.value)));
    $("v-split").addEventListener("input", (e) => { state.split = Number(e.target.value); draw(); });
    $("v-fit").addEventListener("click", () => { fit(); draw(); });
    $("v-one").addEventListener("click", () => { state.scale = 1; draw(); });
    let drag = null;
    for (const canvas of [$("v-canvas-a"), $("v-canvas-b")]) {
      canvas.addEventListener("wheel", (e) => { e.preventDefault(); zoom(e.deltaY < 0 ? 1.25 : 0.8, canvas, e.clientX, e.clientY); }, { passive: false });
      canvas.addEventListener("mousedown", (e) => {
        const rect = canvas.getBoundingClientRect();
        // Grabbing the split line moves it; anywhere else pans.
        const onSplit = state.mode === "split" && Math.abs(e.clientX - rect.left - state.split * rect.width) < 6;
        drag = { x: e.clientX, y: e.clientY, cx: state.cx, cy: state.cy, canvas, onSplit };
      });
      canvas.addEventListener("mousemove", (e) => {
        if (drag && e.buttons && drag.onSplit) {
          const rect = canvas.getBoundingClientRect();
          state.split = Math.min(1, Math.max(0, (e.clientX - rect.left) / rect.width));
          $("v-split").value = state.split;
          draw();
        } else if (drag && e.buttons) {
          const dpr = canvas.width / canvas.getBoundingClientRect().width;
          state.cx = drag.cx - (e.clientX - drag.x) * dpr / state.scale;
          state.cy = drag.cy - (e.clientY - drag.y) * dpr / state.scale;
          draw();
        }
        state.mouse = imagePixel(canvas, e.clientX, e.clientY);
        readout();
      });
    }
    window.addEventListener("mouseup", () => { drag = null; });
    window.addEventListener("resize", () => draw());
    document.addEventListener("keydown", (e) => {
      if ($("viewer").hidden || e.target.tagName === "INPUT" && e.target.type !== "range" || e.target.tagName === "SELECT") return;
      const key = e.key;
      if (key === "f" || key === "F" || key === " ") { e.preventDefault(); flip(); }
      else if (key === "+" || key === "=") zoom(2);
      else if (key === "-") zoom(0.5);
      else if (key === "0") { fit(); draw(); }
      else if (key === "1") { state.scale = 1; draw(); }
      else if (key === "e") setExposure(state.ev + 0.5);
      else if (key === "E") setExposure(state.ev - 0.5);
    });
  }

  return { state, show, install, flip, setExposure, clientPoint, valueAt, draw, zoom };
})();

// --------------------------------------------------------------------------------------------
// Page
// --------------------------------------------------------------------------------------------

function activate(tab) {
  document.getElementById("summary").hidden = tab !== "summary";
  document.getElementById("viewer").hidden = tab !== "viewer";
  document.getElementById("tab-summary").classList.toggle("active", tab === "summary");
  document.getElementById("tab-viewer").classList.toggle("active", tab === "viewer");
}

function route() {
  if (location.hash === "#viewer") {
    activate("viewer");
    if (!viewer.state.stage && DATA.stages.length) viewer.show({});
  } else activate("summary");
}

window.gipipeReport = {
  // Called by each image side file with its pixels.
  loaded(path, payload) {
    const waiter = pending.get(path);
    if (!waiter) return;
    pending.delete(path);
    decode(payload).then(waiter.resolve, waiter.reject);
  },
  viewer, displayByte, ready: false,
};

renderSummary();
viewer.install();
window.addEventListener("hashchange", route);
route();
window.gipipeReport.ready = true;
