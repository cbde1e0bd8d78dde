"""Builders that assemble each training algorithm from TorchRL parts, and the config loader.

The example script, the benchmarks and the tests all build through these functions, so an
algorithm means the same thing everywhere. The MADDPG variants:

=============  ==========  ==========  ========  ======================================
variant        env mode    mean field  critic    value target
=============  ==========  ==========  ========  ======================================
``ctpde``      ``ctpde``   no          central   TD(0)
``ctfde``      ``ctfde``   yes         central   TD(0)
``ctfde_mpc``  ``ctfde``   yes         central   world model, multi-step, adaptive ``N``
``dec_ddpg``   ``ctfde``   no          local     TD(0)
=============  ==========  ==========  ========  ======================================

``ifds_residual_search`` flies the CTFDE mode and observation with a linear residual actor
around the tuned constant, and builds no critic (:mod:`torchrl_ctfde.training.residual_search`).
"""
from __future__ import annotations

import functools
import multiprocessing
import signal
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import RandomSampler
from torchrl.envs import RewardSum
from torchrl.modules import AdditiveGaussianModule
from torchrl.objectives import DDPGLoss, SoftUpdate, TD3Loss, ValueEstimators

from omegaconf import OmegaConf

from torchrl_ctfde.config import (
    AlgoConfig,
    CollectorConfig,
    EnvConfig,
    ModelConfig,
    TrainConfig,
    actor_cells,
    actor_head,
    env_kwargs,
    register_configs,
)
from torchrl_ctfde.envs.uav_env import ACTION_HIGH, ACTION_LOW
from torchrl_ctfde.modules import ObservationRewardModel, make_critic
from torchrl_ctfde.objectives import (
    AdaptiveHorizon,
    MultiStepDDPGLoss,
    MultiStepModelValueEstimator,
    ObservationRewardModelLoss,
)
from torchrl_ctfde.policy_spec import MeanFieldSpec, PolicySpec, make_policy_env, observation_dim

__all__ = [
    "CONF_DIR",
    "Components",
    "build_env",
    "build_components",
    "build_collector",
    "buffer_state_dict",
    "compose_config",
    "load_train_config",
    "load_buffer_state_dict",
    "policy_spec",
    "state_nbytes",
    "variant_defaults",
]



def _config_dir() -> Path:
    """The repository's top-level ``conf/``, or in an installed wheel the copy its build put in the package."""
    package = Path(__file__).resolve().parents[1]
    source = package.parent / "conf"
    return source if (source / "ctfde_mpc.yaml").is_file() else package / "conf"


#: The hydra configs (the repository's ``conf/``): ``algo/<name>.yaml`` defines each algorithm.
CONF_DIR = _config_dir()

_AGENT_KEYS = dict(
    state_action_value=("agents", "state_action_value"),
    reward=("agents", "reward"),
    done=("agents", "done"),
    terminated=("agents", "terminated"),
)


def variant_defaults(name: str) -> AlgoConfig:
    """The :class:`AlgoConfig` of a variant, read from its ``conf/algo/<name>.yaml`` (the one definition).

    Only the ``algo`` node is returned: a variant file that also sets other keys
    (``ctpde_interrupted``: ``env.planner_dropout``) sets those through hydra only.

    Examples:
        >>> from torchrl_ctfde.training import variant_defaults
        >>> cfg = variant_defaults("dec_ddpg")
        >>> cfg.critic, cfg.mean_field, cfg.model_based
        ('local', False, False)
        >>> variant_defaults("ctfde_uniform").name, variant_defaults("ctfde_uniform").weighting
        ('ctfde_uniform', 'uniform')
    """
    variants = sorted(p.stem for p in (CONF_DIR / "algo").glob("*.yaml"))
    if name not in variants:
        raise ValueError(f"algo must be one of {tuple(variants)}, got {name!r}.")
    return OmegaConf.to_object(compose_config(f"algo={name}").algo)


def compose_config(*overrides: str):
    """The training config of ``examples/ctfde_mpc.py`` with hydra ``overrides``, composed outside its app.

    What the benchmarks and tests build runs from; a hydra app's global state, if any, is left as
    found. :func:`load_train_config` gives the validated :class:`TrainConfig`.

    Examples:
        >>> compose_config("algo=ctfde", "optim.actor_lr=1e-4").optim.actor_lr
        0.0001
    """
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    register_configs()
    hydra_state = GlobalHydra.instance()
    outer = hydra_state.hydra if hydra_state.is_initialized() else None  # inside a hydra app: restored after
    hydra_state.clear()
    try:
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            return compose(config_name="ctfde_mpc", overrides=list(overrides))
    finally:
        if outer is not None:
            hydra_state.initialize(outer)


def load_train_config(*overrides: str) -> TrainConfig:
    """:func:`compose_config` as a validated :class:`TrainConfig` (a bad key or value raises, naming it).

    Examples:
        >>> load_train_config("experiment=smoke").collector.total_frames
        480
    """
    return OmegaConf.to_object(compose_config(*overrides))


def policy_spec(env_cfg: EnvConfig, algo: AlgoConfig, model: Optional[ModelConfig] = None,
                actor_center: Optional[Sequence[float]] = None) -> PolicySpec:
    """The :class:`~torchrl_ctfde.policy_spec.PolicySpec` of the actor an algorithm trains (written into its files).

    The observation has ``k_max`` hazard slots; with ``algo.mean_field`` it is the CTFDE extended
    observation over the UAVs within ``algo.mean_field_radius`` (default the scenario's ``d_nei``).
    A residual actor's center is ``actor_center`` when given (the run resolves it:
    ``model.actor_center`` or the run's tuned constant), else ``model.actor_center``.

    Examples:
        >>> from torchrl_ctfde.config import EnvConfig
        >>> from torchrl_ctfde.training import policy_spec, variant_defaults
        >>> spec = policy_spec(EnvConfig(), variant_defaults("ctfde_mpc"))
        >>> spec.observation_dim, spec.mean_field.radius, spec.mode
        (65, 2.0, 'ctfde')
        >>> policy_spec(EnvConfig(), variant_defaults("ifds_residual_search"), actor_center=[0.825, 3.0, 3.0]).num_cells
        ()
    """
    k = int(max(env_cfg.n_hazards)) if not isinstance(env_cfg.n_hazards, int) else int(env_cfg.n_hazards)
    mean_field = None
    if algo.mean_field:
        radius = algo.mean_field_radius if algo.mean_field_radius is not None else env_cfg.scenario.d_nei
        mean_field = MeanFieldSpec(radius=float(radius), weighting=algo.weighting)
    model = model or ModelConfig()
    head = actor_head(algo, model)
    center = actor_center if actor_center is not None else model.actor_center
    if head == "residual" and center is None:
        raise ValueError("policy_spec: a residual actor needs its center: model.actor_center, or actor_center= "
                         "(a run passes its tuned constant).")
    return PolicySpec(
        observation_dim=observation_dim(k, mean_field), num_cells=tuple(actor_cells(algo, model)), mode=algo.env_mode,
        mean_field=mean_field, scenario=env_cfg.scenario, n_observed_hazards=k, name=algo.name,
        action_center=None if head == "box" else tuple(float(c) for c in center),
        residual_scale=model.actor_residual_scale, shield_radius=model.shield_radius, neighbours=algo.neighbours,
    )


def build_env(env_cfg: EnvConfig, algo: AlgoConfig, *, num_envs: Optional[int] = None, seed: Optional[int] = None):
    """The (transformed) training or evaluation env of an algorithm: :func:`make_policy_env` of its :func:`policy_spec`.

    ``algo.env_mode`` decides the planning mode; with ``algo.mean_field`` the observation is the
    CTFDE extended observation ``z_ext = (z^i, z~^i)``. A :class:`~torchrl.envs.RewardSum` keeps
    each UAV's episode return.
    """
    overrides = {}
    if num_envs is not None:
        overrides["num_envs"] = num_envs
    if seed is not None:
        overrides["seed"] = seed
    spec = policy_spec(env_cfg, algo, ModelConfig(actor_head="box"))  # the observation does not depend on the actor
    env = make_policy_env(spec, **env_kwargs(env_cfg, **overrides))
    env.append_transform(RewardSum(in_keys=[("agents", "reward")], out_keys=[("agents", "episode_reward")]))
    return env


def buffer_state_dict(buffer: TensorDictReplayBuffer) -> dict:
    """The replay buffer's state with only the filled part of its storage (a copy).

    TorchRL's ``ReplayBuffer.state_dict()`` holds the storage at its full capacity (a
    200,000-frame ``LazyTensorStorage`` weighs about 1 GB however few frames it holds); here the
    storage entry is replaced by the first ``len(buffer)`` frames, in storage order, so a
    checkpoint grows with the frames collected. The writer's cursor is kept, so
    :func:`load_buffer_state_dict` restores a buffer that samples the same batches.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), batch_size=4)
        >>> _ = rb.extend(TensorDict({"x": torch.arange(10.0)}, [10]))
        >>> buffer_state_dict(rb)["filled"].shape
        torch.Size([10])
    """
    state = buffer.state_dict()
    n = len(buffer)
    storage = buffer.storage
    # a slice is a view of the whole storage, and torch.save writes a view's whole storage: clone
    state["filled"] = storage._storage[:n].clone() if n else None
    state["_storage"] = {k: v for k, v in state["_storage"].items() if k != "_storage"}
    return state


def state_nbytes(obj) -> int:
    """Bytes of the tensors in a (nested) state dict, list or TensorDict: what a checkpoint of it holds.

    Examples:
        >>> import torch
        >>> state_nbytes({"w": torch.zeros(4), "opt": [{"m": torch.zeros(2, dtype=torch.float64)}], "step": 3})
        32
    """
    if isinstance(obj, torch.Tensor):
        return obj.numel() * obj.element_size()
    if isinstance(obj, dict):
        return sum(state_nbytes(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(state_nbytes(v) for v in obj)
    if hasattr(obj, "values") and hasattr(obj, "batch_size"):  # a TensorDict
        return sum(state_nbytes(v) for v in obj.values(include_nested=True, leaves_only=True))
    return 0


def load_buffer_state_dict(buffer: TensorDictReplayBuffer, state: dict) -> None:
    """Restores :func:`buffer_state_dict` into an empty buffer of the same (or a larger) capacity."""
    if "filled" not in state:  # a full-capacity state of TorchRL's own ReplayBuffer.state_dict()
        buffer.load_state_dict(state)
        return
    if len(buffer):
        raise ValueError(f"load_buffer_state_dict needs an empty buffer, this one holds {len(buffer)} frames.")
    filled = state["filled"]
    if filled is not None and filled.shape[0]:
        if filled.shape[0] > buffer.storage.max_size:
            raise ValueError(
                f"the saved buffer holds {filled.shape[0]} frames, more than optim.buffer_size={buffer.storage.max_size}."
            )
        buffer.extend(filled)
    buffer._writer.load_state_dict(state["_writer"])


@dataclass
class Components:
    """Everything one training run updates: networks, losses, optimisers, buffer, exploration."""

    actor: TensorDictSequential
    exploration: AdditiveGaussianModule
    policy: TensorDictSequential
    critic: TensorDictSequential
    loss: DDPGLoss
    target_updater: SoftUpdate
    actor_optim: torch.optim.Optimizer
    critic_optim: torch.optim.Optimizer
    buffer: TensorDictReplayBuffer
    world_model: Optional[ObservationRewardModel] = None
    world_model_loss: Optional[ObservationRewardModelLoss] = None
    world_model_optim: Optional[torch.optim.Optimizer] = None
    model_estimator: Optional[MultiStepModelValueEstimator] = None  # plugged in after the warm-up

    def use_model_targets(self) -> None:
        """Switches the loss from TD(0) to the multi-step model-based targets (idempotent)."""
        if self.model_estimator is not None and self.loss.value_estimator is not self.model_estimator:
            self.loss.make_value_estimator(self.model_estimator)

    def state_dict(self) -> dict:
        """Networks, targets, optimisers, exploration noise level and the replay buffer's filled part."""
        out = {
            "loss": self.loss.state_dict(),
            "exploration": self.exploration.state_dict(),
            "actor_optim": self.actor_optim.state_dict(),
            "critic_optim": self.critic_optim.state_dict(),
            "buffer": buffer_state_dict(self.buffer),
        }
        if self.world_model is not None:
            out["world_model"] = self.world_model.state_dict()
            out["world_model_optim"] = self.world_model_optim.state_dict()
        return out

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        self.exploration.load_state_dict(state["exploration"])
        self.actor_optim.load_state_dict(state["actor_optim"])
        self.critic_optim.load_state_dict(state["critic_optim"])
        load_buffer_state_dict(self.buffer, state["buffer"])
        if self.world_model is not None:
            self.world_model.load_state_dict(state["world_model"])
            self.world_model_optim.load_state_dict(state["world_model_optim"])


def build_components(cfg: TrainConfig, env, actor_center: Optional[Sequence[float]] = None) -> Components:
    """A MADDPG variant's actor, exploration, critic, loss (+ world model and estimator), optimisers, buffer.

    ``actor_center``: a residual actor's center (:func:`policy_spec`).

    Examples:
        >>> from torchrl_ctfde.config import TrainConfig, EnvConfig
        >>> from torchrl_ctfde.training import build_components, build_env, variant_defaults
        >>> cfg = TrainConfig(env=EnvConfig(num_envs=2), algo=variant_defaults("ctfde_mpc"))
        >>> cfg.model.actor_cells = cfg.model.critic_cells = cfg.model.world_model_cells = [32]
        >>> env = build_env(cfg.env, cfg.algo)
        >>> parts = build_components(cfg, env)
        >>> parts.use_model_targets()  # after algo.model_warmup_frames of training
        >>> type(parts.loss).__name__, type(parts.loss.value_estimator).__name__
        ('MultiStepDDPGLoss', 'MultiStepModelValueEstimator')
    """
    algo, model, optim = cfg.algo, cfg.model, cfg.optim
    obs_dim = env.observation_spec["agents", "observation"].shape[-1]
    n_agents = env.base_env.n_uavs
    action_spec = env.full_action_spec["agents", "action"]
    # the actor of the variant's policy spec (what its files record and every consumer rebuilds)
    if algo.trainer != "maddpg":
        raise ValueError(f"build_components builds MADDPG's parts; algo.trainer={algo.trainer!r} trains no critic.")
    spec = policy_spec(cfg.env, algo, model, actor_center)
    if spec.observation_dim != obs_dim:
        raise ValueError(f"build_components: the env's observation is {obs_dim} wide, the policy spec of cfg reads "
                         f"{spec.observation_dim}: build the env from the same cfg (build_env).")
    actor = spec.make_actor()
    # the unbatched spec, so the same exploring policy serves envs of any batch size (workers)
    exploration = AdditiveGaussianModule(
        spec=env.full_action_spec_unbatched["agents", "action"],
        sigma_init=float(cfg.exploration.sigma_init),
        sigma_end=float(cfg.exploration.sigma_end),
        annealing_num_steps=int(cfg.exploration.anneal_frames),
        action_key=("agents", "action"),
    )
    policy = TensorDictSequential(actor, exploration)
    critic = make_critic(
        obs_dim, n_agents, centralised=algo.critic == "centralised", num_cells=model.critic_cells,
        layer_norm=model.critic_layer_norm,
    )
    world_model = world_model_loss = world_model_optim = model_estimator = None
    if algo.model_based:
        world_model = ObservationRewardModel(n_agents, obs_dim, action_spec.shape[-1], num_cells=tuple(model.world_model_cells))
        world_model_loss = ObservationRewardModelLoss(world_model, eps1=algo.eps1)
        world_model_optim = torch.optim.Adam(world_model.parameters(), lr=optim.world_model_lr)
        loss = MultiStepDDPGLoss(actor_network=actor, value_network=critic, delay_value=True, delay_actor=False)
        loss.set_keys(**_AGENT_KEYS)
        horizon = (
            AdaptiveHorizon(n_base=algo.n_base, n_max=algo.n_max, eps1=algo.eps1, eps2=algo.eps2)
            if algo.horizon is None
            else int(algo.horizon)
        )
        model_estimator = MultiStepModelValueEstimator(
            gamma=algo.gamma, value_network=loss.actor_critic, world_model=world_model, horizon=horizon
        )
        loss.make_value_estimator(ValueEstimators.TD0, gamma=algo.gamma)  # until the model warm-up ends
        if algo.model_warmup_frames == 0:
            loss.make_value_estimator(model_estimator)
    elif algo.loss == "td3":
        # TorchRL's TD3: twin critics (min of the two targets), target-policy smoothing and a target actor
        loss = TD3Loss(
            actor_network=actor, qvalue_network=critic, bounds=(ACTION_LOW, ACTION_HIGH), num_qvalue_nets=2,
            policy_noise=algo.target_noise, noise_clip=algo.target_noise_clip, loss_function="l2",
        )
        loss.set_keys(action=("agents", "action"), **_AGENT_KEYS)
        loss.make_value_estimator(ValueEstimators.TD0, gamma=algo.gamma)
    else:
        loss = DDPGLoss(actor_network=actor, value_network=critic, delay_value=True, delay_actor=False)
        loss.set_keys(**_AGENT_KEYS)
        loss.make_value_estimator(ValueEstimators.TD0, gamma=algo.gamma)
    target_updater = SoftUpdate(loss, tau=algo.tau)
    critic_params = loss.qvalue_network_params if isinstance(loss, TD3Loss) else loss.value_network_params
    actor_optim = torch.optim.Adam(loss.actor_network_params.flatten_keys().values(), lr=optim.actor_lr)
    critic_optim = torch.optim.Adam(critic_params.flatten_keys().values(), lr=optim.critic_lr)
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(optim.buffer_size),
        sampler=RandomSampler(),
        batch_size=optim.batch_size,
    )
    return Components(actor, exploration, policy, critic, loss, target_updater, actor_optim, critic_optim, buffer,
                      world_model, world_model_loss, world_model_optim, model_estimator)


def _env_factory(env_cfg: EnvConfig, algo: AlgoConfig, seed: int):
    if multiprocessing.parent_process() is not None and threading.current_thread() is threading.main_thread():
        # a collector worker: SIGINT / SIGTERM are the main process's to handle (it stops at a safe
        # point, then shuts the workers down); a Ctrl-C sent to the whole group must not kill them first
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    return build_env(env_cfg, algo, seed=seed)


def build_collector(cfg: TrainConfig, env, policy, total_frames: int, seed: int):
    """:class:`~torchrl.collectors.Collector` over ``env``, a :class:`MultiSyncCollector` or a ``RayCollector``.

    The multi-process collector runs ``collector.num_workers`` copies of the env, each with
    ``env.num_envs / num_workers`` instances and its own seed, and gathers
    ``collector.frames_per_batch`` frames per iteration across them; ``collector.kind="ray"`` runs
    the same worker envs in Ray actors
    (:func:`~torchrl_ctfde.training.ray_collection.build_ray_collector`).
    """
    col: CollectorConfig = cfg.collector
    common = dict(frames_per_batch=col.frames_per_batch, total_frames=total_frames,
                  init_random_frames=col.init_random_frames, auto_register_policy_transforms=False)
    if col.kind == "single":
        return Collector(env, policy, **common)
    per_worker = cfg.env.num_envs // col.num_workers
    if per_worker < 1 or cfg.env.num_envs % col.num_workers:
        raise ValueError(
            f"collector.num_workers must divide env.num_envs ({cfg.env.num_envs}), got {col.num_workers}."
        )
    worker_env = EnvConfig(**{**vars(cfg.env), "num_envs": per_worker})
    factories = [functools.partial(_env_factory, worker_env, cfg.algo, seed + 1000 * w) for w in range(col.num_workers)]
    if col.kind == "ray":
        from torchrl_ctfde.training.ray_collection import build_ray_collector

        return build_ray_collector(cfg, factories, policy, total_frames)
    return MultiSyncCollector(factories, policy, cat_results="stack", **common)
