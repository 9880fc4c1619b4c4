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
  With fewer than two subjects (or too few strides in the others) the shipped basis of
  healthy controls is used instead, and the table says so.

The reference is the session's truth (simulated sessions), put on the camera clock as
the estimates are (:func:`truth_times_on_camera_clock`); the gait chain is
:func:`gaitsam.gait.analysis.analyse_coordinates` for the reference and every method
alike, so the events, strides and stride kinematics are found the same way for all.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gaitsam.gait.analysis import GaitAnalysis, analyse_coordinates
from gaitsam.gait.gdi import GdiBasis, GdiError, build_gdi_basis
from gaitsam.gait.metrics import match_strides, stride_length_errors
from gaitsam.gait.raw_markers import raw_marker_gait

RAW = "raw markers"
REFERENCE = "reference"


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


@dataclass
class LosoGdi:
    """GDI of every stride, per (label, subject); ``basis`` says which basis scored them."""

    scores: dict[str, dict[str, np.ndarray]]
    basis: str
    notes: list[str]

    def subject_means(self, label: str) -> dict[str, float]:
        return {s: float(np.mean(v)) for s, v in self.scores.get(label, {}).items() if v.size}

    def strides(self, label: str) -> np.ndarray:
        values = list(self.scores.get(label, {}).values())
        return np.concatenate(values) if values else np.zeros(0)


def leave_one_subject_out_gdi(sessions: list[SubjectGait], labels: list[str]) -> LosoGdi:
    """Each subject's strides (reference and every method) scored against the reference
    strides of the other subjects (the paper's protocol)."""
    subjects = list(dict.fromkeys(s.subject for s in sessions))
    reference = {subj: [k for s in sessions if s.subject == subj for k in s.reference.kinematics] for subj in subjects}
    notes: list[str] = []
    scores: dict[str, dict[str, np.ndarray]] = {lab: {} for lab in [REFERENCE, *labels]}
    fallback: GdiBasis | None = None
    if len(subjects) < 2:
        notes.append(
            f"GDI: {len(subjects)} subject(s), so no leave-one-subject-out basis: strides are scored against the "
            "shipped basis of healthy controls"
        )
        fallback = GdiBasis.load()
    n_fallback = 0
    for subj in subjects:
        basis = fallback
        if basis is None:
            others = [k for other in subjects if other != subj for k in reference[other]]
            try:
                basis = build_gdi_basis(others, source=f"reference strides of the subjects other than {subj}")
            except (GdiError, ValueError) as e:
                notes.append(f"GDI of {subj}: {e}; scored against the shipped basis instead")
                basis = GdiBasis.load()
                n_fallback += 1
        mine = [s for s in sessions if s.subject == subj]
        groups = {REFERENCE: [k for s in mine for k in s.reference.kinematics]}
        for lab in labels:
            groups[lab] = [k for s in mine if lab in s.methods for k in s.methods[lab].kinematics]
        for lab, strides in groups.items():
            if strides:
                scores[lab][subj] = np.asarray(basis.score(strides), dtype=float)
    if fallback is not None or n_fallback == len(subjects):
        name = "the shipped basis of healthy controls"
    elif n_fallback:
        name = f"leave one subject out (the shipped basis for {n_fallback} of {len(subjects)} subjects, see below)"
    else:
        name = "leave one subject out (a basis from the reference strides of the other subjects)"
    return LosoGdi(scores, name, notes)
