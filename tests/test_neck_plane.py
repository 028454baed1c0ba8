"""A neck registered in the image but fitting no pose (``neck_plane`` in measurements.json):
each fingertip's nearest string and fret from the fitted pad's image point mapped onto the
neck's plane (``vpcalib.measure.folder._plane_fingertips``), nothing said of pressing. The real
photos with such necks are in ``tests/test_fit_real.py`` (slow tier)."""
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from vpcalib.core.hand import FINGER_NAMES, TIP_LANDMARKS
from vpcalib.core.neck import NeckGeometry
from vpcalib.measure.folder import _Photo, _plane_fingertips
from vpcalib.measure.press import PAD_BACK_MM
from vpcalib.photos.neck_pose import Registration


def test_fingertips_on_a_neck_plane_get_the_string_and_fret_under_their_pads():
    """A plane seen square on (image px = 2 mm + offset) and a fitted hand whose pads lie on
    known (string, fret) cells: each finger reads its cell, from the pad (3 mm from the tip
    towards the DIP), not from the tip; pressing, string, fret and height are left null; the
    chord label's cells come along."""
    neck = NeckGeometry()
    to_px = np.array([[2.0, 0.0, 100.0], [0.0, 2.0, 200.0], [0.0, 0.0, 1.0]])      # neck mm -> px
    reg = Registration(np.linalg.inv(to_px), None, None, 0.0, 0, {"model": "homography"})
    cells = [(0, 1), (1, 1), (3, 2), (4, 3), (5, 3)]           # (string index, 0 = 6th; fret) a finger
    lm_mm, lm_px = np.zeros((21, 3)), np.zeros((21, 2))
    towards_dip = np.array([0.0, -1.0])                         # the DIP towards the 6th string's side
    for (s, n), tip in zip(cells, TIP_LANDMARKS):
        x = float(neck.press_x(n))
        pad = np.array([x, float(neck.string_y(s, x))])
        tip_xy = pad - PAD_BACK_MM * towards_dip
        dip_xy = tip_xy + 25.0 * towards_dip
        lm_mm[tip, :2], lm_mm[tip - 1, :2] = tip_xy, dip_xy
        lm_px[tip] = (to_px @ [*tip_xy, 1.0])[:2]
        lm_px[tip - 1] = (to_px @ [*dip_xy, 1.0])[:2]
    f = SimpleNamespace(landmarks_mm=lm_mm, landmarks_px=lm_px)
    label = [None, (1, 1), (2, 2), (4, 3), None]               # the chord's cells by finger
    ph = _Photo(Path("p.jpg"), chord="X", analysis=SimpleNamespace(pressed=label), neck_plane=reg)
    tips = _plane_fingertips(f, ph, neck)
    assert [t["finger"] for t in tips] == list(FINGER_NAMES)
    for t, (s, n), exp in zip(tips, cells, label):
        assert (t["nearest_string"], t["nearest_fret"]) == (6 - s, n), t
        assert t["pressing"] is None and t["string"] is None and t["fret"] is None and t["height_mm"] is None
        assert (t["expected_string"], t["expected_fret"]) == ((None, None) if exp is None else (6 - exp[0], exp[1]))
    # where each was read: at its pad, PAD_BACK_MM from the tip
    for t, (s, n) in zip(tips, cells):
        x = float(neck.press_x(n))
        assert np.allclose([t["x_mm"], t["y_mm"]], [x, float(neck.string_y(s, x))], atol=1e-9)
