"""Per-replica rebuilds of a batch's neighbour table: each replica is gridded alone, so
a build of some replicas gives their rows exactly as a build of all of them does; a
replica whose particles stayed keeps its list; checkpoints resume bit for bit."""

from __future__ import annotations

import dataclasses
import io
import math

import pytest
import torch
from test_step_table import BUILDS
from test_step_table import _build_form as _form

import torchrings as tr
from torchrings import ModelParams, neighbors
from torchrings.forces import same_ring_range
from torchrings.neighbors import VerletList
from torchrings.step_table import INDEX_MASK, compiled_step_pairs, step_pairs

SKIN = 0.6


def _whole_build(sim):
    """The step table a whole-batch eager search gives at the list positions."""
    s, nl = sim.state, sim.nlist
    fresh = VerletList(cutoff=nl.cutoff, skin=nl.skin, ring_size=nl.ring_size)
    fresh.build(nl.reference, s.system, s.n_systems)
    return step_pairs(fresh.pair_i, fresh.pair_j, fresh.pair_d2, fresh.pair_group,
                      fresh.n_particles, s.n_per_ring, s.types,
                      same_ring_range(sim.params) + nl.skin, sim.step_pairs.capacity)


def _mixed(N=40, pes=(1.0, 0.05, 1.0)):
    plist = [ModelParams(N=N, Pe=pe) for pe in pes]
    return plist, tr.init_state(plist[0], seed=1, replicas=len(plist))


@pytest.mark.parametrize("build", BUILDS)
def test_a_replica_built_alone_has_its_rows_of_the_batch(build):
    """Three replicas built together and each built alone, with one capacity: replica
    b's columns of the batch table are its table alone, indices shifted by b m and the
    sentinel by P - m. The replicas touch (each placed against the last), so a pair
    across two of them would be within range: none is listed."""
    p = ModelParams(N=40, Pe=0.4)
    st = tr.init_state(p, seed=4, replicas=3)
    x = st.positions + 0.05 * torch.randn(st.positions.shape, generator=torch.Generator()
                                          .manual_seed(0), dtype=st.dtype)
    width = float(x[:40, :, 0].max() - x[:40, :, 0].min())
    x = x + torch.tensor([width, 0.0], dtype=x.dtype) * torch.arange(3).repeat_interleave(
        40)[:, None, None].to(x.dtype)
    radius, same = p.cutoff + SKIN, same_ring_range(p) + SKIN
    with _form(build):
        batch = compiled_step_pairs(x, st.system, 3, st.types, radius, same, None,
                                    compile_runs=False)
        m, P = st.n_particles // 3, st.n_particles
        for b in range(3):
            one = st.replica(b)
            alone = compiled_step_pairs(x[b * 40:(b + 1) * 40], one.system, 1, one.types,
                                        radius, same, batch.capacity, adapt=False,
                                        compile_runs=False)
            assert alone.capacity == batch.capacity
            idx = alone.main & INDEX_MASK
            shifted = torch.where(idx == m, alone.main + (P - m), alone.main + b * m)
            assert torch.equal(batch.main[:, b * m:(b + 1) * m], shifted)
            assert int((alone.main & INDEX_MASK).lt(m).sum()) > 5 * m  # real neighbours


@pytest.mark.parametrize("build", BUILDS)
def test_partial_rebuilds_give_the_table_of_a_whole_build(build):
    """Replicas at Pe = 1, 0.05, 1: the slow one is rebuilt less often than the others,
    and after every build, partial or whole, the step table equals a whole-batch eager
    search at the list positions, bit for bit."""
    plist, st = _mixed()
    with _form(build):
        sim = tr.Simulation(plist, st, seed=3, skin=SKIN)
        partial, rebuilt = 0, [0, 0, 0]
        for _ in range(300):
            before = (sim.nlist.n_builds, sim.nlist.n_replica_builds)
            sim.step()
            if sim.nlist.n_builds == before[0]:
                continue
            rebuilt = [r + (a == 1) for r, a in zip(rebuilt, sim.nlist.age, strict=True)]
            partial += sim.nlist.n_replica_builds - before[1] < 3
            whole = _whole_build(sim)
            assert whole.capacity == sim.step_pairs.capacity
            for a, b in zip(whole.tensors(), sim.step_pairs.tensors(), strict=True):
                assert a.shape == b.shape and torch.equal(a, b)
            for d in sim.nlist.displacements(sim.state.positions):
                assert d <= 0.5 * SKIN  # every replica's list still holds its pairs
    assert partial >= 3
    assert rebuilt[1] < min(rebuilt[0], rebuilt[2])
    assert sim.nlist.n_replica_builds < 3 * sim.nlist.n_builds


def test_rebuild_along_zero_rebuilds_every_replica_together(monkeypatch):
    """``REBUILD_ALONG = 0`` is the whole-batch policy: every build rebuilds all
    replicas (their lists' ages stay equal); at the default a slow replica's list
    outlives the others' and it is rebuilt fewer times."""
    plist, st = _mixed(pes=(1.0, 0.05))
    counts = {}
    for along in (0.0, neighbors.REBUILD_ALONG):
        monkeypatch.setattr(neighbors, "REBUILD_ALONG", along)
        sim = tr.Simulation(plist, st, seed=3, skin=SKIN)
        sim.run(100)
        b0, r0 = sim.nlist.n_builds, sim.nlist.n_replica_builds
        for _ in range(300):
            sim.step()
            if along == 0.0:
                assert len(set(sim.nlist.age)) == 1
        counts[along] = (sim.nlist.n_builds - b0, sim.nlist.n_replica_builds - r0)
    whole, per = counts[0.0], counts[neighbors.REBUILD_ALONG]
    assert whole[1] == 2 * whole[0] >= 20
    assert per[1] < per[0] * 2 and per[1] < whole[1]


def test_checkpoint_between_partial_rebuilds_resumes_bitwise():
    """A checkpoint taken while the replicas' lists have different ages (built at
    different steps) resumes bit for bit, with the same later builds."""
    plist, st = _mixed()
    a = tr.Simulation(plist, st, seed=5, skin=SKIN)
    a.run(60)
    while len(set(a.nlist.age)) == 1:  # until the lists differ in age
        a.step()
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    a.run(150)
    b = tr.Simulation(plist, tr.init_state(plist[0], seed=9, replicas=3), seed=0, skin=SKIN)
    b.load_state_dict(torch.load(buf, weights_only=True))
    b.run(150)
    assert b.state.step == a.state.step
    assert torch.equal(a.state.positions, b.state.positions)
    assert torch.equal(a.state.theta, b.state.theta)
    assert a.nlist.age == b.nlist.age and a.nlist.n_builds == b.nlist.n_builds
    assert a.nlist.n_replica_builds == b.nlist.n_replica_builds


def test_sparse_checks_rebuild_per_replica_and_never_leave_the_skin():
    """``check_every > 1`` (the CUDA setting) with replicas moving at different speeds:
    partial rebuilds happen, no replica's particle leaves skin/2, and the trajectory is
    the dense-check run's (same physics: rebuild times differ, to rounding)."""
    plist, st = _mixed()
    st = st.to(dtype=torch.float64)
    dense = tr.Simulation(plist, st, seed=5, skin=SKIN)
    sparse = tr.Simulation(plist, st, seed=5, skin=SKIN, check_every=4)
    for _ in range(150):
        dense.step()
        sparse.step()
        for d in sparse.nlist.displacements(sparse.state.positions):
            assert d <= 0.5 * SKIN + 1e-12
    assert sparse.nlist.n_replica_builds < 3 * sparse.nlist.n_builds
    assert float((dense.state.positions - sparse.state.positions).abs().max()) < 1e-9


@pytest.mark.parametrize("check_every", [1, 4])
def test_a_blown_up_replica_that_is_not_the_first_stops_the_run(check_every):
    """A NaN in the last replica's positions raises ``Divergence`` within a few steps
    (dense and sparse checks), though the other replicas' displacements are finite."""
    plist, st = _mixed(N=20, pes=(0.4, 0.4))
    sim = tr.Simulation(plist, st, seed=1, skin=SKIN, check_every=check_every)
    sim.run(3)
    x = sim.state.positions.clone()
    x[25, 0, 0] = float("nan")
    sim.state = dataclasses.replace(sim.state, positions=x)
    with pytest.raises(tr.simulation.Divergence, match="not finite"):
        sim.run(2 * check_every + 2)


def test_rebuild_of_named_replicas_checks_them():
    """``rebuild_neighbors(replicas=...)`` takes ascending, distinct, existing replicas;
    anything else is a clear error naming the argument."""
    plist, st = _mixed()
    sim = tr.Simulation(plist, st, seed=1, skin=SKIN)
    sim.run(2)
    for bad in ([], [0, 0], [2, 0], [3], [-1]):
        with pytest.raises(ValueError, match="replicas = "):
            sim.rebuild_neighbors(replicas=bad)
    sim.rebuild_neighbors(replicas=[0, 2])
    whole = _whole_build(sim)
    assert all(torch.equal(a, b) for a, b in zip(whole.tensors(), sim.step_pairs.tensors(),
                                                 strict=True))


def test_when_most_replicas_are_due_the_nearly_due_come_along():
    """The policy's choice of replicas (``VerletList._due``) at a trigger: those past
    ``REBUILD_ALONG`` of the limit; when they are ``REBUILD_MOST`` of the batch, also
    those past ``REBUILD_MOST_ALONG`` of it, but never one that has hardly moved; all of
    them is None."""
    nl = VerletList(cutoff=1.0, skin=1.0, ring_size=10)
    half = 0.5
    along, low = neighbors.REBUILD_ALONG * half, neighbors.REBUILD_MOST_ALONG * half
    few = [1.01 * half] + [0.9 * along] * 15  # one due: it alone
    assert nl._due(few, half) == [0]
    n_most = math.ceil(neighbors.REBUILD_MOST * 16)
    most = [1.01 * half] + [1.05 * along] * (n_most - 1) + [1.05 * low] * 3
    most += [0.5 * low] * (16 - len(most))
    assert nl._due(most, half) == list(range(n_most + 3))
    under = most[:]
    under[n_most - 1] = 0.9 * along  # one fewer past REBUILD_ALONG: no others along
    assert nl._due(under, half) == list(range(n_most - 1))
    assert nl._due([1.01 * half] + [1.05 * low] * 15, half) == [0]
    assert nl._due([1.01 * half] + [1.05 * along] * 15, half) is None
