"""The GTSAM solver behind :class:`~gaitsam.estimators.online.OnlineSmootherStream`, and its window.

iSAM2 (full history) or GTSAM's ``IncrementalFixedLagSmoother`` (a bounded window), with
the relinearisation thresholds per variable letter: q, q̇, phase and coefficients enter
only linear factors and the Python residuals that the stream linearises itself
(:mod:`gaitsam.estimators.relinearization`), so iSAM2 never relinearises them; the unit
poses, velocities, biases and calibration variables enter built-in C++ factors, which
iSAM2 relinearises at ``online.relinearize_builtin_threshold``.

The fixed-lag window is counted in stamp blocks (``online.marginalize_every_s``): every
variable of a node carries its block's end as its time, so that GTSAM marginalises whole
blocks at once rather than one node per update.
"""

from __future__ import annotations

import gtsam
import numpy as np

from gaitsam.conventions import N_DOF
from gaitsam.estimators.config import OnlineConfig, SmootherConfig

NEVER = 1e12
"""A relinearisation threshold iSAM2 never reaches."""


def make_backend(config: SmootherConfig, *, relinearize_here: bool, unanchored: bool, fixed_lag: bool):
    """An ``ISAM2`` or an ``IncrementalFixedLagSmoother`` set up from ``config.online``.

    Parameters
    ----------
    relinearize_here : bool
        The Python residuals are linearised by the stream (``online.python_factors =
        "relinearize"``); False: they are ``CustomFactor``\\ s that iSAM2 relinearises.
    unanchored : bool
        No camera will send a marker and no treadmill stance factor holds the pelvis's
        velocity: QR instead of Cholesky (nothing but the start's priors holds the pelvis,
        and Cholesky fails on that ill-conditioned system).  With the stance factor
        Cholesky solves the marker-free system to the same estimate (1e-9°) at a quarter
        of QR's cost, which is what keeps a live session without cameras near real time.
    fixed_lag : bool
        The bounded window of :func:`smoother_lag` seconds.
    """
    c = config.online
    params = gtsam.ISAM2Params()  # no keyword arguments
    thresholds = gtsam.ISAM2ThresholdMap()
    frozen = NEVER if relinearize_here else c.relinearize_threshold
    builtin = c.relinearize_builtin_threshold if relinearize_here else c.relinearize_threshold
    fourier_dim = N_DOF * (1 + 2 * config.fourier.harmonics)
    for letter, dim, threshold in (
        ("q", N_DOF, frozen),
        ("v", N_DOF, frozen),
        ("p", 2, frozen),
        ("c", fourier_dim, frozen),
        ("u", N_DOF - 6, frozen),  # the subject's mean leg posture (c1 with mean_angle.subject_mean)
        ("x", 6, builtin),
        ("w", 3, builtin),
        ("b", 6, builtin),
        ("m", 6, builtin),
        ("e", 6, builtin),
    ):
        thresholds.insert((letter, np.full(dim, threshold)))
    params.setRelinearizeThreshold(thresholds)
    params.relinearizeSkip = c.relinearize_skip
    params.enableRelinearization = c.relinearize_builtin or not relinearize_here
    if unanchored:
        params.setFactorization("QR")
    gauss_newton = gtsam.ISAM2GaussNewtonParams()
    gauss_newton.setWildfireThreshold(c.wildfire_threshold)
    params.setOptimizationParams(gauss_newton)
    if fixed_lag:
        return gtsam.IncrementalFixedLagSmoother(smoother_lag(c), params)
    return gtsam.ISAM2(params)


def block_stamp(t: float, settings: OnlineConfig) -> float:
    """The time a node at ``t`` carries in the fixed-lag window: the end of its block."""
    block = settings.marginalize_every_s
    return t if block <= 0 else (np.floor(t / block) + 1.0) * block


def smoother_lag(settings: OnlineConfig) -> float:
    """The lag handed to GTSAM: ``lag_s`` rounded up to whole stamp blocks, so that the
    window always holds at least ``lag_s`` of history."""
    block = settings.marginalize_every_s
    if block <= 0:
        return settings.lag_s
    return float(np.ceil(settings.lag_s / block - 1e-9) * block)
