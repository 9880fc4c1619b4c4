"""Calibration: the paper's two procedures (Sec. II.B) turned into recorded-data steps.

Per unit, without the subject:

- :mod:`~gaitsam.calibration.static` — static-interval detection;
- :mod:`~gaitsam.calibration.imu_intrinsics` — accelerometer and gyroscope
  misalignment, scale and bias (Tedaldi, Pretto & Menegatti, ICRA 2014);
- :mod:`~gaitsam.calibration.unit_alignment` — IMU-to-central-marker rotation and
  IMU–camera time offset from angular velocities;
- :mod:`~gaitsam.calibration.bracelet` — side-marker transforms (paper Eq. 2,
  Söderkvist & Wedin 1993).

Per subject:

- :mod:`~gaitsam.calibration.anatomy` — landmarks pin-pointed with the wand to joint
  centres (Bell 1989 / Harrington 2007), segment frames and lengths, and each unit's
  pose on its segment, written as a :class:`gaitsam.subject.Subject`.

Every step reports its own quality figures and refuses data that cannot support it
with a :class:`CalibrationError` that says what to record instead.
"""


class CalibrationError(ValueError):
    """Data that cannot support a calibration step; the message says what to do."""
