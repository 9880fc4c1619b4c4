"""The live lab: LSL streams and cameras in, joint angles out while the subject walks (``gaitsam live``).

- :mod:`~gaitsam.live.config`: the lab config (TOML) and the session header built from it;
- :mod:`~gaitsam.live.lsl`: LSL inlets and outlets (IMU streams, frame triggers, estimates);
- :mod:`~gaitsam.live.capture`: cameras through OpenCV ``VideoCapture``, detection workers;
- :mod:`~gaitsam.live.sequencer`: measurements back in time order, late and dropped ones counted;
- :mod:`~gaitsam.live.recorder`: the raw streams appended to a session folder, crash-safe;
- :mod:`~gaitsam.live.estimation`: the one adapter to the online estimators;
- :mod:`~gaitsam.live.runner`: the live loop;
- :mod:`~gaitsam.live.view`: the browser view (skeleton and angles);
- :mod:`~gaitsam.live.replay`: a session published as LSL streams, to try it all without hardware.

The lab config and the streams are documented in ``docs/live-lab.md``.
"""
