"""gaitsam: gait kinematics from three visual-inertial units.

A GTSAM factor-graph smoother (batch and incremental) and the EKF-CA / EKF-FS of
Mallat et al., IEEE TNSRE 29:1300–1311, 2021, on an 18-DoF Pinocchio model of the
lower limbs, with the gait analysis (events, stride lengths, GDI, GPS) that
clinicians and researchers report.
"""

__version__ = "0.1.0"
