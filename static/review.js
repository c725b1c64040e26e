// Review pages: keyboard decisions on the adjudication page, live precision on the calibration
// page. Everything works without this script (plain forms); it adds keys, the prefetched next
// step and live figures.
(function () {
  "use strict";

  // ---- The adjudication page ----
  // Keys: a letter or ←/→ select a disputed frontier (its card scrolled into view), 1 / 2 decide
  // it, Enter saves and shows the next step of the queue. Enter belongs to the page only: on a
  // focused link or button it does what that says; arrow keys on a focused control (a radio, a
  // note) are the control's. The next step is prefetched (its page, and its pictures decoded
  // and held as elements the swap moves into that page: static/swap.js) while the adjudicator
  // works and swapped in once the save is answered; without it, a page load.
  function all(sel, root) { return Array.prototype.slice.call((root || document).querySelectorAll(sel)); }
  var swapKit = window.ptpSwap;
  // Its own clock, not swapKit.now: the calibration page loads this script without swap.js.
  function now() { return performance.timeOrigin + performance.now(); }
  var adj = null; // the step on screen
  var prefetched = null; // { url, doc (a promise of {doc: the parsed page, pics} or null) }

  function adjStatus(cls, text, link) {
    var s = document.getElementById("status");
    if (!s) return;
    s.className = "status" + (cls ? " " + cls : "");
    s.textContent = text;
    if (link) {
      var a = document.createElement("a");
      a.href = link.href; a.target = "_blank"; a.rel = "noopener"; a.textContent = link.text;
      s.append(" ", a);
    }
  }

  function adjPaint(rec) {
    try {
      var list = JSON.parse(sessionStorage.getItem("ptp.adj.paints") || "[]");
      list.push(rec);
      sessionStorage.setItem("ptp.adj.paints", JSON.stringify(list.slice(-500)));
    } catch (e) { /* storage off */ }
  }

  function prefetch(url) {
    if (!url) return null;
    var doc = fetch(url, { credentials: "same-origin" })
      .then(function (r) { return r.ok ? r.text() : null; })
      .then(function (html) {
        if (!html) return null;
        var d = new DOMParser().parseFromString(html, "text/html");
        if (!d.getElementById("adjudicate")) return null;
        // Its pictures, decoded now (elements of this document: the parsed page's own do not
        // load), so the swap paints them at once.
        var pics = swapKit.preload(
          all("#adjudicate img", d).map(function (i) { return i.getAttribute("src"); }),
          all("#adjudicate svg image", d).map(function (i) { return i.getAttribute("href"); }));
        return pics.done.then(function () { return { doc: d, pics: pics }; });
      })
      .catch(function () { return null; });
    return { url: url, doc: doc };
  }

  function adjInit(carry) {
    var main = document.getElementById("adjudicate");
    var form = document.getElementById("adjudicate-form");
    if (!main || !form) return;
    var me = {
      main: main, form: form, busy: false,
      cards: all(".adj-card", main),
      disputed: all(".adj-card.disputed", main),
      current: -1
    };
    adj = me;
    main.dataset.live = "1";
    if (me.disputed.length) adjSelect(0, false);
    if (carry) {
      var n = carry.changed;
      adjStatus("saved", "previous step saved ✓ (" + n + " decision" + (n === 1 ? "" : "s") + " changed)");
      // The new question, announced: the focus on it (screen readers read it). Last, once
      // the step's text is all set: the focus lays the page out.
      document.getElementById("question").focus({ preventScroll: true });
    }
    var enterAt = carry ? carry.enterAt : null;
    if (!carry) {
      try { enterAt = Number(sessionStorage.getItem("ptp.adj.enterAt")) || null; sessionStorage.removeItem("ptp.adj.enterAt"); } catch (e) { /* storage off */ }
    }
    // A swapped-in step's pictures were decoded before the swap; a loaded page's are now.
    var pics = carry ? [] : swapKit.decodeAll(main);
    var setUpAt = carry ? now() : null;
    swapKit.marks(Promise.all(pics)).then(function (m) {
      if (adj !== me) return;
      if (enterAt) {
        adjPaint({ step: main.dataset.step, enter: enterAt, saved: carry ? carry.savedAt : null,
          swapped: carry ? carry.swappedAt : null, setup: setUpAt, decoded: m.decoded, painted: m.painted,
          frames2: m.frames2, swap: !!carry });
      }
      main.dataset.ready = "1";
    });
    prefetched = prefetch(main.dataset.next);
  }

  function adjSelect(i, scroll) {
    var me = adj;
    if (!me || !me.disputed.length) return;
    i = Math.max(0, Math.min(i, me.disputed.length - 1));
    me.disputed.forEach(function (c) {
      c.classList.remove("current"); c.removeAttribute("aria-current");
      var m = document.getElementById("marker-" + c.dataset.letter);
      if (m) m.classList.remove("current");
    });
    me.current = i;
    var card = me.disputed[i];
    card.classList.add("current");
    card.setAttribute("aria-current", "true");
    var marker = document.getElementById("marker-" + card.dataset.letter);
    if (marker) marker.classList.add("current");
    if (scroll) card.scrollIntoView({ block: "nearest", inline: "nearest" });
  }

  function adjSelectCard(card, scroll) {
    var i = adj ? adj.disputed.indexOf(card) : -1;
    if (i >= 0) adjSelect(i, scroll);
  }

  function adjChoose(value) {
    var me = adj;
    if (!me || me.current < 0) return;
    var r = me.disputed[me.current].querySelector('input[type=radio][value="' + value + '"]');
    if (r) { r.checked = true; r.dispatchEvent(new Event("change", { bubbles: true })); }
    if (me.current < me.disputed.length - 1) adjSelect(me.current + 1, true);
  }

  function adjSave(then, enterAt) {
    var me = adj;
    if (!me || me.busy) return;
    me.busy = true;
    var body = new URLSearchParams(new FormData(me.form));
    body.set("then", then);
    adjStatus("saving", "saving…");
    fetch(me.form.getAttribute("action"), {
      method: "POST", credentials: "same-origin", body: body,
      headers: { "Accept": "application/json" }
    }).then(function (r) {
      return r.json().catch(function () { return {}; }).then(function (j) { return { r: r, j: j }; });
    }).then(function (a) {
      if (adj !== me) return;
      if (a.r.status === 401) {
        me.busy = false;
        adjStatus("ended", "Your session ended — sign in again; your choices are still on this page, then press Enter.",
          { href: "/login?back=1", text: "Sign in (opens a new tab)" });
        return;
      }
      if (!a.r.ok) {
        me.busy = false;
        adjStatus("error", "not saved: " + (a.j.error || ("the server answered " + a.r.status)));
        return;
      }
      var savedAt = now();
      if (then !== "next") {
        location.href = me.form.getAttribute("action") + "?saved=" + a.j.changed;
        return;
      }
      var next = a.j.next;
      var p = prefetched;
      var load = function () {
        try { if (enterAt) sessionStorage.setItem("ptp.adj.enterAt", String(enterAt)); } catch (e) { /* storage off */ }
        location.href = next;
      };
      if (!p || p.url !== next) { load(); return; }
      p.doc.then(function (got) {
        if (adj !== me) return;
        var fresh = got && got.doc.getElementById("adjudicate");
        if (!fresh) { load(); return; }
        fresh = document.adoptNode(fresh);
        // The pictures decoded ahead take their places; any other is decoded first.
        return swapKit.usePictures(fresh, got.pics).then(function () {
          if (adj !== me) return;
          // Read before the new step is in the document (after, it would lay the page out
          // once more in the middle of the swap).
          var scrolled = window.scrollY;
          me.main.replaceWith(fresh);
          var swappedAt = now();
          document.title = got.doc.title;
          history.pushState({ adjudicate: 1 }, "", next);
          if (scrolled) window.scrollTo(0, 0);
          adjInit({ enterAt: enterAt, savedAt: savedAt, swappedAt: swappedAt, changed: a.j.changed });
        });
      });
    }).catch(function () {
      if (adj !== me) return;
      me.busy = false;
      adjStatus("error", "not saved: the server did not answer — press Enter to try again");
    });
  }

  function adjudication() {
    adjInit(null);
    document.addEventListener("keydown", function (e) {
      if (!adj || e.ctrlKey || e.metaKey || e.altKey) return;
      var t = e.target, tag = t && t.tagName, k = e.key;
      if ((tag === "INPUT" && t.type === "text") || tag === "TEXTAREA") {
        if (k === "Escape") { t.blur(); e.preventDefault(); }
        else if (k === "Enter") { e.preventDefault(); if (!e.repeat) adjSave("next", now()); }
        return; // typing a note
      }
      // A focused link, button, summary or select does what it says with Enter and Space.
      var element = tag === "A" || tag === "BUTTON" || tag === "SUMMARY" || tag === "SELECT";
      // Arrow keys on a focused control are the control's (a radio moves within its pair).
      var control = element || tag === "INPUT";
      if (k === "Enter") {
        if (element || !document.getElementById("save-next")) return;
        e.preventDefault();
        if (!e.repeat) adjSave("next", performance.timeOrigin + e.timeStamp);
      } else if (k === "1" || k === "2") {
        e.preventDefault(); adjChoose(k === "1" ? "bad" : "not_bad");
      } else if (k === "ArrowRight" || k === "ArrowDown" || k === "ArrowLeft" || k === "ArrowUp") {
        if (control) return;
        e.preventDefault();
        adjSelect(adj.current + (k === "ArrowRight" || k === "ArrowDown" ? 1 : -1), true);
      } else if (k.length === 1 && /\p{L}/u.test(k)) {
        var letter = k.toUpperCase();
        var card = adj.disputed.filter(function (c) { return c.dataset.letter === letter; })[0];
        if (card) { e.preventDefault(); adjSelectCard(card, true); }
      }
    });
    document.addEventListener("focusin", function (e) {
      var card = e.target.closest && e.target.closest(".adj-card");
      if (card) adjSelectCard(card, false);
    });
    document.addEventListener("click", function (e) {
      var t = e.target;
      if (!t.closest) return;
      var m = t.closest("#adjudicate .marker");
      if (m) {
        e.preventDefault();
        var card = document.getElementById("frontier-" + m.dataset.letter);
        if (card) adjSelectCard(card, true);
        return;
      }
      var c = t.closest(".adj-card");
      if (c) adjSelectCard(c, false);
    });
    document.addEventListener("submit", function (e) {
      if (!adj || e.target.id !== "adjudicate-form") return;
      e.preventDefault();
      adjSave((e.submitter && e.submitter.value) || "next", now());
    });
    // Back and Forward between swapped steps: the server has the truth about every step.
    window.addEventListener("popstate", function () { location.reload(); });
  }

  function calibration(form) {
    var policy = document.getElementById("policy");
    var target = document.getElementById("target");
    var exportPolicy = document.getElementById("export-policy");
    var live = document.getElementById("precision-live");
    if (live) live.hidden = false;
    function fmt(x) { return x.toFixed(4); }
  function set(id, v) { var el = document.getElementById(id); if (el) el.textContent = v; }
    var pending = 0;
    function refresh() {
      var t = parseFloat(target.value);
      if (!(t > 0 && t <= 1)) return;
      var id = ++pending;
      var url = "/calibration/precision?policy=" + encodeURIComponent(policy.value) +
        "&target=" + encodeURIComponent(target.value);
      fetch(url, { credentials: "same-origin", headers: { Accept: "application/json" } })
        .then(function (r) { return r.ok ? r.json() : null; })
        .then(function (p) {
          if (!p || id !== pending) return;
          set("pool-n", p.n);
          var eps = document.getElementById("epsilon");
          if (eps) {
            eps.dataset.value = p.epsilon === null ? "" : String(p.epsilon);
            eps.textContent = p.epsilon === null ? "– (the pool is empty)" : fmt(p.epsilon);
          }
          set("target-shown", p.target);
          set("n-needed", p.n_needed);
          set("more-needed", p.more_needed);
          set("more-steps", p.more_steps === null ? "–" : p.more_steps);
        })
        .catch(function () {});
    }
    policy.addEventListener("change", function () {
      if (exportPolicy) exportPolicy.value = policy.value;
      // The live ECDF follows the policy.
      var svg = document.getElementById("ecdf-svg");
      if (svg) svg.src = "/calibration/ecdf.svg?policy=" + encodeURIComponent(policy.value);
      refresh();
    });
    target.addEventListener("input", refresh);
    form.addEventListener("submit", function (e) { e.preventDefault(); refresh(); });
    var hidden = document.querySelector('#export-form input[name="target"]');
    target.addEventListener("input", function () { if (hidden) hidden.value = target.value; });
  }

  if (document.getElementById("adjudicate-form")) adjudication();
  var cal = document.getElementById("precision-form");
  if (cal) calibration(cal);
})();
