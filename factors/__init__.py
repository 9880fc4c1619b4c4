"""Custom GTSAM factors of gaitsam, importable as ``gaitsam.factors``.

Each factor is a pure error function over the model and GTSAM types that returns
the error and fills Jacobians when asked, wrapped as a ``gtsam.CustomFactor`` or
replaced by a built-in C++ factor where one fits (DESIGN.md, "The factor graph").

Key scheme (:mod:`gaitsam.factors.keys`)
----------------------------------------
``Q(k)`` q_k (18), ``V(k)`` q̇_k (18), ``X(unit, k)`` the unit's **IMU-frame** pose
``w_T_imu`` (Pose3), ``W(unit, k)`` its world velocity (3), ``B(unit, j)`` its IMU
bias at bias node j (ConstantBias), ``M(unit, role)`` a bracelet transform ``v_T_m``
(Pose3), ``P(k)`` gait phase and frequency ``[φ, ω]`` (2), ``C(j)`` Fourier
coefficients at coefficient node j (18·(1+2N_H)).

Factor families
---------------
=====================  ===================================================  ==============================
family                 constructor                                          kind
=====================  ===================================================  ==============================
marker pose            :func:`marker.marker_prior_factor`                   built-in PriorFactorPose3, robust
marker + bracelet var  :func:`marker.bracelet_marker_factor` (X, M)         CustomFactor, robust
bracelet calibration   :func:`marker.bracelet_prior_factor`                 built-in PriorFactorPose3
kinematic link         :func:`kinematic.kinematic_link_factor` (q, v, X, W)  CustomFactor (Pinocchio)
IMU preintegration     :class:`imu.ImuSegments`, :func:`imu.imu_factor`     built-in ImuFactor
bias random walk       :func:`imu.bias_random_walk_factor`                  built-in BetweenFactor
mean-angle prior (c1)  :func:`priors.mean_angle_prior`                      LinearContainerFactor
motion prior (WNOA)    :func:`priors.motion_prior`                          LinearContainerFactor
knee extension limit   :func:`priors.knee_limit_factor`                     CustomFactor (hinge)
Fourier periodicity    :func:`fourier.fourier_factor` (q, v, C_j, C_j+1, P)  CustomFactor
phase / frequency      :func:`fourier.phase_factor`                         LinearContainerFactor
coefficient walk       :func:`fourier.coefficient_random_walk`              LinearContainerFactor
=====================  ===================================================  ==============================

The pure error functions (``kinematic_link_error``, ``bracelet_marker_error``,
``fourier_error``, ``knee_limit_error``) return ``(error, jacobians)`` so that an
online estimator can linearise them itself and hand iSAM2 ``JacobianFactor``s
(ENGINEERING-NOTES: Python factors inside iSAM2 receive copies of the whole Values).
:mod:`gaitsam.factors.check` holds the numerical-derivative helpers of the tests.
"""

from . import check, fourier, imu, keys, kinematic, marker, priors

__all__ = ["check", "fourier", "imu", "keys", "kinematic", "marker", "priors"]
