// The /ui page: scenes from samples.json, models from /v1/models, futures from /v1/predict
// (same origin, relative URLs), drawn as SVG in metres with equal aspect. No dependencies.
"use strict";

(() => {
  const $ = (id) => document.getElementById(id);
  const SVG = "http://www.w3.org/2000/svg";
  const W = 900;
  const H = 640;
  const AREA = { l: 58, r: W - 14, t: 30, b: H - 40 }; // the plot area in viewBox units
  const PALETTE = [
    "#4e79a7", "#f28e2b", "#e15759", "#59a14f", "#b07aa1",
    "#76b7b2", "#edc948", "#9c755f", "#ff9da7", "#2f6f9f",
  ];

  const state = {
    doc: null, // samples.json
    models: [], // /v1/models "models"
    scene: null, // {agents: [{id, history, future}], truth: bool}
    answer: null, // the last successful /v1/predict body
    view: null, // {cx, cy, s}: centre (m) and scale (viewBox units per m)
    userView: false, // zoomed or panned by hand: new answers keep the view
    seq: 0, // only the latest call is drawn
    pasteDirty: false,
  };

  // ---------- the API ----------

  function headers(json) {
    const h = {};
    if (json) h["Content-Type"] = "application/json";
    const key = $("key").value.trim();
    if (key) h.Authorization = `Bearer ${key}`;
    return h;
  }

  function envelope(status, raw) {
    try {
      const body = JSON.parse(raw);
      if (body && body.error && typeof body.error.message === "string") return body.error;
    } catch (_) {
      // not JSON: shown as text below
    }
    return { code: `HTTP ${status}`, message: raw.slice(0, 300) || "no body", field: null };
  }

  function showError(err) {
    $("error-code").textContent = err.code || "error";
    $("error-message").textContent = err.message || "";
    $("error-field").textContent = err.field || "";
    $("error-field-box").hidden = !err.field;
    $("error").hidden = false;
  }

  function hideError() {
    $("error").hidden = true;
  }

  async function loadSamples() {
    const r = await fetch("samples.json");
    if (!r.ok) throw new Error(`samples.json: HTTP ${r.status}`);
    state.doc = await r.json();
    const select = $("sample");
    select.replaceChildren();
    const groups = new Map();
    state.doc.samples.forEach((s, i) => {
      if (!groups.has(s.scene)) {
        const g = document.createElement("optgroup");
        g.label = s.synthetic ? "synthetic (no data root on the server)" : `${s.scene} (test split)`;
        groups.set(s.scene, g);
        select.append(g);
      }
      const o = document.createElement("option");
      o.value = String(i);
      o.textContent = s.label;
      o.title = s.label;
      groups.get(s.scene).append(o);
    });
    const src = $("source");
    src.textContent = state.doc.note;
    src.classList.toggle("synthetic", state.doc.source === "synthetic");
    $("num-samples").max = String(state.doc.max_samples || 256);
  }

  async function loadModels() {
    let r;
    let raw;
    try {
      r = await fetch("../v1/models", { headers: headers(false) });
      raw = await r.text();
    } catch (e) {
      showError({ code: "network", message: String(e) });
      return false;
    }
    if (!r.ok) {
      showError(envelope(r.status, raw));
      return false;
    }
    state.models = JSON.parse(raw).models || [];
    const select = $("model");
    const previous = select.value;
    select.replaceChildren();
    for (const m of state.models) {
      const o = document.createElement("option");
      o.value = m.name;
      o.textContent = m.state === "ready" ? m.name : `${m.name} (${m.state})`;
      select.append(o);
    }
    const names = state.models.map((m) => m.name);
    const want = [previous, state.doc && state.doc.default_model].find((n) => names.includes(n));
    if (want) select.value = want;
    fillSteps();
    hideError();
    return state.models.length > 0;
  }

  function currentModel() {
    return state.models.find((m) => m.name === $("model").value) || null;
  }

  function fillSteps() {
    const m = currentModel();
    const select = $("steps");
    const previous = Number(select.value);
    select.replaceChildren();
    if (!m) return;
    const servable = [...m.servable].sort((a, b) => a.steps - b.steps);
    for (const s of servable) {
      const o = document.createElement("option");
      o.value = String(s.steps);
      o.textContent = `${s.steps} (${s.version})`;
      select.append(o);
    }
    const ks = servable.map((s) => s.steps);
    select.value = String(ks.includes(previous) ? previous : m.default_steps);
    const note = $("source");
    const dtNote = state.doc && m.dt !== state.doc.dt && !state.doc.samples[0].synthetic
      ? ` · model dt ${m.dt} s differs from the samples' ${state.doc.dt} s` : "";
    if (state.doc) note.textContent = state.doc.note + dtNote;
  }

  function currentSample() {
    if (!state.doc) return null;
    return state.doc.samples[Number($("sample").value)] || null;
  }

  function sampleRequest() {
    const s = currentSample();
    const m = currentModel();
    const keep = (m && m.history) || state.doc.history;
    const body = {};
    if (m) body.model = m.name;
    if ($("steps").value !== "") body.steps = Number($("steps").value);
    if ($("num-samples").value !== "") body.num_samples = Number($("num-samples").value);
    if ($("seed").value !== "") body.seed = Number($("seed").value);
    // the samples' spacing: a model of another rate refuses them, naming dt, rather than
    // misreading them (ETH-UCY frames are 0.4 s apart; the vehicle model takes 0.5 s)
    if (state.doc.dt) body.dt = state.doc.dt;
    body.agents = s.agents.map((a) => ({ id: a.id, history: a.history.slice(-keep) }));
    return body;
  }

  function fillPaste(force) {
    if (!currentSample() || (state.pasteDirty && !force)) return;
    $("request").value = JSON.stringify(sampleRequest(), null, 1);
    state.pasteDirty = false;
  }

  async function send(text, scene) {
    const seq = ++state.seq;
    hideError();
    $("predict").textContent = "Predicting…";
    $("view").setAttribute("aria-busy", "true");
    const t0 = performance.now();
    let r;
    let raw;
    try {
      r = await fetch("../v1/predict", { method: "POST", headers: headers(true), body: text });
      raw = await r.text();
    } catch (e) {
      if (seq === state.seq) {
        done();
        showError({ code: "network", message: String(e) });
      }
      return;
    }
    const ms = performance.now() - t0;
    if (seq !== state.seq) return; // a later call is on its way
    done();
    $("latency").textContent = `${ms.toFixed(1)} ms`;
    const sameScene = state.scene && scene && state.scene.key === scene.key;
    if (!sameScene) state.userView = false;
    state.scene = scene;
    if (!r.ok) {
      state.answer = null;
      for (const id of ["answered-model", "version", "answered-steps", "answered-n"]) {
        $(id).textContent = "–";
      }
      showError(envelope(r.status, raw));
    } else {
      state.answer = JSON.parse(raw);
      $("answered-model").textContent = state.answer.model;
      $("version").textContent = state.answer.version;
      $("answered-steps").textContent = String(state.answer.steps);
      $("answered-n").textContent = String(state.answer.num_samples);
    }
    if (!state.userView) state.view = null;
    render();
  }

  function done() {
    $("predict").textContent = "Predict";
    $("view").removeAttribute("aria-busy");
  }

  async function predictSample() {
    if (!state.models.length && !(await loadModels())) return;
    const s = currentSample();
    if (!s) return;
    fillPaste(false);
    const scene = { key: `sample:${s.id}`, agents: s.agents, truth: true };
    await send(JSON.stringify(sampleRequest()), scene);
  }

  function isPoint(p) {
    return Array.isArray(p) && p.length === 2 && p.every((v) => Number.isFinite(v));
  }

  function sendPasted() {
    const text = $("request").value;
    let scene = null;
    try {
      const body = JSON.parse(text);
      if (body && Array.isArray(body.agents)) {
        const agents = body.agents
          .filter((a) => a && Array.isArray(a.history) && a.history.length && a.history.every(isPoint))
          .map((a) => ({ id: String(a.id), history: a.history, future: [] }));
        scene = { key: `pasted:${text}`, agents, truth: false };
      }
    } catch (_) {
      // sent anyway: the server's answer names what is wrong
    }
    return send(text, scene);
  }

  // ---------- drawing ----------

  function el(name, attrs, parent) {
    const e = document.createElementNS(SVG, name);
    for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, String(v));
    if (parent) parent.append(e);
    return e;
  }

  function px(p) {
    const v = state.view;
    const cx = (AREA.l + AREA.r) / 2;
    const cy = (AREA.t + AREA.b) / 2;
    return [cx + (p[0] - v.cx) * v.s, cy - (p[1] - v.cy) * v.s];
  }

  function toMetres(x, y) {
    const v = state.view;
    return [v.cx + (x - (AREA.l + AREA.r) / 2) / v.s, v.cy - (y - (AREA.t + AREA.b) / 2) / v.s];
  }

  function line(points) {
    return points.map((p, i) => {
      const [x, y] = px(p);
      return `${i ? "L" : "M"}${x.toFixed(1)},${y.toFixed(1)}`;
    }).join("");
  }

  function predictions() {
    const out = new Map();
    for (const p of (state.answer && state.answer.predictions) || []) out.set(String(p.id), p.samples);
    return out;
  }

  function fit() {
    const pts = [];
    const preds = predictions();
    for (const a of state.scene.agents) {
      pts.push(...a.history);
      if (state.scene.truth) pts.push(...a.future);
      for (const s of preds.get(a.id) || []) pts.push(...s);
    }
    let [x0, x1, y0, y1] = [Infinity, -Infinity, Infinity, -Infinity];
    for (const [x, y] of pts) {
      x0 = Math.min(x0, x); x1 = Math.max(x1, x);
      y0 = Math.min(y0, y); y1 = Math.max(y1, y);
    }
    const dx = Math.max(x1 - x0, 2) * 1.08;
    const dy = Math.max(y1 - y0, 2) * 1.08;
    const s = Math.min((AREA.r - AREA.l) / dx, (AREA.b - AREA.t) / dy); // one scale: equal aspect
    return { cx: (x0 + x1) / 2, cy: (y0 + y1) / 2, s };
  }

  function niceStep(span) {
    const raw = span / 12;
    const p = 10 ** Math.floor(Math.log10(raw));
    return [1, 2, 5, 10].map((m) => m * p).find((v) => v >= raw);
  }

  function grid(svg) {
    const g = el("g", { class: "grid-layer" }, svg);
    const [x0, y1] = toMetres(AREA.l, AREA.t);
    const [x1, y0] = toMetres(AREA.r, AREA.b);
    const step = niceStep(Math.max(x1 - x0, y1 - y0));
    const digits = step < 1 ? Math.ceil(-Math.log10(step)) : 0;
    for (let x = Math.ceil(x0 / step) * step; x <= x1; x += step) {
      const [X] = px([x, 0]);
      const zero = Math.abs(x) < step / 2;
      el("line", { class: zero ? "grid axis" : "grid", x1: X, x2: X, y1: AREA.t, y2: AREA.b }, g);
      el("text", { class: "tick", x: X, y: AREA.b + 16, "text-anchor": "middle" }, g)
        .textContent = x.toFixed(digits);
    }
    for (let y = Math.ceil(y0 / step) * step; y <= y1; y += step) {
      const [, Y] = px([0, y]);
      const zero = Math.abs(y) < step / 2;
      el("line", { class: zero ? "grid axis" : "grid", x1: AREA.l, x2: AREA.r, y1: Y, y2: Y }, g);
      el("text", { class: "tick", x: AREA.l - 6, y: Y + 4, "text-anchor": "end" }, g)
        .textContent = y.toFixed(digits);
    }
    el("rect", {
      class: "grid axis", x: AREA.l, y: AREA.t, width: AREA.r - AREA.l, height: AREA.b - AREA.t,
      fill: "none",
    }, g);
    el("text", { class: "unit", x: AREA.r, y: H - 6, "text-anchor": "end" }, g).textContent = "x [m]";
    el("text", { class: "unit", x: AREA.l, y: AREA.t - 10, "text-anchor": "middle" }, g)
      .textContent = "y [m]";
    el("text", { class: "tick", x: AREA.l, y: H - 6 }, g)
      .textContent = `grid ${step.toFixed(digits)} m, equal aspect`;
  }

  function titled(e, text) {
    el("title", {}, e).textContent = text;
    return e;
  }

  function render() {
    const svg = $("plot");
    svg.replaceChildren();
    const scene = state.scene;
    if (!scene || !scene.agents.length) {
      el("text", { class: "empty", x: W / 2, y: H / 2, "text-anchor": "middle" }, svg)
        .textContent = "Choose a sample (or paste a request) and press Predict";
      svg.dataset.targets = "0";
      return;
    }
    if (!state.view) state.view = fit();
    grid(svg);
    const clip = el("clipPath", { id: "area" }, el("defs", {}, svg));
    el("rect", { x: AREA.l, y: AREA.t, width: AREA.r - AREA.l, height: AREA.b - AREA.t }, clip);
    const layer = (cls) => el("g", { class: cls, "clip-path": "url(#area)" }, svg);
    const samples = layer("samples");
    const truth = layer("truths");
    const hist = layer("histories");
    const preds = predictions();
    const n = state.answer ? state.answer.num_samples : 0;
    const alpha = Math.min(0.45, Math.max(0.07, 3 / Math.max(n, 1)));
    let targets = 0;
    scene.agents.forEach((a, i) => {
      const color = PALETTE[i % PALETTE.length];
      const now = a.history[a.history.length - 1];
      const futures = preds.get(a.id);
      if (futures) targets += 1;
      if (futures && $("show-samples").checked) {
        futures.forEach((f, j) => {
          titled(el("path", {
            class: "sample", d: line([now, ...f]), stroke: color, "stroke-opacity": alpha,
            "data-agent": a.id,
          }, samples), `agent ${a.id} · sample ${j + 1} of ${futures.length}`);
        });
      }
      if (scene.truth && a.future.length && $("show-truth").checked) {
        titled(el("path", { class: "truth", d: line([now, ...a.future]), "data-agent": a.id }, truth),
          `agent ${a.id} · true future (${a.future.length} steps)`);
      }
      titled(el("path", { class: "history", d: line(a.history), stroke: color, "data-agent": a.id },
        hist), `agent ${a.id} · history (${a.history.length} points)`);
      const [X, Y] = px(now);
      titled(el("circle", { class: "now", cx: X, cy: Y, r: 4.5, fill: color, "data-agent": a.id }, hist),
        `agent ${a.id} · now`);
      el("text", { class: "label", x: X + 6, y: Y - 6, "data-agent": a.id }, hist).textContent = a.id;
    });
    svg.dataset.targets = String(targets);
  }

  // ---------- mouse and keyboard on the plot ----------

  function viewPoint(evt) {
    const svg = $("plot");
    const m = svg.getScreenCTM();
    if (!m) return [W / 2, H / 2];
    const p = new DOMPoint(evt.clientX, evt.clientY).matrixTransform(m.inverse());
    return [p.x, p.y];
  }

  function zoom(factor, at) {
    if (!state.view) return;
    const [x, y] = at || [(AREA.l + AREA.r) / 2, (AREA.t + AREA.b) / 2];
    const before = toMetres(x, y);
    state.view.s = Math.min(2000, Math.max(2, state.view.s * factor));
    const after = toMetres(x, y);
    state.view.cx += before[0] - after[0];
    state.view.cy += before[1] - after[1];
    state.userView = true;
    render();
  }

  function pan(dxUnits, dyUnits) {
    if (!state.view) return;
    state.view.cx -= dxUnits / state.view.s;
    state.view.cy += dyUnits / state.view.s;
    state.userView = true;
    render();
  }

  function refit() {
    state.view = null;
    state.userView = false;
    render();
  }

  function wirePlot() {
    const svg = $("plot");
    svg.addEventListener("wheel", (e) => {
      e.preventDefault();
      zoom(Math.exp(-e.deltaY * 0.0015), viewPoint(e));
    }, { passive: false });
    let drag = null;
    svg.addEventListener("pointerdown", (e) => {
      drag = viewPoint(e);
      svg.setPointerCapture(e.pointerId);
      svg.classList.add("dragging");
    });
    svg.addEventListener("pointermove", (e) => {
      if (!drag) return;
      const p = viewPoint(e);
      pan(p[0] - drag[0], p[1] - drag[1]);
      drag = p;
    });
    const stop = () => { drag = null; svg.classList.remove("dragging"); };
    svg.addEventListener("pointerup", stop);
    svg.addEventListener("pointercancel", stop);
    svg.addEventListener("dblclick", refit);
    svg.addEventListener("keydown", (e) => {
      const step = 40;
      const keys = {
        "+": () => zoom(1.25), "=": () => zoom(1.25), "-": () => zoom(0.8), "0": refit,
        ArrowLeft: () => pan(step, 0), ArrowRight: () => pan(-step, 0),
        ArrowUp: () => pan(0, step), ArrowDown: () => pan(0, -step),
      };
      if (keys[e.key] && !e.altKey && !e.ctrlKey && !e.metaKey) {
        e.preventDefault();
        keys[e.key]();
      }
    });
    svg.addEventListener("pointerover", (e) => {
      const t = e.target.closest && e.target.closest("[data-agent]");
      const id = t ? t.getAttribute("data-agent") : null;
      for (const x of svg.querySelectorAll("[data-agent]")) {
        x.classList.toggle("dim", id !== null && x.getAttribute("data-agent") !== id);
      }
      $("hover").textContent = t ? t.querySelector("title")?.textContent || `agent ${id}` : "";
    });
    svg.addEventListener("pointerleave", () => {
      for (const x of svg.querySelectorAll(".dim")) x.classList.remove("dim");
      $("hover").textContent = "";
    });
  }

  // ---------- wiring ----------

  function wire() {
    $("controls").addEventListener("submit", (e) => {
      e.preventDefault();
      predictSample();
    });
    $("key").addEventListener("change", () => loadModels());
    $("model").addEventListener("change", () => { fillSteps(); fillPaste(false); predictSample(); });
    $("steps").addEventListener("change", () => { fillPaste(false); predictSample(); });
    $("sample").addEventListener("change", () => { fillPaste(false); predictSample(); });
    for (const id of ["num-samples", "seed"]) {
      $(id).addEventListener("change", () => fillPaste(false));
    }
    $("request").addEventListener("input", () => { state.pasteDirty = true; });
    $("request").addEventListener("keydown", (e) => {
      if (e.key === "Enter" && (e.ctrlKey || e.metaKey)) {
        e.preventDefault();
        sendPasted();
      }
    });
    $("send-pasted").addEventListener("click", () => sendPasted());
    $("fill").addEventListener("click", () => fillPaste(true));
    $("fit").addEventListener("click", refit);
    for (const id of ["show-samples", "show-truth"]) $(id).addEventListener("change", render);
    document.addEventListener("keydown", (e) => {
      if (!e.altKey || (e.key !== "ArrowUp" && e.key !== "ArrowDown")) return;
      const select = $("sample");
      const i = select.selectedIndex + (e.key === "ArrowDown" ? 1 : -1);
      if (i < 0 || i >= select.options.length) return;
      e.preventDefault();
      select.selectedIndex = i;
      select.dispatchEvent(new Event("change"));
    });
    wirePlot();
  }

  async function start() {
    wire();
    render();
    try {
      await loadSamples();
      fillPaste(true);
      if (await loadModels()) await predictSample();
    } catch (e) {
      showError({ code: "page", message: String(e) });
    } finally {
      document.body.dataset.ready = "true"; // the first load is over (tests wait for it)
    }
  }

  start();
})();
