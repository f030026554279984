"""The runner's configuration schema (a Hydra structured config).

Physics keys are MODEL.md's symbols at the top level (``Pe``, ``Lambda``, ``N``, ...);
the rest control the run. Hydra rejects unknown keys and wrong types with its own
message; :func:`model_params` raises ``ValueError`` naming an invalid value.

A job's *identity* (what must match to resume it) is the physics, the seed, the
initial state, the dtype and the replica layout; the run length, the output
intervals, the device and the performance knobs are not part of it.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import Any

from omegaconf import MISSING, DictConfig, OmegaConf

from .params import PER_REPLICA_KEYS, ModelParams

#: Keys that do not define a job (excluded from its directory name and its hash).
NON_IDENTITY_KEYS = (
    "t_max", "log_every", "frame_every", "snapshot_every", "checkpoint_every",
    "keep_checkpoints", "progress_every", "resume", "device", "compile", "threads",
    "check_every", "out", "cluster",
)


@dataclass
class RunConfig:
    """Every key of ``python -m torchrings.run`` (see README, "Configuration reference")."""

    # --- physics (MODEL.md names; None = the MODEL.md ratio to eps_P)
    N: int = 300
    n: int = 10
    f: float = 0.3
    Pe: float = 0.4
    Lambda: float = 10.0
    Lambda_bar: float = 1.0
    eps_P: float = 10.0
    eps_A: float | None = None
    eps_c: float | None = None
    eps_adh: float | None = None
    F_w: float | None = None
    l0: float = 1.0
    sigma: float = 1.0
    l_adh: float = 1.5
    l_Lambda: float = 1.5
    phi: float = 0.895
    p0: float = 4.0
    dt: float = 0.01
    D_R: float = 1.0
    mu: float = 1.0
    Lambda_1M_ratio: float = 12.0
    Lambda_2M_ratio: float = 0.0
    wall_form: str = "sigma"
    # --- the job
    seed: int = 0
    init: str = "mixed"
    replicas: int = 1
    replica_Pe: list[float] | None = None
    replica_Lambda: list[float] | None = None
    dtype: str = "float32"
    device: str = "cpu"
    t_max: float = 50.0
    # --- outputs (intervals in tau_R; progress in wall-clock seconds)
    log_every: float = 1.0
    frame_every: float = 5.0
    snapshot_every: float = 25.0
    checkpoint_every: float = 10.0
    keep_checkpoints: int = 3
    progress_every: float = 10.0
    resume: str = "auto"
    # --- performance
    compile: bool = False
    threads: int = 0
    skin: float = 1.0
    check_every: int = 1
    out: str = "outputs"


PHYSICS_KEYS = tuple(ModelParams.field_names())
RESUME_MODES = ("auto", "never", "must")


def to_dict(cfg: DictConfig | dict) -> dict[str, Any]:
    """Resolved plain dict of a run config (the ``hydra`` node dropped)."""
    if isinstance(cfg, DictConfig):
        d = OmegaConf.to_container(cfg, resolve=True)
    else:
        d = dict(cfg)
    d.pop("hydra", None)
    return d


def validate(cfg: dict[str, Any]) -> None:
    """Check the non-physics keys; raise ``ValueError`` naming the key."""
    def need(key: str, ok: bool, allowed: str) -> None:
        if not ok:
            raise ValueError(f"{key} = {cfg[key]!r} is invalid: allowed {allowed}")

    need("init", cfg["init"] in ("mixed", "segregated"), "mixed, segregated")
    need("resume", cfg["resume"] in RESUME_MODES, ", ".join(RESUME_MODES))
    need("dtype", cfg["dtype"] in ("float32", "float64"), "float32, float64")
    need("replicas", cfg["replicas"] >= 1, "replicas >= 1")
    need("t_max", cfg["t_max"] >= 0, "t_max >= 0")
    for key in ("log_every", "frame_every", "snapshot_every", "checkpoint_every",
                "progress_every"):
        need(key, cfg[key] > 0, f"{key} > 0")
    need("keep_checkpoints", cfg["keep_checkpoints"] >= 1, "keep_checkpoints >= 1")
    need("threads", cfg["threads"] >= 0, "threads >= 0 (0 = automatic)")
    need("skin", cfg["skin"] > 0, "skin > 0")
    need("check_every", cfg["check_every"] >= 1, "check_every >= 1")
    for key in ("replica_Pe", "replica_Lambda"):
        if cfg.get(key) is not None:
            need(key, len(cfg[key]) == cfg["replicas"], f"a list of length replicas = "
                 f"{cfg['replicas']}")
    dev = str(cfg["device"])
    need("device", dev == "cpu" or dev.startswith("cuda") or dev == "mps",
         "cpu, cuda, cuda:K, mps")


def model_params(cfg: dict[str, Any]) -> list[ModelParams]:
    """One validated :class:`ModelParams` per replica (``replica_Pe``/``replica_Lambda``
    override Pe/Lambda per replica)."""
    base = ModelParams(**{k: cfg[k] for k in PHYSICS_KEYS})
    out = []
    for b in range(cfg["replicas"]):
        changes = {}
        if cfg.get("replica_Pe") is not None:
            changes["Pe"] = float(cfg["replica_Pe"][b])
        if cfg.get("replica_Lambda") is not None:
            changes["Lambda"] = float(cfg["replica_Lambda"][b])
        assert set(changes) <= set(PER_REPLICA_KEYS)
        out.append(base.replace(**changes) if changes else base)
    return out


def identity(cfg: dict[str, Any]) -> dict[str, Any]:
    """The keys that define a job (everything but ``NON_IDENTITY_KEYS``)."""
    return {k: v for k, v in sorted(cfg.items()) if k not in NON_IDENTITY_KEYS}


def identity_hash(ident: dict[str, Any]) -> str:
    """A short stable hash of a job identity."""
    blob = json.dumps(ident, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def identity_diff(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """Keys whose values differ between two identities, described."""
    keys = sorted(set(a) | set(b))
    return [f"{k}: {a.get(k, MISSING)!r} -> {b.get(k, MISSING)!r}"
            for k in keys if a.get(k, MISSING) != b.get(k, MISSING)]
