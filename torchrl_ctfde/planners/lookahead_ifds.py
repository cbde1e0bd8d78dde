"""A lookahead IFDS planner: an onboard MPC over the IFDS actions, the reference above every learned policy.

Each UAV plans from what it has onboard: its own state, the hazards it senses and, in CTFDE mode,
the neighbours within ``d_nei`` (their positions and velocities, as communicated; in CTPDE mode
the other UAVs' as the centralised planner has them, as in the env's own IFDS step); it searches
the IFDS action grid by imagined rollouts of its own flow. It is the best planner of the library
and the teacher of the planner-guided learner; a learned actor is measured by the share of the gap
between the tuned constant (:class:`~torchrl_ctfde.planners.TunedIFDSPolicy`) and this planner
that it closes, at what fraction of its decision time. The rollouts run in
:func:`~torchrl_ctfde.planners.lookahead_kernels.lookahead_scores`.
"""
from __future__ import annotations

import functools
from typing import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_ctfde.envs.scenario import ScenarioConfig
from torchrl_ctfde.envs.uav_env import ACTION_HIGH, ACTION_LOW
from torchrl_ctfde.planners.lookahead_kernels import (
    barrier_choice, barrier_slack, dense_rollout, lookahead_scores, rollout_scores, slack_choice)
from torchrl_ctfde.planners.tuned_ifds import action_grid
from torchrl_ctfde.validation import MODES, check_choice, check_int, check_number

__all__ = ["LookaheadIFDSPolicy"]

HAZARD_SLOT_BLOCK = 8  # compiled rollouts pad the hazard slots to a multiple of this: a new count seldom recompiles


@functools.cache
def _compiled_rollout():
    return torch.compile(dense_rollout, dynamic=False)


class LookaheadIFDSPolicy(TensorDictModuleBase):
    """Per UAV and step, the grid action whose ``H``-step IFDS rollout scores best.

    For each UAV ``i`` and candidate action ``a`` (all UAVs, actions and envs at once), the UAV is
    flown ``horizon`` steps along its own IFDS flow with action ``a`` held, among the other UAVs
    moving on at their current velocity (parked ones stay put) and the current hazards, with the
    obstacle rules of the env's mode (``mode="ctfde"``: the UAVs within ``d_nei``). The score is
    the env's reward of each imagined step (eq. 10-15: progress, threat zones, contacts, path
    constraints, completion bonus), discounted by ``gamma``, plus a terminal cost
    ``-d^2 / (2 d_0 V_0 dt)``: the progress reward a UAV at distance ``d`` from its goal still
    collects flying straight home at ``V_0`` (``d_0`` its start-goal distance). The other UAVs'
    futures are predictions; hazard redraws are not foreseen. Ties go to the first action of the
    grid.

    With ``safety_margin`` set, a barrier on the predicted clearance filters the candidates
    (:func:`~torchrl_ctfde.planners.lookahead_kernels.barrier_choice`): each candidate's imagined
    flight predicts the UAV's clearance (distance beyond the env's contact distance) to its
    nearest moving neighbour and to its nearest static obstacle (a parked UAV or a hazard), all
    within ``d_nei``, now and after every imagined step; ``b_h = min(moving - safety_margin,
    static)`` must stay ``>= 0``, and a UAV already inside (``b_0 < 0``) must leave at
    ``safety_rate`` per step, ``b_h >= (1 - safety_rate)^h b_0`` (a discrete-time control barrier
    condition). The UAV flies its best-scoring safe candidate; when none is safe, the one that
    violates the condition least, the best-scoring among equals. The margin absorbs what the
    constant-velocity prediction of a moving neighbour misses; without it, a crowded swarm flies
    at the contact distance and grazes its neighbours where they turn. With ``refine_actions``,
    the UAVs left with no safe candidate search those candidates too (a finer grid, e.g.
    ``action_grid(5)``), rolled out for those UAVs only, and fly the barrier's choice among both
    sets: a finer grid leaves fewer states with no safe action, at a cost paid only where the
    coarse grid has none.

    Args:
        scenario: the env's :class:`~torchrl_ctfde.envs.ScenarioConfig` (its tangent frame
            included).
        mode: ``"ctfde"`` or ``"ctpde"``, the planning mode of the env it flies in.
        actions: ``[A, 3]`` candidate actions; default the 27 actions with components in
            ``{0.1, 1.55, 3.0}``.
        horizon: imagined steps ``H``.
        gamma: discount of the imagined rewards.
        safety_margin: ``None`` (no barrier) or the barrier's margin to moving neighbours beyond
            the contact distance ``rho_ij``, in ``[0, d_nei - max(rho_ij, rho_ik)]``.
        safety_rate: the barrier's rate in ``(0, 1]``: ``1`` asks every imagined step to be
            outside the margin even for a UAV inside it now; smaller values let such a UAV leave
            it gradually. Unused without ``safety_margin``.
        refine_actions: ``None`` or ``[R, 3]`` candidates searched, under the barrier, by the
            UAVs with no safe candidate among ``actions``; needs ``safety_margin``.
        compile: score with the dense rollouts of
            :func:`~torchrl_ctfde.planners.lookahead_kernels.rollout_scores` compiled by
            ``torch.compile`` for each swarm shape, rather than with the sparse kernel: a few
            times faster for one swarm (a ground station's frame), the same choices up to float
            rounding. The first decision of each new number of envs or UAVs compiles (minutes on
            one core the first time, seconds once inductor's cache holds it); hazard slots are
            padded to a multiple of ``HAZARD_SLOT_BLOCK``, so a changing hazard count seldom
            recompiles. The sparse kernel stays faster for large batches of envs (training,
            evaluation).

    Raises:
        ValueError: a bad ``mode``, ``horizon``, ``gamma``, ``actions``, ``safety_margin``,
            ``safety_rate``, ``refine_actions`` or ``compile`` (the message names it and its
            allowed range).

    Reads ``("agents", "position" | "velocity" | "start" | "goal")``,
    ``("agents", "info", "path_length" | "reached")`` and ``("hazards", "position" | "mask" |
    "radius")``; writes ``("agents", "action")``.

    Examples:
        >>> from torchrl_ctfde.envs import UAVPathfindingEnv
        >>> from torchrl_ctfde.evaluation import episode_summary
        >>> from torchrl_ctfde.planners import LookaheadIFDSPolicy
        >>> env = UAVPathfindingEnv(num_envs=2, n_uavs=3, n_targets=2, mode="ctfde", max_steps=40, seed=0)
        >>> policy = LookaheadIFDSPolicy(env.scenario, horizon=4)
        >>> out = episode_summary(env, policy)
        >>> out["return"].shape
        torch.Size([2])
        >>> safe = LookaheadIFDSPolicy(env.scenario, horizon=4, safety_margin=0.1, safety_rate=0.5)
        >>> score, clearance = safe.scores(env.reset(), separation=True)
        >>> score.shape, clearance.shape  # [envs, UAVs, candidates (, now and 4 imagined steps, moving / static)]
        (torch.Size([2, 3, 27]), torch.Size([2, 3, 27, 5, 2]))
        >>> LookaheadIFDSPolicy(safety_margin=-0.1)
        Traceback (most recent call last):
        ...
        ValueError: safety_margin must be in [0, 1.3], got -0.1.
    """

    def __init__(
        self,
        scenario: ScenarioConfig | None = None,
        mode: str = "ctfde",
        actions: torch.Tensor | Sequence[Sequence[float]] | None = None,
        horizon: int = 10,
        gamma: float = 1.0,
        safety_margin: float | None = None,
        safety_rate: float = 0.5,
        refine_actions: torch.Tensor | Sequence[Sequence[float]] | None = None,
        compile: bool = False,
    ):
        super().__init__()
        self.mode = check_choice("mode", mode, MODES)
        self.horizon = check_int("horizon", horizon)
        self.gamma = check_number("gamma", gamma, 0, 1, low_open=True)
        cfg = scenario if scenario is not None else ScenarioConfig()
        self.safety_margin = None if safety_margin is None else check_number(
            "safety_margin", safety_margin, 0, cfg.d_nei - max(cfg.rho_ij, cfg.rho_ik))  # sensed within d_nei
        self.safety_rate = check_number("safety_rate", safety_rate, 0, 1, low_open=True)
        if not isinstance(compile, bool):
            raise ValueError(f"compile must be True or False, got {compile!r}.")
        self.compiled = compile
        self.scenario = cfg
        self.register_buffer("actions", _candidates("actions", action_grid(3) if actions is None else actions))
        if refine_actions is not None and self.safety_margin is None:
            raise ValueError("refine_actions needs safety_margin: the finer grid is searched by the UAVs the "
                             "barrier finds no safe candidate for.")
        self.register_buffer("refine_actions", None if refine_actions is None else
                             _candidates("refine_actions", refine_actions))
        self.in_keys = [("agents", k) for k in ("position", "velocity", "start", "goal")] + [
            ("agents", "info", "path_length"), ("agents", "info", "reached"),
            ("hazards", "position"), ("hazards", "mask"), ("hazards", "radius"),
        ]
        self.out_keys = [("agents", "action")]

    @torch.no_grad()
    def scores(
        self, td: TensorDictBase, separation: bool = False, actions: torch.Tensor | None = None,
        active: torch.Tensor | None = None,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """``[*B, n, A]``: the score of every candidate action of every UAV (and, with ``separation``,
        the ``[*B, n, A, H + 1, 2]`` predicted clearances of
        :func:`~torchrl_ctfde.planners.lookahead_kernels.lookahead_scores`).

        ``actions`` (default the policy's) are the candidates scored; ``active`` (``[*B, n]``
        bool) limits the rollouts to those UAVs, the other UAVs' outputs meaning nothing (the
        compiled rollouts score every UAV regardless).
        """
        actions = self.actions if actions is None else actions
        if self.compiled:
            return rollout_scores(self, _pad_hazard_slots(td), separation, rollout=_compiled_rollout(),
                                  actions=actions)
        return lookahead_scores(
            self.scenario,
            td.get(("agents", "position")), td.get(("agents", "velocity")),
            td.get(("agents", "start")), td.get(("agents", "goal")),
            td.get(("agents", "info", "path_length"))[..., 0], td.get(("agents", "info", "reached"))[..., 0],
            td.get(("hazards", "position")), td.get(("hazards", "mask"))[..., 0],
            td.get(("hazards", "radius"))[..., 0],
            actions, self.horizon, self.gamma, local=self.mode == "ctfde", separation=separation, active=active,
        )

    def choose(self, score: torch.Tensor, separation: torch.Tensor | None = None) -> torch.Tensor:
        """``[*B, n]``: the index of the candidate each UAV flies, from :meth:`scores`' outputs."""
        if self.safety_margin is None:
            return score.argmax(-1)  # the first of equal maxima
        return barrier_choice(score, separation, self.safety_margin, self.safety_rate)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if self.safety_margin is None:
            best = self.choose(self.scores(td))
        else:
            score, clearance = self.scores(td, separation=True)
            if self.refine_actions is not None:
                return td.set(("agents", "action"), self._refined(td, score, clearance))
            best = self.choose(score, clearance)
        return td.set(("agents", "action"), self.actions.to(best.device)[best])

    def _refined(self, td, score, clearance) -> torch.Tensor:
        """The barrier's actions, with ``refine_actions`` searched by the UAVs that have no safe candidate."""
        slack = barrier_slack(clearance, self.safety_margin, self.safety_rate)
        best = slack_choice(score, slack)
        stuck = ~(slack >= 0).any(-1)
        candidates = torch.cat([self.actions, self.refine_actions]).to(best.device)
        if bool(stuck.any()):
            fine_score, fine_clearance = self.scores(td, separation=True, actions=self.refine_actions, active=stuck)
            fine_slack = barrier_slack(fine_clearance, self.safety_margin, self.safety_rate)
            both = slack_choice(torch.cat([score, fine_score], -1), torch.cat([slack, fine_slack], -1))
            best = torch.where(stuck, both, best)
        return candidates[best]

    def __repr__(self) -> str:
        safety = "" if self.safety_margin is None else (
            f", safety_margin={self.safety_margin:g}, safety_rate={self.safety_rate:g}")
        if self.refine_actions is not None:
            safety += f", refine_actions={self.refine_actions.shape[0]}"
        return (f"{type(self).__name__}(mode={self.mode!r}, actions={self.actions.shape[0]}, "
                f"horizon={self.horizon}{safety}, tangent_frame={self.scenario.tangent_frame!r}"
                f"{', compile=True' if self.compiled else ''})")


def _candidates(name: str, actions) -> torch.Tensor:
    """``actions`` as a float ``[A, 3]`` tensor inside the action box, or a ValueError naming ``name``."""
    actions = torch.as_tensor(actions, dtype=torch.float32)
    if actions.dim() != 2 or actions.shape[-1] != 3 or actions.shape[0] < 1:
        raise ValueError(f"{name} must have shape [A, 3], got {tuple(actions.shape)}.")
    if not bool(((actions >= ACTION_LOW) & (actions <= ACTION_HIGH)).all()):
        raise ValueError(f"{name} must lie in [{ACTION_LOW}, {ACTION_HIGH}]^3.")
    return actions


def _pad_hazard_slots(td: TensorDictBase) -> TensorDictBase:
    """The planner's inputs with the hazard slots padded by empty ones to a multiple of ``HAZARD_SLOT_BLOCK``."""
    position, mask, radius = (td.get(("hazards", k)) for k in ("position", "mask", "radius"))
    k = position.shape[-2]
    missing = -k % HAZARD_SLOT_BLOCK if k else HAZARD_SLOT_BLOCK
    if not missing:
        return td

    def pad(x, value):
        return torch.cat([x, x.new_full((*x.shape[:-2], missing, x.shape[-1]), value)], -2)

    hazards = TensorDict({"position": pad(position, 0), "mask": pad(mask, False), "radius": pad(radius, 1)},
                         batch_size=(*position.shape[:-2], k + missing))
    return td.select("agents").set("hazards", hazards)
