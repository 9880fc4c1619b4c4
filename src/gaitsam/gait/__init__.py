"""Gait analysis: events, strides, spatio-temporal parameters, cycle normalisation,
GDI, GPS, method-comparison metrics and statistics (Mallat et al. 2021, Sec. II.E).

One stage of the data flow per module:

- :mod:`~gaitsam.gait.events`: heel strikes and toe-offs (Zeni et al. 2008);
- :mod:`~gaitsam.gait.force_plate`: contacts and toe-offs from vertical force (the reference);
- :mod:`~gaitsam.gait.strides`: strides, stride/step lengths (Supakkul 2017), timing;
- :mod:`~gaitsam.gait.normalise`: resampling to 0–100 % of each stride;
- :mod:`~gaitsam.gait.variables`: joint angles → the 9 GDI/GPS kinematic variables;
- :mod:`~gaitsam.gait.gdi`: Gait Deviation Index (Schwartz & Rozumalski 2008);
- :mod:`~gaitsam.gait.gps`: Gait Profile Score / Gait Variable Scores (Baker et al. 2009);
- :mod:`~gaitsam.gait.metrics`: RMSD, CC, NRMSD, per-DoF joint errors;
- :mod:`~gaitsam.gait.statistics`: paired t-test, Pearson χ² normality, Wilcoxon;
- :mod:`~gaitsam.gait.tables`: the paper's Tables I–III as data and text;
- :mod:`~gaitsam.gait.stride_table`: tables of cycle-normalised strides (FGDI layout);
- :mod:`~gaitsam.gait.markers`: heel/toe/pelvis markers and stored events from C3D;
- :mod:`~gaitsam.gait.analysis`: one trial through the whole chain (``gaitsam gait``);
- :mod:`~gaitsam.gait.reference_checks`: the checks against real recordings.
"""
