"""The Euler-Maruyama step of MODEL.md ("Dynamics") as a pure function.

``r_i += dt (v0 n_j + mu F_i)``; ``theta_j += sqrt(2 D_R dt) xi_j``. All particles of a
ring share its polarity; no translational noise. The noise ``xi`` is drawn by the
caller (from explicit generators), so these functions are deterministic and can be
compiled with ``torch.compile``.

:func:`euler_maruyama` is the plain form on a padded :class:`PairData` table;
:func:`fused_step` is the form the :class:`~torchrings.simulation.Simulation` runs, on
the narrow :class:`~torchrings.forces.StepPairs` table, eagerly or compiled
(:func:`compiled_step`: one compiled function per process, shared by every simulation).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from .forces import Coefficients, PairData, step_force_planes, total_force


def euler_maruyama(x: torch.Tensor, theta: torch.Tensor, xi: torch.Tensor,
                   types: torch.Tensor, system: torch.Tensor, table: torch.Tensor,
                   other: torch.Tensor, nbr_type1: torch.Tensor, c: Coefficients
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """One step: returns new ``(positions (R, n, 2), theta (R,))``.

    Args:
        x: positions ``(R, n, 2)``.
        theta: polarity angles ``(R,)``.
        xi: standard normal draws ``(R,)`` for the rotational noise.
        types, system: per-ring type in {1, 2} and replica index.
        table, other, nbr_type1: the neighbour table and its flags (:class:`PairData`).
        c: the step's coefficients.
    """
    force = total_force(x, types, system, PairData(table, other, nbr_type1), c)
    v0 = c.v0[system]
    polar = torch.stack([torch.cos(theta), torch.sin(theta)], dim=-1) * v0[:, None]
    x_new = x + c.dt * (polar[:, None, :] + c.mu * force)
    theta_new = theta + c.noise[system] * xi
    return x_new, theta_new


def fused_step(x: torch.Tensor, theta: torch.Tensor, xi: torch.Tensor,
               reference: torch.Tensor, pairs: tuple[torch.Tensor, ...],
               lam_rows: torch.Tensor, v0: torch.Tensor, noise: torch.Tensor, k: tuple
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step on the step table; returns ``(x_new, theta_new, d2)``.

    Args:
        x, theta, xi: positions ``(R, n, 2)``, polarities and normal draws ``(R,)``.
        reference: positions of the last neighbour-list build ``(R, n, 2)``.
        pairs: :meth:`torchrings.forces.StepPairs.tensors` (compiled form), or the
            :class:`~torchrings.forces.StepPairs` prepared for the eager blocks.
        lam_rows: ``(R, 3)`` tension row of each ring; ``v0``, ``noise``: ``(R,)`` speed
            and ``sqrt(2 D_R dt)`` of each ring (its replica's).
        k: :func:`torchrings.forces.step_constants`.

    ``d2`` is the largest squared displacement of ``x_new`` from ``reference`` (0-d), for
    the rebuild check, computed here so that it costs no extra pass and no sync.
    """
    xx, yy, fx, fy = step_force_planes(x, pairs, lam_rows, k)
    nx = xx + k[13] * ((torch.cos(theta) * v0)[:, None] + k[14] * fx)
    ny = yy + k[13] * ((torch.sin(theta) * v0)[:, None] + k[14] * fy)
    x_new = torch.stack([nx, ny], dim=-1)
    theta_new = theta + noise * xi
    d = x_new - reference
    d2 = (d * d).sum(-1).max()
    return x_new, theta_new, d2


_COMPILED: dict[str, Callable] = {}
#: Distinct compiled shapes allowed per process (torch's default of 8 is easily reached
#: by a test session or a sweep creating simulations of many sizes).
RECOMPILE_LIMIT = 64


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


def compiled_step() -> Callable:
    """``torch.compile(fused_step, dynamic=False)``, created once per process.

    Every :class:`Simulation` shares it, so a resumed or a second simulation of the same
    shapes (particles, step-table capacity, dtype, device) reuses the compiled code;
    a new capacity compiles once more (capacities only grow, with headroom).
    """
    fn = _COMPILED.get("step")
    if fn is None:
        raise_recompile_limit()
        fn = torch.compile(fused_step, dynamic=False, options=compile_options())
        _COMPILED["step"] = fn
    return fn
