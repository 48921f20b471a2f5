"""When no marker of the target's dictionary is found: does another common dictionary find markers
in the same images? (A target file naming the wrong dictionary is the commonest reason.)

The probe runs OpenCV's marker detector with the largest dictionary of every predefined family
(``DICT_4X4_1000`` ... ``DICT_7X7_1000``: the smaller ``_50`` / ``_100`` / ``_250`` of a family
are its first markers, so one run finds them all; ``DICT_ARUCO_ORIGINAL``, the AprilTag families
and ``DICT_ARUCO_MIP_36h12``) on a few images only, and names the smallest dictionary of the family
that holds every id found (ids below 50 of the 4x4 family: ``DICT_4X4_50``). Used where a command
reports that it found nothing (``validate aruco``, ``calib extrinsic``)::

    findings = probe_dictionaries(images, exclude=target.dictionary)
    no_marker_message(target.dictionary, "any image of cam0", findings, len(images))
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

__all__ = ["DictionaryFinding", "probe_dictionaries", "no_marker_message", "PROBED_FAMILIES"]

#: (family prefix, its largest dictionary, the sizes of its predefined members)
PROBED_FAMILIES = (("DICT_4X4", "DICT_4X4_1000", (50, 100, 250, 1000)),
                   ("DICT_5X5", "DICT_5X5_1000", (50, 100, 250, 1000)),
                   ("DICT_6X6", "DICT_6X6_1000", (50, 100, 250, 1000)),
                   ("DICT_7X7", "DICT_7X7_1000", (50, 100, 250, 1000)),
                   ("DICT_ARUCO_ORIGINAL", "DICT_ARUCO_ORIGINAL", ()),
                   ("DICT_APRILTAG_16h5", "DICT_APRILTAG_16h5", ()),
                   ("DICT_APRILTAG_25h9", "DICT_APRILTAG_25h9", ()),
                   ("DICT_APRILTAG_36h10", "DICT_APRILTAG_36h10", ()),
                   ("DICT_APRILTAG_36h11", "DICT_APRILTAG_36h11", ()),
                   ("DICT_ARUCO_MIP_36h12", "DICT_ARUCO_MIP_36h12", ()))
MAX_PROBE_SIDE = 2600  # larger images are halved for the probe (markers stay > 10 px on a usable target)


@dataclass(frozen=True)
class DictionaryFinding:
    """``name`` (the smallest predefined dictionary holding every id found), ``markers`` found in
    all probed images together, ``images`` in which some were found, ``ids`` (sorted, unique)."""

    name: str
    markers: int
    images: int
    ids: tuple

    def text(self) -> str:
        return f"{self.name} finds {self.markers} marker{'s' * (self.markers != 1)} in {self.images} image" \
               f"{'s' * (self.images != 1)}"


def _grey8(image) -> np.ndarray:
    import cv2

    from .images import to_uint8

    g = to_uint8(image)
    while max(g.shape[:2]) > MAX_PROBE_SIDE:
        g = cv2.resize(g, (g.shape[1] // 2, g.shape[0] // 2), interpolation=cv2.INTER_AREA)
    return g


def _member(family: str, sizes, top: int) -> str:
    for n in sizes:
        if top < n:
            return f"{family}_{n}"
    return family


def probe_dictionaries(images: Sequence[np.ndarray], *, exclude: str = "", max_images: int = 3,
                       min_markers: int = 2) -> list[DictionaryFinding]:
    """The other dictionaries that find markers in ``images`` (the first ``max_images``), most
    markers first; a family needs ``min_markers`` in one image (a lone marker of a small family
    is often a false detection). ``exclude``: the dictionary already searched (not reported)."""
    import cv2

    greys = [_grey8(im) for im in list(images)[:max_images]]
    out = []
    for family, largest, sizes in PROBED_FAMILIES:
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, largest))
        detector = cv2.aruco.ArucoDetector(d)
        ids, n_images, best = [], 0, 0
        for g in greys:
            _, found, _ = detector.detectMarkers(g)
            k = 0 if found is None else len(found)
            if k:
                ids += [int(v) for v in np.ravel(found)]
                n_images += 1
                best = max(best, k)
        if best < min_markers:
            continue
        name = _member(family, sizes, max(ids))
        if name == exclude:
            continue
        out.append(DictionaryFinding(name, len(ids), n_images, tuple(sorted(set(ids)))))
    out = sorted(out, key=lambda f: -f.markers)
    # a family with a few markers beside one with many: false detections inside the other's markers
    return [f for f in out if 4 * f.markers >= out[0].markers]


def no_marker_message(dictionary: str, where: str, findings: Sequence[DictionaryFinding], probed: int,
                      source: str = "the target TOML's") -> str:
    """``no DICT_4X4_50 marker found in any image of cam0; DICT_6X6_250 finds 12 markers in 3 images:
    is the target TOML's dictionary right?`` (``where``: "any image of cam0"; ``probed``: images
    probed; ``source``: whose dictionary, e.g. "the --board spec's")."""
    head = f"no {dictionary} marker found in {where}"
    if findings:
        return f"{head}; {', '.join(f.text() for f in findings[:3])}: is {source} dictionary right?"
    return (f"{head}, nor markers of any other predefined dictionary (4x4 to 7x7, ArUco original, AprilTag) in "
            f"{probed} of them: is the target in view, lit and in focus?")
