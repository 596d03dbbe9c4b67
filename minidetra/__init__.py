"""minidetra: a notebook-first, teachable re-implementation of DeTra (Casas, Agro et al., ECCV 2024).

DeTra detects objects and forecasts their multi-modal trajectories with one refinement transformer, instead of
a detect -> track -> forecast cascade. See README.md for the notebook map and docs/design.md for how the
modules fit together.
"""
__version__ = "0.1.0"
