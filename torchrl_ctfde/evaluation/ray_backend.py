"""The Ray backend of the tables' runner: each (method, instance) is a Ray task.

:func:`evaluate_tasks_ray` (what :func:`~torchrl_ctfde.evaluation.backends.evaluate_tasks` runs
with ``backend="ray"``) puts each distinct method in Ray's object store once, submits one task per
(method, instance), each on one CPU with :func:`~torchrl_ctfde.evaluation.evaluate_instance`
inside, and hands every row to ``on_row`` in this process as soon as its task finishes (a table's
:class:`~torchrl_ctfde.evaluation.backends.RowLog` writes it then). The returned rows are in task
order, so the table is the serial backend's, wall-clock ``time`` apart (and the methods whose
plans depend on the wall clock, see :mod:`torchrl_ctfde.evaluation.backends`).

A task whose worker process dies (a lost node, an out-of-memory kill) is run again by Ray
(``max_retries``, 3 by default): the instance is its seed, so the retry gives the same row. A
task that fails for any other reason gives a row with ``error`` set, as a failing method does
serially, and the table goes on.

Ray: ``ray_address`` joins a running cluster (:func:`torchrl_ctfde.ray_runtime.connect_ray`);
unset, a local loopback-only Ray with ``ray_num_cpus`` CPUs is started for the call and shut down
at its end (:func:`torchrl_ctfde.ray_runtime.init_local_ray`). A Ray initialised before the call
is used as it is and left running. Every node needs this package installed.
"""
from __future__ import annotations

import math
import signal
import threading
from typing import Any, Callable, Dict, List, Optional, Sequence

import torch

from torchrl_ctfde.evaluation.instances import ROW_FIELDS, evaluate_instance
from torchrl_ctfde.evaluation.metrics import METRIC_NAMES
from torchrl_ctfde.ray_runtime import ensure_ray, require_ray

__all__ = ["evaluate_tasks_ray"]


def _run_task(method, spec, name, planner_kwargs, threads: int) -> Dict[str, Any]:
    """One row, in a Ray worker: the task's torch thread count, SIGINT left to the driver."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(threads)
    return evaluate_instance(method, spec, name=name, planner_kwargs=planner_kwargs)


def _failed_row(task, err: BaseException) -> Dict[str, Any]:
    row: Dict[str, Any] = {k: "" for k in ROW_FIELDS}
    name, n_uavs, V, seed = task.key()
    row.update(method=name, n_uavs=n_uavs, V=V, seed=seed, time=0.0, n_plans=0, failed_plans=0,
               **{k: math.nan for k in METRIC_NAMES})
    row["error"] = f"ray task: {type(err).__name__}: {str(err).strip().splitlines()[0] if str(err).strip() else ''}"
    return row


def evaluate_tasks_ray(
    tasks: Sequence,
    on_row: Optional[Callable[[int, Dict[str, Any]], None]] = None,
    planner_kwargs: Optional[dict] = None,
    progress: bool = False,
    threads: Optional[int] = None,
    ray_address: Optional[str] = None,
    ray_num_cpus: Optional[int] = None,
    address_key: str = "ray_address",
    cpus_key: str = "ray_num_cpus",
) -> List[Dict[str, Any]]:
    """Evaluates each :class:`~torchrl_ctfde.evaluation.backends.EvaluationTask` as a Ray task.

    Args:
        tasks: the (method, instance) pairs.
        on_row: ``on_row(index, row)``, called in this process as each task finishes.
        planner_kwargs: extra :class:`~torchrl_ctfde.planners.PlannerController` arguments.
        progress: a tqdm bar over finished tasks.
        threads: torch threads per task (default: this process's ``torch.get_num_threads()``).
        ray_address: a running cluster, or ``None`` for a local loopback-only Ray for this call.
        ray_num_cpus: CPUs of that local Ray (``None``: all of the machine's).
        address_key, cpus_key: the names of those two settings in error messages.

    Returns:
        the rows, in the order of ``tasks``.

    Raises:
        ConnectionError: ``ray_address`` does not answer (the message names ``address_key``).
        ImportError: Ray is not installed (the message names the ``distributed`` extra).

    Examples:
        Starting Ray takes seconds, so this is not run as a doctest::

            from torchrl_ctfde.evaluation import make_instances
            from torchrl_ctfde.evaluation.backends import EvaluationTask, evaluate_tasks
            from torchrl_ctfde.planners import FixedIFDSPolicy

            tasks = [EvaluationTask(FixedIFDSPolicy(), s, "IFDS (fixed)") for s in make_instances(4, 6, 15)]
            rows = evaluate_tasks(tasks, backend="ray", ray_num_cpus=2)   # == backend="serial", time apart
    """
    threads = int(torch.get_num_threads() if threads is None else threads)
    owns_ray = ensure_ray(ray_address, ray_num_cpus, address_key=address_key, cpus_key=cpus_key)
    ray = require_ray()
    bar = None
    try:
        remote = ray.remote(num_cpus=1)(_run_task)
        stored: Dict[int, Any] = {}  # id(method) -> its object ref: each method crosses to the object store once
        pending: Dict[Any, int] = {}
        for i, task in enumerate(tasks):
            ref = stored.get(id(task.method))
            if ref is None:
                ref = stored[id(task.method)] = ray.put(task.method)
            pending[remote.remote(ref, task.spec, task.name or None, planner_kwargs, threads)] = i
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=len(tasks), desc="instances (ray)", leave=False)
        rows: List[Optional[Dict[str, Any]]] = [None] * len(tasks)
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                i = pending.pop(ref)
                try:
                    row = ray.get(ref)
                except ray.exceptions.RayError as err:  # not a method's exception: evaluate_instance keeps those
                    row = _failed_row(tasks[i], err)
                rows[i] = row
                if on_row is not None:
                    on_row(i, row)
                if bar is not None:
                    bar.update(1)
        return rows  # type: ignore[return-value]
    finally:
        if bar is not None:
            bar.close()
        if owns_ray and ray.is_initialized():
            ray.shutdown()
