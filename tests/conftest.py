"""Shared fixtures and independent helpers for the engine tests.

Everything here is written from MODEL.md, not from torchrings' internals: the dense
configuration builder, a numpy brute-force pair search, and plain geometric checks.
"""

from __future__ import annotations

import functools
import os
import time

import numpy as np
import pytest
import torch

import torchrings as tr
from torchrings.state import RingState, nearest_first

REFERENCE_DIR = "/work/shared/reference"

# The engine tests' tensors are small (<= 5000 particles): intra-op threads only add
# overhead, and on a shared 2-core machine two OpenMP threads made a step ~10x slower
# (500 rings: 18 s vs 2 s per 100 steps). TORCHRINGS_TEST_THREADS overrides. Applied
# to the engine test modules only, and restored after each test.
ENGINE_TEST_MODULES = {"test_params", "test_state", "test_neighbors", "test_forces",
                       "test_dynamics"}
TEST_THREADS = int(os.environ.get("TORCHRINGS_TEST_THREADS", "1"))


@pytest.fixture(autouse=True)
def _engine_test_threads(request):
    if request.module.__name__.rsplit(".", 1)[-1] not in ENGINE_TEST_MODULES:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(TEST_THREADS)
    try:
        yield
    finally:
        torch.set_num_threads(before)


# ---------------------------------------------------------------------- geometry helpers
def shoelace(x: np.ndarray) -> np.ndarray:
    """Signed area of each ring of ``x`` ``(R, n, 2)`` (positive counter-clockwise)."""
    xn = np.roll(x, -1, axis=1)
    return 0.5 * (x[..., 0] * xn[..., 1] - xn[..., 0] * x[..., 1]).sum(-1)


def bond_lengths(x: np.ndarray) -> np.ndarray:
    """``|r_i - r_{i-1}|`` ``(R, n)``."""
    return np.linalg.norm(x - np.roll(x, 1, axis=1), axis=-1)


def turn_cross(x: np.ndarray) -> np.ndarray:
    """z-component of ``l_i x l_{i+1}`` at every vertex: negative = reflex vertex of a
    counter-clockwise ring (non-convex)."""
    b = x - np.roll(x, 1, axis=1)
    bn = np.roll(b, -1, axis=1)
    return b[..., 0] * bn[..., 1] - b[..., 1] * bn[..., 0]


def as_numpy(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().double().numpy()


# ---------------------------------------------------------------------- brute force pairs
@functools.lru_cache(maxsize=16)
def _ring_masks(P: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``(same ring, bonded)`` ``(P, P)`` masks for rings of ``n`` particles."""
    i = np.arange(P)
    same = (i[:, None] // n) == (i[None, :] // n)
    gap = (i[None, :] - i[:, None]) % n
    bonded = same & ((gap == 1) | (gap == n - 1))
    return same, bonded


def sq_distances(x: np.ndarray) -> np.ndarray:
    """``(P, P)`` squared distances of the particles of ``x`` (any leading shape)."""
    xf = x.reshape(-1, 2)
    dx = xf[:, 0][:, None] - xf[:, 0][None, :]
    dy = xf[:, 1][:, None] - xf[:, 1][None, :]
    return dx * dx + dy * dy


def pair_masks(x: np.ndarray, n: int) -> dict[str, np.ndarray]:
    """Dense ``(P, P)`` squared distances and relation masks of ``x`` ``(R, n, 2)``."""
    d2 = sq_distances(x)
    P = d2.shape[0]
    same, bonded = _ring_masks(P, n)
    return {"d2": d2, "same": same, "bonded": bonded, "self": np.eye(P, dtype=bool)}


def brute_pairs(x: np.ndarray, cutoff: float, n: int | None) -> np.ndarray:
    """Boolean ``(P, P)`` adjacency by O(P^2) search: ``|x_i - x_k| <= cutoff``, no self
    pair, and (when ``n`` is given) no bonded ring neighbours."""
    ok = sq_distances(x) <= cutoff * cutoff
    np.fill_diagonal(ok, False)
    if n is not None:
        ok &= ~_ring_masks(ok.shape[0], n)[1]
    return ok


def table_mask(table: torch.Tensor) -> np.ndarray:
    """Boolean ``(P, P)`` adjacency of a padded ``(P, K)`` table with sentinel ``P``."""
    t = table.detach().cpu().numpy()
    P = t.shape[0]
    assert t.min() >= 0 and t.max() <= P, "table index outside 0..P"
    m = np.zeros((P, P + 1), dtype=bool)
    m[np.repeat(np.arange(P), t.shape[1]), t.ravel()] = True
    return m[:, :P]


def table_entry_count(table: torch.Tensor) -> int:
    """Number of non-sentinel entries (to detect duplicates the mask would hide)."""
    return int((table < table.shape[0]).sum())


# ---------------------------------------------------------------------- dense configurations
def make_state(pos: np.ndarray, types: np.ndarray, theta: np.ndarray | None = None,
               dtype: torch.dtype = torch.float64, device: str = "cpu") -> RingState:
    R = pos.shape[0]
    theta = np.zeros(R) if theta is None else theta
    return RingState(positions=torch.tensor(pos, dtype=dtype, device=device),
                     theta=torch.tensor(theta, dtype=dtype, device=device),
                     types=torch.tensor(types, dtype=torch.int64, device=device),
                     system=torch.zeros(R, dtype=torch.int64, device=device))


def dense_config(params: tr.ModelParams, seed: int = 0, noise: float = 0.12,
                 push_out: float = 1.2, dent_every: int = 4) -> RingState:
    """A deliberately nasty dense configuration (float64) for force tests.

    Starts from the mixed initial state (neighbouring rings already overlap: lattice
    spacing 3.62 vs ring diameter 2.92 + sigma), then
    - jitters every particle by ``noise`` (spread of pair distances around sigma, l_adh),
    - pinches every ``dent_every``-th ring: particles 0 and n/2 pulled to 0.3 of the
      circumradius from the centroid (two reflex vertices, a same-ring non-bonded
      overlap),
    - pushes the outer rings (centre beyond 0.6 R0) radially out by ``push_out`` into
      the wall.
    """
    s = tr.init_state(params, mode="mixed", seed=seed, dtype=torch.float64)
    rng = np.random.default_rng(1000 + seed)
    # rings nearest the centre first (the numbering of earlier versions of init_state), so
    # that this configuration does not depend on how init_state numbers its rings
    near = nearest_first(s.positions.numpy().mean(axis=1))
    x = s.positions.numpy()[near].copy()
    types = s.types.numpy()[near]
    n = params.n
    x += noise * rng.standard_normal(x.shape)
    centre = x.mean(axis=1)
    for j in range(0, x.shape[0], dent_every):
        for i in (0, n // 2):
            x[j, i] = centre[j] + 0.3 * (x[j, i] - centre[j])
    rc = np.linalg.norm(centre, axis=1)
    out = rc > 0.6 * params.R0
    shift = push_out * centre[out] / rc[out, None]
    x[out] += shift[:, None, :]
    theta = rng.uniform(0, 2 * np.pi, size=x.shape[0])
    return make_state(x, types, theta)


def situations(params: tr.ModelParams, state: RingState) -> dict[str, int]:
    """Counts of the configurations the force tests must cover (computed independently)."""
    x = as_numpy(state.positions)
    n = params.n
    m = pair_masks(x, n)
    r = np.sqrt(m["d2"])
    other = ~m["same"]
    nonbonded_same = m["same"] & ~m["bonded"] & ~m["self"]
    rn = np.linalg.norm(x, axis=-1)
    cross = turn_cross(x)
    return {
        "overlap_other": int((other & (r < params.sigma)).sum() // 2),
        "overlap_same_ring": int((nonbonded_same & (r < params.sigma)).sum() // 2),
        "adhesion_pairs": int((other & (r > params.sigma) & (r <= params.l_adh)).sum() // 2),
        "non_convex_rings": int((cross < 0).any(axis=1).sum()),
        "beyond_wall": int((rn > params.R0).sum()),
        "wall_band_inside": int(((rn <= params.R0) & (params.R0 - rn <= 0.5 * params.sigma)).sum()),
        "inverted_rings": int((shoelace(x) <= 0).sum()),
    }


@pytest.fixture(scope="session")
def dense_params() -> tr.ModelParams:
    return tr.ModelParams(N=24, Lambda=10.0, Lambda_bar=1.7)


@pytest.fixture(scope="session")
def dense_state(dense_params) -> RingState:
    return dense_config(dense_params, seed=0)


@pytest.fixture(scope="session")
def dense_state_2(dense_params) -> RingState:
    return dense_config(dense_params, seed=1, noise=0.2, push_out=0.8, dent_every=3)


def wait_for(cond, timeout: float, interval: float = 0.02) -> bool:
    """Poll ``cond()`` every ``interval`` s until it is true (True) or ``timeout`` s pass
    (False)."""
    t0 = time.time()
    while time.time() - t0 < timeout:
        if cond():
            return True
        time.sleep(interval)
    return False
