"""Render a report in headless Chromium and check that every image loaded.

    python scripts/check_report_browser.py demo_out/report/report.html [--screenshot shot.png]

A copy of the HTML (same folder, so linked figures resolve) gets a small
inline script that, once the page has loaded, writes for each <img> whether
it decoded (``complete && naturalWidth > 0``) into the DOM; Chromium's
``--dump-dom`` gives the DOM back. Exit 0 when every image loaded, 1 when
one did not (each listed), 2 when Chromium is missing or fails. Installs
nothing: ``apt-get install -y chromium`` if /usr/bin/chromium is absent.
"""
from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

PROBE = """<script>
window.addEventListener('load', function () {
  var out = [];
  var imgs = document.getElementsByTagName('img');
  for (var i = 0; i < imgs.length; i++) {
    var im = imgs[i];
    out.push((im.complete && im.naturalWidth > 0 ? 'OK ' : 'MISSING ') + im.naturalWidth + 'x' +
             im.naturalHeight + ' ' + (im.alt || im.src.slice(0, 60)));
  }
  var pre = document.createElement('pre');
  pre.id = 'vpcalib-imgcheck';
  pre.textContent = 'IMAGES ' + imgs.length + '\\n' + out.join('\\n') + '\\nEND';
  document.body.appendChild(pre);
});
</script>"""

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run",
         "--allow-file-access-from-files", "--virtual-time-budget=10000"]


def find_chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        p = shutil.which(name)
        if p:
            return p
    return "/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None


class BrowserCheck:
    """Result: n_images, loaded (list of str), missing (list of str), dom_ok."""

    def __init__(self, n_images: int, loaded: list, missing: list):
        self.n_images, self.loaded, self.missing = n_images, loaded, missing

    @property
    def ok(self) -> bool:
        return self.n_images > 0 and not self.missing and len(self.loaded) == self.n_images


def check_html(html_path, chromium: str | None = None, screenshot=None, timeout_s: float = 120.0) -> BrowserCheck:
    """Load ``html_path`` in headless Chromium; report which images decoded."""
    chromium = chromium or find_chromium()
    if chromium is None:
        raise FileNotFoundError("no chromium: apt-get install -y chromium")
    html_path = Path(html_path).resolve()
    text = html_path.read_text()
    probe = html_path.with_name(f".{html_path.stem}.browsercheck.html")
    probe.write_text(text.replace("</body>", PROBE + "</body>", 1) if "</body>" in text else text + PROBE)
    try:
        with tempfile.TemporaryDirectory() as profile:
            cmd = [chromium, *FLAGS, f"--user-data-dir={profile}", "--dump-dom", probe.as_uri()]
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
            if screenshot:
                with tempfile.TemporaryDirectory() as profile2:
                    subprocess.run([chromium, *FLAGS, f"--user-data-dir={profile2}",
                                    f"--screenshot={Path(screenshot).resolve()}", "--window-size=1200,3000",
                                    html_path.as_uri()], capture_output=True, timeout=timeout_s)
    finally:
        probe.unlink(missing_ok=True)
    m = re.search(r"IMAGES (\d+)\n(.*?)\nEND", r.stdout, re.S)
    if not m:
        raise RuntimeError(f"chromium gave no image report (rc {r.returncode}): {r.stderr[-500:]}")
    lines = [ln for ln in m.group(2).splitlines() if ln.strip()]
    return BrowserCheck(int(m.group(1)), [ln for ln in lines if ln.startswith("OK ")],
                        [ln for ln in lines if ln.startswith("MISSING ")])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("html")
    ap.add_argument("--screenshot", default=None)
    ap.add_argument("--chromium", default=None)
    a = ap.parse_args(argv)
    try:
        res = check_html(a.html, a.chromium, a.screenshot)
    except (FileNotFoundError, RuntimeError, subprocess.TimeoutExpired) as e:
        print(f"check_report_browser: {e}", file=sys.stderr)
        return 2
    for ln in res.missing:
        print(ln)
    print(f"{len(res.loaded)} of {res.n_images} images loaded in Chromium"
          + ("" if res.ok else f"; {len(res.missing)} MISSING"))
    return 0 if res.ok else 1


if __name__ == "__main__":
    sys.exit(main())
