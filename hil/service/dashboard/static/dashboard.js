// hil live dashboard: reads the daemon's WebSocket (/ws), draws the plots on <canvas> with the small
// plotting code below (no libraries: the page must work on a rig's offline network), and sends
// E-STOP / CLEAR to the HTTP API with the bearer token typed into the page.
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

  // -- plotting ---------------------------------------------------------------------------------
  // A step of 1, 2 or 5 times a power of ten giving about `count` intervals over [lo, hi].
  function niceStep(lo, hi, count) {
    const raw = (hi - lo) / Math.max(count, 1);
    const mag = Math.pow(10, Math.floor(Math.log10(raw)));
    const norm = raw / mag;
    return (norm < 1.5 ? 1 : norm < 3.5 ? 2 : norm < 7.5 ? 5 : 10) * mag;
  }

  function formatTick(v, step) {
    const digits = Math.max(0, -Math.floor(Math.log10(step) + 1e-9));
    return Math.abs(v) < step / 2 ? "0" : v.toFixed(Math.min(digits, 6));
  }

  // Padded data range of the finite values in `ys`; `includeZero` keeps the zero line in view.
  function yRange(seriesList, includeZero) {
    let lo = Infinity;
    let hi = -Infinity;
    for (const s of seriesList) {
      for (const y of s.ys) {
        if (y === null || !Number.isFinite(y)) continue;
        if (y < lo) lo = y;
        if (y > hi) hi = y;
      }
    }
    if (!Number.isFinite(lo)) return null; // nothing to show: say so rather than draw a fake axis
    if (includeZero) {
      lo = Math.min(lo, 0);
      hi = Math.max(hi, 0);
    }
    if (hi - lo < 1e-12) {
      const pad = Math.abs(hi) > 1e-12 ? Math.abs(hi) * 0.1 : 1;
      return [lo - pad, hi + pad];
    }
    const pad = (hi - lo) * 0.08;
    return [lo - pad, hi + pad];
  }

  class Plot {
    constructor(canvas) {
      this.canvas = canvas;
      this.ctx = canvas.getContext("2d");
      this.margin = { left: 56, right: 10, top: 10, bottom: 22 };
    }

    // Match the backing store to the displayed size (sharp lines on high-DPI screens).
    resize() {
      const dpr = window.devicePixelRatio || 1;
      const w = Math.max(1, Math.round(this.canvas.clientWidth * dpr));
      const h = Math.max(1, Math.round(this.canvas.clientHeight * dpr));
      if (this.canvas.width !== w || this.canvas.height !== h) {
        this.canvas.width = w;
        this.canvas.height = h;
      }
      this.ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
      this.w = this.canvas.clientWidth;
      this.h = this.canvas.clientHeight;
    }

    // series: [{xs, ys, colour, label, points, width}]; opts: {xRange, xLabel, includeZero, integerX, bands}
    draw(series, opts) {
      this.resize();
      const { ctx, margin: m } = this;
      const pw = this.w - m.left - m.right;
      const ph = this.h - m.top - m.bottom;
      ctx.clearRect(0, 0, this.w, this.h);
      ctx.font = "11px system-ui, sans-serif";
      const [x0, x1] = opts.xRange;
      const yr = yRange(series, opts.includeZero);
      if (yr === null || pw <= 0 || ph <= 0 || !(x1 > x0)) {
        ctx.fillStyle = COLOURS.text;
        ctx.textAlign = "center";
        ctx.textBaseline = "middle";
        ctx.fillText("no data yet", this.w / 2, this.h / 2);
        return;
      }
      const [y0, y1] = yr;
      const sx = (x) => m.left + ((x - x0) / (x1 - x0)) * pw;
      const sy = (y) => m.top + (1 - (y - y0) / (y1 - y0)) * ph;

      // Mode bands first (behind everything): where the loop was not in control.
      for (const band of opts.bands || []) {
        ctx.fillStyle = band.colour;
        const a = Math.max(sx(band.from), m.left);
        const b = Math.min(sx(band.to), m.left + pw);
        if (b > a) ctx.fillRect(a, m.top, b - a, ph);
      }

      // Grid and tick labels.
      ctx.strokeStyle = COLOURS.grid;
      ctx.fillStyle = COLOURS.text;
      ctx.lineWidth = 1;
      const ys = niceStep(y0, y1, Math.max(2, Math.floor(ph / 35)));
      ctx.textAlign = "right";
      ctx.textBaseline = "middle";
      for (let y = Math.ceil(y0 / ys) * ys; y <= y1; y += ys) {
        const py = Math.round(sy(y)) + 0.5;
        ctx.beginPath();
        ctx.moveTo(m.left, py);
        ctx.lineTo(m.left + pw, py);
        ctx.stroke();
        ctx.fillText(formatTick(y, ys), m.left - 6, py);
      }
      let xs = niceStep(x0, x1, Math.max(2, Math.floor(pw / 70)));
      if (opts.integerX) xs = Math.max(xs, 1); // episode numbers: no "episode 1.5"
      ctx.textAlign = "center";
      ctx.textBaseline = "top";
      for (let x = Math.ceil(x0 / xs) * xs; x <= x1 + 1e-9; x += xs) {
        const px = Math.round(sx(x)) + 0.5;
        ctx.beginPath();
        ctx.moveTo(px, m.top);
        ctx.lineTo(px, m.top + ph);
        ctx.stroke();
        ctx.fillText(formatTick(x, xs) + (opts.xLabel || ""), px, m.top + ph + 4);
      }
      if (y0 < 0 && y1 > 0) {
        ctx.strokeStyle = COLOURS.axis;
        const pz = Math.round(sy(0)) + 0.5;
        ctx.beginPath();
        ctx.moveTo(m.left, pz);
        ctx.lineTo(m.left + pw, pz);
        ctx.stroke();
      }

      // Data, clipped to the plot area; null values leave a gap.
      ctx.save();
      ctx.beginPath();
      ctx.rect(m.left, m.top, pw, ph);
      ctx.clip();
      for (const s of series) {
        ctx.strokeStyle = s.colour;
        ctx.fillStyle = s.colour;
        ctx.lineWidth = s.width || 1.5;
        ctx.beginPath();
        let pen = false;
        for (let i = 0; i < s.xs.length; i++) {
          const y = s.ys[i];
          if (y === null || !Number.isFinite(y)) {
            pen = false;
            continue;
          }
          const px = sx(s.xs[i]);
          const py = sy(y);
          if (pen) ctx.lineTo(px, py);
          else ctx.moveTo(px, py);
          pen = true;
        }
        ctx.stroke();
        if (s.points) {
          for (let i = 0; i < s.xs.length; i++) {
            const y = s.ys[i];
            if (y === null || !Number.isFinite(y)) continue;
            ctx.fillRect(sx(s.xs[i]) - 1.5, sy(y) - 1.5, 3, 3);
          }
        }
      }
      ctx.restore();

      // Legend when there is more than one series.
      if (series.length > 1) {
        ctx.textAlign = "right";
        ctx.textBaseline = "top";
        let ly = m.top + 2;
        for (const s of series) {
          ctx.fillStyle = s.colour;
          ctx.fillText(s.label, m.left + pw - 4, ly);
          ly += 13;
        }
      }
    }
  }

  const plots = {
    a: new Plot($("plot-a")),
    b: new Plot($("plot-b")),
    command: new Plot($("plot-command")),
    reward: new Plot($("plot-reward")),
    episodes: new Plot($("plot-episodes")),
  };

  // Shaded spans of rig time where the mode was not "active" (x relative to the newest tick).
  function modeBands(ticks, tNow) {
    const bands = [];
    let start = null;
    let mode = null;
    for (const tk of ticks) {
      if (tk.t === null) continue;
      if (tk.mode !== mode) {
        if (start !== null && mode !== "active") bands.push({ from: start - tNow, to: tk.t - tNow, mode });
        start = tk.t;
        mode = tk.mode;
      }
    }
    if (start !== null && mode !== "active") bands.push({ from: start - tNow, to: 0, mode });
    return bands.map((b) => ({ ...b, colour: (MODE_COLOURS[b.mode] || MODE_COLOURS.inactive) + "40" }));
  }

  function render() {
    const ticks = state.ticks;
    const last = ticks.length ? ticks[ticks.length - 1] : null;
    const tNow = last && last.t !== null ? last.t : 0;
    const shown = ticks.filter((tk) => tk.t !== null && tk.t >= tNow - WINDOW_S);
    const xs = shown.map((tk) => tk.t - tNow);
    const bands = modeBands(shown, tNow);
    const timeOpts = { xRange: [-WINDOW_S, 0], xLabel: " s", bands };
    const obsSeries = (ch, colour) => ({
      xs,
      ys: shown.map((tk) => {
        const v = tk.obs[ch.index];
        return v === null || v === undefined ? null : v * ch.scale;
      }),
      colour,
      label: ch.label,
    });
    if (state.channels.length === 2) {
      plots.a.draw([obsSeries(state.channels[0], COLOURS.a)], { ...timeOpts, includeZero: state.kind === "beam" });
      plots.b.draw([obsSeries(state.channels[1], COLOURS.b)], { ...timeOpts, includeZero: state.kind === "beam" });
    }
    plots.command.draw([{ xs, ys: shown.map((tk) => tk.command), colour: COLOURS.command, label: "command" }],
      { ...timeOpts, includeZero: true });
    plots.reward.draw([{ xs, ys: shown.map((tk) => tk.reward), colour: COLOURS.reward, label: "reward" }],
      { ...timeOpts, includeZero: true });

    const eps = state.episodes;
    const first = state.episodesDropped + 1;
    const exs = eps.map((_, i) => first + i);
    const mean = movingMean(eps, 10);
    plots.episodes.draw(
      [
        { xs: exs, ys: eps, colour: COLOURS.episodes, label: "ticks per episode", points: true, width: 1 },
        { xs: exs, ys: mean, colour: COLOURS.mean, label: "mean of 10", width: 2 },
      ],
      { xRange: [first - 0.5, Math.max(first + eps.length - 0.5, first + 0.5)], includeZero: true, integerX: true },
    );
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
    state.episodes = [];
    state.episodesDropped = 0;
    $("rig").textContent = msg.rig;
    $("kind").textContent = msg.kind;
    document.title = `hil ${msg.rig}`;
    setupChannels();
    state.dirty = true;
  }

  function onUpdate(msg) {
    const ticks = state.ticks;
    for (const tk of msg.ticks) {
      // Rig time going backwards means a new run behind the same server: drop the old trace.
      if (ticks.length && tk.t !== null && ticks[ticks.length - 1].t !== null && tk.t < ticks[ticks.length - 1].t) {
        ticks.length = 0;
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
