"""`vpcalib annotate` driven in a real headless Chromium (Selenium + Debian's chromium-driver).

A synthetic chord photo (known truth) whose saved annotation has one landmark
displaced: the page drags it back (a non-zoomed and a zoomed view), sets the
chord label and saves; the files validate, the point is where it was dropped
and `vpcalib measure` on the folder recovers the photo's angles. A real photo
(../shared/data/real/guitar-photos/) is screenshotted with its skeleton drawn.
Bad input: a folder without photos, an unreadable image, a corrupt
annotations file, two saves at once, requests for paths outside the folder.
"""
import http.client
import json
import shutil
import socket
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from vpcalib.core.errors import InputError

DISPLACED = 10                     # middle_pip
SHIFT_PX = np.array([26.0, -19.0])
CHROMEDRIVER = "/usr/bin/chromedriver"
CHROMIUM = "/usr/bin/chromium"


# --------------------------------------------------------------------------- fixtures

@pytest.fixture(scope="module")
def synth(tmp_path_factory, builtin_library):
    from vpcalib.core.chords import select
    from vpcalib.core.player import default_player
    from vpcalib.photos.camera import Camera, write_camera
    from vpcalib.photos.landmarks import write_coco
    from vpcalib.photos.synth import RenderSettings, render_synthetic_set

    d = tmp_path_factory.mktemp("annotate")
    s = render_synthetic_set(default_player(), select(builtin_library, ("C",)), d / "photos", seed=3,
                             n_board_views=0, settings=RenderSettings(views=("top",)))
    (d / "photos" / "truth.json").rename(d / "truth.json")      # the stages must not see the truth
    write_camera(d / "camera.json", Camera.from_json(s.truth["camera"]))
    ph = s.truth["photos"][0]
    xy = np.asarray(ph["landmarks_px"], float)
    vis = np.where(ph["visible"], 2, 0)
    assert vis[DISPLACED] == 2
    moved = xy.copy()
    moved[DISPLACED] += SHIFT_PX
    write_coco(d / "photos" / "annotations.json", {ph["image"]: (moved, vis)})
    return {"dir": d, "truth": s.truth, "photo": ph, "xy": xy, "vis": vis}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Server:
    def __init__(self, folder, camera=None):
        from vpcalib.annotate import LiveFit, Session, make_app, make_server

        self.session = Session(folder)
        self.live = LiveFit(self.session, camera)
        self.live.warm_up()
        self.port = _free_port()
        self.server = make_server(make_app(self.session, self.live), self.port)
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        t0 = time.monotonic()
        while not self.server.started:
            assert time.monotonic() - t0 < 60, "server did not start"
            time.sleep(0.05)
        self.url = f"http://127.0.0.1:{self.port}/"

    def stop(self):
        self.server.should_exit = True
        self.thread.join(timeout=10)


@pytest.fixture(scope="module")
def start_server():
    servers = []

    def start(folder, camera=None):
        s = _Server(folder, camera)
        servers.append(s)
        return s
    yield start
    for s in servers:
        s.stop()


@pytest.fixture(scope="module")
def browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    if not Path(CHROMIUM).exists() or not Path(CHROMEDRIVER).exists():
        pytest.fail("chromium / chromedriver missing: apt-get install -y chromium chromium-driver")
    import tempfile

    profile = tempfile.mkdtemp(prefix="vpcalib-annotate-chrome-")
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--no-first-run", "--disable-dev-shm-usage",
                 "--window-size=1600,1000", "--force-device-scale-factor=1", f"--user-data-dir={profile}"):
        opts.add_argument(flag)
    drv = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    drv.set_script_timeout(120)
    drv.command_executor.client_config.timeout = 180     # a hung browser fails the test, not blocks it
    yield drv
    drv.quit()
    shutil.rmtree(profile, ignore_errors=True)


def _wait(drv, js, timeout=120.0):
    """Wait until the JS expression is truthy (explicit page state, not sleeps)."""
    from selenium.webdriver.support.ui import WebDriverWait

    return WebDriverWait(drv, timeout, poll_frequency=0.05).until(lambda d: d.execute_script("return " + js))


def _open(drv, server):
    drv.get(server.url)
    _wait(drv, "window.vp && vp.ready && vp.fitPending === 0 && (vp.session.photos[vp.index].error !== '' || "
               "(vp.images[vp.index] && vp.images[vp.index].complete))")


def _fit_settled(drv):
    _wait(drv, "vp.fitPending === 0 && vp.fitDone === vp.fitSeq")


def _drag_landmark(drv, i, target_xy):
    """Drag landmark i onto image point target_xy; return (where the page put it, where the
    mouse dropped it in image px)."""
    from selenium.webdriver.common.action_chains import ActionChains

    canvas = drv.find_element("id", "canvas")
    w, h = drv.execute_script("var c = document.getElementById('canvas'); return [c.clientWidth, c.clientHeight];")
    p0 = drv.execute_script(f"return vp.session.photos[vp.index].xy_px[{i}];")
    s0 = drv.execute_script("return vp.toScreen(arguments[0], arguments[1]);", *p0)
    s1 = drv.execute_script("return vp.toScreen(arguments[0], arguments[1]);", *target_xy)
    scale = drv.execute_script("return vp.view.s;")
    g = [round(s0[0]), round(s0[1])]                      # grab (whole CSS px) near the point
    d = [round(s1[0] - s0[0]), round(s1[1] - s0[1])]      # the drop, as close as whole px allow
    seq = drv.execute_script("return vp.fitSeq;")
    chain = ActionChains(drv, duration=20)
    chain.move_to_element_with_offset(canvas, g[0] - w // 2, g[1] - h // 2).click_and_hold()
    chain.move_by_offset(d[0] // 2, d[1] // 2).move_by_offset(d[0] - d[0] // 2, d[1] - d[1] // 2).release()
    chain.perform()
    _wait(drv, f"vp.fitSeq > {seq}")
    _fit_settled(drv)
    got = drv.execute_script(f"return vp.session.photos[vp.index].xy_px[{i}];")
    dropped = [p0[0] + d[0] / scale, p0[1] + d[1] / scale]
    return np.asarray(got), np.asarray(dropped)


# --------------------------------------------------------------------------- the main story

@pytest.mark.slow
def test_drag_label_save_measure(synth, start_server, browser):
    from vpcalib.cli.main import main
    from vpcalib.core.hand import HandGeometry
    from vpcalib.core.io import read_json
    from vpcalib.photos.camera import read_camera

    photos = synth["dir"] / "photos"
    srv = start_server(photos, read_camera(synth["dir"] / "camera.json"))
    drv = browser
    _open(drv, srv)
    truth = synth["xy"][DISPLACED]
    fit = drv.execute_script("return vp.fits[vp.session.photos[vp.index].name];")
    # the displaced point stands out in the live fit
    assert fit["ok"], fit
    assert fit["residuals_px"][DISPLACED] > 10.0, fit["residuals_px"]
    worst = int(np.nanargmax([r if r is not None else np.nan for r in fit["residuals_px"]]))
    assert worst == DISPLACED
    # non-zoomed view: drag it back
    assert drv.execute_script("return vp.view.s;") < 1.0
    got, dropped = _drag_landmark(drv, DISPLACED, truth)
    assert np.all(np.abs(got - dropped) <= 1.0), (got, dropped)
    assert np.all(np.abs(got - truth) <= 1.0), (got, truth)
    # zoomed view (x4, centred on the point): drag it onto the truth again
    drv.execute_script("vp.zoomAt(4.0); vp.centreOn(arguments[0], arguments[1]);", *truth)
    assert drv.execute_script("return vp.view.s;") > 2.5
    got, dropped = _drag_landmark(drv, DISPLACED, truth)
    assert np.all(np.abs(got - dropped) <= 1.0) and np.all(np.abs(got - truth) <= 1.0), (got, dropped, truth)
    fit = drv.execute_script("return vp.fits[vp.session.photos[vp.index].name];")
    assert fit["residuals_px"][DISPLACED] < 5.0, fit["residuals_px"]
    # the chord label, from the library (autocomplete list), then save
    assert drv.execute_script("return document.querySelectorAll('#chord-list option').length;") > 10
    box = drv.find_element("id", "chord")
    box.clear()
    box.send_keys("C\n")
    _wait(drv, "vp.session.photos[vp.index].chord === 'C'")
    _fit_settled(drv)
    tips = drv.execute_script("return vp.fits[vp.session.photos[vp.index].name].fingertips;")
    assert len(tips) == 5 and not any(t["warning"] for t in tips), tips     # labelled C, fitted C
    drv.find_element("id", "save").click()
    _wait(drv, "document.getElementById('status').dataset.state === 'saved'")

    name = synth["photo"]["image"]
    ann = read_json(photos / "annotations.json", "annotations")           # validates
    kp = np.asarray(ann["annotations"][0]["keypoints"], float).reshape(21, 3)
    assert ann["images"][0]["file_name"] == name
    assert np.all(np.abs(kp[DISPLACED, :2] - got) < 1e-6) and np.all(np.abs(kp[DISPLACED, :2] - truth) <= 1.0)
    assert (photos / "annotations.json.bak").exists()                      # the previous version
    bak = json.loads((photos / "annotations.json.bak").read_text())
    assert np.allclose(np.reshape(bak["annotations"][0]["keypoints"], (21, 3))[DISPLACED, :2],
                       truth + SHIFT_PX)
    assert (photos / "labels.csv").read_text() == f"image,chord\n{name},C\n"
    # reopening continues where the user left off
    _open(drv, srv)
    again = drv.execute_script("return vp.session.photos[0];")
    assert again["chord"] == "C" and np.allclose(again["xy_px"][DISPLACED], got)

    out = synth["dir"] / "measurements.json"
    rc = main(["measure", str(photos), "--camera", str(synth["dir"] / "camera.json"), "--out", str(out),
               "--quiet"])
    assert rc == 0
    doc = read_json(out, "measurements")
    p = next(q for q in doc["photos"] if q["image"] == name)
    assert p["status"] == "ok" and p["chord"] == "C" and p["diagnostics"]["landmark_source"].endswith(
        "annotations.json")
    hand = HandGeometry.from_json(synth["truth"]["player"]["hand"])
    span = np.degrees(np.asarray(hand.rom_rad[..., 1] - hand.rom_rad[..., 0]))
    err = (np.asarray(p["a"]) - np.asarray(synth["photo"]["a"])) * span
    seen = _observed_dofs(synth["vis"])
    rms_seen = float(np.sqrt(np.mean(err[seen] ** 2)))
    print(f"angles after the drag: RMS {rms_seen:.2f} deg over the {int(seen.sum())} DOFs the photo shows; "
          f"{np.sqrt(np.mean(err ** 2)):.2f} deg over all 20 (one view, no thumb tip)")
    assert seen.sum() >= 12 and rms_seen < 3.0, err


def _observed_dofs(vis):
    """DOFs the photo shows: the joint's landmark and the next one out are visible (as in test_measure)."""
    ob = np.zeros((5, 4), bool)
    for i in range(5):
        lv = [bool(vis[1 + 4 * i + k]) for k in range(4)]
        ob[i, 0] = ob[i, 1] = lv[0] and lv[1]
        ob[i, 2] = lv[1] and lv[2]
        ob[i, 3] = lv[2] and lv[3]
    return ob


# --------------------------------------------------------------------------- a real photo

@pytest.mark.slow
def test_real_photo_skeleton_drawn(shared_dir, tmp_path, start_server, browser):
    import cv2

    src = shared_dir / "data" / "real" / "guitar-photos"
    d = tmp_path / "real"
    d.mkdir()
    shutil.copy(src / "image102.jpg", d / "image102.jpg")     # a copy in tmp, never in the repo
    (d / "broken.jpg").write_bytes(b"not a jpeg at all")
    from vpcalib.photos.landmarks import write_coco

    tips = np.loadtxt(src / "image102_fingers.csv", delimiter=",")
    xy = np.full((21, 2), np.nan)
    vis = np.zeros(21, int)
    for k, lm in enumerate((8, 12, 16, 20)):
        if tips[k, 0] >= 0:
            xy[lm], vis[lm] = tips[k], 2
    write_coco(d / "annotations.json", {"image102.jpg": (xy, vis)})
    srv = start_server(d)
    drv = browser
    drv.execute_script("try { localStorage.clear(); } catch (e) {}")
    _open(drv, srv)
    if drv.execute_script("return vp.session.photos[vp.index].name;") != "image102.jpg":
        drv.find_element("tag name", "body").send_keys("n")
        _wait(drv, "vp.session.photos[vp.index].name === 'image102.jpg' && vp.images[vp.index].complete")
    canvas = drv.find_element("id", "canvas")
    seq = drv.execute_script("return vp.fitSeq;")
    canvas.send_keys("t")                                     # place the missing landmarks
    _wait(drv, f"vp.fitSeq > {seq} && vp.session.photos[vp.index].vis.every(v => v === 2)")
    _fit_settled(drv)
    shot = tmp_path / "annotate_real.png"
    canvas.screenshot(str(shot))
    on = cv2.imread(str(shot))
    canvas.send_keys("h")                                     # the overlay off: the bare photo
    _wait(drv, "vp.overlay === false")
    off = cv2.imdecode(np.frombuffer(canvas.screenshot_as_png, np.uint8), cv2.IMREAD_COLOR)
    assert on.shape == off.shape
    pts = drv.execute_script("var p = vp.session.photos[vp.index]; return p.xy_px.map(q => vp.toScreen(q[0], q[1]));")
    drawn = 0
    for x, y in np.rint(pts).astype(int):
        a = on[y - 1:y + 2, x - 1:x + 2].astype(int)
        b = off[y - 1:y + 2, x - 1:x + 2].astype(int)
        drawn += int(np.max(np.abs(a - b)) > 40)
    assert drawn == 21, drawn
    # keyboard: next landmark, then visible -> hidden (re-fitted)
    canvas.send_keys("h")
    sel = drv.execute_script("return vp.selected;")
    canvas.send_keys("l")
    _wait(drv, f"vp.selected === {(sel + 1) % 21}")
    seq = drv.execute_script("return vp.fitSeq;")
    canvas.send_keys("v")
    _wait(drv, f"vp.session.photos[vp.index].vis[{(sel + 1) % 21}] === 1 && vp.fitSeq > {seq}")
    _fit_settled(drv)
    # the unreadable image: the page says so
    canvas.send_keys("n")
    _wait(drv, "vp.session.photos[vp.index].name === 'broken.jpg'")
    msg = drv.find_element("id", "photo-error")
    assert msg.is_displayed() and "unreadable image" in msg.text


# --------------------------------------------------------------------------- bad input

def test_folder_without_photos(tmp_path, capsys):
    from vpcalib.annotate import Session
    from vpcalib.cli.main import main

    (tmp_path / "notes.txt").write_text("no photos here")
    with pytest.raises(InputError, match="no photos"):
        Session(tmp_path)
    assert main(["annotate", str(tmp_path), "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert "no photos" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_corrupt_annotations_start_fresh(synth, tmp_path, start_server, browser):
    d = tmp_path / "corrupt"
    d.mkdir()
    shutil.copy(synth["dir"] / "photos" / synth["photo"]["image"], d)
    bad = '{"images": [ this is not JSON'
    (d / "annotations.json").write_text(bad)
    srv = start_server(d)
    drv = browser
    _open(drv, srv)
    banner = drv.find_element("id", "banner")
    assert banner.is_displayed() and "annotations.json" in banner.text
    # saving is refused while the corrupt file is there (it is not overwritten)
    drv.execute_script("vp.save();")
    _wait(drv, "document.getElementById('status').dataset.state === 'error'")
    assert (d / "annotations.json").read_text() == bad
    drv.find_element("id", "fresh").click()
    _wait(drv, "document.getElementById('banner').hidden === true && vp.session.load_error === ''")
    kept = list(d.glob("annotations.json.corrupt-*"))
    assert len(kept) == 1 and kept[0].read_text() == bad
    _wait(drv, "vp.session.photos[vp.index].source === 'markers'")
    drv.execute_script("vp.save();")
    _wait(drv, "document.getElementById('status').dataset.state === 'saved'")
    from vpcalib.core.io import read_json

    read_json(d / "annotations.json", "annotations")


def test_bad_photo_annotation_falls_back_and_is_replaced(shared_dir, tmp_path):
    """One photo's bad annotation (20 keypoints): a warning, the next source (none here)
    fills in; saving replaces the entry and keeps the old file as .bak."""
    from vpcalib.annotate import Session
    from vpcalib.core.io import read_json

    src = shared_dir / "data" / "real" / "guitar-photos" / "image102.jpg"
    shutil.copy(src, tmp_path / "a.jpg")
    bad = {"images": [{"id": 1, "file_name": "a.jpg"}],
           "annotations": [{"image_id": 1, "keypoints": [10.0, 10.0, 2] * 20}]}
    (tmp_path / "annotations.json").write_text(json.dumps(bad))
    s = Session(tmp_path)
    ph = s.photos[0]
    assert ph.error == "" and "63" in ph.warning and ph.source in ("none", "markers")   # the next source
    xy = [None] * 21
    xy[0] = [50.0, 60.0]
    s.save({"a.jpg": {"xy_px": xy, "vis": [2] + [0] * 20, "chord": "Am"}})
    doc = read_json(tmp_path / "annotations.json", "annotations")
    assert doc["annotations"][0]["keypoints"][:3] == [50.0, 60.0, 2]
    assert json.loads((tmp_path / "annotations.json.bak").read_text()) == bad
    assert (tmp_path / "labels.csv").read_text() == "image,chord\na.jpg,Am\n"
    with pytest.raises(InputError, match="visibility"):
        s.update("a.jpg", {"xy_px": xy, "vis": [3] + [0] * 20})
    with pytest.raises(InputError, match="no photo"):
        s.update("../a.jpg", {"chord": "C"})


def test_prefill_sources_best_first(shared_dir, tmp_path):
    """A detector source in front of the markers fills a photo; the saved annotation
    comes before both on reopening."""
    from types import SimpleNamespace

    from vpcalib.annotate import DEFAULT_SOURCES, Session, detection_source
    from vpcalib.photos.landmarks import Landmarks2D

    shutil.copy(shared_dir / "data" / "real" / "guitar-photos" / "image102.jpg", tmp_path / "a.jpg")
    xy = np.tile([[100.0, 120.0]], (21, 1)) + np.arange(21)[:, None]
    fake = Landmarks2D(xy, np.ones(21), np.ones(21), "fake")
    srcs = (DEFAULT_SOURCES[0], detection_source(lambda img: SimpleNamespace(landmarks=fake), "fake"),
            DEFAULT_SOURCES[1])
    s = Session(tmp_path, sources=srcs)
    assert s.photos[0].source == "fake" and np.allclose(s.photos[0].xy_px, xy)
    s.save({"a.jpg": {"chord": "C"}})
    again = Session(tmp_path, sources=srcs)
    assert again.photos[0].source == "annotations.json" and np.allclose(again.photos[0].xy_px, xy)
    assert again.photos[0].chord == "C"


def test_neck_points_and_annotations_match_a_name_in_another_unicode_form(tmp_path):
    """A photo named on macOS (NFD: "e" + a combining accent) finds its neck points and its
    annotation written with the name typed (NFC), through measure's readers (one reader of
    neck_points.json for annotate and measure); saving keeps them."""
    import unicodedata

    import cv2

    from vpcalib.annotate import Session
    from vpcalib.measure.folder import read_neck_points
    from vpcalib.photos.image_io import name_key
    from vpcalib.photos.landmarks import write_coco

    mac, typed = unicodedata.normalize("NFD", "Akkord é 1.png"), "Akkord é 1.png"
    assert mac != typed
    cv2.imwrite(str(tmp_path / mac), np.full((120, 160, 3), 90, np.uint8))
    pts = [{"kind": "fret_edge", "fret": n, "edge": "bass", "xy_px": [20.0 + 10 * n, 30.0]} for n in range(1, 5)]
    (tmp_path / "neck_points.json").write_text(json.dumps(
        {"format": "vpcalib.neck_points", "version": 1, "photos": [{"image": typed, "points": pts}]}))
    xy = np.tile([[40.0, 50.0]], (21, 1)) + np.arange(21)[:, None]
    write_coco(tmp_path / "annotations.json", {typed: (xy, [2] * 21)})
    s = Session(tmp_path)
    ph = s.photos[0]
    assert ph.name == mac and ph.neck_points == pts and ph.error == ""
    assert ph.source == "annotations.json" and np.allclose(ph.xy_px, xy)
    s.save({mac: {"chord": "Em"}})
    assert read_neck_points(tmp_path)[name_key(mac)] == pts
    assert Session(tmp_path).photos[0].neck_points == pts


def test_labels_saved_to_the_file_they_came_from_and_a_label_conflict_blocks_only_the_save(tmp_path):
    """A folder labelled in labels.json: a save updates labels.json and adds no labels.csv (a
    second file that measure would then refuse as disagreeing). Two label files that disagree:
    the save is refused naming the label files, not annotations.json, whose "start fresh" would
    have moved good annotations aside."""
    import cv2

    from vpcalib.annotate import Session
    from vpcalib.measure.folder import read_labels
    from vpcalib.photos.landmarks import write_coco

    for n in ("a.png", "b.png"):
        cv2.imwrite(str(tmp_path / n), np.full((120, 160, 3), 90, np.uint8))
    (tmp_path / "labels.json").write_text('{"a.png": "C", "b.png": "G"}')
    s = Session(tmp_path)
    assert [ph.chord for ph in s.photos] == ["C", "G"] and s.labels_error == ""
    s.save({"b.png": {"chord": "Em"}})
    assert not (tmp_path / "labels.csv").exists()
    assert read_labels(tmp_path, None) == ({"a.png": "C", "b.png": "Em"}, str(tmp_path / "labels.json"))
    write_coco(tmp_path / "annotations.json", {"a.png": (np.full((21, 2), 50.0), [2] * 21)})
    good = (tmp_path / "annotations.json").read_bytes()
    (tmp_path / "labels.csv").write_text("image,chord\na.png,C\nb.png,G\n")
    s = Session(tmp_path)
    assert "label 1 photo(s) differently" in s.labels_error and s.load_error == ""
    assert s.to_json()["labels_error"] == s.labels_error
    with pytest.raises(InputError, match="not saved: .*labels.csv and labels.json") as e:
        s.save({"a.png": {"chord": "D"}})
    assert "label file" in e.value.fix and "start fresh" not in e.value.fix
    assert (tmp_path / "annotations.json").read_bytes() == good
    assert (tmp_path / "labels.csv").read_text() == "image,chord\na.png,C\nb.png,G\n"


def _post(url, doc):
    req = urllib.request.Request(url, data=json.dumps(doc).encode(), headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=120) as r:
        return json.loads(r.read())


@pytest.mark.slow
def test_two_tabs_save_at_once(synth, tmp_path, start_server):
    from vpcalib.core.io import read_json

    d = tmp_path / "two"
    d.mkdir()
    img = synth["dir"] / "photos" / synth["photo"]["image"]
    shutil.copy(img, d / "a.png")
    shutil.copy(img, d / "b.png")
    srv = start_server(d)
    state = {p["name"]: p for p in json.loads(urllib.request.urlopen(srv.url + "api/session", timeout=60).read())["photos"]}
    errors, reads = [], [0]
    stop = threading.Event()

    def tab(name, chord, n):
        try:
            for k in range(n):
                xy = [list(p) if p else None for p in state[name]["xy_px"]]
                xy[0] = [100.0 + k, 200.0 + k]
                _post(srv.url + "api/save", {"edits": {name: {"xy_px": xy, "vis": [2 if p else 0 for p in xy],
                                                              "chord": chord}}})
        except Exception as e:          # noqa: BLE001  (reported below)
            errors.append(repr(e))

    def reader():
        while not stop.is_set():
            for f in ("annotations.json", "labels.csv"):
                p = d / f
                if p.exists():
                    text = p.read_text()
                    if f.endswith(".json"):
                        json.loads(text)                   # never half-written
                    else:
                        assert text.startswith("image,chord\n") and text.endswith("\n")
                    reads[0] += 1

    r = threading.Thread(target=reader)
    r.start()
    tabs = [threading.Thread(target=tab, args=("a.png", "C", 15)), threading.Thread(target=tab, args=("b.png", "G", 15))]
    for t in tabs:
        t.start()
    for t in tabs:
        t.join()
    stop.set()
    r.join()
    assert not errors, errors
    assert reads[0] > 0
    doc = read_json(d / "annotations.json", "annotations")
    kp = {im["file_name"]: np.reshape(a["keypoints"], (21, 3)) for im, a in zip(doc["images"], doc["annotations"])}
    assert set(kp) == {"a.png", "b.png"}                  # neither tab's photo lost
    assert np.allclose(kp["a.png"][0, :2], [114, 214]) and np.allclose(kp["b.png"][0, :2], [114, 214])
    assert (d / "labels.csv").read_text() == "image,chord\na.png,C\nb.png,G\n"
    assert not [p for p in d.iterdir() if p.suffix == ".tmp"]


@pytest.mark.slow
def test_server_refuses_paths_outside(synth, tmp_path, start_server):
    d = tmp_path / "paths"
    d.mkdir()
    shutil.copy(synth["dir"] / "photos" / synth["photo"]["image"], d / "x.png")
    (tmp_path / "secret.txt").write_text("SECRET")
    srv = start_server(d)
    ok = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=30)
    for path in ("/static/../session.py", "/static/%2e%2e/session.py", "/static/..%2f..%2fcore%2fio.py",
                 "/static/%2e%2e%2f%2e%2e%2f..%2fsecret.txt", "/api/image/1", "/api/image/-1",
                 "/api/image/..%2fsecret.txt", "/api/image/x.png", "/../secret.txt", "/secret.txt",
                 "/x.png", "/etc/passwd"):
        ok.request("GET", path)
        r = ok.getresponse()
        body = r.read()
        assert r.status in (400, 404), (path, r.status)
        assert b"SECRET" not in body and b"import" not in body, path
    ok.request("GET", "/api/image/0")
    r = ok.getresponse()
    assert r.status == 200 and r.read() == (d / "x.png").read_bytes()
    ok.request("GET", "/static/app.js")
    r = ok.getresponse()
    assert r.status == 200 and b"vpcalib annotate" in r.read()
    # the page loads nothing from outside
    for f in Path(__import__("vpcalib.annotate.server", fromlist=["x"]).STATIC_DIR).iterdir():
        text = f.read_text()
        assert "http://" not in text and "https://" not in text, f.name


# --------------------------------------------------------------------------- neck points

@pytest.mark.slow
def test_neck_points_marked_on_the_page_reach_measure(synth, tmp_path, start_server, browser):
    """A photo whose neck markers are painted over: the fret wires clicked on the page
    register the neck (grid drawn), are saved to neck_points.json, and `vpcalib measure`
    uses them (neck known, string/fret, angles)."""
    import cv2
    from selenium.webdriver.common.action_chains import ActionChains

    from vpcalib.cli.main import main
    from vpcalib.core.io import read_json
    from vpcalib.core.neck import NeckGeometry
    from vpcalib.photos.camera import Pose, read_camera
    from vpcalib.photos.landmarks import write_coco
    from vpcalib.photos.neck_pose import (
        NeckMarkerLayout,
        detect_neck_markers,
        neck_point_mm,
        neck_pose_from_markers,
    )

    cam = read_camera(synth["dir"] / "camera.json")
    d = tmp_path / "neck"
    d.mkdir()
    name = synth["photo"]["image"]
    img = cv2.imread(str(synth["dir"] / "photos" / name))
    for c in detect_neck_markers(img, NeckMarkerLayout.default()).values():
        centre = c.mean(0)
        cv2.fillConvexPoly(img, np.rint(centre + 1.4 * (c - centre)).astype(np.int32), (120, 110, 100))
    assert not neck_pose_from_markers(img, cam).ok
    cv2.imwrite(str(d / name), img)
    write_coco(d / "annotations.json", {name: (synth["xy"], synth["vis"])})
    pose = Pose.from_json(synth["photo"]["pose"])
    neck = NeckGeometry()
    want = [{"kind": "fret_edge", "fret": n, "edge": e} for e in ("bass", "treble") for n in range(1, 9)]
    uv = cam.project(np.array([neck_point_mm(p, neck) for p in want]), pose)
    w_img, h_img = cam.image_size
    inside = [(p, q) for p, q in zip(want, uv) if 5 <= q[0] <= w_img - 5 and 5 <= q[1] <= h_img - 5]
    assert len(inside) >= 6 and {p["edge"] for p, _ in inside} == {"bass", "treble"}

    srv = start_server(d, cam)
    drv = browser
    _open(drv, srv)
    drv.execute_script("document.getElementById('mode').value = 'neck'; vp.mode = 'neck';")
    canvas = drv.find_element("id", "canvas")
    w, h = drv.execute_script("var c = document.getElementById('canvas'); return [c.clientWidth, c.clientHeight];")
    for p, q in inside:
        drv.execute_script("document.getElementById('neck-kind').value = arguments[0];"
                           "document.getElementById('neck-num').value = arguments[1];", f"fret_edge:{p['edge']}", p["fret"])
        sx, sy = drv.execute_script("return vp.toScreen(arguments[0], arguments[1]);", float(q[0]), float(q[1]))
        ActionChains(drv, duration=10).move_to_element_with_offset(canvas, round(sx) - w // 2,
                                                                   round(sy) - h // 2).click().perform()
    _wait(drv, f"vp.session.photos[vp.index].neck_points.length === {len(inside)}")
    _fit_settled(drv)
    fit = drv.execute_script("return vp.fits[vp.session.photos[vp.index].name];")
    assert fit["neck"]["method"] == "points" and fit["neck"]["grid"] is not None, fit["neck"]
    assert len(fit["neck"]["grid"]["frets"]) == neck.n_frets + 1 and len(fit["neck"]["grid"]["strings"]) == 6
    drv.execute_script("var m = document.getElementById('mode'); m.value = 'hand';"      # back to landmarks
                       "m.dispatchEvent(new Event('change'));")
    _wait(drv, "vp.mode === 'hand'")
    box = drv.find_element("id", "chord")
    box.clear()
    box.send_keys("C\n")
    _wait(drv, "vp.session.photos[vp.index].chord === 'C'")
    drv.find_element("id", "save").click()
    _wait(drv, "document.getElementById('status').dataset.state === 'saved'")
    doc = read_json(d / "neck_points.json", "neck_points")
    pts = doc["photos"][0]["points"]
    assert doc["photos"][0]["image"] == name and len(pts) == len(inside)
    for got, (p, q) in zip(pts, inside):
        assert got["kind"] == "fret_edge" and got["fret"] == p["fret"] and got["edge"] == p["edge"]
        assert np.all(np.abs(np.asarray(got["xy_px"]) - q) <= 1.0), (got, q)

    out = d.parent / "neck_measurements.json"
    assert main(["measure", str(d), "--camera", str(synth["dir"] / "camera.json"), "--out", str(out),
                 "--quiet"]) == 0
    m = read_json(out, "measurements")["photos"][0]
    assert m["neck_known"] and m["diagnostics"]["neck"]["method"] == "points"
    assert len(m["fingertips"]) == 5
    from vpcalib.core.hand import HandGeometry

    hand = HandGeometry.from_json(synth["truth"]["player"]["hand"])
    span = np.degrees(np.asarray(hand.rom_rad[..., 1] - hand.rom_rad[..., 0]))
    err = (np.asarray(m["a"]) - np.asarray(synth["photo"]["a"])) * span
    seen = _observed_dofs(synth["vis"])
    rms_seen = float(np.sqrt(np.mean(err[seen] ** 2)))
    print(f"neck from {len(inside)} clicked points: angles RMS {rms_seen:.2f} deg over the DOFs in view")
    assert rms_seen < 3.0, err


def test_real_photo_prefilled_by_the_hand_detector(shared_dir, tmp_path):
    """`vpcalib annotate`'s own sources on a real guitar photo (no markers, no
    annotation): the learned detector fills the 21 points, inside the image and
    near the photo's annotated fingertips."""
    from vpcalib.annotate import Session
    from vpcalib.cli.annotate import prefill_sources
    from vpcalib.photos.neck_csv import read_xy_csv

    real = shared_dir / "data" / "real" / "guitar-photos"
    shutil.copy(real / "image102.jpg", tmp_path / "image102.jpg")
    s = Session(tmp_path, sources=prefill_sources())
    ph = s.photos[0]
    assert ph.source == "detector:mediapipe", ph.source
    # points the detector places outside the photo are left missing (here the wrist, below the
    # photo's edge: the hand goes on out of frame)
    xy = np.array([p if p is not None else (np.nan, np.nan) for p in ph.xy_px], float)
    w, h = ph.size
    seen = np.isfinite(xy).all(axis=1)
    assert xy.shape == (21, 2) and seen.sum() >= 18 and all(seen[[8, 12, 16, 20]])
    assert np.all((xy[seen] >= -0.5) & (xy[seen] <= [w - 0.5, h - 0.5]))
    assert all(ph.vis[i] == 0 for i in np.flatnonzero(~seen))
    tips = read_xy_csv(real / "image102_fingers.csv")
    # index, middle, ring, little tips (landmarks 8, 12, 16, 20) against the marks
    box = np.linalg.norm(xy[seen].max(0) - xy[seen].min(0))
    errs = [np.linalg.norm(xy[lm] - t) for lm, t in zip((8, 12, 16, 20), tips) if np.isfinite(t[0])]
    assert errs and np.median(errs) < 0.25 * box, (errs, box)
    assert Session(tmp_path, sources=prefill_sources(detector=False)).photos[0].source != "detector:mediapipe"


def test_live_fit_scales_the_camera_to_each_photo(synth, tmp_path):
    """The page's fit uses the calibration turned and scaled to each photo (Camera.for_photo, as
    measure): a photo saved at 0.5x gets K halved, no warning, the neck from its markers; a photo
    of another aspect ratio gets the guessed camera and says why."""
    import cv2

    from vpcalib.annotate import LiveFit, Session
    from vpcalib.photos.camera import read_camera

    cam = read_camera(synth["dir"] / "camera.json")
    src = synth["dir"] / "photos" / synth["photo"]["image"]
    img = cv2.imread(str(src))
    h, w = img.shape[:2]
    cv2.imwrite(str(tmp_path / "half.png"), cv2.resize(img, (w // 2, h // 2), interpolation=cv2.INTER_AREA))
    cv2.imwrite(str(tmp_path / "wide.png"), cv2.resize(img, (w, h // 2), interpolation=cv2.INTER_AREA))
    live = LiveFit(Session(tmp_path), cam)
    half = live.neck_view("half.png", (w // 2, h // 2), [])
    assert half["camera_note"] == "" and np.allclose(half["camera"].K, cam.scaled_to(w // 2, h // 2).K)
    assert half["pose"] is not None and half["method"] == "markers"
    wide = live.neck_view("wide.png", (w, h // 2), [])
    assert "does not fit this photo" in wide["camera_note"] and wide["pose"] is None
