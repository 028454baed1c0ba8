"""ArUco dictionaries by name: the one place OpenCV's ArUco tables are looked up
(the ChArUco board and the neck-marker strips both use them)."""
from __future__ import annotations

from vpcalib.core.errors import InputError

__all__ = ["ARUCO_DICTS", "aruco_dictionary"]

ARUCO_DICTS = ("DICT_4X4_50", "DICT_4X4_100", "DICT_4X4_250", "DICT_4X4_1000",
               "DICT_5X5_50", "DICT_5X5_100", "DICT_5X5_250", "DICT_5X5_1000",
               "DICT_6X6_50", "DICT_6X6_100", "DICT_6X6_250", "DICT_6X6_1000",
               "DICT_7X7_50", "DICT_7X7_100", "DICT_7X7_250", "DICT_7X7_1000",
               "DICT_ARUCO_ORIGINAL")


def aruco_dictionary(name: str):
    """The OpenCV ArUco dictionary called ``name`` (e.g. ``"DICT_4X4_50"``)."""
    import cv2

    if name not in ARUCO_DICTS:
        raise InputError(f"unknown ArUco dictionary {name!r}", field="dictionary",
                         fix=f"use one of {', '.join(ARUCO_DICTS)}")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
