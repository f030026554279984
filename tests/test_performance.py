"""The fast paths of the step: the narrow step table, the compiled step, batched replicas
and their checkpoints. No timing here (that is ``python -m torchrings.bench``)."""

from __future__ import annotations

import io

import pytest
import torch

import torchrings as tr
from torchrings import ModelParams
from torchrings.kernels import step_force
from torchrings.step_table import step_pairs


def _sim(params, state, **kw):
    return tr.Simulation(params, state, **kw)


def test_step_force_equals_public_forces_with_overflow():
    """The step's table (narrow main part + overflow columns, same-ring pairs beyond
    sigma + skin dropped) gives the same total force as ``tr.forces`` on the padded
    table, also when most neighbours sit in the overflow columns (K0 forced to 1)."""
    p = ModelParams(N=60, Lambda=10.0)
    sim = _sim(p, tr.init_state(p, seed=3), seed=3)
    sim.run(40)  # a deformed, dense configuration
    s = sim.state
    sim.rebuild_neighbors()
    want = tr.forces(s, p)
    nl = sim.nlist
    nl.ensure_pairs()  # the table may have been built without the list's own search
    for cap in (None, (1, 1, 16), (1, 2, 16, 1, 16)):  # one and two overflow levels
        sp = step_pairs(nl.pair_i, nl.pair_j, nl.pair_d2, nl.pair_group, nl.n_particles,
                        p.n, s.types, p.sigma + nl.skin, cap, adapt=False)
        if cap is not None:
            assert sp.capacity[0] == 1 and sp.capacity[2] > 16  # overflow really used
            assert len(sp.levels) == (len(cap) - 1) // 2 and sp.capacity[-1] > 16
        for block in (0, 7, 256):
            arg = sp.tensors() if block == 0 else sp.prepare_eager(block, p.eps_adh, s.dtype)
            got = step_force(s.positions, arg, sim._lam_rows, sim._k)
            assert float((got - want).abs().max()) < 1e-12 * float(want.abs().max())


def test_step_capacity_only_grows_and_resumes():
    p = ModelParams(N=40)
    sim = _sim(p, tr.init_state(p, seed=0), seed=0)
    sim.run(5)
    cap0 = sim.step_pairs.capacity
    d = sim.state_dict()
    d["state"]["positions"] = d["state"]["positions"] * 0.8  # compressed: more neighbours
    sim.load_state_dict(d)  # the list comes back at its saved positions ...
    assert sim.step_pairs.capacity == cap0
    sim.step()  # ... and is rebuilt for the compressed state at the first step
    cap1 = sim.step_pairs.capacity
    # K0 only grows; between changes of K0 the overflow shape only grows
    assert cap1[0] > cap0[0] or (cap1[1] >= cap0[1] and cap1[2] >= cap0[2])
    assert cap1 != cap0
    d = sim.state_dict()
    other = _sim(p, tr.init_state(p, seed=5), seed=1)
    other.load_state_dict(torch.load(_roundtrip(d), weights_only=True))
    assert other.step_pairs.capacity == sim.step_pairs.capacity


def _roundtrip(d) -> io.BytesIO:
    buf = io.BytesIO()
    torch.save(d, buf)
    buf.seek(0)
    return buf


def test_checkpoint_keeps_the_table_layout_and_an_older_one_chooses_it_afresh():
    """A checkpoint resumes with its step table (same capacity, same slots: bit for bit);
    one written before the two-level table (no ``step_table`` version, a one-level
    capacity) has its layout chosen afresh, as a fresh run would."""
    from torchrings.step_table import choose_capacity

    p = ModelParams(N=60, Lambda=10.0)
    sim = _sim(p, tr.init_state(p, seed=3), seed=3)
    sim.run(40)
    d = sim.state_dict()
    assert d["neighbours"]["step_table"] == 2
    a = _sim(p, tr.init_state(p, seed=0), seed=0)
    a.load_state_dict(torch.load(_roundtrip(d), weights_only=True))
    assert a.step_pairs.capacity == sim.step_pairs.capacity
    for x, y in zip(a.step_pairs.tensors(), sim.step_pairs.tensors(), strict=True):
        assert torch.equal(x, y)
    P = sim.state.positions.shape[0] * p.n
    counts = (sim.step_pairs.pair_data().table < P).sum(1)
    fresh = choose_capacity(counts, None)
    wider = list(sim.step_pairs.capacity)
    wider[-1] += 64  # more overflow columns than needed: a layout the build keeps ...
    d["neighbours"]["step_capacity"] = wider
    c = _sim(p, tr.init_state(p, seed=0), seed=0)
    c.load_state_dict(torch.load(_roundtrip(d), weights_only=True))
    assert list(c.step_pairs.capacity) == wider
    del d["neighbours"]["step_table"]  # ... unless the checkpoint predates the version
    b = _sim(p, tr.init_state(p, seed=0), seed=0)
    b.load_state_dict(torch.load(_roundtrip(d), weights_only=True))
    assert b.step_pairs.capacity == fresh != tuple(wider)


def test_batched_replicas_equal_single_runs_per_replica_params():
    """Replicas with their own Pe and Lambda, run together, equal each system run alone
    with the same seed (float64; only the summation order of padded rows differs)."""
    plist = [ModelParams(N=25, Pe=pe, Lambda=lam) for pe, lam in ((0.4, 10.0), (1.0, 0.1),
                                                                  (0.2, 1.0), (0.6, 10.0))]
    B = len(plist)
    batch = tr.init_state(plist[0], seed=7, replicas=B)
    sim = _sim(plist, batch, seed=30)
    sim.run(80)
    for b, p in enumerate(plist):
        one = _sim(p, tr.init_state(p, seed=7 + b), seed=30 + b)
        one.run(80)
        rep = sim.state.replica(b)
        assert torch.equal(rep.theta, one.state.theta)
        assert float((rep.positions - one.state.positions).abs().max()) < 1e-9


def test_batched_checkpoint_continuation_bitwise():
    p = ModelParams(N=30, Lambda=10.0)
    B = 3
    a = _sim(p, tr.init_state(p, seed=1, replicas=B), seed=4)
    a.run(45)
    buf = _roundtrip(a.state_dict())
    a.run(75)
    b = _sim(p, tr.init_state(p, seed=9, replicas=B), seed=0)  # different everything
    b.load_state_dict(torch.load(buf, weights_only=True))
    b.run(75)
    assert b.state.step == a.state.step == 120
    assert torch.equal(a.state.positions, b.state.positions)
    assert torch.equal(a.state.theta, b.state.theta)
    assert a.nlist.n_builds >= 5  # the continuation crossed several rebuilds


def test_sparse_checks_follow_the_dense_run():
    """``check_every > 1`` (the CUDA setting: one host sync per check) gives the same
    trajectory as checking every step up to the rebuild times: same physics, and it
    never lets a particle leave skin/2 unnoticed."""
    p = ModelParams(N=30, Lambda=10.0, Pe=0.2)
    s = tr.init_state(p, seed=2)
    dense = _sim(p, s, seed=5, skin=1.0)
    sparse = _sim(p, s, seed=5, skin=1.0, check_every=4)
    for _ in range(60):
        sparse.step()
        dense.step()
        disp = float(sparse.nlist.max_displacement(sparse.state.positions))
        assert disp <= 0.5 * sparse.nlist.skin + 1e-12
    diff = float((dense.state.positions - sparse.state.positions).abs().max())
    assert diff < 1e-9


def _compiled_available() -> bool:
    try:
        import torch._inductor  # noqa: F401
    except Exception:  # pragma: no cover
        return False
    return True


@pytest.mark.skipif(not _compiled_available(), reason="torch.compile unavailable")
def test_compiled_equals_eager_and_compiles_once_per_shape():
    from torch._dynamo.utils import counters

    p = ModelParams(N=40, Lambda=10.0)
    s = tr.init_state(p, seed=6)
    eager = _sim(p, s, seed=2)
    comp = _sim(p, s, seed=2, compile=True)
    for _ in range(25):
        eager.step()
        comp.step()
    diff = float((eager.state.positions - comp.state.positions).abs().max())
    assert diff < 1e-9, diff  # float64: fused arithmetic differs only in rounding
    assert torch.equal(eager.state.theta, comp.state.theta)
    # a resumed simulation in the same process reuses the compiled code
    graphs = counters["stats"]["unique_graphs"]
    again = _sim(p, tr.init_state(p, seed=1), seed=0, compile=True)
    again.load_state_dict(torch.load(_roundtrip(comp.state_dict()), weights_only=True))
    comp.run(10)
    again.run(10)
    assert counters["stats"]["unique_graphs"] == graphs
    assert torch.equal(comp.state.positions, again.state.positions)


@pytest.mark.skipif(not _compiled_available(), reason="torch.compile unavailable")
def test_simulation_energy_terms_compiled_and_eager_equal_the_public_energies():
    """What the runner logs (``Simulation.energy_terms``, compiled with the step) equals
    ``tr.energy_terms`` on a fresh full neighbour search, term by term, on a dense
    deformed state; the eager simulation's equals it on the same pairs (to rounding: the
    pair energies are summed on the step table in its own layout)."""
    p = ModelParams(N=40, Lambda=10.0)
    comp = _sim(p, tr.init_state(p, seed=6), seed=2, compile=True)
    comp.run(25)
    want = tr.energy_terms(comp.state, p)  # its own search, no skin reuse
    got = comp.energy_terms()
    assert set(got) == set(want) == {"perimeter", "area", "core", "adhesion", "wall"}
    for k in want:
        assert float(want[k]) > 0, k  # every term is active in this state
        assert float(got[k]) == pytest.approx(float(want[k]), rel=1e-12), k
    eager = _sim(p, comp.state, seed=2)
    eager.rebuild_neighbors()
    same = tr.energy_terms(eager.state, p, pairs=eager.pairs)
    eager_terms = eager.energy_terms()
    assert set(eager_terms) == set(same)
    for k in same:
        assert float(eager_terms[k]) == pytest.approx(float(same[k]), rel=1e-12), k


@pytest.mark.parametrize("compile", [False, True])
def test_record_energies_of_a_new_pair_term_come_from_the_registry(monkeypatch, compile):
    """A pair term added to the registry (here a soft overlap energy) is in what the
    runner logs, from its own energy on the step table's padded pairs, equal to the
    registry's sum on those pairs; the table form still gives core and adhesion."""
    if compile and not _compiled_available():
        pytest.skip("torch.compile unavailable")
    import importlib

    forces = importlib.import_module("torchrings.forces")  # tr.forces is the function

    def soft_energy(g):
        r = g.distances
        return (torch.where(g.pairs.other & (r <= g.c.sigma), (g.c.sigma - r) ** 2, 0.0)
                .sum())

    soft = forces.Term("soft", ("sigma",), lambda g: torch.zeros_like(g.x), soft_energy,
                       pair_range="sigma")
    monkeypatch.setattr(forces, "TERMS", (*forces.TERMS, soft))
    if compile:
        torch._dynamo.reset()  # the compiled record energies read the registry anew
    p = ModelParams(N=40, Lambda=10.0)
    sim = _sim(p, tr.init_state(p, seed=6), seed=2, compile=compile)
    sim.run(25)
    got = sim.energy_terms()
    want = forces.compute_energy_terms(sim.state.positions, sim.pairs, sim.coeffs,
                                       sim.state.types, sim.state.system)
    assert set(got) == set(want) == {"perimeter", "area", "core", "adhesion", "wall", "soft"}
    assert float(want["soft"]) > 0
    for k in want:
        assert float(got[k]) == pytest.approx(float(want[k]), rel=1e-12), k
    monkeypatch.undo()
    if compile:
        torch._dynamo.reset()


@pytest.mark.skipif(not _compiled_available(), reason="torch.compile unavailable")
def test_compiled_record_energies_are_one_graph():
    """The runner's compiled energies trace as one graph, with the step table's pairs
    derived inside it: ``functools.cached_property`` (a lock on Python < 3.12) split
    them into five graphs with eager code between them."""
    from torchrings.simulation import _table_energy_terms

    p = ModelParams(N=40, Lambda=10.0)
    sim = _sim(p, tr.init_state(p, seed=6), seed=2, compile=True)
    sim.run(3)
    s = sim.state
    explained = torch._dynamo.explain(_table_energy_terms)(
        s.positions, sim.step_pairs.tensors(), sim.coeffs, s.types, s.system)
    assert (explained.graph_count, explained.graph_break_count) == (1, 0)


def test_adaptive_skin_rule_follows_the_measured_list_life(monkeypatch):
    """Every SKIN_WINDOW lists the skin becomes skin (target / mean life)^(1/4), rounded
    to SKIN_QUANTUM, within its range, and only when that moves it by more than the
    hysteresis (twice as much to reverse its last move); it changes at most
    SKIN_CHANGES_MAX times, and its range holds the first skin."""
    from torchrings import neighbors
    from torchrings.neighbors import SKIN_CHANGES_MAX, SKIN_WINDOW, VerletList

    early = VerletList(cutoff=1.5, skin=1.0, ring_size=10, target_steps=20)
    for _ in range(4 * SKIN_WINDOW):  # lists of 40 steps: the window is too short in steps
        early.age = 40
        early._adapt_skin()
    assert 4 * SKIN_WINDOW * 40 < neighbors.SKIN_WINDOW_STEPS and early.skin == 1.0
    monkeypatch.setattr(neighbors, "SKIN_WINDOW_STEPS", 0)  # the rule by lists alone
    nl = VerletList(cutoff=1.5, skin=1.0, ring_size=10, target_steps=20,
                    skin_range=(0.2, 2.0))

    def retire(life):
        for _ in range(SKIN_WINDOW):
            nl.age = life
            nl._adapt_skin()

    nl.age = 320
    for _ in range(SKIN_WINDOW - 1):
        nl._adapt_skin()
    assert nl.skin == 1.0  # not before a full window
    nl._adapt_skin()
    assert nl.skin == 0.5  # 1.0 * (20 / 320)^(1/4)
    retire(27)  # factor 0.93: within the hysteresis
    assert nl.skin == 0.5
    retire(23)  # factor 0.966
    assert nl.skin == 0.5
    retire(14)  # factor 1.093: up, against the last move, needs more than 1.2
    assert nl.skin == 0.5
    retire(9)  # factor 1.221: 0.61, rounded to 0.6
    assert nl.skin == 0.6 and nl.window[2] == 1
    retire(1)  # factor 2.11: 1.27, rounded to 1.25
    assert nl.skin == 1.25
    retire(1)  # 2.64, clipped to the range
    assert nl.skin == 2.0
    changes = nl.window[3]
    assert changes == 4  # 1.0 -> 0.5 -> 0.6 -> 1.25 -> 2.0
    for k in range(20):  # alternate slow and fast windows: the changes are capped
        retire(10_000 if k % 2 == 0 else 1)
    assert nl.window[3] == SKIN_CHANGES_MAX
    capped = nl.skin
    retire(10_000)
    assert nl.skin == capped
    wide = VerletList(cutoff=1.5, skin=3.0, ring_size=10, target_steps=20,
                      skin_range=(0.2, 2.0))
    for _ in range(SKIN_WINDOW):  # lists that die fast: grow, never clip down to 2.0
        wide.age = 1
        wide._adapt_skin()
    assert wide.skin == 3.0 and wide.skin_range == (0.2, 3.0)
    fixed = VerletList(cutoff=1.5, skin=1.0, ring_size=10)
    for _ in range(3 * SKIN_WINDOW):
        fixed.age = 500
        fixed._adapt_skin()
    assert fixed.skin == 1.0
    with pytest.raises(ValueError, match="skin_steps"):
        VerletList(cutoff=1.5, skin=1.0, ring_size=10, target_steps=-1)


def test_adaptive_skin_shrinks_keeps_every_pair_and_resumes_bitwise(monkeypatch):
    """A slow system (Pe = 0.05) with ``skin_steps``: the skin shrinks from 1.0, the
    table is chosen afresh for it (K0 shrinks), every pair within the interaction range
    stays in the step's table through the changes (the forces equal those of a fresh
    search at every step checked), and a checkpoint taken after a change resumes bit
    for bit, the skin's window included."""
    from torchrings import neighbors

    monkeypatch.setattr(neighbors, "SKIN_WINDOW_STEPS", 100)  # a short run adapts
    p = ModelParams(N=40, Lambda=10.0, Pe=0.05)
    s = tr.init_state(p, seed=2)
    a = _sim(p, s, seed=5, skin=1.0, skin_steps=10)
    a.run(60)
    cap_wide = a.step_pairs.capacity
    checked = 0
    for k in range(900):
        a.step()
        if k % 50 == 0:
            want = tr.forces(a.state, p)  # its own search of the pairs
            got = step_force(a.state.positions, a.step_pairs, a._lam_rows, a._k)
            assert float((got - want).abs().max()) < 1e-12 * float(want.abs().max())
            checked += 1
    assert a.nlist.skin <= 0.5  # it shrank, twice (1.0 -> 0.85 -> 0.5)
    assert a.step_pairs.capacity[0] < cap_wide[0]  # the thinner list has a narrower table
    buf = _roundtrip(a.state_dict())
    skin_then, window_then = a.nlist.skin, list(a.nlist.window)
    a.run(600)
    assert a.nlist.skin < skin_then  # the continuation crosses a change of the skin
    b = _sim(p, tr.init_state(p, seed=9), seed=0, skin=1.0, skin_steps=10)
    b.load_state_dict(torch.load(buf, weights_only=True))
    assert b.nlist.skin == skin_then and b.nlist.window == window_then
    b.run(600)
    assert torch.equal(a.state.positions, b.state.positions)
    assert a.nlist.skin == b.nlist.skin and a.nlist.window == b.nlist.window
    # the fixed-skin run of the same start never changes its skin
    c = _sim(p, s, seed=5, skin=1.0)
    c.run(300)
    assert c.nlist.skin == 1.0
    # sparse checks (the CUDA setting) adapt the same way and never let a particle
    # leave skin/2 of the list in use unnoticed
    d = _sim(p, s, seed=5, skin=1.0, skin_steps=10, check_every=4)
    for _ in range(960):
        d.step()
        disp = float(d.nlist.max_displacement(d.state.positions))
        assert disp <= 0.5 * d.nlist.skin + 1e-12
    assert d.nlist.skin < 1.0  # it adapted
