"""The child process that reads C3D files with ezc3d for :func:`gaitsam.io.c3d.read_c3d`.

ezc3d is C++: a corrupted parameter section can crash it (SIGSEGV) or make it loop,
and that must never take gaitsam down with it.  So gaitsam reads C3D files here, in
a child process started once and reused (``python -m gaitsam.io.c3d_child IN OUT``,
``IN``/``OUT`` the file descriptors of two pipes): each request is a path, each
answer the parts of the file gaitsam uses as plain picklable data, or the error
ezc3d raised.  The parent restarts the child after a crash or a timeout.
"""

from __future__ import annotations

import sys
from multiprocessing.connection import Connection
from typing import Any


def read(path: str) -> dict[str, Any]:
    """The header, parameters and data of one C3D file, as plain data (numpy arrays, lists, numbers)."""
    import ezc3d
    import numpy as np

    c3d = ezc3d.c3d(path)
    parameters = {
        group: {name: {"value": param.get("value")} for name, param in params.items() if isinstance(param, dict)}
        for group, params in c3d["parameters"].items()
        if isinstance(params, dict)
    }
    header = {
        "points": {k: c3d["header"]["points"][k] for k in ("frame_rate", "first_frame", "last_frame", "size")},
        "analogs": {k: c3d["header"]["analogs"][k] for k in ("frame_rate", "size")},
    }
    return {
        "parameters": parameters,
        "header": header,
        "data": {
            "points": np.asarray(c3d["data"]["points"], dtype=float),
            "analogs": np.asarray(c3d["data"]["analogs"], dtype=float),
        },
    }


def serve(requests: Connection, answers: Connection) -> None:
    """Answer read requests until the parent closes its end."""
    while True:
        try:
            path = requests.recv()
        except (EOFError, OSError):
            return
        try:
            answers.send({"ok": read(path)})
        except Exception as e:  # ezc3d's errors (RuntimeError, ValueError...): sent back as text
            answers.send({"error": f"{type(e).__name__}: {e}"})


if __name__ == "__main__":  # pragma: no cover (run as the child process)
    serve(Connection(int(sys.argv[1]), writable=False), Connection(int(sys.argv[2]), readable=False))
