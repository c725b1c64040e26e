// ptp-calib, shared by the step page (app.js) and the adjudication page (review.js): the next
// step's pictures decoded ahead and moved into its page when it is swapped in, and the marks the
// pages record for `cargo bench --bench page` (docs: benchmarks, "Annotator's page").
//
// - Pictures: `preload` loads and decodes pictures while they are hidden (elements of this
//   document, never of a parsed one: those do not load). `usePictures` puts those very elements
//   into the next step's page (not in the document yet) in place of its own elements for the
//   same URL, so the swap has nothing left to load or decode; a picture not decoded ahead is
//   decoded then, and the swap waits for it.
// - "On screen": `marks` stamps when every picture of the step is decoded, and then when the
//   first frame that holds the step has been produced: the next animation frame's callback, then
//   a task posted from it (it runs once that frame's style, layout and paint are done). The
//   earlier mark, the start of the frame after that one (two animation frames), is stamped too.
(function () {
  "use strict";
  var SVG = "http://www.w3.org/2000/svg";
  function now() { return performance.timeOrigin + performance.now(); }
  function all(sel, root) { return Array.prototype.slice.call(root.querySelectorAll(sel)); }

  // `imgs` as <img>, `svgs` as SVG <image> (the map's grid), one element for each entry (a
  // URL twice on a page is two elements). Answers {img: {url: [element]}, svg: {url: [element]},
  // done}: an element is listed once it is decoded; `done` settles when every one has been tried.
  function preload(imgs, svgs) {
    var pics = { img: {}, svg: {} };
    function one(kind, url) {
      var el;
      if (kind === "img") { el = new Image(); el.src = url; }
      else { el = document.createElementNS(SVG, "image"); el.setAttribute("href", url); }
      return el.decode().then(function () { (pics[kind][url] = pics[kind][url] || []).push(el); }, function () {});
    }
    pics.done = Promise.all(imgs.map(function (u) { return one("img", u); })
      .concat(svgs.map(function (u) { return one("svg", u); })));
    return pics;
  }

  // The pictures of `root`: [element, kind, url].
  function pictures(root) {
    return all("img", root).map(function (i) { return [i, "img", i.getAttribute("src")]; })
      .concat(all("svg image", root).map(function (i) { return [i, "svg", i.getAttribute("href")]; }));
  }

  // Each picture of `root` decoded ahead (in `pics`) takes its place, with its attributes (each
  // element is used once); answers a promise of the others decoded.
  function usePictures(root, pics) {
    var rest = [];
    pictures(root).forEach(function (p) {
      var el = p[0], ready = pics && pics[p[1]][p[2]], twin = ready && ready.shift();
      if (!twin) { rest.push(el.decode().catch(function () {})); return; }
      Array.prototype.forEach.call(el.attributes, function (a) {
        if (a.name !== "src" && a.name !== "href") twin.setAttribute(a.name, a.value);
      });
      el.replaceWith(twin);
    });
    return Promise.all(rest);
  }

  // A page as loaded: the decoding of every picture of `root` not loaded yet (a list of
  // promises; null for a loaded one).
  function decodeAll(root) {
    return pictures(root).map(function (p) {
      var el = p[0];
      if (p[1] === "img" && el.complete && el.naturalWidth) return null;
      return el.decode().catch(function () {});
    });
  }

  function presented() {
    return new Promise(function (done) {
      requestAnimationFrame(function () {
        var ch = new MessageChannel();
        ch.port1.onmessage = function () { done(now()); };
        ch.port2.postMessage(null);
      });
    });
  }
  function twoFrames() {
    return new Promise(function (done) {
      requestAnimationFrame(function () { requestAnimationFrame(function () { done(now()); }); });
    });
  }

  // Once `decoding` settles: {decoded, painted (the frame holding the step produced), frames2
  // (two animation frames later than `decoded`)}.
  function marks(decoding) {
    return decoding.then(function () {
      var decoded = now();
      return Promise.all([presented(), twoFrames()]).then(function (t) {
        return { decoded: decoded, painted: t[0], frames2: t[1] };
      });
    });
  }

  window.ptpSwap = { now: now, preload: preload, usePictures: usePictures, decodeAll: decodeAll, marks: marks };
})();
