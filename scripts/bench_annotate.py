"""Benchmark of `vpcalib annotate` in headless Chromium (not a test: numbers printed).

    python scripts/bench_annotate.py [--photos 20] [--drags 10]

One synthetic chord photo (markers, known camera) copied to N photos in a
temporary folder; the server is started in-process (after its warm-up
compile), then Chromium (Selenium + /usr/bin/chromedriver) measures:

* page load: navigation start -> session loaded, first photo drawn (ms);
* drag -> re-fitted overlay on screen: from the mouse release to the frame
  after the fit's answer is drawn (ms, the page's own ``performance.now``).
"""
from __future__ import annotations

import argparse
import shutil
import socket
import tempfile
import threading
import time
from pathlib import Path

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--photos", type=int, default=20)
    ap.add_argument("--drags", type=int, default=10)
    args = ap.parse_args()

    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.support.ui import WebDriverWait

    from vpcalib.annotate import LiveFit, Session, make_app, make_server
    from vpcalib.core.chords import load_library, select
    from vpcalib.core.player import default_player
    from vpcalib.photos.camera import Camera
    from vpcalib.photos.synth import RenderSettings, render_synthetic_set

    tmp = Path(tempfile.mkdtemp(prefix="vpcalib-bench-annotate-"))
    try:
        t0 = time.perf_counter()
        s = render_synthetic_set(default_player(), select(load_library("builtin"), ("C",)), tmp / "src", seed=3,
                                 n_board_views=0, settings=RenderSettings(views=("top",)))
        folder = tmp / "photos"
        folder.mkdir()
        for k in range(args.photos):
            shutil.copy(s.chord_images[0], folder / f"photo_{k:02d}.png")
        print(f"render: {time.perf_counter() - t0:.1f} s")
        t0 = time.perf_counter()
        session = Session(folder)
        print(f"session of {args.photos} photos (marker pre-fill): {time.perf_counter() - t0:.2f} s")
        live = LiveFit(session, Camera.from_json(s.truth["camera"]))
        print(f"warm-up (compile or cache): {live.warm_up():.1f} s")
        with socket.socket() as so:
            so.bind(("127.0.0.1", 0))
            port = so.getsockname()[1]
        server = make_server(make_app(session, live), port)
        th = threading.Thread(target=server.run, daemon=True)
        th.start()
        while not server.started:
            time.sleep(0.05)
        opts = webdriver.ChromeOptions()
        opts.binary_location = "/usr/bin/chromium"
        for f in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--no-first-run", "--window-size=1600,1000",
                  f"--user-data-dir={tmp / 'profile'}"):
            opts.add_argument(f)
        drv = webdriver.Chrome(service=Service("/usr/bin/chromedriver"), options=opts)
        wait = WebDriverWait(drv, 120, poll_frequency=0.02)
        try:
            loads = []
            for _ in range(3):
                drv.get(f"http://127.0.0.1:{port}/")
                wait.until(lambda d: d.execute_script(
                    "return window.vp && vp.ready && vp.images[vp.index] && vp.images[vp.index].complete"))
                loads.append(drv.execute_script(
                    "var n = performance.getEntriesByType('navigation')[0]; return performance.now() - n.startTime;"))
                wait.until(lambda d: d.execute_script("return vp.fitPending === 0"))
            print(f"page load with {args.photos} photos: {np.median(loads):.0f} ms median of {len(loads)} "
                  f"(to the first photo drawn; each photo's fit follows)")
            canvas = drv.find_element("id", "canvas")
            w, h = drv.execute_script("var c = document.getElementById('canvas'); return [c.clientWidth, c.clientHeight];")
            times = []
            for k in range(args.drags):
                p = drv.execute_script("return vp.session.photos[vp.index].xy_px[10];")
                sx, sy = drv.execute_script("return vp.toScreen(arguments[0], arguments[1]);", *p)
                seq = drv.execute_script("return vp.fitSeq;")
                d = 6 if k % 2 == 0 else -6
                ActionChains(drv, duration=10).move_to_element_with_offset(
                    canvas, round(sx) - w // 2, round(sy) - h // 2).click_and_hold().move_by_offset(d, 0).release().perform()
                wait.until(lambda dr: dr.execute_script(
                    f"return vp.fitDone > {seq} && vp.fitPending === 0 && vp.lastFitSeq > {seq}"))
                times.append(drv.execute_script("return vp.lastFitScreenMs;"))
            fit_ms = drv.execute_script("return vp.fits[vp.session.photos[vp.index].name].fit_ms;")
            print(f"drag -> re-fitted overlay on screen: median {np.median(times):.0f} ms, max {np.max(times):.0f} ms "
                  f"over {len(times)} drags (server fit of the last: {fit_ms:.0f} ms)")
        finally:
            drv.quit()
            server.should_exit = True
            th.join(timeout=10)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
