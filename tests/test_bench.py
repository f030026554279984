"""The benchmark's own measurements (not timings)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from torchrings.bench import _rss_mib


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="VmHWM is Linux's")
def test_child_peak_memory_is_its_own_not_the_parents():
    """A configuration's subprocess reports its own peak memory: Linux carries
    ``ru_maxrss`` across fork and exec, so a parent holding 600 MiB (as after the
    equilibration of a big system) would show up in every child's figure."""
    held = bytearray(600 * 2**20)
    held[:: 4096] = b"\x01" * (len(held) // 4096)  # touch every page: resident
    parent = _rss_mib()
    code = "from torchrings.bench import _rss_mib; print(_rss_mib())"
    child = float(subprocess.run([sys.executable, "-c", code], capture_output=True,
                                 text=True, check=True).stdout)
    assert parent > 600
    assert child < parent - 400, (child, parent)
    del held
