"""What CI requires of the environment: a run that cannot pass hollow.

``.ci/run`` sets ``TORCHVOL_REQUIRE_EXTENSION=1`` and ``TORCHVOL_REQUIRE_MITSUBA=1``:
setup.py turns a failed C++ build into a warning (the package works without it),
and the tests that need the extension or Mitsuba skip where they are missing, so
without these checks a broken build would pass CI with ~40 tests skipped.
"""
import pytest

import torchvol as tv
from conftest import REQUIRE_EXTENSION, REQUIRE_MITSUBA


@pytest.mark.skipif(not REQUIRE_EXTENSION, reason="TORCHVOL_REQUIRE_EXTENSION is not set")
def test_the_required_extension_is_loaded():
    assert tv.has_extension(), f"torchvol._C did not load: {tv.ops._ext._ERROR}"


@pytest.mark.skipif(not REQUIRE_MITSUBA, reason="TORCHVOL_REQUIRE_MITSUBA is not set")
def test_the_required_mitsuba_is_importable():
    import mitsuba_reference

    assert mitsuba_reference.available(), mitsuba_reference.import_error()
