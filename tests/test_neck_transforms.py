"""Line detection on transformed copies of real photos (the cases of the metamorphic
benchmark ``scripts/neck_transforms.py``): each copy below used to register WRONG (a
marked fret more than a quarter spacing off, or the strings at the nut more than half a
string spacing off); it must now be refused or register right. The photos as they are
must still register right, so the checks that refuse the copies do not refuse blindly."""
import sys
from pathlib import Path

import numpy as np
import pytest

from vpcalib.core.errors import InputError
from vpcalib.core.neck import NeckGeometry
from vpcalib.photos.neck_detect import HAND_SIDE, register_lines
from vpcalib.photos.neck_score import reference_marks, score_registration

# the benchmark's transforms, one definition (scripts/ is not a package)
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
from photo_transforms import TRANSFORMS, transform_xy  # noqa: E402


def _outcome(real, image: str, how: str):
    """(registration or None, reason, score or None) of ``image`` transformed by ``how``."""
    import cv2

    d, doc = real
    neck = NeckGeometry()
    ph = next(p for p in doc["photos"] if p["image"] == image)
    img = cv2.imread(str(d / image))
    timg = TRANSFORMS[how].image(img)
    marks = reference_marks(ph["points"], neck, ph["image_size"])
    P = transform_xy(TRANSFORMS[how], np.array([p["xy_px"] for p in marks], float), (img.shape[1], img.shape[0]))
    marks = [dict(p, xy_px=[float(x), float(y)]) for p, (x, y) in zip(marks, P)]
    try:
        reg = register_lines(timg, neck)
    except InputError as e:
        # measure retries a refusal for the treble side with the detected hand's knuckles (the
        # benchmark does too): such a copy would not be covered here
        assert e.reason != HAND_SIDE, f"{image} {how}: refused for the treble side alone ({e.message})"
        return None, e.message, None
    return reg, "", score_registration(reg, marks, neck)


@pytest.mark.parametrize("image,how,was", [
    ("image3.jpg", "rot180", "strings a string off: the fit left the 6th string out (a seventh string seen)"),
    ("image135.jpg", "rot180", "strings off: a band 0.69 of the board wide"),
    ("image3.jpg", "dark0.5", "strings two off: a band 0.82 of the board wide"),
    ("image138.jpg", "down0.5", "strings two off and frets backwards: strings 5.5 px apart"),
    ("image21.jpg", "rot90cw", "frets 1-4 spacings off: every other fret number skipped"),
    ("image162.jpg", "rot90cw", "frets backwards: the real nut numbered as fret 3"),
    # the strings' convergence contradicts these numberings (neck_numbering.PERSPECTIVE_REFUSE)
    ("image96.jpg", "dark0.5", "frets 1-6 spacings off: a wire taken for the nut"),
    ("image150.jpg", "gamma1.6", "frets 2-7 spacings off: a wire taken for the nut"),
    ("image111.jpg", "gamma1.6", "frets 2-13 spacings off"),
])
def test_a_copy_that_read_wrong_is_refused_or_right(guitar_photos, image, how, was):
    reg, why, sc = _outcome(guitar_photos, image, how)
    if reg is None:
        assert why and "\n" not in why
        return
    assert not sc["wrong"], (f"{image} {how} registered wrong again (was: {was}): fret errors "
                             f"{np.round(sc['fret_err'], 2)} spacings, strings {sc['string_med']:.2f} off")


@pytest.mark.parametrize("image", ["image3.jpg", "image21.jpg",
                                   "image12.jpg"])    # a steep perspective the strings confirm
def test_the_photos_as_they_are_still_register_right(guitar_photos, image):
    reg, why, sc = _outcome(guitar_photos, image, "identity")
    assert reg is not None, why
    assert not sc["wrong"] and sc["frets_ok"] == sc["n_frets"] > 0


@pytest.mark.parametrize("image", ["image21.jpg", "image15.jpg"])
def test_a_photo_turned_a_quarter_registers_as_it_does_upright(guitar_photos, image):
    """A photo turned 90 degrees (the strings up and down) is turned back before line detection,
    pixel for pixel: the same registration as the photo as it is, mapped through the turn. Both
    were refused turned before (``neck_detect.TURNS`` off: image21 "only 7 of wires 0..11 found",
    image15 "the strings fit about as well one string over")."""
    import cv2

    d, _ = guitar_photos
    neck = NeckGeometry()
    img = cv2.imread(str(d / image))
    upright = register_lines(img, neck)
    assert upright.extra["turn_deg"] == 0
    turned = np.ascontiguousarray(np.rot90(img, -1))       # clockwise on screen
    reg = register_lines(turned, neck)
    assert reg.extra["turn_deg"] == 90
    # np.rot90(img, -1): the original pixel (x, y) lands at (h - 1 - y, x)
    h = img.shape[0]
    to_turned = np.array([[0.0, -1.0, h - 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    H = reg.H_img_to_neck @ to_turned
    np.testing.assert_allclose(H / H[2, 2], upright.H_img_to_neck, rtol=1e-9, atol=1e-12)
    P = np.array([p["xy_px"] for p in reg.extra["points"]])
    back = np.stack([P[:, 1], h - 1.0 - P[:, 0]], 1)
    np.testing.assert_allclose(back, [p["xy_px"] for p in upright.extra["points"]], atol=1e-9)


@pytest.mark.parametrize("image,how", [("image15.jpg", "rot180"), ("image30.jpg", "identity")])
def test_a_photo_refused_as_it_lies_registers_right_half_a_turn_round(guitar_photos, image, how):
    """Where a photo does not register as it lies, it is tried turned half a turn: image15 upside
    down and image30 as it is (both refused with ``neck_detect.TURNS`` off: "the strings fit about
    as well one string over") register right against their marks."""
    reg, why, sc = _outcome(guitar_photos, image, how)
    assert reg is not None, why
    assert reg.extra["turn_deg"] == 180
    assert not sc["wrong"] and sc["frets_ok"] == sc["n_frets"] > 0
