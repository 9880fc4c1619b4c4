"""File formats at the edges of the program: .mot/.sto, TRC, C3D, CSV, TOML.

Modules
-------
atomic
    Atomic file and folder writes used by every writer.
"""
