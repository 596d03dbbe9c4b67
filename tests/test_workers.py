"""minidetra.workers.run_each: few long jobs in processes of their own, stopped cleanly (Ctrl-C, SIGTERM)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import worker_jobs
from minidetra.errors import MinidetraError
from minidetra.workers import run_each

TESTS = Path(__file__).parent
REPO = TESTS.parent


def test_results_come_back_in_job_order_and_each_as_it_arrives():
    seen = []
    assert run_each(worker_jobs.square, [3, 1, 2], 2, on_result=seen.append) == [9, 1, 4]
    assert sorted(seen) == [1, 4, 9]


def test_a_failed_job_is_one_line_naming_it():
    with pytest.raises(MinidetraError, match=r"^job 2: two is not allowed$"):
        run_each(worker_jobs.refuse_two, [1, 2, 3], 1, name=lambda x: f"job {x}")


def _as_in_a_terminal() -> None:
    """preexec_fn of the children below: SIGINT back to its default. A shell starts a background job (`cmd &`
    without job control, as a CI script may run this suite) with SIGINT ignored, children inherit that, and a
    Python started with SIGINT ignored never raises KeyboardInterrupt: the Ctrl-C these tests send would be lost."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _wait_for(paths: list[Path], timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while not all(p.exists() for p in paths):
        assert time.monotonic() < deadline, f"not started: {[p for p in paths if not p.exists()]}"
        time.sleep(0.05)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_stop_request_reaches_the_running_jobs_which_save_and_end(tmp_path, sig):
    """Ctrl-C or SIGTERM to the parent: the two running jobs get SIGTERM, save, end; the third never starts;
    the parent says so and exits 130 (no job left running, nothing hung)."""
    script = textwrap.dedent(f"""
        import sys
        sys.path[:0] = [{str(TESTS)!r}, {str(REPO)!r}]
        import worker_jobs
        from minidetra.errors import Interrupted
        from minidetra.workers import run_each
        try:
            run_each(worker_jobs.work_until_asked_to_stop, [{str(tmp_path / 'a')!r}, {str(tmp_path / 'b')!r},
                     {str(tmp_path / 'c')!r}], 2, resume_hint="run it again")
        except Interrupted as err:
            print(err, file=sys.stderr)
            sys.exit(130)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=_as_in_a_terminal)
    try:
        _wait_for([tmp_path / "a.started", tmp_path / "b.started"])
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1] == ("interrupted; 0 of 3 jobs finished, the running ones saved their "
                                            "last step; run it again")
    assert (tmp_path / "a.saved").read_text() == "step 7\n" and (tmp_path / "b.saved").is_file()
    assert not (tmp_path / "c.started").exists()


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.mark.slow
def test_ctrl_c_to_a_parallel_ablation_stops_its_trainings_and_exits(tmp_path):
    """`ablate --jobs 2` and SIGINT to its main process (a `kill -INT`, or Ctrl-C where only it sees the key):
    both trainings stop between two steps and it exits 130 with one line. (With a Pool it hung: the pool sent its
    workers SIGTERM, which their trainings took as "stop after this step", and then waited for them for ever.)"""
    out = tmp_path / "ablate"
    proc = subprocess.Popen([sys.executable, "-m", "minidetra", "ablate", "--out", str(out), "--steps", "5000",
                             "--jobs", "2", "--variants", "full", "one_block"], cwd=REPO, stderr=subprocess.PIPE,
                            text=True, start_new_session=True, preexec_fn=_as_in_a_terminal)
    try:
        _wait_for([out / v / "seed0" / "log.jsonl" for v in ("full", "one_block")], timeout=240)   # training
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1] == ("interrupted; 0 of 2 jobs finished, the running ones saved their last "
                                            "step; run the same command again to go on from there")
    deadline = time.monotonic() + 20                     # no training left running (the resource tracker
    while _group_alive(proc.pid):                        # multiprocessing starts ends a moment later)
        assert time.monotonic() < deadline, "a process of the ablation is still running"
        time.sleep(0.1)
    for variant in ("full", "one_block"):
        assert (out / variant / "seed0" / "last.pt").is_file()
