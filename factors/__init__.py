"""Custom GTSAM factors of gaitsam, importable as ``gaitsam.factors``.

Each factor is a pure error function over the model and GTSAM types that returns
the error and fills Jacobians when asked, wrapped as a ``gtsam.CustomFactor`` or
replaced by a built-in C++ factor where one fits (DESIGN.md, "The factor graph").
"""
