"""The errors a user can act on: each says in one line what went wrong (and where), without a traceback.

Every such error derives from `MinidetraError`, and the command line catches them in one place
(`minidetra.cli.main`): it prints `error: <message>` on stderr and exits with status 1 -- or, for an
`Interrupted` command, prints the message as it is and exits with `Interrupted.exit_code` (130).

    MinidetraError
      DataError        minidetra/data/io.py       a data file or folder: "<file>: <problem>"
      CheckpointError  minidetra/checkpoint.py    a checkpoint that cannot be used: "<file>: <problem>"
      WriteError       minidetra/atomic.py        a file that cannot be written (full disk): "<file>: ..."
      TrainingError    minidetra/train.py         training cannot go on (non-finite loss, unusable run folder)
      UsageError       here                       a command-line value out of its range
      Interrupted      here                       Ctrl-C stopped a command; what was there before is kept
        TrainingInterrupted  minidetra/train.py   ... a training, between two steps (also a TrainingError)

This module imports nothing, so that the commands that need no torch (`check-data`, `generate-data`) can
raise and catch these errors without loading it.
"""
from __future__ import annotations


class MinidetraError(Exception):
    """A problem the user can fix; `str(err)` is one line that says what is wrong."""


class UsageError(MinidetraError):
    """A command-line value out of its range; the message names the option (e.g. "--batch-size must be >= 1")."""


class Interrupted(MinidetraError):
    """Ctrl-C or SIGTERM stopped a command; the message says what was kept."""

    exit_code = 130                       # the shell's code for "stopped by a signal"
