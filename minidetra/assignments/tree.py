"""The trusted tree a submission is graded in: a copy of the reference with only the student's files swapped in.

A submission is a whole repository, and much of it can run code as soon as pytest starts there: a top-level
`conftest.py` can rewrite test reports, `pyproject.toml` can load a plugin through `addopts`, a
`sitecustomize.py` on the path runs when the interpreter starts, and edited tests can check nothing. So
`grade` never runs pytest in the submission. It copies the reference (its top-level files, its package and
its test folders; not data, notebooks or checkpoints) into a fresh folder, and from the submission only the
files that the graded assignments let students edit (their `Part.path`s). The tests, the conftest files and
the pytest configuration are the reference's; the student's files are the only code of the submission that
runs.

With several assignments in one tree every student file is in it (the default); `grade --isolate` builds
one tree per assignment, with the reference for every file but that assignment's own, so that one wrong part
fails only its own assignment. A file that holds the parts of two assignments comes from the submission in
the trees of both.
"""
from __future__ import annotations

import shutil
from pathlib import Path

from minidetra.assignments.make import repository_files
from minidetra.assignments.registry import Assignment

CONFIG_FILES = (("pytest.ini", ""), (".pytest.ini", ""), ("pyproject.toml", "[tool.pytest"),
                ("tox.ini", "[pytest]"), ("setup.cfg", "[tool:pytest]"))   # pytest's order, and its section


def student_files(assignments: list[Assignment]) -> list[str]:
    """The files the students of `assignments` edit (posix paths relative to the repository root)."""
    return sorted({p.path for a in assignments for p in a.parts})


def submission_problems(submission: Path, files: list[str]) -> dict[str, str]:
    """{file: one-line problem} for the student files that cannot be taken from the submission."""
    problems = {}
    for rel in files:
        path = Path(submission) / rel
        if path.is_symlink():
            problems[rel] = f"{path} is a symbolic link; the submission must hold the file itself"
        elif not path.exists():
            problems[rel] = f"the submission has no {rel}"
        elif not path.is_file():
            problems[rel] = f"{path} is not a regular file"
    return problems


def build_tree(reference: Path, submission: Path, files: list[str], out: Path, package: str,
               test_dirs: set[str]) -> None:
    """Copy the reference's top-level files, `package/` and `test_dirs` into `out`, then the submission's `files`
    over them. `out` must not exist; the files must pass `submission_problems`."""
    for rel in repository_files(reference):
        top = rel.split("/", 1)[0]
        if "/" in rel and top != package and top not in test_dirs:
            continue
        target = out / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(Path(reference) / rel, target)
    for rel in files:
        target = out / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(Path(submission) / rel, target)


def pytest_config(tree: Path, fallback: Path) -> Path:
    """The tree's pytest configuration file (the reference's), found as pytest finds it; without one, an empty
    `fallback` ini is written and returned. The grader passes it with `-c`, so no other file is read."""
    for name, section in CONFIG_FILES:
        path = Path(tree) / name
        if path.is_file() and section in path.read_text(encoding="utf-8", errors="replace"):
            return path
    fallback.write_text("[pytest]\n", encoding="utf-8")
    return fallback
