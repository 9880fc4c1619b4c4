"""The smoothers' TOML config: an [online] table reaches the online settings."""

from __future__ import annotations

import pytest

from gaitsam.estimators.base import ConfigError
from gaitsam.estimators.registry import make_estimator


def test_online_table_sets_the_online_settings(tmp_path):
    path = tmp_path / "fixed_lag.toml"
    path.write_text("lag_s = 1.5\n\n[online]\nsmoothed_lag_s = 0.3\n")
    estimator = make_estimator("fixed-lag", config=path)
    assert estimator.config.lag_s == 1.5
    assert estimator.settings.smoothed_lag_s == pytest.approx(0.3)


def test_a_typo_in_the_online_table_is_refused(tmp_path):
    path = tmp_path / "typo.toml"
    path.write_text("[online]\nsmoothed_lagg_s = 0.3\n")
    with pytest.raises(ConfigError, match="smoothed_lagg_s"):
        make_estimator("isam2", config=path)
