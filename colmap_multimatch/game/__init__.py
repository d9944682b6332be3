"""The game-theoretic multi-image matcher.

L. Cosmo, A. Albarelli, F. Bergamasco, A. Torsello, E. Rodola, D. Cremers, "A Game-Theoretical
Approach for Joint Matching of Multiple Feature throughout Unordered Images":

- replicator dynamics (Eq. 1), one batched engine for thousands of small games;
- the multi-feature selection game (section III-A): a query descriptor, hypotheses = the
  features of every image closest to it, payoff Eq. 2 (Gaussian of descriptor distance, zero
  between features of one image); the support of the evolved population is a multi-feature
  with at most one feature per image (Theorem 1);
- the multi-feature validation game (section III-B): hypotheses = multi-features, payoff
  Eq. 5 from the multi-feature variance of Eq. 4, computed as in Eq. 3 and 6-8.

Choices where the paper is silent or does not scale (README, "game"):

- Descriptor distances are between L2-normalised descriptors (SIFT rows / 512), in [0, sqrt 2].
- "SIFT distance [19]" (Lowe) is read, by default (``payoff="ratio"``), as Lowe's distance
  ratio: the Gaussian of Eq. 2 is taken of r(f, g) = d(f, g) / (distance from f to the
  nearest feature of g's image other than g), the larger of both directions, from the k-NN
  graph. A fixed-width Gaussian of the distance itself (``payoff="distance"``, Eq. 2 as
  printed) cannot tell a distinctive wide-baseline match from clutter at the same distance.
- Hypotheses of a query come from the k-NN graph: among the query's k nearest descriptors,
  the closest ceil(p K_i) of each image i, capped at ``max_hypotheses_per_image``.
- A game starts with ``query_share`` of its population on the query (the barycentre with 0):
  the ESS found is then the query's own multi-feature, not the most coherent clique anywhere
  among its hypotheses.
- An ESS is a clique, so one game gives a short track where the views of a point are far
  apart; features stay hypotheses after joining a multi-feature, and surviving multi-features
  that share a feature are joined into one track under the one-feature-per-image rule
  (``merge_overlapping``), or, without it, a shared feature stays in the stronger one.
- Descriptors alone cannot tell a point from its repetition elsewhere in the scene: by
  default (``epipolar_gate``) the fundamental matrix of every image pair is estimated first
  (RANSAC on the mutual ratio-test matches read off the k-NN graph, colmap_multimatch.geometry)
  and the selection payoff is zero between features off each other's epipolar line and
  between images without a geometry. A multi-feature then agrees in appearance and in every
  pairwise epipolar constraint; the selection bounds can be loose (Lowe ratio 1.0).
- Exact ties between two features of one image are no ESS (the dynamics keep their ratio
  forever); the support keeps, per image, the feature with the largest share (ties: lower
  index), which is what any perturbation breaking the tie would select.
- The validation game is played in many small games: each multi-feature against
  ``validation_neighbors`` partners drawn at random among those sharing at least
  ``min_shared_images`` images with it; it survives if it is in the support of its own game.
  ``validation_neighbors=0`` plays the paper's single global game.
- Eq. 3 uses the scale in units of the focal length (S / f), so that cameras of different
  focal length agree; the variance of Eq. 8 is taken relative to the squared mean distance
  (scale-free) unless ``relative_variance`` is off.

The package: :mod:`.dynamics` (replicator dynamics, payoffs), :mod:`.selection` (the
selection games), :mod:`.validation` (the validation game); the track labels the games'
multi-features become are made in :mod:`colmap_multimatch.tracks`.
"""

from .._deprecation import deprecated_aliases
from ..tracks import labels_to_members, make_disjoint_labels, merge_labels
from .dynamics import GameResult, compute_gaussian_payoff, run_replicator_dynamics
from .selection import (
    compute_ratio_matrix,
    keep_one_per_image,
    make_selection_hypotheses,
    order_by_knn_radius,
    play_selection_games,
    select_multi_features,
)
from .validation import (
    compute_multi_feature_variance,
    find_validation_partners,
    members_to_table,
    validate_multi_features,
)

__all__ = ["GameResult", "compute_gaussian_payoff", "compute_multi_feature_variance",
           "compute_ratio_matrix", "find_validation_partners", "keep_one_per_image",
           "labels_to_members", "make_disjoint_labels", "make_selection_hypotheses",
           "members_to_table", "merge_labels", "order_by_knn_radius", "play_selection_games",
           "run_replicator_dynamics", "select_multi_features", "validate_multi_features"]


__getattr__ = deprecated_aliases(globals())
