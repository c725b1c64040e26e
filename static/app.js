// ptp-calib step page: keyboard, save status with retries, lease heartbeat, prefetch.
// The page works without this script (plain form posts); this only makes it faster.
(function () {
  "use strict";
  var main = document.getElementById("step");
  if (!main) return;
  var form = document.getElementById("step-form");
  var status = document.getElementById("status");
  var flag = document.getElementById("flag");
  var url = form.getAttribute("action");
  var prev = main.getAttribute("data-prev");
  // `version` counts changes; `savedVersion` is the version the server is known to hold.
  // A save sends the state at the moment it is sent (rebuilt on every retry), so a change made
  // while a save is under way is never dropped: it leaves the page dirty and is saved next.
  var version = 0;
  var savedVersion = 0;
  var busy = false;
  function dirty() { return version !== savedVersion; }

  function boxes() { return Array.prototype.slice.call(form.querySelectorAll("input[name=bad]")); }
  function box(letter) {
    return boxes().filter(function (b) { return b.value.toUpperCase() === letter; })[0];
  }
  function setStatus(cls, text) { status.className = "status " + cls; status.textContent = text; }
  function sync() {
    boxes().forEach(function (b) { b.closest(".card").classList.toggle("bad", b.checked); });
  }
  function changed() { version++; sync(); if (!busy) setStatus("dirty", "unsaved changes"); }

  form.addEventListener("change", function (e) { if (e.target.name === "bad") changed(); });
  flag.addEventListener("input", function () { version++; if (!busy) setStatus("dirty", "unsaved changes"); });

  function sleep(ms) { return new Promise(function (r) { setTimeout(r, ms); }); }

  // The form's state now, as the body of one save.
  function body(then) {
    var b = new URLSearchParams();
    boxes().forEach(function (x) { if (x.checked) b.append("bad", x.value); });
    b.append("flag", flag.value);
    b.append("then", then);
    return b;
  }

  // Saves until the server holds the page's latest state: each attempt sends the state at that
  // moment; network failures, 5xx, 408 and 429 are retried with backoff; a change made while a
  // request is in flight is sent by the next round. Returns the last answer, or null when the
  // server refused the save (the status line says why).
  async function save(then) {
    var delay = 400;
    var answer = null;
    setStatus("saving", "saving…");
    while (answer === null || dirty()) {
      var sending = version;
      try {
        var r = await fetch(url, {
          method: "POST", body: body(then), credentials: "same-origin",
          headers: { "Accept": "application/json" }
        });
        if (r.ok) {
          answer = await r.json();
          savedVersion = sending;
          delay = 400;
          continue;
        }
        if (r.status === 401) { location.href = "/login"; return null; }
        if (r.status < 500 && r.status !== 408 && r.status !== 429) {
          var err = await r.json().catch(function () { return { error: r.statusText }; });
          setStatus("error", "not saved: " + (err.error || r.status));
          return null;
        }
      } catch (e) { /* network: retry */ }
      setStatus("retrying", "failed, retrying…");
      await sleep(delay);
      delay = Math.min(delay * 2, 10000);
    }
    setStatus("saved", "saved ✓");
    return answer;
  }

  async function saveThen(then, go) {
    if (busy) return;
    busy = true;
    var j = await save(then);
    busy = false;
    if (j && go) location.href = go === true ? j.next : go;
  }

  form.addEventListener("submit", function (e) {
    e.preventDefault();
    var then = (e.submitter && e.submitter.value) || "next";
    saveThen(then, then === "next");
  });

  async function back() {
    if (!prev) return;
    if (dirty()) await saveThen("stay", prev); else location.href = prev;
  }

  var hasF = !!box("F");
  document.addEventListener("keydown", function (e) {
    if (e.ctrlKey || e.metaKey || e.altKey) return;
    var k = e.key;
    if (e.target === flag) {
      if (k === "Enter") { e.preventDefault(); saveThen("next", true); }
      if (k === "Escape") { flag.blur(); }
      return;
    }
    if (e.target.tagName === "INPUT" && e.target.type === "text") return;
    if (k === "Enter") { e.preventDefault(); saveThen("next", true); return; }
    if (k === "Backspace" || k === "ArrowLeft") { if (prev) { e.preventDefault(); back(); } return; }
    if (k === "0") { e.preventDefault(); boxes().forEach(function (b) { b.checked = false; }); changed(); return; }
    if ((k === "F" && e.shiftKey) || (k.toUpperCase() === "F" && !hasF)) {
      e.preventDefault();
      flag.focus();
      if (!flag.value) flag.value = "unclear question";
      flag.select();
      version++; if (!busy) setStatus("dirty", "unsaved changes (flag)");
      return;
    }
    if (k.length === 1 && !e.shiftKey) {
      var b = box(k.toUpperCase());
      if (b) { e.preventDefault(); b.checked = !b.checked; changed(); }
    }
  });

  window.addEventListener("beforeunload", function (e) {
    if (dirty() || busy) { e.preventDefault(); e.returnValue = ""; }
  });

  // Keep the lease while the page is open.
  setInterval(function () {
    fetch(url + "/lease", { method: "POST", credentials: "same-origin" }).catch(function () {});
  }, 120000);

  // Warm the cache with the next step's images.
  fetch(url + "/prefetch", { credentials: "same-origin" })
    .then(function (r) { return r.ok ? r.json() : { urls: [] }; })
    .then(function (j) {
      j.urls.forEach(function (u) { var i = new Image(); i.src = u; });
    })
    .catch(function () {});
})();
