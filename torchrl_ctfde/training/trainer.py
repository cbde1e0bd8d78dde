"""The training loop (Algorithm 2 of the paper) with logging, evaluation, checkpoints and plots.

One iteration: collect ``frames_per_batch`` frames with the exploring policy, extend the replay
buffer, then ``updates_per_iteration`` times sample a batch, update the world model (eq. 21; model
variants), the critic (eq. 1 or 19 with the targets of eq. 20) and the actor (eq. 2), and
soft-update the targets. Every ``logger.eval_every`` iterations the deterministic actor is
evaluated on fixed validation instances (seeds ``logger.eval_seed`` on, disjoint from the
benchmarks' held-out and tuning instances); with ``logger.select_best`` the actor of the best
validation score (return per UAV minus 2 per collision) is the one saved as ``actor.pt``
(``actor_final.pt`` is the last one). Every ``checkpoint.interval_frames`` frames everything
needed to continue (networks, targets, optimisers, the filled part of the replay buffer,
exploration noise, RNG states, counters) is written atomically to ``checkpoint.pt``
(``checkpoint.keep`` of them are kept). SIGTERM / SIGINT stop the loop at its next safe point,
after a checkpoint (:mod:`torchrl_ctfde.stopping`).
"""
from __future__ import annotations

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
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.record.loggers.csv import CSVLogger

from torchrl_ctfde import stopping
from torchrl_ctfde.config import TrainConfig
from torchrl_ctfde.evaluation import episode_summary, load_actor_checkpoint, reset_instances
from torchrl_ctfde.planners import FixedIFDSPolicy
from torchrl_ctfde.planners.tuned_ifds import COLLISION_PENALTY
from torchrl_ctfde.modules.actor_critic import start_actor_at
from torchrl_ctfde.training.builders import build_collector, build_components, build_env, policy_spec
from torchrl_ctfde.training.ray_collection import CollectorWorkerLost
from torchrl_ctfde.training.plots import plot_run, plot_seeds

__all__ = ["train", "train_seeds", "evaluate_policy", "CHECKPOINT", "ACTOR_FILE"]

CHECKPOINT = "checkpoint.pt"
ACTOR_FILE = "actor.pt"  # the selected actor (best validation score with logger.select_best)
FINAL_ACTOR_FILE = "actor_final.pt"  # the actor at the end of training
TUNED_FILE = "tuned_ifds.json"


def evaluate_policy(env, policy, seed: int) -> Dict[str, float]:
    """Mean metrics of ``policy`` (deterministic) on the seeded instances ``seed, seed + 1, ...``.

    Env ``b`` of ``env`` replays instance ``seed + b`` (:func:`~torchrl_ctfde.evaluation.reset_instances`),
    the instance the table runner and the benchmarks fly under that seed.
    """
    seeds = torch.arange(seed, seed + env.batch_size.numel())
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        out = episode_summary(env, policy, tensordict=reset_instances(env, seeds))
    return {k: float(v.float().mean()) for k, v in out.items()}


def _rng_state(env) -> dict:
    return {
        "torch": torch.get_rng_state(),
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "env": env.base_env._gen.get_state(),
    }


def _set_rng_state(state: dict, env) -> None:
    torch.set_rng_state(state["torch"])
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    env.base_env._gen.set_state(state["env"])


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


def _episode_stats(batch) -> Dict[str, float]:
    done = batch.get(("next", "done"))[..., 0]
    if not bool(done.any()):
        return {}
    nxt = batch.get("next")
    info = nxt.get(("agents", "info"))
    return {
        "train/episode_return": nxt.get(("agents", "episode_reward"))[done].mean().item(),
        "train/success": nxt.get("terminated")[done].float().mean().item(),
        "train/collisions": info.get("collisions")[done].sum(-2).float().mean().item(),
        "train/path_length": info.get("path_length")[done].mean().item(),
        "train/episodes": float(done.sum().item()),
    }


def train(cfg: TrainConfig, run_dir: str | Path, seed: Optional[int] = None) -> Dict[str, float]:
    """Trains one variant for one seed in ``run_dir``; resumes from ``run_dir/checkpoint.pt`` if present.

    SIGTERM and SIGINT stop the run cleanly (:mod:`torchrl_ctfde.stopping`): the loop finishes the
    gradient step or the collection step it is in (the rest of that iteration's updates and its
    evaluation are skipped, not made up after resume), writes the checkpoint and raises
    :class:`~torchrl_ctfde.stopping.TrainingStopped`, whose message says where to resume from.
    Resuming a finished run re-logs nothing.

    Returns:
        the final evaluation metrics (``success``, ``return``, ``collisions``, ...), plus
        ``frames``, ``iterations`` and ``wall_time``.

    Raises:
        TrainingStopped: after a signal, once the checkpoint is written.
    """
    seed = cfg.seed if seed is None else seed
    owns_handlers = not stopping.installed() and stopping.install()
    try:
        if cfg.search.method is not None:
            from torchrl_ctfde.training.actor_search import train_search

            return train_search(cfg, Path(run_dir), seed)
        return _train(cfg, Path(run_dir), seed)
    finally:
        if owns_handlers:
            stopping.uninstall()


def _train(cfg: TrainConfig, run_dir: Path, seed: int) -> Dict[str, float]:
    torch.set_num_threads(cfg.threads)
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    random.seed(seed)
    np.random.seed(seed)
    cfg = with_actor_center(cfg, seed, run_dir)
    env = build_env(cfg.env, cfg.algo, seed=seed)
    eval_env = build_env(cfg.env, cfg.algo, num_envs=cfg.logger.eval_instances, seed=cfg.logger.eval_seed)
    parts = build_components(cfg, env)
    logger = CSVLogger(exp_name=".", log_dir=str(run_dir))
    log = logger.log_scalar

    iteration, frames, wall_before = 0, 0, 0.0
    # the actor with the best validation score so far (what actor.pt holds with logger.select_best)
    best = {"score": -float("inf"), "frames": 0, "actor": None}
    ckpt_path = run_dir / CHECKPOINT
    saved = {"frames": None, "complete": False}  # the checkpoint.pt on disk: its frames, whether it is the final one
    if ckpt_path.exists():
        state = torch.load(ckpt_path, weights_only=False)
        parts.load_state_dict(state["components"])
        iteration, frames, wall_before = state["iteration"], state["frames"], state["wall_time"]
        saved["frames"], saved["complete"] = frames, state.get("complete", False)
        best = state.get("best", best)
        _set_rng_state(state["rng"], env)
        _truncate_scalars(run_dir, frames)
    else:
        start_run_files(cfg, run_dir, eval_env, log)
        if cfg.model.actor_init == "tuned":
            tuned = tune_start(cfg, seed)
            start_actor_at(parts.actor, tuned.action.tolist())
            tuned.save(run_dir / TUNED_FILE)
            for k in ("return", "success", "collisions"):
                log(f"eval/tuned_ifds_{k}", evaluate_policy(eval_env, tuned, cfg.logger.eval_seed)[k], step=0)

    col = cfg.collector
    remaining = col.total_frames - frames
    t_start = time.perf_counter()

    def checkpoint(complete: bool = False):
        state = {
            "complete": complete,  # the run's final checkpoint, after its final evaluation
            "iteration": iteration,
            "frames": frames,
            "wall_time": wall_before + time.perf_counter() - t_start,
            "components": parts.state_dict(),
            "rng": _rng_state(env),
            "config": OmegaConf.to_container(OmegaConf.structured(cfg)),
            "best": best,
        }
        _write_checkpoint(state, run_dir, keep=cfg.checkpoint.keep, previous_frames=saved["frames"])
        saved["frames"] = frames
        save_actor_files(cfg, env, run_dir, parts.actor, best, frames)

    def stop_here():
        """Writes the checkpoint (unless it is current) and raises TrainingStopped."""
        if saved["frames"] != frames:
            checkpoint()
        raise stopping.TrainingStopped(stopping.requested(), frames, run_dir)

    def evaluate_and_select() -> Dict[str, float]:
        return validate_and_select(cfg, eval_env, parts.actor, best, frames, log)

    if stopping.requested() is not None:  # stopped while starting: the run exists from frame 0 on
        stop_here()
    interval = cfg.checkpoint.interval_frames
    if remaining >= col.frames_per_batch:
        cfg_run = cfg
        if frames:
            cfg_run = OmegaConf.to_object(OmegaConf.structured(cfg))
            cfg_run.collector.init_random_frames = max(0, col.init_random_frames - frames)
        collector = build_collector(cfg_run, env, parts.policy, remaining, seed)
        bar = None
        if cfg.logger.progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=col.total_frames, initial=frames, desc=f"{cfg.algo.name} seed {seed}", unit="frames")
        try:
            for batch in collector:
                iteration += 1
                frames += batch.numel()
                parts.buffer.extend(batch.reshape(-1))
                stats = _episode_stats(batch)
                # a signal during collection: this batch is kept (buffer, frames, logs), no update
                if frames > col.init_random_frames and stopping.requested() is None:
                    if frames >= cfg.algo.model_warmup_frames:
                        parts.use_model_targets()
                    stats.update(_update(cfg, parts, train_actor=frames > cfg.optim.actor_delay_frames,
                                         should_stop=stopping.requested))
                    parts.exploration.step(batch.numel())
                    if col.kind in ("multi", "ray"):
                        collector.update_policy_weights_()
                stats["train/sigma"] = float(parts.exploration.sigma)
                stats["time/wall"] = wall_before + time.perf_counter() - t_start
                for k, v in stats.items():
                    log(k, v, step=frames)
                if bar is not None:
                    bar.update(batch.numel())
                    bar.set_postfix(
                        {k.split("/")[-1]: f"{v:.3g}" for k, v in stats.items() if k in ("train/episode_return", "loss/value")}
                    )
                if stopping.requested() is not None:
                    break
                if iteration % cfg.logger.eval_every == 0:
                    evaluate_and_select()
                if frames // interval > (saved["frames"] or 0) // interval:
                    checkpoint()
                if stopping.requested() is not None:
                    break
        except CollectorWorkerLost as lost:  # collector=ray: keep every finished iteration, then say how to resume
            if saved["frames"] != frames:
                checkpoint()
            raise CollectorWorkerLost(lost.worker, lost.num_workers, lost.reason, frames, run_dir) from lost
        finally:
            collector.shutdown()
            if bar is not None:
                bar.close()
    if stopping.requested() is not None:
        stop_here()
    # a finished run resumed (e.g. the seeds before a stopped one) logs nothing twice; one resumed
    # with a larger total_frames has collected new frames and is evaluated again
    if not (saved["complete"] and saved["frames"] == frames):
        if iteration % cfg.logger.eval_every or best["actor"] is None:  # else the loop has just evaluated it
            evaluate_and_select()
        checkpoint(complete=True)
    final = finish_run(cfg, run_dir, eval_env, best, frames, iteration, wall_before + time.perf_counter() - t_start,
                       title=f"{cfg.algo.name}, seed {seed}")
    if stopping.requested() is not None:  # a signal during the final evaluation: the run is complete
        raise stopping.TrainingStopped(stopping.requested(), frames, run_dir)
    return final


def start_run_files(cfg: TrainConfig, run_dir: Path, eval_env, log) -> None:
    """A new run's ``config.yaml`` and the fixed IFDS's validation metrics at step 0 (``eval/fixed_ifds_*``)."""
    OmegaConf.save(OmegaConf.structured(cfg), run_dir / "config.yaml")
    baseline = evaluate_policy(eval_env, FixedIFDSPolicy(), cfg.logger.eval_seed)
    for k in ("return", "success", "collisions"):
        log(f"eval/fixed_ifds_{k}", baseline[k], step=0)


def finish_run(cfg: TrainConfig, run_dir: Path, eval_env, best: dict, frames: int, iterations: int, wall: float,
               title: str) -> Dict[str, float]:
    """The validation metrics of the saved ``actor.pt`` (rebuilt from its file), the run's plots and its counters."""
    final = _evaluate_file(run_dir / ACTOR_FILE, eval_env, seed=cfg.logger.eval_seed)
    final["selected_frames"] = float(best["frames"] if cfg.logger.select_best else frames)
    if cfg.logger.plots:
        plot_run(run_dir, title=title)
    final.update(frames=frames, iterations=iterations, wall_time=wall)
    return final


def validate_and_select(cfg: TrainConfig, eval_env, actor, best: dict, frames: int, log) -> Dict[str, float]:
    """Flies ``actor`` on the validation instances, logs ``eval/*`` at ``frames`` and keeps it in ``best`` if it scores best.

    The score is return per UAV minus ``SELECTION_COLLISION_PENALTY`` per collision; ``best``
    holds ``score``, ``frames`` and a copy of the actor's state.
    """
    metrics = evaluate_policy(eval_env, actor, cfg.logger.eval_seed)
    for k in ("return", "success", "collisions", "path_length", "steps"):
        log(f"eval/{k}", metrics[k], step=frames)
    score = metrics["return"] - SELECTION_COLLISION_PENALTY * metrics["collisions"]
    if score > best["score"]:
        best.update(score=score, frames=frames, actor={k: v.detach().clone() for k, v in actor.state_dict().items()})
    return metrics


def save_actor_files(cfg: TrainConfig, env, run_dir: Path, actor, best: dict, frames: int) -> None:
    """Writes ``actor.pt`` (the selected actor with ``logger.select_best``, else the last) and ``actor_final.pt``."""
    last = actor.state_dict()
    spec = actor_config(cfg, env)
    chosen = best["actor"] if cfg.logger.select_best and best["actor"] is not None else last
    _save_atomic({"actor": chosen, "config": {**spec, "frames": best["frames"] if chosen is not last else frames}},
                 run_dir / ACTOR_FILE)
    _save_atomic({"actor": last, "config": {**spec, "frames": frames}}, run_dir / FINAL_ACTOR_FILE)


def _write_checkpoint(state: dict, run_dir: Path, keep: int, previous_frames: Optional[int]) -> None:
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


#: Instance seeds from which training-side tuning draws (disjoint from the validation instances
#: at ``logger.eval_seed`` and from the benchmarks' held-out 10,000+ and tuning 20,000+).
TUNE_SEED_BASE = 50_000
#: Validation score of the actor selection: return per UAV minus this per collision (as the tuned constant's).
SELECTION_COLLISION_PENALTY = COLLISION_PENALTY


def _evaluate_file(path: Path, eval_env, seed: int) -> Dict[str, float]:
    """Validation metrics of a saved actor file (rebuilt as the tables and benchmarks load it)."""
    return evaluate_policy(eval_env, load_actor_checkpoint(path).policy, seed)


def with_actor_center(cfg: TrainConfig, seed: int, run_dir: Path) -> TrainConfig:
    """``cfg`` with ``model.actor_center`` set to the tuned constant for a residual actor without one.

    The constant is :func:`tune_start`'s (deterministic in ``seed``, so a resumed run finds the
    same one), saved as ``run_dir/tuned_ifds.json``. Other configs are returned unchanged.
    """
    if cfg.model.actor_head != "residual" or cfg.model.actor_center is not None:
        return cfg
    tuned = tune_start(cfg, seed)
    tuned.save(run_dir / TUNED_FILE)
    cfg = OmegaConf.to_object(OmegaConf.structured(cfg))
    cfg.model.actor_center = [float(a) for a in tuned.action.tolist()]
    return cfg


def tune_start(cfg: TrainConfig, seed: int):
    """The tuned constant of ``model.actor_init="tuned"``: a grid search on training-side instances.

    ``model.tune_instances`` instances from seed ``TUNE_SEED_BASE + 1000 seed`` on (never the
    evaluation instances), ``model.tune_points`` per action component, in the training env's
    scenario and planning mode.
    """
    from torchrl_ctfde.planners import TunedIFDSPolicy

    env = cfg.env
    first = TUNE_SEED_BASE + 1000 * seed
    return TunedIFDSPolicy.tune(
        range(first, first + cfg.model.tune_instances), n_uavs=env.n_uavs, change_interval=env.change_interval,
        n_targets=env.n_targets, mode=cfg.algo.env_mode, points=cfg.model.tune_points, max_steps=env.max_steps,
        n_hazards=env.n_hazards, scenario=env.scenario, device=env.device, progress=False,
    )


def _update(cfg: TrainConfig, parts, train_actor: bool = True, should_stop=None) -> Dict[str, float]:
    """``updates_per_iteration`` gradient steps; returns the mean of the logged losses.

    With ``train_actor=False`` (the first ``optim.actor_delay_frames`` frames) only the critic (and
    the world model) learn: the actor follows the critic's gradient once that has seen some data.
    ``should_stop`` (a callable) is polled after each gradient step; when it returns something
    other than ``None`` the remaining steps are skipped (a signal's safe point).
    """
    opt = cfg.optim
    logs: Dict[str, List[float]] = {}
    for step in range(opt.updates_per_iteration):
        sample = parts.buffer.sample()
        actor_step = train_actor and step % opt.policy_delay == 0
        # the critic's targets (and F, hence N) come from the world model before it has learned
        # from this batch: F measures the model on data it has not been fitted to
        out = parts.loss(sample)
        loss_actor = out["loss_actor"]
        loss_value = out["loss_value"] if "loss_value" in out.keys() else out["loss_qvalue"]  # DDPG / TD3
        if opt.preactivation_penalty > 0:
            head = parts.actor[0]  # the MLP before the TanhModule
            pre = head(sample.select(*head.in_keys)).get(head.out_keys[0])
            square = pre.pow(2).mean()
            loss_actor = loss_actor + opt.preactivation_penalty * square
            logs.setdefault("loss/actor_preactivation_sq", []).append(square.item())
        (loss_actor + loss_value if actor_step else loss_value).backward()
        for optim in (parts.actor_optim, parts.critic_optim) if actor_step else (parts.critic_optim,):
            params = [p for g in optim.param_groups for p in g["params"]]
            torch.nn.utils.clip_grad_norm_(params, opt.max_grad_norm)
            optim.step()
            optim.zero_grad(set_to_none=True)
        parts.target_updater.step()
        if parts.world_model is not None:
            wm = parts.world_model_loss(sample)
            (wm["loss_observation"] + wm["loss_reward"]).backward()
            torch.nn.utils.clip_grad_norm_(parts.world_model.parameters(), opt.max_grad_norm)
            parts.world_model_optim.step()
            parts.world_model_optim.zero_grad(set_to_none=True)
            logs.setdefault("loss/world_model_observation", []).append(wm["loss_observation"].item())
            logs.setdefault("loss/world_model_reward", []).append(wm["loss_reward"].item())
            logs.setdefault("train/model_error", []).append(wm["model_error"].item())
        logs.setdefault("loss/actor", []).append(out["loss_actor"].item())
        logs.setdefault("loss/value", []).append(loss_value.item())
        if parts.world_model is not None:  # 1 while the targets are still TD(0)
            n = float(out["horizon_mean"]) if "horizon_mean" in out.keys() else 1.0
            logs.setdefault("train/horizon_mean", []).append(n)
        if should_stop is not None and should_stop() is not None:
            break
    return {k: float(np.mean(v)) for k, v in logs.items()}


def actor_config(cfg: TrainConfig, env) -> dict:
    """The :class:`~torchrl_ctfde.policy_spec.PolicySpec` of the trained actor as its files hold it.

    What :func:`torchrl_ctfde.evaluation.load_actor_checkpoint` and
    :func:`torchrl_ctfde.deploy.export_policy` read (:meth:`PolicySpec.to_config`); ``env`` is
    the training env, checked to read what the spec says.
    """
    spec = policy_spec(cfg.env, cfg.algo, cfg.model)
    width = int(env.observation_spec["agents", "observation"].shape[-1])
    if width != spec.observation_dim:
        raise RuntimeError(f"the training env's observation is {width} wide, its policy spec says {spec.observation_dim}.")
    return spec.to_config()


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
