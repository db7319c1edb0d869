"""The user-facing docs hold no path of one machine and no work diary (history is in git)."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = sorted([ROOT / "README.md", ROOT / "demos" / "README.md", *(ROOT / "docs").rglob("*.md")])
ABSOLUTE = re.compile(r"(?<![\w.])(/work/|/tmp/|/root/|/home/|/Users/|[A-Z]:\\\\)|sqlite:////")
DIARY = re.compile(r"\bsessions?\b|\bissue \d+", re.IGNORECASE)


@pytest.mark.parametrize("path", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_docs_hold_no_absolute_machine_path_and_no_diary(path):
    bad = [
        f"{path.relative_to(ROOT)}:{n}: {line.strip()[:120]}"
        for n, line in enumerate(path.read_text().splitlines(), 1)
        if ABSOLUTE.search(line) or DIARY.search(line)
    ]
    assert not bad, "\n".join(bad)


def test_the_check_finds_what_it_looks_for():
    assert ABSOLUTE.search("--log.tracking-uri sqlite:////work/runs/mlflow.db")
    assert ABSOLUTE.search("saved in /tmp/run") and not ABSOLUTE.search("--log.out-dir runs")
    assert DIARY.search("was cut off in the third session") and DIARY.search("(issue 14)")
