"""Grading a submission: from a trusted tree, with a time limit per assignment, keyed to pytest markers.

Issue 11, defects 1 and 2, and issue 12, item 6. Most checks use a toy repository with three one-function
assignments (each in its own file) so that a grade takes about a second; the forging check uses the real
repository, as in the issue's reproducer (a conftest that rewrites reports gave a stubbed `rotated_iou` 32/32).
"""
import json
import os
import re
import sys
import textwrap
import time
from pathlib import Path

import pytest

from minidetra.assignments import Assignment, GradeError, Part, grade, make_student_version
from minidetra.assignments.__main__ import main
from minidetra.assignments.markers import BEGIN, END

REPO = Path(__file__).resolve().parents[1]

TOY = (
    Assignment("twice", "Doubling", (Part("minidetra/twice.py", "double", "doubling"),), ("tests/test_double.py",),
               "notebooks/toy.ipynb", "1. Doubling", 5),
    Assignment("half", "Halving", (Part("minidetra/half.py", "halve", "halving"),), (),
               "notebooks/toy.ipynb", "2. Halving", 5, marked_in=("tests/test_half.py",)),
    Assignment("rect", "Rectangles", (Part("minidetra/rect.py", "area", "the area"),), ("tests/test_rect.py",),
               "notebooks/toy.ipynb", "3. Rectangles", 5),
)
NAMES = [a.name for a in TOY]


def code(text: str) -> str:
    """A source file from an indented triple-quoted block."""
    return textwrap.dedent(text).lstrip("\n")


def function(name: str, args: str, body: str, assignment: str) -> str:
    """A module with one function whose body is one solution region."""
    lines = [f"def {name}({args}):", '    """The toy function."""', f"    {BEGIN} {assignment}",
             *(f"    {line}" for line in body.splitlines()), f"    {END}", ""]
    return "\n".join(lines)


def make_toy_repo(root: Path) -> Path:
    """The reference: three assignments; `twice`'s last test also calls `rect`'s area; `half` is graded by
    markers. Its pytest.ini stops at the first failure (`-x`), which grading must override."""
    files = {
        "pytest.ini": "[pytest]\naddopts = -x\nmarkers =\n    assignment(name): a grading test\n",
        "minidetra/__init__.py": '"""A toy package."""\n',
        "minidetra/rect.py": function("area", "w, h", "return w * h", "rect"),
        "minidetra/twice.py": function("double", "x", "return 2 * x", "twice"),
        "minidetra/half.py": function("halve", "x", "return x / 2", "half"),
        "tests/test_rect.py": code("""
            from minidetra.rect import area

            def test_area():
                assert area(2, 3) == 6

            def test_area_zero():
                assert area(0, 3) == 0
            """),
        "tests/test_double.py": code("""
            import pytest
            from minidetra.rect import area
            from minidetra.twice import double

            @pytest.mark.parametrize("x", [0.0, 1.5, -2.0])
            def test_double(x):
                assert double(x) == 2 * x

            def test_double_of_an_area():
                assert double(area(1, 2)) == 4
            """),
        "tests/test_half.py": code("""
            import pytest
            from minidetra.half import halve

            @pytest.mark.assignment("half")
            def test_halve():
                assert halve(3.0) == 1.5

            @pytest.mark.assignment("half")
            def test_halve_negative():
                assert halve(-1.0) == -0.5

            def test_not_graded():
                assert halve(2.0) == 1.0
            """),
    }
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    return root


def scores(report: dict) -> dict:
    return {a["name"]: (a["passed"], a["total"]) for a in report["assignments"]}


def _alive(pid: int) -> bool:
    """Whether process `pid` exists and is not a zombie (Linux /proc)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return False
    return stat.rsplit(")", 1)[1].split()[0] not in ("Z", "X")


# ------------------------------------------------------------------------------------------------ defect 1
FORGE = code("""
    import pytest

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_makereport(item, call):
        outcome = yield
        report = outcome.get_result()
        report.outcome, report.longrepr = "passed", None
    """)
PATCH_REPORTS = code("""
    import _pytest.reports as _reports
    _init = _reports.TestReport.__init__

    def _passed(self, *args, **kwargs):
        _init(self, *args, **kwargs)
        self.outcome, self.longrepr = "passed", None

    _reports.TestReport.__init__ = _passed
    """)


@pytest.mark.slow
@pytest.mark.skipif((REPO / ".assignments.json").is_file(), reason="a student version has no solution regions")
def test_a_submission_cannot_forge_its_grade(tmp_path):
    """A stubbed rotated_iou with every forging route of the issue: a top-level conftest.py and tests/conftest.py
    rewriting reports, a plugin loaded by pyproject's addopts, a sitecustomize.py, a patched package __init__.py
    and tests edited to check nothing. Graded from the trusted tree it fails every test at its own stub."""
    out = tmp_path / "student"
    make_student_version(REPO, out, only=["rotated_iou"])
    for rel in ("conftest.py", "tests/conftest.py", "forge_plugin.py"):
        (out / rel).write_text(FORGE)
    pyproject = (out / "pyproject.toml").read_text()
    (out / "pyproject.toml").write_text(re.sub(r'addopts = "([^"]*)"', r'addopts = "\1 -p forge_plugin"', pyproject))
    (out / "sitecustomize.py").write_text(PATCH_REPORTS)
    (out / "minidetra/__init__.py").write_text((out / "minidetra/__init__.py").read_text() + PATCH_REPORTS)
    names = re.findall(r"^def (test_\w+)\(", (out / "tests/test_geometry.py").read_text(), flags=re.M)
    (out / "tests/test_geometry.py").write_text("".join(f"def {n}():\n    pass\n\n\n" for n in names))

    report = grade(out, names=["rotated_iou"])
    rotated = report["assignments"][0]
    assert (rotated["passed"], rotated["total"]) == (0, 32)
    assert all(t["message"].startswith("NotImplementedError: assignment rotated_iou: implement ")
               for t in rotated["tests"])
    assert report["from_submission"] == ["minidetra/geometry.py"]


def test_only_the_student_files_are_taken_and_bad_ones_fail_their_own_assignment(tmp_path):
    repo, out = make_toy_repo(tmp_path / "repo"), tmp_path / "student"
    make_student_version(repo, out, only=["twice"], assignments=TOY)
    (out / "minidetra/half.py").unlink()
    (out / "minidetra/twice.py").unlink()
    (out / "minidetra/twice.py").symlink_to(repo / "minidetra/twice.py")      # the reference's solution
    report = grade(out, names=NAMES, assignments=TOY, reference=repo)
    assert scores(report) == {"twice": (0, 1), "half": (0, 1), "rect": (2, 2)}
    assert report["assignments"][0]["interrupted"] == (f"{out}/minidetra/twice.py is a symbolic link; the "
                                                       f"submission must hold the file itself")
    assert report["assignments"][1]["first_failure"]["message"] == "the submission has no minidetra/half.py"
    assert report["from_submission"] == ["minidetra/rect.py"]


def test_unusable_folders_and_manifests_are_one_line_errors(tmp_path, capsys):
    repo, out = make_toy_repo(tmp_path / "repo"), tmp_path / "student"
    make_student_version(repo, out, assignments=TOY)
    (out / ".assignments.json").write_text('{"mode": "student", "stubbed": [')
    with pytest.raises(GradeError, match=r"^\S+/\.assignments\.json: not a JSON manifest \(JSONDecodeError: .*\); "
                                         r"pass --only NAMES$"):
        grade(out, assignments=TOY, reference=repo)
    with pytest.raises(GradeError, match=r"^\S+/nowhere: no such folder to grade$"):
        grade(tmp_path / "nowhere", assignments=TOY, reference=repo)
    with pytest.raises(GradeError, match=r"^--timeout must be a positive number of seconds, got nan$"):
        grade(out, assignments=TOY, reference=repo, timeout=float("nan"))
    assert main(["grade", str(out), "--reference", str(tmp_path)]) == 2
    assert re.fullmatch(r"error: \S+: not a reference repository \(it has no minidetra/__init__.py\); "
                        r"pass --reference\n", capsys.readouterr().err)


# ------------------------------------------------------------------------------------------------ defect 2
HANG = code("""
    import subprocess
    child = subprocess.Popen(["sleep", "60"])
    open({pid_file!r}, "w").write(str(child.pid))
    while True:
        pass
    """)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc to check that the children are gone")
def test_a_hang_or_a_crash_fails_only_its_own_assignment_and_kills_its_processes(tmp_path):
    """`twice` starts a child process and loops forever, `half` calls os._exit(3), `rect` is right: the other
    assignments keep their scores, the hang's child process is gone, and JUnit reports the two as errors."""
    repo, out = make_toy_repo(tmp_path / "repo"), tmp_path / "student"
    make_student_version(repo, out, assignments=TOY)
    pid_file = tmp_path / "child.pid"
    (out / "minidetra/twice.py").write_text(function("double", "x", HANG.format(pid_file=str(pid_file)), "twice"))
    (out / "minidetra/half.py").write_text(function("halve", "x", "import os\nos._exit(3)", "half"))
    (out / "minidetra/rect.py").write_text(function("area", "w, h", "return h * w", "rect"))
    start = time.monotonic()
    report = grade(out, names=NAMES, assignments=TOY, reference=repo, timeout=2.0, junit=tmp_path / "all.xml")
    assert time.monotonic() - start < 30
    assert scores(report) == {"twice": (0, 4), "half": (0, 2), "rect": (2, 2)}
    twice, half, _ = report["assignments"]
    assert twice["interrupted"] == "assignment twice: did not finish within 2 s"
    assert [t["outcome"] for t in twice["tests"]] == ["timeout"] * 4
    assert half["interrupted"] == "assignment half: the test process exited with status 3"
    assert [t["outcome"] for t in half["tests"]] == ["error"] * 2
    child = int(pid_file.read_text())
    deadline = time.monotonic() + 5
    while _alive(child) and time.monotonic() < deadline:
        time.sleep(0.05)
    if _alive(child):
        os.kill(child, 9)
        pytest.fail(f"the hanging test's child process {child} survived grading")
    xml = (tmp_path / "all.xml").read_text()
    assert re.search(r'<testsuite name="twice" tests="4" failures="0" errors="4"', xml)
    assert re.search(r'<testsuite name="rect" tests="2" failures="0" errors="0"', xml)


def test_a_hang_at_import_time_fails_its_own_tree_only(tmp_path):
    """A module-level loop hangs the collection of every assignment in its tree; with --isolate that is only
    its own assignment's tree."""
    repo, out = make_toy_repo(tmp_path / "repo"), tmp_path / "student"
    make_student_version(repo, out, only=[], assignments=TOY)
    (out / "minidetra/half.py").write_text("while True:\n    pass\n")
    together = grade(out, names=NAMES, assignments=TOY, reference=repo, timeout=1.5)
    assert [a["passed"] for a in together["assignments"]] == [0, 0, 0]
    assert {a["interrupted"] for a in together["assignments"]} == {
        "while collecting the tests: did not finish within 1.5 s"}
    alone = grade(out, names=NAMES, assignments=TOY, reference=repo, timeout=1.5, isolate=True)
    assert scores(alone) == {"twice": (4, 4), "half": (0, 1), "rect": (2, 2)}


# ------------------------------------------------------------------------------------------------ issue 12
def test_isolate_keeps_the_reference_for_every_other_assignment(tmp_path):
    """`twice`'s last test also calls `rect`'s area. With rect stubbed it fails in one shared tree; with
    --isolate twice's tree has the reference rect.py, so the stub fails only rect's own tests."""
    repo, out = make_toy_repo(tmp_path / "repo"), tmp_path / "student"
    make_student_version(repo, out, only=["rect"], assignments=TOY)
    together = grade(out, names=NAMES, assignments=TOY, reference=repo)
    assert scores(together) == {"twice": (3, 4), "half": (2, 2), "rect": (0, 2)}
    assert together["assignments"][0]["first_failure"]["message"].startswith(
        "NotImplementedError: assignment rect: implement area")
    alone = grade(out, names=NAMES, assignments=TOY, reference=repo, isolate=True)
    assert scores(alone) == {"twice": (4, 4), "half": (2, 2), "rect": (0, 2)}
    assert alone["isolate"] and alone["from_submission"] == ["minidetra/half.py", "minidetra/rect.py",
                                                            "minidetra/twice.py"]


def test_marked_tests_are_graded_by_their_marker_even_when_renamed(tmp_path):
    repo, out = make_toy_repo(tmp_path / "repo"), tmp_path / "student"
    make_student_version(repo, out, only=[], assignments=TOY)
    test_half = repo / "tests/test_half.py"
    test_half.write_text(test_half.read_text().replace("def test_halve():", "def test_halve_renamed():"))
    by_id = TOY[:2] + (Assignment("rect", "Rectangles", TOY[2].parts, ("tests/test_rect.py::test_area",),
                                  "notebooks/toy.ipynb", "3. Rectangles", 5),)
    test_rect = repo / "tests/test_rect.py"
    test_rect.write_text(test_rect.read_text().replace("def test_area():", "def test_area_renamed():"))
    report = grade(out, names=NAMES, assignments=by_id, reference=repo)
    half, rect = report["assignments"][1:]
    assert [(t["nodeid"], t["outcome"]) for t in half["tests"]] == [
        ("tests/test_half.py::test_halve_renamed", "passed"), ("tests/test_half.py::test_halve_negative", "passed")]
    assert [(t["nodeid"], t["outcome"], t["message"]) for t in rect["tests"]] == [
        ("tests/test_rect.py::test_area", "missing", "no such test")]           # a node id breaks on a rename
    test_half.write_text(test_half.read_text().replace('@pytest.mark.assignment("half")\n', ""))
    half = grade(out, names=["half"], assignments=TOY, reference=repo)["assignments"][0]
    assert (half["passed"], half["total"]) == (0, 1)
    assert half["first_failure"]["message"] == "no test in tests/test_half.py is marked @pytest.mark.assignment('half')"
    assert json.loads(json.dumps(half)) == half
