"""Checkers of the notebooks' exercises: one module per notebook (`nb00` ... `nb10` and `nb13`), each with a
`check_exercise_<n>` per exercise that a notebook's check cell calls."""
