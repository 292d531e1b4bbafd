/* The cam4docc 4D viewer (see cam4docc/viz/html.py): ground truth beside a forecast in 3D with
   plotly.js, a time slider with play over t = 0..Nf, flow arrows and instance colours (toggles),
   the present frame's cameras and a legend. Reads the JSON of #cam4docc-data; sets
   window.cam4docc.firstRender (ms after navigation start) once the first picture is drawn and
   document.body.dataset.rendered to "<sequence>:<t>" after each picture. */
(function () {
  "use strict";
  const DATA = JSON.parse(document.getElementById("cam4docc-data").textContent);
  const root = document.getElementById("viewer");
  const api = (window.cam4docc = {firstRender: null, renders: 0});
  const state = {sequence: 0, forecast: 1, t: 0, flow: true, instances: false, gso: true, top: false, view: 0,
                 zoom: 1};
  let playing = null;

  const TOP_CAMERA = {eye: {x: 0, y: 0, z: 2.2}, up: {x: 0, y: 1, z: 0}, center: {x: 0, y: 0, z: 0},
                      projection: {type: "orthographic"}};
  const SIDE_CAMERA = {eye: {x: -0.9, y: -1.5, z: 1.0}, up: {x: 0, y: 0, z: 1}, center: {x: 0, y: 0, z: -0.1},
                       projection: {type: "perspective"}};

  function bytes(b64) {
    const text = atob(b64);
    const out = new Uint8Array(text.length);
    for (let i = 0; i < text.length; i++) out[i] = text.charCodeAt(i);
    return out;
  }

  function decodeCubes(cubes, grid) {
    if (cubes.decoded) return cubes.decoded;
    const raw = bytes(cubes.cubes);
    const index = new Uint16Array(raw.buffer, 0, raw.length / 2);
    const n = cubes.count, step = cubes.size * grid.voxel;
    const centres = [new Float32Array(n), new Float32Array(n), new Float32Array(n)];
    for (let i = 0; i < n; i++) {
      for (let k = 0; k < 3; k++) centres[k][i] = grid.lower[k] + (index[3 * i + k] + 0.5) * step;
    }
    let values = null;
    if (cubes.values) {
      const b = bytes(cubes.values);
      values = cubes.value_type === "uint16" ? new Uint16Array(b.buffer, 0, b.length / 2) : b;
    }
    cubes.decoded = {n, centres, values, shown: bytes(cubes.shown), rowBytes: Math.ceil(n / 8)};
    return cubes.decoded;
  }

  // The cubes frame t shows: centres x, y, z and their values (Float32Array each), kept once made.
  function frameCubes(cubes, grid, t) {
    const d = decodeCubes(cubes, grid);
    if (d[t]) return d[t];
    const picked = [];
    const row = t * d.rowBytes;
    for (let i = 0; i < d.n; i++) if ((d.shown[row + (i >> 3)] >> (7 - (i & 7))) & 1) picked.push(i);
    const out = {x: new Float32Array(picked.length), y: new Float32Array(picked.length),
                 z: new Float32Array(picked.length), values: new Float32Array(picked.length)};
    picked.forEach(function (i, j) {
      out.x[j] = d.centres[0][i]; out.y[j] = d.centres[1][i]; out.z[j] = d.centres[2][i];
      out.values[j] = d.values ? d.values[i] : 0;
    });
    return (d[t] = out);
  }

  // A marker size in pixels at which neighbouring cubes about touch in the initial view.
  function markerSize(cubes, grid, sceneWidth) {
    const extent = grid.upper[0] - grid.lower[0];
    return Math.max(2, Math.min(40, (1.15 * state.zoom * sceneWidth * cubes.size * grid.voxel) / extent));
  }

  function discreteScale(colours) {
    const scale = [];
    colours.forEach(function (c, i) { scale.push([i / colours.length, c], [(i + 1) / colours.length, c]); });
    return scale;
  }

  function layerTraces(seq, layer, sceneName, sceneWidth) {
    const grid = seq.grid, t = state.t, colours = seq.colours;
    const gso = frameCubes(layer.gso, grid, t);
    const gmo = frameCubes(layer.gmo, grid, t);
    const palette = colours.instances;
    const gmoColour = state.instances
      ? {color: Array.from(gmo.values, function (v) { return (v % palette.length) + 0.5; }),
         colorscale: discreteScale(palette), cmin: 0, cmax: palette.length, showscale: false}
      : {color: colours.time[t]};
    const arrows = (layer.arrows && state.flow) ? layer.arrows[t] : [];
    const line = {x: [], y: [], z: [], size: []};
    arrows.forEach(function (a) {
      line.x.push(a[0], a[3], null); line.y.push(a[1], a[4], null); line.z.push(a[2], a[5], null);
      line.size.push(2, 7, 0);
    });
    const common = {type: "scatter3d", mode: "markers", scene: sceneName, hoverinfo: "skip", showlegend: false};
    return [
      // the ego at the origin, as in the figures (it also keeps an empty forecast's axes drawn)
      Object.assign({}, common, {name: "ego", x: [0], y: [0], z: [0],
        marker: {symbol: "diamond", size: 5, color: "#000000"}}),
      Object.assign({}, common, {name: "GSO", x: gso.x, y: gso.y, z: gso.z, visible: state.gso,
        marker: {symbol: "square", size: markerSize(layer.gso, grid, sceneWidth), opacity: 1, color: gso.values,
                 colorscale: [[0, "rgb(0,0,0)"], [1, "rgb(255,255,255)"]], cmin: 0, cmax: 255, showscale: false}}),
      Object.assign({}, common, {name: "GMO", x: gmo.x, y: gmo.y, z: gmo.z,
        marker: Object.assign({symbol: "square", size: markerSize(layer.gmo, grid, sceneWidth), opacity: 1},
                              gmoColour)}),
      Object.assign({}, common, {name: "flow", mode: "lines+markers", x: line.x, y: line.y, z: line.z,
        line: {color: colours.arrow, width: 5}, marker: {color: colours.arrow, size: line.size, symbol: "diamond"}}),
    ];
  }

  function sceneLayout(seq, domain) {
    const g = seq.grid, ex = g.upper[0] - g.lower[0];
    const zoom = state.top ? state.zoom : 1;  // an orthographic view zooms by its aspect ratio
    const axis = function (k, name) {
      return {range: [g.lower[k], g.upper[k]], title: {text: name + " (m)"}, autorange: false,
              backgroundcolor: "#ffffff", showbackground: true, gridcolor: "#dddddd"};
    };
    return {domain: {x: domain, y: [0, 1]}, xaxis: axis(0, "x"), yaxis: axis(1, "y"),
            zaxis: Object.assign(axis(2, "z"), {nticks: 3}),
            aspectmode: "manual",
            aspectratio: {x: zoom, y: (zoom * (g.upper[1] - g.lower[1])) / ex,
                          z: (2 * zoom * (g.upper[2] - g.lower[2])) / ex},
            camera: state.top ? TOP_CAMERA : SIDE_CAMERA};
  }

  function shownLayers(seq) {
    return seq.layers.length > 1 ? [seq.layers[0], seq.layers[state.forecast]] : [seq.layers[0]];
  }

  // Draw the current state; calls while a picture is being drawn coalesce into one more picture.
  let pending = false, drawing = null;
  function render() {
    pending = true;
    if (!drawing) drawing = drawPending().finally(function () { drawing = null; });
    return drawing;
  }

  async function drawPending() {
    while (pending) {
      pending = false;
      await draw();
    }
  }

  async function draw() {
    const seq = DATA.sequences[state.sequence];
    const plot = document.getElementById("plot");
    const layers = shownLayers(seq);
    const width = plot.clientWidth / layers.length;
    const traces = [], layout = {margin: {l: 0, r: 0, t: 30, b: 0}, paper_bgcolor: "#ffffff", annotations: [],
                                 uirevision: state.sequence + ":" + state.view};
    layers.forEach(function (layer, i) {
      const name = i === 0 ? "scene" : "scene" + (i + 1);
      const domain = [i / layers.length, (i + 1) / layers.length];
      layerTraces(seq, layer, name, width).forEach(function (trace) { traces.push(trace); });
      layout[name] = sceneLayout(seq, domain);
      const context = layer.gso_is_context ? " (GSO: context)" : "";
      layout.annotations.push({text: "<b>" + escapeHtml(layer.name) + "</b>" + context, showarrow: false,
                               xref: "paper", yref: "paper", x: (domain[0] + domain[1]) / 2, y: 1.04,
                               font: {size: 14}});
    });
    document.getElementById("time-label").textContent = timeText(seq, state.t);
    updateLegend(seq);
    await Plotly.react(plot, traces, layout, {displaylogo: false, responsive: true});
    await new Promise(function (resolve) { requestAnimationFrame(function () { requestAnimationFrame(resolve); }); });
    if (api.firstRender === null) {
      api.firstRender = performance.now();
      syncCameras(plot);
    }
    api.renders += 1;
    document.body.dataset.rendered = state.sequence + ":" + state.t;
  }

  function timeText(seq, t) {
    return t === 0 ? "t = 0 (present)" : "t = " + t + " (+" + (t * seq.frame_interval).toFixed(1) + " s)";
  }

  function cell(value) { return value === null || value === undefined ? "n/a" : value.toFixed(1); }  // tables.UNDEFINED

  function updateLegend(seq) {
    const layers = shownLayers(seq);
    const forecast = layers.length > 1 ? layers[1] : null;
    const rows = [["sequence", seq.id], ["scene", seq.scene], ["source", seq.source], ["task", seq.task_title],
                  ["method", forecast ? forecast.name : "(ground truth only)"]];
    let html = "<table class='facts'>" + rows.map(function (r) {
      return "<tr><th>" + r[0] + "</th><td>" + escapeHtml(String(r[1])) + "</td></tr>";
    }).join("") + "</table>";
    if (forecast && forecast.iou) {
      html += "<h3>IoU of this sequence (%)</h3><table class='iou'><tr><th></th>";
      for (let t = 0; t < seq.num_frames; t++) {
        html += "<th" + (t === state.t ? " class='now'" : "") + ">t=" + t + "</th>";
      }
      html += "</tr>";
      Object.keys(forecast.iou).forEach(function (name) {
        html += "<tr><th>" + name + "</th>" + forecast.iou[name].map(function (v, t) {
          return "<td" + (t === state.t ? " class='now'" : "") + ">" + cell(v) + "</td>";
        }).join("") + "</tr>";
      });
      html += "</table>";
    }
    html += "<h3>Colours</h3><div class='key'>";
    if (state.instances) html += swatch(seq.colours.instances[1], "GMO: one colour per instance");
    else seq.colours.time.forEach(function (c, t) { html += swatch(c, "GMO " + timeText(seq, t)); });
    html += swatch(seq.colours.gso[0], "GSO, low") + swatch(seq.colours.gso[1], "GSO, 3 m up");
    html += swatch(seq.colours.arrow, "motion from t-1 (flow)") + "</div>";
    html += "<p class='note'>" + layers.map(function (layer) { return mergeNote(seq, layer); }).join("<br>") + "</p>";
    document.getElementById("legend").innerHTML = html;
  }

  function mergeNote(seq, layer) {
    const part = function (name, cubes) {
      const metres = (cubes.size * seq.grid.voxel).toFixed(1);
      return name + (cubes.size > 1 ? " merged into " + metres + " m cubes" : " at 1 voxel")
        + (cubes.sampled ? ", subsampled" : "");
    };
    return layer.name + ": surface only; " + part("GMO", layer.gmo) + ", " + part("GSO", layer.gso);
  }

  function swatch(colour, label) {
    return "<span><i style='background:" + colour + "'></i>" + escapeHtml(label) + "</span>";
  }

  function escapeHtml(text) {
    return text.replace(/[&<>"']/g, function (c) { return "&#" + c.charCodeAt(0) + ";"; });
  }

  function showCameras(seq) {
    const box = document.getElementById("cameras");
    box.innerHTML = seq.cameras.map(function (c) {
      return "<figure><img alt='" + c[0] + "' src='" + c[1] + "'><figcaption>" + c[0]
        + " (t = 0)</figcaption></figure>";
    }).join("");
  }

  function option(value, label) { return "<option value='" + value + "'>" + escapeHtml(label) + "</option>"; }

  function build() {
    const first = DATA.sequences[0];
    if (!first) {
      root.textContent = "(no sequences to show)";
      api.firstRender = performance.now();
      return;
    }
    const sequenceChoice = DATA.sequences.length > 1
      ? "<label>sequence <select id='sequence'>" + DATA.sequences.map(function (s, i) {
          return option(i, s.id + " (task " + s.task + ")");
        }).join("") + "</select></label>" : "";
    root.innerHTML = "<div class='controls'>" + sequenceChoice
      + "<label id='forecast-box'>forecast <select id='forecast'></select></label>"
      + "<button id='play' type='button'>play</button>"
      + "<input id='time' type='range' min='0' max='" + (first.num_frames - 1) + "' step='1' value='0'>"
      + "<span id='time-label'></span>"
      + "<label><input id='flow' type='checkbox' checked> flow arrows</label>"
      + "<label><input id='instances' type='checkbox'> instance colours</label>"
      + "<label><input id='gso' type='checkbox' checked> GSO</label>"
      + "<button id='view' type='button'>top view</button></div>"
      + "<div class='main'><div id='plot'></div><aside id='legend'></aside></div><div id='cameras'></div>";
    const on = function (id, event, handler) {
      const element = document.getElementById(id);
      if (element) element.addEventListener(event, handler);
    };
    on("sequence", "change", function (e) { selectSequence(Number(e.target.value)); });
    on("forecast", "change", function (e) { state.forecast = Number(e.target.value); render(); });
    on("time", "input", function (e) { state.t = Number(e.target.value); render(); });
    on("flow", "change", function (e) { state.flow = e.target.checked; render(); });
    on("instances", "change", function (e) { state.instances = e.target.checked; render(); });
    on("gso", "change", function (e) { state.gso = e.target.checked; render(); });
    on("view", "click", function (e) {
      state.top = !state.top; state.view += 1; state.zoom = 1;
      e.target.textContent = state.top ? "3D view" : "top view";
      render();
    });
    on("play", "click", togglePlay);
    selectSequence(0);
  }

  function selectSequence(i) {
    const seq = DATA.sequences[i];
    state.sequence = i;
    state.forecast = 1;
    state.zoom = 1;
    state.t = Math.min(state.t, seq.num_frames - 1);
    const slider = document.getElementById("time");
    slider.max = seq.num_frames - 1;
    slider.value = state.t;
    const forecasts = seq.layers.slice(1);
    document.getElementById("forecast").innerHTML = forecasts.map(function (layer, k) {
      return option(k + 1, layer.name);
    }).join("");
    document.getElementById("forecast-box").style.display = forecasts.length > 1 ? "" : "none";
    showCameras(seq);
    render();
  }

  function togglePlay() {
    const button = document.getElementById("play");
    if (playing) { clearTimeout(playing); playing = null; button.textContent = "play"; return; }
    button.textContent = "pause";
    const step = function () {
      const seq = DATA.sequences[state.sequence];
      state.t = (state.t + 1) % seq.num_frames;
      document.getElementById("time").value = state.t;
      render().then(function () { if (playing) playing = setTimeout(step, 1000 * seq.seconds_per_frame); });
    };
    playing = setTimeout(step, 0);
  }

  // Turning or zooming one 3D view does the same to the other: a perspective view turns and zooms
  // by its camera (copied to the other), an orthographic one zooms by its aspect ratio (both views
  // are drawn again at the new ratio). Markers grow with the zoom to stay about cube-sized.
  function syncCameras(plot) {
    let syncing = false;
    plot.on("plotly_relayout", function (event) {
      const key = Object.keys(event).find(function (k) { return /^scene\d*\.(camera|aspectratio)$/.test(k); });
      if (!key) return;
      const zoom = zoomOf(event[key], key.endsWith("camera"));
      if (zoom && Math.abs(zoom / state.zoom - 1) > (state.top ? 0.001 : 0.1)) {
        state.zoom = zoom;
        render();
      }
      if (syncing || !plot.layout.scene2 || !key.endsWith("camera")) return;
      const target = key === "scene.camera" ? "scene2.camera" : "scene.camera";
      syncing = true;
      Plotly.relayout(plot, {[target]: event[key]}).then(function () { syncing = false; });
    });
  }

  function zoomOf(value, isCamera) {
    const norm = function (v) { return Math.hypot(v.x, v.y, v.z); };
    if (!isCamera) return value.x;  // the initial aspect ratio's x is 1
    if (!value.eye || state.top) return null;  // orthographic views zoom by their aspect ratio
    return norm(SIDE_CAMERA.eye) / norm(value.eye);
  }

  build();
})();
