"""The batched stochastic multi-UAV pathfinding environment of the paper (section III-C, IV-A, V-A)."""
from __future__ import annotations

from typing import NamedTuple, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_ctfde.envs.dynamics import PointMassConfig, PointMassDynamics
from torchrl_ctfde.envs.observation import observation_dim, scenario_observation
from torchrl_ctfde.envs.planning import swarm_ifds_command
from torchrl_ctfde.envs.reward import path_reward
from torchrl_ctfde.envs.scenario import (
    ScenarioConfig,
    draw_hazard_randoms,
    place_hazards,
    sample_goals,
    sample_hazards,
    sample_starts,
)
from torchrl_ctfde.validation import MODES, check_choice, check_int, check_number, require

__all__ = ["UAVPathfindingEnv", "ACTION_LOW", "ACTION_HIGH", "Transition", "transition"]

#: Action box of the authors' code for ``(psi, theta, phi)``.
ACTION_LOW, ACTION_HIGH = 0.1, 3.0
# on CPU a C++ wrapper around the fused kernels saves about 60 us of Python per step at 1 env
_COMPILE_OPTIONS = {"cpu": {"cpp_wrapper": True}}
_DYNAMICS = ("kinematic", "point_mass")


class Transition(NamedTuple):
    """What :func:`transition` returns: the state after a step and the step's outputs."""

    position: torch.Tensor
    velocity: torch.Tensor
    path_length: torch.Tensor
    arrived: torch.Tensor
    contact_hazard: torch.Tensor
    contact_uav: torch.Tensor
    collisions: torch.Tensor
    reward: torch.Tensor
    events: torch.Tensor
    violation: torch.Tensor
    observation: torch.Tensor


def transition(
    cfg: ScenarioConfig,
    dynamics: PointMassDynamics | None,
    pos: torch.Tensor,
    vel: torch.Tensor,
    start: torch.Tensor,
    goal: torch.Tensor,
    action: torch.Tensor,
    hz_pos: torch.Tensor,
    hz_mask: torch.Tensor,
    arrived: torch.Tensor,
    path_len: torch.Tensor,
    contact_h: torch.Tensor,
    contact_u: torch.Tensor,
    collisions: torch.Tensor,
    local: bool | torch.Tensor,
    n_slots: int,
    position_command: torch.Tensor | None = None,
    max_speed: float = 1.0,
):
    """One env transition on raw tensors (no hazard redraw): plan, move, reward, contacts.

    A pure function of its inputs, so :class:`UAVPathfindingEnv` can run it eagerly or compiled.
    With ``position_command`` (``[*B, n, 3]``, from a non-IFDS planner) the IFDS step is replaced
    by "fly toward the command, at most ``max_speed * dt`` per step"; ``action`` is then unused.

    Returns:
        a :class:`Transition`: the state after the step (position, velocity, path length,
        arrivals, contacts, running collision count) and the step's reward, contact onsets
        (``events``), constraint violations and observation.
    """
    n = pos.shape[-2]
    if position_command is None:
        command, ubar, _ = swarm_ifds_command(
            cfg, pos, vel, goal, action, hz_pos, hz_mask, local=local, parked=arrived
        )
    else:
        delta = position_command - pos
        delta = delta * (max_speed * cfg.dt / delta.norm(dim=-1, keepdim=True).clamp(min=1e-12)).clamp(max=1.0)
        ubar = torch.where(arrived.unsqueeze(-1), torch.zeros_like(delta), delta / cfg.dt)
        command = pos + ubar * cfg.dt
    if dynamics is None:
        new_pos, new_vel = command, ubar
    else:
        new_pos, new_vel = dynamics.step(pos, vel, command, ubar)
    segment = (new_pos - pos).norm(dim=-1)
    path_len = path_len + segment
    uav_dist = (new_pos.unsqueeze(-2) - new_pos.unsqueeze(-3)).norm(dim=-1)
    hz_dist = (new_pos.unsqueeze(-2) - hz_pos.unsqueeze(-3)).norm(dim=-1)
    not_self = ~torch.eye(n, dtype=torch.bool, device=pos.device)
    hz_present = hz_mask.unsqueeze(-2).expand_as(hz_dist)
    reward, reached, violation = path_reward(
        cfg, new_pos, start, goal, hz_dist, hz_present, uav_dist, not_self, segment, path_len, arrived
    )
    new_contact_h = hz_present & (hz_dist < cfg.rho_ik)
    new_contact_u = not_self & (uav_dist < cfg.rho_ij)
    hz_onsets = (new_contact_h & ~contact_h).sum(-1)
    uav_onsets = new_contact_u & ~contact_u
    events = hz_onsets + uav_onsets.sum(-1)  # every UAV's own contact onsets
    # the running count charges a UAV-UAV contact to the lower-index UAV of the pair only (triu:
    # j > i), so its sum over the UAVs counts each pair contact once (the tables' Co.)
    counted = hz_onsets + uav_onsets.triu(1).sum(-1)
    obs = scenario_observation(cfg, new_pos, start, goal, new_vel, hz_pos, hz_mask, n_slots, hazard_distance=hz_dist)
    return Transition(
        new_pos, new_vel, path_len, reached, new_contact_h, new_contact_u, collisions + counted,
        reward, events, violation, obs,
    )


class UAVPathfindingEnv(EnvBase):
    """Multi-UAV pathfinding among randomly re-drawn hazards, planned by IFDS with learned parameters.

    ``I = n_uavs`` UAVs (orbs of radius ``rho_u``) fly from their starts to ``D = n_targets``
    shared target areas while ``3`` to ``5`` spherical hazards (radius ``rho_o``) are re-drawn at
    random places every ``change_interval`` (``V``) steps, never enclosing a UAV. Each step, every
    UAV's action ``a^i = (psi, theta, phi)`` sets the repulsive and tangential parameters and the
    tangent direction of the interfered fluid dynamical system (eq. 9.1); the IFDS flow around the
    neighbouring UAVs and hazards gives the next position command (eq. 9.2), which the UAV reaches
    (``dynamics="kinematic"``) or tracks with a position controller under gravity and drag
    (``dynamics="point_mass"``). The reward is the paper's ``r_path = r_int + r_avo + r_con``
    (eq. 13), per agent. Everything is batched over ``num_envs`` and vectorised in torch.

    Modes (the paper's section III):

    * ``"ctpde"``: the centralised planner computes the next positions from every UAV's position
      (all other UAVs are IFDS obstacles). With ``planner_dropout > 0`` a UAV loses its link to
      the planner on that fraction of steps and falls back to the UAVs it senses itself (those
      within ``d_nei``), the ablation of Fig. 5.
    * ``"ctfde"``: each UAV computes its own IFDS step from the neighbours within ``d_nei`` that
      it communicates with; its observation is meant to be extended by ``MeanFieldTransform``.

    Keys (TorchRL multi-agent layout, group ``"agents"`` with shape ``[num_envs, n_uavs]``):

    * ``("agents", "observation")``: ``z^i = (p^i, p^{i,s}, p^{i,e}, v^i, hazards)`` of eq. (7):
      own position, start, goal and velocity, then for the ``n_observed_hazards`` nearest
      neighbouring hazards (within ``d_nei``) their position relative to the UAV and a presence
      flag (zeros for empty slots). Size ``12 + 4 * n_observed_hazards``.
    * ``("agents", "position" | "velocity" | "start" | "goal")``: ``[..., 3]``.
    * ``("agents", "action")``: ``(psi, theta, phi)`` in ``[0.1, 3.0]^3``.
    * ``("agents", "reward")``, ``("agents", "done" | "terminated" | "truncated")``: ``[..., 1]``;
      the agent-level done flags repeat the episode's. A UAV that has reached its target area
      is parked there (its IFDS flow is zero on its goal) and earns zero reward from then on;
      ``r_b`` is paid on its arrival step.
    * ``("agents", "info", ...)``: ``collision`` (this UAV's new contacts this step: entering a
      hazard or touching a UAV; both UAVs of a pair see their contact), ``collisions`` (running
      count of contact onsets in which each UAV-UAV contact is charged to the lower-index UAV of
      the pair, so its sum over the UAVs, the tables' "Co.", counts every hazard contact and
      every pair contact once), ``reached``,
      ``violation`` (a path constraint of eq. 3-5 broken this step), ``path_length``,
      ``distance_to_goal``.
    * ``("hazards", "position" | "radius" | "mask")``: ``[num_envs, K_max, ...]``, the current
      hazards (``mask`` marks the slots in use), for planners and plots.
    * ``("targets", "position")``: ``[num_envs, n_targets, 3]`` the target area centres.
    * root ``done``, ``terminated`` (every UAV has come within ``d_com`` of its goal), ``truncated``
      (``max_steps`` reached): ``[num_envs, 1]``.
    * root ``instance_seed``: ``[num_envs]`` int64, the seeded instance each env replays (``-1``:
      drawn from the env's own generator).

    Scripted scenes go through ``reset`` the same way (TorchRL's reset-with-state pattern: the
    entries are in the state spec, so they pass through transforms, ``TransformedEnv`` and a
    collector's ``reset``): ``("agents", "start")`` and ``("agents", "goal")`` (and optionally
    ``("hazards", "position" | "mask")``, ``("agents", "position" | "velocity")``,
    ``("targets", "position")``; :data:`SCENE_KEYS`) in ``env.reset(td, set_state=True)`` put
    every env (or those of ``"_reset"``) into that scene, with the hazard redraws of
    ``instance_seed`` if given, of the env's generator otherwise
    (:func:`~torchrl_ctfde.evaluation.reset_scene`). ``reset()`` without a tensordict, a collector's
    partial reset and ``reset(td, set_state=False)`` ignore them; TorchRL 0.14 still honours state
    keys in a reset tensordict when ``set_state`` is not given (with a ``FutureWarning``), so pass
    ``set_state=False`` to reset from a carried-over tensordict.

    Seeded instances: ``env.reset(TensorDict(instance_seed=seeds), set_state=True)`` (or
    :func:`~torchrl_ctfde.evaluation.reset_instances`) makes env ``b`` fly instance ``seeds[b]``
    exactly as ``UAVPathfindingEnv(num_envs=1, seed=seeds[b])`` does: same starts, goals and first
    hazards, and the same random draws at every hazard redraw, whatever the batch size and
    whatever the other envs do (the draws of each seed are taken once from a generator seeded
    with it, in that env's order, and cached). So any number of methods, grid points or training
    seeds can be flown side by side on the same instances in one batch. This goes through
    ``TransformedEnv``, ``SerialEnv`` and ``ParallelEnv`` (the seed is the env's state spec); a
    plain ``reset`` (or a collector's partial reset) draws fresh instances from the generator.
    With ``planner_dropout > 0`` the link drops are drawn from the env's generator, not the
    instance's.

    Args:
        num_envs: number of independent instances stepped together (batch size).
        n_uavs: number of UAVs ``I`` (the paper: 6).
        n_targets: number of target areas ``D <= I`` (the paper: 4).
        n_hazards: ``(k_min, k_max)`` number of hazards drawn at each change, or an int.
        change_interval: ``V``, steps between hazard redraws (the paper trains at 15).
        mode: ``"ctpde"`` or ``"ctfde"``.
        dynamics: ``"kinematic"`` or ``"point_mass"``.
        max_steps: episode length ``t_max`` before truncation.
        scenario: :class:`ScenarioConfig` (radii, reward constants, constraints, world box).
        point_mass: :class:`PointMassConfig` for ``dynamics="point_mass"``.
        planner_dropout: in ``[0, 1]``, CTPDE only: probability per UAV and step that the
            centralised planner link is down.
        n_observed_hazards: hazard slots in the observation (default ``k_max``).
        validate_actions: check every action for shape, NaN and box (one host sync per step).
        compile_transition: run the transition through ``torch.compile`` (inductor fuses the whole step into
            a few kernels, called from a C++ wrapper on CPU: much faster steps after a compile of
            tens of seconds on first use).
        device: torch device.
        seed: seed of the env's own generator (scenarios, hazards); ``None`` draws one.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_ctfde.envs import UAVPathfindingEnv
        >>> env = UAVPathfindingEnv(num_envs=4, n_uavs=6, n_targets=4, change_interval=15, seed=0)
        >>> check_env_specs(env)
        >>> td = env.rollout(10)
        >>> td["next", "agents", "reward"].shape
        torch.Size([4, 10, 6, 1])
        >>> td["hazards", "position"].shape
        torch.Size([4, 10, 5, 3])
    """

    batch_locked = True
    _supports_set_state = True  # reset(TensorDict(instance_seed=...), set_state=True) replays seeded instances

    def __init__(
        self,
        num_envs: int = 1,
        n_uavs: int = 6,
        n_targets: int = 4,
        n_hazards: int | Sequence[int] = (3, 5),
        change_interval: int = 15,
        mode: str = "ctpde",
        dynamics: str = "kinematic",
        max_steps: int = 500,
        scenario: ScenarioConfig | None = None,
        point_mass: PointMassConfig | None = None,
        planner_dropout: float = 0.0,
        n_observed_hazards: int | None = None,
        validate_actions: bool = True,
        compile_transition: bool = False,
        device: torch.device | str = "cpu",
        seed: int | None = None,
    ):
        num_envs = check_int("num_envs", num_envs)
        self.n_uavs = check_int("n_uavs", n_uavs)
        self.n_targets = check_int("n_targets", n_targets)
        require(self.n_targets <= self.n_uavs, "n_targets", f"in [1, n_uavs={self.n_uavs}]", n_targets)
        if isinstance(n_hazards, (int, float)) and not isinstance(n_hazards, bool):
            n_hazards = (n_hazards, n_hazards)
        if len(tuple(n_hazards)) != 2:
            raise ValueError(f"n_hazards must be an int or a (k_min, k_max) pair, got {n_hazards!r}.")
        k_min = check_int("n_hazards[0]", n_hazards[0], minimum=0)
        k_max = check_int("n_hazards[1]", n_hazards[1], minimum=max(k_min, 1))
        self.n_hazards = (k_min, k_max)
        self.change_interval = check_int("change_interval", change_interval)
        self.max_steps = check_int("max_steps", max_steps)
        check_choice("mode", mode, MODES)
        check_choice("dynamics", dynamics, _DYNAMICS)
        check_number("planner_dropout", planner_dropout, 0, 1)
        if planner_dropout > 0 and mode != "ctpde":
            raise ValueError(f"planner_dropout only applies to mode='ctpde', got mode={mode!r}.")
        self.n_observed_hazards = check_int(
            "n_observed_hazards", k_max if n_observed_hazards is None else n_observed_hazards, minimum=0
        )
        if scenario is not None and not isinstance(scenario, ScenarioConfig):
            raise TypeError(f"scenario must be a ScenarioConfig, got {type(scenario).__name__}.")
        if point_mass is not None and not isinstance(point_mass, PointMassConfig):
            raise TypeError(f"point_mass must be a PointMassConfig, got {type(point_mass).__name__}.")
        self.scenario = scenario if scenario is not None else ScenarioConfig()
        self.mode = mode
        self.dynamics = dynamics
        self.planner_dropout = float(planner_dropout)
        self.validate_actions = bool(validate_actions)
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.num_envs = num_envs
        self._dynamics = (
            PointMassDynamics(point_mass if point_mass is not None else PointMassConfig(), self.scenario.dt)
            if dynamics == "point_mass"
            else None
        )
        self._transition = (
            torch.compile(transition, dynamic=False, options=_COMPILE_OPTIONS.get(self.device.type))
            if compile_transition else transition
        )
        self._gen = torch.Generator(device=self.device)
        self._set_seed(seed)
        self._make_specs()
        self._init_state()

    # ------------------------------------------------------------------ specs and state
    @property
    def observation_dim(self) -> int:
        """Size of ``("agents", "observation")``'s last dim."""
        return observation_dim(self.n_observed_hazards)

    def _make_specs(self) -> None:
        B, n, K, D = self.num_envs, self.n_uavs, self.n_hazards[1], self.n_targets
        dev = self.device
        f = torch.float32

        def vec(*shape, dtype=f):
            return Unbounded(shape=(B, *shape), dtype=dtype, device=dev)

        def flag(*shape):
            return Categorical(2, shape=(B, *shape), dtype=torch.bool, device=dev)

        info = Composite(
            collision=vec(n, 1, dtype=torch.int64),
            collisions=vec(n, 1, dtype=torch.int64),
            reached=flag(n, 1),
            violation=flag(n, 1),
            path_length=vec(n, 1),
            distance_to_goal=vec(n, 1),
            shape=(B, n),
            device=dev,
        )
        agents = Composite(
            observation=vec(n, self.observation_dim),
            position=vec(n, 3),
            velocity=vec(n, 3),
            start=vec(n, 3),
            goal=vec(n, 3),
            info=info,
            shape=(B, n),
            device=dev,
        )
        hazards = Composite(
            position=vec(K, 3),
            radius=vec(K, 1),
            mask=flag(K, 1),
            shape=(B, K),
            device=dev,
        )
        targets = Composite(position=vec(D, 3), shape=(B, D), device=dev)
        # the seed of the instance each env replays (-1: drawn from the env's generator): reported
        # every step, and the state reset(..., set_state=True) reads
        seed_spec = Unbounded(shape=(B,), dtype=torch.int64, device=dev)
        self.observation_spec = Composite(
            agents=agents, hazards=hazards, targets=targets, instance_seed=seed_spec, shape=(B,), device=dev
        )
        self.action_spec = self._agents_spec(
            action=Bounded(ACTION_LOW, ACTION_HIGH, shape=(B, n, 3), dtype=f, device=dev)
        )
        self.reward_spec = self._agents_spec(reward=vec(n, 1))
        self.done_spec = Composite(
            done=flag(1),
            terminated=flag(1),
            truncated=flag(1),
            agents=Composite(done=flag(n, 1), terminated=flag(n, 1), truncated=flag(n, 1), shape=(B, n), device=dev),
            shape=(B,),
            device=dev,
        )
        # the reset-with-state entries (TorchRL's pattern): a seeded instance, or a scripted scene
        # read from the same keys the env writes (so they pass TransformedEnv's selection of state keys)
        obs = self.observation_spec
        state = Composite(instance_seed=seed_spec.clone(), shape=(B,), device=dev)
        for group in {key[0] for key in self.SCENE_KEYS.values()}:  # sub-composites keep their batch dims
            state[group] = Composite(shape=obs[group].shape, device=dev)
        for key in self.SCENE_KEYS.values():
            state[key] = obs[key].clone()
        self.state_spec = state
        self._not_self = ~torch.eye(n, dtype=torch.bool, device=dev)

    def _agents_spec(self, **specs) -> Composite:
        """``Composite(agents=Composite(**specs))`` in the env's layout (``[num_envs]``, ``[num_envs, n_uavs]``)."""
        B, n, dev = self.num_envs, self.n_uavs, self.device
        return Composite(agents=Composite(**specs, shape=(B, n), device=dev), shape=(B,), device=dev)

    def _init_state(self) -> None:
        B, n, K, D = self.num_envs, self.n_uavs, self.n_hazards[1], self.n_targets
        z = dict(device=self.device, dtype=torch.float32)
        self._pos = torch.zeros(B, n, 3, **z)
        self._vel = torch.zeros(B, n, 3, **z)
        self._start = torch.zeros(B, n, 3, **z)
        self._goal = torch.zeros(B, n, 3, **z)
        self._targets = torch.zeros(B, D, 3, **z)
        self._path_len = torch.zeros(B, n, **z)
        self._steps = torch.zeros(B, dtype=torch.int64, device=self.device)
        self._hz_pos = torch.zeros(B, K, 3, **z)
        self._hz_mask = torch.zeros(B, K, dtype=torch.bool, device=self.device)
        self._contact_h = torch.zeros(B, n, K, dtype=torch.bool, device=self.device)
        self._contact_u = torch.zeros(B, n, n, dtype=torch.bool, device=self.device)
        self._collisions = torch.zeros(B, n, dtype=torch.int64, device=self.device)
        self._arrived = torch.zeros(B, n, dtype=torch.bool, device=self.device)
        self._hz_radius = torch.full((B, K, 1), self.scenario.rho_o, **z)
        self._instance_seed = torch.full((B,), -1, dtype=torch.int64, device=self.device)

    def _set_seed(self, seed: int | None):
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_().item())
        self._gen.manual_seed(int(seed))
        return seed

    # ------------------------------------------------------------------ reset
    def _reset(self, tensordict: TensorDictBase | None = None, set_state: bool = False, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None:
            mask = tensordict.get("_reset", None)
            if mask is None:
                agent_reset = tensordict.get(("agents", "_reset"), None)
                if agent_reset is not None:
                    mask = agent_reset.reshape(self.num_envs, -1).any(-1)
            else:
                mask = mask.reshape(self.num_envs)
        seeds = scene = None
        if set_state:
            seeds = None if tensordict is None else tensordict.get("instance_seed", None)
            given = set() if tensordict is None else set(tensordict.keys(True))
            if any(k in given for k in self.SCENE_KEYS.values()):
                scene = tensordict
            if seeds is None and scene is None:
                raise ValueError(
                    "reset(set_state=True) needs an 'instance_seed' entry ([num_envs] int64: the seed of the "
                    "instance each env replays) or a scripted scene (('agents', 'start'), ('agents', 'goal'), ...)."
                )
            if seeds is not None and scene is not None and bool((torch.as_tensor(seeds) == -1).all()):
                seeds = None  # a scene in a carried-over tensordict of unseeded instances: redraws from the generator
            if seeds is not None:
                seeds = self._check_seeds(seeds)
        if mask is None or bool(mask.all()):
            idx = None
            m = self.num_envs
        else:
            idx = mask.nonzero().squeeze(-1)
            m = idx.numel()
        if m:
            if seeds is not None:
                self._replay_instances(idx, seeds if idx is None else seeds[idx])
            elif scene is None:
                self._draw_instances(idx, m)
            if scene is not None:
                self._script_instances(idx, scene, keep_seeds=seeds is not None)
        zeros_b = torch.zeros(self.num_envs, 1, dtype=torch.bool, device=self.device)
        return self._output(self._observe(), self._arrived, torch.zeros_like(self._collisions),
                            torch.zeros_like(self._arrived), None, zeros_b, zeros_b)

    def _check_seeds(self, seeds) -> torch.Tensor:
        seeds = torch.as_tensor(seeds)
        if seeds.dtype.is_floating_point or seeds.dtype == torch.bool or seeds.numel() != self.num_envs:
            raise ValueError(
                f"instance_seed must hold one integer seed per env ({self.num_envs}), got "
                f"{seeds.dtype} of shape {tuple(seeds.shape)}."
            )
        seeds = seeds.reshape(self.num_envs).to(torch.int64)
        if bool((seeds < 0).any()):
            raise ValueError(f"instance_seed must be >= 0, got {seeds.min().item()}.")
        return seeds.to(self.device)

    def _draw_instances(self, idx: torch.Tensor | None, m: int) -> None:
        cfg, n, gen, dev = self.scenario, self.n_uavs, self._gen, self.device
        start = sample_starts(cfg, m, n, gen, dev)
        targets, goal, _ = sample_goals(cfg, m, n, self.n_targets, gen, dev)
        hz_pos, hz_mask = sample_hazards(cfg, m, self.n_hazards, start, goal, gen)
        self._commit_instances(idx, start, goal, targets, hz_pos, hz_mask, torch.full((m,), -1, device=dev))

    def _commit_instances(self, idx, start, goal, targets, hz_pos, hz_mask, seeds) -> None:
        fresh = {
            "_pos": start,
            "_start": start,
            "_goal": goal,
            "_targets": targets,
            "_hz_pos": hz_pos,
            "_hz_mask": hz_mask,
            "_instance_seed": seeds,
        }
        m = start.shape[0]
        for name in ("_vel", "_path_len", "_steps", "_contact_h", "_contact_u", "_collisions", "_arrived"):
            fresh[name] = torch.zeros_like(getattr(self, name)[:m])
        for name, value in fresh.items():
            setattr(self, name, value if idx is None else getattr(self, name).index_put((idx,), value))

    # ------------------------------------------------------------------ seeded instances
    @property
    def _redraws_per_episode(self) -> int:
        return self.max_steps // self.change_interval + 1

    def _instance_stream(self, seed: int) -> dict:
        """Instance ``seed`` as ``UAVPathfindingEnv(num_envs=1, seed=seed)`` draws it (cached).

        Its first scene and the random part of each of its hazard redraws, taken from a generator
        seeded with ``seed`` in the order that env takes them.
        """
        cache = self.__dict__.setdefault("_streams", {})
        stream = cache.get(seed)
        if stream is None:
            cfg, n, dev = self.scenario, self.n_uavs, self.device
            gen = torch.Generator(device=dev)
            gen.manual_seed(seed)
            start = sample_starts(cfg, 1, n, gen, dev)
            targets, goal, _ = sample_goals(cfg, 1, n, self.n_targets, gen, dev)
            hz_pos, hz_mask = sample_hazards(cfg, 1, self.n_hazards, start, goal, gen)
            draws = [draw_hazard_randoms(cfg, 1, self.n_hazards, gen, dev) for _ in range(self._redraws_per_episode)]
            stream = dict(
                start=start, goal=goal, targets=targets, hz_pos=hz_pos, hz_mask=hz_mask,
                candidates=torch.cat([c for c, _ in draws]), count=torch.cat([k for _, k in draws]),
            )
            cache[seed] = stream
        return stream

    def _replay_instances(self, idx: torch.Tensor | None, seeds: torch.Tensor) -> None:
        """Resets the envs ``idx`` (all when ``None``) to the seeded instances ``seeds``."""
        unique, inverse = torch.unique(seeds.cpu(), return_inverse=True)
        streams = [self._instance_stream(int(s)) for s in unique.tolist()]
        inverse = inverse.to(self.device)

        def pick(name):
            return torch.cat([st[name] for st in streams])[inverse]

        self._commit_instances(idx, pick("start"), pick("goal"), pick("targets"), pick("hz_pos"), pick("hz_mask"), seeds)
        # the redraw table of every seed in use, one row per seed
        in_use = torch.unique(self._instance_seed[self._instance_seed >= 0]).cpu().tolist()
        self._table_seeds = torch.tensor(in_use, dtype=torch.int64, device=self.device)
        self._table_candidates = torch.stack([self._instance_stream(s)["candidates"] for s in in_use])
        self._table_count = torch.stack([self._instance_stream(s)["count"] for s in in_use])

    def _replayed_draws(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The random part of the current hazard redraw of the replaying envs ``idx``."""
        row = torch.searchsorted(self._table_seeds, self._instance_seed[idx])
        r = (self._steps[idx] // self.change_interval - 1).clamp(0, self._redraws_per_episode - 1)
        return self._table_candidates[row, r], self._table_count[row, r]

    #: Entries of a scripted scene (names of :func:`~torchrl_ctfde.evaluation.reset_scene`) and the
    #: keys they have in the ``reset(..., set_state=True)`` input: the keys the env itself writes.
    SCENE_KEYS = {
        "start": ("agents", "start"),
        "goal": ("agents", "goal"),
        "position": ("agents", "position"),
        "velocity": ("agents", "velocity"),
        "hazard_position": ("hazards", "position"),
        "hazard_mask": ("hazards", "mask"),
        "targets": ("targets", "position"),
    }

    def _script_instances(self, idx: torch.Tensor | None, scene: TensorDictBase, keep_seeds: bool) -> None:
        """Puts the envs ``idx`` (all when ``None``) into the scripted scene held by ``scene``.

        The entries of :data:`SCENE_KEYS` (class docstring); a hazard mask defaults to all given
        slots, the position to the start, the velocity to zero, the targets to those kept. Counters
        restart from zero; the hazard redraws come from the seed replayed with it (``keep_seeds``)
        or from the env's generator.
        """
        B, n, K, dev = self.num_envs, self.n_uavs, self.n_hazards[1], self.device

        def get(name, tail, required=False):
            """The entry, of shape ``(B, *tail)`` (a ``"k"`` in ``tail``: any size up to ``K``), or ``None``."""
            x = scene.get(self.SCENE_KEYS[name], None)
            shape = ", ".join(map(str, tail)) + (f") with k <= n_hazards max ({K}" if "k" in tail else "")
            if x is None:
                if required:
                    raise ValueError(f"reset: the scripted scene needs {name!r} {self.SCENE_KEYS[name]} of shape "
                                     f"({B}, {shape}).")
                return None
            x = torch.as_tensor(x, dtype=torch.float32, device=dev).clone()  # the env's own copy
            if x.dim() != len(tail) + 1 or any(s != t and (t != "k" or s > K) for s, t in zip(x.shape, (B, *tail))):
                raise ValueError(f"reset: scene {name!r} must have shape ({B}, {shape}), got {tuple(x.shape)}.")
            if not bool(torch.isfinite(x).all()):
                raise ValueError(f"reset: scene {name!r} must be finite.")
            return x

        start, goal = get("start", (n, 3), True), get("goal", (n, 3), True)
        position, velocity = get("position", (n, 3)), get("velocity", (n, 3))
        targets = get("targets", (self.n_targets, 3))
        hz_pos = torch.zeros(B, K, 3, device=dev)
        hz_mask = torch.zeros(B, K, dtype=torch.bool, device=dev)
        hp = get("hazard_position", ("k", 3))
        if hp is not None:
            k = hp.shape[1]
            hm = scene.get(self.SCENE_KEYS["hazard_mask"], None)
            hm = torch.ones(B, k, dtype=torch.bool, device=dev) if hm is None else hm.to(dev, torch.bool).reshape(B, k)
            hz_pos[:, :k] = torch.where(hm.unsqueeze(-1), hp, torch.zeros_like(hp))
            hz_mask[:, :k] = hm
        rows = slice(None) if idx is None else idx
        seeds = self._instance_seed[rows] if keep_seeds else torch.full((start[rows].shape[0],), -1, device=dev)
        self._commit_instances(idx, start[rows], goal[rows], (self._targets if targets is None else targets)[rows],
                               hz_pos[rows], hz_mask[rows], seeds)
        pos = start if position is None else position
        self._pos = self._pos.index_put((idx,), pos[idx]) if idx is not None else pos.clone()
        if velocity is not None:
            self._vel = self._vel.index_put((idx,), velocity[idx]) if idx is not None else velocity.clone()
        contact_h = self._hz_mask.unsqueeze(-2) & (self._hazard_distance(self._pos) < self.scenario.rho_ik)
        dist = (self._pos.unsqueeze(-2) - self._pos.unsqueeze(-3)).norm(dim=-1)
        contact_u = self._not_self & (dist < self.scenario.rho_ij)
        if idx is None:
            self._contact_h, self._contact_u = contact_h, contact_u
        else:
            self._contact_h = self._contact_h.index_put((idx,), contact_h[idx])
            self._contact_u = self._contact_u.index_put((idx,), contact_u[idx])

    # ------------------------------------------------------------------ step
    def _check_action(self, action: torch.Tensor) -> None:
        expected = (self.num_envs, self.n_uavs, 3)
        if tuple(action.shape) != expected:
            raise ValueError(
                f"('agents', 'action') must have shape {expected} (num_envs, n_uavs, (psi, theta, phi)), "
                f"got {tuple(action.shape)}."
            )
        tol = 1e-5
        # one reduction on the fast path: a NaN propagates through aminmax and fails both comparisons
        low, high = torch.aminmax(action)
        if not (low.item() >= ACTION_LOW - tol and high.item() <= ACTION_HIGH + tol):
            bad = ~torch.isfinite(action) | (action < ACTION_LOW - tol) | (action > ACTION_HIGH + tol)
            first = action[bad][0].item()
            raise ValueError(
                f"('agents', 'action') must be finite and inside [{ACTION_LOW}, {ACTION_HIGH}] "
                f"(psi, theta, phi), got {bad.sum().item()} bad entries (e.g. {first})."
            )

    def _hazard_distance(self, pos: torch.Tensor) -> torch.Tensor:
        return (pos.unsqueeze(-2) - self._hz_pos.unsqueeze(-3)).norm(dim=-1)  # [B, n, K]

    def _step_inputs(self, tensordict: TensorDictBase) -> tuple[torch.Tensor | None, dict]:
        """The action and the extra :func:`transition` inputs of a step (subclasses change the action)."""
        action = tensordict.get(("agents", "action"))
        if self.validate_actions:
            self._check_action(action)
        return action, {}

    def _advance(self, action: torch.Tensor | None, extra: dict) -> tuple:
        """:func:`transition` from the current state; returns its outputs and commits nothing."""
        if self.mode == "ctfde":
            local = True
        elif self.planner_dropout > 0:  # a UAV cut off from the planner senses its neighbours only
            local = torch.rand(self.num_envs, self.n_uavs, 1, generator=self._gen, device=self.device)
            local = local < self.planner_dropout
        else:
            local = False
        return self._transition(
            self.scenario, self._dynamics, self._pos, self._vel, self._start, self._goal, action,
            self._hz_pos, self._hz_mask, self._arrived, self._path_len, self._contact_h, self._contact_u,
            self._collisions, local, self.n_observed_hazards, **extra,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self._advance(*self._step_inputs(tensordict))
        obs = out.observation
        # plain tensors, not buffers: writing the instance dict skips nn.Module.__setattr__'s checks
        self.__dict__.update(
            _pos=out.position, _vel=out.velocity, _path_len=out.path_length, _arrived=out.arrived,
            _contact_h=out.contact_hazard, _contact_u=out.contact_uav, _collisions=out.collisions,
            _steps=self._steps + 1,
        )
        redraw = (self._steps % self.change_interval) == 0
        if bool(redraw.any()):
            self._redraw_hazards(redraw)
            obs = self._observe()
        terminated = self._arrived.all(-1, keepdim=True)
        truncated = (self._steps >= self.max_steps).unsqueeze(-1)
        return self._output(obs, self._arrived, out.events, out.violation, out.reward, terminated, truncated)

    def _redraw_hazards(self, redraw: torch.Tensor) -> None:
        replay = self._instance_seed >= 0
        if bool(redraw.all()) and not bool(replay.any()):
            self._hz_pos, self._hz_mask = sample_hazards(
                self.scenario, self.num_envs, self.n_hazards, self._pos, self._goal, self._gen
            )
            self._contact_h = torch.zeros_like(self._contact_h)
            return
        idx = redraw.nonzero().squeeze(-1)
        free, seeded = idx[~replay[idx]], idx[replay[idx]]
        parts = []
        if free.numel():
            parts.append(draw_hazard_randoms(self.scenario, free.numel(), self.n_hazards, self._gen, self.device))
        if seeded.numel():
            parts.append(self._replayed_draws(seeded))
        idx = torch.cat([free, seeded])
        candidates, count = (torch.cat(x) for x in zip(*parts))
        hz_pos, hz_mask = place_hazards(self.scenario, candidates, count, self._pos[idx], self._goal[idx])
        self._hz_pos = self._hz_pos.index_put((idx,), hz_pos)
        self._hz_mask = self._hz_mask.index_put((idx,), hz_mask)
        self._contact_h = self._contact_h.index_put((idx,), torch.zeros_like(self._contact_h[idx]))

    # ------------------------------------------------------------------ output
    def _observe(self) -> torch.Tensor:
        return scenario_observation(
            self.scenario, self._pos, self._start, self._goal, self._vel, self._hz_pos, self._hz_mask,
            self.n_observed_hazards, hazard_distance=self._hazard_distance(self._pos),
        )

    def _output(self, obs, reached, events, violation, reward, terminated, truncated) -> TensorDictBase:
        # The state tensors are handed out as they are: the env never writes into them in place
        # (every update rebinds), so a stored rollout is never changed by later steps or resets.
        B, n, K, dev = self.num_envs, self.n_uavs, self.n_hazards[1], self.device
        done = terminated | truncated
        flags = (B, n, 1)
        new = TensorDict._new_unsafe
        info = new(
            {
                "collision": events.unsqueeze(-1),
                "collisions": self._collisions.unsqueeze(-1),
                "reached": reached.unsqueeze(-1),
                "violation": violation.unsqueeze(-1),
                "path_length": self._path_len.unsqueeze(-1),
                "distance_to_goal": (self._pos - self._goal).norm(dim=-1, keepdim=True),
            },
            batch_size=(B, n),
            device=dev,
        )
        agents = {
            "observation": obs,
            "position": self._pos,
            "velocity": self._vel,
            "start": self._start,
            "goal": self._goal,
            "info": info,
            # materialised, not expanded: a collector's reset writes into these in place
            "done": done.unsqueeze(-1).expand(flags).clone(),
            "terminated": terminated.unsqueeze(-1).expand(flags).clone(),
            "truncated": truncated.unsqueeze(-1).expand(flags).clone(),
        }
        if reward is not None:
            agents["reward"] = reward.unsqueeze(-1)
        hazards = {"position": self._hz_pos, "radius": self._hz_radius, "mask": self._hz_mask.unsqueeze(-1)}
        out = {
            "agents": new(agents, batch_size=(B, n), device=dev),
            "hazards": new(hazards, batch_size=(B, K), device=dev),
            "targets": new({"position": self._targets}, batch_size=(B, self.n_targets), device=dev),
            "instance_seed": self._instance_seed,
            "done": done,
            "terminated": terminated,
            "truncated": truncated,
        }
        return new(out, batch_size=(B,), device=dev)
