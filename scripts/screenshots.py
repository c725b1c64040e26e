#!/usr/bin/env python3
"""The browser half of scripts/screenshots.sh: drives headless Chromium over WebDriver (the
standard library only, no Selenium) against a running `ptp-calib serve` and saves the docs'
pictures.

    screenshots.py --pages step|review --driver http://127.0.0.1:PORT --chromium /usr/bin/chromium \
        --base http://127.0.0.1:PORT --tokens TOKENS --profiles DIR --out docs/src/images

`--pages step` shoots the annotator's step page at three screens, `--pages review` the
adjudication page and the admin's agreement and calibration pages. TOKENS is a file of
`role token` lines for the accounts `annotator` (no labels yet), `adjudicator` and `admin`.
Every picture is one viewport at device pixel ratio 1. A page that does not come up (an error
status, a missing element, a picture that does not load) stops the script with the reason, so
a broken page never becomes a picture.
"""

import argparse
import base64
import json
import os
import re
import sys
import time
import urllib.error
import urllib.request

TIMEOUT_S = 30


class Session:
    """One browser session at `width` × `height` CSS pixels."""

    def __init__(self, driver, chromium, profile, width, height, mobile):
        self.driver = driver
        os.makedirs(profile, exist_ok=True)
        metrics = {"width": width, "height": height, "pixelRatio": 1.0,
                   "mobile": mobile, "touch": mobile}
        caps = {"capabilities": {"alwaysMatch": {"goog:chromeOptions": {
            "binary": chromium,
            "args": ["--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
                     "--disable-gpu", "--no-first-run", "--disable-background-networking",
                     "--disable-component-update", "--disable-sync", "--hide-scrollbars",
                     "--user-data-dir=" + profile],
            "mobileEmulation": {"deviceMetrics": metrics},
        }}}}
        deadline = time.monotonic() + TIMEOUT_S
        while True:
            try:
                self.id = self._call("POST", "/session", caps, in_session=False)["sessionId"]
                break
            except (urllib.error.URLError, ConnectionError) as e:
                # chromedriver may not be listening yet.
                if time.monotonic() > deadline:
                    sys.exit(f"cannot start a browser session at {driver}: {e}")
                time.sleep(0.2)
        self.size = (width, height)

    def _call(self, method, path, body=None, in_session=True):
        url = self.driver + (f"/session/{self.id}" if in_session else "") + path
        data = json.dumps(body if body is not None else {}).encode() if method == "POST" else None
        req = urllib.request.Request(url, data=data, method=method,
                                     headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=120) as r:
                return json.load(r)["value"]
        except urllib.error.HTTPError as e:
            detail = json.load(e).get("value", {})
            raise RuntimeError(f"WebDriver {method} {path}: {detail.get('message', detail)}")

    def goto(self, url):
        self._call("POST", "/url", {"url": url})

    def js(self, script, *args):
        return self._call("POST", "/execute/sync", {"script": script, "args": list(args)})

    def wait(self, what, script):
        """Polls `script` (a function body returning a truthy value when ready)."""
        deadline = time.monotonic() + TIMEOUT_S
        while True:
            v = self.js(script)
            if v:
                return v
            if time.monotonic() > deadline:
                sys.exit(f"{what}: not ready after {TIMEOUT_S} s at {self.js('return location.href;')}")
            time.sleep(0.1)

    def click(self, css):
        el = self._call("POST", "/element", {"using": "css selector", "value": css})
        self._call("POST", f"/element/{next(iter(el.values()))}/click")

    def settled(self, what, extra="true"):
        """Waits until the page has loaded, every picture is decoded and `extra` holds, then two
        animation frames so what is drawn is what is shown."""
        self.wait(what, "return document.readyState === 'complete' && "
                  "Array.prototype.every.call(document.images, function (i) { "
                  "return i.complete && i.naturalWidth > 0; }) && (" + extra + ");")
        self._call("POST", "/execute/async", {
            "script": "var done = arguments[0]; requestAnimationFrame(function () { "
                      "requestAnimationFrame(function () { done(true); }); });", "args": []})

    def shot(self, out, name):
        png = base64.b64decode(self._call("GET", "/screenshot"))
        path = os.path.join(out, name)
        with open(path, "wb") as f:
            f.write(png)
        w, h = int.from_bytes(png[16:20], "big"), int.from_bytes(png[20:24], "big")
        if (w, h) != self.size:
            sys.exit(f"{name}: {w} × {h} pixels, not the {self.size[0]} × {self.size[1]} asked")
        print(f"wrote {path} ({w} × {h}, {len(png) // 1024} KiB)")

    def sign_in(self, base, token):
        self.goto(f"{base}/login?token={token}")
        # A browser that has seen the guidelines before: they open by themselves on a first
        # visit only, and would cover the step.
        self.js("try { localStorage.setItem('ptp.guide', 'seen'); } catch (e) {} return 0;")
        self.wait("the sign-in page", "return !!document.getElementById('sign-in');")
        self.click("#sign-in")
        self.wait("signed in", "return location.pathname.indexOf('/login') !== 0 && "
                  "document.readyState === 'complete';")

    def close(self):
        self._call("DELETE", "")


def no_error(s, what):
    # The app's error pages are titled with their status ("404 · ptp-calib").
    t = s.js("return document.title;")
    if re.match(r"[45][0-9][0-9] ", t):
        sys.exit(f"{what}: the server answered an error page: {t!r}")


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--pages", required=True, choices=["step", "review"])
    for a in ["driver", "chromium", "base", "tokens", "profiles", "out"]:
        p.add_argument("--" + a, required=True)
    args = p.parse_args()
    with open(args.tokens) as f:
        tokens = dict(line.split() for line in f if line.strip())
    os.makedirs(args.out, exist_ok=True)

    def session(name, w, h, mobile=False):
        return Session(args.driver, args.chromium, os.path.join(args.profiles, name), w, h, mobile)

    (step_pages if args.pages == "step" else review_pages)(args, tokens, session)


def step_pages(args, tokens, session):
    """The annotator's step page, at three screens, on the same first step."""
    step_url = None
    for w, h, mobile in [(1440, 900, False), (1280, 720, False), (390, 844, True)]:
        s = session(f"annotator-{w}", w, h, mobile)
        s.sign_in(args.base, tokens["annotator"])
        if step_url:
            s.goto(step_url)
        s.settled("the step page", "!!document.getElementById('step') && "
                  "!!document.getElementById('step').dataset.ready && "
                  "document.querySelectorAll('#cards .card').length > 0")
        step_url = s.js("return location.href;")
        no_error(s, "the step page")
        s.shot(args.out, f"step-{w}x{h}.png")
        s.close()


def review_pages(args, tokens, session):
    """The adjudication page on the first disputed step, and the researcher's pages."""
    s = session("adjudicator", 1440, 900)
    s.sign_in(args.base, tokens["adjudicator"])
    s.goto(args.base + "/adjudicate")
    href = s.wait("a disputed step in the queue",
                  "var a = document.querySelector('a[href^=\"/adjudicate/steps/\"]'); "
                  "return a ? a.getAttribute('href') : null;")
    s.goto(args.base + href)
    s.settled("the adjudication page", "!!document.querySelector('#cards .adj-card') && "
              "!!document.getElementById('map')")
    no_error(s, "the adjudication page")
    s.shot(args.out, "adjudicate-1440x900.png")
    s.close()

    # The researcher's pages.
    s = session("admin", 1440, 900)
    s.sign_in(args.base, tokens["admin"])
    for path, name, ready in [
        ("/agreement", "agreement", "!!document.getElementById('kappa')"),
        ("/calibration", "calibration", "!!document.getElementById('pool-n')"),
    ]:
        s.goto(args.base + path)
        s.settled(f"the {name} page", ready)
        no_error(s, f"the {name} page")
        s.shot(args.out, f"{name}-1440x900.png")
    s.close()


if __name__ == "__main__":
    main()
