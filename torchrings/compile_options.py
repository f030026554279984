"""How torchrings compiles its kernels: the inductor options, the recompile limit and the
one cache of compiled functions shared by every simulation of the process.

Used by the step (:func:`torchrings.integrate.compiled_step`) and the compiled build of
the step table (:mod:`torchrings.step_table`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

import torch

#: Distinct compiled shapes allowed per process (torch's default of 8 is easily reached
#: by a test session or a sweep creating simulations of many sizes).
RECOMPILE_LIMIT = 64

#: Vector width (bits) of the compiled step's C++ code on CPUs that have AVX2 (x86): 256,
#: AVX2, where inductor would pick 512 (AVX-512) when the CPU has it. The step's per-ring
#: loops run over rings of ``n`` (10) particles, which a 16-lane float32 vector covers
#: with a masked tail. Measured on the development host (Xeon, AVX-512, 2 cores; one
#: process, alternating, settled N = 10^4 state, builds left at the default width): the
#: whole run +13% on 1 thread, +10% on 2, the same trajectory bit for bit
#: (``benchmarks/RESULTS.md``, issue 19, fifth session). The table passes keep inductor's
#: choice (they measured slower at 256). ``None`` leaves the step at inductor's choice.
STEP_VECTOR_BITS: int | None = 256

#: A width forced on every kernel (:func:`forced_vector_bits`, for tests), or None.
_FORCED_BITS: int | None = None

_COMPILED: dict[tuple[str, int | None], Callable] = {}


def raise_recompile_limit() -> None:
    """Allow :data:`RECOMPILE_LIMIT` compiled shapes per function (torch's default is 8)."""
    import torch._dynamo

    cfg = torch._dynamo.config
    for name in ("recompile_limit", "cache_size_limit"):
        if hasattr(cfg, name) and getattr(cfg, name) < RECOMPILE_LIMIT:
            setattr(cfg, name, RECOMPILE_LIMIT)


def vector_isas() -> dict[str, int]:
    """The C++ vector ISAs inductor can use on this CPU, by name, with their widths in
    bits (for example ``{"avx512": 512, "avx2": 256}``); empty where it has none."""
    try:
        from torch._inductor import cpu_vec_isa
    except ImportError:  # pragma: no cover - older torch
        return {}
    return {str(isa): int(isa.bit_width()) for isa in cpu_vec_isa.valid_vec_isa_list()}


def vector_bits(name: str) -> int | None:
    """The vector width the kernel ``name`` is compiled for (None: inductor's choice)."""
    if _FORCED_BITS is not None:
        return _FORCED_BITS
    if name == "step" and STEP_VECTOR_BITS is not None and "avx2" in vector_isas():
        return STEP_VECTOR_BITS
    return None


@contextmanager
def forced_vector_bits(bits: int) -> Iterator[None]:
    """Compile every torchrings kernel for ``bits``-wide vectors inside the block (tests:
    the compiled kernels must equal the eager ones on every ISA a CPU may pick)."""
    global _FORCED_BITS
    if bits not in vector_isas().values():
        raise ValueError(f"vector width {bits}: this CPU's ISAs are {vector_isas()}")
    old, _FORCED_BITS = _FORCED_BITS, bits
    try:
        yield
    finally:
        _FORCED_BITS = old


def compile_options(bits: int | None = None) -> dict[str, object]:
    """Inductor options of every torchrings kernel (the step and the table passes).

    - ``assert_indirect_indexing=False``: the tables are built in range, so the
      generated code skips a bounds check per gather.
    - ``realize_reads_threshold``: inductor writes an intermediate that is read more
      than 4 times to memory (default). In the step's pair loop that is ``r2`` (read by
      the core, adhesion and contact tests and by ``rsqrt``): a ``(K0, P)`` buffer
      written and read back, and every coordinate gathered twice. 16 keeps it in a
      register (one pass, two gathers per slot; same arithmetic, same results).
    - ``cpp.simdlen``: ``bits`` (see :func:`vector_bits`), when given.
    """
    import torch._inductor.config as inductor_config

    options: dict[str, object] = {"assert_indirect_indexing": False}
    if hasattr(inductor_config, "realize_reads_threshold"):
        options["realize_reads_threshold"] = 16
    if bits is not None:
        options["cpp.simdlen"] = bits
    return options


def compiled(name: str, fn: Callable) -> Callable:
    """``torch.compile(fn, dynamic=False)`` with :func:`compile_options` for its
    :func:`vector_bits`, created once per ``name``, width and process (shared by every
    simulation, so a resumed or a second simulation of the same shapes reuses the
    compiled code)."""
    bits = vector_bits(name)
    key = (name, bits)
    if key not in _COMPILED:
        raise_recompile_limit()
        _COMPILED[key] = torch.compile(fn, dynamic=False, options=compile_options(bits))
    return _COMPILED[key]
