"""Run the grading tests in a child process, with a time limit for each assignment.

`run_plan` starts `_pytest_driver.py` in a trusted tree (see `tree.py`) with an isolated interpreter
(`python -I -B`: no PYTHON* variables, no user site-packages, nothing of the grader's folder on sys.path), a
clean environment (no PYTEST_* variables, no plugin autoloading) and pytest options that read only the tree's
configuration (`-c`, `--rootdir`, `--confcutdir`, `-o addopts=`).

The driver runs the assignments one after another and writes a "phase" record when each one starts. The grader
reads those records while the tests run and gives every phase (collecting the tests, each assignment, the
final import check) its own time limit. When a phase overruns, or the process dies in it (a student's
`os._exit`, a crash), the grader kills the child's whole process group (the child runs in a session of its
own, so the processes its tests started go too), counts that assignment's unfinished tests as failed, and
starts a new child for the assignments after it. Without a hang or crash one child runs every assignment, so
imports and collection are paid once.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

DRIVER = Path(__file__).with_name("_pytest_driver.py")
POLL_S = 0.05                       # how often the grader looks at a running child
USAGE_ERROR = 4                     # pytest's exit status for bad options or configuration (ours, not the student's)


@dataclass(frozen=True)
class Interruption:
    """Why a phase did not finish. outcome: the outcome of its unfinished tests ("timeout" or "error")."""

    outcome: str
    message: str


@dataclass
class RunResult:
    """What the child processes of one `run_plan` reported.

    records: the driver's "test", "collect_error" and "import" records, of all attempts.
    collected: assignment -> the node ids of its tests (absent when collection never finished).
    interrupted: assignment -> why its tests did not all finish (a hang or a crash in that assignment, or in the
        collection before it). imports_interrupted: the same for the final import check, or None.
    exit_status: pytest's exit status in the last child (negative: killed by that signal).
    junit: pytest's JUnit XML files, one per child that finished. output: the children's stdout and stderr.
    """

    records: list[dict] = field(default_factory=list)
    collected: dict[str, list[str]] = field(default_factory=dict)
    interrupted: dict[str, Interruption] = field(default_factory=dict)
    imports_interrupted: Interruption | None = None
    exit_status: int = 0
    junit: list[Path] = field(default_factory=list)
    output: str = ""


@dataclass
class _Attempt:
    records: list[dict]
    phase: tuple[str, str | None]           # the last phase that started: (kind, assignment name)
    status: int
    interruption: Interruption | None
    output: str


def run_plan(tree: Path, plan: list[tuple[str, list[str]]], files: list[str], config: Path, package: str,
             workdir: Path, limit: float, check_imports: bool) -> RunResult | str:
    """Run the tests of the assignments in `plan` ([(name, selectors)], in order) in `tree`.

    files: the test files to collect (relative to tree). config: the pytest configuration to use.
    limit: seconds for each phase (collection, each assignment, the import check).
    Returns the RunResult, or the tail of pytest's output when pytest could not run at all (the driver did not
    start, or pytest refused its options or configuration).
    """
    result, remaining = RunResult(), list(plan)
    for index in range(len(plan) + 2):                          # each interrupted attempt settles >= 1 phase
        attempt = _attempt(tree, remaining, files, config, package, workdir, index, limit, check_imports)
        collected = next((r["tests"] for r in attempt.records if r["type"] == "collected"), None)
        if index == 0 and collected is None and (not attempt.records or attempt.status == USAGE_ERROR):
            return "\n".join(attempt.output.strip().splitlines()[-15:])
        result.records += [r for r in attempt.records if r["type"] in ("test", "collect_error", "import")]
        result.collected.update(collected or {})
        result.exit_status, result.output = attempt.status, result.output + attempt.output
        if (Path(workdir) / f"junit-{index}.xml").is_file():
            result.junit.append(Path(workdir) / f"junit-{index}.xml")
        stop, (kind, name) = attempt.interruption, attempt.phase
        if stop is None:
            break
        if kind == "collect":
            result.interrupted.update({n: Interruption(stop.outcome, f"while collecting the tests: {stop.message}")
                                       for n, _ in remaining})
            break
        if kind == "imports":
            result.imports_interrupted = stop
            break
        at = [n for n, _ in remaining].index(name)
        result.interrupted[name] = Interruption(stop.outcome, f"assignment {name}: {stop.message}")
        remaining = remaining[at + 1:]
        if not remaining and not check_imports:
            break
    return result


def _attempt(tree: Path, plan: list[tuple[str, list[str]]], files: list[str], config: Path, package: str,
             workdir: Path, index: int, limit: float, check_imports: bool) -> _Attempt:
    """One child process: start it, watch its phases, kill its process group, read its records."""
    workdir = Path(workdir)
    results, log = workdir / f"results-{index}.jsonl", workdir / f"output-{index}.txt"
    plan_file = workdir / f"plan-{index}.json"
    plan_file.write_text(json.dumps([{"name": n, "selectors": s} for n, s in plan]), encoding="utf-8")
    command = [sys.executable, "-I", "-B", str(DRIVER), "--tree", str(tree), "--results", str(results),
               "--plan", str(plan_file), "--package", package, *([] if check_imports else ["--no-import-check"]),
               "--", *files, "-c", str(config), "--rootdir", str(tree), "--confcutdir", str(tree),
               "-o", "addopts=", "-p", "no:cacheprovider", "--continue-on-collection-errors", "-q",
               f"--junitxml={workdir / f'junit-{index}.xml'}", "-o", "junit_family=xunit2"]
    with open(log, "wb") as output:
        child = subprocess.Popen(command, cwd=tree, env=_child_environment(), stdin=subprocess.DEVNULL,
                                 stdout=output, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            phase, status, interruption = _watch(child, results, limit)
        finally:
            _kill_group(child)
    records = _read_records(results)
    return _Attempt(records, phase, status, interruption, log.read_text(encoding="utf-8", errors="replace"))


def _child_environment() -> dict[str, str]:
    """The grader's environment without PYTHON* and PYTEST_* variables (a student's PYTEST_ADDOPTS or
    PYTEST_PLUGINS), without plugin autoloading, and without user site-packages for the tests' own children."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "PYTEST_"))}
    env.update(PYTEST_DISABLE_PLUGIN_AUTOLOAD="1", PYTHONNOUSERSITE="1", PYTHONDONTWRITEBYTECODE="1")
    return env


def _watch(child: subprocess.Popen, results: Path, limit: float) -> tuple[tuple[str, str | None], int,
                                                                          Interruption | None]:
    """Follow the child's phase records until it exits or a phase overruns `limit` seconds.

    Returns (the last phase, exit status, None or why the run was cut short). The child is not reaped here, so
    its process-group id stays reserved until `_kill_group` has run.
    """
    phase, started, offset = ("collect", None), time.monotonic(), 0
    while True:
        status = _exit_status(child)
        with open(results, "a+b") as f:                     # a+: the file may not exist yet
            f.seek(offset)
            chunk = f.read()
        complete = chunk[:chunk.rfind(b"\n") + 1]           # a line is read only once it is whole
        offset += len(complete)
        for line in complete.decode("utf-8", errors="replace").splitlines():
            record = _parse(line)
            if record.get("type") == "phase":
                phase, started = (record.get("phase"), record.get("name")), time.monotonic()
        if status is not None:
            if phase[0] == "done":
                return phase, status, None
            return phase, status, Interruption("error", f"the test process exited with status {status}")
        if time.monotonic() - started > limit:
            return phase, -signal.SIGKILL, Interruption("timeout", f"did not finish within {limit:g} s")
        time.sleep(POLL_S)


def _exit_status(child: subprocess.Popen) -> int | None:
    """The child's exit status (negative: the signal that killed it) once it has exited, else None, without
    reaping it where waitid exists (Linux); elsewhere `poll` reaps it."""
    if not hasattr(os, "waitid"):
        return child.poll()
    info = os.waitid(os.P_PID, child.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT)
    if info is None:
        return None
    return info.si_status if info.si_code == os.CLD_EXITED else -info.si_status


def _kill_group(child: subprocess.Popen) -> None:
    """SIGKILL the child's process group (itself and every process its tests started that did not leave the
    group), then reap the child."""
    try:
        os.killpg(child.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    child.wait()


def _parse(line: str) -> dict:
    try:
        record = json.loads(line)
    except ValueError:
        return {}
    return record if isinstance(record, dict) else {}


def _read_records(results: Path) -> list[dict]:
    if not results.is_file():
        return []
    lines = results.read_text(encoding="utf-8", errors="replace").splitlines()
    return [r for r in (_parse(line) for line in lines) if r]
