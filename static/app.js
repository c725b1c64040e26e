// ptp-calib step page: keys, saves with retries, the next step at once, zoom, map highlights.
// The page works without this script (plain form posts); this makes it faster and safer.
//
// - Keys: letters only toggle frontiers (Shift+letter: unsure), on the page and in the zoom;
//   commands are other keys. Every command ignores auto-repeat, and Enter waits until the
//   step's images are painted and 250 ms have passed since the step appeared (an Enter before
//   that is dropped, and the status says so). Enter on a focused link or button does what it
//   says.
// - Saves: each attempt sends the form's state at the moment it is sent; failures on the
//   network, 5xx, 408 and 429 are retried with backoff; a change made while a save is under way
//   is saved after it; "saved ✓" only ever describes what the server holds.
// - Kept marks: while a step has unsaved changes, the form's state is kept in sessionStorage
//   (per account and step). A session that ended (401) keeps them and says so, with a link that
//   opens the login in a new tab; the save goes through once the session is back (retried
//   every few seconds and when the tab gets focus). Backspace never saves a half-labelled
//   step: its marks stay kept and come back when the step is opened again.
// - The next step: while the annotator works, the page asks the queue for the next step (leased
//   to them) and loads and decodes its pictures hidden; the save's answer carries its page, into
//   which the decoded pictures are moved, and it is shown only once this step is saved (the
//   history API keeps Back and reload right); focus moves to the new question.
// - A flag needs its own confirmation (a dialog; Esc cancels it). The guidelines open on the
//   first visit and then with `?`.
(function () {
  "use strict";
  var GUARD_MS = 250;
  var PREFETCH_MAX_AGE_MS = 5 * 60 * 1000;
  var SESSION_RETRY_MS = 3000;
  var lightbox = document.getElementById("lightbox");
  var page = null; // the step on screen
  var prefetched = null; // {from, id, url, promise, main, title, at}
  var heartbeat = null;
  var swapKit = window.ptpSwap; // static/swap.js: pictures decoded ahead, the bench's marks
  var wake = null; // resolves the wait of a save whose session ended

  function $(id) { return document.getElementById(id); }
  function all(sel, root) { return Array.prototype.slice.call((root || document).querySelectorAll(sel)); }
  function sleep(ms) { return new Promise(function (r) { setTimeout(r, ms); }); }
  function anyDialog() { return all("dialog").some(function (d) { return d.open; }); }

  // ---- the form's state ----
  function boxes(name) { return all("#step-form input[name=" + name + "]"); }
  function box(name, letter) {
    return boxes(name).filter(function (b) { return b.value.toUpperCase() === letter; })[0];
  }
  function state() {
    var pick = function (name) { return boxes(name).filter(function (b) { return b.checked; }).map(function (b) { return b.value; }).sort(); };
    return {
      bad: pick("bad"), unsure: pick("unsure"), step_unsure: $("step-unsure").checked,
      note: $("note").value.trim(), flag: $("flag").value.trim()
    };
  }
  function apply(s) {
    boxes("bad").forEach(function (b) { b.checked = s.bad.indexOf(b.value) >= 0; });
    boxes("unsure").forEach(function (b) { b.checked = s.unsure.indexOf(b.value) >= 0; });
    $("step-unsure").checked = !!s.step_unsure;
    $("note").value = s.note || "";
    $("flag").value = s.flag || "";
  }
  function key(s) { return JSON.stringify(s); }
  function dirty() { return key(state()) !== page.held; }
  function body(s, then) {
    var b = new URLSearchParams();
    s.bad.forEach(function (l) { b.append("bad", l); });
    s.unsure.forEach(function (l) { b.append("unsure", l); });
    if (s.step_unsure) b.append("step_unsure", "1");
    b.append("note", s.note);
    b.append("flag", s.flag);
    b.append("then", then);
    // The step fetched ahead: a save or skip that moves on gets its page in the answer.
    var p = prefetched;
    if (then !== "stay" && p && page && p.from === page.id && p.id) b.append("ahead", p.id);
    return b;
  }

  // ---- kept marks (sessionStorage, per account and step) ----
  function keptKey(p) { return "ptp.kept." + p.annotator + "." + p.id; }
  function keep(p) {
    try {
      if (key(state()) === p.held) sessionStorage.removeItem(keptKey(p));
      else sessionStorage.setItem(keptKey(p), JSON.stringify({ base: p.held, state: state() }));
    } catch (e) { /* storage off: nothing kept */ }
  }
  function unkeep(p) { try { sessionStorage.removeItem(keptKey(p)); } catch (e) { /* storage off */ } }
  function kept(p) {
    try { var v = sessionStorage.getItem(keptKey(p)); return v ? JSON.parse(v) : null; } catch (e) { return null; }
  }

  function setStatus(cls, text) { var s = $("status"); s.className = "status " + cls; s.textContent = text; }
  function restStatus() {
    if (page.busy) return;
    if (dirty()) setStatus("dirty", "unsaved changes" + (state().flag !== JSON.parse(page.held).flag ? " (flag)" : ""));
    else setStatus(page.restCls, page.restText);
  }
  function sync() {
    var n = 0;
    boxes("bad").forEach(function (b) {
      var card = b.closest(".card");
      card.classList.toggle("bad", b.checked);
      if (b.checked) n += 1;
      var m = $("marker-" + card.dataset.letter);
      if (m) m.classList.toggle("is-bad", b.checked);
    });
    var t = $("tally-bad");
    if (t) t.textContent = String(n);
    var f = $("flag");
    var fb = $("flagbox");
    if (fb) fb.classList.toggle("flagged", !!f.value.trim());
    zoomSync();
  }
  function changed() { sync(); keep(page); restStatus(); }
  function toggle(name, letter) {
    var b = box(name, letter);
    if (!b) return false;
    b.checked = !b.checked;
    changed();
    return true;
  }

  // ---- saving ----
  // The step form's POST as the script sends it (answered as JSON), and a refusal's reason.
  function post(s, then) {
    return fetch(page.url, {
      method: "POST", body: body(s, then), credentials: "same-origin",
      headers: { "Accept": "application/json" }
    });
  }
  async function refusal(r) {
    var err = await r.json().catch(function () { return { error: r.statusText }; });
    return err.error || r.status;
  }

  // The session ended: say so, with a link that opens the login in a new tab; the marks stay
  // kept. Waits until the tab gets focus or a few seconds pass, then the caller tries again.
  function sessionEnded(p) {
    keep(p);
    var s = $("status");
    s.className = "status ended";
    s.textContent = "Your session ended — sign in again; your marks are kept. ";
    var a = document.createElement("a");
    a.id = "session-login";
    a.href = "/login?back=1";
    a.target = "_blank";
    a.rel = "noopener";
    a.textContent = "Sign in (opens a new tab)";
    s.appendChild(a);
    return new Promise(function (r) {
      var t = setTimeout(done, SESSION_RETRY_MS);
      function done() { clearTimeout(t); wake = null; r(); }
      wake = done;
    });
  }
  window.addEventListener("focus", function () { if (wake) wake(); });
  document.addEventListener("visibilitychange", function () { if (!document.hidden && wake) wake(); });

  // Saves until the server holds the page's latest state, then answers the server's last
  // answer; null when the server refused (the status line says why).
  async function save(then) {
    var delay = 400;
    var answer = null;
    var me = page;
    setStatus("saving", "saving…");
    while (answer === null || dirty()) {
      var s = state();
      try {
        var r = await post(s, then);
        if (r.ok) {
          answer = await r.json();
          me.savedAt = performance.timeOrigin + performance.now();
          me.held = key(s);
          if (key(state()) === me.held) unkeep(me);
          delay = 400;
          continue;
        }
        if (r.status === 401) {
          await sessionEnded(me);
          if (page !== me) return null;
          setStatus("saving", "saving…");
          continue;
        }
        if (r.status < 500 && r.status !== 408 && r.status !== 429) {
          setStatus("error", "not saved: " + (await refusal(r)));
          return null;
        }
      } catch (e) { /* network: retry */ }
      setStatus("retrying", "failed, retrying…");
      await sleep(delay);
      delay = Math.min(delay * 2, 10000);
    }
    return answer;
  }

  async function go(then) {
    if (page.busy) return;
    page.busy = true;
    var from = page;
    var answer;
    if (then === "skip") {
      setStatus("saving", "skipping…");
      try {
        var r = await post(state(), "skip");
        if (r.ok) { answer = await r.json(); unkeep(from); }
        else if (r.status === 401) { from.busy = false; await sessionEnded(from); return; }
        else setStatus("error", "not skipped: " + (await refusal(r)));
      } catch (e) { setStatus("error", "not skipped: the server cannot be reached"); }
    } else {
      answer = await save(then);
    }
    from.busy = false;
    if (!answer || page !== from) return;
    if (then === "stay") {
      from.restCls = "saved"; from.restText = "saved ✓";
      restStatus();
      return;
    }
    var msg = then === "skip" ? "step " + from.stepno + " skipped" : "step " + from.stepno + " saved ✓";
    await showNext(from, answer, msg);
  }

  // ---- the next step ----
  // While a step is on screen only the next one's pictures are fetched (decoded, and held as
  // elements the swap moves into its page, so it paints them at once): the server serves the
  // next step's page only once this one is saved or skipped, so a label is never made after its
  // later step could be seen.
  function prefetch(from) {
    var p = { from: from.id, at: Date.now(), main: null, pics: null };
    p.promise = (async function () {
      var r = await fetch(from.url + "/prefetch", { credentials: "same-origin", headers: { "Accept": "application/json" } });
      if (!r.ok) return;
      var j = await r.json();
      if (!j.url) return;
      p.id = String(j.step_id);
      p.url = j.url;
      p.pics = swapKit.preload(j.urls, j.grid ? [j.grid] : []);
      await p.pics.done;
    })().catch(function () {});
    return p;
  }

  // The prefetched step's page, once the step on screen is saved: the save's answer carries it
  // (`html`), or it is fetched now.
  function loadNext(p, html) {
    return (async function () {
      if (html === undefined) {
        var h = await fetch(p.url, { credentials: "same-origin" });
        if (!h.ok) return;
        html = await h.text();
      }
      var doc = new DOMParser().parseFromString(html, "text/html");
      var main = doc.getElementById("step");
      if (!main || main.dataset.step !== p.id) return;
      p.title = doc.title;
      main = document.adoptNode(main);
      // The pictures decoded ahead take their places; any other is decoded now (hidden: the
      // page is not in the document), so the swap has nothing left to decode.
      await swapKit.usePictures(main, p.pics);
      p.main = main;
    })().catch(function () {});
  }

  async function showNext(from, answer, msg) {
    var p = prefetched;
    if (p && p.from === from.id && Date.now() - p.at < PREFETCH_MAX_AGE_MS) {
      await Promise.race([p.promise, sleep(2000)]);
      var carried = answer.ahead && String(answer.ahead.step_id) === p.id ? answer.ahead.html : undefined;
      if (p.url) await Promise.race([loadNext(p, carried), sleep(2000)]);
      if (p.main) { swap(p, from, answer, msg); return; }
    }
    leaving = true;
    location.href = answer.next;
  }

  function swap(p, from, answer, msg) {
    prefetched = null;
    // Read before the new step is in the document (reading it after would lay the page out
    // once more, in the middle of the swap).
    var scrolled = window.scrollY;
    $("step").replaceWith(p.main);
    var swappedAt = swapKit.now();
    document.title = p.title;
    history.pushState({ step: p.id }, "", p.url);
    if (scrolled) window.scrollTo(0, 0);
    init({ msg: msg, from: from, answer: answer, swappedAt: swappedAt });
  }

  // ---- zoom (a modal dialog: focus stays inside, Esc closes, focus goes back) ----
  var zoomItems = [];
  var zoomAt = 0;
  var zoomFrom = null;
  function zoomOpen(i) {
    zoomItems = all("#cards .card").map(function (c) {
      return { letter: c.dataset.letter, title: "frontier " + c.dataset.letter, src: c.querySelector("img").dataset.full };
    });
    if ($("map")) zoomItems.push({ title: "map", map: true });
    if (!zoomItems.length) return;
    zoomAt = (i + zoomItems.length) % zoomItems.length;
    var it = zoomItems[zoomAt];
    var b = $("lightbox-body");
    b.textContent = "";
    var el;
    if (it.map) { el = $("map").cloneNode(true); el.removeAttribute("id"); all("[id]", el).forEach(function (x) { x.removeAttribute("id"); }); }
    else { el = document.createElement("img"); el.src = it.src; el.alt = "snapshot of " + it.title; }
    b.appendChild(el);
    if (!lightbox.open) {
      zoomFrom = document.activeElement;
      lightbox.showModal();
    }
    lightbox.dataset.at = String(zoomAt);
    zoomSync();
  }
  function zoomSync() {
    if (!lightbox || !lightbox.open) return;
    var it = zoomItems[zoomAt];
    var bad = it && it.letter && box("bad", it.letter) && box("bad", it.letter).checked;
    $("lightbox-title").textContent = it.title + (bad ? " — bad" : "") + " (" + (zoomAt + 1) + " of " + zoomItems.length + ")";
    $("lightbox-body").classList.toggle("is-bad", !!bad);
    var m = $("lightbox-mark");
    m.hidden = !it.letter;
    if (it.letter) m.textContent = bad ? "Not bad (" + it.letter + ")" : "Bad (" + it.letter + ")";
  }
  function zoomClose() { if (lightbox.open) lightbox.close(); }
  if (lightbox) {
    lightbox.addEventListener("close", function () {
      $("lightbox-body").textContent = "";
      var back = zoomFrom && document.contains(zoomFrom) ? zoomFrom : null;
      zoomFrom = null;
      if (back && back.focus) back.focus();
    });
    $("lightbox-close").addEventListener("click", zoomClose);
    $("lightbox-mark").addEventListener("click", function () {
      var it = zoomItems[zoomAt];
      if (it && it.letter) toggle("bad", it.letter);
    });
    lightbox.addEventListener("click", function (e) { if (e.target === lightbox || e.target.id === "lightbox-body") zoomClose(); });
  }
  function focusedCard() {
    var a = document.activeElement;
    var c = a && a.closest && a.closest(".card");
    var cards = all("#cards .card");
    if (!c) c = cards.filter(function (x) { return x.classList.contains("hl"); })[0];
    return Math.max(0, cards.indexOf(c));
  }

  // ---- the flag's confirmation ----
  var flagDialog = $("flag-dialog");
  function flagOpen() {
    var f = $("flag");
    $("flag-reason").value = f.value || "unclear question";
    $("flag-remove").hidden = !f.value;
    flagDialog.returnValue = "";
    flagDialog.showModal();
    $("flag-reason").select();
  }
  if (flagDialog) {
    flagDialog.addEventListener("close", function () {
      var f = $("flag");
      if (flagDialog.returnValue === "confirm" && $("flag-reason").value.trim()) f.value = $("flag-reason").value.trim();
      else if (flagDialog.returnValue === "remove") f.value = "";
      if (page) { changed(); }
      var q = $("question");
      if (q) q.focus();
    });
  }

  // ---- the guidelines ----
  var guide = $("guidelines");
  if (guide && $("guide-text")) {
    $("guide-slot").appendChild($("guide-text"));
    guide.addEventListener("close", function () {
      try { localStorage.setItem("ptp.guide", "seen"); } catch (e) { /* storage off */ }
      var q = $("question");
      if (q) q.focus();
    });
  }
  function guideToggle() {
    if (!guide) return;
    if (guide.open) guide.close(); else guide.showModal();
  }

  // ---- keys ----
  // Enter is taken once the step is painted and the guard has passed (`data-ready` says so).
  function ready() { return page && page.ready; }

  document.addEventListener("keydown", function (e) {
    if (!page || e.ctrlKey || e.metaKey || e.altKey) return;
    var k = e.key;
    var t = e.target;
    if (lightbox && lightbox.open) {
      if (k === "Escape") { e.preventDefault(); zoomClose(); }
      else if (k === "ArrowRight") { e.preventDefault(); if (!e.repeat) zoomOpen(zoomAt + 1); }
      else if (k === "ArrowLeft") { e.preventDefault(); if (!e.repeat) zoomOpen(zoomAt - 1); }
      else if (k === "Tab" || ((k === "Enter" || k === " ") && t.tagName === "BUTTON")) return;
      else if (k.length === 1 && /\p{L}/u.test(k)) { e.preventDefault(); if (!e.repeat) toggle(e.shiftKey ? "unsure" : "bad", k.toUpperCase()); }
      else e.preventDefault();
      return;
    }
    if (anyDialog()) return; // the guidelines or the flag's confirmation: their own keys
    var tag = t.tagName;
    if (t.id === "flag" && t.readOnly && (k === "Enter" || k === " " || k === "!")) {
      e.preventDefault();
      if (!e.repeat) flagOpen();
      return;
    }
    if ((tag === "INPUT" && t.type === "text") || tag === "TEXTAREA") {
      if (k === "Enter") { e.preventDefault(); if (!e.repeat) { t.blur(); go("next"); } }
      else if (k === "Escape") t.blur();
      return;
    }
    var element = tag === "A" || tag === "BUTTON" || tag === "SUMMARY" || tag === "SELECT";
    if (k === "Enter") {
      if (element) return; // the focused link or button does what it says
      e.preventDefault();
      if (e.repeat) return;
      if (ready()) { page.enterAt = performance.timeOrigin + e.timeStamp; go("next"); }
      else if (!page.busy) early();
      return;
    }
    if (k === " ") {
      if (element || tag === "INPUT") return;
      e.preventDefault();
      if (!e.repeat) zoomOpen(focusedCard());
      return;
    }
    var command = {
      "Backspace": back, "ArrowLeft": back,
      "ArrowRight": function () { if (!page.saved) go("skip"); },
      "0": function () { boxes("bad").forEach(function (b) { b.checked = false; }); changed(); },
      "!": flagOpen,
      "/": function () { $("note").focus(); },
      "*": function () { var s = $("step-unsure"); s.checked = !s.checked; changed(); },
      "?": guideToggle
    }[k];
    if (command) {
      if (k === "Backspace" || k === "ArrowLeft") { if (!page.prev) return; }
      e.preventDefault();
      if (!e.repeat) command();
      return;
    }
    if (k.length === 1 && /\p{L}/u.test(k)) {
      if (box(e.shiftKey ? "unsure" : "bad", k.toUpperCase())) {
        e.preventDefault();
        if (!e.repeat) toggle(e.shiftKey ? "unsure" : "bad", k.toUpperCase());
      }
    }
  });

  // An Enter the guard dropped: say so (it is not taken until the step is painted and has
  // been on screen for a moment).
  function early() {
    var me = page;
    setStatus("early", "Enter not taken: the step had only just appeared — look at it, then press Enter again");
    clearTimeout(me.earlyTimer);
    me.earlyTimer = setTimeout(function () { if (page === me && !me.busy) restStatus(); }, 2500);
  }

  // Backspace: back to the previous step without saving this one; unsaved marks stay kept.
  function back() {
    if (!page.prev || page.busy) return;
    keep(page);
    leaving = true;
    location.href = page.prev;
  }

  // ---- per step ----
  document.addEventListener("change", function (e) {
    if (page && (e.target.name === "bad" || e.target.name === "unsure" || e.target.id === "step-unsure")) changed();
  });
  document.addEventListener("input", function (e) {
    if (page && (e.target.id === "flag" || e.target.id === "note")) { keep(page); restStatus(); }
  });
  document.addEventListener("submit", function (e) {
    if (!page || e.target.id !== "step-form") return;
    e.preventDefault();
    var then = (e.submitter && e.submitter.value) || "next";
    go(then);
  });
  document.addEventListener("click", function (e) {
    var t = e.target;
    if (!t.closest) return;
    var z = t.closest(".card .zoom");
    if (z) {
      e.preventDefault();
      zoomOpen(all("#cards .card").indexOf(z.closest(".card")));
      return;
    }
    var m = t.closest("#step .marker");
    if (m) { e.preventDefault(); toggle("bad", m.dataset.letter); return; }
    if (t.closest("#guide-open")) { e.preventDefault(); guideToggle(); return; }
    if (t.closest("#map-open")) {
      e.preventDefault();
      zoomOpen(all("#cards .card").length);
      return;
    }
    if (t.closest("#flag") && $("flag").readOnly) { e.preventDefault(); flagOpen(); }
  });
  function highlight(e, on) {
    var c = e.target.closest && (e.target.closest(".card") || e.target.closest(".marker"));
    if (!c) return;
    var l = c.dataset.letter;
    [$("card-" + l), $("marker-" + l)].forEach(function (x) { if (x) x.classList.toggle("hl", on); });
  }
  document.addEventListener("mouseover", function (e) { highlight(e, true); });
  document.addEventListener("mouseout", function (e) { highlight(e, false); });
  document.addEventListener("focusin", function (e) { highlight(e, true); });
  document.addEventListener("focusout", function (e) { highlight(e, false); });

  var leaving = false; // a move the page makes itself: the marks are kept, no prompt
  window.addEventListener("beforeunload", function (e) {
    if (page && !leaving && (dirty() || page.busy)) { keep(page); e.preventDefault(); e.returnValue = ""; }
  });
  // Back and Forward between swapped steps: the server has the truth about every step.
  window.addEventListener("popstate", function () { leaving = true; location.reload(); });

  function firstVisit() {
    if (!guide) return;
    var seen = false;
    try { seen = localStorage.getItem("ptp.guide") === "seen"; } catch (e) { seen = true; }
    if (!seen) guide.showModal();
  }

  function fillHints(from, answer) {
    if (!from || !answer || !answer.labels) return;
    all(".hint[data-said-step='" + from.id + "']").forEach(function (h) {
      var l = answer.labels[h.dataset.saidLetter];
      if (!l) return;
      var card = h.closest(".card");
      var as = card && card.dataset.letter !== h.dataset.saidLetter ? " (as " + h.dataset.saidLetter + ")" : "";
      h.textContent = "you said " + (l === "bad" ? "bad" : "not bad") + " at step " + h.dataset.saidStepno + as;
    });
  }

  // Enter → painted, for `cargo bench --bench page`: the keydown's time, when the save was
  // answered, when the new step was in the document, when the page had set it up (its state,
  // the focus on the question), when its pictures were decoded, when the first frame holding it
  // was produced, and two animation frames after the decoding (the earlier mark; static/swap.js
  // says both).
  function paintRecord(enterAt, savedAt, swappedAt, setUpAt, m) {
    if (!enterAt) return;
    try {
      var list = JSON.parse(sessionStorage.getItem("ptp.paints") || "[]");
      list.push({ step: page.id, enter: enterAt, saved: savedAt || null, swapped: swappedAt || null,
        setup: setUpAt || null, decoded: m.decoded, painted: m.painted, frames2: m.frames2 });
      sessionStorage.setItem("ptp.paints", JSON.stringify(list.slice(-500)));
    } catch (e) { /* storage off */ }
  }

  function init(carry) {
    var main = $("step");
    if (!main) return;
    main.dataset.live = "1"; // the script runs this step (tests wait for it)
    var form = $("step-form");
    var status = $("status");
    page = {
      id: main.dataset.step, stepno: main.dataset.stepno, url: form.getAttribute("action"),
      annotator: main.dataset.annotator || "",
      prev: main.dataset.prev, saved: status.classList.contains("saved"),
      shownAt: performance.now(), readyAt: Infinity, ready: false, busy: false, enterAt: null
    };
    // The flag is set through its confirmation dialog only.
    $("flag").readOnly = true;
    $("flag").setAttribute("aria-haspopup", "dialog");
    var s = key(state());
    // What the server holds: the form as served (a fresh step holds nothing, which the form
    // as served also says: no mark, no note, no flag).
    page.held = s;
    page.restCls = page.saved ? "saved" : "";
    page.restText = page.saved ? "saved ✓" : "not labelled yet";
    if (carry) {
      page.restCls = "saved";
      page.restText = carry.msg + (page.saved ? " · this one saved ✓" : "");
      var p = carry.answer && carry.answer.progress;
      if (p) { $("my-done").textContent = p.done; $("my-left").textContent = p.left; }
      fillHints(carry.from, carry.answer);
      // Rendered before the last step was saved: that step is now the one Backspace goes to.
      if (carry.answer.saved) {
        page.prev = "/steps/" + carry.from.id;
        main.dataset.prev = page.prev;
        var a = $("prev");
        if (!a) {
          a = document.createElement("a");
          a.id = "prev";
          a.innerHTML = "← previous step <kbd>Backspace</kbd>";
          $("save").after(" ", a);
        }
        a.href = page.prev;
      }
    }
    var skip = $("skip");
    if (skip && page.saved) skip.hidden = true;
    // Marks kept from before (a reload, Backspace, an ended session) come back when the
    // server still holds what they started from.
    var k = kept(page);
    var restored = false;
    if (k && k.base === page.held) { apply(k.state); restored = dirty(); }
    else if (k) unkeep(page);
    sync();
    restStatus();
    if (restored) setStatus("dirty", "unsaved changes kept from before — Enter saves them");
    if (carry) {
      // The new question, announced: focus on it (screen readers read it).
      $("question").focus({ preventScroll: true });
    }
    var me = page;
    var enterAt = null;
    var savedAt = carry ? carry.from.savedAt : null;
    var swappedAt = carry ? carry.swappedAt : null;
    var setUpAt = carry ? swapKit.now() : null;
    try { enterAt = carry ? carry.from.enterAt : Number(sessionStorage.getItem("ptp.enterAt")) || null; sessionStorage.removeItem("ptp.enterAt"); } catch (e) { /* storage off */ }
    // Ready for Enter once every picture of the step is decoded and on screen. A swapped-in
    // step's pictures were decoded before the swap; a loaded page's are decoded now.
    var pics = carry ? [] : swapKit.decodeAll(main);
    swapKit.marks(Promise.all(pics)).then(function (m) {
      if (page !== me) return;
      me.readyAt = performance.now();
      paintRecord(enterAt, savedAt, swappedAt, setUpAt, m);
      // Says when Enter is taken (tests wait for it rather than for a time).
      setTimeout(function () { me.ready = true; main.dataset.ready = "1"; }, Math.max(0, me.shownAt + GUARD_MS - performance.now()));
    });
    // Shown: tell the server (it starts the work time and holds the lease), then prefetch.
    var lease = function () {
      return fetch(me.url + "/lease", { method: "POST", credentials: "same-origin", headers: { "Accept": "application/json" } }).catch(function () {});
    };
    var shown = lease();
    if (heartbeat) clearInterval(heartbeat);
    heartbeat = setInterval(lease, 120000);
    shown.then(function () { if (page === me) prefetched = prefetch(me); });
  }

  // A full page load after Enter (no prefetched step) still records its paint for the bench.
  window.addEventListener("pagehide", function () {
    try { if (page && page.enterAt) sessionStorage.setItem("ptp.enterAt", String(page.enterAt)); } catch (e) { /* storage off */ }
  });

  init(null);
  firstVisit();
})();
