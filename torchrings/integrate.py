"""The Euler-Maruyama step of MODEL.md ("Dynamics") as a pure function.

``r_i += dt (v0 n_j + mu F_i)``; ``theta_j += sqrt(2 D_R dt) xi_j``. All particles of a
ring share its polarity; no translational noise. The noise ``xi`` is drawn by the
caller (from explicit generators), so these functions are deterministic and can be
compiled with ``torch.compile``.

:func:`fused_step` is the form the :class:`~torchrings.simulation.Simulation` runs, on
the narrow :class:`~torchrings.step_table.StepPairs` table with the fused force kernel
(:mod:`torchrings.kernels`), eagerly or compiled (:func:`compiled_step`: one compiled
function per process, shared by every simulation; options in
:mod:`torchrings.compile_options`).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from . import native
from .compile_options import compiled
from .kernels import (
    StepConstants,
    native_constants,
    ring_constants,
    step_force_planes,
)
from .step_table import StepPairs


def euler_update(xx: torch.Tensor, yy: torch.Tensor, fx: torch.Tensor, fy: torch.Tensor,
                 theta: torch.Tensor, v0: torch.Tensor, reference: torch.Tensor,
                 k: StepConstants, replicas: int) -> tuple[torch.Tensor, torch.Tensor]:
    """MODEL.md ("Dynamics"): ``r_i + dt (v0 n_j + mu F_i)`` ``(R, n, 2)`` from the planes
    ``xx, yy, fx, fy`` ``(R, n)``, with each ring's heading ``n_j = (cos theta_j, sin
    theta_j)`` and speed ``v0`` ``(R,)``; and the largest squared displacement from
    ``reference`` of each of the ``replicas`` (equal contiguous blocks of rings), for
    the rebuild check. :func:`torchrings.native.ring_step` and
    :func:`~torchrings.native.step_fused` mirror it."""
    nx = xx + k.dt * ((torch.cos(theta) * v0)[:, None] + k.mu * fx)
    ny = yy + k.dt * ((torch.sin(theta) * v0)[:, None] + k.mu * fy)
    x_new = torch.stack([nx, ny], dim=-1)
    d = x_new - reference
    return x_new, (d * d).sum(-1).reshape(replicas, -1).amax(1)


def fused_step(x: torch.Tensor, theta: torch.Tensor, xi: torch.Tensor,
               reference: torch.Tensor, pairs: tuple[torch.Tensor, ...],
               lam_rows: torch.Tensor, v0: torch.Tensor, noise: torch.Tensor,
               k: StepConstants, replicas: int = 1
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step on the step table; returns ``(x_new, theta_new, d2)``.

    Args:
        x, theta, xi: positions ``(R, n, 2)``, polarities and normal draws ``(R,)``.
        reference: positions of the last neighbour-list build ``(R, n, 2)``.
        pairs: :meth:`torchrings.step_table.StepPairs.tensors` (compiled form), or the
            :class:`~torchrings.step_table.StepPairs` prepared for the eager blocks.
        lam_rows: ``(R, 3)`` tension row of each ring; ``v0``, ``noise``: ``(R,)`` speed
            and ``sqrt(2 D_R dt)`` of each ring (its replica's).
        k: :func:`torchrings.kernels.step_constants`.

    ``d2`` is the largest squared displacement from ``reference`` of each of the
    ``replicas`` (``(replicas,)``, :func:`euler_update`), for the rebuild check, computed
    here so that it costs no extra pass and no sync. Where
    :func:`torchrings.native.ring_active` (float32 on AVX2 CPUs), the pair sums, the
    forces and the move run in one C call (:func:`torchrings.native.step_fused`: the
    pair sums of 8 particles, then their forces and move), bit for bit this torch code
    compiled.
    """
    if native.ring_active(x):
        sp = pairs.tensors() if isinstance(pairs, StepPairs) else pairs
        op = native.step_fused if torch.compiler.is_compiling() else native.step_fused_eager
        x_new, d2 = op(x, sp[0], list(sp[1::3]), list(sp[2::3]), list(sp[3::3]),
                       native_constants(k), lam_rows, theta, v0, reference, replicas,
                       [*ring_constants(k), k.dt, k.mu])
    else:
        xx, yy, fx, fy = step_force_planes(x, pairs, lam_rows, k)
        x_new, d2 = euler_update(xx, yy, fx, fy, theta, v0, reference, k, replicas)
    return x_new, theta + noise * xi, d2


def compiled_step() -> Callable:
    """``torch.compile(fused_step, dynamic=False)``, created once per process, behind a
    check: where :func:`torchrings.native.ring_active`, the step is one C call and two
    small torch ops, which run eagerly (the compiled graph's guards and wrappers cost
    more than they save: ``benchmarks/RESULTS.md``, issue 19, fifteenth session; the
    same result bit for bit).

    Every :class:`Simulation` shares the compiled function, so a resumed or a second
    simulation of the same shapes (particles, step-table layout, dtype, device) reuses the
    compiled code. The overflow levels' shapes are dynamic
    (:func:`torchrings.step_table.mark_levels_dynamic`), so their growth compiles nothing;
    a new layout (the main part's width ``K0``, the number of levels) compiles once more
    (rare while the skin stays; an adaptive skin changes it a bounded number of times).
    """
    step = compiled("step", fused_step)

    def step_or_native(x: torch.Tensor, *args: object) -> tuple[torch.Tensor, ...]:
        return fused_step(x, *args) if native.ring_active(x) else step(x, *args)

    return step_or_native
