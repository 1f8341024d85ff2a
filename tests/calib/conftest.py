import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))  # helpers.py, synth.py

import synth  # noqa: E402


@pytest.fixture(scope="session")
def rays():
    return synth.pixel_rays()


@pytest.fixture(scope="session")
def shots(rays):
    """Sixteen synthetic photos of the board spread over the field of view (last = F_C)."""
    return [(f"im{k:02d}.png", synth.render(R, t, rays, seed=k)) for k, (R, t) in enumerate(synth.poses())]
