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


def test_bench_times_a_batch_with_its_rebuilds(tmp_path):
    """The benchmark of a small batch (3 replicas, eager) runs and counts the rebuilds
    it times (per-replica rebuilds go through the same timed call)."""
    import json

    out = tmp_path / "bench.json"
    subprocess.run([sys.executable, "-m", "torchrings.bench", "--sizes", "40",
                    "--replicas", "3", "--dtypes", "float32", "--modes", "eager",
                    "--warmup", "50", "--settle", "5", "--steps", "150", "--repeats", "1",
                    "--skin", "0.3", "--threads", "1", "--out", str(out)],
                   check=True, capture_output=True, text=True, cwd=tmp_path)
    (res,) = json.loads(out.read_text())["results"]
    assert res["replicas"] == 3 and res["particle_steps_per_s"] > 0
    assert res["rebuilds_per_step"] > 0.02 and res["rebuild_ms"] > 0
