"""Runs pytest for `grade` inside the folder being graded, and records what happened, one JSON line per event.

Run as a script, never imported from the graded folder: `grade` starts

    python .../_pytest_driver.py --results OUT.jsonl --selectors SEL.json --package minidetra -- FILES ... ARGS

with cwd = the graded folder and PYTHONPATH = the graded folder, so `import minidetra` is the student's copy.
This file uses only the standard library and pytest; it removes its own folder from sys.path first, so nothing
of the grader's minidetra is importable in the run.

Lines written to OUT.jsonl:
* {"type": "test", "nodeid", "outcome" ("passed" | "failed" | "error" | "skipped"), "message", "where",
  "regions"} per selected test; "where" is the crash location "path:line" relative to the folder, "regions"
  the solution regions the test ran (only for a version made with mode "trace");
* {"type": "collect_error", "nodeid", "message"} per file that failed to import;
* {"type": "import", "imported", "package_file", "package_path", "errors"} at the end: whether and where
  `import <package>` resolved (its __file__ and __path__), and the modules of the package that failed to
  import (so a syntax error in an untested module is reported too).
"""
from __future__ import annotations

import json
import os
import sys

if __name__ == "__main__" and sys.path and os.path.abspath(sys.path[0]) == os.path.dirname(os.path.abspath(__file__)):
    del sys.path[0]

import importlib  # noqa: E402
import pkgutil  # noqa: E402
import traceback  # noqa: E402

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
    def __init__(self, results: str, selectors: list[str], package: str, root: str, check_imports: bool) -> None:
        self.out = open(results, "a", encoding="utf-8")
        self.selectors, self.package, self.root, self.check_imports = selectors, package, root, check_imports
        self.records: dict[str, dict] = {}

    def _write(self, record: dict) -> None:
        self.out.write(json.dumps(record) + "\n")
        self.out.flush()

    def pytest_collection_modifyitems(self, config, items) -> None:
        keep = [i for i in items if any(_matches(i.nodeid, s) for s in self.selectors)]
        dropped = [i for i in items if i not in keep]
        if dropped:
            config.hook.pytest_deselected(items=dropped)
        items[:] = keep

    def pytest_collectreport(self, report) -> None:
        if report.failed:
            message, _ = _location(report, self.root)
            self._write({"type": "collect_error", "nodeid": report.nodeid, "message": message})

    def pytest_runtest_setup(self, item) -> None:
        global _current
        _current = item.nodeid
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
            self._write(record)
            _current = None

    def pytest_sessionfinish(self, session) -> None:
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
                    if isinstance(err, SyntaxError) and err.filename:
                        where = f" ({os.path.relpath(err.filename, self.root)}:{err.lineno})"
                    else:
                        frame = traceback.extract_tb(err.__traceback__)[-1:]
                        where = f" ({os.path.relpath(frame[0].filename, self.root)}:{frame[0].lineno})" if frame else ""
                    errors.append(f"{info.name}: {type(err).__name__}: {err}{where}")
        except BaseException as err:                     # noqa: BLE001
            errors.append(f"{self.package}: {type(err).__name__}: {err}")
        self._write({"type": "import", "imported": imported, "package_file": package_file,
                     "package_path": package_path, "errors": errors})
        self.out.close()


def main(argv: list[str]) -> int:
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", required=True)
    parser.add_argument("--selectors", required=True)
    parser.add_argument("--package", required=True)
    parser.add_argument("--no-import-check", action="store_true", help="do not import every module of the package")
    parser.add_argument("pytest_args", nargs=argparse.REMAINDER)
    args = parser.parse_args(argv)
    pytest_args = args.pytest_args[1:] if args.pytest_args[:1] == ["--"] else args.pytest_args
    with open(args.selectors, encoding="utf-8") as f:
        selectors = json.load(f)
    sys.modules["_minidetra_trace"] = sys.modules[__name__]     # what traced code imports
    import pytest

    return int(pytest.main(pytest_args, plugins=[GradePlugin(args.results, selectors, args.package, os.getcwd(),
                                                          not args.no_import_check)]))


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
