"""Tables for docs/validation.md: written by the scripts that measure them, headed by where from."""

from __future__ import annotations

import re

from stages.report.markdown import markdown_table, measured_on
from stages.report.regress import Check, markdown_checks


def test_a_table_is_headed_by_its_command_machine_day_and_commit() -> None:
    head = measured_on("python tests/bench/bench_ct.py")
    assert re.fullmatch(
        r"Measured by `python tests/bench/bench_ct\.py` on \d+ cores \(.+\), \d{4}-\d\d-\d\d, commit \w+\.", head
    ), head
    text = markdown_table(("a", "b"), [(1.23456, None), (True, "x|y")], command="cmd", digits=2)
    lines = text.splitlines()
    assert lines[0].startswith("Measured by `cmd`") and lines[1] == ""
    assert lines[2:] == ["| a | b |", "|---|---|", "| 1.23 | – |", "| yes | x\\|y |"]


def test_regress_checks_print_as_markdown() -> None:
    checks = [
        Check("normal", "skin.mean_mm", 0.21, "<=", 0.3, True),
        Check("metal", "dice.mandible", 0.8, ">=", 0.9, False),
    ]
    text = markdown_checks(checks, "headmodel regress OUT --route ct")
    assert "| normal | skin.mean_mm | 0.210 | <= 0.3 | ok |  |" in text
    assert "| metal | dice.mandible | 0.800 | >= 0.9 | FAIL |" in text and "1 of 2 checks passed." in text
