"""Baselines of the paper's Table III: trajectory replay and behaviour cloning.

Pure parts (no zenoh): :mod:`covgs_baselines.tracking` (the joint-space tracking law, the
recorded trajectory and the two policies), :mod:`covgs_baselines.bc` (the CNN, data
preparation, training). The bus process around them is :mod:`covgs_baselines.service`.
"""

__all__ = ["tracking"]
