"""File formats at the edges of the program: .mot/.sto, TRC, C3D, CSV, TOML.

Modules
-------
atomic
    Atomic file and folder writes used by every writer.
opensim, trc, c3d, tables
    OpenSim .mot/.sto (``read_mot``, ``write_mot``, ``read_coordinates``, ``write_coordinates``), TRC
    (``read_trc``, ``write_trc``), C3D via ezc3d (``read_c3d``), and the session CSV helpers.
"""
