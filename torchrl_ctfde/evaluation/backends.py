"""Run many (method, instance) evaluations, serially or as Ray tasks, streaming rows to a resumable CSV.

The tables' runner: :func:`evaluate_tasks` flies a list of :class:`EvaluationTask` with
:func:`~torchrl_ctfde.evaluation.evaluate_instance` and calls ``on_row`` as each row is ready
(:func:`evaluate`: one method on many instances);
:class:`RowLog` appends every row to a CSV the moment it arrives (one flushed line per row) and,
on ``resume=True``, reads the rows an interrupted run left and says which tasks are done, so a
rerun flies only the rest.

Backends (``backend=``):

* ``"serial"``: one task after another in this process, in order;
* ``"ray"``: each task is a Ray task (:mod:`torchrl_ctfde.evaluation.ray_backend`) on a local
  loopback-only Ray or on the cluster at ``ray_address``; rows arrive as tasks finish.

Both give the same rows for the same tasks (the instance is its seed; each task flies a fresh
copy of the method, as :func:`~torchrl_ctfde.evaluation.evaluate_instance` resets it per
instance), except the wall-clock ``time`` column and methods whose result depends on the wall
clock or on process-global random state: RRT* (an anytime planner with a time budget; OMPL's
global generator) and ACO when a plan runs into its ``time_budget`` (2 s per plan by default:
under load, then, two runs of the same backend can differ too).
"""
from __future__ import annotations

import csv
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Mapping, Optional, Sequence, Set, Tuple

from torchrl_ctfde.evaluation.instances import InstanceSpec, evaluate_instance, method_name
from torchrl_ctfde.evaluation.ray_backend import evaluate_tasks_ray

__all__ = ["BACKENDS", "EvaluationTask", "RowLog", "evaluate", "evaluate_tasks", "row_key"]

#: The runners of :func:`evaluate_tasks`.
BACKENDS = ("serial", "ray")

#: The columns that identify a row: a method on an instance.
KEY_FIELDS = ("method", "n_uavs", "V", "seed")


@dataclass
class EvaluationTask:
    """One method on one instance: a row of a table.

    Args:
        method: a :class:`~torchrl_ctfde.planners.Planner`, a
            :class:`~torchrl_ctfde.evaluation.PolicyMethod` or a TensorDict policy.
        spec: the instance.
        name: the method's name in the row (default: the method's ``name``).
    """

    method: Any
    spec: InstanceSpec
    name: Optional[str] = None

    def key(self) -> Tuple[str, int, int, int]:
        """``(method name, n_uavs, V, seed)``, the :func:`row_key` of its row."""
        name = self.name or method_name(self.method)
        return (str(name), int(self.spec.n_uavs), int(self.spec.change_interval), int(self.spec.seed))


def row_key(row: Mapping) -> Tuple[str, int, int, int]:
    """``(method, n_uavs, V, seed)`` of a row (a CSV row's strings are converted).

    Examples:
        >>> from torchrl_ctfde.evaluation.backends import row_key
        >>> row_key({"method": "ACO", "n_uavs": "6", "V": "15", "seed": "1000", "time": "1.2"})
        ('ACO', 6, 15, 1000)
    """
    return (str(row["method"]), int(float(row["n_uavs"])), int(float(row["V"])), int(float(row["seed"])))


class RowLog:
    """A CSV of rows written as they arrive, which an interrupted run resumes.

    Each :meth:`append` writes one line and flushes it, so whatever stops the run (Ctrl-C, a
    kill, a lost node) leaves every finished row on disk. With ``resume=True`` an existing file
    is read first: its complete rows are kept (a last line cut short by a kill is dropped and the
    file rewritten without it) and :attr:`done` holds their :func:`row_key`; with
    ``resume=False`` the file starts empty.

    Args:
        path: the CSV.
        fields: its columns (extra keys of a row are ignored).
        resume: keep and report the rows already there.

    Examples:
        >>> import os, tempfile
        >>> from torchrl_ctfde.evaluation.backends import RowLog
        >>> path = os.path.join(tempfile.mkdtemp(), "rows.csv")
        >>> log = RowLog(path, ["method", "n_uavs", "V", "seed", "return"])
        >>> log.append({"method": "A", "n_uavs": 2, "V": 5, "seed": 0, "return": -1.5})
        >>> sorted(RowLog(path, ["method", "n_uavs", "V", "seed", "return"], resume=True).done)
        [('A', 2, 5, 0)]
    """

    def __init__(self, path: str | Path, fields: Sequence[str], resume: bool = False):
        self.path = Path(path)
        self.fields = list(fields)
        missing = [k for k in KEY_FIELDS if k not in self.fields]
        if missing:
            raise ValueError(f"RowLog fields must include {KEY_FIELDS}, missing {missing}.")
        self.rows: List[Dict[str, str]] = []
        if resume and self.path.is_file():
            with self.path.open(newline="") as f:
                reader = csv.DictReader(f)
                header_ok = reader.fieldnames == self.fields
                if not header_ok:
                    raise ValueError(
                        f"resume: {self.path} has the columns {reader.fieldnames}, expected {self.fields}; "
                        "move it away or start afresh (without resume)."
                    )
                self.rows = [r for r in reader if None not in r.values() and None not in r]
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._rewrite(self.rows)
        self.done: Set[Tuple[str, int, int, int]] = {row_key(r) for r in self.rows}

    def _rewrite(self, rows: Iterable[Mapping]) -> None:
        tmp = self.path.with_name(self.path.name + ".tmp")
        with tmp.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore")
            w.writeheader()
            for r in rows:
                w.writerow(r)
        os.replace(tmp, self.path)

    def append(self, row: Mapping) -> None:
        """Writes ``row`` as one line, flushed before returning."""
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore").writerow(row)
            f.flush()
        self.rows.append({k: row.get(k, "") for k in self.fields})
        self.done.add(row_key(row))

    def finish(self, order: Sequence[Tuple[str, int, int, int]]) -> None:
        """Rewrites the file (atomically) with its rows in the order of ``order`` (the keys), others after."""
        rank = {k: i for i, k in enumerate(order)}
        self._rewrite(sorted(self.rows, key=lambda r: rank.get(row_key(r), len(rank))))


def evaluate_tasks(
    tasks: Sequence[EvaluationTask],
    backend: str = "serial",
    on_row: Optional[Callable[[int, Dict[str, Any]], None]] = None,
    planner_kwargs: Optional[dict] = None,
    progress: bool = False,
    **ray_options,
) -> List[Dict[str, Any]]:
    """Evaluates every task; returns the rows in the order of ``tasks``.

    Args:
        tasks: the (method, instance) pairs.
        backend: ``"serial"`` or ``"ray"`` (:data:`BACKENDS`).
        on_row: called as ``on_row(index, row)`` in this process as each row is ready (in task
            order serially, in order of completion on Ray), e.g. :meth:`RowLog.append`.
        planner_kwargs: extra :class:`~torchrl_ctfde.planners.PlannerController` arguments.
        progress: a tqdm bar over the tasks.
        **ray_options: ``backend="ray"`` only, the settings of
            :func:`~torchrl_ctfde.evaluation.ray_backend.evaluate_tasks_ray`: ``ray_address`` (a
            running cluster, ``host:port``; unset: a local loopback-only Ray, started for the call
            and shut down after it), ``ray_num_cpus`` (CPUs of that local Ray) and ``threads``
            (torch threads of each task; serial tasks use this process's setting).

    Returns:
        one row per task (:data:`~torchrl_ctfde.evaluation.ROW_FIELDS`).

    Raises:
        ValueError: an unknown ``backend``, or Ray settings with the serial backend.

    Examples:
        >>> from torchrl_ctfde.evaluation import make_instances
        >>> from torchrl_ctfde.evaluation.backends import EvaluationTask, evaluate_tasks
        >>> from torchrl_ctfde.planners import FixedIFDSPolicy
        >>> specs = make_instances(2, n_uavs=2, change_interval=5, max_steps=20)
        >>> seen = []
        >>> rows = evaluate_tasks([EvaluationTask(FixedIFDSPolicy(), s, "fixed") for s in specs],
        ...                       on_row=lambda i, row: seen.append(i))
        >>> [r["seed"] for r in rows], seen
        ([0, 1], [0, 1])
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}.")
    if backend == "serial":
        ray_options.pop("threads", None)  # serial tasks run on this process's threads
        given = sorted(k for k, v in ray_options.items() if v is not None)
        if given:
            raise ValueError(f"{', '.join(given)} need backend='ray', got backend={backend!r}.")
        rows: List[Dict[str, Any]] = []
        it: Iterable = enumerate(tasks)
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=len(tasks), desc="instances", leave=False)
        for i, task in it:
            row = evaluate_instance(task.method, task.spec, name=task.name or None, planner_kwargs=planner_kwargs)
            rows.append(row)
            if on_row is not None:
                on_row(i, row)
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
        return rows
    return evaluate_tasks_ray(tasks, on_row=on_row, planner_kwargs=planner_kwargs, progress=progress, **ray_options)


def evaluate(
    method,
    specs: Sequence[InstanceSpec],
    name: str | None = None,
    progress: bool = True,
    planner_kwargs=None,
    backend: str = "serial",
    ray_address: Optional[str] = None,
    ray_num_cpus: Optional[int] = None,
) -> List[Dict[str, Any]]:
    """:func:`~torchrl_ctfde.evaluation.evaluate_instance` on every instance of ``specs`` (with a tqdm bar).

    ``backend="ray"`` flies each instance as a Ray task, on a local loopback-only Ray with
    ``ray_num_cpus`` CPUs or on the cluster at ``ray_address`` (:func:`evaluate_tasks`): the same
    rows, in the same order, wall-clock ``time`` apart.

    Examples:
        >>> from torchrl_ctfde.evaluation import make_instances
        >>> from torchrl_ctfde.planners import ORCAPlanner
        >>> rows = evaluate(ORCAPlanner(), make_instances(2, n_uavs=2, change_interval=5, max_steps=20), progress=False)
        >>> [r["seed"] for r in rows], rows[0]["n_plans"]
        ([0, 1], 20)
    """
    label = name or method_name(method)
    return evaluate_tasks([EvaluationTask(method, s, label) for s in specs], backend=backend,
                          planner_kwargs=planner_kwargs, progress=progress, ray_address=ray_address,
                          ray_num_cpus=ray_num_cpus)
