// Review pages: keyboard decisions on the adjudication page, live precision on the calibration
// page. Everything works without this script (plain forms); it only adds keys and live figures.
(function () {
  "use strict";

  function adjudication(form) {
    var cards = Array.prototype.slice.call(form.querySelectorAll(".adj-card.disputed"));
    if (!cards.length) return;
    var current = 0;
    function select(i) {
      cards.forEach(function (c) { c.classList.remove("current"); });
      current = Math.max(0, Math.min(i, cards.length - 1));
      cards[current].classList.add("current");
    }
    function choose(value) {
      var r = cards[current].querySelector('input[type=radio][value="' + value + '"]');
      if (r) { r.checked = true; }
      if (current < cards.length - 1) select(current + 1);
    }
    select(0);
    cards.forEach(function (c, i) { c.addEventListener("click", function () { select(i); }); });
    document.addEventListener("keydown", function (e) {
      if (e.ctrlKey || e.metaKey || e.altKey) return;
      var t = e.target;
      if (t && t.tagName === "INPUT" && t.type === "text") {
        if (e.key === "Escape") { t.blur(); e.preventDefault(); }
        return; // typing a note
      }
      var k = e.key;
      if (k === "Enter") {
        e.preventDefault();
        var next = document.getElementById("save-next");
        if (next) form.requestSubmit ? form.requestSubmit(next) : next.click();
      } else if (k === "1") {
        e.preventDefault(); choose("bad");
      } else if (k === "2") {
        e.preventDefault(); choose("not_bad");
      } else if (k.length === 1 && /[a-zA-Z]/.test(k)) {
        var letter = k.toUpperCase();
        for (var i = 0; i < cards.length; i++) {
          if (cards[i].dataset.letter === letter) { e.preventDefault(); select(i); return; }
        }
      } else if (k === "ArrowRight" || k === "ArrowDown") {
        e.preventDefault(); select(current + 1);
      } else if (k === "ArrowLeft" || k === "ArrowUp") {
        e.preventDefault(); select(current - 1);
      }
    });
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

  var adj = document.getElementById("adjudicate-form");
  if (adj) adjudication(adj);
  var cal = document.getElementById("precision-form");
  if (cal) calibration(cal);
})();
