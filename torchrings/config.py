"""The runner's configuration schema (a Hydra structured config).

Physics keys are MODEL.md's symbols at the top level (``Pe``, ``Lambda``, ``N``, ...);
the rest control the run. Hydra rejects unknown keys and wrong types with its own
message; :func:`model_params` raises ``ValueError`` naming an invalid value.

A job's *identity* (what must match to resume it) is the physics, the seed, the
initial state, the dtype and the replica layout; the run length, the output
intervals, the device and the performance knobs are not part of it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import typing
from dataclasses import dataclass
from typing import Any

from omegaconf import MISSING, DictConfig, OmegaConf

from .params import PER_REPLICA_KEYS, ModelParams

#: Keys that do not define a job (excluded from its directory name and its hash).
NON_IDENTITY_KEYS = (
    "t_max", "log_every", "frame_every", "snapshot_every", "checkpoint_every",
    "keep_checkpoints", "progress_every", "resume", "device", "compile", "threads",
    "check_every", "skin_steps", "out", "cluster", "summary",
)


@dataclass
class JobConfig:
    """The keys of ``python -m torchrings.run`` beyond the physics (README,
    "Configuration reference")."""

    # --- the job
    seed: int = 0
    init: str = "mixed"
    replicas: int = 1
    replica_Pe: list[float] | None = None
    replica_Lambda: list[float] | None = None
    replica_seed: list[int] | None = None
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
    summary: bool = True
    # --- performance
    compile: bool = False
    threads: int = 0
    skin: float = 1.0
    skin_steps: int = 0
    check_every: int = 1
    out: str = "outputs"


#: Identity keys added after jobs had been run: left out of a job's identity while unset,
#: so that the identities (and resumability) of those earlier jobs are unchanged.
LATER_IDENTITY_KEYS = ("replica_seed",)

#: The runner's defaults where they differ from ModelParams': a small, fast default job.
RUN_DEFAULTS = {"N": 300, "Lambda": 10.0}


def _physics_fields() -> list[tuple[str, Any, Any]]:
    hints = typing.get_type_hints(ModelParams)
    out = []
    for f in dataclasses.fields(ModelParams):
        kind = str if f.name == "wall_form" else hints[f.name]  # Literal -> str for OmegaConf
        out.append((f.name, kind, dataclasses.field(default=RUN_DEFAULTS.get(f.name, f.default))))
    return out


#: Every key of the runner: the physics (MODEL.md names and ModelParams' defaults, None =
#: the MODEL.md ratio to eps_P, except ``RUN_DEFAULTS``), then :class:`JobConfig`.
RunConfig = dataclasses.make_dataclass("RunConfig", _physics_fields(), bases=(JobConfig,))
RunConfig.__doc__ = "Every key of ``python -m torchrings.run`` (README, configuration reference)."
PHYSICS_KEYS = tuple(ModelParams.field_names())
RESUME_MODES = ("auto", "never", "must", "restart")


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
    need("skin_steps", cfg["skin_steps"] >= 0, "skin_steps >= 0 (0: a fixed skin)")
    for key in ("replica_Pe", "replica_Lambda", "replica_seed"):
        if cfg.get(key) is not None:
            need(key, len(cfg[key]) == cfg["replicas"], f"a list of length replicas = "
                 f"{cfg['replicas']}")
    if cfg.get("replica_seed") is not None:
        need("replica_seed", cfg["seed"] + min(cfg["replica_seed"]) >= 0,
             "offsets with seed + offset >= 0")
    dev = str(cfg["device"])
    need("device", dev == "cpu" or dev.startswith("cuda") or dev == "mps",
         "cpu, cuda, cuda:K, mps")


def replica_seeds(cfg: dict[str, Any]) -> list[int]:
    """The seed of each replica's initial state and noise: ``seed + replica_seed[b]``
    (``replica_seed`` defaults to ``0, 1, ..., B-1``). An offset repeated starts those
    replicas from the same configuration with the same noise (a Lambda sweep on common
    starts); a sweep over ``seed`` still moves every replica."""
    offsets = cfg.get("replica_seed")
    if offsets is None:
        offsets = range(int(cfg["replicas"]))
    return [int(cfg["seed"]) + int(s) for s in offsets]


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
    """The keys that define a job (everything but ``NON_IDENTITY_KEYS``, and the
    ``LATER_IDENTITY_KEYS`` left unset)."""
    return {k: v for k, v in sorted(cfg.items()) if k not in NON_IDENTITY_KEYS
            and not (k in LATER_IDENTITY_KEYS and v is None)}


def identity_hash(ident: dict[str, Any]) -> str:
    """A short stable hash of a job identity."""
    blob = json.dumps(ident, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def canonical_identity(ident: dict[str, Any]) -> dict[str, Any]:
    """An identity with its physics resolved (``eps_A = None`` and ``eps_A = 350`` at
    ``eps_P = 10`` are the same job), for comparing identities; the hash and the job
    directory keep the keys as given."""
    out = dict(ident)
    try:
        resolved = ModelParams(**{k: ident[k] for k in PHYSICS_KEYS if k in ident}).to_dict()
    except (TypeError, ValueError):
        return out
    out.update({k: resolved[k] for k in PHYSICS_KEYS if k in ident})
    return out


def same_identity(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """True when two identities define the same job (after :func:`canonical_identity`)."""
    return a == b or canonical_identity(a) == canonical_identity(b)


def identity_diff(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """Keys whose values differ between two identities, described."""
    keys = sorted(set(a) | set(b))
    return [f"{k}: {a.get(k, MISSING)!r} -> {b.get(k, MISSING)!r}"
            for k in keys if a.get(k, MISSING) != b.get(k, MISSING)]
