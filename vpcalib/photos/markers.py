"""Landmark-marker design: one coloured disc on each of the 21 hand landmarks.

This module is the contract between the synthetic renderer (:mod:`vpcalib.photos.synth`)
and the marker detector. It imports nothing heavy (numpy only).

Design
------
Each landmark carries a flat, matte, circular sticker of radius
:data:`MARKER_RADIUS_MM` (4 mm, i.e. 8 mm across), centred on the landmark,
facing the camera. A marker is identified by two colour cues plus the kinematic
chain:

1. **Hue = finger (6 classes).** Six hues 30 OpenCV units (60°) apart, all fully
   saturated (S = 255):

   =========  ============  ==================  =================
   class      OpenCV hue    colour              landmarks
   =========  ============  ==================  =================
   wrist      0             red                 0
   thumb      30            yellow              1, 2, 3, 4
   index      60            green               5, 6, 7, 8
   middle     90            cyan                9, 10, 11, 12
   ring       120           blue                13, 14, 15, 16
   little     150           magenta             17, 18, 19, 20
   =========  ============  ==================  =================

   OpenCV hue is 0..179 (degrees / 2); red wraps around 0/180. A pixel belongs
   to class k when its circular hue distance to ``HUE_CV[k]`` is at most
   :data:`HUE_TOLERANCE_CV` (12) and ``S >= SAT_MIN`` (150) and
   ``V >= VALUE_MIN`` (60). Skin (S ≈ 60-120), the dark neck (V < 60) and the
   grey frets/strings (S < 60) fall outside every class.

2. **Tone = parity of the joint level (2 tones).** Along each finger the joint
   level is 1 (MCP; thumb CMC), 2 (PIP; thumb MCP), 3 (DIP; thumb IP), 4 (tip).
   Odd levels (1, 3) are *deep* (V = 140 of 255), even levels (2, 4) are
   *light* (V = 255). The wrist is light. A blob's tone is *light* when its
   median V is at least :data:`TONE_SPLIT_V` (200), else *deep*. Under uneven
   lighting, a detector may instead split one finger's blobs relative to each
   other (the brighter half is light); the two tones differ by a factor 1.8.

3. **Chain order** separates the two blobs of one finger that share a tone.
   With the wrist marker W and a finger's deep blobs {D₁, D₂} and light blobs
   {L₁, L₂}, the 4 tone-consistent assignments (MCP, PIP, DIP, tip) =
   (Dₐ, L_b, D_ā, L_b̄) are scored by the image polyline length
   |W-MCP| + |MCP-PIP| + |PIP-DIP| + |DIP-tip|; the shortest is taken
   (:func:`order_finger`). If the wrist is not seen, use the centroid of all
   detected blobs as W. With only some of a finger's markers visible, the same
   rule over the blobs present applies (missing levels are skipped).

Colours of every marker in BGR (uint8, OpenCV order) and HSV (OpenCV ranges:
H 0..179, S 0..255, V 0..255) are in :data:`MARKERS`; the renderer draws flat
discs in exactly these BGR colours, then applies lighting gain (0.85-1.1),
noise and blur, so a detector should use the tolerances above, not exact
values. Nearer markers occlude farther ones; occluded landmarks are flagged
invisible in the ground truth.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Sticker radius, mm (8 mm disc centred on the landmark).
MARKER_RADIUS_MM = 4.0

#: Colour classes in order: wrist, then fingers thumb..little.
CLASS_NAMES = ("wrist", "thumb", "index", "middle", "ring", "little")
#: OpenCV hue (0..179) of each class in CLASS_NAMES.
HUE_CV = (0, 30, 60, 90, 120, 150)
#: Max circular hue distance (OpenCV units) from a class hue.
HUE_TOLERANCE_CV = 12
#: Min saturation (0..255) of a marker pixel.
SAT_MIN = 150
#: Min value (0..255) of a marker pixel.
VALUE_MIN = 60
#: Value of the two tones (0..255).
VALUE_LIGHT = 255
VALUE_DEEP = 140
#: Median-V threshold between deep and light blobs.
TONE_SPLIT_V = 200


@dataclass(frozen=True)
class MarkerSpec:
    """The marker on one landmark.

    Attributes
    ----------
    landmark : int
        MediaPipe landmark index 0..20.
    name : str
        Landmark name (``vpcalib.core.hand.LANDMARK_NAMES``).
    colour_class : int
        Index into :data:`CLASS_NAMES` (0 wrist, 1 thumb .. 5 little).
    level : int
        Joint level along the finger: 0 wrist, 1 MCP/CMC, 2 PIP/MCP, 3 DIP/IP, 4 tip.
    tone : str
        ``"light"`` or ``"deep"``.
    hsv : tuple of int
        OpenCV HSV (H 0..179, S 0..255, V 0..255).
    bgr : tuple of int
        OpenCV BGR, 0..255.
    """

    landmark: int
    name: str
    colour_class: int
    level: int
    tone: str
    hsv: tuple
    bgr: tuple


from vpcalib.core.hand import LANDMARK_NAMES as _LANDMARK_NAMES  # noqa: E402  (one list of names)


def hsv_to_bgr(h: int, s: int, v: int) -> tuple:
    """OpenCV HSV (H 0..179, S, V 0..255) to BGR uint8 tuple, without cv2."""
    hh = (h * 2.0) % 360.0 / 60.0
    sf, vf = s / 255.0, v / 255.0
    c = vf * sf
    x = c * (1 - abs(hh % 2 - 1))
    m = vf - c
    r, g, b = [(c, x, 0), (x, c, 0), (0, c, x), (0, x, c), (x, 0, c), (c, 0, x)][int(hh) % 6]
    return tuple(int(round((u + m) * 255)) for u in (b, g, r))


def _build() -> tuple:
    out = []
    for i, name in enumerate(_LANDMARK_NAMES):
        if i == 0:
            cls, level = 0, 0
        else:
            cls, level = 1 + (i - 1) // 4, 1 + (i - 1) % 4
        tone = "light" if level % 2 == 0 else "deep"
        hsv = (HUE_CV[cls], 255, VALUE_LIGHT if tone == "light" else VALUE_DEEP)
        out.append(MarkerSpec(i, name, cls, level, tone, hsv, hsv_to_bgr(*hsv)))
    return tuple(out)


#: The 21 markers, index = landmark index.
MARKERS = _build()


def landmark_of(colour_class: int, level: int) -> int:
    """Landmark index of (colour class, joint level); wrist is (0, 0)."""
    if colour_class == 0:
        return 0
    return 1 + 4 * (colour_class - 1) + (level - 1)


def classify_hsv(hsv: np.ndarray) -> np.ndarray:
    """Per-pixel colour class of an OpenCV HSV image.

    Parameters
    ----------
    hsv : ndarray, shape (H, W, 3), uint8
        OpenCV HSV (``cv2.cvtColor(img, cv2.COLOR_BGR2HSV)``).

    Returns
    -------
    ndarray, shape (H, W), int8
        Class index into :data:`CLASS_NAMES`, or -1 for non-marker pixels.
    """
    h = hsv[..., 0].astype(np.int16)
    s = hsv[..., 1]
    v = hsv[..., 2]
    ok = (s >= SAT_MIN) & (v >= VALUE_MIN)
    out = np.full(h.shape, -1, np.int8)
    for k, hue in enumerate(HUE_CV):
        d = np.abs(h - hue)
        d = np.minimum(d, 180 - d)
        out[ok & (d <= HUE_TOLERANCE_CV)] = k
    return out


def order_finger(wrist_xy, deep_xy, light_xy) -> dict:
    """Assign one finger's blobs to joint levels by the chain rule (design cue 3).

    Parameters
    ----------
    wrist_xy : array_like, shape (2,)
        Image position (x, y) px of the wrist marker (or of the blob centroid).
    deep_xy : array_like, shape (n_deep, 2), n_deep <= 2
        Centres (x, y) px of the finger's deep blobs (levels 1 and 3).
    light_xy : array_like, shape (n_light, 2), n_light <= 2
        Centres (x, y) px of its light blobs (levels 2 and 4).

    Returns
    -------
    dict
        ``{level: (x, y)}`` for the levels assigned (1..4).
    """
    import itertools

    deep = [tuple(map(float, p)) for p in np.reshape(deep_xy, (-1, 2))]
    light = [tuple(map(float, p)) for p in np.reshape(light_xy, (-1, 2))]
    if len(deep) > 2 or len(light) > 2:
        raise ValueError("a finger has at most 2 deep and 2 light markers")
    best, best_len = {}, np.inf
    for dp in itertools.permutations(range(2), len(deep)):
        for lp in itertools.permutations(range(2), len(light)):
            levels = {1 + 2 * slot: deep[k] for k, slot in enumerate(dp)}
            levels.update({2 + 2 * slot: light[k] for k, slot in enumerate(lp)})
            chain = [tuple(map(float, wrist_xy))] + [levels[lv] for lv in sorted(levels)]
            length = sum(np.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(chain, chain[1:]))
            if length < best_len - 1e-9:
                best, best_len = levels, length
    return best
