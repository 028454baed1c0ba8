"""OpenCV cylinder renderer, video writing, matplotlib previews, the animate CLI."""
import json

import cv2
import numpy as np
import pytest

from vpcalib.motion.animate import animate_progression, parse_progression
from vpcalib.photos.render_cv import Renderer, Style, hand_mesh, look_at, renderer_for, write_video

#: Same chords as test_motion, so one pytest run compiles the solver once.
CHORDS = ["C", "G", "Am", "F", "D", "Em"]
#: A flat, unshaded style: the hand is exactly this colour, so it is a mask.
MASK_BGR = (0, 255, 0)
FLAT = Style(skin_bgr=MASK_BGR, ambient=1.0)


@pytest.fixture(scope="module")
def table():
    from vpcalib.core.chords import load_library, select
    from vpcalib.core.params import paper
    from vpcalib.core.table import build_table

    return build_table(select(load_library("builtin"), CHORDS), paper())


@pytest.fixture(scope="module")
def table_file(table, tmp_path_factory):
    from vpcalib.core.io import write_json

    return str(write_json(tmp_path_factory.mktemp("tab") / "table.json", table, "pose_table"))


@pytest.fixture(scope="module")
def frames(table):
    prog = parse_progression("C:0.5 G:0.5")
    fr, poses, _ = animate_progression(table, prog, 10)
    return fr, prog, poses


def _lm(table, chord):
    return np.asarray(next(e for e in table["positions"] if e["id"] == chord)["landmarks_mm"])


def _mask(img):
    return np.all(img == np.array(MASK_BGR, np.uint8), axis=2)


def test_mesh_polygon_counts(table):
    lm = _lm(table, "C")
    assert hand_mesh(lm).n_polygons == 23 * 16 + 4
    assert 700 <= hand_mesh(lm, Style(n_rings=2)).n_polygons <= 900      # the paper's ~800
    # A batch of poses gives the same mesh per pose.
    two = hand_mesh(np.stack([lm, lm + 1.0]))
    np.testing.assert_allclose(two.verts[1] - two.verts[0], 1.0, atol=1e-9)


def test_hand_is_drawn_where_its_landmarks_project(table):
    lm = _lm(table, "C")
    r = renderer_for(lm)
    flat = Renderer(camera=r.camera, neck=r.neck, style=FLAT, n_frets_shown=r.n_frets_shown)
    mask = _mask(flat.render(lm))
    uv, _ = r.camera.project(lm)
    front = lm[:, 2] > FLAT.board_z_mm            # not hidden by the board
    assert front.sum() >= 8
    for (u, v), f in zip(uv, front):
        if f:
            assert mask[int(round(v)) - 1:int(round(v)) + 2, int(round(u)) - 1:int(round(u)) + 2].any(), (u, v)
    # The hand covers a sizeable, compact region: inside the landmarks' box
    # grown by the largest projected radius, and nowhere else.
    pad = 16 * r.camera.K[0, 0] / np.min(r.camera.to_camera(lm)[:, 2]) + 2
    ys, xs = np.nonzero(mask)
    assert mask.mean() > 0.03
    assert xs.min() >= uv[:, 0].min() - pad and xs.max() <= uv[:, 0].max() + pad
    assert ys.min() >= uv[:, 1].min() - pad and ys.max() <= uv[:, 1].max() + pad
    # The hand moved elsewhere leaves those pixels: the image follows the pose.
    moved = _mask(flat.render(lm + np.array([150.0, 0.0, 0.0])))
    assert (mask & ~moved).sum() > 0.5 * mask.sum()


def test_shaded_frame_is_not_blank(table):
    lm = _lm(table, "G")
    img = renderer_for(lm).render(lm)
    assert img.shape == (480, 640, 3) and img.dtype == np.uint8
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 50   # shading gives many tones
    assert img.std() > 20


def test_board_hides_what_is_behind_it(table):
    lm = _lm(table, "C")
    cam = look_at((60.0, 0.0, 600.0), (60.0, 0.0, 0.0))          # straight onto the board
    r = Renderer(camera=cam, style=FLAT, n_frets_shown=6)
    board = r._board_mask.astype(bool)
    # The same pose moved onto the board's centre line, in front of and behind it.
    centred = lm - lm.mean(0) + np.array([60.0, 0.0, 0.0])
    in_front = _mask(r.render(centred + np.array([0, 0, 60.0])))
    behind = _mask(r.render(centred - np.array([0, 0, 60.0])))
    assert (in_front & board).sum() > 1000                       # drawn over the board
    assert (behind & board).sum() == 0                           # hidden by it
    assert (behind & ~board).sum() > 100                         # but visible beside it


def test_fingertips_touch_their_strings(table):
    from vpcalib.core.neck import NeckGeometry

    neck = NeckGeometry()
    for chord in ("C", "G"):
        e = next(p for p in table["positions"] if p["id"] == chord)
        lm = np.asarray(e["landmarks_mm"])
        r = renderer_for(lm)
        flat = Renderer(camera=r.camera, style=FLAT, n_frets_shown=r.n_frets_shown)
        mask = _mask(flat.render(lm))
        for p in e["pressed"]:
            target = neck.target(6 - p["string"], p["fret"])       # on the string, just behind the fret
            (u, v), _ = r.camera.project(target)
            assert mask[int(round(v)), int(round(u))], (chord, p)


def test_video_opens_with_the_right_frame_count(frames, tmp_path):
    fr, prog, poses = frames
    r = renderer_for(np.asarray(fr.landmarks_mm), width_px=320, height_px=240)
    out = tmp_path / "v.mp4"
    n = write_video(out, r.render_all(fr.landmarks_mm), 10, png_dir=tmp_path / "png")
    cap = cv2.VideoCapture(str(out))
    assert cap.isOpened()
    count = 0
    while cap.read()[0]:
        count += 1
    assert n == count == round(prog.duration_s * 10) == 10
    assert len(list((tmp_path / "png").glob("frame_*.png"))) == 10
    assert not list(tmp_path.glob(".*"))                         # no temporary file left


def test_cli_animate_writes_video_and_frames(table_file, tmp_path):
    from vpcalib.cli.main import main
    from vpcalib.core.io import read_json

    out, fj = tmp_path / "video.mp4", tmp_path / "frames.json"
    rc = main(["animate", "--table", table_file, "--progression", "C:0.6 G:0.4 Am:0.5", "--fps", "20",
               "--out", str(out), "--frames-out", str(fj), "--size", "320x240"])
    assert rc == 0
    doc = read_json(fj, "frames")
    assert doc["n_frames"] == 30 and [f["chord"] for f in doc["frames"]][:2] == ["C", "C"]
    cap = cv2.VideoCapture(str(out))
    assert cap.isOpened() and int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 30
    assert (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))) == (320, 240)


def test_cli_missing_chord_is_one_line(table_file, tmp_path, capsys):
    from vpcalib.cli.main import main

    rc = main(["animate", "--table", table_file, "--progression", "C:1 Bb13:1", "--out", str(tmp_path / "v.mp4")])
    err = capsys.readouterr().err
    assert rc == 2 and "'Bb13'" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "v.mp4").exists()


def test_cli_json_progression(table_file, tmp_path):
    from vpcalib.cli.main import main

    p = tmp_path / "prog.json"
    p.write_text(json.dumps({"format": "vpcalib.progression", "version": 1,
                             "chords": [{"chord": "F", "duration_s": 0.3}, {"chord": "C", "duration_s": 0.2}]}))
    rc = main(["animate", "--table", table_file, "--progression", str(p), "--fps", "10", "--no-video",
               "--frames-out", str(tmp_path / "f.json")])
    assert rc == 0 and json.loads((tmp_path / "f.json").read_text())["n_frames"] == 5


# ----------------------------------------------------------------------------- matplotlib

def test_matplotlib_still_and_angle_plot(table, frames, tmp_path):
    import matplotlib.pyplot as plt

    from vpcalib.motion.plots import angles_vs_time, chord_still_3d

    fig = chord_still_3d(table, "C")
    ax = fig.fig.axes[0]
    assert "mm" in ax.get_xlabel() and "mm" in ax.get_zlabel() and "C" in fig.title and fig.caption
    assert fig.save(tmp_path / "still.png").stat().st_size > 10_000
    fr, prog, poses = frames
    fig2 = angles_vs_time(fr, prog, poses.hand)
    axes = fig2.fig.axes
    assert axes[-1].get_xlabel() == "time (s)" and "deg" in axes[0].get_ylabel()
    assert len(axes[0].patches) == len(prog.items) - 1          # one shaded band per change
    assert fig2.save(tmp_path / "angles.png").exists()
    plt.close("all")


def test_energy_along_change_plot(table, tmp_path):
    import matplotlib.pyplot as plt

    from vpcalib.motion.plots import energy_along_change

    f = energy_along_change(table, "Am", "F")
    ax = f.fig.axes[0]
    ys = [ln.get_ydata() for ln in ax.get_lines()]
    assert len(ys) == 3 and min(ys[0]) < min(ys[2])     # the dip, visible in the figure's data
    assert "E_f" in ax.get_ylabel() and "Am -> F" in f.title and "straight" in f.caption
    f.save(tmp_path / "e.png")
    plt.close("all")


def test_matplotlib_animation_gif(frames, tmp_path):
    from PIL import Image

    from vpcalib.motion.plots import save_animation

    fr, prog, _ = frames
    out = save_animation(fr, prog, tmp_path / "a.gif", stride=2)
    with Image.open(out) as im:
        assert im.n_frames == 5
