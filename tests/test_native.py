"""The native pair loop (:mod:`torchrings.native`): equal bit for bit to the torch loop it
replaces, on every table shape the step uses, eager and compiled, and refused on bad
input. Skipped where this CPU cannot run it (no AVX2, no C compiler)."""

from __future__ import annotations

import contextlib
import importlib

import pytest
import torch

import torchrings as tr
from torchrings import ModelParams, native
from torchrings.kernels import native_constants, pair_block, step_force
from torchrings.neighbors import take
from torchrings.step_table import StepPairs, step_pairs

obs = importlib.import_module("torchrings.observables")  # tr.observables is the function

pytestmark = pytest.mark.skipif(not native.load(), reason="native pair loop unavailable")


def _dense(N: int = 105, steps: int = 40, seed: int = 5) -> tr.Simulation:
    """A deformed, dense float32 system with its step table built."""
    p = ModelParams(N=N, Lambda=10.0)
    sim = tr.Simulation(p, tr.init_state(p, seed=seed, dtype=torch.float32), seed=seed)
    sim.run(steps)
    sim.rebuild_neighbors()
    return sim


def _planes(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    sentinel = x.new_full((1,), 1e6)
    return (torch.cat([x[..., 0].reshape(-1), sentinel]),
            torch.cat([x[..., 1].reshape(-1), sentinel]))


def _forced_table(sim: tr.Simulation, capacity: tuple[int, ...] | None) -> StepPairs:
    """The step table of ``sim``'s Verlet list with the layout ``capacity`` (None: the
    chosen one), from the list's own search."""
    s, nl, p = sim.state, sim.nlist, sim.params
    nl.ensure_pairs()  # the C build leaves the list's own search for later
    return step_pairs(nl.pair_i, nl.pair_j, nl.pair_d2, nl.pair_group, nl.n_particles, p.n,
                      s.types, p.sigma + nl.skin, capacity, adapt=False)


def _cases(sim: tr.Simulation, xs: torch.Tensor, ys: torch.Tensor):
    """(table, rows, own x, own y) of the main table and of each overflow level."""
    sp = sim.step_pairs
    P = sp.main.shape[1]
    yield sp.main, None, xs[:P], ys[:P]
    for level in sp.levels:
        yield level.table, level.rows, take(xs, level.rows), take(ys, level.rows)


@pytest.mark.parametrize("capacity", [None, (2, 2, 16), (1, 2, 24, 2, 16)])
def test_pair_sums_equal_the_compiled_torch_loop_bit_for_bit(capacity):
    """On the main table and one or two overflow levels (most slots in the levels when
    the main part is forced narrow), and on the levels cut to a column count that is not
    a multiple of 8 (so that the kernel's lane-by-lane tail runs with and without
    ``rows``), the C loop gives inductor's sums exactly, and the eager torch loop's to
    float32 rounding."""
    sim = _dense()
    s = sim.state
    sp = sim.step_pairs = _forced_table(sim, capacity)
    xs, ys = _planes(s.positions)
    k = sim._k
    compiled = torch.compile(pair_block, dynamic=False)
    constants = native_constants(k)
    tails, contacts, cases = 0, 0.0, 0
    cut = [(t[:, :-3], r[:-3], x[:-3], y[:-3]) for t, r, x, y in _cases(sim, xs, ys)
           if r is not None]  # overflow columns come in 16s: a tail with rows too
    for table, rows, px, py in [*_cases(sim, xs, ys), *cut]:
        tails += table.shape[1] % 8 != 0
        cases += 1
        got = native.pair_sums(xs, ys, table, rows, constants)
        want = torch.stack(compiled(xs, ys, px, py, table, k))
        eager = torch.stack(pair_block(xs, ys, px, py, table, k))
        assert torch.equal(got, want)
        assert float((got - eager).abs().max()) <= 1e-5 * float(eager.abs().max())
        contacts += float(got[3].sum())
    assert cases == 1 + 2 * len(sp.levels) and contacts > 0  # real contacts were summed
    assert tails > 0


@pytest.mark.parametrize("capacity", [None, (1, 2, 24, 2, 16)])
def test_step_pair_sums_equal_the_torch_add_back_bit_for_bit(capacity):
    """The whole table in one C call (main part, levels, their add-back through the
    slots with +0.0 for a particle without a column) gives the compiled torch form's
    sums bit for bit, signed zeros included (compared as int32 patterns)."""
    from torchrings.kernels import step_table_sums

    sim = _dense()
    s = sim.state
    sp = _forced_table(sim, capacity)
    xs, ys = _planes(s.positions)
    k = sim._k
    tensors = sp.tensors()
    got = native.step_pair_sums(xs, ys, tensors[0], list(tensors[1::3]),
                                list(tensors[2::3]), list(tensors[3::3]),
                                native_constants(k))
    want = torch.stack(torch.compile(step_table_sums, dynamic=False)(xs, ys, tensors, k))
    assert torch.equal(got.view(torch.int32), want.view(torch.int32))
    without = [(lv.slot == lv.table.shape[1]).sum() for lv in sp.levels]
    assert any(int(c) > 0 for c in without)  # particles without a column (the +0.0)
    assert float(got[3].sum()) > 0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_compiled_step_with_the_native_loops_runs_the_torch_trajectory_bit_for_bit(dtype):
    """A compiled run (rebuilds and growing levels included) is the same with the C
    loops and without them, position for position; so a run resumed on either continues
    the other bit for bit. In float64 only the table build is C (the pair loop is the
    float32 one). In float32 an eager run is the same too (both run the C step)."""
    p = ModelParams(N=105, Lambda=10.0)  # not 130: test_step_table must compile that first
    start = _dense().state.to(dtype=dtype)
    with native.disabled():
        plain = tr.Simulation(p, start, seed=1, compile=True)
        plain.run(60)
    fast = tr.Simulation(p, start, seed=1, compile=True)
    assert native.build_active(fast.state.positions)
    assert native.active(fast.state.positions) == (dtype == torch.float32)
    fast.run(60)
    assert plain.nlist.n_builds > 1
    assert torch.equal(plain.state.positions, fast.state.positions)
    assert torch.equal(plain.state.theta, fast.state.theta)
    if dtype == torch.float32:  # the whole step in C: the eager simulation runs it too
        eager = tr.Simulation(p, start, seed=1)
        eager.run(60)
        assert torch.equal(eager.state.positions, fast.state.positions)


def test_eager_step_with_the_native_loop_gives_the_public_forces():
    """The eager step takes the table's tensors through the C loop; its total force is
    the registry's (``tr.forces``) to float32 rounding, as the torch blocks' is."""
    sim = _dense()
    s = sim.state
    want = tr.forces(s.to(dtype=torch.float64), sim.params).to(torch.float32)
    sp = sim.step_pairs
    got = step_force(s.positions, sp, sim._lam_rows, sim._k)
    with native.disabled():
        blocks = step_force(s.positions, StepPairs.from_tensors(sp.tensors()).prepare_eager(
            256, sim.params.eps_adh, s.dtype), sim._lam_rows, sim._k)
    scale = float(want.abs().max())
    assert float((got - want).abs().max()) < 1e-4 * scale
    assert float((blocks - want).abs().max()) < 1e-4 * scale


def test_pair_sums_refuses_wrong_input_and_has_a_consistent_fake():
    sim = _dense(N=40, steps=5)
    xs, ys = _planes(sim.state.positions)
    table = sim.step_pairs.main
    constants = native_constants(sim._k)
    with pytest.raises(TypeError, match="xs must be a CPU torch.float32"):
        native.pair_sums(xs.double(), ys, table, None, constants)
    with pytest.raises(TypeError, match="table must be a CPU torch.int32"):
        native.pair_sums(xs, ys, table.long(), None, constants)
    with pytest.raises(ValueError, match="rows must be"):
        native.pair_sums(xs, ys, table, torch.zeros(3, dtype=torch.int64), constants)
    torch.library.opcheck(native.pair_sums, (xs, ys, table, None, constants))
    sp = sim.step_pairs
    levels = ([lv.table for lv in sp.levels], [lv.rows for lv in sp.levels],
              [lv.slot for lv in sp.levels])
    torch.library.opcheck(native.step_pair_sums, (xs, ys, table, *levels, constants))
    with pytest.raises(ValueError, match="one table, rows and slot per level"):
        native.step_pair_sums(xs, ys, table, levels[0], levels[1][:0], levels[2], constants)


def test_native_loop_is_active_only_for_float32_on_cpu_and_can_be_turned_off():
    x32 = torch.zeros(3, dtype=torch.float32)
    assert native.active(x32)
    assert not native.active(x32.double())
    with native.disabled():
        assert not native.active(x32)
    assert native.active(x32)


def test_build_goes_to_the_cache_folder_once(tmp_path, monkeypatch):
    """The kernel is compiled into ``$TORCHRINGS_CACHE_DIR`` under a name keyed by its
    source and flags, and a second build reuses the file."""
    monkeypatch.setenv("TORCHRINGS_CACHE_DIR", str(tmp_path))
    native._build()
    built = list(tmp_path.glob("pair_sums_*.so"))
    assert len(built) == 1
    mtime = built[0].stat().st_mtime_ns
    native._build()
    assert [f.stat().st_mtime_ns for f in tmp_path.glob("pair_sums_*.so")] == [mtime]
    assert not [f for f in tmp_path.iterdir() if f.is_dir()]  # no build folder left


def test_a_pair_term_added_to_the_torch_loop_only_turns_the_native_one_off(monkeypatch,
                                                                         caplog):
    """A user who adds a pair term to ``kernels.pair_block`` and not to the C loop gets
    the torch loop and a warning that says why, not a step without the term: the
    fingerprint of the mirrored code catches the edit, and the numeric check a C loop
    that disagrees with it."""
    from torchrings import kernels

    original = kernels.pair_block

    def pair_block(xs, ys, px, py, pk, k):  # the old loop plus a new (made-up) pair term
        fx, fy, n1, na = original(xs, ys, px, py, pk, k)
        return fx + 0.5 * n1, fy, n1, na

    monkeypatch.setattr(kernels, "pair_block", pair_block)
    reason = native._self_check()
    assert "torchrings.kernels.pair_block" in reason and "changed (fingerprint" in reason
    monkeypatch.setattr(native, "MIRRORED", native.fingerprint())  # C "updated", but wrong
    assert "disagrees with pair_block" in native._self_check()
    monkeypatch.setattr(native, "_tried", False)
    monkeypatch.setattr(native, "_loaded", False)
    monkeypatch.setattr(native, "_ring_loaded", native._ring_loaded)  # restored after
    with caplog.at_level("WARNING", logger="torchrings"):
        assert not native.load()
    assert "native pair loop not used" in caplog.text
    assert not native.active(torch.zeros(2))


def test_an_edited_keep_rule_turns_the_native_table_build_off(monkeypatch):
    """The fingerprint covers the table build's keep rule too: an edit to
    ``step_table._candidates`` leaves the build (and the pair loop) to torch."""
    from torchrings import step_table

    original = step_table._candidates

    def _candidates(*args):  # e.g. a new exclusion rule
        return original(*args)

    monkeypatch.setattr(step_table, "_candidates", _candidates)
    assert native.fingerprint() != native.MIRRORED
    monkeypatch.setattr(native, "_tried", False)
    monkeypatch.setattr(native, "_loaded", False)
    monkeypatch.setattr(native, "_ring_loaded", native._ring_loaded)  # restored after
    assert not native.load()
    assert not native.build_active(torch.zeros(2))


@pytest.mark.parametrize("scale", [1.0, 0.45])
def test_vectorized_count_pass_equals_the_scalar_one(monkeypatch, scale):
    """Both vector forms of the float32 count pass (8 particles a vector; one particle's
    run 8 candidates a vector) give the scalar loop's table: on a dense running system
    (particle count not a multiple of 8: the scalar tail) and on a compressed one whose
    runs hold more than 32 candidates (the words' upper half, the runs' later vectors)."""
    from dataclasses import replace

    from torchrings.neighbors import VerletList, cell_runs
    from torchrings.step_table import compiled_step_pairs, run_length

    sim = _dense(N=105)
    s = replace(sim.state, positions=sim.state.positions * scale)
    p = sim.params
    nl = VerletList(cutoff=p.cutoff, skin=1.0, ring_size=p.n)
    assert s.n_particles % 8 != 0
    if scale < 1:
        assert run_length(cell_runs(s.positions.reshape(-1, 2), nl.radius)[4]) > 32
        _assert_count_matches_torch(s, p, nl.radius)
    tables = {}
    for form in ("scalar", "avx2", "runs"):
        monkeypatch.setattr(native, "_count_form", form)
        tables[form] = compiled_step_pairs(s.positions, s.system, s.n_systems, s.types,
                                           nl.radius, p.sigma + 1.0, None,
                                           compile_runs=False)
    a = tables["scalar"]
    for b in (tables["avx2"], tables["runs"]):
        assert a.capacity == b.capacity
        assert all(torch.equal(x, y) for x, y in zip(a.tensors(), b.tensors(), strict=True))
    assert int(((a.main & 0x1FFFFFFF) < s.n_particles).sum()) > s.n_particles  # real pairs


def _assert_count_matches_torch(s, p, radius):
    """The C count pass (its default form) against torch's ``_count_pass`` on the inputs of
    one build, with kept candidates past bit 32 of a word."""
    from torchrings.neighbors import cell_runs, ring_of
    from torchrings.step_table import (
        TAG_BIT,
        _count_pass,
        level_shapes,
        overflow_columns,
        run_length,
    )

    P, n = s.n_particles, p.n
    order, sx, sy, start, length = cell_runs(s.positions.reshape(P, 2), radius)
    ring_s = ring_of(P, n, s.device).index_select(0, order)
    tagged = order | ((s.types == 1).index_select(0, ring_s).to(torch.int32) << TAG_BIT)
    first = ring_s * n
    cut2, same2 = radius ** 2, (p.sigma + 1.0) ** 2
    records, counts = native.table_count(sx, sy, tagged, first, start, length, n, cut2,
                                         same2)
    want_words, want_counts = _count_pass(sx, sy, tagged, first, start, length, n, cut2,
                                          same2, run_length(length))
    assert records.shape == (P, native.RECORD_WORDS)  # the "runs" form's records
    words = native.plain_words(records, P)
    assert bool(((words >> 32) != 0).any())  # the upper half of the words is used
    assert torch.equal(words, want_words.to(torch.int64)) and torch.equal(counts, want_counts)
    # the fill reads the records as it reads the plain words and their starts
    K0 = int(counts.max()) - 2
    cap = (K0, 2, max(16, int((counts > K0).sum())))
    levels = [(*sh, overflow_columns(counts, sh[0], sh[2])[1]) for sh in level_shapes(cap)]
    rec = native.table_fill(records, start, tagged, first, n, K0, levels)
    plain = native.table_fill(words.contiguous(), start, tagged, first, n, K0, levels)
    assert torch.equal(rec[0], plain[0]) and torch.equal(rec[1][0], plain[1][0])
    with pytest.raises(ValueError, match="words must be"):
        native.table_fill(words[:, 1:], start, tagged, first, n, K0, levels)


def test_a_kept_buffer_is_reused_only_when_nothing_else_holds_it(monkeypatch):
    """``native._buffer`` lends a block of memory again only once its storage is freed:
    not while a tensor, a view, a storage object, a NumPy array or an autograd record
    holds it; a storage moved to shared memory lets it go; inference mode gives inference
    tensors, as ``torch.empty`` does; below ``POOL_MIN_BYTES`` nothing is kept."""
    import warnings

    monkeypatch.setattr(native, "POOL_MIN_BYTES", 64)
    native.release_buffers()

    def lease():
        return native._buffer((100,), torch.int32)

    def next_ptr():  # the block the next lease gets (the lease is dropped at once)
        return lease().data_ptr()

    a = lease()
    pa = a.data_ptr()
    assert pa % native.POOL_ALIGN == 0
    assert lease().data_ptr() != pa  # a is still held
    del a
    assert next_ptr() == pa  # released: reused

    def typed_storage(t):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # TypedStorage is deprecated
            return t.storage()

    holders = {
        "view": lambda t: t[3:],
        "storage": lambda t: t.untyped_storage(),
        "typed storage": typed_storage,
        "numpy": lambda t: t.numpy(),
        "autograd": lambda t: (torch.ones(100, requires_grad=True) * t).sum(),
    }
    for name, hold in holders.items():
        t = lease()
        p = t.data_ptr()
        held = hold(t)
        del t
        assert next_ptr() != p, name
        del held
        assert next_ptr() == p, name
    shared = lease()
    p = shared.data_ptr()
    shared.share_memory_()
    assert shared.data_ptr() != p and next_ptr() == p  # the shared copy let the block go
    with torch.inference_mode():
        assert lease().is_inference()
    assert not lease().is_inference()
    assert lease().view(10, 10).shape == (10, 10)
    assert native._buffer((50,), torch.int64).dtype == torch.int64  # same bytes, new dtype
    kept = len(native._pool_free)
    native._buffer((4,), torch.int32)  # 16 bytes, below POOL_MIN_BYTES: not kept
    assert len(native._pool_free) == kept
    native.release_buffers()
    assert native._pool_free == []


def test_builds_on_kept_buffers_equal_fresh_builds(monkeypatch):
    """With every build buffer kept and reused (``POOL_MIN_BYTES = 0``), successive builds
    of different states give the tables of builds on fresh buffers, bit for bit (the C
    writes every slot it returns), and a table still held is never written over."""
    from dataclasses import replace

    from torchrings.neighbors import VerletList
    from torchrings.step_table import compiled_step_pairs

    sim = _dense(N=105)
    p = sim.params
    nl = VerletList(cutoff=p.cutoff, skin=1.0, ring_size=p.n)
    states = [replace(sim.state, positions=sim.state.positions * f) for f in (1.0, 0.9, 1.0)]

    def build(s):
        return compiled_step_pairs(s.positions, s.system, s.n_systems, s.types, nl.radius,
                                   p.sigma + 1.0, None, compile_runs=False)

    native.release_buffers()
    fresh = [build(s) for s in states]  # below POOL_MIN_BYTES: fresh tensors
    monkeypatch.setattr(native, "POOL_MIN_BYTES", 0)
    held = build(states[0])
    copy = [t.clone() for t in held.tensors()]
    kept = []
    for _ in range(2):
        for s, want in zip(states, fresh, strict=True):
            got = build(s)
            assert got.capacity == want.capacity
            assert all(torch.equal(x, y) for x, y in zip(got.tensors(), want.tensors(),
                                                        strict=True))
            kept.append(got.main.data_ptr())
            del got
    assert all(torch.equal(x, y) for x, y in zip(held.tensors(), copy, strict=True))
    assert held.main.data_ptr() not in kept
    assert len(set(kept)) < len(kept)  # the released tables' buffers were reused
    native.release_buffers()


# ---------------------------------------------------------------------- the records
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("replicas", [1, 3])
def test_ring_contacts_and_clusters_equal_the_torch_search(dtype, replicas):
    """The records' ring-neighbour table and type-1 clusters in C equal the torch code's
    exactly, on random centres with pairs at the cutoff to the last bit (both dtypes,
    one replica and three placed on top of each other), and on a simulated state."""
    gen = torch.Generator().manual_seed(replicas)
    R = 2000
    c = (torch.rand(R * replicas, 2, generator=gen, dtype=torch.float64) * 60).to(dtype)
    cutoff = 2.5
    c[0], c[1] = torch.tensor([10.0, 10.0]), torch.tensor([12.5, 10.0])  # at the cutoff
    c[2] = torch.tensor([20.0, 20.0])
    c[3] = torch.tensor([20.0, 22.5], dtype=dtype).nextafter(
        torch.tensor([20.0, 1e9], dtype=dtype))  # one ulp beyond it
    system = (torch.arange(replicas).repeat_interleave(R) if replicas > 1 else None)
    active = torch.rand(R * replicas, generator=gen) < 0.45
    with native.disabled():
        want = obs.ring_neighbor_table(c, cutoff, system, replicas)
        want_labels = obs.connected_components(want, active)
    got = native.ring_contacts(c, cutoff, system, replicas)
    assert got is not None and got.dtype == torch.int64
    assert torch.equal(got, want)
    assert torch.equal(obs.ring_neighbor_table(c, cutoff, system, replicas), want)
    assert 1 in want[0].tolist() and 3 not in want[2].tolist()  # the edge cases
    labels = native.ring_components(want, active)
    assert torch.equal(labels, want_labels)
    assert int((labels >= 0).sum()) == int(active.sum())
    assert len(set(labels[labels >= 0].tolist())) < int(active.sum())  # some clusters
    p = ModelParams(N=60, Lambda=10.0)
    sim = tr.Simulation(p, tr.init_state(p, seed=1, dtype=dtype), seed=1)
    sim.run(30)
    with native.disabled():
        want_obs = tr.observables(sim.state, p)
    assert tr.observables(sim.state, p) == want_obs


def test_ring_contacts_decline_a_sparse_grid_and_the_torch_search_takes_over():
    """A ring far outside the others would need a huge grid: the C declines (None) and
    :func:`ring_neighbor_table` falls back to the torch search, with the same answer."""
    c = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.5], [300.0, 300.0]], dtype=torch.float64)
    assert native.ring_contacts(c, 2.0, None, 1) is None
    table = obs.ring_neighbor_table(c, 2.0)
    assert table.tolist() == [[1, 2], [0, 2], [0, 1], [4, 4]]


def test_ring_contacts_rows_wider_than_the_first_guess():
    """Rows longer than :data:`native.RING_CONTACTS_WIDTH` (a second C call) come out
    whole, as the torch search gives them."""
    c = torch.rand(500, 2, generator=torch.Generator().manual_seed(2), dtype=torch.float64) * 10
    with native.disabled():
        want = obs.ring_neighbor_table(c, 2.5)
    assert want.shape[1] > native.RING_CONTACTS_WIDTH
    assert torch.equal(native.ring_contacts(c, 2.5, None, 1), want)


def test_ring_contacts_and_components_take_what_the_torch_code_takes():
    """Replica ids beyond ``n_systems`` (the public function's default of 1), int32 tables
    and bad input: the C paths answer as the torch code does (found by review: the grid
    was sized by ``n_systems`` and read out of bounds)."""
    gen = torch.Generator().manual_seed(4)
    c = torch.rand(200, 2, generator=gen, dtype=torch.float64) * 20
    system = torch.arange(200) % 2  # two replicas, n_systems left at 1
    with native.disabled():
        want = obs.ring_neighbor_table(c, 2.0, system)
    assert torch.equal(obs.ring_neighbor_table(c, 2.0, system), want)
    assert native.ring_contacts(c, -1.0, None, 1) is None  # the torch code's business
    active = torch.rand(200, generator=gen) < 0.5
    with native.disabled():
        labels = obs.connected_components(want, active)
    assert torch.equal(obs.connected_components(want.to(torch.int32), active), labels)
    with pytest.raises(ValueError, match="active must be"):
        native.ring_components(want, active[:10])
    with pytest.raises(IndexError, match="beyond the sentinel"):
        native.ring_components(want.clamp(min=0) + 500, active)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cell_runs_equal_the_torch_sort_and_runs(dtype):
    """The C cell sort and stencil runs give :func:`neighbors.cell_runs`' order, sorted
    coordinates, starts and lengths exactly, on a dense simulated state (many points per
    cell, points on the grid's edges) and on points sharing one cell."""
    from torchrings import neighbors as nb

    p = ModelParams(N=80, Lambda=10.0)
    sim = tr.Simulation(p, tr.init_state(p, seed=3, dtype=dtype), seed=3)
    sim.run(20)
    pts = sim.state.positions.reshape(-1, 2)
    crowd = torch.full((50, 2), 0.25, dtype=dtype)
    for points in (pts, crowd, torch.cat([pts, crowd])):
        with native.disabled():
            want = nb.cell_runs(points, 2.3)
        got = native.cell_runs(points, 2.3)
        assert all(torch.equal(a, b) for a, b in zip(got, want, strict=True))
        assert got[0].dtype == torch.int32 and got[1].dtype == dtype


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cell_ids_in_c_equal_the_torch_cells(dtype):
    """:func:`native.cell_ids` gives :func:`neighbors.cell_ids`' ids and grid exactly: one
    system and batches of 2, 3 and 16 replicas (each gridded alone, in its own tile), on
    points at random scales and offsets, points exactly on cell edges, a simulated
    batch, and one point per replica; and the C cell runs of a batch are the torch
    ones."""
    from torchrings import neighbors as nb

    g = torch.Generator().manual_seed(5)
    cases = []
    for B in (1, 2, 3, 16):
        for _ in range(6):
            n = int(torch.randint(1, 2000, (1,), generator=g))
            scale = float(10 ** (4 * torch.rand(1, generator=g) - 1))
            x = torch.rand(B * n, 2, generator=g, dtype=torch.float64) * scale - scale / 3
            cases.append((x.to(dtype), float(0.3 + 3 * torch.rand(1, generator=g)), B))
        cases.append((torch.rand(B, 2, generator=g, dtype=dtype), 1.0, B))  # one point each
    # on and next to cell edges, from a corner at 0, where a quotient rounded otherwise
    # (a multiply by the reciprocal, say) floors to the next cell in ~5% of the points
    cell = torch.tensor(1.15 / nb.CELLS_PER_CUTOFF, dtype=dtype)
    on = torch.arange(0, 6000, dtype=dtype) * cell
    on = torch.cat([on, torch.nextafter(on, on + 1), torch.nextafter(on, on - 1).clamp(min=0)])
    cases.append((torch.stack([on, on.flip(0)], dim=1), 1.15, 3))
    p = ModelParams(N=30, Lambda=10.0)
    sim = tr.Simulation(p, tr.init_state(p, seed=2, dtype=dtype, replicas=3), seed=2)
    sim.run(20)
    batch = sim.state.positions.reshape(-1, 2)
    cases.append((batch, 2.3, 3))
    for points, radius, B in cases:
        want = nb.cell_ids(points, radius, B)
        got = native.cell_ids(points, radius, B)
        assert torch.equal(got[0], want[0]) and got[1:] == want[1:], (B, radius)
    assert cases[-1][0].shape[0] > 10 and want[1] > 20  # a real grid was compared
    with native.disabled():
        runs = nb.cell_runs(batch, 2.3, replicas=3)
    assert all(torch.equal(a, b) for a, b in zip(native.cell_runs(batch, 2.3, 3), runs,
                                                 strict=True))
    with pytest.raises(TypeError, match="equal blocks"):
        native.cell_ids(batch[:-1], 2.3, 3)


@pytest.mark.parametrize("far", [3e9, float("inf"), float("-inf"), float("nan")])
def test_a_particle_far_away_is_a_clear_error_in_both_builds(far):
    """A finite coordinate so far out that its cell index passes 2**31 wrapped to a
    negative int32 cell id: the torch build then failed in ``bincount`` and the C one
    wrote before its arrays (found by review). Both now raise the same clear error, and
    a coordinate that is not finite raises the error that says so (the build has no
    finiteness pass of its own: the grid's extent check catches it)."""
    from torchrings import neighbors as nb
    from torchrings.step_table import compiled_step_pairs

    pts = torch.rand(50, 2, generator=torch.Generator().manual_seed(0)) * 5
    pts[7, 0] = far
    why = "int32 cell ids" if far == 3e9 else "not finite"
    with native.disabled(), pytest.raises(ValueError, match=why):
        nb.cell_runs(pts, 2.0)
    with pytest.raises(ValueError, match=why):
        native.cell_runs(pts, 2.0)
    ring = pts.reshape(5, 10, 2)
    for off in (native.disabled(), contextlib.nullcontext()):
        with off, pytest.raises(ValueError, match=why):
            compiled_step_pairs(ring, torch.zeros(5, dtype=torch.int64), 1,
                                torch.ones(5, dtype=torch.int64), 2.0, 1.5, None, 8.0,
                                compile_runs=False)
    p = ModelParams(N=20, Lambda=10.0)
    s = tr.init_state(p, seed=1, dtype=torch.float32)
    s.positions[3, :, 0] += 3e9
    with pytest.raises(ValueError, match="int32 cell ids"):
        tr.Simulation(p, s, seed=1).run(2)


def test_c_overflow_columns_equal_the_torch_ones():
    """The C :func:`native.overflow_columns` gives the torch rows and slots, on random
    counts with a full level, an empty one and one of exactly Q particles; more than Q
    is refused."""
    from torchrings.step_table import overflow_columns

    if not native.load():
        pytest.skip("native loops unavailable")
    counts = torch.randint(0, 20, (5000,), generator=torch.Generator().manual_seed(3))
    for start in (0, 11, 19, 25):
        q = int((counts > start).sum())
        for Q in (q, q + 16):
            got = native.overflow_columns(counts, start, Q)
            with native.disabled():
                want = overflow_columns(counts, start, Q)
            assert all(torch.equal(a, b) for a, b in zip(got, want, strict=True))
        if q:
            with pytest.raises(ValueError, match="more than Q"):
                native.overflow_columns(counts, start, q - 1)


def _ring_case(R: int, n: int, seed: int = 0):
    """Rings of ``n`` round ``R`` random centres, a quarter of them pushed past the wall,
    with random pair sums (contact counts 0-3, a seventh of the particles without any):
    the inputs of :func:`native.ring_step` and of the torch ring forces."""
    from torchrings.forces import coefficients
    from torchrings.kernels import padded_planes, step_constants

    k = step_constants(coefficients(ModelParams(), 1, torch.device("cpu"), torch.float32))
    g = torch.Generator().manual_seed(seed)
    ang = torch.arange(n) * 2 * torch.pi / n
    x = (torch.stack([torch.cos(ang), torch.sin(ang)], -1)[None]
         * 1.6 * (1 + 0.1 * torch.rand(R, n, 1, generator=g))
         + (torch.rand(R, 1, 2, generator=g) * 2 - 1) * k.R0 * 0.75)
    wall = min((R + 3) // 4, R - 1)
    x[:wall] *= k.R0 * 1.01 / x[:wall].norm(dim=-1, keepdim=True)
    xb, yb = padded_planes(x)
    sums = torch.randn(4, R * n, generator=g)
    sums[2:] = torch.randint(0, 4, (2, R * n), generator=g).float().sort(0).values
    sums[2:, ::7] = 0
    lam_rows = torch.rand(R, 3, generator=g)
    theta, v0 = torch.rand(R, generator=g) * 7, torch.rand(R, generator=g)
    ref = x + 0.1 * torch.randn(R, n, 2, generator=g)
    return k, x, (xb, yb, sums, lam_rows, theta, v0, ref)


def _torch_ring_step(x, xb, yb, sums, lam_rows, theta, v0, ref, k, replicas):
    from torchrings.integrate import euler_update
    from torchrings.kernels import ring_forces

    R, n, _ = x.shape
    f = ring_forces(xb, yb, *(v.view(R, n) for v in sums), lam_rows, k)
    return euler_update(x[..., 0], x[..., 1], *f, theta, v0, ref, k, replicas)


@pytest.mark.parametrize("R,n,replicas", [(2, 10, 1), (7, 10, 7), (100, 10, 4), (31, 17, 1),
                                          (13, 5, 1), (12, 3, 4), (5, 2, 5)])
def test_ring_step_equals_the_compiled_torch_forces_and_move_bit_for_bit(R, n, replicas):
    """The step after the pair sums in C (the forces along the rings, wall, tension and
    area, then the move and each replica's largest displacement) gives the compiled
    torch ``ring_forces`` + ``euler_update`` bit for bit: rings of 10 and 17 (a vector
    spans two rings: broadcasts) and of 5, 3 and 2 (gathers), particle counts that are
    not multiples of 8 (the masked last vector), replicas that end inside a vector."""
    from torchrings.kernels import ring_constants

    torch._dynamo.reset()
    k, x, args = _ring_case(R, n)
    rn = x.norm(dim=-1)
    assert bool((rn > k.R0).any()) and bool((rn < k.R0 - k.wall_band).any())
    got = native.ring_step(*args, replicas, [*ring_constants(k), k.dt, k.mu])
    want = torch.compile(_torch_ring_step, dynamic=False)(x, *args, k, replicas)
    for a, b in zip(got, want, strict=True):
        assert torch.equal(a.view(torch.int32), b.view(torch.int32))
    assert got[1].shape == (replicas,) and bool((got[1] > 0).all())


def test_ring_step_reports_a_non_finite_replica_only():
    """A NaN position in one replica makes that replica's largest displacement NaN (the
    rebuild check then raises) and leaves the others' as the torch code's."""
    from torchrings.kernels import padded_planes, ring_constants

    k, x, args = _ring_case(12, 10)
    x[5, 3, 0] = float("nan")  # ring 5: replica 1 of 3
    xb, yb = padded_planes(x)
    args = (xb, yb, *args[2:])
    got = native.ring_step(*args, 3, [*ring_constants(k), k.dt, k.mu])[1]
    want = _torch_ring_step(x, *args, k, 3)[1]
    assert bool(got[1].isnan()) and bool(want[1].isnan())
    assert torch.equal(got[[0, 2]], want[[0, 2]]) and bool(got[[0, 2]].isfinite().all())


def test_ring_step_refuses_wrong_input_and_has_a_consistent_fake():
    from torchrings.kernels import ring_constants

    k, x, args = _ring_case(6, 10)
    c = [*ring_constants(k), k.dt, k.mu]
    xb, yb, sums, lam_rows, theta, v0, ref = args
    with pytest.raises(ValueError, match="sums must be a CPU float32 tensor of shape"):
        native.ring_step(xb, yb, sums[:, 1:], lam_rows, theta, v0, ref, 1, c)
    with pytest.raises(ValueError, match="theta must be a CPU float32"):
        native.ring_step(xb, yb, sums, lam_rows, theta.double(), v0, ref, 1, c)
    with pytest.raises(ValueError, match="replicas = 4 equal blocks"):
        native.ring_step(*args, 4, c)
    with pytest.raises(ValueError, match="10 constants"):
        native.ring_step(*args, 1, c[:8])
    empty = (xb[:1], yb[:1], sums[:, :0], lam_rows[:0], theta[:0], v0[:0], ref[:0])
    with pytest.raises(ValueError, match="R = 0 >= 1 rings"):  # not a division by zero
        native.ring_step(*empty, 2, c)
    torch.library.opcheck(native.ring_step, (*args, 2, c))


def test_a_bonded_term_added_to_ring_forces_turns_only_the_ring_step_off(monkeypatch,
                                                                        caplog):
    """A user who adds a bonded term to ``kernels.ring_forces`` keeps the C pair loop and
    table build, and the step runs the edited torch ring forces (with a warning that
    says why) instead of the C ring step without the term."""
    from torchrings import kernels
    from torchrings.integrate import fused_step

    original = kernels.ring_forces

    def ring_forces(xb, yb, fx, fy, n1, na, lam_rows, k):  # plus a made-up push along x
        fx_all, fy_all = original(xb, yb, fx, fy, n1, na, lam_rows, k)
        return fx_all + 0.5, fy_all

    sim = _dense(N=40, steps=5)
    s = sim.state
    args = (s.positions, s.theta, torch.zeros(s.n_rings), sim.nlist.reference,
            sim.step_pairs.tensors(), sim._lam_rows, sim._v0, sim._noise_r, sim._k)
    before = fused_step(*args)[0]
    monkeypatch.setattr(kernels, "ring_forces", ring_forces)
    assert native._self_check() is None  # the pair loop and the build are unchanged
    assert "kernels.ring_forces or integrate.euler_update changed" in native._ring_check()
    monkeypatch.setattr(native, "_tried", False)
    monkeypatch.setattr(native, "_loaded", False)
    monkeypatch.setattr(native, "_ring_loaded", native._ring_loaded)  # restored after
    with caplog.at_level("WARNING", logger="torchrings"):
        assert native.load()
    assert "native ring step not used" in caplog.text
    assert native.active(s.positions) and not native.ring_active(s.positions)
    push = fused_step(*args)[0] - before  # dt mu 0.5 along x, nothing along y
    dt_mu = sim._k.dt * sim._k.mu
    assert float((push[..., 0] - 0.5 * dt_mu).abs().max()) < 1e-3 * dt_mu
    assert float(push[..., 1].abs().max()) < 1e-3 * dt_mu


@pytest.mark.parametrize("replicas", [1, 3])
def test_fused_step_equals_the_pair_sums_then_the_ring_step_bit_for_bit(replicas):
    """The whole step in one C pass (``step_fused``: planes, the main table's and both
    overflow levels' sums, their add-back, the ring forces and the move) gives
    ``step_pair_sums`` then ``ring_step`` bit for bit, on a dense state whose particle
    count is not a multiple of 8, in one and three replicas; and so does ``fused_step``
    compiled (which calls it as a custom op) and eager (which calls it directly)."""
    from torchrings.integrate import fused_step
    from torchrings.kernels import (
        native_constants,
        native_table_sums,
        padded_planes,
        ring_constants,
    )

    p = ModelParams(N=35 * replicas, Lambda=10.0)
    sim = _dense(N=35 * replicas)
    s, k = sim.state, sim._k
    assert s.n_particles % 8 != 0
    sp = _forced_table(sim, (1, 2, 24, 2, 16))
    t = sp.tensors()
    assert len(t) == 7 and all(int((lv.slot < lv.table.shape[1]).sum()) > 0
                               for lv in sp.levels)
    ref = sim.nlist.reference
    c = [*ring_constants(k), k.dt, k.mu]
    xb, yb = padded_planes(s.positions)
    sums = native_table_sums(xb, yb, t, p.n, k)
    want = native.ring_step(xb, yb, sums, sim._lam_rows, s.theta, sim._v0, ref, replicas, c)
    got = native.step_fused(s.positions, t[0], list(t[1::3]), list(t[2::3]), list(t[3::3]),
                            native_constants(k), sim._lam_rows, s.theta, sim._v0, ref,
                            replicas, c)
    for a, b in zip(got, want, strict=True):
        assert torch.equal(a.view(torch.int32), b.view(torch.int32))
    args = (s.positions, s.theta, torch.randn(s.n_rings), ref, t, sim._lam_rows, sim._v0,
            sim._noise_r, k, replicas)
    eager = fused_step(*args)
    torch._dynamo.reset()
    compiled = torch.compile(fused_step, dynamic=False)(*args)
    assert torch.equal(eager[0], got[0]) and torch.equal(eager[2], got[1])
    assert all(torch.equal(a, b) for a, b in zip(eager, compiled, strict=True))
    torch.library.opcheck(native.step_fused, (s.positions, t[0], list(t[1::3]),
                                              list(t[2::3]), list(t[3::3]),
                                              native_constants(k), sim._lam_rows, s.theta,
                                              sim._v0, ref, replicas, c))




@pytest.mark.parametrize("n", [16, 17, 100, 1005, 5])
def test_normals_equal_torch_randn_bit_for_bit(n):
    """The C normals are ``torch.randn`` in float64 (then cast), bit for bit, for one and
    three generators, counts that are and are not multiples of 16 (ATen's last, partial
    block) and below 16 (torch's own path), and leave every generator where randn does."""
    for B in (1, 3):
        for dtype in (torch.float32, torch.float64):
            mine = [torch.Generator().manual_seed(n + b) for b in range(B)]
            theirs = [torch.Generator().manual_seed(n + b) for b in range(B)]
            got = native.normals(mine, n, dtype)
            want = torch.cat([torch.randn(n, generator=g, dtype=torch.float64)
                              for g in theirs]).to(dtype)
            assert got.dtype == dtype and torch.equal(got, want)
            assert all(torch.equal(torch.rand(3, generator=a), torch.rand(3, generator=b))
                       for a, b in zip(mine, theirs, strict=True))
    g = torch.Generator().manual_seed(0)
    before = g.get_state()
    with pytest.raises(ValueError, match="float32 or float64"):
        native.normals([g], 32, torch.float16)
    assert torch.equal(g.get_state(), before)  # a refused call draws nothing
    assert native.normals_active(torch.device("cpu"))
    with native.disabled():
        assert not native.normals_active(torch.device("cpu"))


def test_table_pair_energies_in_c_equal_the_torch_sums():
    """The records' core and adhesion energies in C equal the torch sums over the same
    step table (main part and two overflow levels, a column count that is not a multiple
    of 8) to float32 rounding, eager and inside the compiled records' graph."""
    from torchrings.kernels import table_pair_energies

    sim = _dense()
    s, p = sim.state, sim.params
    sp = _forced_table(sim, (1, 2, 24, 2, 16))
    t = sp.tensors()
    assert len(t) == 7 and s.n_particles % 8 != 0
    got = table_pair_energies(s.positions, t, sim.coeffs)
    with native.disabled():
        want = table_pair_energies(s.positions, t, sim.coeffs)
    compiled = torch.compile(table_pair_energies, dynamic=False)(s.positions, t, sim.coeffs)
    for name in ("core", "adhesion"):
        assert float(want[name]) > 0
        assert abs(float(got[name]) - float(want[name])) <= 1e-5 * float(want[name])
        assert float(compiled[name]) == float(got[name])
    xs, ys = _planes(s.positions)
    torch.library.opcheck(native.table_pair_energies,
                          (xs, ys, [t[0], t[1]], [None, t[2]], p.sigma, p.l_adh))
    with pytest.raises(ValueError, match="rows must be"):
        native.table_pair_energies(xs, ys, [t[1]], [t[2][1:]], p.sigma, p.l_adh)
