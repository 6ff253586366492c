"""The CT label table, ``pipeline.data.TISSUE_LABELS``, is written out in the docs and docstrings:
every such list, and every single label named with its value, agrees with it (value -> name).

A list is value/name pairs, each name in backticks and perhaps followed by a parenthesis, separated
by commas: ``0 `background`, 1 `soft_tissue`, 2 `cranium` (...), ...``. A single label is
``labelled 7 (`air_cavity`)``, ```neck_bones` (10)`` or ```neck_bones` = 10``.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from pipeline.data import TISSUE_LABELS

ROOT = Path(__file__).resolve().parents[1]

#: the files that list the whole table
LISTS = ("docs/design.md", "docs/routes/ct.md", "sample_volumes/README.md", "stages/ct/segment.py")
#: the files searched for lists and single labels: the Markdown docs, and the docstrings that name labels
SEARCHED = sorted(
    {*LISTS, "sample_volumes/phantom.py"}
    | {str(p.relative_to(ROOT)) for pattern in ("docs/*.md", "docs/routes/*.md") for p in ROOT.glob(pattern)}
)

NAME = r"`{1,2}([a-z_]+)`{1,2}"  # `name` in Markdown, ``name`` in a docstring
PAIR = re.compile(rf"(\d+) {NAME}")
PAREN = r"(?:\s+\([^)]*\))?"
LIST = re.compile(rf"\d+ `{{1,2}}[a-z_]+`{{1,2}}{PAREN}(?:,\s+\d+ `{{1,2}}[a-z_]+`{{1,2}}{PAREN})+")
SINGLE = (
    re.compile(rf"labelled (\d+) \({NAME}\)"),  # value first
    re.compile(rf"{NAME} (?:\((\d+)\)|= (\d+))"),  # name first
)


def _lists(text: str) -> list[list[tuple[int, str]]]:
    """The value/name pairs of each list in ``text`` (parentheses dropped, so their words are not pairs)."""
    return [[(int(v), n) for v, n in PAIR.findall(re.sub(r"\([^)]*\)", "", m.group(0)))] for m in LIST.finditer(text)]


def _singles(text: str) -> list[tuple[int, str]]:
    """The labels named singly in ``text`` with their value, for names in the table."""
    out = [(int(v), n) for v, n in SINGLE[0].findall(text)]
    out += [(int(a or b), n) for n, a, b in SINGLE[1].findall(text)]
    return [(v, n) for v, n in out if n in TISSUE_LABELS.values()]


def test_list_parser() -> None:
    text = "Labels: 0 `background`, 1 `soft_tissue` (skin, fat,\nmuscle), 10 `neck_bones`. Else 3 `x`."
    assert _lists(text) == [[(0, "background"), (1, "soft_tissue"), (10, "neck_bones")]]
    assert _singles("labelled 7 (``air_cavity``); `neck_bones` (10), `metal` = 8, `skin_min_hu` (-500)") == [
        (7, "air_cavity"),
        (10, "neck_bones"),
        (8, "metal"),
    ]


@pytest.mark.parametrize("path", LISTS)
def test_file_lists_the_table(path: str) -> None:
    found = _lists((ROOT / path).read_text(encoding="utf-8"))
    assert found, f"{path}: no list of the labels (0 `background`, 1 `soft_tissue`, ...) found"


@pytest.mark.parametrize("path", SEARCHED)
def test_lists_agree_with_table(path: str) -> None:
    for pairs in _lists((ROOT / path).read_text(encoding="utf-8")):
        listed = dict(pairs)
        assert len(listed) == len(pairs), f"{path}: a value listed twice in {pairs}"
        wrong = {v: (n, TISSUE_LABELS.get(v)) for v, n in listed.items() if TISSUE_LABELS.get(v) != n}
        assert not wrong, f"{path}: listed name vs TISSUE_LABELS' name, by value: {wrong}"
        missing = {v: n for v, n in TISSUE_LABELS.items() if v not in listed}
        assert not missing, f"{path}: the list leaves out {missing} of TISSUE_LABELS"


@pytest.mark.parametrize("path", SEARCHED)
def test_single_labels_agree_with_table(path: str) -> None:
    value_of = {n: v for v, n in TISSUE_LABELS.items()}
    wrong = [(n, v, value_of[n]) for v, n in _singles((ROOT / path).read_text(encoding="utf-8")) if value_of[n] != v]
    assert not wrong, f"{path}: (name, value written, TISSUE_LABELS' value): {wrong}"
