"""Aggregate per-instance rows into the paper's tables (CSV and Markdown), next to the published numbers."""
from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Dict, Iterable, List, Mapping, Sequence

__all__ = [
    "PAPER_TABLE1",
    "PAPER_TABLE2",
    "SUMMARY_FIELDS",
    "CO_NOTE",
    "markdown_table",
    "not_trained_row",
    "read_csv",
    "summarize",
    "write_csv",
]

#: Table I of the paper (U6): ``(V, method) -> (Ti. s, Re., Co.)``.
PAPER_TABLE1: Dict[tuple, tuple] = {
    (15, "RRT*"): (1.97, -803, 0), (15, "ACO"): (3.88, -795, 0), (15, "Dec-DDPG"): (0.94, -2689, 10),
    (15, "CTPDE"): (1.03, -825, 0), (15, "CTFDE"): (1.05, -924, 0),
    (10, "RRT*"): (2.52, -1027, 1), (10, "ACO"): (5.61, -811, 0), (10, "Dec-DDPG"): (1.04, -2732, 11),
    (10, "CTPDE"): (1.25, -846, 0), (10, "CTFDE"): (1.30, -985, 0),
    (5, "RRT*"): (3.99, -1262, 2), (5, "ACO"): (9.86, -857, 0), (5, "Dec-DDPG"): (1.27, -2793, 13),
    (5, "CTPDE"): (1.59, -876, 0), (5, "CTFDE"): (1.68, -1001, 0),
}

#: Table II of the paper: ``(V, method, n_uavs) -> (Ti. s, Re., Co.)``.
PAPER_TABLE2: Dict[tuple, tuple] = {(v, m, u): cell for v, rows in {
    15: {"RRT*": [(2.46, -861, 0), (4.02, -951, 0), (7.13, -1178, 1)],
         "ACO": [(5.57, -817, 0), (9.39, -870, 0), (18.16, -1004, 0)],
         "Dec-DDPG": [(0.95, -2759, 10), (0.98, -2872, 11), (0.99, -3080, 13)],
         "CTFDE": [(1.06, -974, 0), (1.06, -1043, 0), (1.08, -1130, 0)]},
    10: {"RRT*": [(4.05, -1123, 1), (6.82, -1295, 2), (11.01, -1502, 3)],
         "ACO": [(8.37, -854, 0), (14.76, -903, 0), (27.84, -1066, 0)],
         "Dec-DDPG": [(1.07, -2808, 11), (1.07, -2961, 12), (1.10, -3174, 15)],
         "CTFDE": [(1.32, -1025, 0), (1.34, -1108, 0), (1.35, -1189, 0)]},
    5: {"RRT*": [(5.77, -1364, 3), (8.95, -1582, 4), (14.58, -1867, 6)],
        "ACO": [(13.72, -912, 0), (23.09, -977, 0), (39.16, -1131, 0)],
        "Dec-DDPG": [(1.26, -2869, 11), (1.27, -3044, 13), (1.29, -3263, 16)],
        "CTFDE": [(1.66, -1081, 0), (1.69, -1155, 0), (1.70, -1256, 0)]},
}.items() for m, cells in rows.items() for u, cell in zip((8, 10, 12), cells)}  # cells: U8, U10, U12

#: Columns of :func:`summarize`'s rows.
SUMMARY_FIELDS = (
    "method", "n_uavs", "V", "instances", "errors", "time", "return_total", "return", "collisions",
    "success_rate", "path_length", "steps", "reached_fraction", "failed_plans", "status",
)

_MEAN_FIELDS = ("time", "return_total", "return", "collisions", "path_length", "steps", "reached_fraction")


def _num(x) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def _mean(values: List[float]) -> float:
    return sum(values) / len(values) if values else math.nan


def summarize(rows: Iterable[Mapping], keys: Sequence[str] = ("method", "n_uavs", "V")) -> List[Dict]:
    """Means over instances per ``(method, n_uavs, V)``; rows with an ``error`` count as errors.

    Metrics are averaged over the instances that ran; ``success_rate`` is the share of successful
    instances; ``failed_plans`` the mean number of failed UAV plans per instance.

    Examples:
        >>> rows = [dict(method="A", n_uavs=6, V=5, time=1.0, return_total=-10.0, collisions=0, success=1.0, error=""),
        ...         dict(method="A", n_uavs=6, V=5, time=3.0, return_total=-20.0, collisions=2, success=0.0, error="")]
        >>> s = summarize(rows)[0]
        >>> s["time"], s["return_total"], s["collisions"], s["success_rate"], s["instances"]
        (2.0, -15.0, 1.0, 0.5, 2)
    """
    groups: Dict[tuple, List[Mapping]] = {}
    for r in rows:
        groups.setdefault(tuple(r[k] if k not in ("n_uavs", "V") else int(_num(r[k])) for k in keys), []).append(r)
    out = []
    for key, rs in groups.items():
        ok = [r for r in rs if not r.get("error")]
        row: Dict = dict(zip(keys, key))
        row["instances"], row["errors"] = len(rs), len(rs) - len(ok)
        for f in _MEAN_FIELDS:
            row[f] = _mean([_num(r.get(f)) for r in ok if not math.isnan(_num(r.get(f)))])
        row["success_rate"] = _mean([_num(r.get("success")) for r in ok])
        row["failed_plans"] = _mean([_num(r.get("failed_plans", 0)) for r in ok])
        row["status"] = "ok" if ok else "all instances failed"
        out.append(row)
    return out


def not_trained_row(method: str, n_uavs: int, V: int) -> Dict:
    """A summary row for a learned method without a checkpoint yet."""
    return dict.fromkeys(SUMMARY_FIELDS, math.nan) | dict(
        method=method, n_uavs=n_uavs, V=V, instances=0, errors=0, status="not trained yet")


def write_csv(rows: Sequence[Mapping], path: str | Path, fields: Sequence[str] | None = None) -> Path:
    """Writes rows (dicts) to ``path`` with a header (``fields`` or the first row's keys)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fields = list(fields or (rows[0].keys() if rows else []))
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    return path


def read_csv(path: str | Path) -> List[Dict]:
    """Reads a CSV written by :func:`write_csv` (values stay strings)."""
    with Path(path).open(newline="") as f:
        return list(csv.DictReader(f))


def _fmt(x, digits: int) -> str:
    v = _num(x)
    return "-" if math.isnan(v) else f"{v:.{digits}f}"


#: What the tables' Co. column counts (printed under every table).
CO_NOTE = (
    "Co.: contacts per instance, each UAV-UAV pair contact counted once and each UAV-hazard contact "
    "once (the sum over UAVs of the env's (\"agents\", \"info\", \"collisions\"))."
)


def markdown_table(
    summary: Sequence[Mapping], paper: Mapping[tuple, tuple] | None = None, paper_key=("V", "method")
) -> str:
    """A Markdown table of :func:`summarize` rows, with the paper's Ti./Re./Co. when ``paper`` has the cell.

    Examples:
        >>> print(markdown_table([dict(method="ACO", n_uavs=6, V=5, instances=2, errors=0, time=1.234,
        ...     return_total=-300.0, collisions=0.5, success_rate=1.0, path_length=8.2, steps=90.0,
        ...     failed_plans=0.0, status="ok")], PAPER_TABLE1).splitlines()[2])
        | U6 | V5 | ACO | 2 | 1.23 | -300.0 | 0.50 | 1.00 | 8.20 | 90.0 | 0.0 | 9.86 / -857 / 0 | ok |
    """
    head = (
        "| U | V | Method | N | Ti. (s) | Re. | Co. | Success | Path (m) | Steps | Failed plans | "
        "Paper Ti. / Re. / Co. | Status |"
    )
    lines = [head, "|" + "---|" * 13]
    for r in summary:
        key = tuple(int(_num(r[k])) if k in ("V", "n_uavs") else r[k] for k in paper_key)
        ref = (paper or {}).get(key)
        ref_s = f"{ref[0]:.2f} / {ref[1]} / {ref[2]}" if ref else "-"
        lines.append(
            f"| U{int(_num(r['n_uavs']))} | V{int(_num(r['V']))} | {r['method']} | {r.get('instances', 0)} | "
            f"{_fmt(r.get('time'), 2)} | {_fmt(r.get('return_total'), 1)} | {_fmt(r.get('collisions'), 2)} | "
            f"{_fmt(r.get('success_rate'), 2)} | {_fmt(r.get('path_length'), 2)} | {_fmt(r.get('steps'), 1)} | "
            f"{_fmt(r.get('failed_plans'), 1)} | {ref_s} | {r.get('status', '')} |"
        )
    return "\n".join(lines) + "\n\n" + CO_NOTE
