"""``python -m torchrings.bench``: time the full model step and save the figures.

What is timed is :meth:`Simulation.run`: every force term (tension included), the
Euler-Maruyama update, the rotational noise from the per-replica generators and the
Verlet-list rebuilds, which happen at the rate of a running dense system. Each size is
first equilibrated (``--warmup`` steps of the eager float32 step from the ``mixed``
start), so that the transient of the regular polygons, which rebuilds the list more
often, is not timed; every configuration then starts from that equilibrated state.

Every configuration (size x dtype x mode x device) runs in a fresh subprocess, so that
its peak memory (``VmHWM`` on Linux, see :func:`_rss_mib`; on CUDA
``torch.cuda.max_memory_allocated``) is its own and a compiled step is compiled in that
process (the compile time is reported apart and never enters the step time). The timed
part is ``--repeats`` segments of ``--steps`` steps run back to back; the table gives the
best segment (the machine may be shared) and the JSON keeps every segment.

Reported per configuration: particle-steps per second ``B N n steps / s``, ms per step,
the rebuilds per step and the mean time of one rebuild (both in the best segment; the
rebuild time is part of the step time; a segment in which the step table's capacity grew
says so, ``capacity_changed``: it includes a recompilation when the table's layout
changed), peak memory (before any
statistics), the width K0 of the step table's main part and the mean number of neighbours
in the step table, the compile time and the pair loop the step ran (``native``: the C
loop of :mod:`torchrings.native`, float32 on AVX2 CPUs; ``torch``; set
``TORCHRINGS_NATIVE=0`` to time the torch one). The JSON also records the machine, the
thread count, the torch version and the git commit.

Examples::

    python -m torchrings.bench                              # 500, 1000, 10^4 rings
    python -m torchrings.bench --big                        # and 10^5 rings
    python -m torchrings.bench --sizes 500 --replicas 16 --dtypes float32
    python -m torchrings.bench --sizes 8000 --dtypes float32
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

DEFAULT_SIZES = (500, 1000, 10000)
BIG_SIZE = 100000
#: Model parameters of the benchmark: the coarsening runs of the paper (Fig. 4).
BENCH_MODEL = {"Pe": 0.4, "Lambda": 10.0}


# ---------------------------------------------------------------------- environment
def _git_commit() -> str:
    root = Path(__file__).resolve().parent.parent
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True,
                             text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=root, capture_output=True, text=True,
                               timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return (sha + ("+dirty" if dirty else "")) if sha else "unknown"


def _cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict[str, Any]:
    import torch

    info: dict[str, Any] = {
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "host": platform.node(),
        "platform": platform.platform(),
        "cpu": _cpu_name(),
        "cpu_count": os.cpu_count(),
        "threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "git_commit": _git_commit(),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }
    if torch.cuda.is_available():
        info["cuda"] = [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]
        info["cuda_version"] = torch.version.cuda
    return info


def _rss_mib() -> float:
    """Peak resident set size of this process so far (MiB).

    On Linux the high-water mark of this process's own memory (``VmHWM`` of
    ``/proc/self/status``). Not ``ru_maxrss``: Linux carries it across ``fork`` and
    ``exec``, so in a configuration's subprocess it would report the parent's memory
    (which held the equilibration of the largest system) whenever that was larger.
    Elsewhere ``ru_maxrss``.
    """
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 1024.0 if sys.platform != "darwin" else r / 2**20


# ---------------------------------------------------------------------- one configuration
def _sync(device: str) -> None:
    import torch

    if device.startswith("cuda"):
        torch.cuda.synchronize()


def equilibrate(N: int, replicas: int, warmup: int, seed: int, skin: float | None,
                path: Path) -> dict[str, Any]:
    """Run the eager float32 step ``warmup`` steps from ``mixed``; save the state."""
    import torch

    from .params import ModelParams
    from .simulation import DEFAULT_SKIN, Simulation
    from .state import init_state

    params = ModelParams(N=N, **BENCH_MODEL)
    state = init_state(params, mode="mixed", seed=seed, dtype=torch.float32,
                       replicas=replicas)
    sim = Simulation(params, state, seed=seed, skin=DEFAULT_SKIN if skin is None else skin)
    t0 = time.perf_counter()
    sim.run(warmup)
    elapsed = time.perf_counter() - t0
    torch.save(sim.state.state_dict(), path)
    return {"warmup_steps": warmup, "warmup_s": elapsed, "warmup_builds": sim.nlist.n_builds}


def run_config(cfg: dict[str, Any]) -> dict[str, Any]:
    """Time one configuration in this process (see the module docstring)."""
    import torch

    if cfg.get("threads"):
        torch.set_num_threads(int(cfg["threads"]))
    from . import native
    from .params import ModelParams
    from .simulation import DEFAULT_SKIN, Simulation
    from .state import RingState
    from .step_table import INDEX_MASK

    rss_import = _rss_mib()
    device, dtype = cfg["device"], getattr(torch, cfg["dtype"])
    params = ModelParams(N=cfg["N"], **BENCH_MODEL)
    state = RingState.from_state_dict(torch.load(cfg["state"], weights_only=True))
    state = state.to(device, dtype)
    skin = DEFAULT_SKIN if cfg.get("skin") is None else float(cfg["skin"])
    sim = Simulation(params, state, seed=cfg["seed"] + 1, skin=skin,
                     check_every=int(cfg.get("check_every") or 1),
                     compile=cfg["mode"] == "compiled",
                     skin_steps=int(cfg.get("skin_steps") or 0))
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()

    build = {"n": 0, "s": 0.0}
    inner = sim.rebuild_neighbors

    def timed_rebuild(**kw: Any) -> None:
        _sync(device)
        t0 = time.perf_counter()
        with torch.profiler.record_function("rebuild_neighbors"):
            inner(**kw)
        _sync(device)
        build["n"] += 1
        build["s"] += time.perf_counter() - t0

    sim.rebuild_neighbors = timed_rebuild  # type: ignore[method-assign]

    # first steps: compilation (compiled mode) and allocator warm-up, not timed
    t0 = time.perf_counter()
    sim.run(1)
    _sync(device)
    first_step_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    sim.run(int(cfg["settle"]))
    _sync(device)
    settle_s = time.perf_counter() - t0
    per_step = settle_s / max(1, int(cfg["settle"]))

    steps = cfg.get("steps")
    if not steps:  # about `segment_s` seconds a segment, 50..5000 steps
        steps = int(min(5000, max(50, round(float(cfg["segment_s"]) / max(per_step, 1e-6)))))
    P = state.n_particles
    segments = []
    for _ in range(int(cfg["repeats"])):
        build["n"], build["s"] = 0, 0.0
        cap = sim.step_pairs.capacity  # built by the first step
        t0 = time.perf_counter()
        sim.run(steps)
        _sync(device)
        t = time.perf_counter() - t0
        segments.append({"steps": steps, "seconds": t, "builds": build["n"],
                         "build_seconds": build["s"],
                         # a new layout recompiles the compiled step (growing overflow
                         # levels do not: their shapes are dynamic)
                         "capacity_changed": sim.step_pairs.capacity != cap})
    best = min(segments, key=lambda s: s["seconds"])
    peak = _rss_mib()  # before the statistics below (which may search the public list)
    sp = sim.step_pairs
    listed = float(sum(((t & INDEX_MASK) < P).sum()  # the step table's neighbours
                       for t in (sp.main, *(level.table for level in sp.levels)))) / P
    out = dict(cfg)
    out.pop("state", None)
    out.update({
        "B": state.n_systems, "particles": P, "steps": steps,
        "particle_steps_per_s": P * steps / best["seconds"],
        "particle_steps_per_s_median": P * steps / sorted(
            s["seconds"] for s in segments)[len(segments) // 2],
        "ms_per_step": 1e3 * best["seconds"] / steps,
        # rebuild figures of the best segment, like the rate (the others may include a
        # recompilation for a grown capacity: see "segments")
        "rebuilds_per_step": best["builds"] / best["steps"],
        "rebuild_ms": (1e3 * best["build_seconds"] / best["builds"]
                       if best["builds"] else float("nan")),
        "rebuild_fraction": best["build_seconds"] / best["seconds"],
        "capacity_K": int(sp.capacity[0]), "step_capacity": list(sp.capacity),
        "mean_neighbours": listed,
        "skin": sim.nlist.skin, "first_step_s": first_step_s,
        "peak_rss_mib": peak, "rss_after_import_mib": rss_import,
        "segments": segments, "threads": torch.get_num_threads(),
        "pair_loop": native.pair_loop_name(sim.state.positions),
        "finite": bool(torch.isfinite(sim.state.positions).all()),
    })
    if device.startswith("cuda"):
        out["peak_cuda_mib"] = torch.cuda.max_memory_allocated() / 2**20
    if cfg.get("profile"):
        out["profile"] = _profile(sim, int(cfg["profile"]), device)
    return out


def _profile(sim: Any, steps: int, device: str) -> str:
    """torch.profiler table of ``steps`` steps (rebuilds appear as ``rebuild_neighbors``)."""
    from torch.profiler import ProfilerActivity, profile

    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.startswith("cuda")
                                     else [])
    with profile(activities=acts) as prof:
        sim.run(steps)
        _sync(device)
    key = "self_cuda_time_total" if device.startswith("cuda") else "self_cpu_time_total"
    return prof.key_averages().table(sort_by=key, row_limit=25)


# ---------------------------------------------------------------------- driver
def _fmt_row(r: dict[str, Any]) -> str:
    mem = r.get("peak_cuda_mib", r["peak_rss_mib"])
    return (f"{r['device']:>6} {r['N']:>7} {r['B']:>3} {r['dtype']:>8} {r['mode']:>9} "
            f"{r['particle_steps_per_s']:>11.3e} {r['ms_per_step']:>9.3f} "
            f"{r['rebuilds_per_step']:>8.4f} {r['rebuild_ms']:>9.2f} "
            f"{100 * r['rebuild_fraction']:>6.1f}% {r['capacity_K']:>3} "
            f"{r['mean_neighbours']:>5.2f} {mem:>8.0f} {r['first_step_s']:>7.1f} "
            f"{r.get('pair_loop', '-'):>6}")


HEADER = (f"{'device':>6} {'N':>7} {'B':>3} {'dtype':>8} {'mode':>9} {'p-steps/s':>11} "
          f"{'ms/step':>9} {'reb/step':>8} {'reb ms':>9} {'reb %':>7} {'K':>3} "
          f"{'nbrs':>5} {'peakMiB':>8} {'first s':>7} {'pairs':>6}")


def _parse_list(s: str, kind=str) -> list:
    return [kind(v) for v in s.split(",") if v.strip()]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m torchrings.bench",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default=",".join(map(str, DEFAULT_SIZES)),
                    help="ring counts N per replica, comma separated (default 500,1000,10000)")
    ap.add_argument("--big", action="store_true", help=f"also N = {BIG_SIZE}")
    ap.add_argument("--dtypes", default="float32,float64")
    ap.add_argument("--modes", default="eager,compiled")
    ap.add_argument("--device", default=None,
                    help="cpu, cuda or cpu,cuda (default: cpu, and cuda if available)")
    ap.add_argument("--replicas", type=int, default=1, help="B replicas of N rings each")
    ap.add_argument("--steps", type=int, default=0,
                    help="steps per timed segment (default: about --segment-s seconds)")
    ap.add_argument("--segment-s", type=float, default=2.0)
    ap.add_argument("--repeats", type=int, default=3, help="timed segments (best is shown)")
    ap.add_argument("--warmup", type=int, default=1000,
                    help="equilibration steps before timing (shared by all configurations)")
    ap.add_argument("--settle", type=int, default=20,
                    help="untimed steps of each configuration after its first step")
    ap.add_argument("--skin", type=float, default=None, help="Verlet skin (default: engine's)")
    ap.add_argument("--skin-steps", type=int, default=0,
                    help="adaptive skin: target steps per list (default 0: fixed skin); "
                         "give --settle enough steps for it to settle")
    ap.add_argument("--check-every", type=int, default=0,
                    help="rebuild check interval (default 1 on CPU, 8 on CUDA)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (default: torch's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="benchmarks/bench.json", help="JSON output file")
    ap.add_argument("--profile", type=int, default=0, metavar="STEPS",
                    help="also profile STEPS steps of each configuration (torch.profiler) "
                         "and print the table")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.child is not None:  # one configuration, result as one JSON line
        res = run_config(json.loads(args.child))
        print("BENCH-RESULT " + json.dumps(res), flush=True)
        return 0

    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    sizes = _parse_list(args.sizes, int) + ([BIG_SIZE] if args.big else [])
    dtypes, modes = _parse_list(args.dtypes), _parse_list(args.modes)
    for m in modes:
        if m not in ("eager", "compiled"):
            raise SystemExit(f"--modes: {m!r} is not eager or compiled")
    if args.device:
        devices = _parse_list(args.device)
    else:
        devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    info = machine_info()
    print(f"# torchrings bench: {info['cpu']} ({info['cpu_count']} cpus), "
          f"{info['threads']} threads, torch {info['torch']}, commit {info['git_commit']}")
    results: list[dict[str, Any]] = []
    equil: dict[str, Any] = {}
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="torchrings-bench-") as tmp:
        print(HEADER, flush=True)
        for N in sizes:
            path = Path(tmp) / f"eq_{N}.pt"
            eq = equilibrate(N, args.replicas, args.warmup, args.seed, args.skin, path)
            equil[str(N)] = eq
            for device in devices:
                for dtype in dtypes:
                    for mode in modes:
                        cfg = {"N": N, "replicas": args.replicas, "device": device,
                               "dtype": dtype, "mode": mode, "steps": args.steps,
                               "segment_s": args.segment_s, "repeats": args.repeats,
                               "settle": args.settle, "skin": args.skin,
                               "skin_steps": args.skin_steps,
                               "check_every": args.check_every or
                               (8 if device.startswith("cuda") else 1),
                               "threads": args.threads or info["threads"],
                               "seed": args.seed, "state": str(path),
                               "profile": args.profile}
                        res = _run_child(cfg)
                        if res is None:
                            print(f"# N={N} {device} {dtype} {mode}: failed", flush=True)
                            continue
                        res["warmup"] = eq
                        results.append(res)
                        print(_fmt_row(res), flush=True)
                        if res.get("profile"):
                            print(res["profile"], flush=True)
    info["total_s"] = time.perf_counter() - t_start
    doc = {"machine": info, "model": BENCH_MODEL, "argv": sys.argv[1:] if argv is None
           else argv, "results": results}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1))
    print(f"# {len(results)} configurations in {info['total_s']:.0f} s; saved {out}")
    return 0


def _run_child(cfg: dict[str, Any]) -> dict[str, Any] | None:
    cmd = [sys.executable, "-m", "torchrings.bench", "--child", json.dumps(cfg)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    for line in proc.stdout.splitlines():
        if line.startswith("BENCH-RESULT "):
            return json.loads(line[len("BENCH-RESULT "):])
    sys.stderr.write(proc.stdout[-4000:] + proc.stderr[-4000:])
    return None


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["main", "machine_info", "run_config", "equilibrate"]
