"""Structured (dataclass) configs behind the hydra entry points, registered in hydra's ConfigStore.

The dataclasses are the schema and hold the defaults every run shares; the YAML files under
``conf/`` hold only what a variant (``conf/algo/*.yaml``: the flags that make it) or an experiment
(``conf/experiment/*.yaml``: budgets) sets, so each value has one home. A wrong key or a wrongly
typed value fails when hydra composes the config, a value outside its range when the dataclass
is built (``OmegaConf.to_object``, before any work starts), with a message naming the key
(:mod:`torchrl_ctfde.validation`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional

from omegaconf import MISSING, DictConfig, OmegaConf

from torchrl_ctfde.envs import ACTION_HIGH, ACTION_LOW, PointMassConfig, ScenarioConfig, UAVPathfindingEnv
from torchrl_ctfde.ray_runtime import parse_ray_address
from torchrl_ctfde.validation import MODES, WEIGHTINGS, check_choice, check_int, check_number, require

__all__ = [
    "TRAINERS",
    "AlgoConfig",
    "CheckpointConfig",
    "CollectorConfig",
    "DistillConfig",
    "FinetuneConfig",
    "EnvConfig",
    "ExplorationConfig",
    "LoggerConfig",
    "ModelConfig",
    "OptimConfig",
    "RolloutConfig",
    "SearchConfig",
    "TrainConfig",
    "actor_cells",
    "actor_head",
    "env_kwargs",
    "make_env",
    "register_configs",
]

#: The training loops the run harness drives (``algo.trainer``).
TRAINERS = ("maddpg", "residual_search", "lookahead_distillation", "lookahead_guided_maddpg")


@dataclass
class EnvConfig:
    """Keyword arguments of :class:`~torchrl_ctfde.envs.UAVPathfindingEnv` as a config node."""

    num_envs: int = 1
    n_uavs: int = 6
    n_targets: int = 4
    n_hazards: List[int] = field(default_factory=lambda: [3, 5])
    change_interval: int = 15
    dynamics: str = "kinematic"
    max_steps: int = 500
    planner_dropout: float = 0.0
    device: str = "cpu"
    seed: int = 0
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    point_mass: PointMassConfig = field(default_factory=PointMassConfig)


@dataclass
class RolloutConfig:
    """``examples/rollout.py``: roll out the fixed-parameter IFDS planner and plot it."""

    env: EnvConfig = field(default_factory=EnvConfig)
    mode: str = "ctpde"
    action: List[float] = field(default_factory=lambda: [1.55, 1.55, 1.55])
    plot_env: int = 0

    def __post_init__(self):
        check_choice("mode", self.mode, MODES)


@dataclass
class AlgoConfig:
    """One training algorithm (``conf/algo/*.yaml``): what it trains, on which observation.

    ``trainer`` names the loop the run harness drives: ``"maddpg"`` (the paper's CTPDE, CTFDE,
    CTFDE-MPC and Dec-DDPG, :mod:`torchrl_ctfde.training.maddpg`), ``"residual_search"`` (the
    cross-entropy search of a residual actor around the tuned constant, no critic and no world
    model, :mod:`torchrl_ctfde.training.residual_search`) or ``"lookahead_distillation"`` (DAgger
    with the lookahead as teacher, :mod:`torchrl_ctfde.training.lookahead_distillation`). The
    flags that make a variant
    (``name``, ``env_mode``, ``mean_field``, and for MADDPG ``critic``) have no default here: each
    ``conf/algo/<name>.yaml`` sets them, and :func:`~torchrl_ctfde.training.variant_defaults`
    reads them from there. ``name`` is a free label (``ctfde_uniform`` logs, plots and saves as
    ``ctfde_uniform``).

    ``env_mode`` sets the env's planning mode (the one key for it in training), ``mean_field`` the
    CTFDE extended observation (``weighting``, ``mean_field_radius``: default the scenario's
    ``d_nei``), ``neighbours`` the neighbour-set layout (the ``k`` nearest UAVs within ``d_nei``,
    read by a permutation-invariant actor; ``0``: not observed), ``critic`` MADDPG's
    centralised critic or Dec-DDPG's local one, ``model_based`` the world model with the
    multi-step estimator (``horizon: null`` = the adaptive horizon of eq. 23 with ``n_base``,
    ``n_max``, ``eps1``, ``eps2``). ``gamma = 0.99`` and ``tau = 0.01`` (``zeta = 0.99``) are the
    paper's.
    """

    name: str = MISSING
    env_mode: str = MISSING
    mean_field: bool = MISSING
    trainer: str = "maddpg"
    critic: Optional[str] = None
    model_based: bool = False
    weighting: str = "inverse_distance"
    mean_field_radius: Optional[float] = None
    # the neighbour-set layout: the k nearest UAVs within d_nei read by a set encoder (0: not observed)
    neighbours: int = 0
    horizon: Optional[int] = None
    # TD(0) targets until the world model has seen this many frames of training (0: none, the
    # paper: with F on the scale of eq. (21) an untrained model's error gives N = 1, i.e. TD(0),
    # and N grows as the model learns)
    model_warmup_frames: int = 0
    n_base: float = 6.0
    n_max: int = 5
    eps1: float = 0.25
    eps2: float = 0.66
    gamma: float = 0.99
    tau: float = 0.01
    # "ddpg" (the paper, TorchRL's DDPGLoss) or "td3" (TorchRL's TD3Loss: twin critics, target-policy
    # smoothing with target_noise clipped at target_noise_clip; TD(0) variants only)
    loss: str = "ddpg"
    target_noise: float = 0.2
    target_noise_clip: float = 0.5

    def __post_init__(self):
        require(isinstance(self.name, str) and bool(self.name) and self.name != MISSING, "algo.name",
                "a non-empty label", self.name)
        check_choice("algo.env_mode", self.env_mode, MODES)
        check_choice("algo.weighting", self.weighting, WEIGHTINGS)
        check_choice("algo.trainer", self.trainer, TRAINERS)
        if self.trainer == "maddpg":
            check_choice("algo.critic", self.critic, ("centralised", "local"))
        elif self.trainer == "lookahead_guided_maddpg":
            # one critic per UAV over its own observation and neighbour set: a swarm of any size
            check_choice("algo.critic", self.critic, ("local",))
            require(self.neighbours > 0, "algo.neighbours", "> 0 for algo.trainer=lookahead_guided_maddpg (its "
                    "critic and actor read the neighbour set)", self.neighbours)
        else:
            require(self.critic is None and not self.model_based, "algo.critic",
                    f"null with algo.model_based=false for algo.trainer={self.trainer!r} (it trains no critic)",
                    self.critic)
        require(self.mean_field_radius is None or self.mean_field_radius > 0, "algo.mean_field_radius",
                "> 0 or null", self.mean_field_radius)
        check_int("algo.neighbours", self.neighbours, 0)
        require(self.horizon is None or self.horizon >= 1, "algo.horizon", ">= 1 or null (adaptive)", self.horizon)
        check_int("algo.n_max", self.n_max)
        check_number("algo.n_base", self.n_base, 1)
        check_number("algo.eps1", self.eps1, 0, 1)
        check_number("algo.eps2", self.eps2, 0)
        check_number("algo.gamma", self.gamma, 0, 1, low_open=True)
        check_number("algo.tau", self.tau, 0, 1, low_open=True)
        check_int("algo.model_warmup_frames", self.model_warmup_frames, 0)
        check_choice("algo.loss", self.loss, ("ddpg", "td3"))
        require(not (self.loss == "td3" and self.model_based), "algo.loss",
                "'ddpg' for the model-based variant (its multi-step targets plug into DDPGLoss)", self.loss)
        check_number("algo.target_noise", self.target_noise, 0)
        check_number("algo.target_noise_clip", self.target_noise_clip, 0)


@dataclass
class OptimConfig:
    """Optimisers, replay and the update schedule of a MADDPG run.

    ``actor_lr`` is below the paper's ``1e-3``, at which the actor's ``tanh`` saturates within a
    few hundred updates (docs/experiments.md). ``policy_delay``: the actor moves every that many
    critic updates; ``actor_delay_frames``: only the critic learns until then (the first critic's
    gradient otherwise drives the actor to a corner of the box). ``preactivation_penalty``: an L2
    penalty on the actor's pre-``tanh`` output added to its loss (a saturated ``tanh`` has no
    gradient).
    """

    actor_lr: float = 3e-5
    critic_lr: float = 1e-3
    world_model_lr: float = 1e-3
    batch_size: int = 128
    updates_per_iteration: int = 16
    buffer_size: int = 200_000
    max_grad_norm: float = 10.0
    policy_delay: int = 1
    actor_delay_frames: int = 16_000
    preactivation_penalty: float = 0.0

    def __post_init__(self):
        for key in ("actor_lr", "critic_lr", "world_model_lr", "max_grad_norm"):
            check_number(f"optim.{key}", getattr(self, key), 0, low_open=True)
        for key in ("batch_size", "updates_per_iteration", "buffer_size", "policy_delay"):
            check_int(f"optim.{key}", getattr(self, key))
        check_int("optim.actor_delay_frames", self.actor_delay_frames, 0)
        check_number("optim.preactivation_penalty", self.preactivation_penalty, 0)


@dataclass
class ModelConfig:
    """Network widths (the authors': actor 256-256, critic and world model 512-512) and the actor's start.

    ``actor_init``: ``"mid"`` (the action-box mid-point, the fixed IFDS) or ``"tuned"`` (the run's
    tuned constant: the best constant of a ``tune_points``-per-component grid search on
    ``tune_instances`` training-side instances, :class:`~torchrl_ctfde.planners.TunedIFDSPolicy`,
    found at the start of every run, where it is also the reference line of the learning curves).
    ``critic_layer_norm``: a ``LayerNorm`` after each hidden layer.

    ``actor_head``: ``"box"`` (a ``tanh`` over the action box) or ``"residual"``: the actor is
    ``clamp(a0 + actor_residual_scale tanh(h(z)))`` around ``a0 = actor_center``, or, with
    ``actor_center: null``, around the run's tuned constant; it starts at ``a0`` exactly (bounds
    included). ``actor_cells: []`` makes ``h`` linear. ``actor_head`` and ``actor_cells`` left
    null take the algorithm's actor: a 256-256 ``box`` actor for MADDPG, a linear ``residual``
    one for the residual search. ``shield_radius`` (residual search only; ``0``: off): a UAV whose
    nearest other UAV is closer than this flies ``a0`` itself
    (:class:`~torchrl_ctfde.modules.shield.ProximityShield`).
    """

    actor_cells: Optional[List[int]] = None
    critic_cells: List[int] = field(default_factory=lambda: [512, 512])
    critic_layer_norm: bool = False
    world_model_cells: List[int] = field(default_factory=lambda: [512, 512])
    actor_init: str = "mid"
    tune_instances: int = 8
    tune_points: int = 5
    actor_head: Optional[str] = None
    actor_center: Optional[List[float]] = None
    actor_residual_scale: float = 0.75
    shield_radius: float = 0.0

    def __post_init__(self):
        v = self.actor_cells
        require(v is None or all(c >= 1 for c in v), "model.actor_cells",
                "a list of widths >= 1 ([]: linear) or null (the algorithm's)", v)
        for key in ("critic_cells", "world_model_cells"):
            v = list(getattr(self, key))
            require(len(v) >= 1 and all(c >= 1 for c in v), f"model.{key}", "a non-empty list of widths >= 1", v)
        check_choice("model.actor_init", self.actor_init, ("mid", "tuned"))
        require(self.actor_head in (None, "box", "residual"), "model.actor_head",
                "'box', 'residual' or null (the algorithm's)", self.actor_head)
        if self.actor_center is not None:
            c = list(self.actor_center)
            require(len(c) == 3 and all(ACTION_LOW <= x <= ACTION_HIGH for x in c), "model.actor_center",
                    f"three values in [{ACTION_LOW}, {ACTION_HIGH}] or null", c)
        check_number("model.actor_residual_scale", self.actor_residual_scale, 0, low_open=True)
        check_number("model.shield_radius", self.shield_radius, 0)
        check_int("model.tune_instances", self.tune_instances)
        check_int("model.tune_points", self.tune_points, 2)


@dataclass
class ExplorationConfig:
    """Gaussian exploration noise in action units (box width 2.9), annealed linearly over ``anneal_frames``.

    ``sigma_init = 1.0`` projects a third of the noisy actions onto the box's faces; 0.2 explores
    around the policy.
    """

    sigma_init: float = 0.2
    sigma_end: float = 0.05
    anneal_frames: int = 40_000

    def __post_init__(self):
        check_number("exploration.sigma_init", self.sigma_init, 0)
        check_number("exploration.sigma_end", self.sigma_end, 0, self.sigma_init)
        check_int("exploration.anneal_frames", self.anneal_frames)


@dataclass
class CollectorConfig:
    """Data collection: ``kind`` ``single`` (:class:`torchrl.collectors.Collector`), ``multi``
    (:class:`torchrl.collectors.MultiSyncCollector` over ``num_workers`` processes) or ``ray``
    (:class:`torchrl.collectors.distributed.RayCollector` over ``num_workers`` Ray actors, see
    :mod:`torchrl_ctfde.training.ray_collection`): ``ray_address`` joins a running Ray cluster
    (``host:port``, ``ray://host:port`` or ``auto``), unset a local loopback-only Ray with
    ``ray_num_cpus`` CPUs (unset: all) is started for the run."""

    kind: str = "single"
    num_workers: int = 2
    frames_per_batch: int = 1600
    total_frames: int = 400_000
    init_random_frames: int = 3200
    ray_address: Optional[str] = None
    ray_num_cpus: Optional[int] = None

    def __post_init__(self):
        require(self.kind in ("single", "multi", "ray"), "collector.kind", "'single', 'multi' or 'ray'", self.kind)
        require(self.num_workers >= 1, "collector.num_workers", ">= 1", self.num_workers)
        if self.ray_address is not None:
            parse_ray_address(self.ray_address, key="collector.ray_address")
        require(self.ray_num_cpus is None or (isinstance(self.ray_num_cpus, int) and self.ray_num_cpus >= 1),
                 "collector.ray_num_cpus", "null (all CPUs) or an integer >= 1", self.ray_num_cpus)
        require(self.ray_num_cpus is None or self.ray_address is None, "collector.ray_num_cpus",
                 "null with collector.ray_address (it bounds a local Ray only)", self.ray_num_cpus)
        for key in ("ray_address", "ray_num_cpus"):
            require(self.kind == "ray" or getattr(self, key) is None, f"collector.{key}",
                     "null unless collector.kind is 'ray' (collector=ray)", getattr(self, key))
        require(self.frames_per_batch >= 1, "collector.frames_per_batch", ">= 1", self.frames_per_batch)
        require(self.total_frames >= self.frames_per_batch, "collector.total_frames",
                 f">= collector.frames_per_batch ({self.frames_per_batch})", self.total_frames)
        require(self.init_random_frames >= 0, "collector.init_random_frames", ">= 0", self.init_random_frames)


@dataclass
class LoggerConfig:
    """CSV logging, evaluation on fixed held-out instances, checkpoints and plots."""

    eval_every: int = 5
    eval_instances: int = 32
    # validation instances eval_seed, eval_seed + 1, ...: the learning curves, and the selection of
    # the actor saved as actor.pt (select_best: the best validation return, collisions penalised);
    # disjoint from the benchmarks' held-out instances (10,000+) and tuning instances (20,000+)
    eval_seed: int = 40_000
    select_best: bool = True
    progress: bool = True
    plots: bool = True

    def __post_init__(self):
        for key in ("eval_every", "eval_instances"):
            require(getattr(self, key) >= 1, f"logger.{key}", ">= 1", getattr(self, key))


@dataclass
class CheckpointConfig:
    """When the training loop writes ``checkpoint.pt`` and how many older ones it keeps.

    A checkpoint is written each time the frames collected pass a multiple of
    ``interval_frames``, at the end of the run and when a signal stops it. With ``keep > 1`` the
    previous ones are kept as ``checkpoint_<frames>.pt`` (the newest ``keep - 1`` of them; older
    ones are removed once the new ``checkpoint.pt`` is written). A checkpoint holds the filled part
    of the replay buffer only, so its size grows with the frames collected.
    """

    interval_frames: int = 8000
    keep: int = 1

    def __post_init__(self):
        require(self.interval_frames >= 1, "checkpoint.interval_frames", ">= 1", self.interval_frames)
        require(self.keep >= 1, "checkpoint.keep", ">= 1", self.keep)


@dataclass
class SearchConfig:
    """The IFDS residual search (``algo=ifds_residual_search``, :mod:`torchrl_ctfde.training.residual_search`).

    The cross-entropy method over the residual actor's parameters: each of ``generations``
    samples ``population`` actors from a diagonal Gaussian (mean ``mu``, std from ``sigma_init``,
    floored at ``sigma_min``; with ``mirrored`` in pairs ``mu +- std eps``), flies all of them on
    ``instances`` fresh seeded training-side instances each (one batched env; seeds
    ``seed_base + 100000 seed`` on), and refits the Gaussian to the ``elite`` best (return per
    UAV minus :data:`~torchrl_ctfde.envs.episodes.COLLISION_PENALTY` per collision) with
    ``weights`` ``"equal"`` (the cross-entropy method) or ``"log"`` (CMA-ES's recombination
    weights). Validation every ``logger.eval_every`` generations selects the saved ``mu``.
    """

    generations: int = 60
    population: int = 32
    elite: int = 16
    instances: int = 32
    sigma_init: float = 0.5
    sigma_min: float = 0.02
    seed_base: int = 200_000
    weights: str = "log"
    mirrored: bool = True

    def __post_init__(self):
        for key in ("generations", "population", "elite", "instances"):
            check_int(f"search.{key}", getattr(self, key))
        require(self.elite <= self.population, "search.elite", f"<= search.population ({self.population})", self.elite)
        check_int("search.seed_base", self.seed_base, 0)
        check_number("search.sigma_init", self.sigma_init, 0, low_open=True)
        check_number("search.sigma_min", self.sigma_min, 0)
        check_choice("search.weights", self.weights, ("equal", "log"))


@dataclass
class DistillConfig:
    """The planner-guided learner (``algo=lookahead_distillation``, :mod:`torchrl_ctfde.training.lookahead_distillation`).

    ``rounds`` DAgger rounds; each flies ``instances`` fresh training-side instances (seeds
    ``seed_base + 100000 seed + 1000 round`` on) of every swarm size in ``sizes``, labels every
    visited UAV-state with the lookahead's action (``horizon`` imagined steps; states whose two
    best candidates score within ``tie_tolerance`` are not labelled), aggregates them in a replay
    buffer of ``buffer_size`` UAV-states (the oldest overwritten past it) and fits the actor by
    ``epochs`` passes' worth of ``batch_size`` minibatches at learning rate ``lr``.
    """

    rounds: int = 6
    instances: int = 256
    sizes: List[int] = field(default_factory=lambda: [6])
    horizon: int = 10
    tie_tolerance: float = 1e-4
    epochs: float = 2.0
    batch_size: int = 512
    lr: float = 1e-3
    buffer_size: int = 2_000_000
    seed_base: int = 300_000

    def __post_init__(self):
        for key in ("rounds", "instances", "horizon", "batch_size", "buffer_size"):
            check_int(f"distill.{key}", getattr(self, key))
        sizes = list(self.sizes)
        require(len(sizes) >= 1 and all(isinstance(n, int) and n >= 2 for n in sizes), "distill.sizes",
                "a non-empty list of swarm sizes >= 2", sizes)
        check_number("distill.tie_tolerance", self.tie_tolerance, 0)
        check_number("distill.epochs", self.epochs, 0, low_open=True)
        check_number("distill.lr", self.lr, 0, low_open=True)
        check_int("distill.seed_base", self.seed_base, 0)


@dataclass
class FinetuneConfig:
    """MADDPG fine-tuning of the distilled actor (``algo=lookahead_guided_maddpg``, :mod:`torchrl_ctfde.training.guided_maddpg`).

    After the ``distill.rounds`` DAgger rounds, ``iterations`` iterations each fly ``instances``
    fresh training-side instances (seeds ``seed_base + 100000 seed + 1000 iteration`` on) of every
    size in ``distill.sizes`` with the actor and Gaussian noise of std ``sigma`` (action units),
    keep every UAV-transition in a replay buffer of ``buffer_size``, then take
    ``updates_per_iteration`` gradient steps of ``batch_size``: the per-UAV critic (``critic_cells``,
    ``critic_lr``; with ``algo.model_based`` on the world model's multi-step targets, the world
    model ``world_model_cells`` at ``world_model_lr``) and, after ``critic_warmup_iterations``,
    the actor at ``actor_lr`` on the critic's normalised gradient plus ``bc_coef`` times the
    Q-filtered cloning loss on the DAgger aggregate.
    """

    iterations: int = 8
    instances: int = 32
    sigma: float = 0.2
    updates_per_iteration: int = 400
    batch_size: int = 512
    actor_lr: float = 2e-5
    critic_lr: float = 3e-4
    world_model_lr: float = 1e-3
    critic_warmup_iterations: int = 2
    bc_coef: float = 5.0
    buffer_size: int = 500_000
    critic_cells: List[int] = field(default_factory=lambda: [256, 256])
    world_model_cells: List[int] = field(default_factory=lambda: [256, 256])
    seed_base: int = 400_000

    def __post_init__(self):
        for key in ("iterations", "critic_warmup_iterations", "seed_base"):
            check_int(f"finetune.{key}", getattr(self, key), 0)
        for key in ("instances", "updates_per_iteration", "batch_size", "buffer_size"):
            check_int(f"finetune.{key}", getattr(self, key))
        for key in ("sigma", "bc_coef"):
            check_number(f"finetune.{key}", getattr(self, key), 0)
        for key in ("actor_lr", "critic_lr", "world_model_lr"):
            check_number(f"finetune.{key}", getattr(self, key), 0, low_open=True)
        for key in ("critic_cells", "world_model_cells"):
            cells = list(getattr(self, key))
            require(len(cells) >= 1 and all(isinstance(c, int) and c >= 1 for c in cells), f"finetune.{key}",
                    "a non-empty list of positive widths", cells)


@dataclass
class TrainConfig:
    """``examples/ctfde_mpc.py``: train (and evaluate) one algorithm, for one or several seeds."""

    env: EnvConfig = field(default_factory=lambda: EnvConfig(num_envs=16))
    algo: AlgoConfig = MISSING  # an algorithm: conf/algo/<name>.yaml, or variant_defaults(name)
    optim: OptimConfig = field(default_factory=OptimConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    exploration: ExplorationConfig = field(default_factory=ExplorationConfig)
    collector: CollectorConfig = field(default_factory=CollectorConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    search: SearchConfig = field(default_factory=SearchConfig)
    distill: DistillConfig = field(default_factory=DistillConfig)
    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)
    seed: int = 0
    seeds: Optional[List[int]] = None  # several seeds: one run each, then mean +- std plots
    resume: Optional[str] = None  # a previous run directory to continue
    output_dir: Optional[str] = None  # default: hydra's run directory
    # torch intra-op threads: the nets and envs are small, so extra threads mostly spin
    threads: int = 1

    def __post_init__(self):
        require(isinstance(self.algo, AlgoConfig), "algo", "an algorithm (algo=<name>, or variant_defaults(name))",
                self.algo)
        require(self.collector.frames_per_batch % self.env.num_envs == 0, "collector.frames_per_batch",
                 f"a multiple of env.num_envs ({self.env.num_envs})", self.collector.frames_per_batch)
        require(self.seeds is None or len(self.seeds) >= 1, "seeds", "a non-empty list or null", self.seeds)
        require(self.threads >= 1, "threads", ">= 1", self.threads)
        head = actor_head(self.algo, self.model)
        require(head == "residual" or self.model.actor_center is None, "model.actor_center",
                "null unless the actor is residual (model.actor_head)", self.model.actor_center)
        require(not (head == "residual" and self.model.actor_init == "tuned"), "model.actor_init",
                "'mid' with a residual actor (it starts at its center)", self.model.actor_init)
        require(not (head == "residual" and self.algo.neighbours), "algo.neighbours",
                "0 with a residual actor (the neighbour-set actor has a tanh head over the box)", self.algo.neighbours)
        search = self.algo.trainer == "residual_search"
        require(not search or head == "residual", "model.actor_head",
                "'residual' or null for algo.trainer=residual_search (it searches a residual around a constant)",
                self.model.actor_head)
        # the MADDPG losses run the actor on imagined observations too, which hold no positions
        require(not self.model.shield_radius or search, "model.shield_radius",
                "0 unless algo.trainer=residual_search (the shield reads the UAVs' positions, which the world "
                "model does not imagine)", self.model.shield_radius)
        require(self.model.shield_radius <= self.env.scenario.d_nei, "model.shield_radius",
                f"<= env.scenario.d_nei ({self.env.scenario.d_nei:g}, what a UAV hears of its neighbours)",
                self.model.shield_radius)



def actor_head(algo: AlgoConfig, model: ModelConfig) -> str:
    """``model.actor_head``, or the algorithm's: ``"residual"`` for the residual search, else ``"box"``.

    Examples:
        >>> from torchrl_ctfde.config import AlgoConfig, ModelConfig, actor_head
        >>> algo = AlgoConfig(name="s", env_mode="ctfde", mean_field=True, trainer="residual_search")
        >>> actor_head(algo, ModelConfig()), actor_head(algo, ModelConfig(actor_head="box"))
        ('residual', 'box')
    """
    if model.actor_head is not None:
        return model.actor_head
    return "residual" if algo.trainer == "residual_search" else "box"


def actor_cells(algo: AlgoConfig, model: ModelConfig) -> List[int]:
    """``model.actor_cells``, or the algorithm's: ``[]`` (linear) for the residual search, else ``[256, 256]``."""
    if model.actor_cells is not None:
        return list(model.actor_cells)
    return [] if algo.trainer == "residual_search" else [256, 256]


def make_env(cfg: EnvConfig | DictConfig, **overrides) -> UAVPathfindingEnv:
    """Builds :class:`UAVPathfindingEnv` from an :class:`EnvConfig` (or its hydra node).

    Examples:
        >>> from torchrl_ctfde.config import EnvConfig, make_env
        >>> env = make_env(EnvConfig(num_envs=2, n_uavs=4, n_targets=2))
        >>> env.batch_size, env.n_uavs
        (torch.Size([2]), 4)
    """
    return UAVPathfindingEnv(**env_kwargs(cfg, **overrides))


def env_kwargs(cfg: EnvConfig | DictConfig, **overrides) -> dict:
    """The :class:`UAVPathfindingEnv` keyword arguments of an :class:`EnvConfig`.

    The planning mode is not the env node's: a training algorithm's ``algo.env_mode`` or a
    rollout's ``mode`` passes it as an override.

    Examples:
        >>> from torchrl_ctfde.config import EnvConfig, env_kwargs
        >>> env_kwargs(EnvConfig(num_envs=2), seed=3, mode="ctfde")["seed"], "mode" in env_kwargs(EnvConfig())
        (3, False)
    """
    if isinstance(cfg, DictConfig):
        cfg = OmegaConf.to_object(cfg)
    kwargs = {k: getattr(cfg, k) for k in EnvConfig.__dataclass_fields__}
    kwargs["n_hazards"] = tuple(kwargs["n_hazards"])
    if kwargs["dynamics"] != "point_mass":
        kwargs.pop("point_mass")
    kwargs.update(overrides)
    return kwargs


def register_configs() -> None:
    """Registers the schemas with hydra's ConfigStore (idempotent)."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    cs.store(name="rollout_schema", node=RolloutConfig)
    cs.store(name="train_schema", node=TrainConfig)
