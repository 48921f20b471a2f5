"""Shared test fixtures and settings."""

from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"

settings.register_profile("raxel", deadline=None, max_examples=60, derandomize=True)
settings.load_profile("raxel")


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture
def quiet(monkeypatch):
    """No progress bars (``RAXEL_PROGRESS=0``) in a command's output that the test reads."""
    monkeypatch.setenv("RAXEL_PROGRESS", "0")


def shared_data(name: str) -> Path:
    """Path of a folder of ../shared/data, or skip the test with the reason."""
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(f"real data folder {path} is absent (see ../shared/data/PROVENANCE.md)")
    return path


def run_cli(argv):
    """(exit code, stdout, stderr) of ``raxel ARGV`` run in this process."""
    import contextlib
    import io

    import cli

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(argv)
    return code, out.getvalue(), err.getvalue()


def ray_error_over_sigma(camera, true_camera, depth_mm: float):
    """The estimated ``camera``'s rays against ``true_camera``'s at ``depth_mm``: (RMS distance of
    the true points from their estimated rays, mm; that over the RMS its reported ray covariance
    predicts, sqrt(2) sigma for a 2D offset). More than 90 % of the pixels must have both."""
    from calib.intrinsic_generic import ray_errors

    uv = true_camera.pixel_grid()
    o, d = true_camera.pixel_to_ray(uv)
    err = ray_errors(camera, true_camera, uv=uv, depths_mm=(depth_mm,))
    T = err.truth_from_estimated
    X = o + d * ((depth_mm - o[:, 2]) / d[:, 2])[:, None]
    predicted = camera.ray_sigma_at(uv, (X - T[:3, 3]) @ T[:3, :3])
    dist = err.distance_mm[:, 0]
    ok = np.isfinite(dist) & np.isfinite(predicted)
    assert ok.mean() > 0.9
    rms = np.sqrt(np.mean(dist[ok] ** 2))
    return rms, rms / np.sqrt(np.mean(2 * predicted[ok] ** 2))   # |2D offset|^2 = 2 sigma^2
