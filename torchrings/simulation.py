"""``Simulation``: owns the state, the Verlet list, the generators; advances the model."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace

import torch

from .forces import PairData, as_param_list, coefficients, pair_data
from .integrate import euler_maruyama
from .neighbors import VerletList
from .params import ModelParams
from .state import RingState

#: Default Verlet skin (sigma units): a tradeoff of list width against rebuild rate.
DEFAULT_SKIN = 0.4


class Simulation:
    """A running simulation of one or more replicas (MODEL.md, "Dynamics").

    A run is a pure function of (parameters, seed, initial state): the rotational
    noise of replica b comes from its own ``torch.Generator`` seeded with ``seed + b``
    (or ``seed[b]`` for a list), so a batched replica equals the same system run alone.

    Args:
        params: one :class:`ModelParams`, or one per replica (they may differ only in
            ``params.PER_REPLICA_KEYS``).
        state: the initial :class:`RingState` (copied; never modified in place).
        seed: noise seed (int, or one per replica).
        skin: Verlet skin in sigma; the list is rebuilt when a particle has moved more
            than ``skin/2`` since the last build.
        check_every: test the rebuild criterion every this many steps (1 is exact; on
            CUDA a larger value avoids a host sync per step, and the skin must then
            cover that many steps of motion: a violation is detected and raised).
        compile: run the step through ``torch.compile`` (static shapes: one compile per
            neighbour-list capacity).
    """

    def __init__(self, params: ModelParams | Sequence[ModelParams], state: RingState,
                 seed: int | Sequence[int] = 0, skin: float = DEFAULT_SKIN,
                 check_every: int = 1, compile: bool = False) -> None:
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
        self.nlist = VerletList(cutoff=self.params.cutoff, skin=float(skin),
                                ring_size=self.params.n)
        self.check_every = int(check_every)
        seeds = ([int(seed) + b for b in range(state.n_systems)]
                 if isinstance(seed, int) else [int(s) for s in seed])
        if len(seeds) != state.n_systems:
            raise ValueError(f"got {len(seeds)} seeds for {state.n_systems} replicas")
        self.seeds = seeds
        self.generators = [torch.Generator(device=state.device).manual_seed(s) for s in seeds]
        self.pairs: PairData | None = None
        self.compiled = bool(compile)
        self._step_fn: Callable = euler_maruyama
        if compile:
            self._step_fn = torch.compile(euler_maruyama, dynamic=False)
        self._since_check = 0

    # ------------------------------------------------------------------ neighbours
    def rebuild_neighbours(self) -> None:
        """Rebuild the Verlet list now (also done automatically when needed)."""
        s = self.state
        self.nlist.build(s.positions, s.system, s.n_systems)
        self.pairs = pair_data(self.nlist.table, s.types, s.n_per_ring)

    def _maybe_rebuild(self) -> None:
        if self.pairs is None:
            self.rebuild_neighbours()
            self._since_check = 0
            return
        self._since_check += 1
        if self._since_check >= self.check_every:
            self._since_check = 0
            disp = float(self.nlist.max_displacement(self.state.positions))
            if self.check_every > 1 and disp > self.nlist.skin:
                raise RuntimeError(
                    f"a particle moved {disp:.3f} > skin = {self.nlist.skin} within "
                    f"check_every = {self.check_every} steps: pairs may have been missed; "
                    "use a larger skin or a smaller check_every")
            if disp > 0.5 * self.nlist.skin:
                self.rebuild_neighbours()

    # ------------------------------------------------------------------ stepping
    def _noise(self) -> torch.Tensor:
        s = self.state
        n = s.rings_per_system
        draws = [torch.randn(n, generator=g, device=s.device, dtype=s.dtype)
                 for g in self.generators]
        return draws[0] if len(draws) == 1 else torch.cat(draws)

    def step(self) -> None:
        """Advance one Euler-Maruyama step."""
        self._maybe_rebuild()
        s = self.state
        p = self.pairs
        x, theta = self._step_fn(s.positions, s.theta, self._noise(), s.types, s.system,
                                 p.table, p.other, p.nbr_type1, self.coeffs)
        self.state = replace(s, positions=x, theta=theta, step=s.step + 1)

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

        The Verlet list is rebuilt on load; saving rebuilds it too, so the continued
        and the uninterrupted run build the same table from the same positions. The
        list's capacity is saved so that the table keeps its shape.
        """
        self.rebuild_neighbours()
        return {
            "state": self.state.state_dict(),
            "generators": [g.get_state() for g in self.generators],
            "seeds": list(self.seeds),
            "neighbours": {"skin": self.nlist.skin, "check_every": self.check_every,
                           **self.nlist.bookkeeping()},
            "since_check": self._since_check,
        }

    def load_state_dict(self, d: dict[str, object]) -> None:
        """Restore from :meth:`state_dict` (same parameters and replica layout)."""
        st = RingState.from_state_dict(d["state"])
        if st.positions.shape != self.state.positions.shape:
            raise ValueError(f"checkpoint positions {tuple(st.positions.shape)} do not match "
                             f"this simulation's {tuple(self.state.positions.shape)}")
        self.state = st.to(self.state.device, self.state.dtype)
        for g, gs in zip(self.generators, d["generators"], strict=True):
            g.set_state(gs)
        self.seeds = list(d["seeds"])
        nb = d["neighbours"]
        self.nlist.skin = float(nb["skin"])
        self.nlist.capacity = int(nb["capacity"])
        self.nlist.n_builds = int(nb["n_builds"])
        self.nlist.n_grows = int(nb["n_grows"])
        self.check_every = int(nb["check_every"])
        self._since_check = int(d["since_check"])
        self.rebuild_neighbours()
