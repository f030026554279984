"""The compiled build of the step table (``torchrings.step_table``) against the eager
build (``neighbor_pairs`` + ``step_pairs``): the same table, bit for bit."""

from __future__ import annotations

import contextlib

import pytest
import torch

import torchrings as tr
from torchrings import ModelParams, compile_options, native
from torchrings.neighbors import VerletList, cell_runs
from torchrings.step_table import (
    INDEX_MASK,
    _popcount,
    best_layout,
    choose_capacity,
    compiled_step_pairs,
    layout_cost,
    level_shapes,
    run_length,
    step_pairs,
    word_dtype,
)

SKIN = 1.0


def _eager(state, params, capacity=None):
    nl = VerletList(cutoff=params.cutoff, skin=SKIN, ring_size=params.n)
    nl.build(state.positions, state.system, state.n_systems)
    sp = step_pairs(nl.pair_i, nl.pair_j, nl.pair_d2, nl.pair_group, nl.n_particles,
                    params.n, state.types, params.sigma + SKIN, capacity,
                    adapt=capacity is None)
    return sp, nl


#: The compiled build's two forms: its passes in C (``torchrings.native``, where this CPU
#: runs them) and compiled torch.
BUILDS = ["native", "torch"]


def _build_form(build: str):
    """A context in which :func:`compiled_step_pairs` runs the ``build`` form."""
    if build == "torch":
        return native.disabled()
    if not native.load():
        pytest.skip("native table build unavailable")
    return contextlib.nullcontext()


def _compiled(state, params, capacity=None, build="torch"):
    """The compiled build; a given ``capacity`` keeps its layout (``adapt=False``)."""
    nl = VerletList(cutoff=params.cutoff, skin=SKIN, ring_size=params.n)
    with _build_form(build):
        assert native.build_active(state.positions) == (build == "native")
        return compiled_step_pairs(state.positions, state.system, state.n_systems,
                                   state.types, nl.radius, params.sigma + SKIN, capacity,
                                   adapt=capacity is None)


def _assert_same(a, b):
    assert a.capacity == b.capacity
    for x, y in zip(a.tensors(), b.tensors(), strict=True):
        assert x.shape == y.shape and torch.equal(x, y)


@pytest.mark.parametrize("dtype", [torch.int32, torch.int64])
def test_popcount_counts_bits(dtype):
    top = 30 if dtype == torch.int32 else 62
    vals = [0, 1, 2, 3, 0b1011, (1 << top) - 1, 1 << (top - 1), 0x2AAAAAAA]
    x = torch.tensor(vals, dtype=dtype)
    assert _popcount(x).tolist() == [bin(v).count("1") for v in vals]


def test_run_length_rounds_and_refuses_overlong_runs():
    assert run_length(torch.tensor([[3, 13]])) == 16
    assert run_length(torch.tensor([[0]])) == 4
    assert run_length(torch.tensor([[62]])) == 62
    assert run_length(torch.tensor([[63]])) is None
    assert word_dtype(30) == torch.int32 and word_dtype(31) == torch.int64


def test_best_layout_is_the_first_least_cost_of_every_layout():
    """:func:`best_layout` (every cost at once) picks the layout a loop over all layouts
    picks (the first of least :func:`layout_cost`, one-level layouts first), on 300
    random count histograms (Poisson, long tails, one or two values, none), for one and
    two levels and both growths; and it is not a trivial choice (layouts of one and two
    levels, several K0)."""
    g = torch.Generator().manual_seed(4)
    picked = set()
    for trial in range(300):
        P = int(torch.randint(1, 4000, (1,), generator=g))
        counts = torch.poisson(torch.full((P,), float(torch.rand(1, generator=g)) * 30),
                               generator=g).to(torch.int64)
        if trial % 5 == 0:  # a few crowded particles: a long tail
            counts[:int(torch.randint(0, 6, (1,), generator=g))] += 40
        if trial % 7 == 0:
            counts = torch.full((P,), trial % 4, dtype=torch.int64)
        hist = torch.bincount(counts, minlength=1).tolist()
        kmax = len(hist) - 1
        above = [sum(hist[k + 1:]) for k in range(kmax + 1)] + [0]
        for levels in (1, 2):
            layouts = [(k0,) for k0 in range(1, max(kmax, 1) + 1)]
            if levels == 2:
                layouts += [(a, b) for a in range(1, kmax) for b in range(1, kmax - a)]
            for growth in (1.0, 1.5):
                want = min(layouts, key=lambda lay, g=growth: layout_cost(lay, P, above, g))
                assert best_layout(P, above, growth, levels) == want, (trial, levels)
                picked.add(want)
    assert any(len(lay) == 2 for lay in picked) and len({lay[0] for lay in picked}) > 5


@pytest.mark.parametrize("build", BUILDS)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_equals_eager_build_on_a_running_dense_system(build, dtype):
    """After 60 steps of a 120-ring system (deformed rings, overlaps, the wall): the same
    slots in the same order, the same overflow columns, the same capacities; also with a
    forced tiny main part (almost everything in the overflow). Both forms of the
    compiled build, in both precisions."""
    p = ModelParams(N=120, Lambda=10.0)
    sim = tr.Simulation(p, tr.init_state(p, seed=4, dtype=dtype), seed=4)
    sim.run(60)
    s = sim.state
    want, nl = _eager(s, p)
    assert nl.counts.max() > want.capacity[0]  # the overflow part is used
    _assert_same(_compiled(s, p, build=build), want)
    for forced in ((2, 4, 16), (2, 2, 16, 3, 16)):  # one level, two levels
        tiny = _eager(s, p, forced)[0]
        assert tiny.capacity[0] == 2 and len(tiny.levels) == (len(forced) - 1) // 2
        assert int(((tiny.levels[-1].table & INDEX_MASK) < tiny.main.shape[1]).sum()) > 0
        _assert_same(_compiled(s, p, forced, build), tiny)


def test_choose_capacity_splits_a_long_tail_into_two_levels():
    """A settled N = 10^4 state's neighbour counts (most 5-10, a tail to 19): two
    overflow levels with fewer slots than one; the layout stays while its cost is near
    the best; a longer tail widens only the last level; a narrow histogram keeps one."""
    hist = [85, 66, 302, 1108, 3765, 8191, 15214, 22077, 17474, 13602, 7922, 4168, 2747,
            1792, 916, 403, 108, 42, 13, 5]
    counts = torch.repeat_interleave(torch.arange(len(hist)), torch.tensor(hist))

    def slots(cap):
        return cap[0] * counts.numel() + sum(K * Q for _, K, Q in level_shapes(cap))

    one = choose_capacity(counts, None, max_levels=1)
    two = choose_capacity(counts, None)
    assert one == (10, 14, 15296)  # K1 = 1.5 (19 - 10), Q = 1.5 x 10194 rounded to 16
    assert len(two) == 5 and slots(two) < 0.9 * slots(one)
    (s1, K1, Q1), (s2, K2, Q2) = level_shapes(two)
    assert s1 == two[0] and s2 == s1 + K1 and s2 + K2 >= 19  # every neighbour has a slot
    assert Q1 >= int((counts > s1).sum()) and Q2 >= int((counts > s2).sum())
    assert choose_capacity(counts, two) == two
    assert choose_capacity(counts, one) == one  # within RELAYOUT of the best: kept
    longer = torch.cat([counts, torch.full((50,), 25)])
    grown = choose_capacity(longer, two)
    assert grown[:3] == two[:3] and grown[4] == two[4] and grown[3] >= 25 - s2
    assert choose_capacity(torch.tensor([7] * 5000 + [8] * 5000), None) == (8, 2, 16)


@pytest.mark.parametrize("build", BUILDS)
def test_equals_eager_build_for_replicas_and_wide_words(build):
    """Three replicas (placed apart, never neighbours), and a compressed copy whose runs
    exceed 30 candidates (int64 words); a crushed copy beyond 62 is refused (None)."""
    p = ModelParams(N=40)
    st = tr.init_state(p, seed=1, replicas=3)
    _assert_same(_compiled(st, p, build=build), _eager(st, p)[0])
    one = tr.init_state(p, seed=2)
    dense = _scaled(one, 0.45)
    radius = p.cutoff + SKIN
    assert 30 < run_length(cell_runs(dense.positions.reshape(-1, 2), radius)[4]) <= 62
    _assert_same(_compiled(dense, p, build=build), _eager(dense, p)[0])
    assert _compiled(_scaled(one, 0.05), p, build=build) is None


def test_compiled_stencil_runs_follow_a_changing_cell_grid_without_recompiling():
    """The compiled stencil runs equal the eager ones on grids of 3 sizes (the cell count
    changes as a system moves) and compile once for them all."""
    from torch._dynamo.utils import counters

    from torchrings.neighbors import cell_sort, stencil_runs
    from torchrings.step_table import _compiled_runs

    gen = torch.Generator().manual_seed(0)
    grids, graphs = [], []
    for scale in (10.0, 13.0, 17.0):
        pts = torch.rand(500, 2, generator=gen, dtype=torch.float64) * scale
        _, _, scid, shape, starts, ends = cell_sort(pts, 2.5)
        got = _compiled_runs(scid, shape, starts, ends)
        want = stencil_runs(scid, shape, starts, ends)
        for x, y in zip(got, want, strict=True):
            assert torch.equal(x, y)
        grids.append(tuple(shape.tolist()))
        graphs.append(counters["stats"]["unique_graphs"])
    assert len(set(grids)) == 3
    assert graphs[2] == graphs[0]  # no recompilation for the new grids


def _scaled(state, f):
    from dataclasses import replace

    return replace(state, positions=state.positions * f)


def test_compiled_simulation_builds_public_pairs_on_demand():
    """With ``compile=True`` the public padded table is searched only when asked for, and
    equals the eager simulation's."""
    p = ModelParams(N=50)
    a = tr.Simulation(p, tr.init_state(p, seed=0), seed=0, compile=True)
    b = tr.Simulation(p, tr.init_state(p, seed=0), seed=0)
    a.run(3)
    b.run(3)
    assert a.nlist.pair_i is None  # not searched by the step
    assert torch.equal(a.nlist.table, b.nlist.table)
    assert torch.equal(a.pairs.table, b.pairs.table)
    assert torch.allclose(a.state.positions, b.state.positions, atol=1e-12)


def test_growing_overflow_levels_recompile_neither_the_step_nor_the_fill():
    """From a lattice the overflow levels grow at almost every rebuild; their shapes are
    compiled dynamic, so three wider levels (deeper ``K``, more columns ``Q``) reuse one
    compiled step and fill pass, and each gives the same step bit for bit (the extra
    slots hold the sentinel). With static shapes each growth compiled both anew. The C
    loops are off: where they run (float32 on AVX2 CPUs) nothing of the step or the fill
    is compiled."""
    from torch._dynamo.utils import counters

    from torchrings import native

    p = ModelParams(N=130, Lambda=10.0)
    eq = tr.Simulation(p, tr.init_state(p, seed=5, dtype=torch.float32), seed=5)
    eq.run(40)
    with native.disabled():
        _grow_levels(p, eq.state, counters)


def _grow_levels(p, start, counters):
    sim = tr.Simulation(p, start, seed=9, compile=True)
    before = counters["stats"]["unique_graphs"]
    sim.run(1)
    # this size is compiled by no other test: a graph must appear here, or the compiled
    # functions fell back to eager (dynamo's recompile limit) and nothing below is tested
    assert counters["stats"]["unique_graphs"] > before
    base, cap = sim.state, sim.step_pairs.capacity
    positions, graphs, caps = [], [], []
    for grow in (1, 2, 3):
        want = (*cap[:-2], cap[-2] + grow, cap[-1] + 16 * grow)
        sim.state, sim._step_capacity = base, want
        sim.rebuild_neighbors()
        caps.append(sim.step_pairs.capacity)
        sim.generators = [torch.Generator().manual_seed(s) for s in sim.seeds]  # same noise
        sim.step()
        positions.append(sim.state.positions)
        graphs.append(counters["stats"]["unique_graphs"])
    assert caps == [(*cap[:-2], cap[-2] + g, cap[-1] + 16 * g) for g in (1, 2, 3)]
    assert graphs[2] == graphs[0]  # no compile for the two later shapes
    assert torch.equal(positions[0], positions[1]) and torch.equal(positions[0], positions[2])


def test_step_table_pairs_give_the_full_search_energies_forces_and_tensions():
    """``sim.pairs`` (the step table as a padded table, no search) gives the energies,
    forces and tensions of a fresh full search, between rebuilds, for two replicas."""
    p = ModelParams(N=120, Lambda=10.0)
    st = tr.init_state(p, seed=4, dtype=torch.float64, replicas=2)
    sim = tr.Simulation([p, ModelParams(N=120, Lambda=0.1)], st, seed=4)
    sim.run(60)
    since = 0
    while since < 4:  # positions have moved since the table was built
        builds = sim.nlist.n_builds
        sim.step()
        since = 0 if sim.nlist.n_builds != builds else since + 1
    assert float(sim.nlist.max_displacement(sim.state.positions)) > 0.05
    s, params = sim.state, sim.params_list
    K0, K1, _ = sim.step_pairs.capacity
    assert sim.pairs.table.shape == (s.positions.shape[0] * p.n, K0 + K1)
    assert int(sim.pairs.other.sum()) > 0 and int(sim.pairs.nbr_type1.sum()) > 0
    got = tr.energy_terms(s, params, sim.pairs)
    want = tr.energy_terms(s, params)
    for k in want:
        assert float(got[k]) == pytest.approx(float(want[k]), rel=1e-12, abs=1e-12), k
    assert float(want["core"]) > 0 and float(want["adhesion"]) > 0  # both pair terms act
    f_got, f_want = tr.forces(s, params, sim.pairs), tr.forces(s, params)
    assert torch.allclose(f_got, f_want, rtol=0, atol=1e-12)
    lam_got, n_got = tr.tension_contacts(s, params, sim.pairs)
    lam_want, n_want = tr.tension_contacts(s, params)
    assert torch.equal(n_got, n_want) and torch.allclose(lam_got, lam_want, atol=1e-14)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_compiled_build_on_cuda_equals_cpu_eager_build():
    p = ModelParams(N=120, Lambda=10.0)
    st = tr.init_state(p, seed=4, replicas=2)
    want = _eager(st, p)[0]
    got = _compiled(st.to("cuda"), p)
    assert got.capacity == want.capacity
    for x, y in zip(got.tensors(), want.tensors(), strict=True):
        assert torch.equal(x.cpu(), y)


def _other_vector_widths() -> list[int | None]:
    """Vector widths of this CPU's ISAs other than the one inductor picks by default (the
    rest of the suite compiles the table passes for that one)."""
    try:
        from torch._inductor.cpu_vec_isa import pick_vec_isa

        default = str(pick_vec_isa())
    except ImportError:  # pragma: no cover
        return [None]
    return [b for isa, b in compile_options.vector_isas().items() if isa != default] or [None]


@pytest.mark.parametrize("bits", _other_vector_widths())
def test_compiled_build_and_step_equal_eager_at_every_vector_width(bits):
    """Every other C++ vector width inductor may pick on some CPU (AVX2 on most laptops,
    AVX-512 on servers): the compiled table equals the eager one bit for bit (also with a
    tiny main part, so that the overflow fill does most of the work, and with int64
    words), and compiled float32 steps follow the eager ones. Under AVX2 the overflow fill
    once took the wrong bit in every slot (a ``torch.where`` that inductor miscompiled),
    which a machine's default width alone did not show."""
    if bits is None:
        pytest.skip("no other C++ vector ISA on this CPU")
    p = ModelParams(N=120, Lambda=10.0)
    eq = tr.Simulation(p, tr.init_state(p, seed=4), seed=4)
    eq.run(60)
    s = eq.state
    p40 = ModelParams(N=40)
    dense = _scaled(tr.init_state(p40, seed=2), 0.45)
    with compile_options.forced_vector_bits(bits):
        want, nl = _eager(s, p)
        assert nl.counts.max() > want.capacity[0]  # the overflow part is used
        _assert_same(_compiled(s, p), want)
        _assert_same(_compiled(s, p, (2, 4, 16)), _eager(s, p, (2, 4, 16))[0])
        _assert_same(_compiled(dense, p40), _eager(dense, p40)[0])
        a = tr.Simulation(p, s, seed=7, compile=True)
        b = tr.Simulation(p, s, seed=7)
        a.run(5)
        b.run(5)
        assert torch.allclose(a.state.positions, b.state.positions, rtol=0, atol=2e-5)
