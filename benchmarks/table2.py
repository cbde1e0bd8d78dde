"""Table II of the paper: generalisation to U8 / U10 / U12 (and U24 / U48) at V5 / V10 / V15.

The learned rows use the policies trained on six UAVs (same checkpoints as Table I; the shared
actor has no notion of the number of UAVs). Baselines as in Table I. Writes
``<name>_instances.csv``, ``<name>.csv`` and ``<name>.md`` under ``--out`` (``--name``, default ``table2``).

    python benchmarks/table2.py                      # 1 instance per cell: about 17 min, the sum of the measured cells (U48: 10 min)
    python benchmarks/table2.py --instances 1 --sizes 8 10 12
    python benchmarks/table2.py --instances 1 --sizes 24 48 --name table2_large
    python benchmarks/table2.py --backend ray        # every (method, instance) a Ray task, rows streamed as they finish
    python benchmarks/table2.py --resume             # after an interruption: only the rows <name>_instances.csv lacks

The instance rows stream into ``<name>_instances.csv`` as they finish; ``--backend``,
``--ray-address``, ``--ray-num-cpus`` and ``--resume`` are those of ``table1.py``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from provenance import source_commit  # noqa: E402
from table1 import LEARNED, add_common_args, check_args, run_cells  # noqa: E402

from torchrl_ctfde.evaluation import PAPER_TABLE2, SUMMARY_FIELDS, markdown_table, write_csv  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    # Table I's learned rows but CTPDE, which the paper's Table II leaves out
    add_common_args(p, instances=1, learned=[m for m in LEARNED if m != "CTPDE"])
    p.add_argument("--sizes", type=int, nargs="+", default=[8, 10, 12, 24, 48], help="numbers of UAVs")
    p.add_argument("--name", default="table2",
                   help="file stem under --out (e.g. table2_large for a separate run of the big swarms)")
    args = p.parse_args(argv)
    check_args(args)
    if any(n < 1 for n in args.sizes):
        raise SystemExit(f"--sizes must be >= 1, got {args.sizes}")
    rows, summary = run_cells(args, sizes=args.sizes, rows_path=args.out / f"{args.name}_instances.csv")
    write_csv(summary, args.out / f"{args.name}.csv", SUMMARY_FIELDS)
    cmd = "python benchmarks/table2.py " + " ".join(argv if argv is not None else sys.argv[1:])
    md = (
        f"# Table II (generalisation)\n\nCommand: `{cmd.strip()}` at commit `{source_commit()}`\n\n"
        + markdown_table(summary, PAPER_TABLE2, paper_key=("V", "method", "n_uavs"))
        + "\n"
    )
    (args.out / f"{args.name}.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
