"""The Euler-Maruyama step of MODEL.md ("Dynamics") as a pure function.

``r_i += dt (v0 n_j + mu F_i)``; ``theta_j += sqrt(2 D_R dt) xi_j``. All particles of a
ring share its polarity; no translational noise. The noise ``xi`` is drawn by the
caller (from explicit generators), so this function is deterministic and can be
compiled with ``torch.compile``.
"""

from __future__ import annotations

import torch

from .forces import Coefficients, PairData, total_force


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
