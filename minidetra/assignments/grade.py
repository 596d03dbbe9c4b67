"""Grade a folder: run each assignment's tests against the code in that folder and score them.

`grade(root)` starts one pytest process (see `_pytest_driver.py`) with cwd = root and PYTHONPATH = root, so
that `import minidetra` is the copy in `root`, never the installed package; the driver reports where the
package was imported from, and a folder whose package resolves elsewhere is refused. All assignments' tests
run in that one process (collection and imports are paid once); the driver keeps only the selected tests and
records, per test, its outcome and the first failure message with its location, e.g.

    NotImplementedError: assignment rotated_iou: implement _clip_half_plane (...)   minidetra/geometry.py:97

A test id of the registry that is not found (deleted test, or its file fails to import) counts as failed,
with the reason. The report is a dict (written as JSON by the command line); `write_junit` turns pytest's
JUnit XML into one <testsuite> per assignment, in one file or one file per assignment, for an LMS.

`audit(root)` grades a "trace" copy (reference code that records which solution regions each test runs) and
checks that every grading test passes on the reference, runs at least one region of its own assignment and no
region of any other; `restore_each` is the exhaustive (slow) version: one student version per assignment with
only that assignment restored, which must score full marks there and zero elsewhere.
"""
from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

from minidetra.assignments.make import make_student_version, read_manifest
from minidetra.assignments.registry import ASSIGNMENTS, Assignment, get_assignments

DRIVER = Path(__file__).with_name("_pytest_driver.py")


class GradeError(RuntimeError):
    """The folder could not be graded at all (pytest did not run, or the package resolves elsewhere)."""


def _file_of(selector: str) -> str:
    return selector.split("::", 1)[0]


def _matches(nodeid: str, selector: str) -> bool:
    return nodeid == selector or nodeid.startswith(selector + "::") or nodeid.startswith(selector + "[")


def _run_pytest(root: Path, selectors: list[str], files: list[str], package: str, workdir: Path,
                timeout: float, check_imports: bool) -> tuple[list[dict], int, str, Path]:
    results, junit = workdir / "results.jsonl", workdir / "junit.xml"
    (workdir / "selectors.json").write_text(json.dumps(selectors), encoding="utf-8")
    env = dict(os.environ, PYTHONPATH=str(root), PYTHONDONTWRITEBYTECODE="1", PYTEST_DISABLE_PLUGIN_AUTOLOAD="1")
    env.pop("PYTEST_ADDOPTS", None)
    command = [sys.executable, str(DRIVER), "--results", str(results), "--selectors", str(workdir / "selectors.json"),
               "--package", package, *([] if check_imports else ["--no-import-check"]),
               "--", *files, "-q", "-p", "no:cacheprovider", f"--junitxml={junit}", "-o", "junit_family=xunit2"]
    try:
        proc = subprocess.run(command, cwd=root, env=env, capture_output=True, text=True, timeout=timeout)
        code, output = proc.returncode, proc.stdout + proc.stderr
    except subprocess.TimeoutExpired as err:
        code = -1
        partial = err.stdout.decode(errors="replace") if isinstance(err.stdout, bytes) else (err.stdout or "")
        output = f"pytest timed out after {timeout:.0f} s\n{partial}"
    records = []
    if results.is_file():
        records = [json.loads(line) for line in results.read_text(encoding="utf-8").splitlines() if line.strip()]
    return records, code, output, junit


def grade(root: Path, names: list[str] | None = None, assignments: tuple[Assignment, ...] = ASSIGNMENTS,
          package: str = "minidetra", timeout: float = 1800.0, junit: Path | None = None,
          junit_dir: Path | None = None, check_imports: bool = True) -> dict:
    """Run the tests of each assignment in `root` and score them.

    Args:
        root: the folder to grade (a student version, or the reference repository).
        names: assignments to grade; None: those the folder's manifest says were stubbed, else all.
        package: the package whose import location is checked (it must resolve inside root).
        timeout: seconds for the whole pytest run; tests that did not finish count as failed.
        junit / junit_dir: also write JUnit XML, one file with a <testsuite> per assignment / one file each.
        check_imports: also import every module of the package and report those that fail ("import_errors").
    Returns:
        {"root", "package_file", "import_errors", "passed", "total", "seconds", "pytest_exit",
         "assignments": [{"name", "title", "passed", "total", "score", "first_failure" (None or {"test",
         "message", "where"}), "tests": [{"nodeid", "outcome", "message", "where", "regions"}]}]}
    Raises:
        GradeError when pytest could not run at all or `import package` resolves outside root.
    """
    root = Path(root).resolve()
    if names is None:
        manifest = read_manifest(root)
        if manifest is not None and manifest.get("mode") == "student" and manifest.get("stubbed"):
            known = {a.name for a in assignments}
            names = [n for n in manifest["stubbed"] if n in known] or None
    chosen = get_assignments(names, assignments)
    selectors = sorted({s for a in chosen for s in a.tests})
    files = sorted({_file_of(s) for s in selectors if (root / _file_of(s)).is_file()})
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="minidetra-grade-") as tmp:
        records, code, output, junit_file = _run_pytest(root, selectors, files, package, Path(tmp), timeout,
                                                        check_imports)
        imports = [r for r in records if r["type"] == "import"]
        if not imports and code not in (0, 1, 5, -1):
            tail = "\n".join(output.strip().splitlines()[-15:])
            raise GradeError(f"pytest could not run in {root} (exit status {code}):\n{tail}")
        package_file = imports[-1]["package_file"] if imports else None
        if imports and imports[-1]["imported"]:
            _check_location(package, package_file, imports[-1]["package_path"], root)
        tests = {r["nodeid"]: r for r in records if r["type"] == "test"}
        collect_errors = {r["nodeid"]: r["message"] for r in records if r["type"] == "collect_error"}
        report = {"root": str(root), "package_file": package_file,
                  "import_errors": imports[-1]["errors"] if imports else [],
                  "pytest_exit": code, "assignments": []}
        if code == -1:
            report["timeout"] = output.splitlines()[0]
        for assignment in chosen:
            report["assignments"].append(_score(assignment, root, tests, collect_errors, code == -1))
        report["passed"] = sum(a["passed"] for a in report["assignments"])
        report["total"] = sum(a["total"] for a in report["assignments"])
        report["seconds"] = round(time.perf_counter() - start, 2)
        if junit is not None or junit_dir is not None:
            write_junit(report, junit_file if junit_file.is_file() else None, junit, junit_dir)
    return report


def _check_location(package: str, package_file: str | None, package_path: list[str], root: Path) -> None:
    """Refuse a run whose `import package` is not the regular package inside root (e.g. the installed copy,
    or a namespace package that an editable install extends with the work tree)."""
    inside = root / package
    if package_file is None or Path(package_file).resolve() != inside / "__init__.py" \
            or any(Path(p).resolve() != inside for p in package_path):
        raise GradeError(f"`import {package}` in {root} resolved to {package_file or package_path}, not to "
                         f"{inside / '__init__.py'}; grading would test the wrong code")


def _score(assignment: Assignment, root: Path, tests: dict, collect_errors: dict, timed_out: bool) -> dict:
    results = []
    for selector in assignment.tests:
        found = [t for nodeid, t in tests.items() if _matches(nodeid, selector)]
        if found:
            results.extend(found)
            continue
        file = _file_of(selector)
        if not (root / file).is_file():
            reason = f"{file} does not exist"
        elif file in collect_errors:
            reason = f"{file} could not be collected: {collect_errors[file]}"
        elif timed_out:
            reason = "did not run: pytest timed out"
        else:
            reason = "no such test"
        results.append({"nodeid": selector, "outcome": "missing", "message": reason, "where": file, "regions": []})
    seen, unique = set(), []
    for r in results:                                  # two selectors may name the same test
        if r["nodeid"] not in seen:
            seen.add(r["nodeid"])
            unique.append(r)
    passed = sum(r["outcome"] == "passed" for r in unique)
    failure = next((r for r in unique if r["outcome"] != "passed"), None)
    return {"name": assignment.name, "title": assignment.title, "passed": passed, "total": len(unique),
            "score": passed / len(unique) if unique else 0.0,
            "first_failure": None if failure is None else {"test": failure["nodeid"], "message": failure["message"],
                                                           "where": failure["where"]},
            "tests": unique}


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


def write_junit(report: dict, pytest_xml: Path | None, merged: Path | None = None,
                per_assignment: Path | None = None) -> None:
    """Regroup pytest's JUnit XML by assignment: one <testsuite name=assignment> per assignment.

    Tests missing from pytest's XML (not found, not collected) are written as <testcase> with an <error>.
    merged: one file holding a <testsuites>; per_assignment: a folder with one `<name>.xml` each.
    """
    cases: dict[str, ET.Element] = {}
    if pytest_xml is not None:
        for case in ET.parse(pytest_xml).getroot().iter("testcase"):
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
                ET.SubElement(case, "error", message=t["message"] or t["outcome"]).text = t["message"]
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
                       check_imports=False)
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
            report = grade(out, names=everything, assignments=assignments, package=package)
        for a in report["assignments"]:
            if a["name"] == name and a["passed"] != a["total"]:
                problems.append(f"{name} restored alone: {a['passed']} / {a['total']}: {a['first_failure']}")
            if a["name"] != name and a["passed"] != 0:
                problems.append(f"{name} restored alone: {a['name']} passes {a['passed']} / {a['total']}")
    return problems
