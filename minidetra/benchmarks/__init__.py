"""Benchmarks (not timed tests): parameters, time per scene and peak memory of minidetra's pieces on this
machine. Each module has `bench_*` functions that measure and return figures and a `print_report` (or
`format_rows`) that prints them; `__main__.py` holds the one command line, `python -m minidetra bench`, and
`timing.py` the one timer."""
