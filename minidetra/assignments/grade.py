"""Grade a submission: run each assignment's tests on the student's code, from a trusted tree, and score them.

`grade(root)` never runs pytest in the submission `root`. It copies the reference repository (by default the
one this package lives in) into a temporary tree, takes from `root` only the files the graded assignments let
students edit (`tree.py`), and runs the reference's tests there in a child process (`runner.py`); the
submission's conftest files, pytest configuration, tests and other files are not used. Each assignment has
its own time limit: a hang or crash fails that assignment only. The driver (`_pytest_driver.py`) records,
per test, its outcome and the first failure message with its location, e.g.

    NotImplementedError: assignment rotated_iou: implement _clip_half_plane (...)   minidetra/geometry.py:97

An assignment's tests are those marked `@pytest.mark.assignment("<name>")` in its `marked_in` files and those
its `tests` selectors name; a selector that matches nothing counts as failed, with the reason. The report is a
dict (written as JSON by the command line); `write_junit` turns pytest's JUnit XML into one <testsuite> per
assignment, in one file or one file per assignment, for an LMS.

`audit(root)` grades a "trace" copy (reference code that records which solution regions each test runs) and
checks that every grading test passes on the reference, runs at least one region of its own assignment and no
region of any other; `restore_each` is the exhaustive (slow) version: one student version per assignment with
only that assignment restored, which must score full marks there and zero elsewhere.
"""
from __future__ import annotations

import copy
import tempfile
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

from minidetra.assignments.make import make_student_version, read_manifest
from minidetra.assignments.registry import ASSIGNMENTS, Assignment, get_assignments
from minidetra.assignments.runner import Interruption, RunResult, run_plan
from minidetra.assignments.tree import build_tree, pytest_config, student_files, submission_problems

REPOSITORY = Path(__file__).resolve().parents[2]   # the reference: the repository this package lives in
TIME_LIMIT_S = 300.0                               # default limit of each assignment (and of collecting the tests)


class GradeError(RuntimeError):
    """The folder could not be graded at all (no such folder, no reference, pytest did not run, or the
    package resolves outside the trusted tree)."""


def _file_of(selector: str) -> str:
    return selector.split("::", 1)[0]


def _matches(nodeid: str, selector: str) -> bool:
    return nodeid == selector or nodeid.startswith(selector + "::") or nodeid.startswith(selector + "[")


def grade(root: Path, names: list[str] | None = None, assignments: tuple[Assignment, ...] = ASSIGNMENTS,
          package: str = "minidetra", timeout: float = TIME_LIMIT_S, junit: Path | None = None,
          junit_dir: Path | None = None, check_imports: bool = True, reference: Path | None = None,
          isolate: bool = False) -> dict:
    """Run the tests of each assignment on the student files of `root`, in a trusted copy of `reference`.

    Args:
        root: the submission (a student version), or any folder holding the files students edit.
        names: assignments to grade; None: those the folder's manifest says were stubbed, else all.
        package: the package whose import location is checked (it must resolve inside the trusted tree).
        timeout: seconds for each assignment, and for collecting the tests; a hang fails that assignment only.
        junit / junit_dir: also write JUnit XML, one file with a <testsuite> per assignment / one file each.
        check_imports: also import every module of the package and report those that fail ("import_errors").
        reference: the repository whose tests and other files are used (default: the one this package is in).
        isolate: grade each assignment in its own tree, with the reference for every other assignment's files.
    Returns:
        {"root", "reference", "isolate", "time_limit", "from_submission", "import_errors", "passed", "total",
         "seconds", "pytest_exit", "assignments": [{"name", "title", "passed", "total", "score", "interrupted",
         "first_failure" (None or {"test", "message", "where"}), "tests": [{"nodeid", "outcome", "message",
         "where", "regions"}]}]}
    Raises:
        GradeError when root or the reference is unusable, pytest could not run at all, or `import package`
        resolves outside the trusted tree.
    """
    root = Path(root).resolve()
    reference = Path(reference if reference is not None else REPOSITORY).resolve()
    _check_folders(root, reference, package)
    if not timeout > 0:                                                     # NaN too
        raise GradeError(f"--timeout must be a positive number of seconds, got {timeout}")
    chosen = get_assignments(_default_names(root, names, assignments), assignments)
    start = time.perf_counter()
    report = {"root": str(root), "reference": str(reference), "isolate": isolate, "time_limit": timeout,
              "from_submission": [], "import_errors": [], "pytest_exit": 0, "assignments": []}
    scored: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="minidetra-grade-") as tmp:
        xml_files: list[Path] = []
        for index, group in enumerate([[a] for a in chosen] if isolate else [chosen]):
            workdir = Path(tmp) / f"run-{index}"
            workdir.mkdir()
            run = _run_group(root, reference, group, package, workdir, timeout, check_imports)
            result = run.result
            tests = {r["nodeid"]: r for r in result.records if r["type"] == "test"}
            collect_errors = {r["nodeid"]: r["message"] for r in result.records if r["type"] == "collect_error"}
            for a in group:
                scored[a.name] = _score(a, run.tree, result.collected.get(a.name), tests, collect_errors,
                                        result.interrupted.get(a.name), run.refused.get(a.name))
            report["from_submission"] += run.copied
            report["import_errors"] += [e for r in result.records if r["type"] == "import" for e in r["errors"]
                                        if e not in report["import_errors"]]
            if result.imports_interrupted is not None:
                report["import_errors"].append(f"{package}: the import check {result.imports_interrupted.message}")
            report["pytest_exit"] = result.exit_status
            xml_files += result.junit
        report["from_submission"] = sorted(set(report["from_submission"]))
        report["assignments"] = [scored[a.name] for a in chosen]
        report["passed"] = sum(a["passed"] for a in report["assignments"])
        report["total"] = sum(a["total"] for a in report["assignments"])
        report["seconds"] = round(time.perf_counter() - start, 2)
        if junit is not None or junit_dir is not None:
            write_junit(report, xml_files, junit, junit_dir)
    return report


def _check_folders(root: Path, reference: Path, package: str) -> None:
    if not root.is_dir():
        raise GradeError(f"{root}: no such folder to grade")
    if not (reference / package / "__init__.py").is_file():
        raise GradeError(f"{reference}: not a reference repository (it has no {package}/__init__.py); "
                         f"pass --reference")


def _default_names(root: Path, names: list[str] | None, assignments: tuple[Assignment, ...]) -> list[str] | None:
    """`names`, or the assignments the submission's manifest says were stubbed (None: all). The manifest is the
    student's file: instructors pass the names (`--only`) for a submission they did not hand out."""
    if names is not None:
        return names
    try:
        manifest = read_manifest(root)
    except ValueError as err:
        raise GradeError(f"{err}; pass --only NAMES") from None
    if manifest is not None and manifest.get("mode") == "student" and isinstance(manifest.get("stubbed"), list):
        known = {a.name for a in assignments}
        return [n for n in manifest["stubbed"] if n in known] or None
    return None


@dataclass
class _GroupRun:
    """One trusted tree and its run. refused: {assignment: problem} for the assignments whose files the
    submission lacks (they are not run); copied: the files taken from the submission."""

    result: RunResult
    refused: dict[str, str]
    tree: Path
    copied: list[str]


def _run_group(root: Path, reference: Path, group: list[Assignment], package: str, workdir: Path,
               timeout: float, check_imports: bool) -> _GroupRun:
    """Build the trusted tree for the assignments of `group` in workdir and run their tests there."""
    files = student_files(group)
    problems = submission_problems(root, files)
    refused = {a.name: next(problems[p.path] for p in a.parts if p.path in problems)
               for a in group if any(p.path in problems for p in a.parts)}
    runnable = [a for a in group if a.name not in refused]
    test_dirs = {_file_of(s).split("/", 1)[0] for a in group for s in (*a.tests, *a.marked_in) if "/" in s}
    tree, copied = workdir / "tree", [f for f in files if f not in problems]
    build_tree(reference, root, copied, tree, package, test_dirs)
    if not runnable:
        return _GroupRun(RunResult(), refused, tree, copied)
    test_files = sorted({_file_of(s) for a in runnable for s in (*a.tests, *a.marked_in)
                         if (tree / _file_of(s)).is_file()})
    result = run_plan(tree, [(a.name, list(a.tests)) for a in runnable], test_files,
                      pytest_config(tree, workdir / "pytest.ini"), package, workdir, timeout, check_imports)
    if isinstance(result, str):
        raise GradeError(f"pytest could not run in the trusted copy of {reference}:\n{result}")
    imports = [r for r in result.records if r["type"] == "import"]
    if imports and imports[-1]["imported"]:
        _check_location(package, imports[-1]["package_file"], imports[-1]["package_path"], tree)
    return _GroupRun(result, refused, tree, copied)


def _check_location(package: str, package_file: str | None, package_path: list[str], tree: Path) -> None:
    """Refuse a run whose `import package` is not the regular package inside the tree (e.g. the installed
    copy, or a namespace package that an editable install extends with another work tree)."""
    inside = tree / package
    if package_file is None or Path(package_file).resolve() != inside.resolve() / "__init__.py" \
            or any(Path(p).resolve() != inside.resolve() for p in package_path):
        raise GradeError(f"`import {package}` in the trusted tree resolved to {package_file or package_path}, "
                         f"not to {inside / '__init__.py'}; grading would test the wrong code")


def _score(assignment: Assignment, tree: Path, collected: list[str] | None, tests: dict, collect_errors: dict,
           stop: Interruption | None, refused: str | None) -> dict:
    """One assignment's row of the report: its collected tests' outcomes, and a "missing" entry for each
    selector or marked file that gave no test. stop: why its run was cut short; refused: why it was not run."""
    nodeids = [] if refused else (collected or [])
    results = [tests.get(n) or _unfinished(n, stop) for n in nodeids]
    wanted = [(s, [n for n in nodeids if _matches(n, s)]) for s in assignment.tests]
    wanted += [(f, [n for n in nodeids if _file_of(n) == f]) for f in assignment.marked_in]
    for selector, found in wanted:
        if not found:
            reason = refused or _why_missing(selector, assignment, tree, collect_errors, stop)
            results.append({"nodeid": selector, "outcome": "missing", "message": reason,
                            "where": _file_of(selector), "regions": []})
    seen, unique = set(), []
    for r in results:                                  # a test may be named twice (selector and marker)
        if r["nodeid"] not in seen:
            seen.add(r["nodeid"])
            unique.append(r)
    passed = sum(r["outcome"] == "passed" for r in unique)
    failure = next((r for r in unique if r["outcome"] != "passed"), None)
    return {"name": assignment.name, "title": assignment.title, "passed": passed, "total": len(unique),
            "score": passed / len(unique) if unique else 0.0,
            "interrupted": refused or (stop.message if stop is not None else None),
            "first_failure": None if failure is None else {"test": failure["nodeid"], "message": failure["message"],
                                                           "where": failure["where"]},
            "tests": unique}


def _unfinished(nodeid: str, stop: Interruption | None) -> dict:
    """The entry of a collected test that has no result: its assignment's run was cut short."""
    outcome, message = (stop.outcome, stop.message) if stop is not None else ("missing", "did not run")
    return {"nodeid": nodeid, "outcome": outcome, "message": message, "where": "", "regions": []}


def _why_missing(selector: str, assignment: Assignment, tree: Path, collect_errors: dict,
                 stop: Interruption | None) -> str:
    file = _file_of(selector)
    if not (tree / file).is_file():
        return f"{file} does not exist"
    if file in collect_errors:
        return f"{file} could not be collected: {collect_errors[file]}"
    if stop is not None:
        return stop.message
    if selector in assignment.marked_in:
        return f"no test in {file} is marked @pytest.mark.assignment({assignment.name!r})"
    return "no such test"


def format_table(report: dict, width: int = 120) -> str:
    """The score table: one row per assignment (name, passed / total, first failure), then the total."""
    rows = [("assignment", "tests", "first failure")]
    for a in report["assignments"]:
        failure = a["first_failure"]
        text = ""
        if failure is not None:
            text = " ".join(failure["message"].split()) or failure["test"]          # one line
            text = text.replace(f"NotImplementedError: assignment {a['name']}: ", "NotImplementedError: ", 1)
            if failure["where"]:
                text = f"{failure['where']}: {text}"
        rows.append((a["name"], f"{a['passed']} / {a['total']}", text))
    rows.append(("total", f"{report['passed']} / {report['total']}", ""))
    w0, w1 = max(len(r[0]) for r in rows), max(len(r[1]) for r in rows)
    room = max(width - w0 - w1 - 4, 20)
    body = []
    for name, score, text in rows:
        text = text if len(text) <= room else text[:room - 3] + "..."
        body.append(f"{name:<{w0}}  {score:>{w1}}  {text}".rstrip())
    rule = "-" * max(len(line) for line in body)
    lines = [body[0], rule, *body[1:-1], rule, body[-1]]
    if report["import_errors"]:
        lines.append("import errors: " + "; ".join(report["import_errors"]))
    return "\n".join(lines)


_JUNIT_ELEMENT = {"failed": "failure", "skipped": "skipped"}     # other outcomes but "passed" are <error>


def write_junit(report: dict, pytest_xml: list[Path], merged: Path | None = None,
                per_assignment: Path | None = None) -> None:
    """Regroup pytest's JUnit XML by assignment: one <testsuite name=assignment> per assignment.

    Tests missing from pytest's XML (not found, not collected, cut short by a time limit) are written from the
    report: a <testcase> with a <failure>, <skipped> or <error> for their outcome.
    merged: one file holding a <testsuites>; per_assignment: a folder with one `<name>.xml` each.
    """
    cases: dict[str, ET.Element] = {}
    for xml_file in pytest_xml:
        for case in ET.parse(xml_file).getroot().iter("testcase"):
            prop = case.find("properties/property[@name='nodeid']")
            if prop is not None:
                cases[prop.get("value")] = case
    suites = []
    for a in report["assignments"]:
        suite = ET.Element("testsuite", name=a["name"])
        counts = {"tests": 0, "failures": 0, "errors": 0, "skipped": 0}
        seconds = 0.0
        for t in a["tests"]:
            case = copy.deepcopy(cases.get(t["nodeid"]))
            if case is None:
                case = ET.Element("testcase", classname=a["name"], name=t["nodeid"], time="0")
                if t["outcome"] != "passed":
                    tag = _JUNIT_ELEMENT.get(t["outcome"], "error")
                    ET.SubElement(case, tag, message=t["message"] or t["outcome"]).text = t["message"]
            counts["tests"] += 1
            counts["failures"] += case.find("failure") is not None
            counts["errors"] += case.find("error") is not None
            counts["skipped"] += case.find("skipped") is not None
            seconds += float(case.get("time", 0) or 0)
            suite.append(case)
        for key, value in counts.items():
            suite.set(key, str(value))
        suite.set("time", f"{seconds:.3f}")
        suites.append(suite)
    if merged is not None:
        top = ET.Element("testsuites", name="minidetra assignments")
        top.extend(suites)
        Path(merged).parent.mkdir(parents=True, exist_ok=True)
        ET.ElementTree(top).write(merged, encoding="utf-8", xml_declaration=True)
    if per_assignment is not None:
        Path(per_assignment).mkdir(parents=True, exist_ok=True)
        for suite in suites:
            ET.ElementTree(suite).write(Path(per_assignment) / f"{suite.get('name')}.xml", encoding="utf-8",
                                        xml_declaration=True)


# ---------------------------------------------------------------------------------------------------------
# Instructor checks
# ---------------------------------------------------------------------------------------------------------
def audit(root: Path, assignments: tuple[Assignment, ...] = ASSIGNMENTS, package: str = "minidetra",
          workdir: Path | None = None) -> dict:
    """Check the grading tests on the reference: each passes and runs only its own assignment's regions.

    A trace copy of `root` (reference code + region-hit recording) is made in `workdir` (default: a temporary
    folder) and graded. Returns {"report": the grade report, "problems": [one line each], "regions": {region
    key: [assignments whose tests ran it]}}; no problems means: every grading test passes on the reference,
    runs at least one region of its own assignment and no region of another, and every region is run by at
    least one test of its assignment.
    """
    with tempfile.TemporaryDirectory(prefix="minidetra-audit-") as tmp:
        out = Path(workdir) if workdir is not None else Path(tmp) / "trace"
        manifest = make_student_version(root, out, assignments=assignments, package=package, mode="trace",
                                        force=True)
        report = grade(out, names=[a.name for a in assignments], assignments=assignments, package=package,
                       check_imports=False, reference=root)
    owner = {r["region"]: r["assignment"] for r in manifest["regions"]}
    problems: list[str] = []
    ran: dict[str, set[str]] = {key: set() for key in owner}
    for a in report["assignments"]:
        for t in a["tests"]:
            if t["outcome"] != "passed":
                problems.append(f"{t['nodeid']} ({a['name']}): {t['outcome']} on the reference: {t['message']}")
            own = [k for k in t["regions"] if owner.get(k) == a["name"]]
            other = sorted({owner[k] for k in t["regions"] if owner.get(k, a["name"]) != a["name"]})
            if t["outcome"] == "passed" and not own:
                problems.append(f"{t['nodeid']} ({a['name']}): runs no solution region of {a['name']}")
            if other:
                problems.append(f"{t['nodeid']} ({a['name']}): also runs the regions of {', '.join(other)}")
            for k in t["regions"]:
                ran.setdefault(k, set()).add(a["name"])
    for key, name in owner.items():
        if name not in ran.get(key, set()):
            problems.append(f"{key}: the region of {name} is run by none of its grading tests")
    return {"report": report, "problems": problems, "regions": {k: sorted(v) for k, v in ran.items()}}


def restore_each(root: Path, assignments: tuple[Assignment, ...] = ASSIGNMENTS, package: str = "minidetra",
                 names: list[str] | None = None) -> list[str]:
    """The exhaustive check: for each assignment A, a student version with every region stubbed except A's must
    give A full marks and every other assignment zero. Returns the problems (empty = fine). Slow: one make
    and one pytest run per assignment."""
    problems = []
    everything = [a.name for a in assignments]
    for name in names or everything:
        with tempfile.TemporaryDirectory(prefix=f"minidetra-restore-{name}-") as tmp:
            out = Path(tmp) / "student"
            make_student_version(root, out, only=[n for n in everything if n != name], assignments=assignments,
                                 package=package)
            report = grade(out, names=everything, assignments=assignments, package=package, reference=root)
        for a in report["assignments"]:
            if a["name"] == name and a["passed"] != a["total"]:
                problems.append(f"{name} restored alone: {a['passed']} / {a['total']}: {a['first_failure']}")
            if a["name"] != name and a["passed"] != 0:
                problems.append(f"{name} restored alone: {a['name']} passes {a['passed']} / {a['total']}")
    return problems
