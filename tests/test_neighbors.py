"""Neighbour search: cell-list table and the Simulation's Verlet list against an
independent O(P^2) search; overflow; replicas kept apart."""

from __future__ import annotations

import contextlib
import math

import numpy as np
import pytest
import torch
from conftest import (
    as_numpy,
    brute_pairs,
    dense_config,
    make_state,
    table_entry_count,
    table_mask,
)

import torchrings as tr
from torchrings import ModelParams, native
from torchrings.neighbors import VerletList, brute_force_table, radius_table, table_sets
from torchrings.state import regular_ring


def assert_table_exact(table: torch.Tensor, x: np.ndarray, cutoff: float, n: int | None):
    """The table holds exactly the brute-force pairs, each once per row."""
    want = brute_pairs(x, cutoff, n)
    got = table_mask(table)
    P = want.shape[0]
    assert table.shape[0] == P and table.dtype == torch.int64
    missing, extra = int((want & ~got).sum()), int((got & ~want).sum())
    assert missing == 0 and extra == 0, f"missing {missing}, extra {extra}"
    assert table_entry_count(table) == int(want.sum()), "duplicate entries"
    assert table.shape[1] >= int(want.sum(1).max())
    return want


def random_points(P: int, box: float, seed: int, cluster: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-box / 2, box / 2, size=(P, 2))
    if cluster:  # a tight clump: one cell holds many points
        pts[:cluster] = rng.uniform(0.0, 0.6, size=(cluster, 2))
    return pts


@pytest.mark.parametrize(("P", "box", "cutoff", "cluster", "ring"), [
    (3000, 40.0, 1.9, 0, None),
    (3000, 25.0, 1.5, 0, 10),
    (2000, 60.0, 2.3, 150, None),
    (1000, 8.0, 1.0, 0, 4),      # very dense: ~50 neighbours a point
])
def test_radius_table_equals_brute_force_random(P, box, cutoff, cluster, ring):
    pts = random_points(P, box, seed=P + int(box), cluster=cluster)
    table, max_count = radius_table(torch.tensor(pts), cutoff, ring_size=ring)
    want = assert_table_exact(table, pts, cutoff, ring)
    assert max_count == int(want.sum(1).max())
    assert int(want.sum()) > P  # non-trivial: more than one pair per point on average


def test_radius_table_dense_rings_and_helpers(dense_params, dense_state_2):
    x = as_numpy(dense_state_2.positions)
    pts = dense_state_2.positions.reshape(-1, 2)
    radius = dense_params.cutoff + 0.4
    table, _ = radius_table(pts, radius, ring_size=dense_params.n)
    want = assert_table_exact(table, x, radius, dense_params.n)
    # the engine's own test helpers agree with this independent search
    ref = brute_force_table(pts, radius, ring_size=dense_params.n)
    assert ref == table_sets(table)
    assert [set(np.nonzero(row)[0].tolist()) for row in want] == ref


def test_radius_table_capacity_and_sentinel():
    pts = torch.tensor(random_points(800, 15.0, seed=4))
    t_small, max_count = radius_table(pts, 1.5, capacity=2)
    assert max_count > 2 and t_small.shape[1] == max_count  # widened, nothing dropped
    assert_table_exact(t_small, pts.numpy(), 1.5, None)
    t_wide, _ = radius_table(pts, 1.5, capacity=max_count + 7)
    assert t_wide.shape[1] == max_count + 7
    assert table_mask(t_wide).tolist() == table_mask(t_small).tolist()
    P = pts.shape[0]
    assert (t_wide[:, max_count:] == P).all()  # sentinel padding


def test_verlet_overflow_grows_capacity(dense_params, dense_state):
    s = dense_state
    vl = VerletList(cutoff=dense_params.cutoff, skin=0.4, ring_size=dense_params.n, capacity=2)
    vl.build(s.positions, s.system, s.n_systems)
    assert vl.n_grows == 1 and vl.capacity > 2
    want = assert_table_exact(vl.table, as_numpy(s.positions), vl.radius, dense_params.n)
    assert vl.capacity >= int(want.sum(1).max())
    # compress the configuration: more neighbours than the grown capacity
    cap = vl.capacity
    squeezed = s.positions * 0.7
    vl.build(squeezed, s.system, s.n_systems)
    assert vl.capacity > cap and vl.n_grows == 2
    assert_table_exact(vl.table, as_numpy(squeezed), vl.radius, dense_params.n)


@pytest.mark.parametrize("table_build", ["eager", "native"])
def test_simulation_overflow_after_compression_via_load_state_dict(table_build):
    """Also where the step table is built in C (``torchrings.native``): the Verlet list's
    own search is then made on demand (``ensure_pairs``), from the same positions."""
    if table_build == "native" and not native.load():
        pytest.skip("native table build unavailable")
    with native.disabled() if table_build == "eager" else contextlib.nullcontext():
        p = ModelParams(N=40)
        sim = tr.Simulation(p, tr.init_state(p, seed=0), seed=0)
        sim.run(3)
        sim.nlist.ensure_pairs()
        cap0 = sim.nlist.capacity
        d = sim.state_dict()
        d["state"]["positions"] = d["state"]["positions"] * 0.75  # a compressed system
        sim.load_state_dict(d)  # the list comes back at its saved positions ...
        sim.nlist.ensure_pairs()
        assert sim.nlist.capacity == cap0
        sim.step()  # ... and the compressed state, far from them, is rebuilt at once
        sim.nlist.ensure_pairs()
        assert sim.nlist.capacity > cap0
        assert_table_exact(sim.nlist.table, as_numpy(sim.nlist.reference), sim.nlist.radius,
                           p.n)
        sim.run(5)
        assert torch.isfinite(sim.state.positions).all()


def test_verlet_list_exact_during_dense_run():
    """300 steps of a dense active system: at every step the table the step used holds
    every pair within the interaction cutoff, and after every rebuild it holds exactly
    the brute-force pairs within cutoff + skin of the positions it was built from."""
    p = ModelParams(N=40, Pe=2.0, Lambda=10.0)
    sim = tr.Simulation(p, tr.init_state(p, seed=1), seed=1)
    n = p.n
    checked_builds = 0
    max_disp = 0.0
    last_builds = -1
    for _ in range(300):
        x_used = as_numpy(sim.state.positions)
        sim.step()  # rebuilds (if needed) before computing forces at x_used
        table = sim.nlist.table
        got = table_mask(table)
        need = brute_pairs(x_used, p.cutoff, n)
        assert not (need & ~got).any(), f"step {sim.state.step}: pair within cutoff missing"
        max_disp = max(max_disp, float(np.linalg.norm(
            x_used - as_numpy(sim.nlist.reference), axis=-1).max()))
        if sim.nlist.n_builds != last_builds:
            last_builds = sim.nlist.n_builds
            assert_table_exact(table, as_numpy(sim.nlist.reference), sim.nlist.radius, n)
            checked_builds += 1
    assert checked_builds >= 5  # the list was rebuilt several times during the run
    assert max_disp <= 0.5 * sim.nlist.skin + 1e-12
    assert max_disp > 0.3 * sim.nlist.skin  # the skin was actually used


def test_sparse_check_never_misses_pairs():
    """With ``check_every > 1`` the Simulation must either keep every pair within the
    interaction cutoff in the table or raise; it must never silently miss one.

    Two rings head-on at v0 = 3 (no noise: D_R = 1e-12, Pe = 3e12 since v0 = Pe sigma
    D_R): each particle moves 0.3 < skin = 0.4 in 10 steps, but the gap closes by 0.6 >
    skin, so pairs not in the table enter the cutoff."""
    p = ModelParams(N=2, f=0.5, phi=0.05, Pe=3e12, D_R=1e-12, Lambda=10.0)
    assert p.v0 == pytest.approx(3.0)
    ring = regular_ring(p)
    rho = np.linalg.norm(ring[0])
    gap = p.cutoff + 0.4 + 0.1  # closest particles just outside the list radius
    c = rho + gap / 2
    pos = np.stack([ring + [-c, 0.0], ring * [-1.0, -1.0] + [c, 0.0]])  # vertices face
    state = make_state(pos, np.array([1, 2]), theta=np.array([0.0, math.pi]))
    sim = tr.Simulation(p, state, seed=0, skin=0.4, check_every=10)
    try:
        for _ in range(20):  # measured: 2 missing entries at step 10, 4 at steps 18-20
            x_used = as_numpy(sim.state.positions)
            sim.step()
            need = brute_pairs(x_used, p.cutoff, p.n)
            got = table_mask(sim.nlist.table)
            assert not (need & ~got).any(), (
                f"step {sim.state.step}: {int((need & ~got).sum())} pair entries within "
                "the cutoff are missing from the table and no error was raised")
    except RuntimeError:
        pass  # detected and refused: acceptable


def test_non_finite_positions_give_a_clear_error():
    """A blown-up state (NaN) must be refused with a message saying so, not with an
    internal error from the cell list."""
    p = ModelParams(N=20)
    s = tr.init_state(p, seed=0)
    s.positions[3, 4, 0] = float("nan")
    with pytest.raises((ValueError, RuntimeError), match=r"(?i)finite|nan"):
        tr.Simulation(p, s, seed=0).run(1)


def test_replicas_never_pair_across():
    p = ModelParams(N=30)
    B = 3
    s = tr.init_state(p, seed=2, replicas=B)  # all replicas at the origin, overlapping
    Pn = p.N * p.n
    vl = VerletList(cutoff=p.cutoff, skin=0.4, ring_size=p.n)
    vl.build(s.positions, s.system, s.n_systems)
    got = table_mask(vl.table)
    rep = np.arange(B * Pn) // Pn
    assert not (got & (rep[:, None] != rep[None, :])).any()
    for b in range(B):
        sl = slice(b * Pn, (b + 1) * Pn)
        one = as_numpy(s.replica(b).positions)
        assert np.array_equal(got[sl, sl], brute_pairs(one, vl.radius, p.n))
    # and in a running batched Simulation
    sim = tr.Simulation(p, s, seed=0)
    sim.run(20)
    got = table_mask(sim.nlist.table)
    assert not (got & (rep[:, None] != rep[None, :])).any()
    for b in range(B):
        sl = slice(b * Pn, (b + 1) * Pn)
        ref = as_numpy(sim.nlist.reference)[b * p.N:(b + 1) * p.N]
        assert np.array_equal(got[sl, sl], brute_pairs(ref, sim.nlist.radius, p.n))


def test_dense_config_builder_used_in_lists(dense_params):
    # a different dense configuration, float32 points: still exact
    s = dense_config(dense_params, seed=5).to(dtype=torch.float32)
    table, _ = radius_table(s.positions.reshape(-1, 2), 1.9, ring_size=dense_params.n)
    assert_table_exact(table, s.positions.numpy().astype(np.float32), 1.9, dense_params.n)
