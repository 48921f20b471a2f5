"""The lossy-input check of ``raxel decode`` (``rigs.images.lossy_compression``) on captures rendered
here, independently of ``rigs.simulate``: lossless captures with more than 8 bits per pixel are
never called lossy, even where fringes near an 8-pixel period move the block statistic beyond its
limit (the false positive of a simulated 16-bit PNG, at 1.10x); JPEG files always are."""

import cv2
import numpy as np
import pytest

from rigs.images import BLOCK_ARTIFACT_LIMIT, block_artifacts, lossy_compression, more_than_8_bits


def fringe_capture(rng, bits: int, full_well_e: float, period_px: float, phase: float, size=(256, 192)) -> np.ndarray:
    """Horizontal fringes of ``period_px`` camera pixels (an 8-px period steepest across the rows
    8k-1 | 8k at phase 0), vignetting, Poisson shot noise and 3 e- read noise, ``bits``-bit ADC;
    uint8 for 8 bits, else uint16 with the values left-aligned (as cameras and raxel simulate store them)."""
    w, h = size
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    lum = 0.5 + 0.45 * np.cos(2 * np.pi * (y - 5.5) / period_px + phase)
    r2 = ((x - w / 2) ** 2 + (y - h / 2) ** 2) / ((w * w + h * h) / 4)
    e = rng.poisson(lum * 0.8 * full_well_e * (1 - 0.3 * r2)) + 3.0 * rng.standard_normal((h, w))
    dn = np.clip(np.round(e / full_well_e * (2 ** bits - 1)), 0, 2 ** bits - 1)
    return dn.astype(np.uint8) if bits == 8 else dn.astype(np.uint16) << (16 - bits)


def test_lossless_captures_of_more_than_8_bits_are_never_lossy(tmp_path):
    rng = np.random.default_rng(4)
    beyond = 0
    for bits in (10, 12, 16):
        for full_well in (2000, 10000, 60000):
            for period, phase in ((8.0, 0.0), (8.0, 1.0), (7.9, 0.0), (16.0, 0.0), (23.0, 2.0)):
                img = fringe_capture(rng, bits, full_well, period, phase)
                assert more_than_8_bits(img)
                path = tmp_path / "capture.png"
                cv2.imwrite(str(path), img)
                beyond += block_artifacts(img) > BLOCK_ARTIFACT_LIMIT
                assert lossy_compression(path) is None, (bits, full_well, period, phase, block_artifacts(img))
    assert beyond >= 9   # the block statistic alone calls these lossless captures lossy (the old false positive)


@pytest.mark.parametrize("quality", [85, 95])
def test_jpeg_captures_are_always_lossy(tmp_path, quality):
    rng = np.random.default_rng(5)
    for full_well in (2000, 10000, 60000):
        for period in (8.0, 23.0):
            img8 = fringe_capture(rng, 8, full_well, period, 0.0)
            path = tmp_path / "capture.jpg"
            cv2.imwrite(str(path), img8, [cv2.IMWRITE_JPEG_QUALITY, quality])
            assert lossy_compression(path) == "JPEG file"
            decoded = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            # a JPEG decode keeps 8 bits, also when a 16-bit file holds it: the block test still applies
            assert not more_than_8_bits(decoded) and not more_than_8_bits(decoded.astype(np.uint16) * 257)
            assert not more_than_8_bits(decoded.astype(np.uint16) << 8)
