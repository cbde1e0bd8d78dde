"""Ant colony optimisation on a 3-D lattice, vectorised in torch over UAVs and ants.

The paper's ACO baseline (section V-B) is a chaotic-polarized-simulated ACO (Yan et al. 2024).
:class:`ACOPlanner` implements the three ingredients on a max-min ant system over a 26-connected
lattice of the flight volume:

* chaotic: the pheromone is initialised and, every iteration, perturbed by a logistic-map
  sequence ``z <- 4 z (1 - z)`` (a spread-out, non-repeating disturbance that keeps the colony
  from stagnating on the first path found);
* polarized: the best ``elite_fraction`` of the iteration's successful ants deposit
  ``Q / L`` on their edges, while the worst ``elite_fraction`` have their edges evaporated once more
  (good paths are reinforced and bad ones actively weakened);
* simulated annealing: the reference path that also deposits each iteration is replaced by the
  iteration's best when that is shorter, or with probability ``exp(-(L_it - L_ref) / (T L_ref))``
  when it is longer; ``T`` cools geometrically. The overall best is kept apart and returned.

All UAVs of an instance and all ants walk at once: ``[n_uavs, n_ants]`` tensors, one
``multinomial``-free roulette step (cumulative weights against one uniform draw) per lattice move.
Transition weights are ``tau^alpha eta^beta`` with ``eta = 1 / distance to the goal node``; an ant
never revisits a node and dies in a dead end. The winning lattice path is joined to the true start
and goal and shortcut greedily by line of sight.
"""
from __future__ import annotations

import itertools
import math
import time
from typing import Dict, Sequence, Tuple

import torch

from torchrl_ctfde.validation import check_int, check_number, require
from torchrl_ctfde.planners.base import InstanceState, Planner, segment_clearance

__all__ = ["ACOPlanner"]

_DIRS = torch.tensor([d for d in itertools.product((-1, 0, 1), repeat=3) if d != (0, 0, 0)], dtype=torch.int64)


class _Lattice:
    """Nodes of the flight volume, their 26 neighbours and the length of each move."""

    def __init__(self, lo: torch.Tensor, hi: torch.Tensor, spacing: float):
        counts = [int(math.floor(float(hi[a] - lo[a]) / spacing + 1e-6)) + 1 for a in range(3)]
        idx = torch.stack(torch.meshgrid(*[torch.arange(c) for c in counts], indexing="ij"), -1).reshape(-1, 3)
        self.counts, self.coords = counts, lo + spacing * idx.float()  # x-major node order
        self.n_nodes = int(idx.shape[0])
        nb = idx.unsqueeze(1) + _DIRS  # [N, 26, 3]
        inside = ((nb >= 0) & (nb < torch.tensor(counts))).all(-1)
        flat = (nb[..., 0] * counts[1] + nb[..., 1]) * counts[2] + nb[..., 2]
        self.neighbours = torch.where(inside, flat, torch.full_like(flat, -1))
        self.move_length = _DIRS.float().norm(dim=-1) * spacing  # [26]


class ACOPlanner(Planner):
    """Chaotic-polarized-simulated ant colony on a 3-D lattice (see the module docstring).

    Args:
        spacing: lattice spacing (metres).
        n_ants: ants per UAV and iteration.
        n_iterations: colony iterations per plan.
        time_budget: seconds per plan (all UAVs together); the colony stops early when spent.
        alpha, beta: pheromone and heuristic exponents.
        evaporation: pheromone evaporation rate ``rho``.
        deposit: pheromone amount ``Q`` (per metre of path inverse).
        elite_fraction: share of successful ants reinforced (and share weakened).
        chaos: amplitude of the logistic-map perturbation, relative to the mean pheromone.
        temperature, cooling: simulated-annealing start temperature (relative) and factor.
        tau_bounds: ``(tau_min, tau_max)`` of the max-min ant system.
        clearance: margin added to every collision radius (default ``d_thr + 0.05``: the lattice
            paths stay out of the reward's threat zone; with a 0.1 margin the shortcut lattice paths
            graze the hazards and the UAVs spend many steps yielding, measured 2x worse Re.).
        shortcut: shortcut the best path by line of sight.
        max_moves: cap on lattice moves per ant (default: twice the longest start-goal lattice
            distance plus twice the lattice height, an ant needing more is wandering).
        seed: seed of the colony's generator.

    Examples:
        >>> import torch
        >>> from torchrl_ctfde.envs import ScenarioConfig
        >>> from torchrl_ctfde.planners import ACOPlanner, InstanceState
        >>> state = InstanceState(position=torch.tensor([[-3.0, 0.0, 2.0]]), velocity=torch.zeros(1, 3),
        ...     goal=torch.tensor([[3.0, 0.0, 2.0]]), hazard_position=torch.tensor([[0.0, 0.0, 2.0]]),
        ...     active=torch.ones(1, dtype=torch.bool), scenario=ScenarioConfig())
        >>> res = ACOPlanner(n_ants=16, n_iterations=5, seed=0).plan(state)
        >>> res.status, res.paths[0][-1].tolist()
        (['exact'], [3.0, 0.0, 2.0])
    """

    name = "ACO"

    def __init__(
        self,
        spacing: float = 0.5,
        n_ants: int = 24,
        n_iterations: int = 10,
        time_budget: float = 2.0,
        alpha: float = 1.0,
        beta: float = 4.0,
        evaporation: float = 0.2,
        deposit: float = 1.0,
        elite_fraction: float = 0.2,
        chaos: float = 0.1,
        temperature: float = 0.05,
        cooling: float = 0.9,
        tau_bounds: Tuple[float, float] = (0.01, 10.0),
        clearance: float | None = None,
        shortcut: bool = True,
        max_moves: int | None = None,
        seed: int | None = None,
    ):
        self.spacing = check_number("spacing", spacing, 0, low_open=True)
        self.n_ants = check_int("n_ants", n_ants)
        self.n_iterations = check_int("n_iterations", n_iterations)
        self.time_budget = check_number("time_budget", time_budget, 0, low_open=True)
        self.alpha = check_number("alpha", alpha, 0)
        self.beta = check_number("beta", beta, 0)
        self.evaporation = check_number("evaporation", evaporation, 0, 1, low_open=True, high_open=True)
        self.deposit = check_number("deposit", deposit, 0, low_open=True)
        self.elite_fraction = check_number("elite_fraction", elite_fraction, 0, 0.5, low_open=True)
        self.chaos = check_number("chaos", chaos, 0)
        self.temperature = check_number("temperature", temperature, 0)
        self.cooling = check_number("cooling", cooling, 0, 1, low_open=True)
        require(len(tau_bounds) == 2 and 0 < tau_bounds[0] < tau_bounds[1], "tau_bounds",
                "(tau_min, tau_max) with 0 < tau_min < tau_max", tau_bounds)
        self.tau_bounds = (float(tau_bounds[0]), float(tau_bounds[1]))
        self.clearance = None if clearance is None else check_number("clearance", clearance, 0)
        self.max_moves = None if max_moves is None else check_int("max_moves", max_moves)
        self.shortcut, self.seed = bool(shortcut), seed
        self._lattices: Dict[tuple, _Lattice] = {}
        self.reset()

    def reset(self) -> None:
        self._gen = torch.Generator().manual_seed(0 if self.seed is None else int(self.seed))

    def _lattice(self, state: InstanceState) -> Tuple[_Lattice, torch.Tensor, torch.Tensor]:
        lo, hi = state.bounds(quantum=self.spacing)
        key = (tuple(lo.tolist()), tuple(hi.tolist()), self.spacing)
        if key not in self._lattices:
            self._lattices[key] = _Lattice(lo, hi, self.spacing)
        return self._lattices[key], lo, hi

    # ---------------------------------------------------------------- geometry
    @staticmethod
    def _clear(a: torch.Tensor, b: torch.Tensor, centres: torch.Tensor, radii: torch.Tensor) -> torch.Tensor:
        return (segment_clearance(a, b, centres) > radii).all(-1)  # no obstacle: all clear

    def _snap(self, lat, point, node_ok, centres, radii, k: int = 27):
        """Nearest valid node reachable from ``point`` in a straight clear line, or ``-1``."""
        d = (lat.coords - point).norm(dim=-1).masked_fill(~node_ok, float("inf"))
        k = min(k, lat.n_nodes)
        dist, cand = d.topk(k, largest=False)
        cand = cand[torch.isfinite(dist)]
        if cand.numel() == 0:
            return -1
        ok = self._clear(point.expand(cand.numel(), 3), lat.coords[cand], centres, radii)
        return int(cand[ok][0]) if bool(ok.any()) else -1

    def _shortcut(self, pts: torch.Tensor, centres: torch.Tensor, radii: torch.Tensor) -> torch.Tensor:
        out, i, last = [pts[0]], 0, pts.shape[0] - 1
        while i < last:
            ok = self._clear(pts[i].expand(last - i, 3), pts[i + 1 :], centres, radii)
            j = i + 1 + int(ok.nonzero().max()) if bool(ok.any()) else i + 1
            out.append(pts[j])
            i = j
        return torch.stack(out)

    # ---------------------------------------------------------------- colony
    def _chaos(self, z: torch.Tensor) -> torch.Tensor:
        return (4.0 * z * (1.0 - z)).clamp(1e-6, 1 - 1e-6)

    def plan_uavs(self, state: InstanceState, uavs: Sequence[int]):
        t0 = time.perf_counter()
        lat, lo, hi = self._lattice(state)
        margin = state.scenario.d_thr + 0.05 if self.clearance is None else self.clearance
        centres, radii = state.obstacles(margin)
        hard_c, hard_r = state.obstacles(0.0)
        N, D = lat.n_nodes, lat.neighbours.shape[1]
        dist = torch.cdist(lat.coords, centres)  # [N, m]; with no obstacle every node and edge is free
        node_ok = (dist > radii).all(-1)
        nb = lat.neighbours
        nb_c = nb.clamp(min=0)
        edge_ok = (nb >= 0) & node_ok.unsqueeze(-1) & node_ok[nb_c]
        # only edges leaving a node within one diagonal move of an obstacle can cut it
        near = (dist < radii + self.spacing * math.sqrt(3)).any(-1).nonzero().squeeze(-1)
        if near.numel():
            edge_ok[near] &= self._clear(
                lat.coords[near].unsqueeze(1).expand(near.numel(), D, 3), lat.coords[nb_c[near]], centres, radii
            )

        paths, statuses = [None] * len(uavs), ["no_path"] * len(uavs)
        in_box = lambda x: bool(((x >= lo - 1e-6) & (x <= hi + 1e-6)).all())  # noqa: E731
        plans = []
        for r, i in enumerate(uavs):
            p, g = state.position[i], state.goal[i]
            if not in_box(p) or bool(((hard_c - p).norm(dim=-1) <= hard_r).any()):
                statuses[r] = "start_invalid"
                continue
            oc, orad = state.obstacles_for(i, margin)
            if not in_box(g) or bool(((oc - g).norm(dim=-1) <= orad).any()):
                statuses[r] = "goal_invalid"
                continue
            sn, gn = self._snap(lat, p, node_ok, oc, orad), self._snap(lat, g, node_ok, oc, orad)
            if sn >= 0 and gn >= 0:
                plans.append((r, p, g, sn, gn, (oc, orad)))
        if not plans:
            return paths, statuses, {"iterations": 0.0}
        plan_rows, starts, goals, s_nodes, g_nodes, uav_obs = zip(*plans)

        U, A = len(plan_rows), self.n_ants
        gen = self._gen
        s_nodes_t, g_nodes_t = torch.tensor(s_nodes), torch.tensor(g_nodes)
        if self.max_moves:
            L = self.max_moves
        else:  # a detour of twice the longest straight lattice distance, and some
            cheb = (lat.coords[s_nodes_t] - lat.coords[g_nodes_t]).abs().amax(-1).max() / self.spacing
            L = int(2 * float(cheb)) + 2 * max(lat.counts[2], 4)
        start_t, goal_t = torch.stack(starts), torch.stack(goals)
        extra = (start_t - lat.coords[s_nodes_t]).norm(dim=-1) + (goal_t - lat.coords[g_nodes_t]).norm(dim=-1)
        eta = 1.0 / ((lat.coords.unsqueeze(0) - lat.coords[g_nodes_t].unsqueeze(1)).norm(dim=-1) + 0.5 * self.spacing)
        eta_b = eta.pow(self.beta)  # [U, N]
        z = torch.rand(U, N, D, generator=gen).clamp(1e-3, 1 - 1e-3)
        for _ in range(5):
            z = self._chaos(z)
        tau = 1.0 + self.chaos * (z - 0.5) * 2.0  # chaotic initialisation around 1
        ref_len = torch.full((U,), float("inf"))
        ref_nodes = torch.zeros(U, L + 1, dtype=torch.int64)
        ref_dirs = torch.zeros(U, L, dtype=torch.int64)
        ref_count = torch.zeros(U, dtype=torch.int64)
        best_len, best_nodes, best_count = ref_len.clone(), ref_nodes.clone(), ref_count.clone()
        temp = self.temperature
        # flat offsets: multi-tensor advanced indexing is very slow on CPU, index_select is not
        row_off = (torch.arange(U) * N).unsqueeze(-1)  # [U, 1]
        ant_off = (torch.arange(U * A) * N).view(U, A)
        iterations, out_of_time = 0, False
        for _it in range(self.n_iterations):
            if time.perf_counter() - t0 > self.time_budget:
                out_of_time = True
                break
            iterations += 1
            cur = s_nodes_t.unsqueeze(-1).expand(U, A).clone()
            visited = torch.zeros(U, A, N, dtype=torch.bool)
            visited.view(-1)[(ant_off + cur).reshape(-1)] = True
            nodes = torch.zeros(U, A, L + 1, dtype=torch.int64)
            nodes[..., 0] = cur
            dirs = torch.zeros(U, A, L, dtype=torch.int64)
            length = torch.zeros(U, A)
            count = torch.zeros(U, A, dtype=torch.int64)
            arrived = cur == g_nodes_t.unsqueeze(-1)
            alive = ~arrived
            tau_a = (tau if self.alpha == 1.0 else tau.pow(self.alpha)).reshape(U * N, D)
            for t in range(L):
                nbr = nb[cur]  # [U, A, D]
                nbr_c = nbr.clamp(min=0)
                ok = edge_ok[cur] & alive.unsqueeze(-1) & ~torch.gather(visited, 2, nbr_c)
                w = tau_a.index_select(0, (row_off + cur).reshape(-1)).view(U, A, D) * torch.gather(eta_b, 1, nbr_c.reshape(U, A * D)).reshape(U, A, D)
                w = w * ok
                cum = w.cumsum(-1)
                total = cum[..., -1]
                alive = alive & (total > 0)
                if not bool(alive.any()):
                    break
                draw = torch.rand(U, A, 1, generator=gen) * total.unsqueeze(-1)
                choice = (cum <= draw).sum(-1).clamp(max=D - 1)
                nxt = torch.gather(nbr_c, 2, choice.unsqueeze(-1)).squeeze(-1)
                cur = torch.where(alive, nxt, cur)
                length = length + alive * lat.move_length[choice]
                dirs[..., t] = choice
                nodes[..., t + 1] = cur
                count = count + alive
                visited.view(-1)[(ant_off + cur).reshape(-1)] = True
                arrived = arrived | (alive & (cur == g_nodes_t.unsqueeze(-1)))
                alive = alive & ~arrived
                if not bool(alive.any()):
                    break
            total_len = torch.where(arrived, length + extra.unsqueeze(-1), torch.full_like(length, float("inf")))
            it_len, it_ant = total_len.min(-1)
            rows = torch.arange(U)
            # overall best
            better = it_len < best_len
            best_len = torch.where(better, it_len, best_len)
            best_nodes[better] = nodes[rows, it_ant][better]
            best_count[better] = count[rows, it_ant][better]
            # simulated-annealing reference
            finite = torch.isfinite(it_len)
            worse_ok = torch.rand(U, generator=gen) < torch.exp(
                -(it_len - ref_len) / (max(temp, 1e-12) * ref_len.clamp(max=1e9))
            )
            accept = finite & ((it_len < ref_len) | (torch.isfinite(ref_len) & worse_ok))
            ref_len = torch.where(accept, it_len, ref_len)
            ref_nodes[accept] = nodes[rows, it_ant][accept]
            ref_dirs[accept] = dirs[rows, it_ant][accept]
            ref_count[accept] = count[rows, it_ant][accept]
            temp *= self.cooling
            # pheromone: evaporate, polarise (elite deposit, worst extra evaporation), reference deposit
            tau = tau * (1.0 - self.evaporation)
            n_ok = arrived.sum(-1, keepdim=True)
            rank = total_len.argsort(-1).argsort(-1)  # 0 = shortest
            k = (n_ok.float() * self.elite_fraction).ceil().clamp(min=1)
            elite = arrived & (rank < k)
            worst = arrived & (rank >= n_ok - k) & ~elite
            step_on = torch.arange(L).view(1, 1, L) < count.unsqueeze(-1)
            edge_idx = nodes[..., :L] * D + dirs  # [U, A, L]
            flat = tau.view(U, N * D)
            gain = (self.deposit / total_len.clamp(min=1e-6)).masked_fill(~elite, 0.0)
            flat.scatter_add_(1, edge_idx.reshape(U, -1), (gain.unsqueeze(-1) * step_on).reshape(U, -1))
            hits = torch.zeros(U, N * D).scatter_add_(
                1, edge_idx.reshape(U, -1), (worst.unsqueeze(-1) & step_on).float().reshape(U, -1)
            )
            flat.mul_(torch.where(hits > 0, 1.0 - self.evaporation, 1.0))
            has_ref = torch.isfinite(ref_len)
            ref_on = (torch.arange(L).view(1, L) < ref_count.unsqueeze(-1)) & has_ref.unsqueeze(-1)
            ref_gain = (self.deposit / ref_len.clamp(min=1e-6)).masked_fill(~has_ref, 0.0)
            flat.scatter_add_(1, ref_nodes[:, :L] * D + ref_dirs, ref_gain.unsqueeze(-1) * ref_on)
            if self.chaos > 0:
                z = self._chaos(z)
                tau = tau + self.chaos * tau.mean() * (z - 0.5)
            tau = tau.clamp(*self.tau_bounds)

        for u, r in enumerate(plan_rows):
            if not bool(torch.isfinite(best_len[u])):
                statuses[r] = "timeout" if out_of_time else "no_path"
                continue
            lattice_pts = lat.coords[best_nodes[u, : int(best_count[u]) + 1]]
            pts = torch.cat([starts[u].unsqueeze(0), lattice_pts, goals[u].unsqueeze(0)], 0)
            if self.shortcut:
                pts = self._shortcut(pts, *uav_obs[u])
            paths[r], statuses[r] = pts, "exact"
        return paths, statuses, {"iterations": float(iterations)}
