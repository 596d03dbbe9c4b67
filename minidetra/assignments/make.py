"""Make the student version of the repository: a copy with the chosen solution regions replaced by stubs.

`make_student_version(root, out, only)` copies every file of the repository (git's tracked files plus the
untracked files git does not ignore; without git, a walk of the tree) except `.git`, caches and `runs/`, to
`out`. Python files under the package get their markers removed; the regions of the chosen assignments become
`raise NotImplementedError(...)` stubs that point at the notebook section explaining the idea. Signatures,
docstrings and every other line are kept. A manifest `.assignments.json` at the top of `out` records what was
stubbed (`grade` reads it to know which assignments to grade).

Before anything is written, `collect_regions` checks every marker of the package and the registry: a problem
is a `MarkerError` whose message starts with `file:line:`.
"""
from __future__ import annotations

import ast
import json
import shutil
import subprocess
from pathlib import Path

from minidetra.assignments.markers import MarkerError, Region, parse_source, rewrite_source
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


def _git_commit(root: Path) -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                              check=True).stdout.strip() or None
    except (OSError, subprocess.CalledProcessError):
        return None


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
        the manifest written to out/.assignments.json: {"mode", "stubbed", "regions", "source", "commit"}.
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
    out.mkdir(parents=True, exist_ok=True)
    for rel in repository_files(root):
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
