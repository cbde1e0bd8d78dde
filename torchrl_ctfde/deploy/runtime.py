"""Decision runtimes: from what a UAV (or the ground station) knows to the next position command.

One decision is the env's planning step without the env: the observation ``z^i`` of eq. (7)
(:func:`~torchrl_ctfde.envs.observation.build_observation`), in CTFDE extended by the
distance-weighted mean field of the neighbours' observations
(:class:`~torchrl_ctfde.transforms.MeanFieldTransform`), for the neighbour-set layout the
nearest neighbours and the path-length share
(:class:`~torchrl_ctfde.transforms.NeighbourSetTransform`; the path length is accumulated by the
runtime from successive positions, as the env does), the actor's ``(psi, theta, phi)``, and
the IFDS step around the neighbouring UAVs and hazards
(:func:`~torchrl_ctfde.envs.planning.swarm_ifds_command`), ``command = p + ubar dt``. A planner
(:meth:`SwarmRuntime.lookahead`) takes the actor's place: it reads the swarm's state itself. No
collector, buffer, loss or config system is involved.

* :class:`SwarmRuntime` decides for a whole swarm (or a batch of swarms) at once, vectorised;
  this is what a ground station runs.
* :class:`UAVRuntime` decides for one UAV from its own state and its neighbours' messages
  (position, velocity, observation): what a UAV computing on board runs. Its message to the
  others is :meth:`UAVRuntime.observe`.
"""
from __future__ import annotations

import copy
import dataclasses
import os
from typing import Callable, Mapping, NamedTuple, Optional

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

from torchrl_ctfde.deploy.export import ExportedPolicy, build_actor, load_exported_policy
from torchrl_ctfde.modules.actor_critic import unshielded
from torchrl_ctfde.modules.shield import proximity_fallback
from torchrl_ctfde.policy_spec import PolicySpec
from torchrl_ctfde.envs.observation import scenario_observation
from torchrl_ctfde.envs.planning import swarm_ifds_command
from torchrl_ctfde.envs.scenario import ScenarioConfig

__all__ = ["Decision", "SwarmRuntime", "UAVRuntime", "load_decision"]

_OBS, _POS, _MF = ("agents", "observation"), ("agents", "position"), ("agents", "mean_field_observation")


class Decision(NamedTuple):
    """One decision: ``command`` (next position), ``velocity`` (``ubar``, the command's
    feed-forward velocity), ``action`` ``(psi, theta, phi)`` and the actor's ``observation``;
    for the neighbour-set layout also its ``neighbour_set`` ``[..., k, 7]`` and ``path_share``
    ``[..., 1]`` (``None`` otherwise)."""

    command: torch.Tensor
    velocity: torch.Tensor
    action: torch.Tensor
    observation: torch.Tensor
    neighbour_set: Optional[torch.Tensor] = None
    path_share: Optional[torch.Tensor] = None


def _as_tensor(name: str, x, shape_tail: tuple, dtype=torch.float32) -> torch.Tensor:
    x = torch.as_tensor(x, dtype=dtype)
    if tuple(x.shape[x.dim() - len(shape_tail):]) != shape_tail or x.dim() < len(shape_tail):
        raise ValueError(f"{name} must have shape [..., {', '.join(map(str, shape_tail))}], got {tuple(x.shape)}.")
    return x


def _vectors(**named) -> list[torch.Tensor]:
    """Each argument as a float32 ``[..., 3]`` tensor, in order (a ValueError names a misshapen one)."""
    return [_as_tensor(name, x, (3,)) for name, x in named.items()]


def _hazards(position, mask, lead: tuple = ()) -> tuple[torch.Tensor, torch.Tensor]:
    """Hazard centres ``[*lead, K, 3]`` and slots in use ``[*lead, K]`` (defaults: none; all in use)."""
    position = _as_tensor("hazard_position", torch.zeros(*lead, 0, 3) if position is None else position, (3,))
    if mask is None:
        return position, torch.ones(position.shape[:-1], dtype=torch.bool)
    return position, torch.as_tensor(mask, dtype=torch.bool)


def _check_finite(**tensors: torch.Tensor) -> None:
    for name, x in tensors.items():
        if not bool(torch.isfinite(x).all()):
            raise ValueError(f"{name} must be finite, got {int((~torch.isfinite(x)).sum())} non-finite entries.")


def _path_lengths(path_length, shape: tuple, validate: bool = True) -> torch.Tensor:
    """``path_length`` as a float32 tensor of ``shape`` (``[*B, n]``), checked finite and ``>= 0``."""
    x = torch.as_tensor(path_length, dtype=torch.float32)
    if tuple(x.shape) != tuple(shape):
        raise ValueError(f"path_length must have shape {tuple(shape)} (one per UAV), got {tuple(x.shape)}.")
    if validate and not bool((torch.isfinite(x) & (x >= 0)).all()):
        raise ValueError(f"path_length must be finite and >= 0, got {x.flatten()[:8].tolist()}.")
    return x


def pad_hazards(position: torch.Tensor, mask: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Pads the hazard slots to at least ``k`` with empty (masked) ones."""
    missing = k - position.shape[-2]
    if missing <= 0:
        return position, mask
    return (torch.cat([position, position.new_zeros(missing, 3)]),
            torch.cat([mask, mask.new_zeros(missing)]))


def example_swarm(n: int, speed: float) -> tuple[torch.Tensor, ...]:
    """``(position, velocity, start, goal)`` of ``n`` UAVs on a line, as distinct tensors."""
    x = torch.linspace(-1.0, 1.0, n)
    p = torch.stack([x, 0.5 * x, torch.full_like(x, 2.0)], -1)
    return p, torch.full_like(p, speed), p - 1.0, p + 3.0


class SwarmRuntime:
    """Position commands of every UAV of a swarm, from positions, velocities, goals and hazards.

    For the same state and actor the commands are the ``UAVPathfindingEnv``'s next positions
    (kinematic dynamics): same observation builder, same mean field, same IFDS step.

    For the neighbour-set layout (``config["neighbours"] = k``) the runtime also builds each UAV's
    ``k`` nearest neighbours within ``d_nei`` and its path-length share with the functions of
    :class:`~torchrl_ctfde.transforms.NeighbourSetTransform`. The path length is the runtime's
    state: every :meth:`act` adds each UAV's move since the previous call (as the env adds each
    step's segment), from ``0`` at the first call after construction or :meth:`reset`; an ``act``
    given ``path_length`` uses it instead and leaves the state alone.

    A planner flies the same way (:meth:`lookahead`): each decision hands it the env's keys it
    reads (positions, velocities, starts, goals, the path lengths counted as above, the ``parked``
    flags as ``("agents", "info", "reached")`` and the hazards with their radii), batched over
    the swarm, and its actions go through the same IFDS step. Its :class:`Decision` has a
    zero-width ``observation``.

    Args:
        actor: a callable ``[N, observation_dim] -> [N, 3]`` (the exported actor); for the
            neighbour-set layout ``(observation [N, observation_dim], neighbour_set [N, k, 7],
            path_share [N, 1]) -> [N, 3]``; or a planner, a ``TensorDictModuleBase`` with a
            ``scenario`` that reads the env's keys above and writes ``("agents", "action")``.
        config: the policy config (:func:`~torchrl_ctfde.deploy.policy_config`).
        local: UAVs see only the UAVs within ``d_nei`` (CTFDE, default when ``config["mode"]``
            is ``"ctfde"``) or every other UAV (the CTPDE centralised planner).
        compile: run the decision (observation, mean field, actor, IFDS) through
            ``torch.compile`` with dynamic shapes (inductor fuses it into a few kernels, several
            times faster on CPU), compiled on the first call or by :meth:`warmup` (tens of seconds;
            call it before flying). Results agree with the eager ones to float32 rounding. A
            planner compiles its own rollouts (``SwarmRuntime.lookahead(compile=True)``).
        decision: a file of :func:`~torchrl_ctfde.deploy.compile_decision`, the whole decision
            compiled ahead of time (fastest; used for swarms of 2 or more UAVs among hazards of the
            trained radius, the eager path serves the rest).

    Use :meth:`load` for an exported file and :meth:`from_checkpoint` for a training checkpoint.

    Examples:
        >>> import torch
        >>> from torchrl_ctfde.deploy import SwarmRuntime, make_checkpoint
        >>> from torchrl_ctfde.modules.actor_critic import make_actor
        >>> _ = torch.manual_seed(0)
        >>> ckpt = make_checkpoint(make_actor(57, num_cells=[32]), observation_dim=57, num_cells=[32],
        ...                        mean_field={"radius": 2.0}, scenario={})
        >>> rt = SwarmRuntime.from_checkpoint(ckpt)
        >>> p = torch.tensor([[-4.0, 0.0, 2.0], [-4.0, 1.0, 2.0], [-4.0, 2.0, 2.0]])
        >>> d = rt.act(p, torch.zeros_like(p), p, p + torch.tensor([8.0, 0.0, 0.0]),
        ...            hazard_position=torch.tensor([[0.0, 0.0, 2.0]]))
        >>> d.command.shape, d.action.shape, d.observation.shape
        (torch.Size([3, 3]), torch.Size([3, 3]), torch.Size([3, 57]))
        >>> (d.command - p).norm(dim=-1)  # free flight, V0 dt
        tensor([0.1000, 0.1000, 0.1000])

        A policy of the neighbour-set layout; the runtime counts the path flown between calls:

        >>> from torchrl_ctfde.policy_spec import PolicySpec
        >>> spec = PolicySpec(observation_dim=32, num_cells=(16,), neighbours=2)
        >>> rt = SwarmRuntime.from_checkpoint({"actor": spec.make_actor().state_dict(), "config": spec.to_config()})
        >>> goal = p + torch.tensor([8.0, 0.0, 0.0])
        >>> d = rt.act(p, torch.zeros_like(p), p, goal)
        >>> d.neighbour_set.shape, d.neighbour_set[0, :, -1]  # UAV 0: UAVs 1 and 2 (1 m and 2 m away: only 1)
        (torch.Size([3, 2, 7]), tensor([1., 0.]))
        >>> rt.act(d.command, d.velocity, p, goal).path_share[:, 0] * rt.scenario.le_total  # V0 dt flown
        tensor([0.1000, 0.1000, 0.1000])

        The lookahead planner, served like an actor:

        >>> rt = SwarmRuntime.lookahead(horizon=4)
        >>> d = rt.act(p, torch.zeros_like(p), p, goal, hazard_position=torch.tensor([[-3.0, 0.0, 2.0]]))
        >>> d.command.shape, d.observation.shape
        (torch.Size([3, 3]), torch.Size([3, 0]))
    """

    def __init__(
        self,
        actor: Callable[[torch.Tensor], torch.Tensor],
        config: Mapping,
        *,
        local: bool | None = None,
        compile: bool = False,
        decision: str | os.PathLike | None = None,
    ):
        self.actor = actor
        self.spec = PolicySpec.from_config(config)  # the observation as every other consumer builds it
        self.config = self.spec.to_config()
        self.scenario = self.spec.scenario
        self.planner = actor if isinstance(actor, TensorDictModuleBase) else None
        if self.planner is not None and (compile or decision is not None):
            raise ValueError("compile and decision compile an actor's decision; a planner compiles its own "
                             "(SwarmRuntime.lookahead(compile=True)).")
        self._planners = {self.scenario.rho_o: actor}  # a planner per hazard radius (scenario_for)
        self.n_slots = self.spec.n_observed_hazards
        self.observation_dim = 0 if self.planner is not None else self.spec.observation_dim
        self._fallback = None if not self.spec.shield_radius else torch.tensor(self.spec.action_center)
        self.local = self.spec.mode == "ctfde" if local is None else bool(local)
        self.mean_field = self.spec.mean_field_transform(in_keys=[_OBS], out_keys=[_MF], position_key=_POS)
        self.neighbour_set = self.spec.neighbour_set_transform()
        self.counts_path = self.neighbour_set is not None or self.planner is not None  # reads path lengths
        self._path = None  # (last positions [*B, n, 3], path lengths [*B, n], fresh [*B])
        self._scenarios = {self.scenario.rho_o: self.scenario}
        self.compiled = bool(compile)
        self._decide_fn = torch.compile(self._decide, dynamic=True) if self.compiled else self._decide
        self._aot = None
        if decision is not None:
            self._aot = load_decision(decision, self)

    # ------------------------------------------------------------------ construction
    @classmethod
    def load(cls, path: str | os.PathLike, **kwargs) -> "SwarmRuntime":
        """A runtime on a file written by :func:`~torchrl_ctfde.deploy.export_policy`."""
        policy: ExportedPolicy = load_exported_policy(path)
        return cls(policy.actor, policy.config, **kwargs)

    @classmethod
    def lookahead(cls, scenario: ScenarioConfig | None = None, *, mode: str = "ctfde", horizon: int = 10,
                  actions=None, gamma: float = 1.0, safety_margin: float | None = None, safety_rate: float = 0.5,
                  refine_actions=None, compile: bool = False) -> "SwarmRuntime":
        """A runtime flying :class:`~torchrl_ctfde.planners.LookaheadIFDSPolicy` (its arguments).

        With ``compile``, the planner's rollouts are compiled for each swarm shape, on the first
        decision for it or by :meth:`warmup` at the swarm's size (minutes on one core the first
        time, seconds once inductor's cache holds it).

        The IFDS step and the planner's rollouts follow ``mode``: ``"ctfde"`` (the UAVs within
        ``d_nei``) or ``"ctpde"`` (every other UAV). Hazards of another radius than the
        scenario's ``rho_o`` are planned, flow and reward, in the scenario of
        :meth:`scenario_for`; a frame of mixed radii in the scenario's, each hazard's flow at its
        own radius.

        Raises:
            ValueError, TypeError: an argument the planner refuses (named).
        """
        from torchrl_ctfde.planners.lookahead_ifds import LookaheadIFDSPolicy

        planner = LookaheadIFDSPolicy(scenario, mode, actions, horizon, gamma, safety_margin=safety_margin,
                                      safety_rate=safety_rate, refine_actions=refine_actions, compile=compile)
        config = PolicySpec(observation_dim=12, mode=mode, scenario=planner.scenario, name="lookahead").to_config()
        return cls(planner, config)

    @classmethod
    def from_checkpoint(cls, checkpoint, **kwargs) -> "SwarmRuntime":
        """A runtime on a training checkpoint (dict or file), running the TensorDict actor eagerly."""
        actor, config = build_actor(checkpoint)
        actor = unshielded(actor)  # the runtime applies the shield itself (SwarmRuntime.shield)
        in_keys, act_key = actor[0].in_keys, actor.out_keys[-1]

        def run(*inputs: torch.Tensor) -> torch.Tensor:
            return actor(TensorDict(dict(zip(in_keys, inputs)), batch_size=inputs[0].shape[:1])).get(act_key)

        return cls(run, config, **kwargs)

    def reset(self, mask=None) -> None:
        """Starts the flown path anew (a new episode): the next :meth:`act` counts it from ``0``.

        Args:
            mask: ``[*B]`` bool, the swarms of a batch that start anew (default: all of them).
        """
        if mask is None or self._path is None:
            self._path = None
            return
        last, length, fresh = self._path
        mask = torch.as_tensor(mask, dtype=torch.bool).expand(fresh.shape)
        self._path = last, torch.where(mask.unsqueeze(-1), torch.zeros_like(length), length), fresh | mask

    def _flown(self, position: torch.Tensor) -> tuple:
        """The path lengths ``[*B, n]`` at ``position`` and the state that records them."""
        lead = position.shape[:-1]
        if self._path is None:
            length = position.new_zeros(lead)
        else:
            last, length, fresh = self._path
            if last.shape != position.shape:
                raise ValueError(
                    f"position has shape {tuple(position.shape)}, the previous call's {tuple(last.shape)}: the path "
                    "length is accumulated per UAV; call reset() for a new swarm, or pass path_length."
                )
            segment = (position - last).norm(dim=-1)  # as the env adds each step's segment
            length = length + torch.where(fresh.unsqueeze(-1), torch.zeros_like(segment), segment)
        return length, (position.clone(), length, torch.zeros(lead[:-1], dtype=torch.bool))

    def scenario_for(self, hazard_radius: float | None) -> ScenarioConfig:
        """The scenario with hazard radius ``hazard_radius`` (cached; ``None``: the trained one)."""
        if hazard_radius is None:
            return self.scenario
        r = float(hazard_radius)
        cfg = self._scenarios.get(r)
        if cfg is None:
            try:
                cfg = dataclasses.replace(self.scenario, rho_o=r)
            except ValueError as err:
                raise ValueError(f"hazard_radius={r} does not fit the trained scenario: {err}") from err
            self._scenarios[r] = cfg
        return cfg

    def hazard_radii(self, hazard_radius, hazard_mask: torch.Tensor) -> tuple[ScenarioConfig, torch.Tensor | None]:
        """The scenario and per-hazard radii for ``hazard_radius``.

        ``None`` or a number: one radius for every hazard (the scenario of :meth:`scenario_for`,
        no per-hazard tensor). A tensor shaped like ``hazard_mask``: one radius per hazard slot,
        with the trained scenario; the slots in use must hold positive, finite radii. A tensor
        whose hazards in use all share one radius is treated as that number, so a swarm among
        hazards of the trained size keeps the compiled decision.
        """
        if hazard_radius is None or isinstance(hazard_radius, (int, float)):
            if hazard_radius is not None and not (float(hazard_radius) > 0):
                raise ValueError(f"hazard_radius must be > 0, got {hazard_radius!r}.")
            return self.scenario_for(hazard_radius), None
        r = torch.as_tensor(hazard_radius, dtype=torch.float64)  # so 0.3 stays the number 0.3
        if r.dim() == 0:
            return self.hazard_radii(float(r), hazard_mask)
        if r.shape != hazard_mask.shape:
            raise ValueError(
                f"hazard_radius must be a number or shaped like hazard_mask {tuple(hazard_mask.shape)} "
                f"(one radius per hazard), got {tuple(r.shape)}."
            )
        used = r[hazard_mask]
        if not bool((torch.isfinite(used) & (used > 0)).all()):
            raise ValueError(f"hazard_radius must be finite and > 0 for every hazard in use, got {used.tolist()}.")
        if used.numel() == 0:
            return self.scenario, None
        low, high = float(used.min()), float(used.max())
        if low == high:
            return self.scenario_for(low), None
        self.scenario_for(high)  # the largest must fit the scenario (sensed within d_nei)
        return self.scenario, torch.where(hazard_mask, r, torch.full_like(r, self.scenario.rho_o))

    # ------------------------------------------------------------------ decision
    def observe(self, position, start, goal, velocity, hazard_position, hazard_mask) -> torch.Tensor:
        """The actor's input for every UAV: ``z^i``, extended by the mean field in CTFDE."""
        z = scenario_observation(self.scenario, position, start, goal, velocity, hazard_position, hazard_mask,
                                 self.n_slots)
        if self.mean_field is None:
            return z
        td = TensorDict({_OBS: z, _POS: position}, batch_size=position.shape[:-1])
        return self.mean_field(td).get(_OBS)

    def observe_neighbours(self, position, velocity, path_length) -> tuple[torch.Tensor, torch.Tensor]:
        """The neighbour-set layout's inputs: ``neighbour_set`` ``[*B, n, k, 7]`` and ``path_share`` ``[*B, n, 1]``.

        The functions of the policy's :class:`~torchrl_ctfde.transforms.NeighbourSetTransform`
        on positions and velocities ``[*B, n, 3]`` and path lengths ``[*B, n]``.
        """
        ns = self.neighbour_set
        return ns.neighbour_set(position, velocity), ns.path_share(path_length.unsqueeze(-1))

    def policy(self, observation: torch.Tensor, neighbour_set: torch.Tensor | None = None,
               path_share: torch.Tensor | None = None) -> torch.Tensor:
        """Actions ``[*B, n, 3]`` for observations ``[*B, n, observation_dim]``.

        The neighbour-set layout also takes ``neighbour_set`` ``[*B, n, k, 7]`` and ``path_share``
        ``[*B, n, 1]`` (:meth:`observe_neighbours`); a policy without it takes neither.
        """
        if observation.shape[-1] != self.observation_dim:
            raise ValueError(
                f"observation has {observation.shape[-1]} features, the actor takes {self.observation_dim}."
            )
        lead, k = observation.shape[:-1], self.spec.neighbours
        if not k and (neighbour_set is not None or path_share is not None):
            raise ValueError("this policy reads the flat observation layout: no neighbour_set or path_share.")
        if k and (neighbour_set is None or path_share is None):
            raise ValueError(f"this policy reads the neighbour-set layout (neighbours={k}): give neighbour_set "
                             "and path_share (SwarmRuntime.observe_neighbours).")
        if k and (neighbour_set.shape != (*lead, k, 7) or path_share.shape != (*lead, 1)):
            raise ValueError(
                f"neighbour_set must be {(*lead, k, 7)} and path_share {(*lead, 1)} for observations "
                f"{tuple(observation.shape)}, got {tuple(neighbour_set.shape)} and {tuple(path_share.shape)}."
            )
        if observation.numel() == 0:
            return observation.new_zeros(*lead, 3)
        inputs = (observation.reshape(-1, self.observation_dim),)
        if k:
            inputs += (neighbour_set.reshape(-1, k, 7), path_share.reshape(-1, 1))
        return self.actor(*inputs).reshape(*lead, 3)

    def shield(self, action: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
        """The policy's proximity shield: ``action`` with the UAVs near another flying its fallback.

        :func:`~torchrl_ctfde.modules.shield.proximity_fallback` with the policy's
        ``shield_radius`` and ``action_center``; ``action`` itself for a policy without a shield.
        ``action`` and ``position``: ``[*B, n, 3]``.
        """
        if self._fallback is None:
            return action
        return proximity_fallback(action, position, self.spec.shield_radius, self._fallback)

    @torch.no_grad()
    def act(self, position, velocity, start, goal, hazard_position=None, hazard_mask=None, *,
            hazard_radius: float | None = None, parked=None, path_length=None, validate: bool = True) -> Decision:
        """Decides for every UAV.

        Args:
            position, velocity, start, goal: ``[*B, n, 3]`` (world frame, metres and m/s).
            hazard_position: ``[*B, K, 3]`` hazard centres (default: none).
            hazard_mask: ``[*B, K]`` bool, slots in use (default: all).
            hazard_radius: radius of every hazard (a number; default: the trained ``rho_o``), or
                ``[*B, K]``, one radius per hazard.
            parked: ``[*B, n]`` bool, UAVs that hold their position (arrived). Default: the UAVs
                within ``d_com`` of their goal now; pass the latched flags to match an env.
            path_length: ``[*B, n]``, the path each UAV has flown (read by the neighbour-set
                layout and planners; unused otherwise). Default: the runtime's own count (class
                docstring), which this call advances; given, it is used and the count is left alone.
            validate: check shapes and finiteness (one host sync).

        Returns:
            :class:`Decision` with ``[*B, n, ...]`` tensors.
        """
        position, velocity, start, goal = _vectors(position=position, velocity=velocity, start=start, goal=goal)
        lead = position.shape[:-1]
        hazard_position, hazard_mask = _hazards(hazard_position, hazard_mask, lead[:-1])
        if validate:
            for name, x in (("velocity", velocity), ("start", start), ("goal", goal)):
                if x.shape != position.shape:
                    raise ValueError(
                        f"{name} must have the shape of position {tuple(position.shape)}, got {tuple(x.shape)}."
                    )
            if hazard_position.shape[:-2] != lead[:-1] or hazard_mask.shape != hazard_position.shape[:-1]:
                raise ValueError(
                    f"hazard_position [*B, K, 3] and hazard_mask [*B, K] must share the batch dims {tuple(lead[:-1])}, "
                    f"got {tuple(hazard_position.shape)} and {tuple(hazard_mask.shape)}."
                )
            hz = torch.where(hazard_mask.unsqueeze(-1), hazard_position, torch.zeros_like(hazard_position))
            _check_finite(position=position, velocity=velocity, start=start, goal=goal, hazard_position=hz)
        cfg, radii = self.hazard_radii(hazard_radius, hazard_mask)
        if parked is None:
            parked = (position - goal).norm(dim=-1) < cfg.d_com
        else:
            parked = torch.as_tensor(parked, dtype=torch.bool).expand(lead)
        flown = None
        if self.counts_path:
            if path_length is None:
                path_length, flown = self._flown(position)
            else:
                path_length = _path_lengths(path_length, lead, validate)
        else:
            path_length = None
        if position.shape[-2] == 0:
            decision = Decision(position.clone(), position.clone(), position.clone(),
                                position.new_zeros(*lead, self.observation_dim))
        elif (self._aot is not None and cfg is self.scenario and radii is None
                and position.dim() == 2 and position.shape[0] >= 2):
            decision = self._aot(position, velocity, start, goal, hazard_position, hazard_mask, parked, path_length)
        else:
            decision = Decision(*self._decide_fn(cfg, position, velocity, start, goal, hazard_position, hazard_mask,
                                                 parked, radii, path_length))
        if flown is not None:  # counted once the decision is made
            self._path = flown
        return decision

    def plan(self, cfg, position, velocity, start, goal, hazard_position, hazard_mask, parked, hazard_radius,
             path_length) -> torch.Tensor:
        """The planner's actions ``[*B, n, 3]`` in scenario ``cfg``, from the state of :meth:`act` (``[*B, n, 3]``,
        ``[*B, K, 3]``, ``[*B, K]``, ``[*B, n]``; ``hazard_radius``: ``[*B, K]`` or ``None``, ``cfg.rho_o``)."""
        planner = self._planners.get(cfg.rho_o)
        if planner is None:  # the same planner in the scenario of another hazard radius
            planner = self._planners[cfg.rho_o] = copy.copy(self.planner)
            planner.scenario = cfg
        radius = torch.full(hazard_mask.shape, cfg.rho_o) if hazard_radius is None else hazard_radius
        agents = TensorDict({"position": position, "velocity": velocity, "start": start, "goal": goal,
                             "info": {"path_length": path_length.unsqueeze(-1), "reached": parked.unsqueeze(-1)}},
                            batch_size=position.shape[:-1])
        hazards = TensorDict({"position": hazard_position, "mask": hazard_mask.unsqueeze(-1),
                              "radius": radius.to(position.dtype).unsqueeze(-1)}, batch_size=hazard_mask.shape)
        state = TensorDict({"agents": agents, "hazards": hazards}, batch_size=position.shape[:-2])
        return planner(state).get(("agents", "action"))

    def _decide(self, cfg, position, velocity, start, goal, hazard_position, hazard_mask, parked, hazard_radius=None,
                path_length=None):
        if self.planner is not None:
            inputs = (position.new_zeros(*position.shape[:-1], 0),)
            action = self.plan(cfg, position, velocity, start, goal, hazard_position, hazard_mask, parked,
                               hazard_radius, path_length)
        else:
            inputs = (self.observe(position, start, goal, velocity, hazard_position, hazard_mask),)
            if self.neighbour_set is not None:
                inputs += self.observe_neighbours(position, velocity, path_length)
            action = self.shield(self.policy(*inputs), position)
        command, ubar, _ = swarm_ifds_command(
            cfg, position, velocity, goal, action, hazard_position, hazard_mask, local=self.local, parked=parked,
            hazard_radius=hazard_radius,
        )
        return command, ubar, action, *inputs

    def warmup(self, n_uavs: int = 4, n_hazards: int = 3) -> float:
        """Runs one decision on a dummy swarm of ``n_uavs`` (compiling it when ``compile=True``, or a compiled
        lookahead's rollouts for that many UAVs); returns seconds."""
        import time

        t0 = time.perf_counter()
        hazards = torch.stack([torch.linspace(-2.0, 2.0, n_hazards), torch.zeros(n_hazards),
                               torch.full((n_hazards,), 2.0)], -1)
        self.act(*example_swarm(n_uavs, 0.0), hazards, path_length=torch.zeros(n_uavs))  # the count stays
        return time.perf_counter() - t0


class UAVRuntime:
    """The decision of one UAV from its own state and its neighbours' messages.

    A UAV knows its position, velocity, start and goal, senses the hazards around it and receives
    from its neighbours their position, velocity and observation ``z^j``
    (:meth:`observe`, what it broadcasts in turn). For the command to be the one the swarm-wide
    runtime (and the env) gives, the messages must come from every UAV within ``d_nei`` and,
    with a mean field, within its radius (every UAV when that radius is ``None``); messages from
    farther UAVs are filtered out like the env does.

    For the neighbour-set layout the UAV's ``k`` nearest neighbours are taken from the messages
    (their positions and velocities) and its path length is this runtime's state, accumulated
    from the successive positions given to :meth:`act` (from ``0`` after construction or
    :meth:`reset`), unless ``act`` is given ``path_length``.

    Args:
        runtime: a :class:`SwarmRuntime` (its actor, config and scenario are shared).

    Examples:
        >>> import torch
        >>> from torchrl_ctfde.deploy import SwarmRuntime, UAVRuntime, make_checkpoint
        >>> from torchrl_ctfde.modules.actor_critic import make_actor
        >>> ckpt = make_checkpoint(make_actor(57, num_cells=[32]), observation_dim=57, num_cells=[32],
        ...                        mean_field={"radius": 2.0}, scenario={})
        >>> swarm = SwarmRuntime.from_checkpoint(ckpt)
        >>> uav = UAVRuntime(swarm)
        >>> p = torch.tensor([[-4.0, 0.0, 2.0], [-4.0, 1.0, 2.0]]); v = torch.zeros(2, 3)
        >>> goal = p + torch.tensor([8.0, 0.0, 0.0]); hz = torch.tensor([[-3.0, 0.5, 2.0]])
        >>> z1 = uav.observe(p[1], p[1], goal[1], v[1], hz)  # UAV 1's message
        >>> mine = uav.act(p[0], v[0], p[0], goal[0], p[1:], v[1:], z1[None], hz, swarm_size=2)
        >>> torch.allclose(mine.command, swarm.act(p, v, p, goal, hz).command[0])
        True
    """

    def __init__(self, runtime: SwarmRuntime):
        if runtime.planner is not None:
            raise ValueError("UAVRuntime runs an actor; a planner runtime decides for the swarm (SwarmRuntime.act).")
        self.runtime = runtime
        self._path = None  # neighbour-set layout: (last position [3], path length [])

    def reset(self) -> None:
        """Starts the flown path anew (a new flight): the next :meth:`act` counts it from ``0``."""
        self._path = None

    def observe(self, position, start, goal, velocity, hazard_position=None, hazard_mask=None) -> torch.Tensor:
        """This UAV's observation ``z^i`` (``[12 + 4 k]``): its message to its neighbours."""
        rows = [x.reshape(1, 3) for x in _vectors(position=position, start=start, goal=goal, velocity=velocity)]
        hazard_position, hazard_mask = _hazards(hazard_position, hazard_mask)
        z = scenario_observation(self.runtime.scenario, *rows, hazard_position.reshape(-1, 3), hazard_mask.reshape(-1),
                                 self.runtime.n_slots)
        return z[0]

    @torch.no_grad()
    def act(self, position, velocity, start, goal, neighbour_position=None, neighbour_velocity=None,
            neighbour_observation=None, hazard_position=None, hazard_mask=None, *,
            hazard_radius: float | None = None, parked: bool | None = None,
            swarm_size: int | None = None, path_length: float | None = None) -> Decision:
        """Decides for this UAV.

        Args:
            position, velocity, start, goal: ``[3]``, this UAV's state.
            neighbour_position, neighbour_velocity: ``[m, 3]``, the neighbours' messages.
            neighbour_observation: ``[m, 12 + 4 k]``, their observations (needed with a mean field).
            hazard_position: ``[K, 3]``; hazard_mask: ``[K]`` bool (default: all).
            hazard_radius: radius of every hazard (a number; default: the trained ``rho_o``), or
                ``[K]``, one radius per hazard.
            parked: hold position (arrived); default: within ``d_com`` of the goal now.
            swarm_size: number of UAVs in the swarm, for the mean field's normalised neighbour
                count (default: ``m + 1``, every UAV heard from).
            path_length: the path this UAV has flown (the neighbour-set layout's path share;
                unused otherwise). Default: this runtime's own count, which the call advances;
                given, it is used and the count is left alone.

        Returns:
            :class:`Decision` of ``[3]`` tensors (``observation``: ``[observation_dim]``).
        """
        rt = self.runtime
        position, velocity, start, goal = (
            x.reshape(3) for x in _vectors(position=position, velocity=velocity, start=start, goal=goal)
        )
        nb_pos = torch.zeros(0, 3) if neighbour_position is None else neighbour_position
        nb_pos = _as_tensor("neighbour_position", nb_pos, (3,)).reshape(-1, 3)
        m = nb_pos.shape[0]
        nb_vel = torch.zeros_like(nb_pos) if neighbour_velocity is None else _as_tensor(
            "neighbour_velocity", neighbour_velocity, (3,)).reshape(-1, 3)
        if nb_vel.shape[0] != m:
            raise ValueError(f"neighbour_velocity must have {m} rows like neighbour_position, got {nb_vel.shape[0]}.")
        hz, hz_mask = _hazards(hazard_position, hazard_mask)
        hz, hz_mask = hz.reshape(-1, 3), hz_mask.reshape(-1)
        _check_finite(position=position, velocity=velocity, start=start, goal=goal,
                      neighbour_position=nb_pos, neighbour_velocity=nb_vel)
        cfg, radii = rt.hazard_radii(hazard_radius, hz_mask)
        z = self.observe(position, start, goal, velocity, hz, hz_mask)
        if rt.mean_field is not None:
            if m and neighbour_observation is None:
                raise ValueError(
                    "neighbour_observation is required: the policy extends its observation by a mean field."
                )
            base_dim = z.shape[-1]
            nb_obs = (
                z.new_zeros(0, base_dim)
                if neighbour_observation is None
                else _as_tensor("neighbour_observation", neighbour_observation, (base_dim,)).reshape(-1, base_dim)
            )
            if nb_obs.shape[0] != m:
                raise ValueError(
                    f"neighbour_observation must have {m} rows like neighbour_position, got {nb_obs.shape[0]}."
                )
            group_pos = torch.cat([position[None], nb_pos])
            td = TensorDict({_OBS: torch.cat([z[None], nb_obs]), _POS: group_pos}, batch_size=[m + 1])
            obs = rt.mean_field(td).get(_OBS)[0]
            mf = rt.mean_field[0]
            if mf.count_feature and mf.normalize_count is True and m:
                # the transform normalises by the group heard from (m); the policy by the swarm
                size = m + 1 if swarm_size is None else int(swarm_size)
                if size < m + 1:
                    raise ValueError(f"swarm_size={swarm_size} is smaller than the {m + 1} UAVs heard from.")
                obs = torch.cat([obs[:-1], obs[-1:] * (m / max(size - 1, 1))])
        else:
            obs = z
        group_pos, inputs, flown = torch.cat([position[None], nb_pos]), (obs[None],), None
        if rt.neighbour_set is not None:
            if path_length is None:
                last = self._path
                length = position.new_zeros(()) if last is None else last[1] + (position - last[0]).norm()
                flown = position.clone(), length
            else:
                length = _path_lengths(path_length, ())
            # row 0's set among the UAVs heard from (the function keeps those within d_nei)
            nset, share = rt.observe_neighbours(group_pos, torch.cat([velocity[None], nb_vel]), length.expand(m + 1))
            inputs += (nset[:1], share[:1])
        # the shield of the UAV's row among its neighbours (row 0)
        action = rt.shield(rt.policy(*inputs).expand(m + 1, 3), group_pos)[:1]
        if parked is None:
            parked = bool((position - goal).norm() < cfg.d_com)
        # row 0 is this UAV; the neighbours' rows are only there as its obstacles
        command, ubar, _ = swarm_ifds_command(
            cfg, torch.cat([position[None], nb_pos]), torch.cat([velocity[None], nb_vel]),
            torch.cat([goal[None], nb_pos]), action.expand(m + 1, 3), hz, hz_mask, local=rt.local,
            parked=(torch.arange(m + 1) == 0) & bool(parked), hazard_radius=radii,
        )
        if flown is not None:
            self._path = flown
        return Decision(command[0], ubar[0], action[0], obs, *(x[0] for x in inputs[1:]))


def load_decision(path: str | os.PathLike, runtime: SwarmRuntime) -> Callable[..., Decision]:
    """The package of :func:`~torchrl_ctfde.deploy.compile_decision` at ``path`` as ``runtime``'s decision of one swarm.

    The callable takes ``(position, velocity, start, goal, hazard_position, hazard_mask, parked,
    path_length)`` (``path_length`` ``[n]``: the neighbour-set layout's, ignored otherwise) of 2
    or more UAVs among hazards of the trained radius and returns a :class:`Decision`;
    ``SwarmRuntime(..., decision=path)`` loads it. A package compiled for another policy,
    scenario or mode (commands differing from ``runtime``'s on a test swarm) raises ``ValueError``.

    Examples:
        >>> from torchrl_ctfde.deploy import SwarmRuntime, load_decision
        >>> decide = load_decision("decision.pt2", SwarmRuntime.load("policy.pt2"))  # doctest: +SKIP
    """
    from torch import _inductor

    package = _inductor.aoti_load_package(os.fspath(path))

    sets = runtime.neighbour_set is not None

    def decide(position, velocity, start, goal, hazard_position, hazard_mask, parked, path_length=None) -> Decision:
        hazard_position, hazard_mask = pad_hazards(hazard_position, hazard_mask, runtime.n_slots + 1)
        extra = (path_length,) if sets else ()
        return Decision(*package(position, velocity, start, goal, hazard_position, hazard_mask, parked, *extra))

    swarm, hz = example_swarm(5, 0.2), torch.tensor([[0.0, 0.6, 2.2], [1.0, -0.5, 1.8]])
    parked, flown = torch.zeros(5, dtype=torch.bool), torch.linspace(0.0, 40.0, 5)
    ref = runtime.act(*swarm, hz, parked=parked, path_length=flown).command
    got = decide(*swarm, hz, torch.ones(2, dtype=torch.bool), parked, flown).command
    if not torch.allclose(got, ref, atol=1e-4):
        raise ValueError(
            f"decision file {os.fspath(path)!r} does not match this policy (compiled for another policy, "
            f"scenario or mode?): commands differ by {float((got - ref).abs().max()):.3g}."
        )
    return decide
