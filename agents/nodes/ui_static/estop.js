// E-stop and resume: a plain POST each, on their own, ahead of everything else on the page.
"use strict";
(function () {
  var token = new URLSearchParams(window.location.search).get("token") || "";
  window.convoyToken = token;
  function post(path, done) {
    var started = performance.now();
    fetch(path, {
      method: "POST",
      headers: {"Content-Type": "application/json", "X-Convoy-Token": token},
      body: "{}",
      keepalive: true,
      cache: "no-store",
    }).then(function (r) {
      return r.json().then(function (j) { done(r.ok, j, performance.now() - started); });
    }).catch(function (e) { done(false, {error: String(e)}, 0); });
  }
  function say(text, ok) {
    var el = document.getElementById("stopmsg");
    if (el) { el.textContent = text; el.className = "stopmsg " + (ok ? "ok" : "bad"); }
  }
  document.addEventListener("DOMContentLoaded", function () {
    document.getElementById("estop").addEventListener("click", function () {
      window.convoyLastStop = Date.now(); // wall clock of the press, for the latency tests
      say("sending e-stop…", true);
      post("api/estop", function (ok, j, ms) {
        say(ok ? "E-STOP sent (latch " + j.estop_id + ", " + ms.toFixed(0) + " ms)"
               : "E-STOP FAILED: " + j.error, ok);
      });
    });
    document.getElementById("resume").addEventListener("click", function () {
      post("api/resume", function (ok, j) {
        say(ok ? "resume sent: clears " + j.clears.length + " latch(es)" : "resume: " + j.error, ok);
      });
    });
  });
})();
