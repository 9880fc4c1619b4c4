"""Package discovery that pyproject.toml cannot express on its own.

The library lives in ``src/gaitsam`` while the custom GTSAM factors live in the
top-level ``factors/`` folder (docs/architecture.md, "Layout") and are installed as
``gaitsam.factors``, and the shipped ``data/`` folder as ``gaitsam/data`` in a wheel
(:mod:`gaitsam.resources` finds either).  ``find_packages`` cannot see those
mappings, so they are appended here; everything else is declared in pyproject.toml.
"""

from setuptools import find_packages, setup

setup(packages=[*find_packages("src"), "gaitsam.factors", "gaitsam.data"])
