"""Make the student version of the repository: a copy with the chosen solution regions replaced by stubs.

`make_student_version(root, out, only)` copies every file of the repository (git's tracked files plus the
untracked files git does not ignore; without git, a walk of the tree) except `.git`, caches and `runs/`, to
`out`. Python files under the package get their markers removed; the regions of the chosen assignments become
`raise NotImplementedError(...)` stubs that point at the notebook section explaining the idea. Signatures,
docstrings and every other line are kept. In the notebooks, the cells that build a chosen assignment inline
(tagged "solution") become stub cells (`notebooks.py`); every other notebook is copied unchanged. A manifest
`.assignments.json` at the top of `out` records what was stubbed (`grade` reads it to know which assignments to
grade).

Before anything is written, `collect_regions` checks every marker of the package and the registry, and the
solution cells of the notebooks are checked: a problem is a `MarkerError` whose message starts with
`file:line:` (`file: cell N:` for a notebook).
"""
from __future__ import annotations

import ast
import json
import re
import shutil
import subprocess
from pathlib import Path

from minidetra.assignments.markers import MarkerError, Region, parse_source, region_outputs, rewrite_source
from minidetra.assignments.notebooks import SOLUTION_TAG, NotebookError, solution_cells, student_notebook
from minidetra.assignments.registry import ASSIGNMENTS, Assignment, get_assignments, stub_message

MANIFEST = ".assignments.json"
SKIP_PARTS = {".git", "__pycache__", ".pytest_cache", ".ipynb_checkpoints", ".benchmarks", ".mypy_cache",
              ".ruff_cache"}
SKIP_TOP = {"runs", "build", ".venv", "tmp"}        # top-level folders that are outputs, never sources


def repository_files(root: Path) -> list[str]:
    """Paths (posix, relative to root) of the files to copy: git's tracked + untracked-not-ignored files.

    Without git (or outside a git work tree) every file under root is listed. Caches, `.git`, `runs/`,
    `*.egg-info` folders and compiled files are left out either way, and so is a listed file that no longer
    exists.
    """
    root = Path(root).resolve()
    names: list[str] | None = None
    try:
        top = subprocess.run(["git", "rev-parse", "--show-toplevel"], cwd=root, capture_output=True, text=True,
                             check=True).stdout.strip()
        if Path(top).resolve() == root:
            listing = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                                     cwd=root, capture_output=True, check=True).stdout
            names = sorted({n for n in listing.decode().split("\0") if n})
    except (OSError, subprocess.CalledProcessError):
        names = None
    if names is None:
        names = sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())
    keep = []
    for name in names:
        parts = name.split("/")
        if parts[0] in SKIP_TOP or SKIP_PARTS.intersection(parts) or any(p.endswith(".egg-info") for p in parts):
            continue
        if name.endswith((".pyc", ".pyo")) or not (root / name).is_file():
            continue
        keep.append(name)
    return keep


def _function_line(text: str, function: str) -> int | None:
    """Line of `def` of the qualified function name in a source text, or None."""
    try:
        tree = ast.parse(text)
    except SyntaxError:
        return None
    nodes, line = [tree], None
    for name in function.split("."):
        found = [n for parent in nodes for n in ast.iter_child_nodes(parent)
                 if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and n.name == name]
        if not found:
            return None
        nodes, line = found, found[0].lineno
    return line


def collect_regions(root: Path, assignments: tuple[Assignment, ...] = ASSIGNMENTS,
                    package: str = "minidetra") -> dict[str, tuple[str, list[Region]]]:
    """Parse every Python file of `root/package` (except `package/assignments`, the tooling itself).

    Returns {path: (text, regions)} for the files that hold regions. Raises MarkerError for a marker problem
    (see `markers.parse_source`), a region in a function the registry does not list for its assignment, or a
    registry part without a region.
    """
    root = Path(root)
    known = {a.name: a for a in assignments}
    found: dict[str, tuple[str, list[Region]]] = {}
    for file in sorted((root / package).rglob("*.py")):
        rel = file.relative_to(root).as_posix()
        if rel.startswith(f"{package}/assignments/") or SKIP_PARTS.intersection(rel.split("/")):
            continue
        text = file.read_text(encoding="utf-8")
        if "SOLUTION" not in text:
            continue
        regions = parse_source(text, rel, known)
        for region in regions:
            listed = [p for p in known[region.name].parts if p.path == rel and p.function == region.function]
            if not listed:
                parts = ", ".join(f"{p.path}::{p.function}" for p in known[region.name].parts)
                raise MarkerError(rel, region.begin, f"the region '{region.name}' lies in {region.function}, which "
                                                     f"the registry does not list for it (its parts: {parts})")
        _check_parts(rel, text, regions, known)
        if regions:
            found[rel] = (text, regions)
    for assignment in assignments:
        for part in assignment.parts:
            regions = found.get(part.path, ("", []))[1]
            if not any(r.name == assignment.name and r.function == part.function for r in regions):
                path = root / part.path
                text = path.read_text(encoding="utf-8") if path.is_file() else ""
                line = _function_line(text, part.function) or 1
                where = part.function if text else f"{part.function} (the file does not exist)"
                raise MarkerError(part.path, line, f"assignment '{assignment.name}' has no solution region in {where}")
    return found


def _check_parts(rel: str, text: str, regions: list[Region], known: dict[str, Assignment]) -> None:
    """The registry's parts of one file against its regions: a region that does not end in a return has every
    variable the lines after it read named in its part's `defines` (and a part without such a region has no
    `defines`); a private function's part names the public function that reaches it, which must exist."""
    public = {n.name for n in ast.parse(text).body if isinstance(n, (ast.FunctionDef, ast.ClassDef))
              and not n.name.startswith("_")}
    for assignment in {known[r.name] for r in regions}:
        for part in (p for p in assignment.parts if p.path == rel):
            own = [r for r in regions if r.name == assignment.name and r.function == part.function]
            outputs = [n for r in own for n in region_outputs(text, r)]
            line = own[0].begin if own else 1
            unnamed = [n for n in outputs if not re.search(rf"(?<![\w.]){re.escape(n)}\b", part.defines or "")]
            if unnamed:
                raise MarkerError(rel, line, f"the region '{assignment.name}' in {part.function} does not end in a "
                                             f"return and the lines after it read {', '.join(unnamed)}: name them "
                                             f"in its registry Part's `defines` (the stub's message says them)")
            if part.defines and not outputs:
                raise MarkerError(rel, line, f"the registry Part {part.function} of '{assignment.name}' has "
                                             f"`defines`, but its region ends in a return (drop `defines`)")
            if (part.function.startswith("_") or part.public is not None) and part.public not in public:
                raise MarkerError(rel, line, f"the registry Part {part.function} of '{assignment.name}' needs "
                                             f"`public`: a public function of {rel} that reaches it "
                                             f"(got {part.public!r})")


def _git_commit(root: Path) -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                              check=True).stdout.strip() or None
    except (OSError, subprocess.CalledProcessError):
        return None


def _student_notebooks(root: Path, files: list[str], chosen: set[str], assignments: dict[str, Assignment],
                       rewritten: dict[str, str]) -> list[dict]:
    """Check the solution cells of every notebook among `files` and put the student text of each notebook
    that has chosen ones into `rewritten`. Returns the manifest's "notebook_cells"."""
    cells = []
    for rel in (f for f in files if f.endswith(".ipynb")):
        data = (root / rel).read_bytes()
        if f'"{SOLUTION_TAG}"'.encode() not in data:
            continue
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            raise NotebookError(rel, 0, "not a notebook (not UTF-8 text)") from None
        found = solution_cells(text, rel, set(assignments))
        cells += [{"notebook": rel, "cell": c.index, "assignment": c.name, "stubbed": c.name in chosen}
                  for c in found]
        new = student_notebook(text, rel, chosen, assignments)
        if new is not None:
            rewritten[rel] = new
    return cells


def make_student_version(root: Path, out: Path, only: list[str] | None = None,
                         assignments: tuple[Assignment, ...] = ASSIGNMENTS, package: str = "minidetra",
                         mode: str = "student", force: bool = False) -> dict:
    """Copy the repository at `root` to `out`, stubbing the regions of the assignments in `only` (None: all).

    Args:
        root: the reference repository (with markers). out: the new folder; it must not exist, be empty, or
            (with force=True) be an earlier student version (it holds the manifest), which is replaced.
        only: assignment names to stub; the other regions keep their reference code (markers removed).
        mode: "student", or "trace" (all reference code, with region-hit recording; see `markers`).
    Returns:
        the manifest written to out/.assignments.json: {"mode", "stubbed", "regions", "notebook_cells",
        "source", "commit"}; "notebook_cells" lists the solution cells ({"notebook", "cell", "assignment",
        "stubbed"}; see `notebooks.py`).
    Raises:
        MarkerError for marker / registry problems; ValueError for unknown names or an unusable `out`.
    """
    root, out = Path(root).resolve(), Path(out).resolve()
    chosen = [a.name for a in get_assignments(only, assignments)] if mode == "student" else []
    if out == root or root in out.parents:
        raise ValueError(f"--out {out} lies inside the repository {root}; choose a folder outside it")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        if not (force and (out / MANIFEST).is_file()):
            raise ValueError(f"--out {out} exists and is not empty (pass --force to replace an earlier student "
                             f"version, i.e. a folder holding {MANIFEST})")
        shutil.rmtree(out)
    regions = collect_regions(root, assignments, package)
    by_name = {a.name: a for a in assignments}

    def stub_for(region: Region) -> str:
        return stub_message(by_name[region.name], region.function)

    rewritten = {}
    for rel, (text, file_regions) in regions.items():
        new = rewrite_source(text, file_regions, set(chosen), stub_for, mode=mode)
        try:
            ast.parse(new, filename=rel)
        except SyntaxError as err:
            raise MarkerError(rel, err.lineno or 1, f"the {mode} version of this file does not parse "
                                                    f"({err.msg}); check the region boundaries") from None
        rewritten[rel] = new
    files = repository_files(root)
    notebook_cells = _student_notebooks(root, files, set(chosen), by_name, rewritten)
    out.mkdir(parents=True, exist_ok=True)
    for rel in files:
        target = out / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        if rel in rewritten:
            target.write_text(rewritten[rel], encoding="utf-8")
            shutil.copymode(root / rel, target)
        else:
            shutil.copy2(root / rel, target)
    manifest = {
        "made_by": "python -m minidetra.assignments make",
        "mode": mode,
        "stubbed": chosen,
        "regions": [{"assignment": r.name, "function": r.function, "region": r.key,
                     "stubbed": r.name in chosen}
                    for _, file_regions in regions.values() for r in file_regions],
        "notebook_cells": notebook_cells,
        "source": str(root),
        "commit": _git_commit(root),
    }
    (out / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
    return manifest


def read_manifest(root: Path) -> dict | None:
    """The manifest of a student version, or None for a folder that `make` did not produce.

    Raises ValueError (one line naming the file) for a manifest that is not a JSON object."""
    path = Path(root) / MANIFEST
    if not path.is_file():
        return None
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, RecursionError, ValueError) as err:
        problem = f"{type(err).__name__}: {' '.join(str(err).split())[:120]}"
        raise ValueError(f"{path}: not a JSON manifest ({problem})") from None
    if not isinstance(manifest, dict):
        raise ValueError(f"{path}: not a JSON manifest (a {type(manifest).__name__}, not an object)")
    return manifest
