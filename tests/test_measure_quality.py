"""vpcalib.measure.quality.poor_fit: the warning for a fit kept but poor."""
from vpcalib.measure.quality import MAX_RMS_FRAC, POOR_RMS_FRAC, poor_fit


def test_poor_fit_warns_between_the_real_hands_worst_fit_and_the_refusal():
    assert POOR_RMS_FRAC < MAX_RMS_FRAC
    assert poor_fit(0.06 * 300, 300.0) == ""             # as good as the annotated real hands
    msg = poor_fit(0.08 * 300, 300.0)
    assert msg.startswith("poor fit: reprojection RMS 24.0 px is 8.0 % of the hand's size") and "\n" not in msg
    assert poor_fit(5.0, None) == "" and poor_fit(float("nan"), 300.0) == ""
