"""Tracks: one label per feature, and the pairwise matches they induce.

A track is a multi-image match (a cluster C_c of QuickMatch, a multi-feature of the
game-theoretic matcher). By construction a track holds at most one feature per image and
tracks are disjoint; :func:`check_tracks` verifies it, and every track's features match
each other pairwise (condition C3 of Tron et al.).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from ._deprecation import deprecated_aliases


@dataclass(frozen=True)
class PairMatches:
    """Pairwise matches grouped by image pair.

    Attributes
    ----------
    image_pairs : (P, 2) int64
        Image indices (i1 < i2) of every pair with at least one match.
    offsets : (P + 1,) int64
        Matches of pair p are rows ``offsets[p]:offsets[p + 1]`` of ``matches``.
    matches : (M, 2) uint32
        Keypoint indices in image i1 and image i2.
    """

    image_pairs: np.ndarray
    offsets: np.ndarray
    matches: np.ndarray

    @property
    def num_pairs(self) -> int:
        return int(self.image_pairs.shape[0])

    @property
    def num_matches(self) -> int:
        return int(self.matches.shape[0])

    def subset(self, keep: np.ndarray) -> PairMatches:
        """The pairs where ``keep`` (P,) bool is True, with all their matches."""
        counts = np.diff(self.offsets)[keep]
        return PairMatches(image_pairs=self.image_pairs[keep],
                           offsets=np.r_[0, np.cumsum(counts)].astype(np.int64),
                           matches=self.matches[np.repeat(keep, np.diff(self.offsets))])

    def __iter__(self):
        for p in range(self.num_pairs):
            yield (int(self.image_pairs[p, 0]), int(self.image_pairs[p, 1]),
                   self.matches[self.offsets[p]:self.offsets[p + 1]])


def check_tracks(labels: np.ndarray, image_index: np.ndarray) -> None:
    """Raise ValueError unless every track holds at most one feature per image.

    Parameters
    ----------
    labels : (N,) int
        Track of every feature, -1 for none; labels in 0..T-1.
    image_index : (N,) int
    """
    labels = np.asarray(labels)
    image_index = np.asarray(image_index)
    if labels.shape != image_index.shape:
        raise ValueError(f"labels {labels.shape} and image_index {image_index.shape} differ")
    if labels.size == 0:
        return
    if labels.min() < -1:
        raise ValueError(f"labels must be >= -1, got {labels.min()}")
    in_track = labels >= 0
    images = image_index[in_track].astype(np.int64)
    if images.size and images.min() < 0:
        raise ValueError(f"image_index must be >= 0, got {images.min()}")
    # One int64 key per (track, image); sorted, a repeat sits next to its twin.
    key = np.sort(labels[in_track].astype(np.int64) * (int(images.max(initial=0)) + 1) + images)
    if np.any(key[1:] == key[:-1]):
        raise ValueError("a track holds two features of one image")


def count_track_lengths(labels: np.ndarray) -> np.ndarray:
    """(T,) int64: number of features in each track 0..T-1."""
    labels = np.asarray(labels)
    if labels.size == 0 or labels.max() < 0:
        return np.zeros(0, np.int64)
    return np.bincount(labels[labels >= 0], minlength=int(labels.max()) + 1).astype(np.int64)


def histogram_track_lengths(labels: np.ndarray) -> dict[int, int]:
    """{track length: number of tracks}, for lengths >= 2."""
    lengths = count_track_lengths(labels)
    values, counts = np.unique(lengths[lengths >= 2], return_counts=True)
    return {int(v): int(c) for v, c in zip(values, counts)}


def keep_tracks(labels: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Labels with only the tracks t where ``keep[t]`` (bool, one per track), renumbered
    0..T-1 in order; the others' features -1."""
    labels = np.asarray(labels)
    new_label = np.full(keep.shape[0], -1, np.int64)
    new_label[keep] = np.arange(int(keep.sum()))
    out = np.full(labels.shape[0], -1, np.int64)
    in_track = labels >= 0
    out[in_track] = new_label[labels[in_track]]
    return out


def drop_short_tracks(labels: np.ndarray, min_length: int) -> np.ndarray:
    """Labels with tracks shorter than ``min_length`` removed and the rest renumbered."""
    return keep_tracks(labels, count_track_lengths(labels) >= max(min_length, 2))


def group_twins(keypoints: np.ndarray, image_index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Features at one keypoint: the same image and the same x and y (SIFT gives a keypoint
    one descriptor per dominant orientation; a third of the shared scenes' features are such
    twins). A keypoint of scale 0 is a placeholder (features given without keypoints:
    :meth:`FeatureSet.from_arrays`), not a location, and has no twins. Returns the features
    of every group of two or more, grouped, and the groups' start offsets (G + 1,)."""
    keypoints = np.asarray(keypoints)
    image_index = np.asarray(image_index)
    located = np.flatnonzero(keypoints[:, 2] > 0) if keypoints.shape[1] > 2 \
        else np.arange(image_index.size)
    if located.size < 2:
        return np.zeros(0, np.int64), np.zeros(1, np.int64)
    order = located[np.lexsort((located, keypoints[located, 1], keypoints[located, 0],
                                image_index[located]))]
    image, x, y = image_index[order], keypoints[order, 0], keypoints[order, 1]
    same = (image[1:] == image[:-1]) & (x[1:] == x[:-1]) & (y[1:] == y[:-1])
    starts = np.flatnonzero(np.r_[True, ~same])
    sizes = np.diff(np.r_[starts, order.size])
    grouped = sizes >= 2
    members = order[np.repeat(grouped, sizes)]
    return members.astype(np.int64), np.r_[0, np.cumsum(sizes[grouped])].astype(np.int64)


def drop_twin_duplicates(labels: np.ndarray, keypoints: np.ndarray, image_index: np.ndarray,
                         min_length: int = 2) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """One observation per keypoint: where the twins of one keypoint (:func:`group_twins`)
    lie in different tracks, they observe one 3D point there, which the mapper would
    otherwise triangulate once per track from the same pixels. The twin of the longest
    of those tracks (ties: the lowest label) stays; the others leave their tracks, and
    tracks left shorter than ``min_length`` are dropped.

    Returns the labels (renumbered as :func:`drop_short_tracks`'s) and edges (a, b): each
    kept twin with every feature left of a track that gave up the other twin (the same
    point; for the caller to join under EC2 and EC3, so that only the duplicated
    observation goes)."""
    labels = np.asarray(labels, np.int64)
    members, starts = group_twins(keypoints, image_index)
    if members.size == 0:
        return drop_short_tracks(labels, min_length), (np.zeros(0, np.int64),
                                                       np.zeros(0, np.int64))
    lengths = count_track_lengths(labels)
    member_labels = labels[members]
    tracked = member_labels >= 0
    group = np.repeat(np.arange(starts.size - 1), np.diff(starts))
    # Rank of each member in its group: tracked first, longest track first, lowest label.
    length = np.full(members.size, -1, np.int64)
    length[tracked] = lengths[member_labels[tracked]]
    order = np.lexsort((member_labels, -length, group))
    first = np.r_[True, group[order][1:] != group[order][:-1]]
    leave = order[~first & tracked[order]]
    out = labels.copy()
    out[members[leave]] = -1
    keeper = np.full(starts.size - 1, -1, np.int64)
    keeper[group[order[first]]] = members[order[first]]
    pairs = np.unique(np.c_[keeper[group[leave]], labels[members[leave]]], axis=0)
    rest = np.flatnonzero(out >= 0)
    rest = rest[np.isin(out[rest], pairs[:, 1])]
    rest = rest[np.argsort(out[rest], kind="stable")]
    low = np.searchsorted(out[rest], pairs[:, 1], "left")
    count = np.searchsorted(out[rest], pairs[:, 1], "right") - low
    run = np.repeat(np.arange(pairs.shape[0]), count)  # the pair of each edge
    a = pairs[run, 0]
    b = rest[low[run] + np.arange(run.size) - (np.cumsum(count) - count)[run]]
    return drop_short_tracks(out, min_length), (a, b)


def list_track_feature_pairs(labels: np.ndarray, image_index: np.ndarray
                             ) -> tuple[np.ndarray, np.ndarray]:
    """Every pair of features inside a track, as feature indices.

    Returns
    -------
    first, second : (M,) int64
        image_index[first] <= image_index[second] (equal only where a track holds two
        features of one image).
    """
    labels = np.asarray(labels)
    image_index = np.asarray(image_index, dtype=np.int64)
    members = np.flatnonzero(labels >= 0)
    # Sort members by (track, image): each track is a contiguous, image-ordered run.
    members = members[np.lexsort((image_index[members], labels[members]))]
    run_labels = labels[members]
    starts = np.flatnonzero(np.r_[True, run_labels[1:] != run_labels[:-1]]) if members.size else \
        np.zeros(0, np.int64)
    lengths = np.diff(np.r_[starts, members.size])
    firsts, seconds = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    for length in np.unique(lengths):
        if length < 2:
            continue
        # (T, L) feature indices of all tracks of this length, images increasing along rows.
        block = members[starts[lengths == length][:, None] + np.arange(length)]
        a, b = np.triu_indices(int(length), k=1)
        firsts.append(block[:, a].ravel())
        seconds.append(block[:, b].ravel())
    return np.concatenate(firsts), np.concatenate(seconds)


def tracks_to_pair_matches(labels: np.ndarray, image_index: np.ndarray,
                           keypoint_index: np.ndarray, *, check: bool = True) -> PairMatches:
    """Every pair of features inside a track, grouped by image pair (i1 < i2).

    With ``check=False`` tracks may hold several features of one image (a pairwise
    matcher's components, for evaluation): pairs within one image are left out.

    Parameters
    ----------
    labels, image_index, keypoint_index : (N,) int
        Track, image and keypoint row of every feature.

    Returns
    -------
    PairMatches
        One entry per image pair; within a pair, matches ordered by keypoint in i1.
    """
    if check:
        check_tracks(labels, image_index)
    return feature_pairs_to_pair_matches(*list_track_feature_pairs(labels, image_index),
                                         image_index, keypoint_index)


def feature_pairs_to_pair_matches(first: np.ndarray, second: np.ndarray,
                                  image_index: np.ndarray, keypoint_index: np.ndarray, *,
                                  min_matches: int = 1) -> PairMatches:
    """Feature pairs (image_index[first] <= image_index[second]) grouped by image pair.

    Pairs within one image are left out, and image pairs with fewer than ``min_matches``
    matches (COLMAP's verification would drop them).

    Returns
    -------
    PairMatches
        One entry per image pair; within a pair, matches ordered by keypoint in i1.
    """
    image_index = np.asarray(image_index, dtype=np.int64)
    keypoint_index = np.asarray(keypoint_index, dtype=np.int64)
    keep = image_index[first] != image_index[second]
    first, second = first[keep], second[keep]
    if not first.size:
        return PairMatches(np.zeros((0, 2), np.int64), np.zeros(1, np.int64),
                           np.zeros((0, 2), np.uint32))
    img1, img2 = image_index[first], image_index[second]
    kp1, kp2 = keypoint_index[first], keypoint_index[second]
    order = np.lexsort((kp2, kp1, img2, img1))
    img1, img2, kp1, kp2 = img1[order], img2[order], kp1[order], kp2[order]
    new_pair = np.r_[True, (img1[1:] != img1[:-1]) | (img2[1:] != img2[:-1])]
    pair_starts = np.flatnonzero(new_pair)
    pair_matches = PairMatches(
        image_pairs=np.stack([img1[pair_starts], img2[pair_starts]], axis=1),
        offsets=np.r_[pair_starts, img1.size].astype(np.int64),
        matches=np.stack([kp1, kp2], axis=1).astype(np.uint32),
    )
    if min_matches > 1:
        return pair_matches.subset(np.diff(pair_matches.offsets) >= min_matches)
    return pair_matches


def select_top_pairs_per_image(image1: np.ndarray, image2: np.ndarray, weight: np.ndarray,
                               max_pairs: int) -> np.ndarray:
    """Sorted rows of the image pairs (image1[r], image2[r]) among the ``max_pairs``
    heaviest of either of their images (ties: the lower row).

    Every image keeps its heaviest pairs (min(max_pairs, its pairs) of them at least), and a
    pair one image ranks low but the other ranks high is kept for both.
    """
    rows = np.arange(len(weight), dtype=np.int64)
    images = np.concatenate([image1, image2])
    both = np.concatenate([rows, rows])
    order = np.lexsort((both, -np.concatenate([weight, weight]), images))
    images = images[order]
    rank = np.arange(images.size) - np.searchsorted(images, images, side="left")
    return np.unique(both[order][rank < max_pairs])


def select_strongest_pairs(pair_matches: PairMatches, num_images: int, max_pairs: int
                           ) -> PairMatches:
    """The image pairs each image keeps: its ``max_pairs`` with the most matches (ties: the
    lower pair), and the pairs of a maximum spanning forest of the image graph weighted by
    matches, so that every connected set of images stays connected; all pairs with
    ``max_pairs`` <= 0.

    Tracks hold one 3D point's features in every image that sees it, so a dense capture
    (an object ring of 50 images) has a track pair between nearly every two images, and
    COLMAP's verification and the mapper's correspondence graph grow with their square. A
    pair one image ranks low but the other ranks high is kept for both; a track whose pairs
    are thinned still reaches the mapper through the kept ones (it triangulates a feature
    from any registered image it has a correspondence with).
    """
    count = np.diff(pair_matches.offsets)
    num_pairs = pair_matches.num_pairs
    if max_pairs <= 0 or num_pairs == 0:
        return pair_matches
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import minimum_spanning_tree

    keep = np.zeros(num_pairs, bool)
    keep[select_top_pairs_per_image(pair_matches.image_pairs[:, 0], pair_matches.image_pairs[:, 1],
                                    count, max_pairs)] = True
    # Heaviest pairs first: weight count.max() + 1 - count > 0 (a zero weight is no edge).
    weight = (count.max() + 1 - count).astype(np.float64)
    forest = minimum_spanning_tree(coo_matrix(
        (weight, (pair_matches.image_pairs[:, 0], pair_matches.image_pairs[:, 1])),
        shape=(num_images, num_images)).tocsr()).tocoo()
    # The forest's edges as rows: image_pairs are sorted (feature_pairs_to_pair_matches).
    key = pair_matches.image_pairs[:, 0] * np.int64(num_images) + pair_matches.image_pairs[:, 1]
    lower, upper = np.minimum(forest.row, forest.col), np.maximum(forest.row, forest.col)
    keep[np.searchsorted(key, lower.astype(np.int64) * num_images + upper)] = True
    return pair_matches if keep.all() else pair_matches.subset(keep)


def label_match_components(first: np.ndarray, second: np.ndarray, num_features: int) -> np.ndarray:
    """Connected components of a match graph over features: (N,) labels 0..T-1 in order of
    each component's smallest feature, -1 for features in no match."""
    labels = np.full(num_features, -1, np.int64)
    if np.size(first) == 0 or num_features == 0:
        return labels
    _label_components(np.asarray(first, np.int64), np.asarray(second, np.int64), labels)
    return labels


@numba.njit(cache=True)
def _label_components(first, second, labels):
    """Union-find over the edges (each root the smallest feature of its set), then the
    features in an edge numbered by their set's smallest feature."""
    n = labels.size
    parent = np.arange(n)
    in_edge = np.zeros(n, np.bool_)
    for e in range(first.size):
        a, b = first[e], second[e]
        in_edge[a] = in_edge[b] = True
        while parent[a] != a:  # path halving
            parent[a] = parent[parent[a]]
            a = parent[a]
        while parent[b] != b:
            parent[b] = parent[parent[b]]
            b = parent[b]
        if a < b:
            parent[b] = a
        elif b < a:
            parent[a] = b
    label_of_root = np.full(n, -1, np.int64)
    count = 0
    for i in range(n):
        if not in_edge[i]:
            continue
        r = i
        while parent[r] != r:
            r = parent[r]
        parent[i] = r
        if label_of_root[r] < 0:
            label_of_root[r] = count
            count += 1
        labels[i] = label_of_root[r]

def recover_written_tracks(pair_matches: PairMatches, offsets: np.ndarray) -> np.ndarray:
    """Track labels as the database will hold them: connected components of the written
    matches (features row ``offsets[i] + keypoint`` of image i), -1 for unmatched features.

    Where the epipolar gate leaves a track's pair out, the track falls into the components
    its written matches still join; each lies inside one track, so none holds two features
    of one image.
    """
    offsets = np.asarray(offsets, np.int64)
    counts = np.diff(pair_matches.offsets)
    first = (np.repeat(offsets[pair_matches.image_pairs[:, 0]], counts)
             + pair_matches.matches[:, 0].astype(np.int64))
    second = (np.repeat(offsets[pair_matches.image_pairs[:, 1]], counts)
              + pair_matches.matches[:, 1].astype(np.int64))
    return label_match_components(first, second, int(offsets[-1]))


# ------------------------------------------------------- tracks from the game's multi-features


def labels_to_members(labels: np.ndarray) -> np.ndarray:
    """Track labels (N,) -> (T, L) padded member lists (-1), track t in row t."""
    labels = np.asarray(labels)
    in_track = np.flatnonzero(labels >= 0)
    if in_track.size == 0:
        return np.zeros((0, 1), np.int64)
    order = in_track[np.argsort(labels[in_track], kind="stable")]
    lab = labels[order]
    num_tracks = int(lab.max()) + 1
    starts = np.searchsorted(lab, np.arange(num_tracks + 1))
    lengths = np.diff(starts)
    members = np.full((num_tracks, int(lengths.max())), -1, np.int64)
    column = np.arange(order.size) - np.repeat(starts[:-1], lengths)
    members[lab, column] = order
    return members


def make_disjoint_labels(members: np.ndarray, strength: np.ndarray, num_features: int,
                         min_length: int = 2) -> np.ndarray:
    """Labels from possibly overlapping multi-features: a feature stays in the strongest one.

    Multi-features are taken strongest first (ties: lower row); each keeps the features no
    stronger one has taken, and becomes a track if ``min_length`` of them remain.
    """
    labels = np.full(num_features, -1, np.int64)
    order = np.lexsort((np.arange(members.shape[0]), -np.asarray(strength, np.float64)))
    next_label = 0
    for m in order:
        row = members[m]
        row = row[row >= 0]
        free = row[labels[row] < 0]
        if free.size >= min_length:
            labels[free] = next_label
            next_label += 1
    return labels


def merge_labels(members: np.ndarray, strength: np.ndarray, image_index: np.ndarray,
                 num_images: int, gate=None) -> np.ndarray:
    """Labels from possibly overlapping multi-features: overlapping ones are joined.

    Multi-features are taken strongest first (ties: lower row); each joins the tracks of its
    features, as a pairwise pipeline chains its matches into tracks, as long as the joined
    track keeps at most one feature per image (QuickMatch's EC2): a member whose union would
    put two features of one image in a track is left out of it. Two multi-features sharing a
    feature see one point, so chaining them recovers tracks longer than one game's clique.
    With a ``gate`` (:class:`~colmap_multimatch.geometry.EpipolarGate`) a union must also
    keep every pair of the joined track within its images' epipolar geometry (EC3).
    """
    from .union_find import merge_edges

    num_features = image_index.shape[0]
    if num_features == 0 or members.shape[0] == 0:
        return np.full(num_features, -1, np.int64)
    order = np.lexsort((np.arange(members.shape[0]), -np.asarray(strength, np.float64)))
    rows = members[order]
    # A star of edges per multi-feature (first member to each other), in order of strength.
    first = np.take_along_axis(rows, np.argmax(rows >= 0, axis=1)[:, None], axis=1)
    child = np.repeat(first, rows.shape[1], axis=1).ravel()
    parent = rows.ravel()
    keep = (child >= 0) & (parent >= 0) & (child != parent)
    roots, size = merge_edges(child[keep], parent[keep], image_index, num_images=num_images,
                              gate=gate)
    in_track = size[roots] >= 2
    labels = np.full(num_features, -1, np.int64)
    _, labels[in_track] = np.unique(roots[in_track], return_inverse=True)
    return labels


__getattr__ = deprecated_aliases(globals())
