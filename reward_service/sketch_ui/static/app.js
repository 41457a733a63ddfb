// Reward-sketch page: scrub an episode's video by moving over the strip below it, hold the button to draw
// how close each step is to success (0 bottom, 1 top), submit to NES. Talks only to server.py's JSON API.
"use strict";
(() => {
  const $ = (id) => document.getElementById(id);
  const ID_RE = /^[A-Za-z0-9_.-]{1,64}$/;
  const PAD = 8;  // CSS px above value 1 and below value 0, so both ends are easy to reach
  const STORE = { annotator: "flywheel.sketch.annotator", task: "flywheel.sketch.task", camera: "flywheel.sketch.camera" };
  const DEMO_TYPES = ["teleoperation", "scripted"];

  const state = {
    config: { success_threshold: 0.85, cage_tasks: [] },
    task: null,
    queue: [],            // rows of /api/queue
    index: -1,            // position of the open episode in the queue
    done: new Set(),      // episode ids sketched in this session (for the current task)
    skipped: new Set(),   // episode ids skipped in this session
    drafts: new Map(),    // "task/episode" -> Float32Array of an unfinished sketch
    episode: null,        // /api/episodes/<id>
    frames: null,         // {T, H, W, data: Uint8Array (T*H*W*3), images: ImageData[] filled lazily}
    values: null,         // Float32Array(T); NaN = step not drawn yet
    cursor: null,         // step under the cursor (or chosen with the arrow keys)
    cursorValue: null,    // value at the cursor's height
    stroke: null,         // last sample {s: fractional step, v: value} while the button is held
    sketchId: null,       // sent with a submission; a retry of the same drawing reuses it (stored once)
    submitting: false,
    loadToken: 0,         // drops answers for an episode the user has already left
  };

  // ---------------------------------------------------------------- talking to the server

  async function api(path, options) {
    let resp;
    try {
      resp = await fetch(path, options);
    } catch (e) {
      throw new Error(`cannot reach the sketch server (${e.message})`);
    }
    if (!resp.ok) {
      let message = `${resp.status} ${resp.statusText}`;
      try { const body = await resp.json(); if (body.error) message = body.error; } catch (_) { /* not JSON */ }
      throw new Error(message);
    }
    return resp;
  }
  const getJson = async (path) => (await api(path)).json();

  function showError(message) {
    const banner = $("banner");
    banner.textContent = message;
    banner.hidden = false;
  }
  function clearError() { $("banner").hidden = true; $("banner").textContent = ""; }

  function setStatus(text, kind) {
    const el = $("status");
    el.textContent = text;
    el.className = kind || "";
  }

  function randomHex32() {
    const bytes = new Uint8Array(16);
    crypto.getRandomValues(bytes);
    return Array.from(bytes, (b) => b.toString(16).padStart(2, "0")).join("");
  }

  // ---------------------------------------------------------------- tasks, counts, queue

  async function loadTasks() {
    let tasks = state.config.cage_tasks;
    try {
      tasks = (await getJson("/api/tasks")).tasks;
    } catch (e) {
      showError(`tasks: ${e.message}`);
    }
    const select = $("task");
    select.replaceChildren(...tasks.map((t) => new Option(t, t)));
    const wanted = [state.config.task, localStorage.getItem(STORE.task)].find((t) => t && tasks.includes(t));
    state.task = wanted || tasks[0] || null;
    if (state.task) select.value = state.task;
  }

  async function loadCounts() {
    try {
      const { counts } = await getJson("/api/counts");
      const box = $("counts");
      if (!counts.length) { box.textContent = "no sketches stored yet"; return; }
      box.replaceChildren(...counts.map((c) => {
        const span = document.createElement("span");
        span.dataset.task = c.task;
        span.append(`${c.task} `);
        const b = document.createElement("b");
        b.textContent = c.sketches;
        span.append(b, ` (${c.episodes} ep)`);
        return span;
      }));
    } catch (e) {
      showError(`counts: ${e.message}`);
    }
  }

  async function loadQueue() {
    saveDraft();
    state.loadToken++;  // whatever was loading belongs to the old queue
    document.body.dataset.episode = "";
    delete document.body.dataset.framesReady;
    const params = new URLSearchParams({ task: state.task });
    const filter = $("filter").value.trim();
    if (filter) params.set("filter", filter);
    state.queue = [];
    state.index = -1;
    try {
      const reply = await getJson(`/api/queue?${params}`);
      state.queue = reply.episodes.filter((e) => !state.skipped.has(e.episode_id));
      clearError();
    } catch (e) {
      showError(`queue: ${e.message}`);
    }
    renderQueue();
    if (state.queue.length) await openEpisode(0);
    else closeEpisode(filter ? "nothing matches this filter" : `nothing left to sketch for ${state.task}`);
  }

  function renderQueue() {
    const list = $("queue");
    list.replaceChildren(...state.queue.map((item, i) => {
      const li = document.createElement("li");
      li.title = `${item.episode_id}\n${item.task} · ${item.episode_type} · ${item.policy_name}`;
      li.dataset.episode = item.episode_id;
      li.classList.toggle("current", i === state.index);
      li.classList.toggle("done", state.done.has(item.episode_id));
      li.classList.toggle("skipped", state.skipped.has(item.episode_id));
      const isDemo = DEMO_TYPES.includes(item.episode_type) && item.task === state.task;
      const parts = [["id", item.episode_id.slice(0, 8)], [isDemo ? "demo" : "type", `${item.task}/${item.episode_type}`],
        ["", `${item.num_steps ?? "?"} st`]];
      if (item.env_success) parts.push(["", "success"]);
      if (item.sketches) parts.push(["type", `${item.sketches} sk`]);
      for (const [cls, text] of parts) {
        const span = document.createElement("span");
        if (cls) span.className = cls;
        span.textContent = text;
        li.append(span);
      }
      li.addEventListener("click", () => openEpisode(i));
      return li;
    }));
    const left = state.queue.filter((e) => !state.done.has(e.episode_id) && !state.skipped.has(e.episode_id)).length;
    $("queue-size").textContent = `(${left} to do)`;
  }

  // ---------------------------------------------------------------- episodes and frames

  const draftKey = (episodeId) => `${state.task}/${episodeId}`;

  function saveDraft() {
    if (state.episode && state.values && state.values.some((v) => !Number.isNaN(v))) {
      state.drafts.set(draftKey(state.episode.episode_id), state.values);
    }
  }

  function closeEpisode(message) {
    state.loadToken++;
    state.episode = null;
    state.frames = null;
    state.values = null;
    state.index = -1;
    document.body.dataset.episode = "";
    $("episode-info").textContent = "no episode";
    $("camera").replaceChildren();
    setVideoMessage(message);
    renderQueue();
    drawSketch();
    updateControls();
  }

  function setVideoMessage(text) { $("video-msg").textContent = text || ""; }

  async function openEpisode(i) {
    saveDraft();
    const item = state.queue[i];
    if (!item) return;
    const token = ++state.loadToken;
    state.index = i;
    state.episode = null;
    state.frames = null;
    state.values = null;
    state.sketchId = null;
    state.stroke = null;
    document.body.dataset.episode = "";
    delete document.body.dataset.framesReady;
    renderQueue();
    setVideoMessage("loading episode…");
    $("episode-info").textContent = item.episode_id;
    drawSketch();
    updateControls();
    let episode;
    try {
      episode = await getJson(`/api/episodes/${item.episode_id}`);
    } catch (e) {
      if (token !== state.loadToken) return;
      setVideoMessage("could not load this episode");
      showError(`episode ${item.episode_id}: ${e.message}`);
      return;
    }
    if (token !== state.loadToken) return;
    state.episode = episode;
    state.values = state.drafts.get(draftKey(episode.episode_id)) || new Float32Array(episode.num_steps).fill(NaN);
    state.cursor = Math.min(state.cursor ?? 0, episode.num_steps - 1);
    document.body.dataset.episode = episode.episode_id;
    $("episode-info").textContent = `${episode.episode_id} · ${episode.task}/${episode.episode_type} · ` +
      `${episode.policy_name} · ${episode.num_steps} steps · ${episode.end_reason || "?"}` +
      (episode.env_success ? " · env success" : "");
    const names = episode.cameras.map((c) => c.name);
    $("camera").replaceChildren(...names.map((n) => new Option(n, n)));
    const camera = [localStorage.getItem(STORE.camera)].find((c) => names.includes(c)) || names[0];
    drawSketch();
    updateControls();
    if (!camera) { setVideoMessage("this episode has no camera streams"); return; }
    $("camera").value = camera;
    await loadFrames(camera, token);
    prefetchNext();
  }

  async function loadFrames(camera, token) {
    const id = state.episode.episode_id;
    setVideoMessage("loading frames…");
    delete document.body.dataset.framesReady;
    let shape, data;
    try {
      const resp = await api(`/api/episodes/${id}/frames?camera=${encodeURIComponent(camera)}`);
      shape = (resp.headers.get("X-Frame-Shape") || "").split(",").map(Number);
      data = new Uint8Array(await resp.arrayBuffer());
    } catch (e) {
      if (token !== state.loadToken) return;
      setVideoMessage("could not load the frames");
      showError(`frames of ${camera}: ${e.message}`);
      return;
    }
    if (token !== state.loadToken) return;
    const [T, H, W, C] = shape;
    if (shape.length !== 4 || C !== 3 || data.length !== T * H * W * 3 || T !== state.episode.num_steps) {
      setVideoMessage("frames have an unexpected shape");
      showError(`frames of ${camera}: shape ${shape} for ${data.length} bytes and ${state.episode.num_steps} steps`);
      return;
    }
    state.frames = { T, H, W, data, images: new Array(T) };
    const video = $("video");
    video.width = W;
    video.height = H;
    video.style.aspectRatio = `${W} / ${H}`;
    setVideoMessage("");
    showFrame(state.cursor ?? 0);
    document.body.dataset.framesReady = camera;
  }

  function prefetchNext() {
    // Warms the server's episode cache, so the next episode opens without waiting for NES.
    const next = state.queue[nextIndex()];
    if (next && next.episode_id !== state.episode?.episode_id) {
      fetch(`/api/episodes/${next.episode_id}`).catch(() => {});
    }
  }

  function showFrame(t) {
    const f = state.frames;
    if (!f) return;
    t = Math.max(0, Math.min(f.T - 1, t));
    let image = f.images[t];
    if (!image) {  // RGB -> RGBA, once per frame
      image = new ImageData(f.W, f.H);
      const src = f.data.subarray(t * f.H * f.W * 3, (t + 1) * f.H * f.W * 3);
      const dst = image.data;
      for (let p = 0, q = 0; p < src.length; p += 3, q += 4) {
        dst[q] = src[p]; dst[q + 1] = src[p + 1]; dst[q + 2] = src[p + 2]; dst[q + 3] = 255;
      }
      f.images[t] = image;
    }
    $("video").getContext("2d").putImageData(image, 0, 0);
    $("video").dataset.step = String(t);
  }

  // ---------------------------------------------------------------- the sketch strip

  const numSteps = () => (state.episode ? state.episode.num_steps : 0);
  const clamp = (x, lo, hi) => Math.max(lo, Math.min(hi, x));

  function sample(event) {
    // The pointer as a fractional step (step t spans [t, t+1) of T equal columns; its centre is t + 0.5)
    // and a value in [0, 1].
    const r = $("sketch").getBoundingClientRect();
    const T = numSteps();
    const s = clamp(((event.clientX - r.left) / r.width) * T - 0.5, 0, T - 1);
    const v = clamp(1 - (event.clientY - r.top - PAD) / (r.height - 2 * PAD), 0, 1);
    return { s, v };
  }

  function paintSegment(a, b) {
    // Linear in step between two samples: a fast stroke leaves no undrawn steps between them.
    const values = state.values;
    const lo = Math.round(Math.min(a.s, b.s));
    const hi = Math.round(Math.max(a.s, b.s));
    for (let t = lo; t <= hi; t++) {
      const f = b.s === a.s ? 1 : clamp((t - a.s) / (b.s - a.s), 0, 1);
      values[t] = a.v + (b.v - a.v) * f;
    }
    state.sketchId = null;  // a changed drawing is a new sketch
  }

  function moveCursor(p) {
    state.cursor = Math.round(p.s);
    state.cursorValue = p.v;
    showFrame(state.cursor);
  }

  function onPointerDown(event) {
    if (!state.values || event.button !== 0) return;
    event.preventDefault();
    const canvas = $("sketch");
    canvas.focus({ preventScroll: true });
    canvas.setPointerCapture(event.pointerId);  // keeps drawing (clamped) when the stroke overshoots an edge
    const p = sample(event);
    paintSegment(p, p);
    state.stroke = p;
    moveCursor(p);
    redraw();
  }

  function onPointerMove(event) {
    if (!state.episode) return;
    const events = state.stroke && event.getCoalescedEvents ? event.getCoalescedEvents() : [];
    for (const e of events.length ? events : [event]) {
      const p = sample(e);
      if (state.stroke) {
        paintSegment(state.stroke, p);
        state.stroke = p;
      }
      moveCursor(p);
    }
    redraw();
  }

  function onPointerUp(event) {
    if (!state.stroke) return;
    state.stroke = null;
    const canvas = $("sketch");
    if (canvas.hasPointerCapture(event.pointerId)) canvas.releasePointerCapture(event.pointerId);
    saveDraft();
    redraw();
  }

  function redraw() {
    drawSketch();
    updateControls();
  }

  function drawSketch() {
    const canvas = $("sketch");
    const dpr = window.devicePixelRatio || 1;
    const w = canvas.clientWidth;
    const h = canvas.clientHeight;
    if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
      canvas.width = Math.round(w * dpr);
      canvas.height = Math.round(h * dpr);
    }
    const ctx = canvas.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, w, h);
    const yOf = (v) => PAD + (1 - v) * (h - 2 * PAD);
    const threshold = state.config.success_threshold;

    // success band: the goal is achieved above the threshold
    ctx.fillStyle = "rgba(46, 139, 87, 0.16)";
    ctx.fillRect(0, 0, w, yOf(threshold));
    ctx.strokeStyle = "rgba(46, 139, 87, 0.7)";
    ctx.setLineDash([4, 3]);
    ctx.beginPath(); ctx.moveTo(0, yOf(threshold)); ctx.lineTo(w, yOf(threshold)); ctx.stroke();
    ctx.setLineDash([]);
    ctx.font = "11px system-ui, sans-serif";
    ctx.fillStyle = "rgba(46, 139, 87, 0.95)";
    ctx.textAlign = "right";
    ctx.fillText(`success (> ${threshold})`, w - 6, yOf(threshold) - 4);
    ctx.textAlign = "left";
    ctx.strokeStyle = "#ececef";
    ctx.fillStyle = "#9a9aa0";
    for (const v of [0, 0.25, 0.5, 0.75, 1]) {
      ctx.beginPath(); ctx.moveTo(0, yOf(v)); ctx.lineTo(w, yOf(v)); ctx.stroke();
      ctx.fillText(v.toFixed(2), 4, yOf(v) + (v === 1 ? 10 : -2));
    }
    const T = numSteps();
    if (!T || !state.values) {
      ctx.fillStyle = "#9a9aa0";
      ctx.textAlign = "center";
      ctx.fillText(state.index < 0 ? "no episode" : "loading…", w / 2, h / 2);
      ctx.textAlign = "left";
      return;
    }
    const xOf = (t) => ((t + 0.5) / T) * w;
    const values = state.values;

    // steps not drawn yet: a red strip along the bottom and a faint tint
    for (let t = 0; t < T; t++) {
      if (!Number.isNaN(values[t])) continue;
      let end = t;
      while (end + 1 < T && Number.isNaN(values[end + 1])) end++;
      const x0 = (t / T) * w;
      const x1 = ((end + 1) / T) * w;
      ctx.fillStyle = "rgba(179, 38, 30, 0.05)";
      ctx.fillRect(x0, 0, x1 - x0, h);
      ctx.fillStyle = "rgba(179, 38, 30, 0.55)";
      ctx.fillRect(x0, h - 4, x1 - x0, 4);
      t = end;
    }

    // earlier sketches of this episode for this task, faint
    if ($("show-others").checked) {
      for (const other of state.episode.sketches) {
        if (other.task !== state.task || !other.values || other.values.length !== T) continue;
        ctx.strokeStyle = "rgba(90, 90, 100, 0.35)";
        ctx.lineWidth = 1.5;
        ctx.beginPath();
        other.values.forEach((v, t) => (t ? ctx.lineTo(xOf(t), yOf(v)) : ctx.moveTo(xOf(t), yOf(v))));
        ctx.stroke();
        ctx.fillStyle = "rgba(90, 90, 100, 0.7)";
        ctx.fillText(other.annotator, Math.min(xOf(T - 1) - 40, w - 60), yOf(other.values[T - 1]) - 4);
      }
    }

    // this drawing, broken where steps are missing
    ctx.strokeStyle = "#2a62c9";
    ctx.fillStyle = "#2a62c9";
    ctx.lineWidth = 2.5;
    ctx.lineJoin = "round";
    for (let t = 0; t < T; t++) {
      if (Number.isNaN(values[t])) continue;
      let end = t;
      while (end + 1 < T && !Number.isNaN(values[end + 1])) end++;
      if (end === t) {
        ctx.beginPath(); ctx.arc(xOf(t), yOf(values[t]), 2.5, 0, 2 * Math.PI); ctx.fill();
      } else {
        ctx.beginPath();
        ctx.moveTo(xOf(t), yOf(values[t]));
        for (let k = t + 1; k <= end; k++) ctx.lineTo(xOf(k), yOf(values[k]));
        ctx.stroke();
      }
      t = end;
    }
    ctx.lineWidth = 1;

    // the cursor: the step whose frame is shown
    if (state.cursor !== null) {
      const x = xOf(state.cursor);
      ctx.strokeStyle = "rgba(29, 29, 31, 0.55)";
      ctx.beginPath(); ctx.moveTo(x, 0); ctx.lineTo(x, h); ctx.stroke();
      const v = values[state.cursor];
      if (!Number.isNaN(v)) {
        ctx.fillStyle = "#1d1d1f";
        ctx.beginPath(); ctx.arc(x, yOf(v), 3.5, 0, 2 * Math.PI); ctx.fill();
      }
    }
  }

  function coverage() {
    if (!state.values) return { drawn: 0, total: 0 };
    let drawn = 0;
    for (const v of state.values) if (!Number.isNaN(v)) drawn++;
    return { drawn, total: state.values.length };
  }

  function updateControls() {
    const T = numSteps();
    const { drawn, total } = coverage();
    const cursor = $("cursor");
    if (T && state.cursor !== null) {
      const drawnValue = state.values ? state.values[state.cursor] : NaN;
      cursor.textContent = `step ${state.cursor} / ${T - 1} · cursor ${(state.cursorValue ?? 0).toFixed(2)} · ` +
        `drawn ${Number.isNaN(drawnValue) ? "–" : drawnValue.toFixed(2)}`;
    } else {
      cursor.textContent = "step – · value –";
    }
    const cov = $("coverage");
    cov.textContent = total ? `${drawn} / ${total} steps drawn` : "";
    cov.classList.toggle("incomplete", total > 0 && drawn < total);
    const reason = submitBlocker();
    const button = $("submit");
    button.disabled = reason !== null;
    button.title = reason || "store this sketch in NES";
  }

  function annotatorName() { return $("annotator").value.trim(); }

  function submitBlocker() {
    if (!state.episode || !state.values) return "no episode open";
    if (state.submitting) return "storing…";
    if (!ID_RE.test(annotatorName())) return "enter your annotator name (letters, digits, _ . -)";
    if (!state.task) return "choose a task";
    const { drawn, total } = coverage();
    if (drawn < total) return `${total - drawn} steps are not drawn yet (draw them, or press f to fill gaps)`;
    return null;
  }

  // ---------------------------------------------------------------- actions

  async function submit() {
    const reason = submitBlocker();
    if (reason) { setStatus(`cannot submit: ${reason}`, "error"); return; }
    const episode = state.episode;
    state.sketchId = state.sketchId || randomHex32();
    const body = { episode_id: episode.episode_id, task: state.task, annotator: annotatorName(),
                   values: Array.from(state.values), sketch_id: state.sketchId };
    state.submitting = true;
    updateControls();
    setStatus("storing…");
    try {
      const resp = await api("/api/sketches", { method: "POST", headers: { "Content-Type": "application/json" },
                                                body: JSON.stringify(body) });
      const reply = await resp.json();
      setStatus(`${reply.status}: ${body.annotator}'s sketch of ${episode.episode_id.slice(0, 8)} for ${body.task}`, "ok");
      document.body.dataset.lastSubmit = `${reply.status} ${episode.episode_id}`;
      state.done.add(episode.episode_id);
      state.drafts.delete(draftKey(episode.episode_id));
      state.values = null;  // so advancing does not keep it as a draft
      loadCounts();
      state.submitting = false;
      advance();
    } catch (e) {
      setStatus(`not stored: ${e.message}`, "error");
    } finally {
      state.submitting = false;
      updateControls();
    }
  }

  function nextIndex() {
    // The next episode after the open one that is neither done nor skipped, wrapping round to the open
    // one itself last; -1 if none is left.
    const n = state.queue.length;
    for (let k = 1; k <= n; k++) {
      const j = (state.index + k + n) % n;
      const id = state.queue[j].episode_id;
      if (!state.done.has(id) && !state.skipped.has(id)) return j;
    }
    return -1;
  }

  function advance() {
    const j = nextIndex();
    if (j < 0) closeEpisode("queue done: reload it, or change the task or the filter");
    else if (j !== state.index || !state.episode) openEpisode(j);
    else setStatus("this is the only episode left in the queue");
  }

  function skip() {
    if (!state.episode) return;
    state.skipped.add(state.episode.episode_id);
    state.drafts.delete(draftKey(state.episode.episode_id));
    state.values = null;
    setStatus(`skipped ${state.episode.episode_id.slice(0, 8)}`);
    advance();
  }

  function clearDrawing() {
    if (!state.values) return;
    state.values.fill(NaN);
    state.sketchId = null;
    state.drafts.delete(draftKey(state.episode.episode_id));
    redraw();
  }

  function fillGaps() {
    // Straight lines across interior gaps; the first and last drawn values extend to the ends.
    const values = state.values;
    if (!values) return;
    const drawn = [];
    values.forEach((v, t) => { if (!Number.isNaN(v)) drawn.push(t); });
    if (!drawn.length) { setStatus("draw something first: there is nothing to fill from", "error"); return; }
    for (let t = 0; t < drawn[0]; t++) values[t] = values[drawn[0]];
    for (let t = drawn[drawn.length - 1] + 1; t < values.length; t++) values[t] = values[drawn[drawn.length - 1]];
    for (let k = 0; k + 1 < drawn.length; k++) {
      const a = drawn[k], b = drawn[k + 1];
      for (let t = a + 1; t < b; t++) values[t] = values[a] + ((values[b] - values[a]) * (t - a)) / (b - a);
    }
    state.sketchId = null;
    saveDraft();
    redraw();
  }

  function stepCursor(delta) {
    const T = numSteps();
    if (!T) return;
    state.cursor = clamp((state.cursor ?? 0) + delta, 0, T - 1);
    showFrame(state.cursor);
    redraw();
  }

  function onKey(event) {
    if (event.ctrlKey || event.metaKey || event.altKey) return;
    const tag = event.target.tagName;
    if (tag === "INPUT" || tag === "TEXTAREA" || tag === "SELECT") return;  // typing, not commanding
    const key = event.key.length === 1 ? event.key.toLowerCase() : event.key;
    const actions = { Enter: submit, n: advance, s: skip, c: clearDrawing, f: fillGaps,
                      ArrowLeft: () => stepCursor(-1), ArrowRight: () => stepCursor(1) };
    const action = actions[key];
    if (!action) return;
    event.preventDefault();  // also keeps Enter on a focused button from clicking it a second time
    action();
  }

  // ---------------------------------------------------------------- wiring

  function bind() {
    const sketch = $("sketch");
    sketch.addEventListener("pointerdown", onPointerDown);
    sketch.addEventListener("pointermove", onPointerMove);
    sketch.addEventListener("pointerup", onPointerUp);
    sketch.addEventListener("pointercancel", onPointerUp);
    document.addEventListener("keydown", onKey);
    window.addEventListener("resize", drawSketch);
    $("submit").addEventListener("click", submit);
    $("fill").addEventListener("click", fillGaps);
    $("clear").addEventListener("click", clearDrawing);
    $("skip").addEventListener("click", skip);
    $("next").addEventListener("click", advance);
    $("refresh").addEventListener("click", () => { loadQueue(); loadCounts(); });
    $("apply-filter").addEventListener("click", loadQueue);
    $("reset-filter").addEventListener("click", () => { $("filter").value = ""; loadQueue(); });
    $("show-others").addEventListener("change", drawSketch);
    $("task").addEventListener("change", () => {
      state.task = $("task").value;
      localStorage.setItem(STORE.task, state.task);
      state.done.clear();
      loadQueue();
    });
    $("camera").addEventListener("change", () => {
      const camera = $("camera").value;
      localStorage.setItem(STORE.camera, camera);
      if (state.episode) loadFrames(camera, state.loadToken);
    });
    const annotator = $("annotator");
    annotator.addEventListener("input", () => {
      const name = annotatorName();
      const ok = ID_RE.test(name);
      annotator.classList.toggle("invalid", !ok && name !== "");
      $("annotator-hint").textContent = ok || !name ? "" : "letters, digits, _ . - only (up to 64)";
      if (ok) localStorage.setItem(STORE.annotator, name);
      updateControls();
    });
    window.addEventListener("error", (e) => showError(`page error: ${e.message}`));
    window.addEventListener("unhandledrejection", (e) => showError(`page error: ${e.reason?.message || e.reason}`));
  }

  async function init() {
    bind();
    drawSketch();
    try {
      state.config = await getJson("/api/config");
    } catch (e) {
      showError(`${e.message}. Is \`flywheel sketch\` still running?`);
      return;
    }
    $("default-where").textContent = state.config.default_where;
    $("filter").value = state.config.filter || "";
    $("annotator").value = state.config.annotator || localStorage.getItem(STORE.annotator) || "";
    await loadTasks();
    loadCounts();
    if (state.task) await loadQueue();
    document.body.dataset.ready = "1";
  }

  init();
})();
