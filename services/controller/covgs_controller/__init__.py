"""Uncalibrated visual servoing (UVS) for covgs: the controller service and the oracle.

- :mod:`covgs_controller.uvs`: the maths (Jacobian probing, Broyden, control law, phases);
  pure numpy, no zenoh.
- :mod:`covgs_controller.scaling`: how the error's mixed units are made comparable.
- :mod:`covgs_controller.metrics`: trial success from simulator ground truth (pure).
- :mod:`covgs_controller.service`: the controller on the bus (``covgs controller``).
- :mod:`covgs_controller.oracle`: GeometricError from ``sim/truth`` (``python -m covgs_controller.oracle``).
- :mod:`covgs_controller.trials`: ``covgs eval trials``.
"""
