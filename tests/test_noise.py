"""The rotational noise drawn ahead (:class:`torchrings.noise.RingNoise`): the same
numbers as ``torch.randn`` step by step, generator states for checkpoints where
step-by-step drawing leaves them, and runs that resume bit for bit from mid-block."""

from __future__ import annotations

import io

import pytest
import torch

import torchrings as tr
from torchrings import native, noise
from torchrings.noise import RingNoise


def _need_c_noise() -> None:
    if not (native.load() and native.normals_active(torch.device("cpu"))):
        pytest.skip("the C noise is off (no C compiler)")


def _gens(B: int, seed: int = 3) -> list[torch.Generator]:
    return [torch.Generator().manual_seed(seed + b) for b in range(B)]


def _randn(gens: list[torch.Generator], n: int) -> torch.Tensor:
    return torch.cat([torch.randn(n, generator=g, dtype=torch.float64) for g in gens])


@pytest.mark.parametrize("n", [16, 37, 48, 7])
def test_drawn_ahead_noise_is_randn_step_by_step(n):
    """Over 2.5 blocks, with the dtype switched midway, each draw equals the float64
    ``randn`` of every generator in turn (cast), bit for bit; n = 7 (< 16) draws each
    step as it comes."""
    _need_c_noise()
    mine, ref = RingNoise(_gens(3), n), _gens(3)
    steps = 2 * noise.NOISE_STEPS + noise.NOISE_STEPS // 2
    for t in range(steps):
        dtype = torch.float32 if t % noise.NOISE_STEPS < 5 else torch.float64
        got, want = mine.draw(torch.device("cpu"), dtype), _randn(ref, n).to(dtype)
        assert got.dtype == dtype and got.shape == (3 * n,)
        assert torch.equal(got, want), t
        assert mine.ahead == (0 if n < 16 else (-(t + 1)) % noise.NOISE_STEPS)


def test_states_are_where_step_by_step_drawing_leaves_the_generators():
    """Mid-block, :meth:`states` equals the states of generators drawn one step at a
    time, though the generators themselves are ahead (and keeps them so);
    :meth:`set_states` drops the steps drawn ahead and the next draws continue the
    step-by-step sequence."""
    _need_c_noise()
    cpu = torch.device("cpu")
    mine, ref = RingNoise(_gens(2), 40), _gens(2)
    for _ in range(5):
        mine.draw(cpu, torch.float64)
        _randn(ref, 40)
    assert mine.ahead == noise.NOISE_STEPS - 5
    assert not all(torch.equal(g.get_state(), r.get_state())  # the generators are ahead
                   for g, r in zip(mine._generators, ref, strict=True))
    states = mine.states()
    assert mine.ahead == noise.NOISE_STEPS - 5
    assert all(torch.equal(s, r.get_state()) for s, r in zip(states, ref, strict=True))
    other = RingNoise(_gens(2, seed=50), 40)
    other.draw(cpu, torch.float64)
    other.set_states(states)
    assert other.ahead == 0
    for _ in range(noise.NOISE_STEPS + 3):
        assert torch.equal(other.draw(cpu, torch.float64), _randn(ref, 40))


def test_a_large_system_draws_fewer_steps_ahead(monkeypatch):
    """At most :data:`NOISE_VALUES` normals are held: 3 x 100 rings with room for 1000
    draw 3 steps at once, with room for 100, one."""
    _need_c_noise()
    monkeypatch.setattr(noise, "NOISE_VALUES", 1000)
    mine = RingNoise(_gens(3), 100)
    mine.draw(torch.device("cpu"), torch.float32)
    assert mine.ahead == 2
    monkeypatch.setattr(noise, "NOISE_VALUES", 100)
    mine = RingNoise(_gens(3), 100)
    mine.draw(torch.device("cpu"), torch.float32)
    assert mine.ahead == 0


@pytest.mark.parametrize("stop", [3, noise.NOISE_STEPS])
def test_a_run_checkpointed_mid_block_resumes_bit_for_bit(monkeypatch, stop):
    """Two replicas of 20 rings: a checkpoint taken 3 steps into a block (and at its
    end) holds the generator states of a run that draws step by step
    (``NOISE_STEPS = 1``), and resumes bit for bit, the noise drawn ahead again."""
    _need_c_noise()
    p = tr.ModelParams(N=20, Pe=0.4)
    st = tr.init_state(p, seed=2, replicas=2)
    a = tr.Simulation(p, st, seed=4)
    a.run(stop)
    assert a.noise.ahead == noise.NOISE_STEPS - stop
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    a.run(25)
    with monkeypatch.context() as m:
        m.setattr(noise, "NOISE_STEPS", 1)
        plain = tr.Simulation(p, st, seed=4)
        plain.run(stop)
        saved = torch.load(io.BytesIO(buf.getvalue()), weights_only=True)
        assert all(torch.equal(x, y) for x, y in zip(saved["generators"],
                                                     plain.state_dict()["generators"],
                                                     strict=True))
    buf.seek(0)
    b = tr.Simulation(p, tr.init_state(p, seed=9, replicas=2), seed=0)
    b.load_state_dict(torch.load(buf, weights_only=True))
    b.run(25)
    assert b.state.step == a.state.step
    assert torch.equal(a.state.positions, b.state.positions)
    assert torch.equal(a.state.theta, b.state.theta)


def test_setting_the_generators_restarts_the_noise_from_them():
    """``sim.generators = ...`` (fresh generators) drops the noise drawn ahead from the
    old ones: the next step's noise is the new generators' first draw."""
    _need_c_noise()
    p = tr.ModelParams(N=20, Pe=0.4)
    sim = tr.Simulation(p, tr.init_state(p, seed=2), seed=4)
    sim.run(2)
    assert sim.noise.ahead > 0
    sim.generators = _gens(1, seed=11)
    want = _randn(_gens(1, seed=11), 20).to(sim.state.dtype)
    assert torch.equal(sim._noise(), want)


def test_generators_read_mid_block_are_the_runs_and_changes_to_them_hold():
    """Reading ``sim.generators`` mid-block puts them where step-by-step drawing leaves
    them: their states are a step-by-step run's, and reseeding one of them in place, or
    replacing one in the list, is the next step's noise."""
    _need_c_noise()
    p = tr.ModelParams(N=20, Pe=0.4)
    sim = tr.Simulation(p, tr.init_state(p, seed=2, replicas=3), seed=4)
    sim.run(3)
    assert sim.noise.ahead > 0
    ref = _gens(3, seed=4)
    for _ in range(3):
        _randn(ref, 20)
    assert all(torch.equal(g.get_state(), r.get_state())
               for g, r in zip(sim.generators, ref, strict=True))
    sim.generators[0].manual_seed(99)
    sim.generators[2] = torch.Generator().manual_seed(98)
    ref[0].manual_seed(99)
    ref[2].manual_seed(98)
    assert torch.equal(sim._noise(), _randn(ref, 20).to(sim.state.dtype))
