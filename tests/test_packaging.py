"""The plain wheel ships the Hydra configs, and the app runs from the installed wheel."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_wheel_ships_configs_and_runs_outside_the_source_tree(tmp_path: Path) -> None:
    wheel_dir = tmp_path / "wheel"
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                           "--no-build-isolation", "-w", str(wheel_dir), str(ROOT)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    (wheel,) = wheel_dir.glob("torchrings-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for cfg in ["config.yaml", "experiment/fig2.yaml", "experiment/fig4.yaml"]:
        assert f"torchrings/conf/{cfg}" in names
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    work = tmp_path / "work"
    work.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site), "OMP_NUM_THREADS": "1"}
    where = subprocess.run([sys.executable, "-c", "import torchrings; print(torchrings.__file__)"],
                           cwd=work, env=env, capture_output=True, text=True, timeout=120)
    assert where.stdout.strip().startswith(str(site)), where.stdout + where.stderr
    run = subprocess.run([sys.executable, "-m", "torchrings.run", "N=12", "t_max=0.02",
                          "log_every=0.01", "checkpoint_every=0.01", "+experiment=fig2",
                          "hydra.sweeper.params.Lambda=10"], cwd=work, env=env,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert list((work / "outputs" / "fig2").glob("*/checkpoints/ckpt_*.pt"))
