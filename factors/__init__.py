"""The factor families of gaitsam's factor graph, importable as ``gaitsam.factors``.

Each family is written once and reaches every solver (batch, ``isam2``,
``fixed-lag``): its typed config section (one TOML table), its variables, and its
factors at a node, between two nodes, and at the first node of a problem
(:class:`family.Family`).  A factor is a built-in C++ factor where one fits, or a
Python :class:`adapter.Residual` (keys, noise, error with analytic Jacobians) that
:mod:`adapter` turns into what the solver runs.

To add a family: write ``<name>.py`` here with a ``<Name>Config`` dataclass (validated
in ``__post_init__``, converting to SI/GTSAM noise once) and a ``<Name>Family``
subclass of :class:`family.Family`; give its residuals a Jacobian test against
:mod:`check`; add the section to ``SmootherConfig`` and one line to
``gaitsam.estimators.problem.Problem.families``.  Nothing else changes.

======================  ==========================  ==================================  ========================
family (section)        variables                   factors                             kind
======================  ==========================  ==================================  ========================
marker                  X(u, k)                     robust marker pose                  PriorFactorPose3 / Residual
bracelet                M(u, role, j)               calibration prior, random walk      PriorFactorPose3, Between
camera                  E(c, j)                     calibration prior, random walk      PriorFactorPose3, Between
imu                     X, W(u, k), B(u, j)         preintegration, bias walk and prior ImuFactor, Between, Prior
link                    q, q̇, X, W                  kinematic link (soft tissue)        Residual (batch-vectorised)
mean_angle (c1)         q_k (μ: U(0))               leg joints toward θ_M (or μ)        LinearContainerFactor
knee_limit              q_k                         knee-extension hinge                Residual
motion                  q, q̇ (k, k+1)               white noise on acceleration         LinearContainerFactor
fourier                 P(k), C(j)                  series, phase, coefficient walk     Residual, linear
stance                  W(heel, k)                  heel moves with the belt in stance  PriorFactorVector
======================  ==========================  ==================================  ========================

The key scheme is :mod:`keys`; :mod:`geometry` holds vectorised SE(3) maps and
:mod:`check` the numerical-derivative helpers of the tests.
"""

from . import adapter, check, family, geometry, keys

__all__ = ["adapter", "check", "family", "geometry", "keys"]
