"""Optical motion capture: marker trials in gaitsam's world frame and the same-model reference.

The stage of the data flow that turns a lab's skin-marker trajectories (C3D or TRC, as a
stereophotogrammetric system records them) into the 18-DoF model's kinematics, beside
:mod:`gaitsam.vision` (which turns camera images into VIMU marker poses).  The simulator
uses it to drive sessions with real motion (:mod:`gaitsam.sim.from_markers`), and to judge
their estimates against multibody kinematics optimisation on the same model, as the paper
judged its own.

Modules
-------
marker_sets
    Marker-set tables (Plug-in-Gait, CGM, the OpenSim example set; a lab's own in TOML):
    landmarks, markers per segment, where each VIMU sits.
trial
    Reading, gap handling, orientation to R0 (a frame travelling with an overground walker)
    and low-pass filtering (:func:`load_mocap_trial`).
kinematics
    Scaling the model and placing its virtual markers (:func:`calibrate_marker_model`), then
    the weighted least-squares fit per frame (:class:`MultibodyKinematics`).
"""
