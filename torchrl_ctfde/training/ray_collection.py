"""``collector=ray``: TorchRL's :class:`~torchrl.collectors.distributed.RayCollector` for the training loop.

``collector.num_workers`` remote collectors (Ray actors, one CPU each), each a TorchRL
:class:`~torchrl.collectors.Collector` over a batched ``UAVPathfindingEnv`` with
``env.num_envs / num_workers`` instances and its own seed, built by the same env factory as
``collector=multi`` (mean field and the other transforms included). The collection is synchronous:
each iteration every worker collects ``frames_per_batch / num_workers`` frames with the current
policy and the batches are stacked, as ``MultiSyncCollector`` does, so the frames go into the same
replay buffer and loss as with the other collectors.

Weights: after each iteration's updates the training loop calls ``update_policy_weights_()``,
which pushes the exploring policy's parameters and buffers (the annealed noise scale included)
with TorchRL's :class:`~torchrl.collectors.RayWeightUpdater`: one ``ray.put`` of the weights and
one ``update_policy_weights_`` call per worker, queued before the worker's next ``next()`` (Ray
runs an actor's calls in order), so every batch is collected with the weights of the iteration
before it. That updater travels through Ray's own object store and RPC, which a local Ray keeps
on the loopback address. The collector's default, ``RayWeightSyncScheme``, is not used: it opens
a ``torch.distributed`` TCPStore, which listens on every interface whatever address it is given.

Ray: ``collector.ray_address`` joins a running cluster (within 15 s, or an error naming the
key); unset, a local loopback-only Ray with ``collector.ray_num_cpus`` CPUs is started
(:func:`torchrl_ctfde.ray_runtime.init_local_ray`) and shut down with the collector. Each node of a
cluster needs this package installed (``pip install -e ".[distributed]"``).

A worker that dies (its node lost, ``ray.kill``, out of memory) is not replaced: RayCollector
does not restart remote collectors, and a restarted one would replay its seed's episodes from
the start. The next collection raises :class:`CollectorWorkerLost`; the training loop then writes
its checkpoint at the last finished iteration (every CSV row it logged is kept: the logger writes
and flushes each row as it is logged) and re-raises the error with the frame and the resume
command, so ``resume=<run dir>`` continues the run on a fresh set of workers.

Signals: Ray starts its workers in process groups of their own, so a Ctrl-C at the terminal
reaches the training process (a clean stop at its next safe point, :mod:`torchrl_ctfde.stopping`)
and not the workers, which the collector's shutdown then ends; the workers also ignore SIGINT, for
a launcher that signals a whole process tree.
"""
from __future__ import annotations

import functools
import signal
import threading
from pathlib import Path
from typing import Callable, List, Optional, Sequence

import torch
from torchrl.collectors import Collector

from torchrl_ctfde.ray_runtime import ensure_ray, require_ray

__all__ = ["CollectorWorkerLost", "build_ray_collector"]


class CollectorWorkerLost(RuntimeError):
    """A remote collector of ``collector=ray`` died; the run stopped (with its checkpoint, in training).

    Attributes:
        worker: index of the dead worker (``None`` if Ray did not say which).
        num_workers: how many workers the collector had.
        reason: Ray's account of the death.
        frames: frames collected when the run stopped (``None`` until the training loop knows).
        run_dir: the run directory to resume (``None`` until the training loop knows).

    Examples:
        >>> from torchrl_ctfde.training.ray_collection import CollectorWorkerLost
        >>> print(CollectorWorkerLost(1, 2, "the actor was killed", frames=160, run_dir="outputs/run"))
        collector=ray: remote collector 1 of 2 died (the actor was killed); the run stopped at frame 160 with its checkpoint written; resume with resume=outputs/run
    """

    def __init__(self, worker: Optional[int], num_workers: int, reason: str, frames: Optional[int] = None,
                 run_dir: Optional[str | Path] = None):
        self.worker, self.num_workers, self.reason = worker, int(num_workers), str(reason)
        self.frames = None if frames is None else int(frames)
        self.run_dir = None if run_dir is None else Path(run_dir)
        super().__init__(self.message())

    def __reduce__(self):
        return type(self), (self.worker, self.num_workers, self.reason, self.frames, self.run_dir)

    def message(self) -> str:
        """What died, and (once the training loop has added them) where the run stopped and how to resume."""
        who = "a remote collector" if self.worker is None else f"remote collector {self.worker}"
        text = f"collector=ray: {who} of {self.num_workers} died ({self.reason})"
        if self.frames is not None and self.run_dir is not None:
            text += (f"; the run stopped at frame {self.frames} with its checkpoint written; "
                     f"resume with resume={self.run_dir}")
        return text

    def __str__(self) -> str:
        return self.message()


class _RemoteCollector(Collector):
    """The remote collector class: a :class:`~torchrl.collectors.Collector` with a one-line ``repr``.

    Ray labels an actor's log lines with its ``repr``; the stock one prints the env and the policy
    over dozens of lines.
    """

    def __repr__(self) -> str:
        return f"torchrl_ctfde collector {self.worker_idx}"

    def update_policy_weights_(self, *args, policy_weights=None, **kwargs) -> None:
        # TorchRL's RayWeightUpdater still sends the weights as the deprecated ``policy_weights=``
        if policy_weights is not None and not args and "weights" not in kwargs and "policy_or_weights" not in kwargs:
            kwargs["weights"] = policy_weights
        return super().update_policy_weights_(*args, **kwargs)


def _worker_env(factory: Callable, threads: int):
    """Builds a worker's env inside its Ray actor: one torch thread count, SIGINT left to the trainer."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(threads)
    return factory()


def _ray_collector_class():
    """:class:`RayCollector` with TorchRL's object-store weight updater and worker deaths as :class:`CollectorWorkerLost`."""
    from torchrl.collectors.distributed import RayCollector
    from torchrl.collectors.weight_update import RayWeightUpdater

    class _TrainingRayCollector(RayCollector):
        def __init__(self, *args, owns_ray: bool = False, **kwargs):
            self._owns_ray = owns_ray
            # a constructor: the collector calls it once its remote collectors exist
            super().__init__(*args, weight_updater=self._object_store_weight_updater, **kwargs)

        def _object_store_weight_updater(self):
            return RayWeightUpdater(policy_weights=self.policy_weights, remote_collectors=self.remote_collectors,
                                    max_interval=0)

        def iterator(self):
            ray = require_ray()
            handles = list(self.remote_collectors)
            try:
                yield from super().iterator()
            except ray.exceptions.RayActorError as err:
                dead = getattr(err, "actor_id", None)
                worker = next((i for i, h in enumerate(handles) if dead is not None and h._actor_id.hex() == dead), None)
                reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
                raise CollectorWorkerLost(worker, len(handles), f"{type(err).__name__}: {reason}") from err

        def shutdown(self, timeout: float | None = None, shutdown_ray: bool = False) -> None:
            ray = require_ray()
            try:
                super().shutdown(timeout=timeout, shutdown_ray=shutdown_ray)
            finally:
                if self._owns_ray and ray.is_initialized():
                    ray.shutdown()
                self._owns_ray = False

        def __repr__(self) -> str:
            return f"RayCollector(num_collectors={self.num_collectors}, frames_per_batch={self.frames_per_batch})"

    return _TrainingRayCollector


def build_ray_collector(cfg, env_factories: Sequence[Callable], policy, total_frames: int):
    """The ``collector=ray`` collector of a :class:`~torchrl_ctfde.config.TrainConfig`.

    Called by :func:`~torchrl_ctfde.training.build_collector` with the per-worker env factories
    it makes for ``collector=multi`` too.

    Args:
        cfg: the run's config (``cfg.collector``: ``num_workers``, ``frames_per_batch``,
            ``init_random_frames``, ``ray_address``, ``ray_num_cpus``; ``cfg.threads``).
        env_factories: one callable per worker, returning that worker's env.
        policy: the exploring policy (its weights go to the workers on ``update_policy_weights_()``).
        total_frames: frames to collect.

    Returns:
        a :class:`~torchrl.collectors.distributed.RayCollector`; its ``shutdown()`` also shuts down a
        local Ray it started.

    Raises:
        ValueError: ``collector.num_workers`` larger than the Ray cluster's CPUs (the workers could
        never all start). ConnectionError: ``collector.ray_address`` does not answer.
        ImportError: Ray is not installed (the message names the ``distributed`` extra).

    Examples:
        Starting Ray and its workers takes seconds, so this is not run as a doctest::

            from torchrl_ctfde.config import CollectorConfig, TrainConfig
            from torchrl_ctfde.training import build_collector, build_components, build_env, variant_defaults

            cfg = TrainConfig(algo=variant_defaults("ctfde"), collector=CollectorConfig(
                kind="ray", num_workers=2, frames_per_batch=320, total_frames=640, ray_num_cpus=2))
            env = build_env(cfg.env, cfg.algo, seed=0)
            parts = build_components(cfg, env)
            collector = build_collector(cfg, env, parts.policy, total_frames=640, seed=0)
            for batch in collector:          # [num_workers, envs per worker, steps]
                collector.update_policy_weights_()
            collector.shutdown()
    """
    col = cfg.collector
    owns_ray = ensure_ray(col.ray_address, col.ray_num_cpus, address_key="collector.ray_address",
                          cpus_key="collector.ray_num_cpus")
    ray = require_ray()
    try:
        cpus = float(ray.cluster_resources().get("CPU", 0.0))
        if col.num_workers > cpus:
            where = f"the cluster at collector.ray_address={col.ray_address!r}" if col.ray_address else (
                f"the local Ray (collector.ray_num_cpus={col.ray_num_cpus})")
            raise ValueError(
                f"collector.num_workers must be at most the {cpus:g} CPUs of {where}: each remote collector "
                f"takes one, got {col.num_workers}."
            )
        threads = int(getattr(cfg, "threads", 1))
        factories: List[Callable] = [functools.partial(_worker_env, f, threads) for f in env_factories]
        return _ray_collector_class()(
            factories,
            policy,
            frames_per_batch=col.frames_per_batch,
            total_frames=total_frames,
            init_random_frames=col.init_random_frames,
            sync=True,
            collector_class=_RemoteCollector,
            collector_kwargs={"auto_register_policy_transforms": False},
            remote_configs={"num_cpus": 1},
            owns_ray=owns_ray,
        )
    except BaseException:
        if owns_ray and ray.is_initialized():
            ray.shutdown()
        raise
