"""The project carries its own reference data: nothing outside the checkout is read.

A bare ``git clone`` has no ``shared/`` folder beside it. The paper's tables and the study's
facts ship in ``manifests/reference/``. Code, tests, scripts, the Makefile and CI must not point
outside the checkout. Documentation (``*.md``) may mention the team folder in prose.
"""

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "manifests" / "reference"

SELF = Path(__file__).resolve().relative_to(ROOT).as_posix()  # holds examples of what it forbids
OUTSIDE = re.compile(r"\.\./shared"             # a relative path out of the checkout
                     r"|shared[/\\]reference"   # the team's reference folder, by name
                     r"|/\s*[\"']shared[\"']")  # pathlib: parent / "shared"


def _project_files() -> list[str]:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"],
                         cwd=ROOT, capture_output=True, text=True, check=True).stdout
    return [p for p in out.split("\0")
            if p and p != SELF and not p.endswith(".md") and (ROOT / p).is_file()]


def test_no_project_file_reads_outside_the_checkout():
    files = _project_files()
    assert "Makefile" in files and ".ci/run" in files and "jumpstart_zoo/analysis/scores.py" in files
    hits = []
    for rel in files:
        try:
            text = (ROOT / rel).read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        for n, line in enumerate(text.splitlines(), 1):
            if OUTSIDE.search(line):
                hits.append(f"{rel}:{n}: {line.strip()}")
    assert not hits, "files that point outside the checkout (use manifests/reference/):\n" + "\n".join(hits)


def test_the_pattern_catches_what_it_is_meant_to():
    for line in ['REF = Path(__file__).parents[2] / "shared" / "reference"',
                 "default=ROOT.parent / 'shared'", "cat ../shared/x.csv", "see shared/reference/a.csv"]:
        assert OUTSIDE.search(line), line
    for line in ["A shared :class:`Registry`", "the preprocessing recipe (shared with the harness)"]:
        assert not OUTSIDE.search(line), line


def test_reference_data_is_shipped_and_documented():
    readme = (REFERENCE / "README.md").read_text()
    files = sorted(p.name for p in REFERENCE.iterdir() if p.name != "README.md")
    assert {"datasets.csv", "paper_continuous_scores.csv", "paper_continuous_aggregates.csv",
            "search_spaces.md"} <= set(files)
    for name in files:
        assert f"`{name}`" in readme, f"manifests/reference/README.md does not describe {name}"
    assert "RAIVNLab/jumpstart" in readme and "160,000 Training Runs" in readme
