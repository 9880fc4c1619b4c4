"""Method-comparison studies: every (session, method) pair on Dask, resumable, and the paper's tables.

- :mod:`~gaitsam.study.spec`: the study TOML (sessions or a simulator sweep, methods, metrics);
- :mod:`~gaitsam.study.runner`: the Dask engine (LocalCluster or ``tcp://`` scheduler), skip and resume;
- :mod:`~gaitsam.study.tables`: Tables I–III over all sessions as CSV, Markdown and LaTeX.
"""

from gaitsam.study.runner import Pair, StudyOutcome, connect, evaluate_on_cluster, read_ledger, run_study
from gaitsam.study.spec import MethodSpec, StudyError, StudySpec, SweepSpec, load_study
from gaitsam.study.tables import Table, study_tables, write_tables

__all__ = [
    "MethodSpec",
    "Pair",
    "StudyError",
    "StudyOutcome",
    "StudySpec",
    "SweepSpec",
    "Table",
    "connect",
    "evaluate_on_cluster",
    "load_study",
    "read_ledger",
    "run_study",
    "study_tables",
    "write_tables",
]
