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
