"""The documentation stands alone: every file it names exists in the repository, every Markdown link
resolves, and nothing points at documents or trackers outside it."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = sorted([ROOT / "README.md", *(ROOT / "docs").glob("*.md")])
TOP = ("hil/", "drivers/", "sim_backends/", "learners/", "deploy/", "systemd/", "tests/", "docs/", ".ci/")
# A repository path in backticks: starts at a top folder, or names a file in one (ends with an extension).
PATH_RE = re.compile(
    r"`((?:\.ci|hil|drivers|sim_backends|learners|deploy|systemd|tests|docs)/[A-Za-z0-9_./@*-]*)`"
)
LINK_RE = re.compile(r"\]\(([^)\s]+)\)")


def named_paths(doc: Path) -> list[str]:
    return PATH_RE.findall(doc.read_text())


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_path_a_doc_names_exists(doc: Path) -> None:
    missing = []
    for name in named_paths(doc):
        path = name.rstrip(".")
        if re.search(r"-v[0-9]+$", path):
            continue  # a Gymnasium id (hil/BallBeam-v0), not a path
        if "*" in path:
            if not list(ROOT.glob(path)):
                missing.append(name)
        elif not (ROOT / path).exists():
            missing.append(name)
    assert not missing, f"{doc.name} names files that are not in the repository: {missing}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_markdown_link_resolves(doc: Path) -> None:
    broken = []
    for target in LINK_RE.findall(doc.read_text()):
        if target.startswith(("http://", "https://", "mailto:")):
            broken.append(f"{target} (off-repository)")
            continue
        path, _, anchor = target.partition("#")
        file = (doc.parent / path).resolve() if path else doc
        if not file.exists():
            broken.append(target)
        elif anchor and file.suffix == ".md" and anchor not in anchors(file):
            broken.append(f"{target} (no such heading)")
    assert not broken, f"{doc.name}: broken links {broken}"


def anchors(doc: Path) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens."""
    found = set()
    for line in doc.read_text().splitlines():
        if line.startswith("#"):
            title = line.lstrip("#").strip().lower()
            found.add(re.sub(r"[^a-z0-9 _-]", "", title).replace(" ", "-"))
    return found


def test_nothing_points_outside_the_repository() -> None:
    """No reference to a design document the repository does not hold, nor to tracker issues."""
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True)
    offenders = []
    pattern = re.compile(r"DESIGN\.md|\bissues? #?[0-9]+|\b[Tt]he issue\b|\bissue.s\b")
    for name in tracked.stdout.split():
        path = ROOT / name
        if path.suffix in (".png", ".blf", ".npz") or not path.is_file():
            continue
        try:
            text = path.read_text()
        except UnicodeDecodeError:
            continue
        for number, line in enumerate(text.splitlines(), 1):
            if pattern.search(line):
                offenders.append(f"{name}:{number}: {line.strip()[:80]}")
    assert not offenders, "references outside the repository:\n" + "\n".join(offenders)
