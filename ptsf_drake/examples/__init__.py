"""Examples that wire the library into Drake's own systems.

- :mod:`~ptsf_drake.examples.teleop`: Drake's
  ``DifferentialInverseKinematicsSystem`` follows an end-effector pose, its
  velocity goes through the :class:`~ptsf_drake.velocity_filter.VelocitySafetyFilter`,
  is integrated and followed by the plant's own PD actuators
  (``python -m ptsf_drake.examples.teleop``).
"""
