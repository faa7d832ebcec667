// gmmbo dashboard: a client of the public HTTP API (no build step, no CDN).
// Pages (hash routes): #/ studies, #/study/ID a study, #/study/ID/trial/TID a trial.
"use strict";

const KEY_STORE = "gmmbo-api-key";
const POLL_MS = 2000;
// Above this many completed trials the model panel waits to be asked (GET /model fits).
const MODEL_AUTO_LOAD_MAX = 1000;
const COLORS = { sobol: "#8a94a8", gp: "#2f6fdf", attach: "#d97706", ask: "#7c3aed", best: "#1d2330" };
const main = document.getElementById("main");
const crumbs = document.getElementById("crumbs");
const live = document.getElementById("live");
const forgetKey = document.getElementById("forget-key");
const keysRequired = document.body.dataset.keysRequired === "true";
// The API sits beside /ui/ (behind a proxy's path prefix too).
const ROOT = location.pathname.replace(/\/ui(\/.*)?$/, "");

let page = { id: 0, timers: [], charts: [] };

// ------------------------------------------------------------------------------ helpers

class AuthError extends Error {}

function esc(value) {
  return String(value ?? "").replace(/[&<>"']/g, (c) => (
    { "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" }[c]));
}

function fmt(value) {
  if (value === null || value === undefined) return "–";
  if (typeof value !== "number") return esc(value);
  if (value === 0) return "0";
  const magnitude = Math.abs(value);
  return magnitude >= 1e4 || magnitude < 1e-3 ? value.toExponential(3) : value.toPrecision(4);
}

function ago(iso) {
  if (!iso) return "–";
  const seconds = (Date.now() - Date.parse(iso)) / 1000;
  const future = seconds < 0;
  const s = Math.abs(seconds);
  const text = s < 60 ? `${Math.round(s)} s` : s < 3600 ? `${Math.round(s / 60)} min`
    : s < 86400 ? `${(s / 3600).toFixed(1)} h` : `${(s / 86400).toFixed(1)} d`;
  return future ? `in ${text}` : `${text} ago`;
}

function when(iso) {
  return iso ? `<span title="${esc(iso)}">${esc(ago(iso))}</span>` : "–";
}

async function api(path) {
  const headers = { Accept: "application/json" };
  const key = sessionStorage.getItem(KEY_STORE);
  if (key) headers.Authorization = `Bearer ${key}`;
  const response = await fetch(`${ROOT}/${path}`, { headers });
  if (response.status === 401) throw new AuthError("an API key is required");
  const body = await response.json();
  if (!response.ok) throw new Error(body.detail || `${response.status} ${path}`);
  return body;
}

function every(ms, fn) {
  const id = page.id;
  const tick = async () => {
    if (id !== page.id) return;
    try {
      await fn();
      live.classList.add("on");
    } catch (error) {
      live.classList.remove("on");
      if (error instanceof AuthError) return showKeyForm();
      console.warn("gmmbo: refresh failed:", error.message);
    }
    if (id === page.id) page.timers.push(setTimeout(tick, ms));
  };
  return tick();
}

function setCrumbs(parts) {
  crumbs.innerHTML = parts.map(([label, href]) => (
    href ? `<a href="${href}">${esc(label)}</a>` : `<span>${esc(label)}</span>`
  )).join('<span class="sep">/</span>');
}

function showKeyForm(message) {
  page.id += 1;
  const form = document.getElementById("key-form").content.firstElementChild.cloneNode(true);
  main.replaceChildren(form);
  setCrumbs([]);
  const error = form.querySelector(".error");
  if (message || sessionStorage.getItem(KEY_STORE)) {
    error.textContent = message || "That key was refused.";
    error.hidden = false;
  }
  form.addEventListener("submit", (event) => {
    event.preventDefault();
    sessionStorage.setItem(KEY_STORE, form.elements.key.value.trim());
    route();
  });
}

function sourceOf(history, i) {
  return history.source[i];  // sobol, gp, attach, or ask (asked before 0005 recorded which)
}

const SOURCE_LABEL = { sobol: "Sobol", gp: "GP", attach: "attached", ask: "asked" };

// ------------------------------------------------------------------------------ studies

async function studiesPage() {
  setCrumbs([["Studies"]]);
  main.innerHTML = `
    <h1>Studies</h1>
    <input class="filter" id="filter" type="search" placeholder="Filter by name">
    <div class="card"><table id="studies"><thead><tr>
      <th>Name</th><th>Kernel</th><th class="num">Completed</th><th class="num">Pending</th>
      <th class="num">Failed</th><th>Objective</th><th class="num">Best</th><th>Last activity</th>
    </tr></thead><tbody></tbody></table><p class="muted" id="empty" hidden>No studies yet.</p></div>`;
  const filter = document.getElementById("filter");
  let studies = [];
  const draw = () => {
    const needle = filter.value.trim().toLowerCase();
    const shown = studies.filter((s) => s.name.toLowerCase().includes(needle));
    document.querySelector("#studies tbody").innerHTML = shown.map((s) => `
      <tr class="link" data-href="#/study/${esc(s.id)}" data-study="${esc(s.id)}">
        <td>${esc(s.name)}</td>
        <td>${esc(s.kernel)}${s.kernel === "auto" && s.model_kernel ? ` → ${esc(s.model_kernel)}` : ""}</td>
        <td class="num">${s.n_completed}</td><td class="num">${s.n_pending}</td>
        <td class="num">${s.n_failed}</td><td>${esc(s.goal === "maximize" ? "max" : "min")} ${esc(s.metric)}</td>
        <td class="num">${fmt(s.best_value)}</td><td>${when(s.last_activity_at)}</td>
      </tr>`).join("");
    document.getElementById("empty").hidden = studies.length > 0;
  };
  filter.addEventListener("input", draw);
  await every(POLL_MS * 2, async () => {
    studies = (await api("v1/progress")).studies;
    draw();
    window.gmmboStudiesShownAt ??= performance.now();
  });
}

// ------------------------------------------------------------------------------ a study

function progressChart(container, history) {
  const x = history.number;
  const series = { sobol: [], gp: [], attach: [], ask: [] };
  let points = 0;
  for (let i = 0; i < x.length; i += 1) {
    const source = sourceOf(history, i);
    for (const name of Object.keys(series)) series[name].push(name === source ? history.value[i] : null);
    if (history.value[i] !== null) points += 1;
  }
  const positive = history.value.every((v) => v === null || v > 0);
  const logScale = positive && document.getElementById("log-y")?.checked;
  const scatter = (label, color) => ({
    label, stroke: color, fill: color, paths: () => null,
    points: { show: true, size: 5, stroke: color, fill: color },
  });
  // One point series per source that has trials (an empty one would only crowd the legend).
  const sources = Object.keys(series).filter((name) => series[name].some((v) => v !== null));
  const options = {
    width: Math.max(320, container.clientWidth - 4),
    height: 300,
    scales: { x: { time: false }, y: logScale ? { distr: 3 } : {} },
    axes: [{ label: "trial" }, { label: `${history.metric} (${history.goal})`, size: 70 }],
    series: [
      { label: "trial" },
      ...sources.map((name) => scatter(SOURCE_LABEL[name], COLORS[name])),
      { label: "best so far", stroke: COLORS.best, width: 2, paths: uPlot.paths.stepped({ align: 1 }),
        points: { show: false }, spanGaps: true },
    ],
    legend: { show: true },
  };
  container.replaceChildren();
  const data = [x, ...sources.map((name) => series[name]), history.best];
  const chart = new uPlot(options, data, container);
  container.dataset.points = String(points);
  container.dataset.trials = String(x.length);
  return chart;
}

// The non-dominated completed trials are the server's (/pareto); this only decides whether
// there is a feasible one to ask for (so that the page never makes a request that is 409).
function feasible(study, trial) {
  return (study.constraints || []).every((c) => {
    const value = trial.values?.[c.metric];
    return value !== undefined && (c.op === "<=" ? value <= c.bound : value >= c.bound);
  });
}

function paretoChart(container, study, trials, front) {
  const [a, b] = study.objectives;
  const done = trials.filter((t) => t.status === "completed" && t.values
    && t.values[a.metric] !== undefined && t.values[b.metric] !== undefined);
  done.sort((p, q) => p.values[a.metric] - q.values[a.metric]);  // uPlot wants x sorted
  const onFront = new Set(front.map((t) => t.id));
  const scatter = (label, color, size) => ({
    label, stroke: color, fill: color, paths: () => null,
    points: { show: true, size, stroke: color, fill: color },
  });
  const options = {
    width: Math.max(320, container.clientWidth - 4),
    height: 300,
    scales: { x: { time: false } },
    axes: [{ label: `${a.metric} (${a.goal})` }, { label: `${b.metric} (${b.goal})`, size: 70 }],
    series: [
      { label: a.metric },
      scatter("trials", COLORS.sobol, 5),
      scatter("Pareto front", COLORS.best, 8),
    ],
    legend: { show: true },
  };
  const data = [
    done.map((t) => t.values[a.metric]),
    done.map((t) => (onFront.has(t.id) ? null : t.values[b.metric])),
    done.map((t) => (onFront.has(t.id) ? t.values[b.metric] : null)),
  ];
  container.replaceChildren();
  const chart = new uPlot(options, data, container);
  container.dataset.points = String(done.length);
  container.dataset.front = String(done.filter((t) => onFront.has(t.id)).length);
  return chart;
}

async function studyPage(studyId) {
  const base = `v1/studies/${encodeURIComponent(studyId)}`;
  // The first screen's requests go out together: one round trip's wait, not five in a row.
  const first = {
    study: api(base),
    progress: api(`${base}/progress`),
    history: api(`${base}/history`),
    table: api(`${base}/trial-page?offset=0&limit=50&order=number`),
    pending: api(`${base}/trial-page?status=pending&limit=100`),
  };
  Object.values(first).forEach((request) => request.catch(() => {}));  // awaited below
  // A first request is used once: a refresh after it asks again.
  const take = (name) => {
    const request = first[name];
    first[name] = null;
    return request;
  };
  const study = await take("study");
  // Several objectives: a Pareto scatter beside the curve (of the first objective).
  const multi = (study.objectives || []).length >= 2;
  // Every modelled metric has its own GP (GET /model?metric=): the objectives, then the
  // constrained metrics.
  const modelled = [...new Set([...(study.objectives || [study.objective]).map((o) => o.metric),
    ...(study.constraints || []).map((c) => c.metric)])];
  let modelMetric = modelled[0];
  setCrumbs([["Studies", "#/"], [study.name]]);
  main.innerHTML = `
    <h1>${esc(study.name)}</h1>
    <div class="stats" id="stats"></div>
    <div class="cards">
      <div class="card"><h2>Progress</h2>
        <label class="muted"><input type="checkbox" id="log-y"> log scale</label>
        <div id="chart" data-points="0"></div></div>
      ${multi ? `<div class="card"><h2>Pareto front</h2>
        <p class="muted">${study.objectives.length > 2 ? `The first two of ${study.objectives.length} objectives; ` : ""}black: the non-dominated trials${study.constraints?.length ? " that meet the constraints" : ""}.</p>
        <div id="pareto" data-points="0" data-front="0"></div></div>` : ""}
      <div class="card"><h2>Model</h2>${modelled.length > 1 ? `<label class="muted">GP of
        <select id="model-metric">${modelled.map((m) => `<option value="${esc(m)}">${esc(m)}</option>`).join("")}</select></label>` : ""}
        <div id="model" class="muted">No model yet: it needs two completed trials.</div></div>
      <div class="card"><h2>Pending trials</h2><div id="pending"></div></div>
    </div>
    <div class="card" style="margin-top:16px"><h2>Trials</h2>
      <table id="trials"><thead></thead><tbody></tbody></table>
      <div class="pager"><button id="prev" type="button">‹ Prev</button><span id="range"></span>
        <button id="next" type="button">Next ›</button>
        <select id="page-size">${[25, 50, 100, 200].map((n) => `<option${n === 50 ? " selected" : ""}>${n}</option>`).join("")}</select>
        <span>per page</span></div>
    </div>`;
  const table = { offset: 0, limit: 50, order: "number", total: 0 };
  let version = null;
  let history = null;
  let chart = null;
  let modelAt = -1;
  let modelWanted = false;
  const chartBox = document.getElementById("chart");

  let pareto = null;
  const drawChart = () => {
    if (!history) return;
    chart?.destroy();
    chart = progressChart(chartBox, history);
    page.charts = [chart, pareto].filter(Boolean);
  };
  const loadPareto = async () => {
    const all = await api(`${base}/trials`);
    const anyFeasible = all.trials.some((t) => t.status === "completed" && feasible(study, t));
    const front = anyFeasible ? (await api(`${base}/pareto`)).trials : [];
    pareto?.destroy();
    pareto = paretoChart(document.getElementById("pareto"), study, all.trials, front);
    page.charts = [chart, pareto].filter(Boolean);
  };
  document.getElementById("log-y").addEventListener("change", drawChart);

  const loadTable = async (prefetched) => {
    const page_ = await (prefetched ?? api(`${base}/trial-page?offset=${table.offset}&limit=${table.limit}&order=${table.order}`));
    table.total = page_.total;
    const arrow = (key) => (table.order === key ? " ↑" : table.order === `-${key}` ? " ↓" : "");
    document.querySelector("#trials thead").innerHTML = `<tr>
      <th class="sortable num" data-key="number">#${arrow("number")}</th><th>Status</th><th>Source</th>
      <th class="sortable num" data-key="value">${esc(study.objective.metric)}${arrow("value")}</th>
      <th>Other metrics</th><th>Worker</th><th>Asked</th><th>Finished</th></tr>`;
    document.querySelector("#trials tbody").innerHTML = page_.trials.map((t) => {
      const values = t.values || {};
      const others = Object.entries(values).filter(([k]) => k !== study.objective.metric)
        .map(([k, v]) => `${esc(k)}=${fmt(v)}`).join(" ");
      const known = history && t.number < history.number.length;
      const kernel = known ? history.kernel?.[t.number] : null;  // the GP's, for auto the chosen one
      const source = known ? `${SOURCE_LABEL[sourceOf(history, t.number)]}${kernel ? ` (${kernel})` : ""}` : "";
      return `<tr class="link" data-href="#/study/${esc(studyId)}/trial/${esc(t.id)}">
        <td class="num">${t.number}</td><td class="status-${esc(t.status)}">${esc(t.status)}${t.failure_reason ? ` (${esc(t.failure_reason)})` : ""}</td>
        <td>${esc(source)}</td><td class="num">${fmt(values[study.objective.metric])}</td>
        <td class="muted">${others}</td><td>${esc(t.worker_id || "–")}</td>
        <td>${when(t.created_at)}</td><td>${when(t.finished_at)}</td></tr>`;
    }).join("");
    const last = Math.min(table.offset + table.limit, table.total);
    document.getElementById("range").textContent = table.total
      ? `${table.offset + 1}–${last} of ${table.total}` : "no trials yet";
    document.getElementById("prev").disabled = table.offset === 0;
    document.getElementById("next").disabled = last >= table.total;
    document.querySelectorAll("#trials th.sortable").forEach((th) => th.addEventListener("click", () => {
      const key = th.dataset.key;
      table.order = table.order === key ? `-${key}` : key;
      table.offset = 0;
      loadTable().catch(report);
    }));
  };
  document.getElementById("prev").addEventListener("click", () => {
    table.offset = Math.max(0, table.offset - table.limit);
    loadTable().catch(report);
  });
  document.getElementById("next").addEventListener("click", () => {
    table.offset += table.limit;
    loadTable().catch(report);
  });
  document.getElementById("model-metric")?.addEventListener("change", (event) => {
    modelMetric = event.target.value;
    document.getElementById("model").textContent = `Loading the GP of ${modelMetric}…`;
    loadModel().catch(report);
  });
  document.getElementById("page-size").addEventListener("change", (event) => {
    table.limit = Number(event.target.value);
    table.offset = 0;
    loadTable().catch(report);
  });

  const loadPending = async (prefetched) => {
    const pending = await (prefetched ?? api(`${base}/trial-page?status=pending&limit=100`));
    document.getElementById("pending").innerHTML = pending.total === 0
      ? '<p class="muted">None: no worker is evaluating a policy.</p>'
      : `<table><thead><tr><th class="num">#</th><th>Worker</th><th>Asked</th><th>Heartbeat</th><th>Lease expires</th></tr></thead><tbody>
        ${pending.trials.map((t) => `<tr class="link" data-href="#/study/${esc(studyId)}/trial/${esc(t.id)}">
          <td class="num">${t.number}</td><td>${esc(t.worker_id || "–")}</td><td>${when(t.created_at)}</td>
          <td>${when(t.heartbeat_at)}</td><td>${t.lease_expires_at ? when(t.lease_expires_at) : "no lease"}</td></tr>`).join("")}
        </tbody></table>${pending.total > pending.trials.length ? `<p class="muted">and ${pending.total - pending.trials.length} more</p>` : ""}`;
  };

  const loadModel = async () => {
    const m = await api(modelMetric === modelled[0] ? `${base}/model`
      : `${base}/model?metric=${encodeURIComponent(modelMetric)}`);
    const relevance = m.component_relevance.map((share, k) => `
      <div class="bar"><span>component ${k + 1}</span>
        <div class="track"><div class="fill" style="width:${(100 * share).toFixed(1)}%"></div></div>
        <span class="num">${(100 * share).toFixed(1)} %</span></div>`).join("");
    const candidates = m.candidates.length ? `<table><thead><tr><th>Candidate</th><th class="num">n</th>
        <th class="num">LOO log density</th><th class="num">log evidence</th></tr></thead><tbody>
        ${m.candidates.map((c) => `<tr><td>${esc(c.kernel)}${c.kernel === m.kernel ? " ✓" : ""}</td><td class="num">${c.n_observations}</td>
          <td class="num">${fmt(c.loo_log_density)}</td><td class="num">${fmt(c.log_evidence)}</td></tr>`).join("")}
        </tbody></table>` : "";
    document.getElementById("model").innerHTML = `
      <p><b id="model-kernel">${esc(m.kernel)}</b>${m.requested_kernel === "auto" ? ` <span class="muted">(chosen by auto${m.selection ? `, by ${esc(m.selection)}` : ""})</span>` : ""}
        · ${m.n_observations} observations · outputscale ${fmt(m.outputscale)} · noise ${fmt(m.noise)}</p>
      <h2>Component relevance</h2><div class="bars" id="relevance">${relevance}</div>
      ${m.component_lengthscales ? `<p class="muted">component lengthscales: ${m.component_lengthscales.map(fmt).join(", ")}</p>` : ""}
      ${m.lengthscales.length ? `<details><summary class="muted">${m.lengthscales.length} lengthscales, ${fmt(Math.min(...m.lengthscales))} to ${fmt(Math.max(...m.lengthscales))} (short: the objective varies fast along it)</summary>
        <p id="lengthscales">${m.lengthscales.map((l, i) => `${i}: ${fmt(l)}`).join(" · ")}</p></details>` : ""}
      ${m.trust_region ? `<p id="trust-region">Trust region: side ${fmt(m.trust_region.length)} of the unit cube around trial
        #${m.trust_region.centre_trial} · ${m.trust_region.successes} improving, ${m.trust_region.failures} not, in a row · ${m.trust_region.restarts} restarts</p>` : ""}
      ${m.failures ? `<p id="failure-model">Failure model: ${m.failures.n_failures} failed and ${m.failures.n_successes} completed rollouts;
        asks are weighed by the probability of success</p>` : ""}
      ${candidates}`;
    document.getElementById("model").dataset.metric = m.metric ?? modelled[0];
    document.getElementById("model").classList.remove("muted");
  };

  const report = (error) => {
    if (error instanceof AuthError) showKeyForm();
    else console.warn("gmmbo:", error.message);
  };

  await every(POLL_MS, async () => {
    const progress = await (take("progress") ?? api(`${base}/progress`));
    document.getElementById("stats").innerHTML = [
      [progress.n_completed, "completed"], [progress.n_pending, "pending"], [progress.n_failed, "failed"],
      [fmt(progress.best_value), `best ${progress.metric} (${progress.goal})`],
      [esc(progress.model_kernel || "–"), `kernel (${esc(progress.kernel)})`],
      [when(progress.last_activity_at), "last activity"],
    ].map(([value, label]) => `<div class="stat"><b>${value}</b><span>${label}</span></div>`).join("");
    if (progress.version === version) return;
    version = progress.version;
    history = await (take("history") ?? api(`${base}/history`));
    drawChart();
    await Promise.all([
      loadTable(take("table")), loadPending(take("pending")), multi ? loadPareto() : null,
    ]);
    // When the page first showed its curve and table (ms since navigation; the benchmark's).
    window.gmmboStudyShownAt ??= performance.now();
    if (progress.n_completed >= 2 && progress.n_completed !== modelAt) {
      if (progress.n_completed > MODEL_AUTO_LOAD_MAX && modelAt < 0 && !modelWanted) {
        // GET /model may fit an exact GP on every completed trial: at this size, on request.
        const box = document.getElementById("model");
        box.innerHTML = `<p>${progress.n_completed} completed trials: fitting the model may take long.</p>
          <button type="button" id="load-model">Fit and show the model</button>`;
        document.getElementById("load-model").addEventListener("click", () => {
          modelWanted = true;
          box.textContent = "Fitting the model…";
          modelAt = progress.n_completed;
          loadModel().catch(report);
        });
      } else if (progress.n_completed <= MODEL_AUTO_LOAD_MAX || modelWanted) {
        if (modelAt < 0) document.getElementById("model").textContent = "Loading the model…";
        modelAt = progress.n_completed;
        await loadModel();
      }
    }
  });
}

// ------------------------------------------------------------------------------ a trial

function ellipse(cov, a, b) {
  // 2-sigma ellipse of the (a, b) marginal: semi-axes and rotation from the 2x2 covariance.
  const saa = cov[a][a], sbb = cov[b][b], sab = cov[a][b];
  const mid = (saa + sbb) / 2, diff = Math.sqrt(((saa - sbb) / 2) ** 2 + sab ** 2);
  return { rx: 2 * Math.sqrt(Math.max(mid + diff, 0)), ry: 2 * Math.sqrt(Math.max(mid - diff, 0)),
    angle: 0.5 * Math.atan2(2 * sab, saa - sbb) };
}

function policySvg(policy, a, b, reference) {
  const K = policy.weights.length;
  const shapes = policy.means.map((mean, k) => ({ cx: mean[a], cy: mean[b], ...ellipse(policy.covariances[k], a, b) }));
  let path = [];
  if (reference) {
    const coordinate = (j, dim) => {
      const i = reference.inputs.indexOf(dim);
      return i >= 0 ? reference.points[j][i] : reference.mean[j][reference.outputs.indexOf(dim)];
    };
    path = reference.points.map((_, j) => [coordinate(j, a), coordinate(j, b)]);
  }
  const xs = shapes.flatMap((s) => [s.cx - Math.max(s.rx, s.ry), s.cx + Math.max(s.rx, s.ry)]).concat(path.map((p) => p[0]));
  const ys = shapes.flatMap((s) => [s.cy - Math.max(s.rx, s.ry), s.cy + Math.max(s.rx, s.ry)]).concat(path.map((p) => p[1]));
  const [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
  const pad = 0.06 * Math.max(x1 - x0, y1 - y0, 1e-9);
  const W = 520, H = 400;
  // One scale on both axes, so that the ellipses keep their true shapes.
  const scale = Math.min((W - 60) / (x1 - x0 + 2 * pad), (H - 40) / (y1 - y0 + 2 * pad));
  const sx = scale, sy = scale;
  const X = (v) => 50 + (v - x0 + pad) * sx, Y = (v) => H - 30 - (v - y0 + pad) * sy;
  const maxWeight = Math.max(...policy.weights);
  const palette = ["#2f6fdf", "#d97706", "#1f9d55", "#c53030", "#7c3aed", "#0891b2", "#db2777", "#65a30d"];
  const items = shapes.map((s, k) => {
    const color = palette[k % palette.length];
    const opacity = 0.15 + 0.35 * policy.weights[k] / maxWeight;
    // SVG's y axis points down: negate the angle.
    return `<g class="component" data-k="${k}"><ellipse cx="${X(s.cx)}" cy="${Y(s.cy)}" rx="${s.rx * sx}" ry="${s.ry * sy}"
      transform="rotate(${(-s.angle * 180) / Math.PI} ${X(s.cx)} ${Y(s.cy)})" fill="${color}" fill-opacity="${opacity}" stroke="${color}"/>
      <text x="${X(s.cx) + 4}" y="${Y(s.cy) - 4}" font-size="11" fill="${color}">${k + 1}</text></g>`;
  }).join("");
  const line = path.length ? `<polyline id="reference" fill="none" stroke="#1d2330" stroke-width="2"
    points="${path.map(([px, py]) => `${X(px).toFixed(1)},${Y(py).toFixed(1)}`).join(" ")}"/>` : "";
  const ticks = (lo, hi) => [0, 0.5, 1].map((f) => lo + f * (hi - lo));
  const axes = ticks(x0, x1).map((v) => `<text x="${X(v)}" y="${H - 10}" font-size="11" text-anchor="middle">${fmt(v)}</text>`).join("")
    + ticks(y0, y1).map((v) => `<text x="44" y="${Y(v) + 4}" font-size="11" text-anchor="end">${fmt(v)}</text>`).join("");
  return `<svg class="policy" viewBox="0 0 ${W} ${H}" data-components="${K}">
    <rect x="50" y="10" width="${W - 60}" height="${H - 40}" fill="none" stroke="#d9dde6"/>${items}${line}${axes}</svg>`;
}

async function trialPage(studyId, trialId) {
  const base = `v1/studies/${encodeURIComponent(studyId)}`;
  const study = await api(base);
  const space = study.space;
  let reference = null;
  const D = space.n_dims;
  const names = (d) => `dim ${d}`;
  let dims = [0, Math.min(1, D - 1)];
  if (space.gmr) {
    const outputs = [...Array(D).keys()].filter((d) => !space.gmr.inputs.includes(d));
    dims = outputs.length >= 2 ? [outputs[0], outputs[1]] : [space.gmr.inputs[0], outputs[0]];
  }
  let trial = null;
  const draw = () => {
    const options = (selected) => [...Array(D).keys()].map((d) => `<option value="${d}"${d === selected ? " selected" : ""}>${names(d)}${space.gmr?.inputs.includes(d) ? " (input)" : ""}</option>`).join("");
    const values = trial.values ? Object.entries(trial.values).map(([k, v]) => `<tr><td>${esc(k)}</td><td class="num">${fmt(v)}</td></tr>`).join("") : "";
    const duration = trial.finished_at ? `${((Date.parse(trial.finished_at) - Date.parse(trial.created_at)) / 1000).toFixed(1)} s` : "–";
    main.innerHTML = `
      <h1>${esc(study.name)} · trial ${trial.number}</h1>
      <div class="cards">
        <div class="card"><h2>Policy</h2>
          ${D >= 2 ? `<div class="dims">x <select id="dim-a">${options(dims[0])}</select> y <select id="dim-b">${options(dims[1])}</select>
            <span class="muted">${reference ? "line: the GMR reference" : "no GMR declared"} · ellipses: 2σ</span></div>
            ${policySvg(trial.policy, dims[0], dims[1], reference)}` : '<p class="muted">One-dimensional policy.</p>'}
        </div>
        <div class="card"><h2>Result</h2>
          <table><tbody>
            <tr><td>Status</td><td class="status-${esc(trial.status)}" id="trial-status">${esc(trial.status)}${trial.failure_reason ? ` (${esc(trial.failure_reason)})` : ""}</td></tr>
            ${values}
            <tr><td>Worker</td><td>${esc(trial.worker_id || "–")}</td></tr>
            <tr><td>Asked</td><td>${when(trial.created_at)}</td></tr>
            <tr><td>Finished</td><td>${when(trial.finished_at)}</td></tr>
            <tr><td>Evaluation time</td><td>${duration}</td></tr>
            ${trial.status === "pending" ? `<tr><td>Heartbeat</td><td>${when(trial.heartbeat_at)}</td></tr>
              <tr><td>Lease expires</td><td>${trial.lease_expires_at ? when(trial.lease_expires_at) : "no lease"}</td></tr>` : ""}
          </tbody></table>
          <h2 style="margin-top:12px">Weights</h2>
          <p>${trial.policy.weights.map((w, k) => `${k + 1}: ${w.toFixed(3)}`).join(" · ")}</p>
        </div>
      </div>`;
    for (const [i, id] of [[0, "dim-a"], [1, "dim-b"]]) {
      document.getElementById(id)?.addEventListener("change", (event) => {
        dims[i] = Number(event.target.value);
        draw();
      });
    }
  };
  setCrumbs([["Studies", "#/"], [study.name, `#/study/${esc(studyId)}`], [`trial`]]);
  await every(POLL_MS, async () => {
    const fresh = await api(`${base}/trials/${encodeURIComponent(trialId)}`);
    if (trial && fresh.status === trial.status) return;
    trial = fresh;
    setCrumbs([["Studies", "#/"], [study.name, `#/study/${esc(studyId)}`], [`trial ${trial.number}`]]);
    if (space.gmr && !reference) reference = await api(`${base}/trials/${encodeURIComponent(trialId)}/reference`);
    draw();
    window.gmmboTrialShownAt ??= performance.now();
  });
}

// ------------------------------------------------------------------------------ routing

async function route() {
  page.timers.forEach(clearTimeout);
  page.charts.forEach((chart) => chart.destroy());
  page = { id: page.id + 1, timers: [], charts: [] };
  forgetKey.hidden = !sessionStorage.getItem(KEY_STORE);
  if (keysRequired && !sessionStorage.getItem(KEY_STORE)) return showKeyForm();
  const parts = location.hash.replace(/^#\/?/, "").split("/").filter(Boolean);
  try {
    if (parts[0] === "study" && parts[2] === "trial") await trialPage(parts[1], parts[3]);
    else if (parts[0] === "study") await studyPage(parts[1]);
    else await studiesPage();
  } catch (error) {
    if (error instanceof AuthError) return showKeyForm("That key was refused.");
    main.innerHTML = `<p class="error">${esc(error.message)}</p><p><a href="#/">All studies</a></p>`;
  }
}

main.addEventListener("click", (event) => {
  const row = event.target.closest("tr[data-href]");
  if (row) location.hash = row.dataset.href;
});
forgetKey.addEventListener("click", () => {
  sessionStorage.removeItem(KEY_STORE);
  route();
});
window.addEventListener("hashchange", route);
window.addEventListener("resize", () => page.charts.forEach((chart) => {
  const box = chart.root.parentElement;
  chart.setSize({ width: Math.max(320, box.clientWidth - 4), height: 300 });
}));
route();
