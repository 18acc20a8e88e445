"""The project carries every file its tests and commands need: nothing in it may read a folder
beside the repository (the development workspace's ``shared/`` does not exist on a user's clone;
issue 17, item 1)."""

from __future__ import annotations

import re
from pathlib import Path

from tests.helpers.paths import REPO

SCANNED_DIRS = ("dvlo4d", "tests", "scripts", "conf", ".ci", "docs")
SCANNED_FILES = ("pyproject.toml", "README.md")
# Built from parts so that this file does not match itself. Caught: the folder beside the repo,
# its absolute path, a path built with the folder's name as a string, and its sub-folders.
WORKSPACE = "sha" + "red"
FORBIDDEN = re.compile(
    r"\.\./" + WORKSPACE + r"\b|/work/" + WORKSPACE + r"\b|[\"']" + WORKSPACE + r"[\"']"
    r"|\b" + WORKSPACE + r"/(fixtures|paper|reference)\b"
)
TEXT_SUFFIXES = {".py", ".sh", ".md", ".txt", ".yaml", ".yml", ".toml", ".cfg", ".ini", ".json", ".sbatch", ""}


def _project_files() -> list[Path]:
    files = [REPO / f for f in SCANNED_FILES] + sorted(REPO.glob("*.sh"))
    for d in SCANNED_DIRS:
        files += [
            p
            for p in sorted((REPO / d).rglob("*"))
            if p.is_file() and "__pycache__" not in p.parts and p.suffix in TEXT_SUFFIXES
        ]
    return [p for p in files if p.is_file()]


def test_nothing_in_the_project_names_the_workspace_folder():
    files = _project_files()
    assert len(files) > 50 and REPO / "test.sh" in files and REPO / ".ci" / "run" in files
    hits = []
    for path in files:
        for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            if FORBIDDEN.search(line):
                hits.append(f"{path.relative_to(REPO)}:{n}: {line.strip()}")
    assert not hits, "files that read outside the repository:\n" + "\n".join(hits)


def test_the_pattern_catches_the_ways_of_naming_it():
    for bad in (
        "../" + WORKSPACE + "/fixtures/kitti_odom_metric",
        "/work/" + WORKSPACE + "/paper/x.tex",
        'REPO.parent / "' + WORKSPACE + '" / "fixtures"',
        WORKSPACE + "/fixtures/kitti",
    ):
        assert FORBIDDEN.search(bad), bad
    for fine in ("shared MLPs", "weights are shared by both frames", "tests/fixtures/kitti_odom_metric"):
        assert not FORBIDDEN.search(fine), fine


def test_the_kitti_metric_fixture_is_in_the_repo(kitti_fixture):
    assert kitti_fixture.is_relative_to(REPO)
    for rel in (
        "poses/09.txt",
        "poses/10.txt",
        "estimates/example_1/09.txt",
        "estimates/example_1/10.txt",
        "SOURCE.txt",
    ):
        assert (kitti_fixture / rel).is_file(), rel


# Pages the code and docs may cite: a docs page by path (``docs/TRAINING.md``) or a note by name
# (``FAULT_TOLERANCE.md``, ``some_notes.md``; output files such as ``table.md`` are not citations).
# Each must be in the repository; a citation of a note that was never published (issue 29) names
# the paper, the public reference code or a docs page instead.
CITED_MD = re.compile(r"(?<![\w/.-])(docs/[\w./-]+\.md|[A-Z][A-Z0-9_]+\.md|[a-z]+_[a-z_]+\.md)\b")
RETIRED = ("network_" + "anchors", "framework_" + "pitfalls", "DES" + "IGN.md")


def test_every_cited_page_is_in_the_repository():
    files, seen = [], set()
    for p in _project_files():  # conf/ is a symlink into dvlo4d/: each file once
        if p.resolve() not in seen and p.resolve() != Path(__file__).resolve():  # this file names them on purpose
            seen.add(p.resolve())
            files.append(p)
    names = {p.name for p in REPO.rglob("*.md") if ".venv" not in p.parts and ".git" not in p.parts}
    dangling = []
    for path in files:
        for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            dangling += [f"{path.relative_to(REPO)}:{n}: {r}" for r in RETIRED if r in line]
            for cited in CITED_MD.findall(line):
                found = (
                    (REPO / cited).is_file() or (path.parent / cited).is_file() or ("/" not in cited and cited in names)
                )
                if not found:
                    dangling.append(f"{path.relative_to(REPO)}:{n}: {cited}")
    assert not dangling, "citations of files that are not in the repository:\n" + "\n".join(dict.fromkeys(dangling))


def test_the_citation_check_catches_a_missing_page():
    retired = "DES" + "IGN.md"
    assert CITED_MD.findall(f"see docs/TRAINING.md and {retired} section 2, not table.md") == [
        "docs/TRAINING.md",
        retired,
    ]
    assert CITED_MD.findall("(network_" + "anchors.md 1.4)") == ["network_" + "anchors.md"]


# A section of a note a user never sees, cited by its tag and number (a bracketed tag and a
# section number, or "anchors" and a number): name the public reference code by repository, the
# paper by equation or section, or a docs page instead.
NOTE_SECTION = re.compile(r"\[[A-Z][A-Za-z-]*\] ?\d+(\.\d+)*\b|\banchors? \d+(\.\d+)*\b")


def test_no_section_of_an_unpublished_note_is_cited():
    hits = []
    for path in _project_files():
        if path.resolve() == Path(__file__).resolve():
            continue
        for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            if NOTE_SECTION.search(line):
                hits.append(f"{path.relative_to(REPO)}:{n}: {line.strip()}")
    assert not hits, "citations of sections of notes outside the repository:\n" + "\n".join(hits)


def test_the_note_section_check_catches_the_tags():
    # built from parts so that this file does not match itself
    for tag, section in (("ELO", "1.5"), ("DVLO", "3.3"), ("EfficientLO-Net", "2")):
        assert NOTE_SECTION.search(f"as in [{tag}] {section} says"), tag
    for bad in ("(" + "anchors" + " 5.1)",):
        assert NOTE_SECTION.search(bad), bad
    for fine in ("Eq. 8 of the paper", "IRMVLab/EfficientLO-Net", "docs/ARCHITECTURE.md", "x[0] 1", "[B, N] 3"):
        assert not NOTE_SECTION.search(fine), fine
