"""Marginal covariances of q from a linearised window, through its Bayes tree.

One multifrontal elimination of the window, then the covariances are recovered
top-down through the Bayes tree in covariance form: each clique's joint covariance
follows from its conditional and its separator's covariance, which the parent clique
already holds.  Every clique is visited once, so the cost is about that of two
eliminations, linear in the window, and the marginals are exact.
"""

from __future__ import annotations

import gtsam
import numpy as np

from gaitsam.factors import keys


def q_marginal_covariances(
    linear: gtsam.GaussianFactorGraph, k0: int, k1: int, ordering: gtsam.Ordering | None = None
) -> np.ndarray:
    """Marginal covariance of q_k for nodes ``[k0, k1)`` from a linearised window.

    One multifrontal elimination of the whole window (COLAMD unless ``ordering`` is
    given), then the covariances are recovered top-down through the Bayes tree in
    covariance form (:func:`bayes_tree_covariances`): each clique's joint covariance
    follows from its conditional and its separator's covariance, which the parent
    clique already holds.  Every clique is visited once, so the cost is that of
    about two eliminations and linear in the window, and the marginals are exact.
    ``gtsam.Marginals`` instead eliminates a clique-sized graph for every queried
    key (about 1 ms per node on paper2021; the earlier blocked sub-graphs of this
    function traded exactness for it and were still 2–3 times slower).
    """
    bayes_tree = linear.eliminateMultifrontal(
        ordering if ordering is not None else gtsam.Ordering.ColamdGaussianFactorGraph(linear)
    )
    zero = linear.gradientAtZero()
    dims = {key: zero.dim(key) for key in linear.keyVector()}
    wanted = [keys.Q(k) for k in range(k0, k1)]
    covariances = bayes_tree_covariances(bayes_tree, dims, wanted)
    return np.stack([covariances[key] for key in wanted])


def bayes_tree_covariances(bayes_tree: gtsam.GaussianBayesTree, dims: dict[int, int], wanted) -> dict[int, np.ndarray]:
    """Marginal covariances of the variables ``wanted`` from a Gaussian Bayes tree.

    A clique holds the conditional ``R x_F + S x_S = d`` (unit noise) of its frontal
    variables F on its separator S, so with ``G = −R⁻¹S``

        Σ_FF = R⁻¹R⁻ᵀ + G Σ_SS Gᵀ,    Σ_FS = G Σ_SS,

    and Σ_SS is a block of the parent clique's joint covariance (S ⊂ F_p ∪ S_p), the
    root's separator being empty.  Cliques are visited parent first; only those on a
    path from the root to a wanted variable are.  ``dims`` maps every key of the tree
    to its dimension.
    """
    from scipy.linalg.lapack import dtrtri

    wanted = set(wanted)
    # Cliques by their first frontal key: conditional, keys, parent.
    cliques: dict[int, tuple] = {}
    children: dict[int, list[int]] = {}
    roots: list[int] = []
    clique_of: dict[int, int] = {}
    for key in dims:
        clique = bayes_tree[key]
        conditional = clique.conditional()
        cid = conditional.firstFrontalKey()
        clique_of[key] = cid
        if cid in cliques:
            continue
        parent = None if clique.isRoot() else clique.parent().conditional().firstFrontalKey()
        cliques[cid] = (conditional, list(conditional.keys()), parent)
        if parent is None:
            roots.append(cid)
        else:
            children.setdefault(parent, []).append(cid)
    needed: set[int] = set()
    for key in wanted:
        cid = clique_of[key]
        while cid is not None and cid not in needed:
            needed.add(cid)
            cid = cliques[cid][2]
    out: dict[int, np.ndarray] = {}
    stack: list[tuple[int, np.ndarray | None]] = [(r, None) for r in roots if r in needed]
    while stack:
        cid, separator_cov = stack.pop()
        conditional, clique_keys, _ = cliques[cid]
        R = conditional.R()
        f = R.shape[0]
        R_inv, info = dtrtri(R, lower=0)
        if info != 0:
            raise np.linalg.LinAlgError(f"singular conditional in the Bayes tree (clique of key {cid})")
        offsets = np.cumsum([0] + [dims[key] for key in clique_keys])
        cov = np.empty((offsets[-1], offsets[-1]))
        if offsets[-1] > f:
            G = -(R_inv @ conditional.S())
            FS = G @ separator_cov
            cov[:f, :f] = R_inv @ R_inv.T + FS @ G.T
            cov[:f, f:] = FS
            cov[f:, :f] = FS.T
            cov[f:, f:] = separator_cov
        else:
            cov[:] = R_inv @ R_inv.T
        position = {key: i for i, key in enumerate(clique_keys)}
        for i, key in enumerate(clique_keys):
            if offsets[i] >= f:
                break
            if key in wanted:
                out[key] = cov[offsets[i] : offsets[i + 1], offsets[i] : offsets[i + 1]].copy()
        for child in children.get(cid, ()):
            if child not in needed:
                continue
            child_conditional, child_keys, _ = cliques[child]
            frontal_dim, acc, index = child_conditional.R().shape[0], 0, []
            for key in child_keys:
                if acc >= frontal_dim:
                    j = position[key]
                    index.append(np.arange(offsets[j], offsets[j + 1]))
                acc += dims[key]
            index = np.concatenate(index)
            stack.append((child, cov[np.ix_(index, index)]))
    return out
