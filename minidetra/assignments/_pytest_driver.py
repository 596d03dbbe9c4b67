"""The pytest process that `grade` starts in a trusted tree (see `tree.py`); it records what happened as JSON lines.

Run as a script with an isolated interpreter, never imported from the tree: `runner.py` starts

    python -I -B .../_pytest_driver.py --tree TREE --results OUT.jsonl --plan PLAN.json --package minidetra
        -- FILES ... PYTEST_ARGS

with cwd = TREE. `-I` ignores every PYTHON* variable and the user's site-packages and keeps the script's own
folder off sys.path; the driver then puts TREE first, so `import minidetra` is the tree's copy. This file uses
only the standard library and pytest.

PLAN.json is `[{"name": assignment, "selectors": [node ids]}, ...]`. A test belongs to an assignment when it
carries `@pytest.mark.assignment("<name>")` or matches one of its selectors (a file, `file::test` or
`file::test[param]`); tests of no planned assignment are deselected, and the rest run grouped by assignment, in
plan order, so that the grader can time each assignment on its own.

Lines written to OUT.jsonl, each flushed at once (the grader reads them while the tests run):
* {"type": "phase", "phase": "collect" | "assignment" | "imports" | "done", "name"}: a phase starts ("name":
  the assignment); "done" is the last line of a run that was not cut short;
* {"type": "collected", "tests": {assignment: [node ids, in run order]}} once collection is over;
* {"type": "test", "nodeid", "outcome" ("passed" | "failed" | "error" | "skipped"), "message", "where",
  "regions"} per test; "where" is the crash location "path:line" relative to the tree, "regions" the solution
  regions the test ran (only for a version made with mode "trace");
* {"type": "collect_error", "nodeid", "message"} per file that failed to import;
* {"type": "import", "imported", "package_file", "package_path", "errors"} after the tests: whether and where
  `import <package>` resolved (its __file__ and __path__), and the modules of the package that failed to
  import (so a syntax error in an untested module is reported too).
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import pkgutil
import sys
import traceback

MARKER = "assignment"                           # @pytest.mark.assignment("<name>")

_current: str | None = None                      # node id of the test that is running
_hits: dict[str, set[str]] = {}                  # node id -> region keys it ran


def hit(name: str, key: str) -> None:
    """Called by traced code at the start of each solution region: records that the current test ran it."""
    if _current is not None:
        _hits.setdefault(_current, set()).add(key)


def _matches(nodeid: str, selector: str) -> bool:
    return nodeid == selector or nodeid.startswith(selector + "::") or nodeid.startswith(selector + "[")


def _location(report, root: str) -> tuple[str, str]:
    """(message, "path:line") of a failed report."""
    longrepr = report.longrepr
    crash = getattr(longrepr, "reprcrash", None)
    if crash is not None:
        path = crash.path
        try:
            path = os.path.relpath(path, root) if os.path.isabs(path) else path
        except ValueError:
            pass
        return crash.message, f"{path}:{crash.lineno}"
    if isinstance(longrepr, tuple) and len(longrepr) == 3:       # a skip: (path, line, reason)
        return str(longrepr[2]), f"{longrepr[0]}:{longrepr[1]}"
    text = str(longrepr).strip().splitlines()
    return (text[-1] if text else ""), ""


class GradePlugin:
    def __init__(self, results: str, plan: list[dict], package: str, root: str, check_imports: bool) -> None:
        self.out = open(results, "a", encoding="utf-8")
        self.plan, self.package, self.root, self.check_imports = plan, package, root, check_imports
        self.owner: dict[str, str] = {}              # node id -> the assignment it runs under
        self.records: dict[str, dict] = {}
        self.running: str | None = None              # the assignment whose tests are running

    def write(self, record: dict) -> None:
        self.out.write(json.dumps(record) + "\n")
        self.out.flush()

    def pytest_configure(self, config) -> None:
        config.addinivalue_line("markers", f"{MARKER}(name): a grading test of that classroom assignment")

    def _owners(self, item) -> list[str]:
        """The planned assignments `item` grades: by its markers, then by the selectors."""
        marked = {m.args[0] for m in item.iter_markers(MARKER) if m.args}
        return [a["name"] for a in self.plan
                if a["name"] in marked or any(_matches(item.nodeid, s) for s in a["selectors"])]

    def pytest_collection_modifyitems(self, config, items) -> None:
        order = {a["name"]: i for i, a in enumerate(self.plan)}
        owners = {item.nodeid: self._owners(item) for item in items}
        keep = sorted((i for i in items if owners[i.nodeid]), key=lambda i: order[owners[i.nodeid][0]])
        dropped = [i for i in items if not owners[i.nodeid]]
        if dropped:
            config.hook.pytest_deselected(items=dropped)
        items[:] = keep
        self.owner = {i.nodeid: owners[i.nodeid][0] for i in keep}
        tests = {a["name"]: [i.nodeid for i in keep if a["name"] in owners[i.nodeid]] for a in self.plan}
        self.write({"type": "collected", "tests": tests})

    def pytest_collectreport(self, report) -> None:
        if report.failed:
            message, _ = _location(report, self.root)
            self.write({"type": "collect_error", "nodeid": report.nodeid, "message": message})

    def pytest_runtest_logstart(self, nodeid, location) -> None:
        global _current
        if self.owner[nodeid] != self.running:
            self.running = self.owner[nodeid]
            self.write({"type": "phase", "phase": "assignment", "name": self.running})
        _current = nodeid

    def pytest_runtest_setup(self, item) -> None:
        item.user_properties.append(("nodeid", item.nodeid))     # lets `grade` regroup pytest's JUnit XML

    def pytest_runtest_logreport(self, report) -> None:
        record = self.records.setdefault(report.nodeid, {"type": "test", "nodeid": report.nodeid,
                                                         "outcome": "passed", "message": "", "where": ""})
        if record["outcome"] == "passed" and not report.passed:
            if report.skipped:
                outcome = "skipped"
            else:
                outcome = "failed" if report.when == "call" else "error"
            message, where = _location(report, self.root)
            record.update(outcome=outcome, message=message, where=where)
        if report.when == "teardown":
            global _current
            record["regions"] = sorted(_hits.get(report.nodeid, ()))
            self.write(record)
            _current = None

    def pytest_sessionfinish(self, session) -> None:
        self.write({"type": "phase", "phase": "imports", "name": None})
        self.write({"type": "import", **self._import_check()})

    def _import_check(self) -> dict:
        """Where `import package` resolves, and (with check_imports) the modules of the package that fail."""
        errors, package_file, package_path, imported = [], None, [], False
        try:
            pkg = importlib.import_module(self.package)
            imported = True
            package_file = getattr(pkg, "__file__", None)
            package_path = [str(p) for p in getattr(pkg, "__path__", [])]
            own = os.path.realpath(os.path.join(self.root, self.package))
            ours = package_file is not None and all(os.path.realpath(p) == own for p in package_path)
            walk = package_path if self.check_imports and ours else []   # a wrong package: `grade` refuses
            for info in pkgutil.walk_packages(walk, prefix=self.package + ".",
                                              onerror=lambda name: errors.append(f"{name}: cannot be imported")):
                if info.name.rsplit(".", 1)[-1] == "__main__":
                    continue
                try:
                    importlib.import_module(info.name)
                except BaseException as err:             # noqa: BLE001 - report anything, keep going
                    errors.append(f"{info.name}: {type(err).__name__}: {err}{self._where(err)}")
        except BaseException as err:                     # noqa: BLE001
            errors.append(f"{self.package}: {type(err).__name__}: {err}")
        return {"imported": imported, "package_file": package_file, "package_path": package_path,
                "errors": errors}

    def _where(self, err: BaseException) -> str:
        if isinstance(err, SyntaxError) and err.filename:
            return f" ({os.path.relpath(err.filename, self.root)}:{err.lineno})"
        frame = traceback.extract_tb(err.__traceback__)[-1:]
        return f" ({os.path.relpath(frame[0].filename, self.root)}:{frame[0].lineno})" if frame else ""


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tree", required=True)
    parser.add_argument("--results", required=True)
    parser.add_argument("--plan", required=True)
    parser.add_argument("--package", required=True)
    parser.add_argument("--no-import-check", action="store_true", help="do not import every module of the package")
    parser.add_argument("pytest_args", nargs=argparse.REMAINDER)
    args = parser.parse_args(argv)
    pytest_args = args.pytest_args[1:] if args.pytest_args[:1] == ["--"] else args.pytest_args
    with open(args.plan, encoding="utf-8") as f:
        plan = json.load(f)
    import pytest                                                 # first: without pytest, no record at all

    sys.path.insert(0, os.path.abspath(args.tree))
    sys.modules["_minidetra_trace"] = sys.modules[__name__]     # what traced code imports
    plugin = GradePlugin(args.results, plan, args.package, os.getcwd(), not args.no_import_check)
    plugin.write({"type": "phase", "phase": "collect", "name": None})
    status = int(pytest.main(pytest_args, plugins=[plugin]))
    plugin.write({"type": "phase", "phase": "done", "name": None, "status": status})
    return status


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
