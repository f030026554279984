"""``Simulation``: owns the state, the Verlet list, the generators; advances the model."""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from dataclasses import replace

import torch

from . import compile_options, native
from .forces import (
    ADHESION,
    CORE,
    Coefficients,
    Geometry,
    PairData,
    as_param_list,
    cached_property,
    coefficients,
    energy_terms,
    same_ring_range,
)
from .integrate import compiled_step, fused_step
from .kernels import EAGER_BLOCK, step_constants, table_pair_energies
from .neighbors import (  # noqa: F401  (SPEED_MARGIN: was here)
    SKIN_RANGE,
    SPEED_MARGIN,
    VerletList,
    neighbor_pairs,
    worst_of,
)
from .noise import RingNoise
from .params import ModelParams
from .state import RingState
from .step_table import (
    StepPairs,
    choose_capacity,
    compiled_step_pairs,
    layout,
    mark_levels_dynamic,
    merge_counts,
    splice_replicas,
    step_pairs,
)

#: Default Verlet skin (sigma units): a tradeoff of list width against rebuild rate.
#: Measured (benchmarks/RESULTS.md, 10^4 rings, dense, Lambda = 10): the fastest particles
#: move ~0.17 sigma a step, so at skin 0.4 the list is rebuilt every ~6 steps, at 1.0
#: every ~20; 1.0 gave the fastest eager and compiled steps (re-checked against 0.8 on
#: 2026-12-15 with the cheaper compiled rebuild: RESULTS.md, "Latest").
DEFAULT_SKIN = 1.0
#: Divergence threshold (in sigma): the most any particle may move in one step. Stable
#: runs stay far below it (the fastest particles of a dense 10^4-ring system move about
#: 0.17 sigma a step at dt = 0.01: benchmarks/RESULTS.md); a step beyond it has already
#: invalidated the Verlet list, so the run is stopped (:class:`Divergence`).
MAX_STEP_MOTION = 1.0


class Divergence(RuntimeError):
    """The system blew up: non-finite positions, or a particle moved more than
    :data:`MAX_STEP_MOTION` sigma in one step (the message names the step and dt)."""


#: Layout version of the step table in checkpoints: 2 = up to two overflow levels
#: (:func:`torchrings.step_table.choose_capacity`); older checkpoints choose it afresh.
STEP_TABLE_VERSION = 2


class _StepTableGeometry(Geometry):
    """A :class:`~torchrings.forces.Geometry` on a step table whose padded pairs
    (:meth:`StepPairs.pair_data`) are derived on first use: only a pair term without a
    table form (:data:`TABLE_ENERGIES`), such as a user's new one, reads them."""

    def __init__(self, x: torch.Tensor, types: torch.Tensor, system: torch.Tensor,
                 table: tuple[torch.Tensor, ...], c: Coefficients,
                 pairs: Callable[[], PairData] | None = None) -> None:
        self.x, self.types, self.system, self.c, self._table = x, types, system, c, table
        self._padded = pairs

    @cached_property
    def pairs(self) -> PairData:
        if self._padded is not None:  # the simulation's own (eager: cached between calls)
            return self._padded()
        return StepPairs.from_tensors(self._table).pair_data()


#: The registry's module (``torchrings.forces`` as an attribute of the package is the
#: public function of that name): its ``TERMS`` is read at each call, so that a term
#: registered at run time is logged too.
_REGISTRY = importlib.import_module(f"{__package__}.forces")

#: The registry's terms whose energies :func:`~torchrings.kernels.table_pair_energies`
#: computes on the step table (by identity: a replaced or new term takes the registry's
#: energy on the padded pairs instead).
TABLE_ENERGIES = (CORE, ADHESION)


def _table_energy_terms(x: torch.Tensor, table: tuple[torch.Tensor, ...], c: Coefficients,
                        types: torch.Tensor, system: torch.Tensor,
                        pairs: Callable[[], PairData] | None = None
                        ) -> dict[str, torch.Tensor]:
    """Every conservative energy of :data:`~torchrings.forces.TERMS` on the pairs of a
    step table given by :meth:`StepPairs.tensors`: the pair terms of
    :data:`TABLE_ENERGIES` by :func:`~torchrings.kernels.table_pair_energies` in the
    table's own layout, every other term by its registry energy (on the padded pairs,
    derived only if one reads them). Equal to :func:`compute_energy_terms` on
    :meth:`StepPairs.pair_data` to rounding; the compiled record's energies, in one
    graph. ``pairs`` gives the padded pairs where the caller has them (else they are
    derived from ``table``)."""
    g = _StepTableGeometry(x, types, system, table, c, pairs)
    fast = table_pair_energies(x, table, c)
    return {t.name: fast[t.name] if any(t is f for f in TABLE_ENERGIES) else t.energy(g)
            for t in _REGISTRY.TERMS if t.energy is not None}


class Simulation:
    """A running simulation of one or more replicas (MODEL.md, "Dynamics").

    A run is a pure function of (parameters, seed, initial state): the rotational
    noise of replica b comes from its own ``torch.Generator`` seeded with ``seed + b``
    (or ``seed[b]`` for a list), so a batched replica equals the same system run alone
    (its noise bit for bit; its positions to rounding: the table's capacity, which
    orders a row's sums, is the batch's). Each replica's Verlet list is rebuilt when one
    of its own particles has moved ``skin/2`` (with the replicas that are close to it:
    :data:`~torchrings.neighbors.REBUILD_ALONG`); the others keep their rows.
    :attr:`step_pairs` is the step's table, a new object at each rebuild; a partial
    rebuild reuses the old object's ``main`` tensor in place, so a table kept from before
    a rebuild must be copied (``StepPairs.tensors()``, cloned).

    Args:
        params: one :class:`ModelParams`, or one per replica (they may differ only in
            ``params.PER_REPLICA_KEYS``).
        state: the initial :class:`RingState` (copied; never modified in place).
        seed: noise seed (int, or one per replica).
        skin: Verlet skin in sigma; the list is rebuilt when a particle has moved more
            than ``skin/2`` since the last build.
        check_every: test the rebuild criterion at most every this many steps (1:
            every step). On CUDA a larger value avoids a host sync per step: the
            displacements are then tracked on the device, the next check is planned from
            the last seen speed so that no particle leaves skin/2 unnoticed, and if one
            did anyway a ``RuntimeError`` is raised (never a silently missed pair). The
            skin must cover several steps of motion for this to pay.
        compile: run the step through ``torch.compile`` (static shapes for the particles
            and the step table's main part, dynamic ones for its overflow levels, which
            grow as a fresh state relaxes: one compile per table layout, which changes
            rarely, and at most ``SKIN_CHANGES_MAX`` times more with an adaptive skin; the
            compiled function is shared by every simulation of the process, so a resumed
            run does not compile again).
        skin_steps: 0 (default) keeps the skin fixed; ``k > 0`` adapts it to the
            measured motion so that a list lasts about ``k`` steps
            (:class:`~torchrings.neighbors.VerletList`; ``skin`` is then the first
            list's). A changed skin chooses the table's capacity afresh (one more compile
            of the step per new shape; at most
            :data:`~torchrings.neighbors.SKIN_CHANGES_MAX` changes). Settled, slowly
            coarsening states then run with a thinner list: benchmarks/RESULTS.md,
            "Adaptive skin". Switched off on a resumed run, the skin stays where it had
            adapted to.
    """

    def __init__(self, params: ModelParams | Sequence[ModelParams], state: RingState,
                 seed: int | Sequence[int] = 0, skin: float = DEFAULT_SKIN,
                 check_every: int = 1, compile: bool = False, skin_steps: int = 0) -> None:
        self.params_list = as_param_list(params, state.n_systems)
        self.params = self.params_list[0]
        if state.n_per_ring != self.params.n or state.rings_per_system != self.params.N:
            raise ValueError(
                f"state has {state.rings_per_system} rings of {state.n_per_ring} particles "
                f"but params have N = {self.params.N}, n = {self.params.n}")
        if check_every < 1:
            raise ValueError(f"check_every = {check_every} is invalid: allowed range is >= 1")
        self.state = state.clone()
        self.coeffs = coefficients(self.params_list, state.n_systems, state.device, state.dtype)
        sigma = self.params.sigma
        self.nlist = VerletList(cutoff=self.params.cutoff, skin=float(skin),
                                ring_size=self.params.n, check_every=int(check_every),
                                target_steps=int(skin_steps),
                                skin_range=(SKIN_RANGE[0] * sigma, SKIN_RANGE[1] * sigma))
        seeds = ([int(seed) + b for b in range(state.n_systems)]
                 if isinstance(seed, int) else [int(s) for s in seed])
        if len(seeds) != state.n_systems:
            raise ValueError(f"got {len(seeds)} seeds for {state.n_systems} replicas")
        self.seeds = seeds
        self.noise = RingNoise([torch.Generator(device=state.device).manual_seed(s)
                                for s in seeds], state.rings_per_system)
        self.compiled = bool(compile)
        if state.device.type == "cpu":
            native.load()  # the C pair loop and table build (built once), where they run
        self._step_fn: Callable = compiled_step() if compile else fused_step
        self._block = 0 if compile else EAGER_BLOCK
        self._k = step_constants(self.coeffs)
        self._ring_constants()
        self.step_pairs: StepPairs | None = None
        self._step_capacity: tuple[int, int, int] | None = None
        self._table_skin = self.nlist.skin  # the skin _step_capacity was chosen for
        self._pairs: PairData | None = None

    def _ring_constants(self) -> None:
        """Per-ring tension row, speed and noise amplitude (from types and replicas)."""
        sysr, typ = self.state.system, self.state.types
        self._lam_rows = self.coeffs.tension[sysr, typ - 1].contiguous()  # (R, 3)
        self._v0 = self.coeffs.v0[sysr].contiguous()
        self._noise_r = self.coeffs.noise[sysr].contiguous()

    @property
    def check_every(self) -> int:
        """Steps between rebuild checks, at most (the Verlet list's policy)."""
        return self.nlist.check_every

    @check_every.setter
    def check_every(self, value: int) -> None:
        self.nlist.check_every = int(value)

    # ------------------------------------------------------------------ neighbours
    @property
    def pairs(self) -> PairData | None:
        """The pairs of the step's table as a padded table with its flags (for the public
        force and energy functions, e.g. ``energy_terms(sim.state, params, sim.pairs)``).

        Derived from :attr:`step_pairs` by gathers, without a search: it lacks only the
        same-ring pairs beyond ``sigma + skin``, which no term acts on. The full Verlet
        list is ``sim.nlist`` (``sim.nlist.ensure_pairs()`` searches it where the table was
        built without it: compiled mode, or the C build of :mod:`torchrings.native`).
        """
        if self._pairs is None and self.step_pairs is not None:
            self._pairs = self.step_pairs.pair_data()
        return self._pairs

    def energy_terms(self) -> dict[str, torch.Tensor]:
        """Every conservative energy of the current state (MODEL.md, "Energy"; one 0-d
        tensor per term of :data:`torchrings.forces.TERMS`, summed over replicas) on the
        step's pairs (:attr:`pairs`): what the runner logs at each record.

        Equal to ``torchrings.energy_terms(sim.state, sim.params_list, sim.pairs)`` to
        rounding: the core and adhesion energies are summed on the step table in its own
        layout (:func:`~torchrings.kernels.table_pair_energies`), the other terms by the
        registry; with ``compile=True`` by one compiled function (recompiled only when
        the table's layout changes). Before the first step (no table yet) the pairs come
        from a search of their own, which leaves the Verlet list as it is.
        """
        s = self.state
        if self.step_pairs is None:  # before the first step: a search of its own
            return energy_terms(s, self.params_list)
        table = self.step_pairs.tensors()
        if self.compiled:  # the padded pairs, if a term reads them, derived in the graph
            return compile_options.compiled("energies", _table_energy_terms)(
                s.positions, table, self.coeffs, s.types, s.system)
        return _table_energy_terms(s.positions, table, self.coeffs, s.types, s.system,
                                   lambda: self.pairs)

    def rebuild_neighbors(self, at: torch.Tensor | None = None,
                          replicas: list[int] | None = None) -> None:
        """Rebuild the Verlet list now (also done automatically when needed), from the
        current positions or from ``at`` (a checkpoint's list positions, one set per
        replica). ``replicas``: rebuild only these replicas' rows (ascending), keeping the
        others' (:func:`~torchrings.step_table.splice_replicas`); the whole table is
        built where that cannot be (no table yet, a new skin or layout) and where the
        build is compiled torch (``compile=True`` off the CPU's C build: a part of
        another size would compile its passes again)."""
        s = self.state
        x = s.positions if at is None else at.to(s.device, s.dtype)
        nl = self.nlist
        if replicas is not None and (list(replicas) != sorted(set(replicas)) or not replicas
                                     or not 0 <= replicas[0] <= replicas[-1] < s.n_systems):
            raise ValueError(f"replicas = {list(replicas)} is invalid: allowed are ascending, "
                             f"distinct replica indices in 0 .. {s.n_systems - 1}")
        if (replicas is not None and self.step_pairs is not None
                and self.step_pairs.counts is not None and nl.skin == self._table_skin
                and (not self.compiled or native.build_active(x))
                and self._rebuild_part(x, replicas)):
            return
        self.step_pairs = self._pairs = None  # free the old tables before the build
        if nl.skin != self._table_skin:  # the adaptive skin moved: capacities afresh
            self._step_capacity, self._table_skin = None, nl.skin
        same_ring = same_ring_range(self.params) + nl.skin
        sp = None
        # two compiled (or C) passes; None when too dense for them. The eager step uses
        # them where they run in C (torchrings.native), else the eager build: the same
        # table bit for bit either way
        if self.compiled or native.build_active(x):
            sp = compiled_step_pairs(x, s.system, s.n_systems, s.types, nl.radius,
                                     same_ring, self._step_capacity,
                                     compile_runs=self.compiled)
        if sp is not None:
            nl.mark_built(x, s.system, s.n_systems)
        else:
            nl.build(x, s.system, s.n_systems)
            sp = step_pairs(nl.pair_i, nl.pair_j, nl.pair_d2, nl.pair_group, nl.n_particles,
                            s.n_per_ring, s.types, same_ring, self._step_capacity)
        self._use_table(sp)

    def _use_table(self, sp: StepPairs) -> None:
        if self.compiled:  # the compiled step: one compile for all overflow shapes
            mark_levels_dynamic(sp)
        self.step_pairs = sp
        self._step_capacity = sp.capacity
        self._pairs = None

    def _rebuild_part(self, x: torch.Tensor, replicas: list[int]) -> bool:
        """Rebuild the rows of ``replicas`` alone at ``x`` and splice them into the
        table (:func:`~torchrings.step_table.splice_replicas`); False (nothing changed)
        when the merged counts ask for a new layout, which the whole build then makes."""
        s, nl, old = self.state, self.nlist, self.step_pairs
        B, N = s.n_systems, s.rings_per_system
        rep = torch.tensor(replicas, dtype=torch.int64, device=s.device)
        sub_x = x.view(B, N, *x.shape[1:]).index_select(0, rep).reshape(-1, *x.shape[1:])
        sub_types = s.types.view(B, N).index_select(0, rep).reshape(-1)
        sub_system = torch.arange(len(replicas), device=s.device).repeat_interleave(N)
        merged: list[torch.Tensor] = []

        def choose(counts: torch.Tensor) -> tuple[int, ...]:
            merged.append(merge_counts(old.counts, counts, rep))
            return choose_capacity(merged[-1], old.capacity)

        same_ring = same_ring_range(self.params) + nl.skin
        part = None
        if self.compiled or native.build_active(sub_x):
            part = compiled_step_pairs(sub_x, sub_system, len(replicas), sub_types,
                                       nl.radius, same_ring, None,
                                       compile_runs=self.compiled, choose=choose)
        if part is None:  # too dense for the one-word runs: the eager search of the part
            i, j, d2, group = neighbor_pairs(sub_x.reshape(-1, 2), nl.radius,
                                             ring_size=s.n_per_ring, replicas=len(replicas))
            part = step_pairs(i, j, d2, group, sub_x.shape[0] * s.n_per_ring, s.n_per_ring,
                              sub_types, same_ring, None, choose=choose)
        if layout(part.capacity) != layout(old.capacity):
            return False
        self.step_pairs = self._pairs = None
        self._use_table(splice_replicas(old, part, rep, merged[-1], in_place=True))
        nl.mark_built(x, s.system, B, replicas=replicas)
        return True

    def _maybe_rebuild(self) -> None:
        """The Verlet list's rebuild policy (:meth:`VerletList.update`), before a step."""
        self.nlist.update(self.state.positions, self.rebuild_neighbors, self._max_motion,
                          self._diverged, stale=self.step_pairs is None)

    # ------------------------------------------------------------------ stepping
    @property
    def generators(self) -> list[torch.Generator]:
        """One generator per replica, the noise's (:class:`~torchrings.noise.RingNoise`).
        Reading them puts them where step-by-step drawing leaves them (on the CPU the
        noise is drawn some steps ahead; those steps are dropped and drawn again), so
        their states are the run's and a change to them, or to the list, is the next
        step's noise. Setting them restarts the noise from them."""
        return self.noise.generators

    @generators.setter
    def generators(self, generators: Sequence[torch.Generator]) -> None:
        self.noise.generators = generators

    def _noise(self) -> torch.Tensor:
        """One standard normal draw per ring from its replica's generator (float64, then
        cast: float32 and float64 runs of one seed see the same noise, to rounding)."""
        return self.noise.draw(self.state.device, self.state.dtype)

    def step(self) -> None:
        """Advance one Euler-Maruyama step."""
        self._maybe_rebuild()
        s = self.state
        sp = self.step_pairs.tensors() if self.compiled else self.step_pairs
        if not self.compiled and sp.blocks is None and not native.active(s.positions):
            sp.prepare_eager(self._block, self.coeffs.eps_adh, s.dtype)  # the torch loop's
        nl = self.nlist
        x, theta, d2 = self._step_fn(s.positions, s.theta, self._noise(), nl.reference,
                                     sp, self._lam_rows, self._v0, self._noise_r, self._k,
                                     s.n_systems)
        # check_every 1: the rebuild check reads d2 anyway (one sync per step); else
        # device-side maxima over the interval, no sync here
        disp = nl.record(s.positions, x, d2)
        self.state = replace(s, positions=x, theta=theta, step=s.step + 1)
        if disp is not None and not all(d <= 0.5 * nl.skin + self._max_motion for d in disp):
            self._diverged(worst_of(disp) - 0.5 * nl.skin)  # NaN: "not finite"

    @property
    def _max_motion(self) -> float:
        return MAX_STEP_MOTION * self.params.sigma

    def _diverged(self, motion: float | None) -> None:
        p = self.params
        what = ("positions are not finite (NaN or inf)" if motion is None or
                not motion == motion or motion == float("inf") else
                f"a particle moved more than {motion:.3g} sigma in one step (stable runs: "
                f"< {MAX_STEP_MOTION:g})")
        raise Divergence(
            f"the system diverged at step {self.state.step} (t = {self.time:g}): {what}; "
            f"dt = {p.dt:g} is likely too large for the stiffness (eps_P = {p.eps_P:g}, "
            f"eps_A = {p.eps_A:g}, eps_c = {p.eps_c:g})")

    def check_health(self) -> None:
        """Raise :class:`Divergence` unless the state is finite and no step since the
        last check moved a particle more than :data:`MAX_STEP_MOTION` sigma.

        One host sync; the runner calls it before it measures, writes frames or
        checkpoints, so no diverged state is ever recorded or kept as good.
        """
        s = self.state
        if not bool(torch.isfinite(s.positions).all() & torch.isfinite(s.theta).all()):
            self._diverged(None)
        if self.check_every > 1 and self.nlist.vmax2 is not None:
            v = float(self.nlist.vmax2.max()) ** 0.5
            if not v <= self._max_motion:
                self._diverged(v)

    def run(self, steps: int, callback: Callable[[Simulation], None] | None = None,
            every: int = 1) -> RingState:
        """Advance ``steps`` steps; call ``callback(self)`` every ``every`` steps."""
        if steps < 0:
            raise ValueError(f"steps = {steps} is invalid: allowed range is >= 0")
        for k in range(int(steps)):
            self.step()
            if callback is not None and (k + 1) % every == 0:
                callback(self)
        return self.state

    @property
    def time(self) -> float:
        """Simulation time ``step * dt``."""
        return self.state.step * self.params.dt

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, object]:
        """Everything a bit-exact continuation needs (``torch.load(weights_only=True)``).

        Saving changes nothing: the Verlet list is stored as the positions it was built
        at (with its capacity), and :meth:`load_state_dict` builds the same table from
        them, so a run continued from a checkpoint is bit for bit the run that never
        stopped, whenever the checkpoint was taken. The interval maxima of
        ``check_every > 1`` are kept too; the displacement for the next rebuild check is
        recomputed on load from the list positions.
        """
        nl = self.nlist
        listed = self.step_pairs is not None and nl.reference is not None
        return {
            "state": self.state.state_dict(),
            "generators": self.noise.states(),
            "seeds": list(self.seeds),
            "neighbours": {"skin": nl.skin, "check_every": self.check_every,
                           "step_capacity": (list(self._step_capacity)
                                             if self._step_capacity is not None else None),
                           "step_table": STEP_TABLE_VERSION,
                           **nl.bookkeeping()},
            "list_positions": nl.reference.detach().cpu().clone() if listed else None,
            "interval_max": [None if v is None else v.tolist() for v in (nl.dmax2, nl.vmax2)],
            "since_check": nl.since_check,
            "next_check": nl.next_check,
            "speed": nl.speed,
        }

    def load_state_dict(self, d: dict[str, object]) -> None:
        """Restore from :meth:`state_dict` (same parameters and replica layout).

        Checkpoints written before ``list_positions`` was kept (their save rebuilt the
        list) rebuild it from the saved positions, which is what their run did.
        Checkpoints written before the step table had two overflow levels
        (:data:`STEP_TABLE_VERSION`) choose its layout afresh: they continue as the same
        physics, equal to rounding, not bit for bit.
        """
        st = RingState.from_state_dict(d["state"])
        if st.positions.shape != self.state.positions.shape:
            raise ValueError(f"checkpoint positions {tuple(st.positions.shape)} do not match "
                             f"this simulation's {tuple(self.state.positions.shape)}")
        self.state = st.to(self.state.device, self.state.dtype)
        self._ring_constants()
        self.noise.set_states(d["generators"])
        self.seeds = list(d["seeds"])
        nb = d["neighbours"]
        nl = self.nlist
        nl.skin = float(nb["skin"])
        nl.capacity = int(nb["capacity"])
        nl.check_every = int(nb["check_every"])
        nl.since_check = int(d["since_check"])
        nl.next_check = int(d.get("next_check", 1))
        nl.speed = float(d.get("speed", 0.0))
        cap = nb.get("step_capacity")
        if nb.get("step_table", 1) < STEP_TABLE_VERSION:
            cap = None  # a table of one overflow level: its layout is chosen afresh, once
        self._step_capacity = tuple(int(v) for v in cap) if cap is not None else None
        self._table_skin = nl.skin
        listed = d.get("list_positions", "legacy")
        if isinstance(listed, str):  # legacy: the save rebuilt the list at these positions
            self.rebuild_neighbors()
        elif listed is not None:
            # the next rebuild check computes the displacement from the list positions as
            # the step does (VerletList.displacements): the uninterrupted run's, bit for bit
            self.rebuild_neighbors(at=listed)
            dev, dt = self.state.device, self.state.dtype
            dmax, vmax = d.get("interval_max", [None, None])
            nl.dmax2, nl.vmax2 = (None if v is None else torch.tensor(
                v, device=dev, dtype=dt).reshape(-1).expand(self.state.n_systems).clone()
                for v in (dmax, vmax))  # older checkpoints: one value for all replicas
        nl.n_builds = int(nb["n_builds"])
        nl.n_grows = int(nb["n_grows"])
        nl.age = nb.get("age", 0)  # older checkpoints: one age for all replicas
        nl.n_replica_builds = int(nb.get("replica_builds",
                                         nl.n_builds * self.state.n_systems))
        window = [int(v) for v in nb.get("skin_window", [])]
        nl.window = window + [0] * (4 - len(window))  # older checkpoints: fewer fields
