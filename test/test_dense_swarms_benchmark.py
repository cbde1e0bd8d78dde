"""``benchmarks/dense_swarms.py`` end to end on a tiny seeded cell: its rows, its files and its option checks."""
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import dense_swarms  # noqa: E402


def test_safe_and_refined_rows_are_written_with_a_command_that_runs_again(tmp_path, one_thread):
    methods = ["IFDS (safe lookahead)", "IFDS (refined safe lookahead)"]
    argv = ["--sizes", "3", "--speeds", "5", "--instances", "2", "--max-steps", "12", "--refine-grid", "3",
            "--methods", *methods, "--out", str(tmp_path)]
    assert dense_swarms.main(argv) == 0
    result = json.loads((tmp_path / "dense_swarms.json").read_text())
    assert [c["method"] for c in result["cells"]] == methods and result["refine_grid"] == 3
    for cell in result["cells"]:
        assert len(cell["per_instance"]["return"]) == 2 and 0 <= cell["safety_rate"] <= 1
    # the recorded command quotes the method names, so it can be pasted back
    assert "--methods 'IFDS (safe lookahead)' 'IFDS (refined safe lookahead)'" in result["command"]
    assert "| 3 | 5 | IFDS (refined safe lookahead) |" in (tmp_path / "dense_swarms.md").read_text()


@pytest.mark.parametrize("argv, named", [(["--refine-grid", "1"], "--refine-grid must be >= 2"),
                                         (["--instances", "0"], "--instances must be >= 1")])
def test_bad_options_are_refused_before_any_cell(tmp_path, capsys, argv, named):
    with pytest.raises(SystemExit):
        dense_swarms.main([*argv, "--out", str(tmp_path)])
    assert named in capsys.readouterr().err
    assert not (tmp_path / "dense_swarms.json").exists()
