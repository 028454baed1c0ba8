"""vpcalib.measure.quality.poor_fit, uncertain_hand: the warnings for a fit kept but poor, or of an
uncertain detector hand."""
from vpcalib.measure.quality import MAX_RMS_FRAC, POOR_RMS_FRAC, poor_fit


def test_poor_fit_warns_between_the_real_hands_worst_fit_and_the_refusal():
    assert POOR_RMS_FRAC < MAX_RMS_FRAC
    assert poor_fit(0.06 * 300, 300.0) == ""             # as good as the annotated real hands
    msg = poor_fit(0.08 * 300, 300.0)
    assert msg.startswith("poor fit: reprojection RMS 24.0 px is 8.0 % of the hand's size") and "\n" not in msg
    assert poor_fit(5.0, None) == "" and poor_fit(float("nan"), 300.0) == ""


def test_uncertain_hand_flags_a_detector_hand_its_own_passes_do_not_confirm():
    from vpcalib.measure.quality import UNCERTAIN_HAND, uncertain_hand

    # two passes (or more) re-found the hand: no word
    assert uncertain_hand(2, 2, False, tta_asked=True) == ""
    assert uncertain_hand(3, 3, False, tta_asked=True) == ""
    # one of three passes, none (the first pass alone), the search along the neck,
    # a right hand on a neck implying the left: each is enough
    one = uncertain_hand(1, 3, False, tta_asked=True)
    assert one.startswith(UNCERTAIN_HAND) and "only 1 of its 3" in one and "\n" not in one
    assert "no test-time-augmented" in uncertain_hand(0, 0, False, tta_asked=True)
    assert "no test-time-augmented" in uncertain_hand(0, 3, False, tta_asked=True)
    search = uncertain_hand(2, 3, True, tta_asked=True)
    assert "landmark model alone" in search and "test-time" not in search
    assert "right hand" in uncertain_hand(2, 2, False, tta_asked=True, right_on_neck=True)
    # TTA turned off (--tta 0): the missing confirmation is the user's choice, not the detector's doubt
    assert uncertain_hand(0, 0, False, tta_asked=False) == ""
