"""How torchrings compiles its kernels: the inductor options, the recompile limit and the
one cache of compiled functions shared by every simulation of the process.

Used by the step (:func:`torchrings.integrate.compiled_step`) and the compiled build of
the step table (:mod:`torchrings.step_table`).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

#: Distinct compiled shapes allowed per process (torch's default of 8 is easily reached
#: by a test session or a sweep creating simulations of many sizes).
RECOMPILE_LIMIT = 64

_COMPILED: dict[str, Callable] = {}


def raise_recompile_limit() -> None:
    """Allow :data:`RECOMPILE_LIMIT` compiled shapes per function (torch's default is 8)."""
    import torch._dynamo

    cfg = torch._dynamo.config
    for name in ("recompile_limit", "cache_size_limit"):
        if hasattr(cfg, name) and getattr(cfg, name) < RECOMPILE_LIMIT:
            setattr(cfg, name, RECOMPILE_LIMIT)


def compile_options() -> dict[str, object]:
    """Inductor options of every torchrings kernel (the step and the table passes).

    - ``assert_indirect_indexing=False``: the tables are built in range, so the
      generated code skips a bounds check per gather.
    - ``realize_reads_threshold``: inductor writes an intermediate that is read more
      than 4 times to memory (default). In the step's pair loop that is ``r2`` (read by
      the core, adhesion and contact tests and by ``rsqrt``): a ``(K0, P)`` buffer
      written and read back, and every coordinate gathered twice. 16 keeps it in a
      register (one pass, two gathers per slot; same arithmetic, same results).
    """
    import torch._inductor.config as inductor_config

    options: dict[str, object] = {"assert_indirect_indexing": False}
    if hasattr(inductor_config, "realize_reads_threshold"):
        options["realize_reads_threshold"] = 16
    return options


def compiled(name: str, fn: Callable) -> Callable:
    """``torch.compile(fn, dynamic=False)`` with :func:`compile_options`, created once
    per ``name`` and process (shared by every simulation, so a resumed or a second
    simulation of the same shapes reuses the compiled code)."""
    if name not in _COMPILED:
        raise_recompile_limit()
        _COMPILED[name] = torch.compile(fn, dynamic=False, options=compile_options())
    return _COMPILED[name]
