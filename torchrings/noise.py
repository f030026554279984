"""The rotational noise of the step: one standard normal per ring per step (``xi_j`` of
MODEL.md's integrator, ``theta_j += sqrt(2 D_R dt) xi_j``), from each replica's own
generator, so that a replica of a batch draws what a run of it alone draws.

:class:`RingNoise` gives each step its draw. On the CPU (where :func:`native.normals`
draws ``torch.randn``'s numbers bit for bit) it draws the noise of several steps ahead,
one call per generator for all of them: a call costs about 3 us besides its draws,
which a batch of 16 replicas paid every step (the noise of 16 x 500 rings took 248 us a
step drawn step by step, 199 drawn ahead; of 8000 rings 198 and 179:
``benchmarks/issue19/noise_ahead_ab.py``, sixteenth session). Elsewhere (CUDA; rings of
fewer than 16 per replica, where ``randn`` uses another algorithm) it draws each step's
noise when asked, with ``torch.randn``.

Drawing ahead changes no number: a replica's generator gives the same uniforms whether
they are drawn step by step or together. What it changes is where the generators stand
between draws, so the generators' states for a checkpoint come from :meth:`states`
(where step-by-step drawing would leave them), never from the generators themselves.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from . import native

#: Steps of noise drawn at once on the CPU, at most.
NOISE_STEPS = 16
#: ... and at most this many normals held (so a very large system draws fewer steps; its
#: calls cost little beside its draws): 2 MiB of float64. With 1 << 20 the bench's 10^5
#: rings peaked at 695 MiB against 655 before the noise was drawn ahead.
NOISE_VALUES = 1 << 18


class RingNoise:
    """The per-step noise of ``n`` rings in each of the replicas of ``generators``.

    Attributes:
        generators: one ``torch.Generator`` per replica. Reading them first puts them
            where step-by-step drawing leaves them (:meth:`sync`), so their states and
            any change made to them or to the list hold for the next draw; setting them
            drops the noise drawn ahead.
        n: rings per replica.
    """

    def __init__(self, generators: Sequence[torch.Generator], n: int) -> None:
        self.n = int(n)
        self.generators = generators

    @property
    def generators(self) -> list[torch.Generator]:
        self.sync()
        return self._generators

    @generators.setter
    def generators(self, generators: Sequence[torch.Generator]) -> None:
        self._generators = list(generators)
        self._drop()

    def _drop(self) -> None:
        self._ahead: torch.Tensor | None = None  # (steps, B n) float64, drawn ahead
        self._cast: torch.Tensor | None = None  # the same in the last dtype asked for
        self._used = 0  # steps of _ahead given out
        self._anchor: list[torch.Tensor] = []  # the generators' states before _ahead

    @property
    def ahead(self) -> int:
        """How many steps the generators have been drawn beyond the steps given out."""
        return 0 if self._ahead is None else self._ahead.shape[0] - self._used

    def _steps_ahead(self, device: torch.device) -> int:
        """Steps to draw at once on ``device`` (1: each step when asked)."""
        if self.n < 16 or not native.normals_active(device):
            return 1
        return max(1, min(NOISE_STEPS, NOISE_VALUES // (self.n * len(self._generators))))

    def draw(self, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
        """The next step's ``(B n,)`` standard normals in ``dtype`` (drawn in float64,
        then cast: float32 and float64 runs of one seed see the same noise, to float32
        rounding). Drawn ahead, it is a view into the steps drawn together: clone it to
        keep it."""
        if self._ahead is not None and self._used < self._ahead.shape[0]:
            return self._take(dtype)
        steps = self._steps_ahead(device)
        if steps == 1:
            self._drop()
            if native.normals_active(device):
                return native.normals(self._generators, self.n, dtype)
            draws = [torch.randn(self.n, generator=g, device=device, dtype=torch.float64)
                     for g in self._generators]
            xi = draws[0] if len(draws) == 1 else torch.cat(draws)
            return xi if dtype == torch.float64 else xi.to(dtype)
        self._anchor = [g.get_state() for g in self._generators]
        self._ahead = native.normals(self._generators, self.n, torch.float64, steps)
        self._cast, self._used = None, 0
        return self._take(dtype)

    def _take(self, dtype: torch.dtype) -> torch.Tensor:
        ahead = self._ahead
        if dtype != torch.float64:
            if self._cast is None or self._cast.dtype != dtype:
                self._cast = ahead.to(dtype)
            ahead = self._cast
        self._used += 1
        return ahead[self._used - 1]

    def states(self) -> list[torch.Tensor]:
        """Each generator's state where drawing step by step would leave it (what a
        checkpoint keeps): the generators themselves when nothing is drawn ahead, else
        their states before the steps drawn ahead, advanced by the steps given out."""
        if not self.ahead:
            return [g.get_state() for g in self._generators]
        drawn = self._used * native.normals_stride(self.n)  # the uniforms given out
        out = []
        for state in self._anchor:
            g = torch.Generator()
            g.set_state(state)
            torch.empty(drawn, dtype=torch.float64).uniform_(generator=g)
            out.append(g.get_state())
        return out

    def sync(self) -> None:
        """Put the generators where step-by-step drawing leaves them and drop the noise
        drawn ahead (the next draw draws it again, the same numbers)."""
        if self.ahead:
            self.set_states(self.states())

    def set_states(self, states: Sequence[torch.Tensor]) -> None:
        """Put each generator at ``states`` (from :meth:`states`), dropping the noise
        drawn ahead."""
        for g, s in zip(self._generators, states, strict=True):
            g.set_state(s)
        self._drop()
