"""The step's fused kernels: the total force of MODEL.md on the step table, hand-written.

The readable reference is the registry of :mod:`torchrings.forces` (one record per
term); these kernels compute the same sum in one pass over the narrow step table
(:class:`~torchrings.step_table.StepPairs`), for speed, and are tested equal to
:func:`torchrings.forces.forces` (``tests/test_performance.py``). A new term is added to
both (``docs/adding_a_term.md``).

- :func:`pair_block`: the pair loop of the compiled step (all particles at once);
- :func:`table_sums`: one table's pair loop by :func:`pair_block`, and
  :func:`step_table_sums` the whole table's, levels added back; where
  :func:`torchrings.native.active` (float32 on AVX2 CPUs, eager and compiled),
  :func:`step_force_planes` calls :func:`torchrings.native.step_pair_sums` instead: the
  same sums in C with hardware gathers, equal bit for bit to these compiled;
- :func:`_eager_pairs`: the torch loop for the eager step (blocks of particles, in place),
  where the native one is not active;
- :func:`ring_forces`: from the pair sums, the total force with the tension, wall,
  bonds and area (:func:`ring_planes` the ring neighbours, :func:`ring_sum` each ring's
  sum in a fixed order); where :func:`torchrings.native.ring_active`, the step
  (:func:`torchrings.integrate.fused_step`) runs it in C with the pair sums and the move
  (:func:`torchrings.native.step_fused`), equal bit for bit to it compiled;
- :func:`step_force_planes`: pair sums and :func:`ring_forces` on the
  :func:`padded_planes` of the positions (the torch form of the step's forces, and the
  public :func:`step_force`).
- :func:`table_pair_energies`: the core and adhesion energies on the step table (the
  records' energies, :meth:`torchrings.simulation.Simulation.energy_terms`).

Their numerical constants are :class:`StepConstants` (:func:`step_constants`), a named
tuple of Python floats: ``torch.compile`` specializes on them as it did on a plain tuple.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch

from . import native
from .forces import SENTINEL_COORD, Coefficients
from .neighbors import take
from .step_table import StepPairs, unpack_slots

#: Columns (particles) per block of the eager step: its temporaries stay in cache.
EAGER_BLOCK = 1 << 13


#: Each constant of the step with its value from the :class:`Coefficients`: one line per
#: constant (the kernels read them by name, ``k.inv_sigma``).
STEP_CONSTANTS: dict[str, Callable[[Coefficients], float]] = {
    "eps_P_l0": lambda c: c.eps_P / c.l0,  # perimeter
    "inv_l0": lambda c: 1.0 / c.l0,
    "eps_A_A0": lambda c: c.eps_A / c.A0,  # area
    "inv_A0": lambda c: 1.0 / c.A0,
    "eps_c": lambda c: c.eps_c,  # core
    "eps_adh": lambda c: c.eps_adh,  # adhesion
    "inv_sigma": lambda c: 1.0 / c.sigma,
    "sigma2": lambda c: c.sigma * c.sigma,  # core range^2
    "l_adh2": lambda c: c.l_adh * c.l_adh,  # adhesion range^2
    "l_Lambda2": lambda c: c.l_Lambda * c.l_Lambda,  # tension contact range^2
    "R0": lambda c: c.R0,  # arena radius
    "wall_band": lambda c: 0.5 * c.sigma,  # the wall is a tension contact within it of R0
    "wall_stiffness": lambda c: c.F_w / (c.R0 if c.literal_wall else c.sigma),
    "dt": lambda c: c.dt,
    "mu": lambda c: c.mu,
}

#: The scalar constants of the step, a named tuple of Python floats (hashable, so
#: ``torch.compile`` specializes on them and a simulation compiles once per shape).
StepConstants = NamedTuple("StepConstants", [(name, float) for name in STEP_CONSTANTS])


def step_constants(c: Coefficients) -> StepConstants:
    """:class:`StepConstants` of ``c``."""
    return StepConstants(*(value(c) for value in STEP_CONSTANTS.values()))


def pair_block(xs: torch.Tensor, ys: torch.Tensor, px: torch.Tensor, py: torch.Tensor,
               pk: torch.Tensor, k: StepConstants
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Core + adhesion force and tension contact counts of the columns of one block.

    ``xs, ys``: ``(P+1,)`` coordinates with the sentinel last; ``px, py``: ``(m,)`` the
    columns' own coordinates; ``pk``: ``(K, m)`` packed slots (see :class:`StepPairs`).
    Returns ``(fx, fy, n1, n_all)``, each ``(m,)``: ``sum coef (x_k - x_i)`` (the pair
    force is ``-fx / sigma``) and the numbers of type-1 and of all other-ring particles
    within ``l_Lambda``.
    """
    eps_c, eps_adh, inv_s, s2, la2, lL2 = (k.eps_c, k.eps_adh, k.inv_sigma, k.sigma2,
                                           k.l_adh2, k.l_Lambda2)
    idx, other, type1 = unpack_slots(pk)
    gx = take(xs, idx) - px  # x_k - x_i
    gy = take(ys, idx) - py
    r2 = gx * gx + gy * gy
    w = torch.where(r2 <= s2, eps_c, (other & (r2 <= la2)).to(xs.dtype) * eps_adh)
    coef = w * (torch.rsqrt(r2.clamp(min=1e-30)) - inv_s)
    fx = (coef * gx).sum(0)
    fy = (coef * gy).sum(0)
    cont = (other & (r2 <= lL2)).to(xs.dtype)
    n_all = cont.sum(0)
    n1 = torch.where(type1, cont, 0.0).sum(0)
    return fx, fy, n1, n_all


def table_pair_energies(x: torch.Tensor, sp: tuple[torch.Tensor, ...], c: Coefficients
                        ) -> dict[str, torch.Tensor]:
    """The core and adhesion energies of MODEL.md ("Energy") over a step table
    (:meth:`StepPairs.tensors`) in its own layout: ``eps_c/2 (r/sigma - 1)^2`` for ``r <=
    sigma`` (every listed pair) and ``eps_adh/2 (r/sigma - 1)^2`` for ``sigma < r <=
    l_adh`` (other rings), each pair once (the table lists it from both particles).

    The same sums as :func:`torchrings.forces.core_energy` and
    :func:`~torchrings.forces.adhesion_energy` on :meth:`StepPairs.pair_data` (to
    rounding: another summation order), without building that padded ``(P, K0 + K1 +
    K2)`` view: the main part ``(K0, P)`` and each level's ``(K, Q)`` columns are read
    where they are. What the runner's records log (:meth:`Simulation.energy_terms`).
    Where :func:`torchrings.native.active`, the sums run in C
    (:func:`torchrings.native.table_pair_energies`, to rounding the same).
    """
    P = x.shape[0] * x.shape[1]
    sentinel = x.new_full((1,), SENTINEL_COORD)
    xs = torch.cat([x[..., 0].reshape(-1), sentinel])
    ys = torch.cat([x[..., 1].reshape(-1), sentinel])
    sigma, l_adh = c.sigma, c.l_adh
    parts = [(sp[0], None)] + [(sp[i], sp[i + 1]) for i in range(1, len(sp), 3)]
    if native.active(xs):  # the same sums in C (to rounding)
        e = native.table_pair_energies(xs, ys, [t for t, _ in parts], [r for _, r in parts],
                                       sigma, l_adh).to(x.dtype)
        return {"core": 0.25 * c.eps_c * e[0], "adhesion": 0.25 * c.eps_adh * e[1]}
    core = adhesion = x.new_zeros(())
    for table, rows in parts:  # the main part, then each level's (table, rows)
        idx, other, _ = unpack_slots(table)
        px = xs[:P] if rows is None else take(xs, rows)
        py = ys[:P] if rows is None else take(ys, rows)
        dx = px - take(xs, idx)
        dy = py - take(ys, idx)
        r = torch.sqrt(dx * dx + dy * dy)
        e = (r / sigma - 1.0) ** 2
        # a level's unused columns (rows = P) meet the sentinel at r = 0: not a pair
        real = idx < P
        core = core + torch.where(real & (r <= sigma), e, 0.0).sum()
        adhesion = adhesion + torch.where(other & (r > sigma) & (r <= l_adh), e, 0.0).sum()
    return {"core": 0.25 * c.eps_c * core, "adhesion": 0.25 * c.eps_adh * adhesion}


def native_constants(k: StepConstants) -> list[float]:
    """The constants of :func:`torchrings.native.pair_sums`, in its order."""
    return [k.eps_c, k.eps_adh, k.inv_sigma, k.sigma2, k.l_adh2, k.l_Lambda2]


def table_sums(xs: torch.Tensor, ys: torch.Tensor, table: torch.Tensor,
               rows: torch.Tensor | None, k: StepConstants
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`pair_block` of the columns of one table: ``(K, Q)`` packed slots whose
    column ``c`` is particle ``rows[c]`` (an overflow level) or ``c`` (``rows`` None, the
    main table)."""
    if rows is None:
        Q = table.shape[1]
        return pair_block(xs, ys, xs[:Q], ys[:Q], table, k)
    return pair_block(xs, ys, take(xs, rows), take(ys, rows), table, k)


def step_table_sums(xs: torch.Tensor, ys: torch.Tensor, sp: tuple[torch.Tensor, ...],
                    k: StepConstants
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`table_sums` of a whole step table (:meth:`StepPairs.tensors`): the main
    part, then each overflow level added back through its ``slot`` (``+0.0`` where a
    particle has no column), level by level. :func:`torchrings.native.step_pair_sums`
    computes the same in one call."""
    fx, fy, n1, na = table_sums(xs, ys, sp[0], None, k)
    zero = fx.new_zeros(1)
    for i in range(1, len(sp), 3):
        table, rows, slot = sp[i:i + 3]
        ox, oy, o1, oa = table_sums(xs, ys, table, rows, k)
        fx = fx + take(torch.cat([ox, zero]), slot)
        fy = fy + take(torch.cat([oy, zero]), slot)
        n1 = n1 + take(torch.cat([o1, zero]), slot)
        na = na + take(torch.cat([oa, zero]), slot)
    return fx, fy, n1, na


def _eager_pairs(xs: torch.Tensor, ys: torch.Tensor, sp: StepPairs, k: StepConstants
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`pair_block` over the eager blocks of ``sp``, with fewer, in-place ops."""
    eps_c, inv_s, s2, la2, lL2 = k.eps_c, k.inv_sigma, k.sigma2, k.l_adh2, k.l_Lambda2
    xy = torch.stack([xs, ys])  # (2, P+1)
    res = []
    for a, b, idx, adh, other, type1 in sp.blocks:
        if a is None:  # overflow level b
            own = xy.index_select(1, sp.levels[b].rows)
            m = own.shape[1]
        else:
            own = xy[:, a:b]
            m = b - a
        kk = idx.shape[0] // m
        g = xy.index_select(1, idx).view(2, kk, m).sub_(own[:, None, :])  # x_k - x_i
        r2 = g[0] * g[0]
        r2.addcmul_(g[1], g[1])
        near = r2 <= la2
        w = adh.view(kk, m).mul(near).masked_fill_(r2 <= s2, eps_c)  # eps of each slot
        contact = near if lL2 == la2 else (r2 <= lL2)
        coef = r2.clamp_(min=1e-30).rsqrt_().sub_(inv_s).mul_(w)
        f = g.mul_(coef).sum(1)  # (2, m)
        res.append((f, other.view(kk, m).mul(contact).sum(0),
                    type1.view(kk, m).mul(contact).sum(0)))
    levels = res[len(res) - len(sp.levels):]
    res = res[:len(res) - len(sp.levels)]
    f = torch.cat([r[0] for r in res], dim=1) if len(res) > 1 else res[0][0]
    na = torch.cat([r[1] for r in res]) if len(res) > 1 else res[0][1]
    n1 = torch.cat([r[2] for r in res]) if len(res) > 1 else res[0][2]
    zero, z1 = f.new_zeros(2, 1), na.new_zeros(1)
    for (lf, lna, ln1), level in zip(levels, sp.levels, strict=True):
        f = f + torch.cat([lf, zero], dim=1).index_select(1, level.slot)
        na = na + torch.cat([lna, z1]).index_select(0, level.slot)
        n1 = n1 + torch.cat([ln1, z1]).index_select(0, level.slot)
    return f[0], f[1], n1, na


def ring_sum(t: torch.Tensor) -> torch.Tensor:
    """Each ring's sum ``(R, 1)`` of ``t`` ``(R, n)``, in index order: ``((t_0 + t_1) +
    t_2) + ...``. A fixed order, which :func:`torchrings.native.ring_step` repeats; a
    reduction's order would be the compiler's (inductor's depends on its vector width)."""
    s = t[:, :1]
    for j in range(1, t.shape[1]):  # n - 1 adds of (R, 1) columns, unrolled when traced
        s = s + t[:, j:j + 1]
    return s


def ring_planes(xb: torch.Tensor, R: int, n: int
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(x_i, x_{i-1}, x_{i+1})`` ``(R, n)`` of a padded plane ``xb`` ``[n pad | P
    particles | sentinel | n pad]`` (:func:`padded_planes`): a ring neighbour is
    an affine shift of the plane (``i + n - 1`` or ``i - n + 1`` at the ring's ends,
    chosen by a mask) rather than a ``torch.roll``, so that the compiled per-ring loop
    vectorizes. The pads are never selected."""
    P = R * n

    def shifted(offset: int) -> torch.Tensor:  # plane[i + offset]
        return xb[n + offset:n + offset + P].view(R, n)

    pos = torch.arange(n, device=xb.device)
    first, last = (pos == 0)[None, :], (pos == n - 1)[None, :]
    return (shifted(0), torch.where(first, shifted(n - 1), shifted(-1)),
            torch.where(last, shifted(1 - n), shifted(1)))


def ring_forces(xb: torch.Tensor, yb: torch.Tensor, fx: torch.Tensor, fy: torch.Tensor,
                n1: torch.Tensor, na: torch.Tensor, lam_rows: torch.Tensor,
                k: StepConstants) -> tuple[torch.Tensor, torch.Tensor]:
    """The total force ``(F_x, F_y)``, each ``(R, n)``, from the pair sums ``fx, fy, n1,
    na`` ``(R, n)`` (:func:`pair_block`): the core and adhesion forces, the wall, the
    contact-averaged tension, the perimeter and tension along the bonds, and the area
    term of MODEL.md ("Energy", "Tension"). ``xb, yb``: the padded planes of
    :func:`padded_planes`.

    :func:`torchrings.native.ring_step` and :func:`torchrings.native.step_fused` compute
    the same, operation by operation, in the step (the C mirrors this function:
    :data:`torchrings.native.MIRRORED`).
    """
    R, n = fx.shape
    xx, xp, xn = ring_planes(xb, R, n)
    yy, yp, yn = ring_planes(yb, R, n)
    fpx = -k.inv_sigma * fx  # F_i = sum (eps/sigma)(1/r - 1/sigma)(x_i - x_k)
    fpy = -k.inv_sigma * fy
    # wall and the contact-averaged tension
    rn = torch.sqrt(xx * xx + yy * yy)
    wall = (k.R0 - rn <= k.wall_band).to(xb.dtype)
    total = n1 * lam_rows[:, 0:1] + (na - n1) * lam_rows[:, 1:2] + wall * lam_rows[:, 2:3]
    count = na + wall
    lam = torch.where(count > 0, total / count.clamp(min=1.0), 0.0)
    wf = -k.wall_stiffness * torch.clamp(rn - k.R0, min=0.0) / rn.clamp(min=1e-30)
    # bonds: perimeter + tension, F_i = (a_{i+1} + L_i) u_{i+1} - (a_i + L_i) u_i, with
    # bond i from particle i - 1 to i
    bx = xx - xp
    by = yy - yp
    length = torch.sqrt(bx * bx + by * by)
    ux = bx / length
    uy = by / length
    bxn = xn - xx
    byn = yn - yy
    length_n = torch.sqrt(bxn * bxn + byn * byn)
    uxn = bxn / length_n
    uyn = byn / length_n
    cn = k.eps_P_l0 * (length_n * k.inv_l0 - 1.0) + lam
    cs = k.eps_P_l0 * (length * k.inv_l0 - 1.0) + lam
    # area: F = -(eps_A/A0)(A/A0 - 1) grad A
    area = 0.5 * ring_sum(xx * yn - xn * yy)
    ga = (-0.5 * k.eps_A_A0) * (area * k.inv_A0 - 1.0)
    fx_all = fpx + cn * uxn - cs * ux + ga * (yn - yp) + wf * xx
    fy_all = fpy + cn * uyn - cs * uy + ga * (xp - xn) + wf * yy
    return fx_all, fy_all


def ring_constants(k: StepConstants) -> list[float]:
    """The constants of :func:`ring_forces` in :func:`torchrings.native.ring_step`'s
    order (each as :func:`ring_forces` uses it, so rounded to float32 alike)."""
    return [-k.inv_sigma, k.R0, k.wall_band, -k.wall_stiffness, k.eps_P_l0, k.inv_l0,
            -0.5 * k.eps_A_A0, k.inv_A0]


def padded_planes(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The coordinates of ``x`` ``(R, n, 2)`` as two contiguous planes ``(P + 2 n + 1,)``
    laid out as ``[n pad | P particles | sentinel | n pad]``: the pair gathers read them
    from the particles on (the sentinel at index ``P``), and :func:`ring_planes` the ring
    neighbours as shifts of the same plane."""
    n = x.shape[1]
    pad = x.new_zeros(n)
    sentinel = x.new_full((1,), SENTINEL_COORD)
    return (torch.cat([pad, x[..., 0].reshape(-1), sentinel, pad]),
            torch.cat([pad, x[..., 1].reshape(-1), sentinel, pad]))


def native_table_sums(xb: torch.Tensor, yb: torch.Tensor, sp: tuple[torch.Tensor, ...],
                      n: int, k: StepConstants) -> torch.Tensor:
    """:func:`step_table_sums` ``(4, P)`` of the padded planes by
    :func:`torchrings.native.step_pair_sums` (where :func:`torchrings.native.active`)."""
    xs, ys = xb[n:], yb[n:]  # particle i at i, the sentinel at P
    return native.step_pair_sums(xs, ys, sp[0], list(sp[1::3]), list(sp[2::3]),
                                 list(sp[3::3]), native_constants(k))


def step_force_planes(x: torch.Tensor, sp: tuple[torch.Tensor, ...] | StepPairs,
                      lam_rows: torch.Tensor, k: StepConstants
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Total force of MODEL.md on positions ``x`` ``(R, n, 2)``, as planes ``(x, y, F_x,
    F_y)``, each ``(R, n)`` (see :func:`step_force`): the pair sums over the step table,
    then :func:`ring_forces`.

    ``sp`` is :meth:`StepPairs.tensors` (all particles at once: the form for
    ``torch.compile``) or a :class:`StepPairs` prepared with
    :meth:`StepPairs.prepare_eager` (blocks of particles, so that the temporaries stay
    in cache; where the native pair loop is active it takes the tensors instead:
    :func:`native_table_sums`). ``lam_rows`` ``(R, 3)`` is the tension row
    ``Lambda_{a1}, Lambda_{a2}, Lambda_{aM}`` of each ring. The step itself
    (:func:`torchrings.integrate.fused_step`) runs this, or, where
    :func:`torchrings.native.active`, the same in C.
    """
    R, n, _ = x.shape
    P = R * n
    xb, yb = padded_planes(x)
    xs, ys = xb[n:], yb[n:]  # (P + 1 + n,): particle i at i, the sentinel at P
    if native.active(xs):  # the whole table in one C call, the same sums
        sums = native_table_sums(xb, yb, sp.tensors() if isinstance(sp, StepPairs) else sp,
                                 n, k)
        fx, fy, n1, na = sums[0], sums[1], sums[2], sums[3]
    elif isinstance(sp, StepPairs):  # eager torch: blocks, levels
        if sp.blocks is None:
            raise ValueError("step_force_planes: the eager torch loop needs the table's "
                             "blocks (StepPairs.prepare_eager)")
        fx, fy, n1, na = _eager_pairs(xs, ys, sp, k)
    else:  # all at once (the form for torch.compile): main, then the overflow levels
        fx, fy, n1, na = step_table_sums(xs, ys, sp, k)
    fx_all, fy_all = ring_forces(xb, yb, fx.view(R, n), fy.view(R, n), n1.view(R, n),
                                 na.view(R, n), lam_rows, k)
    return xs[:P].view(R, n), ys[:P].view(R, n), fx_all, fy_all


def step_force(x: torch.Tensor, sp: tuple[torch.Tensor, ...] | StepPairs,
               lam_rows: torch.Tensor, k: StepConstants) -> torch.Tensor:
    """Total force ``(R, n, 2)`` of MODEL.md on positions ``x`` (:func:`step_force_planes`
    stacked)."""
    _, _, fx, fy = step_force_planes(x, sp, lam_rows, k)
    return torch.stack([fx, fy], dim=-1)
