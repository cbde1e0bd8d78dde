"""The one run harness every training algorithm runs on.

:func:`train` seeds every generator, finds the run's tuned constant (the reference line of the
learning curves and, for a residual actor, its center), builds the algorithm of ``algo.trainer``
(:data:`ALGORITHMS`) and loops its :meth:`~torchrl_ctfde.training.algorithm.TrainingAlgorithm.iteration`
with CSV logging (TorchRL's :class:`~torchrl.record.loggers.csv.CSVLogger`), a progress bar,
periodic validation on fixed instances (seeds ``logger.eval_seed`` on, disjoint from the
benchmarks' held-out and tuning instances) and the selection of the saved actor: with
``logger.select_best`` the actor of the best validation score (return per UAV minus
:data:`~torchrl_ctfde.envs.episodes.COLLISION_PENALTY` per collision) is ``actor.pt``,
``actor_final.pt`` the last one. ``checkpoint.pt`` (the algorithm's state, counters, the selected
actor and every random generator) is written atomically every ``checkpoint.interval_frames``
frames (or every iteration, for an algorithm that asks) and ``resume`` continues from it.
SIGTERM / SIGINT stop the loop at its next safe point, after a checkpoint
(:mod:`torchrl_ctfde.stopping`).
"""
from __future__ import annotations

import copy
import csv
import os
import random
import re
import shutil
import time
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
import torch
from omegaconf import OmegaConf
from torchrl._utils import logger as torchrl_logger
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.record.loggers.csv import CSVLogger
from tqdm.auto import tqdm

from torchrl_ctfde import stopping
from torchrl_ctfde.config import LoggerConfig, TrainConfig, actor_head
from torchrl_ctfde.envs.episodes import episode_summary, penalised_return, reset_instances
from torchrl_ctfde.evaluation import load_actor_checkpoint
from torchrl_ctfde.planners import TunedIFDSPolicy
from torchrl_ctfde.training.algorithm import TrainingAlgorithm
from torchrl_ctfde.training.builders import build_env, policy_spec
from torchrl_ctfde.training.guided_maddpg import LookaheadGuidedMADDPGTraining
from torchrl_ctfde.training.lookahead_distillation import LookaheadDistillationTraining
from torchrl_ctfde.training.maddpg import MADDPGTraining
from torchrl_ctfde.training.plots import plot_run, plot_seeds
from torchrl_ctfde.training.ray_collection import CollectorWorkerLost
from torchrl_ctfde.training.residual_search import ResidualSearchTraining

__all__ = ["ALGORITHMS", "ACTOR_FILE", "CHECKPOINT", "TUNE_SEED_BASE", "evaluate_policy", "train", "train_seeds",
           "run_tuned_constant"]

#: The training loops, by ``algo.trainer``.
ALGORITHMS = {"maddpg": MADDPGTraining, "residual_search": ResidualSearchTraining,
              "lookahead_distillation": LookaheadDistillationTraining,
              "lookahead_guided_maddpg": LookaheadGuidedMADDPGTraining}
CHECKPOINT = "checkpoint.pt"
ACTOR_FILE = "actor.pt"  # the selected actor (best validation score with logger.select_best)
FINAL_ACTOR_FILE = "actor_final.pt"  # the actor at the end of training
TUNED_FILE = "tuned_ifds.json"
#: Instance seeds from which a run's tuned constant is tuned (disjoint from the validation instances
#: at ``logger.eval_seed`` and from the benchmarks' held-out 10,000+ and tuning 20,000+).
TUNE_SEED_BASE = 50_000
_REFERENCE_METRICS = ("return", "success", "collisions")


def evaluate_policy(env, policy, seed: int) -> Dict[str, float]:
    """Mean metrics of ``policy`` (deterministic) on the seeded instances ``seed, seed + 1, ...``.

    Env ``b`` of ``env`` replays instance ``seed + b`` (:func:`~torchrl_ctfde.evaluation.reset_instances`),
    the instance the table runner and the benchmarks fly under that seed.
    """
    seeds = torch.arange(seed, seed + env.batch_size.numel())
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        out = episode_summary(env, policy, tensordict=reset_instances(env, seeds))
    return {k: float(v.float().mean()) for k, v in out.items()}


def run_tuned_constant(cfg: TrainConfig, seed: int, path: Path) -> TunedIFDSPolicy:
    """The run's tuned constant: the best constant IFDS action on training-side instances.

    A ``model.tune_points``-per-component grid search on ``model.tune_instances`` instances from
    seed ``TUNE_SEED_BASE + 1000 seed`` on (never an evaluation instance), in the training env's
    scenario and planning mode; read from ``path`` when it holds the one for these instances
    (:meth:`~torchrl_ctfde.planners.TunedIFDSPolicy.load_or_tune`), so a resumed run finds the same.
    """
    env = cfg.env
    first = TUNE_SEED_BASE + 1000 * seed
    seeds = range(first, first + cfg.model.tune_instances)
    kwargs = dict(n_uavs=env.n_uavs, change_interval=env.change_interval, n_targets=env.n_targets,
                  mode=cfg.algo.env_mode, points=cfg.model.tune_points, max_steps=env.max_steps,
                  n_hazards=env.n_hazards, scenario=env.scenario, device=env.device, progress=cfg.logger.progress)
    if cfg.logger.progress and not Path(path).is_file():
        # the grid's first episode step comes only after its batched env is built: say what is coming
        torchrl_logger.info(f"tuning the constant IFDS action: {cfg.model.tune_points ** 3} grid points x "
                            f"{cfg.model.tune_instances} instances of {env.max_steps} steps")
    return TunedIFDSPolicy.load_or_tune(path, seeds, **kwargs)


def _validation_set(state: dict):
    """The ``(eval_seed, eval_instances)`` a checkpoint's kept actor was scored on."""
    if "validation" in state["best"]:
        return tuple(state["best"]["validation"])
    logger = state.get("config", {}).get("logger", {})
    return logger.get("eval_seed", LoggerConfig.eval_seed), logger.get("eval_instances", LoggerConfig.eval_instances)


def _seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    random.seed(seed)
    np.random.seed(seed)


def _rng_state(envs) -> dict:
    return {"torch": torch.get_rng_state(), "python": random.getstate(), "numpy": np.random.get_state(),
            "envs": [env.base_env._gen.get_state() for env in envs]}


def _set_rng_state(state: dict, envs) -> None:
    torch.set_rng_state(state["torch"])
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    for env, gen in zip(envs, state["envs"]):
        env.base_env._gen.set_state(gen)


def _save_atomic(obj, path: Path) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _truncate_scalars(log_dir: Path, max_step: int) -> None:
    """Drops rows logged after the checkpoint a run resumes from (they will be logged again)."""
    for f in (log_dir / "scalars").rglob("*.csv"):
        rows = [r for r in csv.reader(open(f)) if r and int(float(r[0])) <= max_step]
        with open(f, "w", newline="") as fd:
            csv.writer(fd).writerows(rows)


def write_checkpoint(state: dict, run_dir: Path, keep: int, previous_frames: Optional[int]) -> None:
    """Writes ``checkpoint.pt`` atomically; with ``keep > 1`` the one it replaces stays as ``checkpoint_<frames>.pt``.

    The previous file is hard-linked under its frame count before the new one replaces it, so a
    kill at any moment leaves a complete ``checkpoint.pt``. Numbered files beyond the newest
    ``keep - 1`` are removed after the new checkpoint is in place.
    """
    path = run_dir / CHECKPOINT
    tmp = path.with_suffix(".pt.tmp")
    torch.save(state, tmp)
    if keep > 1 and previous_frames is not None and path.exists() and previous_frames != state["frames"]:
        older = run_dir / f"checkpoint_{previous_frames}.pt"
        staged = older.with_suffix(".pt.tmp")
        staged.unlink(missing_ok=True)
        try:
            os.link(path, staged)
        except OSError:  # no hard links on this filesystem
            shutil.copyfile(path, staged)
        os.replace(staged, older)  # a complete file or none, also when a stale one had that name
    os.replace(tmp, path)
    numbered = sorted((int(m.group(1)), f) for f in run_dir.glob("checkpoint_*.pt")
                      if (m := re.fullmatch(r"checkpoint_(\d+)\.pt", f.name)))
    for _, f in numbered[: max(0, len(numbered) - (keep - 1))]:
        f.unlink()


class _Run:
    """One seed's run of an algorithm in ``run_dir``: its counters, files, selection and checkpoints."""

    def __init__(self, cfg: TrainConfig, run_dir: Path, seed: int):
        torch.set_num_threads(cfg.threads)
        run_dir.mkdir(parents=True, exist_ok=True)
        _seed_everything(seed)
        self.cfg, self.run_dir, self.seed = cfg, run_dir, seed
        self.iteration = self.frames = 0
        self.wall_before = 0.0
        # the actor with the best validation score so far (what actor.pt holds with logger.select_best)
        self.best = {"score": -float("inf"), "frames": 0, "actor": None}
        self.saved = {"frames": None, "complete": False}  # checkpoint.pt on disk: its frames, whether final
        self.validated_frames: Optional[int] = None  # the frame count of the last validation
        self.validation_set = (cfg.logger.eval_seed, cfg.logger.eval_instances)
        self.log = CSVLogger(exp_name=".", log_dir=str(run_dir)).log_scalar
        self.eval_env = build_env(cfg.env, cfg.algo, num_envs=cfg.logger.eval_instances, seed=cfg.logger.eval_seed)
        ckpt = run_dir / CHECKPOINT
        state = torch.load(ckpt, weights_only=False) if ckpt.exists() else None
        if state is not None and "env" in state.get("rng", {}):  # a MADDPG run of the loop before the harness
            state["rng"]["envs"] = [state["rng"].pop("env")]
        if state is not None and ("search" in state or "envs" not in state.get("rng", {})):
            raise ValueError(f"{ckpt} was written by an older training loop and does not resume: start a new run "
                             f"directory (its actor files still load with load_actor_checkpoint).")
        self.tuned = run_tuned_constant(cfg, seed, run_dir / TUNED_FILE)
        center = None
        if actor_head(cfg.algo, cfg.model) == "residual":
            center = cfg.model.actor_center if cfg.model.actor_center is not None else self.tuned.action.tolist()
        start = self.tuned.action.tolist() if cfg.model.actor_init == "tuned" else None
        self.spec = policy_spec(cfg.env, cfg.algo, cfg.model, center)
        self.algorithm: TrainingAlgorithm = ALGORITHMS[cfg.algo.trainer](cfg, seed, center, start)
        if state is not None:
            self.algorithm.load_state_dict(state["components"])
            self.iteration, self.frames, self.wall_before = state["iteration"], state["frames"], state["wall_time"]
            self.saved.update(frames=self.frames, complete=state.get("complete", False))
            self.best = state.get("best", self.best)
            self.validated_frames = state.get("validated_frames")
            if self.best["actor"] is not None and _validation_set(state) != self.validation_set:
                self._rescore_kept_actor()
            _set_rng_state(state["rng"], self.algorithm.envs)
            _truncate_scalars(run_dir, self.frames)
        else:
            OmegaConf.save(OmegaConf.structured(cfg), run_dir / "config.yaml")
            references = {"tuned_ifds": self.tuned, "lookahead": self.algorithm.teacher}
            for name, policy in references.items():  # on the validation instances, once
                if policy is not None:
                    reference = evaluate_policy(self.eval_env, policy, cfg.logger.eval_seed)
                    for k in _REFERENCE_METRICS:
                        self.log(f"eval/{name}_{k}", reference[k], step=0)
        self.t_start = time.perf_counter()

    def wall(self) -> float:
        return self.wall_before + time.perf_counter() - self.t_start

    def checkpoint(self, complete: bool = False) -> None:
        state = {"complete": complete, "iteration": self.iteration, "frames": self.frames, "wall_time": self.wall(),
                 "components": self.algorithm.state_dict(), "rng": _rng_state(self.algorithm.envs),
                 "config": OmegaConf.to_container(OmegaConf.structured(self.cfg)), "best": self.best,
                 "validated_frames": self.validated_frames}
        write_checkpoint(state, self.run_dir, keep=self.cfg.checkpoint.keep, previous_frames=self.saved["frames"])
        self.saved["frames"] = self.frames
        self._save_actor_files()

    def _save_actor_files(self) -> None:
        """``actor.pt`` (the selected actor with ``logger.select_best``, else the last) and ``actor_final.pt``."""
        last = self.algorithm.actor.state_dict()
        config = self.spec.to_config()
        chosen = self.best["actor"] if self.cfg.logger.select_best and self.best["actor"] is not None else last
        chosen_frames = self.best["frames"] if chosen is not last else self.frames
        _save_atomic({"actor": chosen, "config": {**config, "frames": chosen_frames}}, self.run_dir / ACTOR_FILE)
        _save_atomic({"actor": last, "config": {**config, "frames": self.frames}}, self.run_dir / FINAL_ACTOR_FILE)

    def _rescore_kept_actor(self) -> None:
        """Scores the kept actor again on this run's validation set, which differs from the checkpoint's.

        Scores on different instances do not compare, so a run resumed with other ``logger.eval_*``
        settings re-scores the actor it kept and validates its last actor again before it finishes.
        """
        actor = copy.deepcopy(self.algorithm.actor)
        actor.load_state_dict(self.best["actor"])
        metrics = evaluate_policy(self.eval_env, actor, self.cfg.logger.eval_seed)
        self.best.update(score=float(penalised_return(metrics["return"], metrics["collisions"])),
                         validation=self.validation_set)
        self.validated_frames = None
        self.saved["complete"] = False

    def validate_and_select(self) -> None:
        """Flies the actor on the validation instances, logs ``eval/*`` and keeps it if it scores best."""
        actor = self.algorithm.actor
        metrics = evaluate_policy(self.eval_env, actor, self.cfg.logger.eval_seed)
        for k in ("return", "success", "collisions", "path_length", "steps"):
            self.log(f"eval/{k}", metrics[k], step=self.frames)
        self.validated_frames = self.frames
        score = float(penalised_return(metrics["return"], metrics["collisions"]))
        if score > self.best["score"]:
            self.best.update(score=score, frames=self.frames, validation=self.validation_set,
                             actor={k: v.detach().clone() for k, v in actor.state_dict().items()})

    def stop_here(self):
        """Writes the checkpoint (unless it is current) and raises TrainingStopped."""
        if self.saved["frames"] != self.frames:
            self.checkpoint()
        raise stopping.TrainingStopped(stopping.requested(), self.frames, self.run_dir)

    def loop(self) -> None:
        cfg, algorithm = self.cfg, self.algorithm
        interval = cfg.checkpoint.interval_frames
        if stopping.requested() is not None:  # stopped while starting: the run exists from frame 0 on
            self.stop_here()
        algorithm.start(self.frames)
        if not algorithm.iterations_left(self.frames, self.iteration):
            return
        position, total = algorithm.progress(self.frames, self.iteration)
        bar = tqdm(total=total, initial=position, desc=f"{cfg.algo.name} seed {self.seed}",
                   unit=algorithm.progress_unit) if cfg.logger.progress else None
        try:
            while algorithm.iterations_left(self.frames, self.iteration):
                collected, stats = algorithm.iteration(self.frames)
                self.iteration += 1
                self.frames += collected
                stats["time/wall"] = self.wall()
                for k, v in stats.items():
                    self.log(k, v, step=self.frames)
                if bar is not None:
                    bar.update(algorithm.progress(self.frames, self.iteration)[0] - bar.n)
                    bar.set_postfix(algorithm.postfix(stats))
                if stopping.requested() is not None:
                    break
                if algorithm.validate_every_iteration or self.iteration % cfg.logger.eval_every == 0:
                    self.validate_and_select()
                if algorithm.checkpoint_every_iteration or self.frames // interval > (self.saved["frames"] or 0) // interval:
                    self.checkpoint()
                if stopping.requested() is not None:
                    break
        except CollectorWorkerLost as lost:  # collector=ray: keep every finished iteration, then say how to resume
            if self.saved["frames"] != self.frames:
                self.checkpoint()
            raise CollectorWorkerLost(lost.worker, lost.num_workers, lost.reason, self.frames, self.run_dir) from lost
        finally:
            algorithm.close()
            if bar is not None:
                bar.close()

    def finish(self) -> Dict[str, float]:
        """The final validation and checkpoint (once), the run's plots, and ``actor.pt``'s validation metrics."""
        if stopping.requested() is not None:
            self.stop_here()
        # a finished run resumed (e.g. the seeds before a stopped one) logs nothing twice; one resumed
        # with a larger budget has run new iterations and is validated again
        if not (self.saved["complete"] and self.saved["frames"] == self.frames):
            if self.validated_frames != self.frames or self.best["actor"] is None:
                self.validate_and_select()  # else the loop has just validated this actor
            self.checkpoint(complete=True)
        actor = load_actor_checkpoint(self.run_dir / ACTOR_FILE).policy  # rebuilt as the tables load it
        final = evaluate_policy(self.eval_env, actor, self.cfg.logger.eval_seed)
        final["selected_frames"] = float(self.best["frames"] if self.cfg.logger.select_best else self.frames)
        if self.cfg.logger.plots:
            plot_run(self.run_dir, title=f"{self.cfg.algo.name}, seed {self.seed}")
        final.update(frames=self.frames, iterations=self.iteration, wall_time=self.wall())
        if stopping.requested() is not None:  # a signal during the final validation: the run is complete
            raise stopping.TrainingStopped(stopping.requested(), self.frames, self.run_dir)
        return final


def train(cfg: TrainConfig, run_dir: str | Path, seed: Optional[int] = None) -> Dict[str, float]:
    """Trains ``cfg``'s algorithm for one seed in ``run_dir``; resumes from ``run_dir/checkpoint.pt`` if present.

    SIGTERM and SIGINT stop the run cleanly (:mod:`torchrl_ctfde.stopping`): the loop finishes the
    step it is in (the rest of that iteration's updates and its validation are skipped, not made
    up after resume), writes the checkpoint and raises
    :class:`~torchrl_ctfde.stopping.TrainingStopped`, whose message says where to resume from.
    Resuming a finished run re-logs nothing.

    Returns:
        the validation metrics of the saved ``actor.pt`` (``success``, ``return``, ``collisions``,
        ...), plus ``frames``, ``iterations`` and ``wall_time``.

    Raises:
        TrainingStopped: after a signal, once the checkpoint is written.

    Examples:
        >>> import tempfile
        >>> from torchrl_ctfde.training import load_train_config, train
        >>> cfg = load_train_config("algo=ifds_residual_search", "experiment=smoke", "model.actor_cells=[]",
        ...                         "search.population=2", "search.elite=1", "search.instances=1",
        ...                         "search.generations=1", "logger.plots=false")
        >>> train(cfg, tempfile.mkdtemp(), seed=0)["iterations"]
        1
    """
    seed = cfg.seed if seed is None else seed
    owns_handlers = not stopping.installed() and stopping.install()
    try:
        run = _Run(cfg, Path(run_dir), seed)
        run.loop()
        return run.finish()
    finally:
        if owns_handlers:
            stopping.uninstall()


def train_seeds(cfg: TrainConfig, output_dir: str | Path) -> List[Dict[str, float]]:
    """Runs :func:`train` for ``cfg.seeds`` (or ``cfg.seed``) in ``output_dir/seed_<s>``; plots mean +- std.

    A signal stops the seed that is running (:func:`train`); the
    :class:`~torchrl_ctfde.stopping.TrainingStopped` it raises names ``output_dir`` as the
    directory to resume, which continues that seed and runs the ones after it (so does the
    :class:`~torchrl_ctfde.training.ray_collection.CollectorWorkerLost` of a lost Ray worker).
    """
    output_dir = Path(output_dir)
    seeds = list(cfg.seeds) if cfg.seeds else [cfg.seed]
    owns_handlers = not stopping.installed() and stopping.install()
    try:
        results = [train(cfg, output_dir / f"seed_{s}", seed=s) for s in seeds]
    except (stopping.TrainingStopped, CollectorWorkerLost) as stop:  # resume= takes this directory, not the seed's
        stop.run_dir = output_dir
        stop.args = (stop.message(),)
        raise
    finally:
        if owns_handlers:
            stopping.uninstall()
    if cfg.logger.plots and len(seeds) > 1:
        plot_seeds([output_dir / f"seed_{s}" for s in seeds], output_dir / "learning_curve.png", title=cfg.algo.name)
    return results
