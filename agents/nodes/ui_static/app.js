// The station's page: live state over a WebSocket, drawn on canvases; paths sent as JSON POSTs.
// Hand-written plotting (no library): a map in metres with y up, and four time plots.
"use strict";
(function () {
  var token = window.convoyToken || "";
  var LEAD = "#d62728", FOLS = ["#1f4fd6", "#3d7be0", "#12329e", "#5b8ff0", "#0b2a85"];
  var FOOT_L = 0.18, FOOT_W = 0.135; // the paper's robot: 18 cm x 13.5 cm
  var S = {robots: [], series: {}, refs: {}, leader: "L", waypoints: [], dirty: true, limits: null};

  function $(id) { return document.getElementById(id); }
  function esc(s) {
    return String(s).replace(/[&<>"']/g, function (c) {
      return {"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;"}[c];
    });
  }

  // -- state -------------------------------------------------------------------------------
  function merge(snap) {
    if (snap.hello) { S.limits = snap.hello; return; }
    S.robots = snap.robots || [];
    S.leader = snap.leader || S.leader;
    S.latches = snap.latches || [];
    $("fleet").textContent = "fleet " + (snap.fleet || "");
    $("leader").textContent = S.leader;
    if (snap.refs) S.refs = snap.refs;
    var ser = snap.series || {};
    Object.keys(ser).forEach(function (rid) {
      var mine = S.series[rid] || (S.series[rid] = {});
      Object.keys(ser[rid]).forEach(function (name) {
        var arr = mine[name] || (mine[name] = []);
        var rows = ser[rid][name];
        // A restarted robot clock: start its trail afresh.
        if (arr.length && rows.length && rows[0][0] < arr[arr.length - 1][0] - 1) arr.length = 0;
        Array.prototype.push.apply(arr, rows);
        if (arr.length > 6000) arr.splice(0, arr.length - 6000);
      });
    });
    renderTable();
    renderEvents(snap.events || []);
    S.dirty = true;
  }

  function roleOf(rid) {
    for (var i = 0; i < S.robots.length; i++) if (S.robots[i].id === rid) return S.robots[i].role;
    return rid === S.leader ? "leader" : "follower";
  }
  function colourOf(rid) {
    if (roleOf(rid) === "leader") return LEAD;
    var fol = Object.keys(S.series).filter(function (r) { return roleOf(r) !== "leader"; }).sort();
    return FOLS[Math.max(0, fol.indexOf(rid)) % FOLS.length];
  }

  // -- table -------------------------------------------------------------------------------
  function renderTable() {
    var rows = S.robots; // every process, as `convoy ground status` lists them
    $("status").tBodies[0].innerHTML = rows.map(function (r) {
      var rej = Object.keys(r.rejected || {}).map(function (k) { return k + " " + r.rejected[k]; });
      var total = Object.keys(r.rejected || {}).reduce(function (a, k) { return a + r.rejected[k]; }, 0);
      return '<tr data-robot="' + esc(r.id) + '" class="' + (r.alive ? "" : "dead") + '">' +
        "<td>" + esc(r.id) + "</td><td>" + esc(r.role) + "</td><td>" + (r.alive ? "yes" : "NO") +
        '</td><td class="state ' + esc(r.state) + '">' + esc(r.state) + "</td><td>" + esc(r.follows || "-") +
        '</td><td class="num">' + (r.tracking_error_m == null ? "-" : (1000 * r.tracking_error_m).toFixed(1) + " mm") +
        '</td><td class="num spacing">' + (r.spacing_m == null ? "-" :
          (1000 * r.spacing_m).toFixed(0) + " / " + (1000 * r.desired_spacing_m).toFixed(0) + " mm") +
        '</td><td class="num">' + (r.age_s == null ? "-" : r.age_s.toFixed(1) + " s") +
        '</td><td class="num" title="' + esc(rej.join(", ")) + '">' + total +
        "</td><td>" + esc(r.detail) + "</td></tr>";
    }).join("");
  }
  function renderEvents(ev) {
    $("events").innerHTML = ev.slice().reverse().map(function (e) { return "<li>" + esc(e) + "</li>"; }).join("");
  }

  // -- map ---------------------------------------------------------------------------------
  var view = {cx: 0, cy: 0.5, scale: 200}; // metres at the centre, pixels per metre
  function fitView(cv) {
    var xs = [], ys = [];
    Object.keys(S.refs).forEach(function (k) { S.refs[k].points.forEach(function (p) { xs.push(p[0]); ys.push(p[1]); }); });
    Object.keys(S.series).forEach(function (rid) {
      ["truth", "pose"].forEach(function (n) {
        (S.series[rid][n] || []).forEach(function (p) { xs.push(p[1]); ys.push(p[2]); });
      });
    });
    S.waypoints.forEach(function (p) { xs.push(p[0]); ys.push(p[1]); });
    if (!xs.length) { xs = [-1, 1]; ys = [-0.5, 1.5]; }
    var x0 = Math.min.apply(null, xs), x1 = Math.max.apply(null, xs);
    var y0 = Math.min.apply(null, ys), y1 = Math.max.apply(null, ys);
    var w = Math.max(x1 - x0, 1) * 1.2 + 0.4, h = Math.max(y1 - y0, 1) * 1.2 + 0.4;
    var want = Math.min(cv.width / w, cv.height / h);
    // Only zoom out while running (a steady frame), or in when far too small.
    if (want < view.scale || want > view.scale * 2.5) view.scale = want;
    view.cx = (x0 + x1) / 2; view.cy = (y0 + y1) / 2;
  }
  function toPx(cv, x, y) { return [cv.width / 2 + (x - view.cx) * view.scale, cv.height / 2 - (y - view.cy) * view.scale]; }
  function toM(cv, px, py) { return [view.cx + (px - cv.width / 2) / view.scale, view.cy - (py - cv.height / 2) / view.scale]; }

  function grid(ctx, cv) {
    var a = toM(cv, 0, cv.height), b = toM(cv, cv.width, 0);
    var step = view.scale > 150 ? 0.25 : view.scale > 60 ? 0.5 : 1;
    ctx.lineWidth = 1; ctx.font = "11px system-ui"; ctx.fillStyle = "#777";
    for (var x = Math.ceil(a[0] / step) * step; x <= b[0]; x += step) {
      var p = toPx(cv, x, 0);
      ctx.strokeStyle = Math.abs(x) < 1e-9 ? "#999" : "#e4e4e4";
      ctx.beginPath(); ctx.moveTo(p[0], 0); ctx.lineTo(p[0], cv.height); ctx.stroke();
      ctx.fillText(x.toFixed(2), p[0] + 2, cv.height - 3);
    }
    for (var y = Math.ceil(a[1] / step) * step; y <= b[1]; y += step) {
      var q = toPx(cv, 0, y);
      ctx.strokeStyle = Math.abs(y) < 1e-9 ? "#999" : "#e4e4e4";
      ctx.beginPath(); ctx.moveTo(0, q[1]); ctx.lineTo(cv.width, q[1]); ctx.stroke();
      ctx.fillText(y.toFixed(2), 2, q[1] - 2);
    }
    ctx.fillText("x (m) \u2192   y (m) \u2191", cv.width - 110, 14);
  }
  function polyline(ctx, cv, pts, ix, iy) {
    ctx.beginPath();
    for (var i = 0; i < pts.length; i++) {
      var p = toPx(cv, pts[i][ix], pts[i][iy]);
      if (i === 0) ctx.moveTo(p[0], p[1]); else ctx.lineTo(p[0], p[1]);
    }
    ctx.stroke();
  }
  function star(ctx, x, y, r) {
    ctx.beginPath();
    for (var i = 0; i < 10; i++) {
      var a = -Math.PI / 2 + i * Math.PI / 5, rr = i % 2 ? r * 0.45 : r;
      ctx.lineTo(x + rr * Math.cos(a), y + rr * Math.sin(a));
    }
    ctx.closePath(); ctx.fill();
  }
  function footprint(ctx, cv, x, y, th, colour) {
    var c = Math.cos(th), s = Math.sin(th), hl = FOOT_L / 2, hw = FOOT_W / 2;
    var corners = [[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]];
    ctx.beginPath();
    corners.forEach(function (k, i) {
      var p = toPx(cv, x + c * k[0] - s * k[1], y + s * k[0] + c * k[1]);
      if (i === 0) ctx.moveTo(p[0], p[1]); else ctx.lineTo(p[0], p[1]);
    });
    ctx.closePath();
    ctx.globalAlpha = 0.25; ctx.fillStyle = colour; ctx.fill(); ctx.globalAlpha = 1;
    ctx.strokeStyle = colour; ctx.lineWidth = 2; ctx.stroke();
    var a = toPx(cv, x, y), b = toPx(cv, x + c * FOOT_L * 0.9, y + s * FOOT_L * 0.9);
    ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
  }
  function drawMap() {
    var cv = $("map"), ctx = cv.getContext("2d");
    fitView(cv);
    ctx.clearRect(0, 0, cv.width, cv.height);
    grid(ctx, cv);
    ctx.setLineDash([]); ctx.lineWidth = 2; ctx.strokeStyle = "#9e9e9e";
    Object.keys(S.refs).forEach(function (k) {
      polyline(ctx, cv, S.refs[k].points, 0, 1);
      (S.refs[k].waypoints || []).forEach(function (p) {
        var q = toPx(cv, p[0], p[1]); ctx.strokeRect(q[0] - 4, q[1] - 4, 8, 8);
      });
    });
    Object.keys(S.series).sort().forEach(function (rid) {
      var col = colourOf(rid), lead = roleOf(rid) === "leader";
      var truth = S.series[rid].truth || [], est = S.series[rid].pose || [];
      ctx.strokeStyle = col; ctx.lineWidth = 1.5;
      ctx.setLineDash([]); polyline(ctx, cv, truth, 1, 2);
      ctx.setLineDash([5, 4]); polyline(ctx, cv, est, 1, 2); ctx.setLineDash([]);
      // The paper's markers: red stars (leader), blue squares (followers), one a second.
      var marks = truth.length ? truth : est;
      ctx.fillStyle = col;
      for (var i = 0; i < marks.length; i += 10) {
        var p = toPx(cv, marks[i][1], marks[i][2]);
        if (lead) star(ctx, p[0], p[1], 6); else ctx.fillRect(p[0] - 4, p[1] - 4, 8, 8);
      }
      var now = marks[marks.length - 1];
      if (now) {
        footprint(ctx, cv, now[1], now[2], now[3], col);
        var lp = toPx(cv, now[1], now[2]);
        ctx.fillStyle = "#000"; ctx.font = "bold 12px system-ui"; ctx.fillText(rid, lp[0] + 10, lp[1] - 10);
      }
    });
    ctx.fillStyle = "#6a1b9a"; ctx.strokeStyle = "#6a1b9a"; ctx.lineWidth = 1.5;
    if (S.waypoints.length) polyline(ctx, cv, S.waypoints, 0, 1);
    S.waypoints.forEach(function (p, i) {
      var q = toPx(cv, p[0], p[1]);
      ctx.beginPath(); ctx.arc(q[0], q[1], 5, 0, 2 * Math.PI); ctx.fill();
      ctx.fillText(String(i + 1), q[0] + 6, q[1] + 12);
    });
  }

  // -- time plots ----------------------------------------------------------------------------
  function plot(id, title, unit, lines) {
    var cv = $(id), ctx = cv.getContext("2d"), m = {l: 46, r: 8, t: 18, b: 20};
    ctx.clearRect(0, 0, cv.width, cv.height);
    var t0 = Infinity, t1 = -Infinity, v0 = Infinity, v1 = -Infinity;
    lines.forEach(function (ln) {
      ln.pts.forEach(function (p) {
        t0 = Math.min(t0, p[0]); t1 = Math.max(t1, p[0]);
        v0 = Math.min(v0, p[ln.i] * ln.k); v1 = Math.max(v1, p[ln.i] * ln.k);
      });
    });
    ctx.fillStyle = "#333"; ctx.font = "12px system-ui"; ctx.fillText(title + " (" + unit + ")", m.l, 13);
    if (!(t1 > t0)) { ctx.fillStyle = "#999"; ctx.fillText("no data yet", m.l + 10, cv.height / 2); return; }
    if (v1 - v0 < 1e-9) { v0 -= 1; v1 += 1; }
    var pad = (v1 - v0) * 0.08; v0 -= pad; v1 += pad;
    var W = cv.width - m.l - m.r, H = cv.height - m.t - m.b;
    function X(t) { return m.l + (t - t0) / (t1 - t0) * W; }
    function Y(v) { return m.t + (1 - (v - v0) / (v1 - v0)) * H; }
    ctx.strokeStyle = "#ddd"; ctx.lineWidth = 1; ctx.font = "10px system-ui"; ctx.fillStyle = "#777";
    for (var k = 0; k <= 4; k++) {
      var v = v0 + (v1 - v0) * k / 4, y = Y(v);
      ctx.beginPath(); ctx.moveTo(m.l, y); ctx.lineTo(m.l + W, y); ctx.stroke();
      ctx.fillText(v.toPrecision(3), 2, y + 3);
    }
    ctx.fillText(t0.toFixed(0) + " s", m.l, cv.height - 4);
    ctx.fillText(t1.toFixed(0) + " s", m.l + W - 30, cv.height - 4);
    lines.forEach(function (ln, j) {
      ctx.strokeStyle = ln.colour; ctx.lineWidth = 1.5; ctx.beginPath();
      ln.pts.forEach(function (p, i) {
        var x = X(p[0]), y = Y(p[ln.i] * ln.k);
        if (i === 0) ctx.moveTo(x, y); else ctx.lineTo(x, y);
      });
      ctx.stroke();
      ctx.fillStyle = ln.colour; ctx.fillText(ln.label, m.l + W - 60, m.t + 12 + 12 * j);
    });
  }
  function drawPlots() {
    var rids = Object.keys(S.series).sort(), diff = [], err = [];
    rids.forEach(function (rid) {
      var col = colourOf(rid);
      if (S.series[rid].diff) diff.push({rid: rid, pts: S.series[rid].diff, colour: col});
      if (S.series[rid].err) err.push({label: rid, pts: S.series[rid].err, colour: col, i: 1, k: 1000});
    });
    function d(i, k) { return diff.map(function (x) { return {label: "L-" + x.rid, pts: x.pts, colour: x.colour, i: i, k: k}; }); }
    plot("pdx", "leader \u2212 follower x", "m", d(1, 1));
    plot("pdy", "leader \u2212 follower y", "m", d(2, 1));
    plot("pdth", "leader \u2212 follower heading", "deg", d(3, 180 / Math.PI));
    plot("perr", "tracking error", "mm", err);
  }

  // Rendering runs on animation frames at most 10 times a second; it never delays a click.
  var lastDraw = 0;
  function frame(ts) {
    if (S.dirty && ts - lastDraw > 100) {
      S.dirty = false; lastDraw = ts;
      try { drawMap(); drawPlots(); } catch (e) { console.error(e); }
    }
    requestAnimationFrame(frame);
  }

  // -- the link ------------------------------------------------------------------------------
  function connect() {
    var proto = location.protocol === "https:" ? "wss:" : "ws:";
    var ws = new WebSocket(proto + "//" + location.host + "/ws?token=" + encodeURIComponent(token));
    ws.onopen = function () { $("link").textContent = "live"; $("link").className = "link live"; };
    ws.onmessage = function (ev) { merge(JSON.parse(ev.data)); };
    ws.onclose = function () {
      $("link").textContent = "disconnected: retrying (the robots are not affected)";
      $("link").className = "link";
      S.series = {}; // the next connection resends every kept sample
      setTimeout(connect, 1000);
    };
  }

  // -- the form ------------------------------------------------------------------------------
  function result(text, ok) { var el = $("result"); el.textContent = text; el.className = "result " + (ok ? "ok" : "bad"); }
  function onShape() {
    var wp = $("shape").value === "waypoints";
    $("wpbox").hidden = !wp;
    if (wp && Number($("size").value) > 0.3) $("size").value = "0";
    S.dirty = true;
  }
  function wpCount() { $("wpcount").textContent = S.waypoints.length + " points"; S.dirty = true; }
  function send(ev) {
    ev.preventDefault();
    var shape = $("shape").value;
    var body = {
      shape: shape,
      size: Number($("size").value),
      speed: Number($("speed").value),
      repetitions: parseInt($("repetitions").value, 10),
      controller: $("controller").value || null,
    };
    // Every path starts where the leader is now (its estimate), as a new path must.
    var est = (S.series[S.leader] || {}).pose || [];
    var last = est[est.length - 1];
    if (last) body.start = [last[1], last[2], last[3]];
    if (shape === "waypoints") {
      var from = last ? [last[1], last[2]] : [0, 0];
      body.points = S.waypoints.length >= 2 ? S.waypoints.slice() : [from].concat(S.waypoints);
    }
    result("sending…", true);
    $("send").disabled = true;
    fetch("api/path", {
      method: "POST",
      headers: {"Content-Type": "application/json", "X-Convoy-Token": token},
      body: JSON.stringify(body),
    }).then(function (r) { return r.json(); }).then(function (j) {
      $("send").disabled = false;
      if (j.ok) { result("path " + j.path_id + " accepted by " + S.leader, true); S.waypoints = []; wpCount(); }
      else result("refused: " + j.error, false);
    }).catch(function (e) { $("send").disabled = false; result("failed: " + e, false); });
  }

  document.addEventListener("DOMContentLoaded", function () {
    $("pathform").addEventListener("submit", send);
    $("shape").addEventListener("change", onShape);
    $("wpundo").addEventListener("click", function () { S.waypoints.pop(); wpCount(); });
    $("wpclear").addEventListener("click", function () { S.waypoints = []; wpCount(); });
    $("map").addEventListener("click", function (ev) {
      if ($("shape").value !== "waypoints") return;
      var cv = $("map"), r = cv.getBoundingClientRect();
      var p = toM(cv, (ev.clientX - r.left) * cv.width / r.width, (ev.clientY - r.top) * cv.height / r.height);
      S.waypoints.push([Math.round(p[0] * 1000) / 1000, Math.round(p[1] * 1000) / 1000]);
      wpCount();
    });
    onShape();
    connect();
    requestAnimationFrame(frame);
  });
})();
