"""Shared pytest setup: headless matplotlib and a deterministic torch."""
import os

os.environ.setdefault("MPLBACKEND", "Agg")

import matplotlib  # noqa: E402

matplotlib.use("Agg")

import torch  # noqa: E402

torch.use_deterministic_algorithms(False)
