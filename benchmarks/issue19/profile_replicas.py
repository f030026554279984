"""Rebuild of 16 x 500 rings against 8000 rings, one after the other in one process
(1 thread, 30 compiled steps from ``mixed``, best of 8 calls):

    python benchmarks/issue19/profile_replicas.py
"""

import torch
from build_pieces import best_ms

from torchrings import neighbors as nb
from torchrings.params import ModelParams
from torchrings.simulation import Simulation
from torchrings.state import init_state


def main() -> None:
    torch.set_num_threads(1)
    for N, B in ((500, 16), (8000, 1)):
        params = ModelParams(N=N, Pe=0.4, Lambda=10.0)
        s = init_state(params, mode="mixed", seed=0, dtype=torch.float32, replicas=B)
        sim = Simulation(params, s, seed=0, compile=True)
        sim.run(30)
        x, s, nl = sim.state.positions, sim.state, sim.nlist
        P = x.shape[0] * x.shape[1]
        pts = x.detach()
        if s.n_systems > 1:
            offsets = nb.replica_offsets(pts, s.system, s.n_systems, 4.0 * nl.radius)
            pts = pts + offsets[:, None, :]
        pts = pts.reshape(P, 2)
        sorted_cells = nb.cell_sort(pts, nl.radius)
        shape = sorted_cells[3]
        print(f"{B} x {N} rings, P = {P}: {int(shape[0] * shape[1])} cells, "
              f"rebuild {best_ms(sim.rebuild_neighbors, 8):.1f} ms, "
              f"cell sort {best_ms(lambda p=pts, r=nl.radius: nb.cell_sort(p, r), 8):.1f} ms, "
              f"step table capacity {sim.step_pairs.capacity}")


if __name__ == "__main__":
    main()
