// hil live dashboard: reads the daemon's WebSocket (/ws), draws the plots with uPlot (vendored and
// served by the daemon under /static/vendor/: the page must work on a rig's offline network; drag to
// zoom, a cursor with the values in each chart's legend), and sends E-STOP / CLEAR to the HTTP API
// with the bearer token typed into the page.
"use strict";

(() => {
  const WINDOW_S = 20; // rig time shown on the time plots
  const MAX_TICKS = 20000; // hard cap on the tick buffer (a lockstep run floods the feed)
  const MAX_EPISODES = 50000;
  const STALE_MS = 1500; // no message for this long: the numbers shown may be out of date
  const DEAD_MS = 5000; // ... for this long: assume a half-open socket and reconnect
  const RETRY_MIN_MS = 500;
  const RETRY_MAX_MS = 5000;
  const POST_TIMEOUT_MS = 5000; // the API answers within ~2 s (503 if the loop did not apply it)
  const TOKEN_KEY = "hil.dashboard.token";

  // Which sensors the two state plots show, by name (index 0 and 1 if a rig names them otherwise).
  const SENSORS = {
    beam: [["ball_position_m", "ball position"], ["beam_angle_rad", "beam angle"]],
    gripper: [["slip_mm_s", "slip"], ["force_mN", "force"]],
  };
  // Display units: millimetres and degrees read better than metres and radians on a small beam.
  const DISPLAY_UNITS = { m: ["mm", 1000], rad: ["deg", 180 / Math.PI] };

  const MODE_COLOURS = {
    active: "#2e9e4f",
    fault: "#e07b16",
    estop: "#d32f2f",
    inactive: "#6b7079",
  };
  const COLOURS = { grid: "#2f353d", axis: "#8a919c", text: "#8a919c", a: "#4fc3f7", b: "#ffb74d",
    command: "#ce93d8", reward: "#aed581", episodes: "#4fc3f7", mean: "#ffb74d" };

  const $ = (id) => document.getElementById(id);

  // -- state ------------------------------------------------------------------------------------
  const state = {
    kind: "",
    sensorNames: [],
    sensorUnits: [],
    channels: [], // [{index, label, unit, scale}] for plot A and B
    ticks: [], // tick objects from the server, oldest first
    t0: null, // rig time of the first tick shown: the time plots' zero
    episodes: [], // ticks per episode, oldest first
    episodesDropped: 0, // episodes trimmed off the front (so the x axis keeps true indices)
    lastMessageAt: 0,
    connected: false,
    dirty: true,
  };

  function setupChannels() {
    const wanted = SENSORS[state.kind] || [];
    state.channels = [0, 1].map((slot) => {
      const [name, label] = wanted[slot] || [state.sensorNames[slot] || `sensor ${slot}`, null];
      let index = state.sensorNames.indexOf(name);
      if (index < 0) index = slot;
      const rawUnit = state.sensorUnits[index] || "";
      const [unit, scale] = DISPLAY_UNITS[rawUnit] || [rawUnit, 1];
      const title = label || state.sensorNames[index] || `sensor ${index}`;
      return { index, label: title, unit, scale };
    });
    $("caption-a").textContent = caption(state.channels[0]);
    $("caption-b").textContent = caption(state.channels[1]);
  }

  const caption = (ch) => (ch.unit && ch.unit !== "1" ? `${ch.label} (${ch.unit})` : ch.label);

  // -- plotting (uPlot) -------------------------------------------------------------------------
  const CHART_HEIGHT = 180;
  const AXIS = {
    stroke: COLOURS.text,
    font: "11px system-ui, sans-serif",
    grid: { stroke: COLOURS.grid, width: 1 },
    ticks: { stroke: COLOURS.grid, width: 1 },
  };
  // A legend value: at the cursor, or the newest one while the cursor is elsewhere.
  const legendValue = (format) => (u, v, si, idx) => {
    if (idx === null || idx === undefined) {
      const values = u.data[si];
      v = values && values.length ? values[values.length - 1] : null;
    }
    return v === null || v === undefined ? "–" : format(v);
  };
  const INTEGER_STEPS = [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000, 20000, 50000];

  // What the plots show: following the newest data, or a range the operator zoomed into. The time
  // plots share one view (and one cursor), the learning curve has its own.
  const views = { time: { follow: true, range: null }, episodes: { follow: true, range: null } };

  // y range of the visible data, padded; `includeZero` keeps the zero line in view.
  function yRange(includeZero) {
    return (u, min, max) => {
      if (min === null || max === null || !Number.isFinite(min) || !Number.isFinite(max)) return [-1, 1];
      if (includeZero) {
        min = Math.min(min, 0);
        max = Math.max(max, 0);
      }
      if (max - min < 1e-12) {
        const pad = Math.abs(max) > 1e-12 ? Math.abs(max) * 0.1 : 1;
        return [min - pad, max + pad];
      }
      const pad = (max - min) * 0.08;
      return [min - pad, max + pad];
    };
  }

  // Shaded spans of rig time where the mode was not "active", behind the series.
  function drawBands(u) {
    const bands = u.hilBands || [];
    if (!bands.length) return;
    const { ctx, bbox } = u;
    ctx.save();
    for (const band of bands) {
      const a = Math.max(u.valToPos(band.from, "x", true), bbox.left);
      const b = Math.min(u.valToPos(band.to, "x", true), bbox.left + bbox.width);
      if (b > a) {
        ctx.fillStyle = band.colour;
        ctx.fillRect(a, bbox.top, b - a, bbox.height);
      }
    }
    ctx.restore();
  }

  // A drag selects a range: zoom that view into it (every chart of the view), stop following.
  function onSelect(viewName) {
    return (u) => {
      const sel = u.select;
      if (sel.width < 3) return;
      const view = views[viewName];
      view.follow = false;
      view.range = [u.posToVal(sel.left, "x"), u.posToVal(sel.left + sel.width, "x")];
      u.setSelect({ left: 0, top: 0, width: 0, height: 0 }, false);
      showView();
      state.dirty = true;
    };
  }

  function showView() {
    const zoomed = !views.time.follow || !views.episodes.follow;
    $("view").textContent = zoomed
      ? "zoomed: double-click a plot to follow live again."
      : `live: the last ${WINDOW_S} s of rig time (0 s: the first tick shown). Drag across a plot to zoom ` +
        "(the time plots together), double-click to follow live again.";
  }

  // series: [{label, stroke, width, points, digits, unit}]; the first entry of data is x.
  function makeChart(elementId, xLabel, xFormat, series, { viewName, includeZero, integerX }) {
    const el = $(elementId);
    const opts = {
      width: Math.max(200, el.clientWidth),
      height: CHART_HEIGHT,
      legend: { show: true, live: true },
      // Drag selects (onSelect zooms the view); the time plots share one cursor.
      cursor: { drag: { x: true, y: false, setScale: false }, ...(viewName === "time" ? { sync: { key: "hil-time" } } : {}) },
      scales: { x: { time: false, auto: false, min: 0, max: WINDOW_S }, y: { range: yRange(includeZero) } },
      axes: [
        { ...AXIS, values: (u, splits) => splits.map(xFormat), ...(integerX ? { incrs: INTEGER_STEPS } : {}) },
        { ...AXIS, size: 56 },
      ],
      series: [
        { label: xLabel, value: legendValue(xFormat) },
        ...series.map((s) => ({
          label: s.label,
          stroke: s.stroke,
          width: s.width || 1.5,
          points: s.points ? { show: true, size: 4, fill: s.stroke } : { show: false },
          value: legendValue((v) => v.toFixed(s.digits === undefined ? 3 : s.digits) + (s.unit ? " " + s.unit : "")),
          spanGaps: false,
        })),
      ],
      hooks: { drawClear: [drawBands], setSelect: [onSelect(viewName)] },
    };
    const data = [[], ...series.map(() => [])];
    const u = new uPlot(opts, data, el);
    u.hilBands = [];
    u.over.addEventListener("dblclick", () => {
      views[viewName].follow = true;
      views[viewName].range = null;
      showView();
      state.dirty = true;
    });
    return u;
  }

  const timeFormat = (v) => `${+v.toFixed(3)} s`;
  const episodeFormat = (v) => String(Math.round(v));
  let charts = null; // made at the first hello, when the sensors' names and units are known

  function makeCharts() {
    const time = { viewName: "time" };
    const a = state.channels[0];
    const b = state.channels[1];
    const beam = state.kind === "beam";
    charts = {
      a: makeChart("plot-a", "time", timeFormat, [{ label: a.label, stroke: COLOURS.a, unit: a.unit }],
        { ...time, includeZero: beam }),
      b: makeChart("plot-b", "time", timeFormat, [{ label: b.label, stroke: COLOURS.b, unit: b.unit }],
        { ...time, includeZero: beam }),
      command: makeChart("plot-command", "time", timeFormat,
        [{ label: "command", stroke: COLOURS.command, unit: "V", digits: 2 }], { ...time, includeZero: true }),
      reward: makeChart("plot-reward", "time", timeFormat,
        [{ label: "reward", stroke: COLOURS.reward }], { ...time, includeZero: true }),
      episodes: makeChart("plot-episodes", "episode", episodeFormat, [
        { label: "ticks per episode", stroke: COLOURS.episodes, width: 1, points: true, digits: 0 },
        { label: "mean of 10", stroke: COLOURS.mean, width: 2, digits: 1 },
      ], { viewName: "episodes", includeZero: true, integerX: true }),
    };
  }

  function dropCharts() {
    if (charts) for (const u of Object.values(charts)) u.destroy();
    charts = null;
  }

  // Mode spans (rig time less t0) where the loop was not in control.
  function modeBands(ticks, t0) {
    const bands = [];
    let start = null;
    let mode = null;
    for (const tk of ticks) {
      if (tk.t === null) continue;
      if (tk.mode !== mode) {
        if (start !== null && mode !== "active") bands.push({ from: start - t0, to: tk.t - t0, mode });
        start = tk.t;
        mode = tk.mode;
      }
    }
    const last = ticks.length ? ticks[ticks.length - 1].t : null;
    if (start !== null && mode !== "active" && last !== null) bands.push({ from: start - t0, to: last - t0, mode });
    return bands.map((b) => ({ ...b, colour: (MODE_COLOURS[b.mode] || MODE_COLOURS.inactive) + "40" }));
  }

  function show(u, data, range, bands) {
    u.hilBands = bands || [];
    u.batch(() => {
      u.setData(data, false);
      u.setScale("x", { min: range[0], max: range[1] });
      // The legend follows the cursor; without one over this chart it shows the newest values.
      if (u.cursor.idx === null || u.cursor.idx === undefined) u.setLegend({ idx: null });
    });
  }

  function render() {
    if (!charts) return;
    const ticks = state.ticks.filter((tk) => tk.t !== null);
    if (state.t0 === null && ticks.length) state.t0 = ticks[0].t;
    const t0 = state.t0 || 0;
    const last = ticks.length ? ticks[ticks.length - 1].t - t0 : 0;
    const time = views.time;
    const range = time.follow || !time.range ? [last - WINDOW_S, last] : time.range;
    const xs = ticks.map((tk) => tk.t - t0);
    const bands = modeBands(ticks, t0);
    const obs = (ch) =>
      ticks.map((tk) => {
        const v = tk.obs[ch.index];
        return v === null || v === undefined ? null : v * ch.scale;
      });
    show(charts.a, [xs, obs(state.channels[0])], range, bands);
    show(charts.b, [xs, obs(state.channels[1])], range, bands);
    show(charts.command, [xs, ticks.map((tk) => tk.command)], range, bands);
    show(charts.reward, [xs, ticks.map((tk) => tk.reward)], range, bands);

    const eps = state.episodes;
    const first = state.episodesDropped + 1;
    const exs = eps.map((_, i) => first + i);
    const view = views.episodes;
    const eRange = view.follow || !view.range ? [first - 0.5, Math.max(first + eps.length - 0.5, first + 0.5)] : view.range;
    show(charts.episodes, [exs, eps, movingMean(eps, 10)], eRange);
  }

  function resize() {
    if (!charts) return;
    for (const [name, u] of Object.entries(charts)) {
      const width = Math.max(200, $(`plot-${name}`).clientWidth);
      if (width !== u.width) u.setSize({ width, height: CHART_HEIGHT });
    }
  }

  function movingMean(values, n) {
    const out = [];
    let sum = 0;
    for (let i = 0; i < values.length; i++) {
      sum += values[i];
      if (i >= n) sum -= values[i - n];
      out.push(sum / Math.min(i + 1, n));
    }
    return out;
  }

  function frame() {
    if (state.dirty) {
      state.dirty = false;
      resize();
      render();
    }
    requestAnimationFrame(frame);
  }

  // -- live numbers -----------------------------------------------------------------------------
  const fmt = (v, digits, unit) => (v === null || v === undefined ? "–" : v.toFixed(digits) + (unit || ""));

  function showMode(mode) {
    const el = $("mode");
    el.textContent = mode;
    el.className = "mode mode-" + (MODE_COLOURS[mode] ? mode : "inactive") + (state.connected ? "" : " stale");
  }

  function setConnected(up, text) {
    state.connected = up;
    const el = $("conn");
    el.textContent = text;
    el.className = "conn " + (up ? "conn-up" : "conn-down");
    $("mode").classList.toggle("stale", !up);
  }

  // -- messages ---------------------------------------------------------------------------------
  function onHello(msg) {
    // A (re)connect starts afresh: the server sends its whole recent history next.
    state.kind = msg.kind;
    state.sensorNames = msg.sensor_names || [];
    state.sensorUnits = msg.sensor_units || [];
    state.ticks = [];
    state.t0 = null;
    state.episodes = [];
    state.episodesDropped = 0;
    $("rig").textContent = msg.rig;
    $("kind").textContent = msg.kind;
    document.title = `hil ${msg.rig}`;
    setupChannels();
    dropCharts(); // the sensors' names and units may differ after a reconnect
    makeCharts();
    state.dirty = true;
  }

  function onUpdate(msg) {
    const ticks = state.ticks;
    for (const tk of msg.ticks) {
      // Rig time going backwards means a new run behind the same server: drop the old trace.
      if (ticks.length && tk.t !== null && ticks[ticks.length - 1].t !== null && tk.t < ticks[ticks.length - 1].t) {
        ticks.length = 0;
        state.t0 = null;
      }
      ticks.push(tk);
    }
    const last = ticks.length ? ticks[ticks.length - 1] : null;
    if (last && last.t !== null) {
      const keepFrom = last.t - WINDOW_S - 1;
      let drop = 0;
      while (drop < ticks.length && (ticks[drop].t === null || ticks[drop].t < keepFrom)) drop++;
      if (drop) ticks.splice(0, drop);
    }
    if (ticks.length > MAX_TICKS) ticks.splice(0, ticks.length - MAX_TICKS);

    if (msg.episodes.length) {
      state.episodes.push(...msg.episodes);
      if (state.episodes.length > MAX_EPISODES) {
        const drop = state.episodes.length - MAX_EPISODES;
        state.episodes.splice(0, drop);
        state.episodesDropped += drop;
      }
    }

    showMode(msg.mode);
    $("ticks").textContent = String(msg.ticks_total);
    $("failures").textContent = String(msg.failures);
    $("longest").textContent = String(msg.longest_run_ticks);
    $("run").textContent = String(msg.run_ticks);
    $("learning").textContent = msg.learning ? "on" : "off (frozen)";
    if (last) {
      $("command").textContent = fmt(last.command, 2, " V");
      $("reward").textContent = fmt(last.reward, 3);
    }
    state.dirty = true;
  }

  // -- WebSocket with automatic reconnect -------------------------------------------------------
  let socket = null;
  let retryMs = RETRY_MIN_MS;

  function connect() {
    const url = (location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws";
    const ws = new WebSocket(url);
    socket = ws;
    setConnected(false, "connecting");
    ws.onopen = () => {
      retryMs = RETRY_MIN_MS;
      state.lastMessageAt = Date.now();
      setConnected(true, "live");
    };
    ws.onmessage = (ev) => {
      let msg;
      try {
        msg = JSON.parse(ev.data);
      } catch (err) {
        console.warn("hil dashboard: bad message", err);
        return;
      }
      state.lastMessageAt = Date.now();
      if (!state.connected) setConnected(true, "live");
      if (msg.type === "hello") onHello(msg);
      else if (msg.type === "update") onUpdate(msg);
    };
    ws.onclose = () => {
      if (socket !== ws) return; // an old socket we already gave up on
      socket = null;
      setConnected(false, `disconnected: retrying in ${(retryMs / 1000).toFixed(1)} s`);
      setTimeout(connect, retryMs);
      retryMs = Math.min(retryMs * 2, RETRY_MAX_MS);
    };
    // onerror is always followed by onclose, which does the reconnecting.
  }

  // A socket can stay "open" while nothing arrives (network gone without a FIN): flag the numbers
  // as stale, and after a while drop the socket so onclose reconnects.
  setInterval(() => {
    if (!socket || socket.readyState !== WebSocket.OPEN) return;
    const quiet = Date.now() - state.lastMessageAt;
    if (quiet > DEAD_MS) socket.close();
    else if (quiet > STALE_MS && state.connected) setConnected(false, "stale: no updates");
  }, 500);

  // -- E-STOP / CLEAR ---------------------------------------------------------------------------
  function loadToken() {
    try {
      return sessionStorage.getItem(TOKEN_KEY) || "";
    } catch {
      return ""; // storage disabled: the field still works for this page
    }
  }

  function saveToken(value) {
    try {
      if (value) sessionStorage.setItem(TOKEN_KEY, value);
      else sessionStorage.removeItem(TOKEN_KEY);
    } catch {
      /* storage disabled */
    }
  }

  function showReply(text, ok) {
    const el = $("reply");
    el.textContent = `${new Date().toLocaleTimeString()} ${text}`;
    el.className = "reply " + (ok === null ? "" : ok ? "ok" : "error");
  }

  async function post(path, label) {
    const token = $("token").value.trim();
    const headers = { "Content-Type": "application/json" };
    if (token) headers.Authorization = "Bearer " + token;
    showReply(`${label}: sending…`, null);
    const abort = new AbortController();
    const timer = setTimeout(() => abort.abort(), POST_TIMEOUT_MS);
    try {
      const resp = await fetch(path, { method: "POST", headers, body: "{}", cache: "no-store", signal: abort.signal });
      const text = await resp.text();
      let body = text;
      try {
        body = JSON.stringify(JSON.parse(text));
      } catch {
        /* not JSON: show it as it came */
      }
      showReply(`${label}: ${resp.status} ${resp.statusText} ${body}`, resp.ok);
    } catch (err) {
      showReply(`${label}: request failed: ${err.name === "AbortError" ? "timed out" : err.message}`, false);
    } finally {
      clearTimeout(timer);
    }
  }

  // -- start ------------------------------------------------------------------------------------
  const tokenInput = $("token");
  tokenInput.value = loadToken();
  tokenInput.addEventListener("input", () => saveToken(tokenInput.value.trim()));
  $("estop").addEventListener("click", () => post("/estop", "E-STOP"));
  $("clear").addEventListener("click", () => post("/clear", "CLEAR"));
  window.addEventListener("resize", () => {
    state.dirty = true;
  });
  showMode("inactive");
  connect();
  requestAnimationFrame(frame);
})();
