"""Observables of MODEL.md ("Observables") on configurations with known answers."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components as scipy_components

from torchrings.observables import (
    OBSERVABLE_KEYS,
    cluster_labels,
    cluster_sizes,
    connected_components,
    observables,
    observables_per_replica,
    ring_areas,
    ring_centres,
    ring_neighbor_table,
    ring_neighbors,
    ring_perimeters,
)
from torchrings.params import ModelParams
from torchrings.state import RingState, init_state, regular_ring, stack_replicas

REFERENCE = Path("/work/shared/reference")
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
SQ3 = math.sqrt(3.0)


# ---------------------------------------------------------------------- builders
def ring_state(centres: np.ndarray, types: np.ndarray, params: ModelParams,
               rotate: bool = True, dtype: torch.dtype = torch.float64,
               device: str = "cpu") -> RingState:
    """Regular n-gons of area A0 at the given centres (counter-clockwise, random rotation)."""
    centres = np.asarray(centres, dtype=np.float64)
    ring = regular_ring(params)
    rng = np.random.default_rng(1)
    rot = rng.uniform(0, 2 * np.pi, len(centres)) if rotate else np.zeros(len(centres))
    c, s = np.cos(rot)[:, None], np.sin(rot)[:, None]
    rx = c * ring[None, :, 0] - s * ring[None, :, 1]
    ry = s * ring[None, :, 0] + c * ring[None, :, 1]
    pos = np.stack([rx, ry], axis=2) + centres[:, None, :]
    R = len(centres)
    return RingState(torch.tensor(pos, dtype=dtype, device=device),
                     torch.zeros(R, dtype=dtype, device=device),
                     torch.as_tensor(np.asarray(types), dtype=torch.int64).to(device),
                     torch.zeros(R, dtype=torch.int64, device=device))


def hex_patch(shells: int, a: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """Triangular-lattice sites within ``shells`` hexagonal shells; returns (xy, shell index).

    Spacing ``a = 4``: nearest neighbours at 4 <= 5 sigma, second neighbours at
    ``4 sqrt 3 = 6.93 > 5``, so the ring-neighbour graph is the lattice graph.
    """
    ij = [(i, j) for i in range(-shells, shells + 1) for j in range(-shells, shells + 1)
          if max(abs(i), abs(j), abs(i + j)) <= shells]
    ij = np.array(ij)
    xy = a * np.stack([ij[:, 0] + 0.5 * ij[:, 1], (SQ3 / 2) * ij[:, 1]], axis=1)
    shell = np.max(np.abs(np.stack([ij[:, 0], ij[:, 1], ij.sum(1)], 1)), axis=1)
    return xy, shell


def lattice_ij(shells: int) -> np.ndarray:
    return np.array([(i, j) for i in range(-shells, shells + 1)
                     for j in range(-shells, shells + 1)
                     if max(abs(i), abs(j), abs(i + j)) <= shells])


def params_for(N: int) -> ModelParams:
    return ModelParams(N=N)


def degrees(table: torch.Tensor) -> np.ndarray:
    return (table < table.shape[0]).sum(1).cpu().numpy()


def brute_neighbors(centres: np.ndarray, cutoff: float) -> list[set[int]]:
    d = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    ok = d <= cutoff
    np.fill_diagonal(ok, False)
    return [set(np.nonzero(r)[0].tolist()) for r in ok]


def table_sets(table: torch.Tensor) -> list[set[int]]:
    R = table.shape[0]
    return [set(v for v in row if v < R) for row in table.cpu().tolist()]


def brute_observables(centres: np.ndarray, types: np.ndarray, cutoff: float) -> dict:
    """O(N^2) numpy/scipy reference of gamma and the cluster observables."""
    nb = brute_neighbors(centres, cutoff)
    fr = [sum(types[k] == 2 for k in nb[j]) / len(nb[j])
          for j in range(len(types)) if types[j] == 1 and nb[j]]
    red = np.nonzero(types == 1)[0]
    rows = [a for a in red for b in nb[a] if types[b] == 1]
    cols = [b for a in red for b in nb[a] if types[b] == 1]
    loc = {r: k for k, r in enumerate(red)}
    g = coo_matrix((np.ones(len(rows)), ([loc[r] for r in rows], [loc[c] for c in cols])),
                   shape=(len(red), len(red)))
    ncomp, lab = scipy_components(g, directed=False)
    sizes = np.bincount(lab)
    return {"gamma": float(np.mean(fr)) if fr else math.nan, "M": len(red) / ncomp,
            "M_weight": float((sizes**2).sum() / len(red)), "largest": int(sizes.max()),
            "c_in": sizes.max() / len(red), "n_clusters": ncomp, "labels": lab, "red": red}


# ---------------------------------------------------------------------- hexagonal patch
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_hex_patch_exact_neighbour_counts(device: str, dtype: torch.dtype) -> None:
    xy, shell = hex_patch(2)
    p = params_for(len(xy))
    st = ring_state(xy, np.full(len(xy), 2), p, dtype=dtype, device=device)
    deg = degrees(ring_neighbors(st, p))
    # centre 6, first shell 6, second shell: corners 3, edge midpoints 4
    ij = lattice_ij(2)
    corners = {(2, 0), (-2, 0), (0, 2), (0, -2), (2, -2), (-2, 2)}
    corner = np.array([tuple(v) in corners for v in ij.tolist()])
    assert len(xy) == 19
    assert corner.sum() == 6
    assert np.all(deg[shell <= 1] == 6)
    assert np.all(deg[corner] == 3)
    assert np.all(deg[(shell == 2) & ~corner] == 4)
    assert deg.sum() == 2 * 42


@pytest.mark.parametrize("shells", [1, 2, 3, 4])
def test_hex_patch_edge_count(shells: int) -> None:
    xy, _ = hex_patch(shells)
    p = params_for(len(xy))
    table = ring_neighbors(ring_state(xy, np.full(len(xy), 2), p), p)
    # edges of a hexagonal patch of s shells of the triangular lattice: 3 (3 s^2 + s)
    assert degrees(table).sum() // 2 == 3 * (3 * shells**2 + shells)
    assert table_sets(table) == brute_neighbors(xy, 5.0)


def test_neighbour_distance_is_inclusive_p0_half() -> None:
    """|R_j - R_k| <= P0/2 = 5 sigma: 5.0 is a neighbour, 5.0 + 1e-9 is not."""
    centres = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0 + 1e-9], [-3.0, -3.0]])
    table = ring_neighbor_table(torch.tensor(centres), 5.0)
    assert table_sets(table) == [{1, 3}, {0}, set(), {0}]
    assert ModelParams(N=10).P0 / 2 == 5.0


def test_centres_area_perimeter() -> None:
    p = params_for(3)
    xy = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    st = ring_state(xy, np.array([1, 2, 2]), p)
    np.testing.assert_allclose(ring_centres(st.positions).numpy(), xy, atol=1e-12)
    np.testing.assert_allclose(ring_areas(st.positions).numpy(), p.A0, rtol=1e-12)
    rho = math.sqrt(2 * p.A0 / (p.n * math.sin(2 * math.pi / p.n)))
    per = 2 * p.n * rho * math.sin(math.pi / p.n)
    np.testing.assert_allclose(ring_perimeters(st.positions).numpy(), per, rtol=1e-12)
    o = observables(st, p)
    assert o["area_mean"] == pytest.approx(6.25, rel=1e-12)
    assert o["area_std"] == pytest.approx(0.0, abs=1e-12)
    assert o["perimeter_mean"] == pytest.approx(per, rel=1e-12)
    # signed shoelace: a clockwise ring has negative area
    cw = st.positions.flip(1)
    np.testing.assert_allclose(ring_areas(cw).numpy(), -p.A0, rtol=1e-12)


# ---------------------------------------------------------------------- gamma
def test_segregated_disk_gamma_is_boundary_fraction() -> None:
    """Hex patch of 5 shells (91 rings), red = the inner 3 shells (37 rings).

    Inner red rings (shells 0-2) have no green neighbour. In red shell 3, each of the 6
    corners has 3 red + 3 green neighbours (1/2) and each of the 12 edge rings 4 red + 2 green
    (1/3): gamma = (6/2 + 12/3) / 37 = 7/37.
    """
    xy, shell = hex_patch(5)
    types = np.where(shell <= 3, 1, 2)
    p = params_for(len(xy))
    o = observables(ring_state(xy, types, p), p)
    assert len(xy) == 91 and (types == 1).sum() == 37
    assert o["gamma"] == pytest.approx(7 / 37, abs=1e-14)
    assert o["n_gamma"] == 37
    assert (o["M"], o["M_weight"], o["largest"], o["c_in"], o["c_out"]) == \
        (37.0, 37.0, 37, 1.0, 0.0)


def test_alternating_pattern_gamma_is_one() -> None:
    """Red on the sqrt3 x sqrt3 sublattice ((i - j) mod 3 == 0): no two reds touch."""
    ij = lattice_ij(6)
    xy = 4.0 * np.stack([ij[:, 0] + 0.5 * ij[:, 1], (SQ3 / 2) * ij[:, 1]], axis=1)
    types = np.where((ij[:, 0] - ij[:, 1]) % 3 == 0, 1, 2)
    p = params_for(len(xy))
    o = observables(ring_state(xy, types, p), p)
    n1 = int((types == 1).sum())
    assert o["gamma"] == 1.0
    assert o["n_clusters"] == n1 and o["M"] == 1.0 and o["M_weight"] == 1.0
    assert o["largest"] == 1 and o["c_in"] == pytest.approx(1 / n1)


def test_two_clusters_and_a_singleton_exact() -> None:
    """Green hex patch (6 shells); red: a 7-ring hexagon, a 3-ring triangle, 1 isolated ring.

    Sizes {7, 3, 1}: M = 11/3, M_weight = (49 + 9 + 1)/11 = 59/11, largest 7, c_in = 7/11.
    """
    ij = lattice_ij(6)
    xy = 4.0 * np.stack([ij[:, 0] + 0.5 * ij[:, 1], (SQ3 / 2) * ij[:, 1]], axis=1)
    key = {tuple(v): k for k, v in enumerate(ij.tolist())}
    red = [(-3, 0), (-3, 1), (-2, 0), (-4, 0), (-4, 1), (-3, -1), (-2, -1)]  # hexagon at (-3,0)
    red += [(3, 0), (4, 0), (3, 1)]  # triangle
    red += [(0, 4)]  # isolated
    types = np.full(len(xy), 2)
    types[[key[r] for r in red]] = 1
    p = params_for(len(xy))
    st = ring_state(xy, types, p)
    o = observables(st, p)
    assert o["N1"] == 11 and o["n_clusters"] == 3
    assert o["M"] == pytest.approx(11 / 3, abs=1e-15)
    assert o["M_weight"] == pytest.approx(59 / 11, abs=1e-15)
    assert o["largest"] == 7
    assert o["c_in"] == pytest.approx(7 / 11, abs=1e-15)
    assert o["c_out"] == pytest.approx(4 / 11, abs=1e-15)
    assert cluster_sizes(st, p)[0].tolist() == [7, 3, 1]
    labels = cluster_labels(st, p).numpy()
    hexagon = [key[r] for r in red[:7]]
    assert len(set(labels[hexagon])) == 1 and labels[hexagon[0]] == min(hexagon)
    assert np.all(labels[types == 2] == -1)
    # gamma by hand: hexagon centre 0, 6 hexagon rim rings 3/6 green each,
    # triangle rings 4/6 green each, isolated ring 6/6
    assert o["gamma"] == pytest.approx((0 + 6 * 0.5 + 3 * 4 / 6 + 1.0) / 11, abs=1e-14)


def test_isolated_type1_ring_is_a_cluster_of_one() -> None:
    """One red ring among greens; another red ring far from everything (no neighbour)."""
    xy, _ = hex_patch(1)
    xy = np.vstack([xy, [[40.0, 0.0]]])
    types = np.array([1] + [2] * 6 + [1])
    p = params_for(len(xy))
    o = observables(ring_state(xy, types, p), p)
    assert o["n_clusters"] == 2 and o["largest"] == 1 and o["M"] == 1.0
    assert o["n_gamma"] == 1  # the ring without neighbours is left out of gamma
    assert o["gamma"] == 1.0
    assert o["c_in"] == 0.5


def test_gamma_undefined_is_nan_never_crash() -> None:
    xy = np.array([[0.0, 0.0], [20.0, 0.0], [0.0, 20.0]])
    p = params_for(3)
    o = observables(ring_state(xy, np.array([1, 2, 2]), p), p)
    assert math.isnan(o["gamma"]) and o["n_gamma"] == 0
    assert o["M"] == 1.0 and o["largest"] == 1
    o = observables(ring_state(xy, np.array([2, 2, 2]), p), p)
    assert math.isnan(o["gamma"]) and math.isnan(o["M"]) and math.isnan(o["c_in"])
    assert o["largest"] == 0 and o["N1"] == 0


def test_diverged_state_raises_clear_error() -> None:
    p = ModelParams(N=50)
    st = init_state(p, "mixed", seed=0)
    st.positions[3, 2, 0] = float("nan")
    with pytest.raises(ValueError, match="not finite"):
        observables(st, p)


# ---------------------------------------------------------------------- cell list vs brute
@pytest.mark.parametrize("seed", range(4))
def test_cell_list_equals_brute_force_random(seed: int) -> None:
    rng = np.random.default_rng(seed)
    R = 400
    r = 30.0 * np.sqrt(rng.uniform(size=R))
    a = rng.uniform(0, 2 * np.pi, R)
    centres = np.stack([r * np.cos(a), r * np.sin(a)], 1)
    types = np.where(rng.uniform(size=R) < 0.3 + 0.2 * seed / 3, 1, 2)
    p = params_for(R)
    for dtype in (torch.float64, torch.float32):
        table = ring_neighbor_table(torch.tensor(centres, dtype=dtype), 5.0)
        expect = brute_neighbors(np.asarray(torch.tensor(centres, dtype=dtype), np.float64),
                                 5.0)
        assert table_sets(table) == expect
    st = ring_state(centres, types, p)
    ref = brute_observables(centres, types, 5.0)
    o = observables(st, p)
    for k in ("gamma", "M", "M_weight", "c_in"):
        assert o[k] == pytest.approx(ref[k], rel=1e-12)
    assert o["largest"] == ref["largest"] and o["n_clusters"] == ref["n_clusters"]
    # same partition as scipy
    lab = cluster_labels(st, p).numpy()[ref["red"]]
    pairs = lab[:, None] == lab[None, :]
    ref_pairs = ref["labels"][:, None] == ref["labels"][None, :]
    assert np.array_equal(pairs, ref_pairs)


def test_components_long_chain() -> None:
    """A 300-ring chain (diameter 299) and a ring of 200: label propagation converges."""
    chain = np.stack([4.0 * np.arange(300), np.zeros(300)], 1)
    ang = 2 * np.pi * np.arange(200) / 200
    circ = np.stack([150 * np.cos(ang), 150 * np.sin(ang) + 400], 1)  # spacing 4.71
    centres = torch.tensor(np.vstack([chain, circ]))
    table = ring_neighbor_table(centres, 5.0)
    lab = connected_components(table, torch.ones(500, dtype=torch.bool))
    assert torch.all(lab[:300] == 0) and torch.all(lab[300:] == 300)
    active = torch.ones(500, dtype=torch.bool)
    active[150] = False
    lab = connected_components(table, active)
    assert torch.unique(lab).tolist() == [-1, 0, 151, 300]


# ---------------------------------------------------------------------- initial states
def test_mixed_init_gamma_near_07_segregated_below_02() -> None:
    p = ModelParams(N=500)
    o = observables(init_state(p, "mixed", seed=0), p)
    assert o["gamma"] == pytest.approx(0.70, abs=0.05)
    assert o["N1"] == 150
    # 20 random mixtures: mean = (N - N1)/(N - 1) up to sampling noise
    many = observables_per_replica(init_state(p, "mixed", seed=100, replicas=20), p)
    g = many["gamma"].numpy()
    assert np.all(np.abs(g - 0.70) < 0.07)
    assert g.mean() == pytest.approx(350 / 499, abs=0.015)
    s = observables(init_state(p, "segregated", seed=0), p)
    assert s["gamma"] < 0.2
    assert s["largest"] == 150 and s["c_in"] == 1.0 and s["M"] == 150.0


# ---------------------------------------------------------------------- batched
def test_batched_equals_each_replica_alone() -> None:
    p = ModelParams(N=120)
    parts = [init_state(p, "mixed", seed=3), init_state(p, "segregated", seed=4),
             init_state(p, "mixed", seed=5)]
    g = torch.Generator().manual_seed(0)
    for st in parts:  # perturb so that the rings are not regular and replicas differ
        st.positions += 0.4 * torch.randn(st.positions.shape, generator=g,
                                          dtype=st.positions.dtype)
    parts[2].types[:] = 2  # a replica without type-1 rings: NaN entries
    batch = stack_replicas(parts)
    per = observables_per_replica(batch, p)
    assert observables(batch, p).keys() == per.keys() == set(OBSERVABLE_KEYS)
    assert all(v.shape == (3,) for v in per.values())
    table = ring_neighbors(batch, p)
    for b, st in enumerate(parts):
        alone = observables(st, p)
        for k in OBSERVABLE_KEYS:
            v = per[k][b].item()
            if isinstance(alone[k], float) and math.isnan(alone[k]):
                assert math.isnan(v), k
            else:
                assert v == pytest.approx(alone[k], rel=1e-13, abs=1e-13), k
        # no pair across replicas, and the same table as alone
        sl = slice(b * p.N, (b + 1) * p.N)
        rows = table[sl]
        ok = rows < batch.n_rings
        assert torch.all((rows[ok] >= sl.start) & (rows[ok] < sl.stop))
        assert table_sets(ring_neighbors(st, p)) == \
            [set(v - sl.start for v in s) for s in table_sets(table)[sl]]
    assert math.isnan(per["gamma"][2]) and per["largest"][2] == 0
    assert per["largest"][1] == 36 and per["N1"][1] == 36


def test_float32_matches_float64_on_init() -> None:
    p = ModelParams(N=300)
    st = init_state(p, "mixed", seed=2)
    o64 = observables(st, p)
    o32 = observables(st.to(dtype=torch.float32), p)
    for k in ("gamma", "M", "M_weight", "largest", "c_in"):
        assert o32[k] == pytest.approx(o64[k], rel=1e-12), k
    assert o32["area_mean"] == pytest.approx(o64["area_mean"], rel=1e-5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu() -> None:
    p = ModelParams(N=500)
    st = init_state(p, "mixed", seed=0, replicas=3)
    st.positions += 0.3 * torch.randn_like(st.positions)
    cpu = observables_per_replica(st, p)
    for dtype in (torch.float64, torch.float32):
        gpu = observables_per_replica(st.to("cuda", dtype), p)
        for k in ("gamma", "M", "M_weight", "largest", "c_in", "n_clusters"):
            torch.testing.assert_close(gpu[k], cpu[k], rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------------- reference data
@pytest.mark.parametrize("case", ["dense_mixed_L10", "dense_mixed_L0.1"])
def test_reference_observables(case: str) -> None:
    ref = json.loads((REFERENCE / "reference.json").read_text())[case]
    z = np.load(REFERENCE / f"{case}.npz")
    p = ModelParams(**ref["model"])
    assert p.R0 == pytest.approx(ref["R0"], rel=1e-12)
    pos = torch.tensor(z["pos"], dtype=torch.float64)
    types = torch.tensor(z["types"], dtype=torch.int64)
    R = types.numel()
    st = RingState(pos, torch.zeros(R, dtype=torch.float64), types,
                   torch.zeros(R, dtype=torch.int64))
    o = observables(st, p)
    want = ref["observables"]
    for k in ("gamma", "M", "M_weight", "c_in"):
        assert o[k] == pytest.approx(want[k], rel=1e-12), k
    assert o["largest"] == want["largest"]
    # and the brute-force reading of MODEL.md agrees too
    brute = brute_observables(ring_centres(pos).numpy(), z["types"], p.P0 / 2)
    assert brute["gamma"] == pytest.approx(want["gamma"], rel=1e-12)
