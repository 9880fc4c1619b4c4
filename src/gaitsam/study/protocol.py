"""The paper's evaluation protocol over a study's sessions (Mallat et al. 2021, Sec. II.E, Tables II–III).

- **Subjects**: a session's subject is ``participant`` in its session.toml ``[session]``
  table, else the session itself (a simulated sweep draws one subject per seed).  Every per-subject
  number averages that subject's sessions.
- **Stride lengths**: per subject and side, the RMSD and NRMSD of the method's strides
  matched to the reference's (both heel strikes within
  :data:`gaitsam.gait.metrics.STRIDE_MATCH_S`), for each method and for the raw marker
  data (:func:`gaitsam.gait.raw_markers.raw_marker_gait`); Table II gives mean ± SD
  over subjects.
- **GDI, leave one subject out**: the strides of each subject, estimated by each method
  and those of the reference, are scored against a GDI basis built from the reference
  strides of all the *other* subjects (about 260 strides of 9 subjects in the paper).
  With fewer than :data:`MIN_LOSO_OTHER_SUBJECTS` other subjects (or too few strides in
  them) the shipped basis of healthy controls is used instead, below
  :data:`PAPER_LOSO_OTHER_SUBJECTS` the table warns, and its note always says how many
  subjects and strides each basis rests on.

- **Distinct simulated subjects**: a simulated sweep whose seeds all walk the preset's one
  source motion has almost no between-subject variance, so a basis from "the other subjects"
  is far narrower than the paper's and every GDI collapses.  :func:`distinct_subject_config`
  drives each seed with a different real subject's treadmill motion
  (:data:`DISTINCT_SUBJECT_MOTIONS`, Fukuchi et al. 2018, CC BY 4.0), and
  :func:`distinct_subject_of_seed` names that subject, so that seeds sharing a motion are one
  subject in the leave-one-subject-out folds.

The reference is the session's truth (simulated sessions), put on the camera clock as
the estimates are (:func:`truth_times_on_camera_clock`); the gait chain is
:func:`gaitsam.gait.analysis.analyse_coordinates` for the reference and every method
alike, so the events, strides and stride kinematics are found the same way for all.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Final

import numpy as np

from gaitsam.gait.analysis import GaitAnalysis, analyse_coordinates
from gaitsam.gait.gdi import GdiBasis, GdiError, build_gdi_basis
from gaitsam.gait.metrics import match_strides, stride_length_errors
from gaitsam.gait.raw_markers import raw_marker_gait

RAW = "raw markers"
REFERENCE = "reference"

DISTINCT_SUBJECT_MOTIONS: Final = (
    ("WBDS01", "fukuchi_treadmill/WBDS01walkT05ang.txt"),
    ("WBDS05", "fukuchi_treadmill/WBDS05walkT05ang.txt"),
    ("WBDS20", "fukuchi_treadmill/WBDS20walkT05ang.txt"),
    ("WBDS28", "fukuchi_treadmill/WBDS28walkT04ang.txt"),
    ("WBDS12", "fukuchi_treadmill/WBDS12walkT03ang.txt"),
    ("WBDS03", "fukuchi_treadmill/WBDS03walkT02ang.txt"),
)
"""(subject, cycle table) of the six distinct Fukuchi 2018 treadmill subjects shipped in
``data/motion``, nearest to comfortable speed first (T05 = 100 %, T04 = 85 %, T03 = 70 %,
T02 = 55 % of the subject's comfortable overground speed): seed ``k`` walks entry
``(k - 1) mod 6``, so seeds 1–5 are five distinct subjects."""


def distinct_subject_of_seed(seed: int) -> tuple[str, str]:
    """(subject, motion file) that drives simulated seed ``seed`` (:data:`DISTINCT_SUBJECT_MOTIONS`)."""
    return DISTINCT_SUBJECT_MOTIONS[(int(seed) - 1) % len(DISTINCT_SUBJECT_MOTIONS)]


def distinct_subject_config(sim_config: Any, seed: int) -> Any:
    """``sim_config`` (a :class:`gaitsam.sim.config.SimConfig`) with its motion source replaced by
    seed ``seed``'s distinct subject; every other setting (sensors, noise, stride time) is kept."""
    _, motion = distinct_subject_of_seed(seed)
    return replace(sim_config, motion=replace(sim_config.motion, source=motion))


@dataclass
class SubjectGait:
    """Everything the protocol needs from one session."""

    session: str
    subject: str
    reference: GaitAnalysis
    raw: GaitAnalysis | None
    methods: dict[str, GaitAnalysis] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def subject_of(session: Any) -> str:
    """The subject a session belongs to: its ``[session] participant``, else the session's name."""
    return str(session.metadata.get("participant") or session.name)


def truth_times_on_camera_clock(session: Any) -> np.ndarray:
    """The truth's times on the camera clock (:meth:`gaitsam.session.SessionTruth.times_on_camera_clock`)."""
    return session.truth.times_on_camera_clock()


def session_gait(session: Any, trajectories: dict[str, Any], *, raw: bool = True) -> SubjectGait:
    """The reference's, the raw markers' and each method's gait analysis of one session.

    ``trajectories`` maps method labels to their :class:`~gaitsam.trajectory.Trajectory`.
    The session needs a truth (the reference).
    """
    from gaitsam.model import LowerLimbModel

    truth = session.truth
    if truth is None:
        raise ValueError(f"session {session.name!r} has no truth: the protocol needs a reference")
    truth_subject = truth.subject if truth.subject is not None else session.subject
    kw = {"session": session.name, "belt_speed": session.belt_speed}
    out = SubjectGait(
        session=session.name,
        subject=subject_of(session),
        reference=analyse_coordinates(
            truth_times_on_camera_clock(session), truth.q, model=LowerLimbModel(truth_subject), **kw
        ),
        raw=None,
    )
    if raw and len(session.markers):
        try:
            out.raw = raw_marker_gait(session)
        except ValueError as e:
            out.notes.append(f"{session.name}: raw marker strides: {e}")
    model = LowerLimbModel(session.subject)
    for label, traj in trajectories.items():
        try:
            out.methods[label] = analyse_coordinates(traj.t, traj.q, model=model, **kw)
        except ValueError as e:
            out.notes.append(f"{session.name}/{label}: gait analysis: {e}")
    return out


def stride_errors(estimated: GaitAnalysis | None, reference: GaitAnalysis) -> dict[str, dict]:
    """Per side: matched-stride RMSD (cm) and NRMSD (%) of ``estimated`` against the reference."""
    out = {}
    if estimated is None:
        return out
    for side in ("r", "l"):
        est = [s for s in estimated.strides if s.side == side]
        ref = [s for s in reference.strides if s.side == side]
        pairs = match_strides(est, ref)
        entry = {"n_estimated": len(est), "n_reference": len(ref), "n_matched": len(pairs)}
        if pairs:
            e, r = np.array([(a.stride_length_m, b.stride_length_m) for a, b in pairs]).T
            entry.update(stride_length_errors(e, r))
        out[side] = entry
    return out


def per_subject_stride_errors(sessions: list[SubjectGait], label: str) -> dict[str, dict[str, dict]]:
    """subject → side → stride errors of ``label`` (a method, or :data:`RAW`), the subject's
    sessions' matched strides pooled."""
    by_subject: dict[str, dict[str, list]] = {}
    for s in sessions:
        est = s.raw if label == RAW else s.methods.get(label)
        if est is None:
            continue
        for side in ("r", "l"):
            est_side = [x for x in est.strides if x.side == side]
            ref_side = [x for x in s.reference.strides if x.side == side]
            by_subject.setdefault(s.subject, {}).setdefault(side, []).extend(match_strides(est_side, ref_side))
    out: dict[str, dict[str, dict]] = {}
    for subject, sides in by_subject.items():
        out[subject] = {}
        for side, pairs in sides.items():
            if pairs:
                e, r = np.array([(a.stride_length_m, b.stride_length_m) for a, b in pairs]).T
                out[subject][side] = {"n_matched": len(pairs), **stride_length_errors(e, r)}
    return out


MIN_LOSO_OTHER_SUBJECTS: Final = 3
"""Fewest *other* subjects a leave-one-subject-out basis is built from; below it the shipped
basis of healthy controls scores the strides (and the table says so).  Two subjects' strides
span a line of subject means, so the held-out subject's distance is measured along
directions the controls barely vary in: on the shipped real controls a held-out healthy
subject scores 118 ± 46 against 2 others, 105 ± 21 against 3 (``scripts/bench_loso_basis_size.py``)."""
PAPER_LOSO_OTHER_SUBJECTS: Final = 9
"""The paper's fold (10 subjects, about 260 strides of 9 others).  Below it the protocol still
runs but warns: on the shipped real controls (``scripts/bench_loso_basis_size.py``) a held-out
healthy subject scores 101 ± 12 against 9 others, near the controls' own 100 ± 10 (by
construction), but 103 ± 17 against 4 others: the GDI of one held-out subject is then a coarse
number, and a method's difference to the reference is scaled by the basis's own ln-distance
spread (``ln_distance_sd`` in :attr:`LosoGdi.folds`)."""


@dataclass
class LosoGdi:
    """GDI of every stride, per (label, subject); ``basis`` says which basis scored them.

    Attributes
    ----------
    scores : label → subject → (n,) GDI of each stride
    basis : str
        Which basis scored them (for the table's note).
    notes : list of str
        Fallbacks and warnings, for the table's notes.
    sides : label → subject → (n,) ``"r"`` / ``"l"`` of each stride of ``scores``
    folds : subject → what the basis that scored the subject rests on: ``n_subjects``,
        ``n_strides``, ``variance_explained``, ``ln_distance_sd`` and ``source``
    bases : subject → the :class:`~gaitsam.gait.gdi.GdiBasis` itself (feature diagnostics)
    """

    scores: dict[str, dict[str, np.ndarray]]
    basis: str
    notes: list[str]
    sides: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    folds: dict[str, dict[str, Any]] = field(default_factory=dict)
    bases: dict[str, GdiBasis] = field(default_factory=dict, repr=False)

    def subject_means(self, label: str, side: str | None = None) -> dict[str, float]:
        """subject → mean GDI of ``label``'s strides (of one side when ``side`` is ``"r"``/``"l"``)."""
        out = {}
        for subj, v in self.scores.get(label, {}).items():
            if side is not None:
                v = v[self.sides[label][subj] == side]
            if v.size:
                out[subj] = float(np.mean(v))
        return out

    def strides(self, label: str) -> np.ndarray:
        values = list(self.scores.get(label, {}).values())
        return np.concatenate(values) if values else np.zeros(0)


def _span(values: list[int]) -> str:
    lo, hi = min(values), max(values)
    return f"{lo}" if lo == hi else f"{lo}–{hi}"


def _fold(basis: GdiBasis, n_subjects: int | None) -> dict[str, Any]:
    return {
        "n_subjects": n_subjects,
        "n_strides": basis.n_controls,
        "variance_explained": basis.variance_explained,
        "ln_distance_sd": basis.ln_distance_sd,
        "source": basis.source,
    }


def leave_one_subject_out_gdi(sessions: list[SubjectGait], labels: list[str]) -> LosoGdi:
    """Each subject's strides (reference and every method) scored against the reference
    strides of the other subjects (the paper's protocol).

    With fewer than :data:`MIN_LOSO_OTHER_SUBJECTS` other subjects the shipped basis of
    healthy controls is used; with fewer than :data:`PAPER_LOSO_OTHER_SUBJECTS` a note
    warns that the basis is narrower than the paper's.  Either way the notes say how many
    subjects and strides each basis rests on.
    """
    subjects = list(dict.fromkeys(s.subject for s in sessions))
    reference = {subj: [k for s in sessions if s.subject == subj for k in s.reference.kinematics] for subj in subjects}
    notes: list[str] = []
    scores: dict[str, dict[str, np.ndarray]] = {lab: {} for lab in [REFERENCE, *labels]}
    sides: dict[str, dict[str, np.ndarray]] = {lab: {} for lab in scores}
    folds: dict[str, dict[str, Any]] = {}
    bases: dict[str, GdiBasis] = {}
    fallback: GdiBasis | None = None
    if len(subjects) - 1 < MIN_LOSO_OTHER_SUBJECTS:
        notes.append(
            f"GDI: {len(subjects)} subject(s), fewer than the {MIN_LOSO_OTHER_SUBJECTS + 1} a leave-one-subject-out "
            "basis needs: strides are scored against the shipped basis of healthy controls"
        )
        fallback = GdiBasis.load()
    n_fallback = 0
    for subj in subjects:
        basis, n_basis_subjects = fallback, None
        if basis is None:
            others = [k for other in subjects if other != subj for k in reference[other]]
            n_basis_subjects = sum(1 for other in subjects if other != subj and reference[other])
            try:
                if n_basis_subjects < MIN_LOSO_OTHER_SUBJECTS:
                    raise GdiError(
                        f"only {n_basis_subjects} other subject(s) have reference strides "
                        f"(at least {MIN_LOSO_OTHER_SUBJECTS} needed)"
                    )
                basis = build_gdi_basis(others, source=f"reference strides of the subjects other than {subj}")
            except (GdiError, ValueError) as e:
                notes.append(f"GDI of {subj}: {e}; scored against the shipped basis instead")
                basis, n_basis_subjects = GdiBasis.load(), None
                n_fallback += 1
        folds[subj] = _fold(basis, n_basis_subjects)
        bases[subj] = basis
        mine = [s for s in sessions if s.subject == subj]
        groups = {REFERENCE: [k for s in mine for k in s.reference.kinematics]}
        for lab in labels:
            groups[lab] = [k for s in mine if lab in s.methods for k in s.methods[lab].kinematics]
        for lab, strides in groups.items():
            if strides:
                scores[lab][subj] = np.asarray(basis.score(strides), dtype=float)
                sides[lab][subj] = np.array([k.side for k in strides])
    loso = [f for f in folds.values() if f["n_subjects"] is not None]
    if fallback is not None or n_fallback == len(subjects):
        name = "the shipped basis of healthy controls"
    elif n_fallback:
        name = f"leave one subject out (the shipped basis for {n_fallback} of {len(subjects)} subjects, see below)"
    else:
        name = "leave one subject out (a basis from the reference strides of the other subjects)"
    if loso:
        n_subj = [f["n_subjects"] for f in loso]
        n_str = [f["n_strides"] for f in loso]
        notes.append(
            f"GDI bases: {_span(n_subj)} other subject(s), {_span(n_str)} reference strides each "
            "(the paper: 9 subjects, about 260 strides)"
        )
        if min(n_subj) < PAPER_LOSO_OTHER_SUBJECTS:
            notes.append(
                f"GDI caution: a basis from fewer than {PAPER_LOSO_OTHER_SUBJECTS} other subjects is narrower than the "
                "paper's: a held-out healthy subject's GDI is then a coarse number (on real healthy controls 103 ± 17 "
                "against 4 others, 101 ± 12 against 9, 100 ± 10 by construction), and a method's difference to the "
                "reference scales as 10 / (the basis's ln-distance SD) per unit of ln distance"
            )
    return LosoGdi(scores, name, notes, sides, folds, bases)
