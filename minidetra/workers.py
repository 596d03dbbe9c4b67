"""Jobs in worker processes, results in job order (this module needs no torch).

* `ordered_map`: many short jobs in a pool, with a progress bar -- `generate-data --workers`, `convert-av2 --workers`.
* `run_each`: few long jobs, each in a process of its own, that a Ctrl-C or SIGTERM stops cleanly -- `ablate --jobs`.
"""
from __future__ import annotations

import sys
from typing import Callable, Sequence


def ordered_map(fn: Callable, jobs: Sequence, workers: int, desc: str, progress: bool = True) -> list:
    """[fn(job) for job in jobs], in `workers` spawned processes when workers > 1 (fn must be importable at top
    level); the bar goes to stderr."""
    from tqdm import tqdm

    results = []
    with tqdm(total=len(jobs), desc=desc, unit="scene", file=sys.stderr, disable=not progress) as bar:
        if workers == 1:
            outputs = map(fn, jobs)
            pool = None
        else:
            import multiprocessing
            pool = multiprocessing.get_context("spawn").Pool(workers)
            outputs = pool.imap(fn, jobs)                # imap keeps the order of the jobs
        try:
            for out in outputs:
                results.append(out)
                bar.update()
        finally:
            if pool is not None:
                pool.terminate()
    return results


def run_each(fn: Callable, jobs: Sequence, workers: int, name: Callable[[object], str] = str,
             on_result: Callable[[object], None] | None = None, resume_hint: str = "") -> list:
    """[fn(job) for job in jobs], each job in a spawned process of its own, at most `workers` at once (for few,
    long jobs such as the ablation's trainings; fn must be importable at top level). `on_result` sees each result
    as it arrives; the list keeps the order of the jobs.

    A stop request to this process (Ctrl-C or SIGTERM) starts no new job and is passed on to the running ones as
    SIGTERM: a job that handles it (`minidetra.train` ends its step and saves it) ends cleanly. When they have
    ended, `Interrupted` says what was kept (with `resume_hint`). A second Ctrl-C kills the running jobs at once.
    A job that fails stops the others the same way; its error is raised here, as one line naming the job.
    (A Pool cannot do this: on its way out it sends every worker SIGTERM and then waits for it, and a worker
    whose training took SIGTERM as "stop after this step" went on to wait for its next job: the pool hung.)
    """
    import multiprocessing
    import queue as queue_module
    import signal
    import threading

    from minidetra.errors import Interrupted, MinidetraError

    ctx = multiprocessing.get_context("spawn")
    messages = ctx.Queue()
    todo, running, results = list(enumerate(jobs)), {}, {}
    stop: str | None = None                              # None, "interrupt" or "failure"
    failure = ""

    def ask_to_stop(why: str) -> None:
        nonlocal stop
        stop = stop or why
        for process in running.values():
            process.terminate()                          # SIGTERM: a training saves and ends between two steps

    def take(index: int, kind: str, value: object) -> None:
        """One job's message from `_run_one`: kind "done" (value: its result), "interrupted" or "failed" (value:
        the one-line error)."""
        nonlocal failure
        if index not in running:                         # already counted as ended without a result
            return
        running.pop(index).join()
        if kind == "done":
            results[index] = value
            if on_result is not None:
                on_result(value)
        elif kind == "interrupted" or stop == "interrupt":
            ask_to_stop("interrupt")
        else:
            failure = failure or f"{name(jobs[index])}: {value}"
            ask_to_stop("failure")

    def receive(timeout: float) -> None:
        try:
            while True:
                take(*messages.get(timeout=timeout))
                timeout = 0.01
        except queue_module.Empty:
            pass

    on_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, signal.default_int_handler) if on_main_thread else None
    try:
        while (todo and stop is None) or running:
            try:
                while todo and stop is None and len(running) < workers:
                    index, job = todo.pop(0)
                    running[index] = ctx.Process(target=_run_one, args=(fn, index, job, messages))
                    running[index].start()
                receive(0.5)
                for index, process in list(running.items()):
                    if process.exitcode is not None:     # ended: its message, if it sent one, is in the pipe
                        receive(5.0)
                    if index in running and process.exitcode is not None:
                        take(index, "failed", f"ended without a result (exit status {process.exitcode})")
            except KeyboardInterrupt:
                if stop == "interrupt":                  # the second Ctrl-C: at once
                    for process in running.values():
                        process.kill()
                        process.join()
                    running.clear()
                    raise Interrupted(f"stopped at once; {len(results)} of {len(jobs)} jobs finished "
                                      f"(the running ones lost their steps since their last checkpoint)") from None
                ask_to_stop("interrupt")
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    if stop == "failure":
        raise MinidetraError(failure)
    if stop == "interrupt":
        raise Interrupted(f"interrupted; {len(results)} of {len(jobs)} jobs finished, the running ones saved "
                          f"their last step{'; ' + resume_hint if resume_hint else ''}")
    return [results[i] for i in range(len(jobs))]


def _run_one(fn: Callable, index: int, job: object, messages) -> None:
    """One job of `run_each`, in its own process: (index, kind, result or one-line error) goes back to the parent
    (`run_each.take`)."""
    import signal
    import traceback

    from minidetra.errors import Interrupted, MinidetraError

    signal.signal(signal.SIGINT, signal.SIG_IGN)         # Ctrl-C is the parent's to pass on (as SIGTERM)
    try:
        message = (index, "done", fn(job))
    except Interrupted as err:
        message = (index, "interrupted", str(err))
    except MinidetraError as err:
        message = (index, "failed", str(err))
    except BaseException as err:                         # a bug: its traceback for the terminal, one line back
        traceback.print_exc()
        message = (index, "failed", f"{type(err).__name__}: {err}")
    messages.put(message)
