"""Estimators: EKF-CA, EKF-FS (Mallat et al. 2021) and the factor-graph smoothers.

All share the interface in :mod:`gaitsam.estimators.base`; build one by name with
:func:`gaitsam.estimators.registry.make_estimator`.
"""
