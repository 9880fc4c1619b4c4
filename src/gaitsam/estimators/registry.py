"""Estimators by name: the one table the CLI, the demo and studies use.

Entries are imported lazily so that a missing optional estimator does not break
the others.  ``config`` is the config dataclass of the estimator, ``preset`` an
optional named TOML in ``gaitsam/configs``.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from gaitsam.config import typed_overrides
from gaitsam.estimators.base import ConfigError, Estimator, load_config


@dataclass(frozen=True)
class EstimatorEntry:
    module: str
    estimator: str
    config: str
    preset: str | None = None
    description: str = ""


ESTIMATORS: dict[str, EstimatorEntry] = {
    "ekf-ca": EstimatorEntry(
        "gaitsam.estimators.ekf_ca",
        "EkfCa",
        "EkfCaConfig",
        None,
        "paper's EKF with the constant-acceleration model (Eq. 3-5, 8)",
    ),
    "ekf-fs": EstimatorEntry(
        "gaitsam.estimators.ekf_fs",
        "EkfFs",
        "EkfFsConfig",
        None,
        "paper's EKF with the Fourier-series model (Eq. 6-7)",
    ),
    "batch": EstimatorEntry(
        "gaitsam.estimators.smoother",
        "BatchSmoother",
        "SmootherConfig",
        "batch",
        "factor-graph batch smoother (Levenberg-Marquardt), offline",
    ),
    "batch-fast": EstimatorEntry(
        "gaitsam.estimators.smoother",
        "BatchSmoother",
        "SmootherConfig",
        "batch-fast",
        "batch smoother without marginal covariances or camera refinement (a quick look)",
    ),
    "fg-ca": EstimatorEntry(
        "gaitsam.estimators.smoother",
        "BatchSmoother",
        "SmootherConfig",
        "fg-ca",
        "batch smoother with the motion prior (smoother form of EKF-CA)",
    ),
    "fg-fs": EstimatorEntry(
        "gaitsam.estimators.smoother",
        "BatchSmoother",
        "SmootherConfig",
        "fg-fs",
        "batch smoother with Fourier periodicity (smoother form of EKF-FS)",
    ),
    "isam2": EstimatorEntry(
        "gaitsam.estimators.incremental",
        "Isam2Smoother",
        "SmootherConfig",
        "isam2",
        "online incremental smoother (iSAM2 over the whole history)",
    ),
    "fixed-lag": EstimatorEntry(
        "gaitsam.estimators.incremental",
        "FixedLagSmoother",
        "SmootherConfig",
        "fixed-lag",
        "online fixed-lag smoother (IncrementalFixedLagSmoother), bounded cost",
    ),
    "opensim-ik": EstimatorEntry(
        "gaitsam.estimators.opensim_ik",
        "OpenSimIk",
        "OpenSimIkConfig",
        None,
        "OpenSim's per-frame inverse kinematics on the bracelet markers (peer; needs gaitsam[opensim])",
    ),
}


def available_methods() -> list[str]:
    """Names whose module imports on this installation."""
    out = []
    for name, entry in ESTIMATORS.items():
        try:
            module = importlib.import_module(entry.module)
        except ModuleNotFoundError:
            continue
        if hasattr(module, entry.estimator):
            out.append(name)
    return out


def _module(method: str) -> Any:
    if method not in ESTIMATORS:
        raise ConfigError(f"unknown method {method!r}; choose one of {sorted(ESTIMATORS)}")
    try:
        return importlib.import_module(ESTIMATORS[method].module)
    except ModuleNotFoundError as e:
        raise ConfigError(f"method {method!r} is not available in this installation ({e})") from None


def config_class(method: str) -> type:
    """The config dataclass of estimator ``method``."""
    return getattr(_module(method), ESTIMATORS[method].config)


def method_overrides(method: str, overrides: dict[str, Any] | None, *, source: str | None = None) -> dict[str, Any]:
    """``overrides`` typed by the fields of ``method``'s config (``--set`` text or TOML values).

    What runs, provenance and input keys use, e.g. ``{"imu.enabled": "no"}`` typed on the
    command line → ``{"imu.enabled": False}``; an unknown field or ill-typed value is a
    :class:`ConfigError` naming it.
    """
    return typed_overrides(config_class(method), overrides, source=source)


def make_config(method: str, config: str | Path | None = None, overrides: dict[str, Any] | None = None) -> Any:
    """The config of ``method`` from its named preset (when no ``config`` file is given), a TOML file, overrides."""
    entry = ESTIMATORS.get(method)
    config_cls = config_class(method)
    if entry.preset is not None and config is None:
        preset = resources.files("gaitsam") / "configs" / f"{entry.preset}.toml"
        with resources.as_file(preset) as preset_path:
            return load_config(config_cls, preset_path, overrides)
    return load_config(config_cls, config, overrides)


def make_estimator(method: str, config: str | Path | None = None, overrides: dict[str, Any] | None = None) -> Estimator:
    """Build the estimator ``method`` with an optional TOML config and overrides."""
    module = _module(method)
    cfg = make_config(method, config, overrides)
    estimator = getattr(module, ESTIMATORS[method].estimator)(cfg)
    estimator.name = method
    return estimator
