"""Old function names that keep working, with a DeprecationWarning, after a rename.

One table of every rename, by the module that defines the function; a package that
re-exports a module's functions (``REEXPORTS``) resolves their old names too.
"""

from __future__ import annotations

import warnings

#: Module -> {old name: new name} of the functions renamed to verbs.
RENAMED: dict[str, dict[str, str]] = {
    "colmap_multimatch.benchmarking": {
        "cross_scene_pairs": "count_cross_scene_pairs",
        "first_runs_line": "format_first_runs",
        "image_names": "map_image_ids_to_names",
        "matcher_command": "build_matcher_command",
        "matches_digest": "digest_matches",
        "mixed_collection": "build_mixed_collection",
        "output_file": "parse_output_file",
        "paired_ratio": "compute_paired_ratio",
        "scene_vocab_tree": "build_scene_vocab_tree",
        "stage_seconds": "parse_stage_seconds",
        "timed_process": "time_process",
        "vocabtree_num_images": "parse_vocabtree_num_images",
    },
    "colmap_multimatch.cluster": {
        "num_workers": "count_workers",
    },
    "colmap_multimatch.database.reading": {
        "descriptor_rows": "to_descriptor_rows",
        "existing_matches": "count_existing_matches",
        "image_ids_and_names": "read_image_ids_and_names",
        "image_names": "read_image_names",
        "verified_image_pairs": "read_verified_image_pairs",
    },
    "colmap_multimatch.database.staging": {
        "images_fingerprint": "fingerprint_images",
        "staged_copy": "make_staged_copy",
    },
    "colmap_multimatch.evaluate": {
        "best_model_auc": "compute_best_model_auc",
        "collection_scores": "score_collection",
        "component_labels": "label_components",
        "fundamental_from_ground_truth": "compute_ground_truth_fundamental",
        "pairwise_match_accuracy": "measure_pairwise_match_accuracy",
        "pose_auc": "compute_pose_auc",
        "relative_pose_errors": "measure_relative_pose_errors",
        "symmetric_epipolar_distance": "measure_symmetric_epipolar_distance",
        "track_accuracy": "measure_track_accuracy",
        "track_consistency": "measure_track_consistency",
        "track_epipolar_errors": "measure_track_epipolar_errors",
    },
    "colmap_multimatch.game.dynamics": {
        "gaussian_payoff": "compute_gaussian_payoff",
        "replicator_batch": "run_replicator_batch",
        "replicator_dynamics": "run_replicator_dynamics",
    },
    "colmap_multimatch.game.selection": {
        "hypothesis_distances": "compute_hypothesis_distances",
        "knn_radius_order": "order_by_knn_radius",
        "one_per_image": "keep_one_per_image",
        "ratio_matrix": "compute_ratio_matrix",
        "selection_hypotheses": "make_selection_hypotheses",
    },
    "colmap_multimatch.game.validation": {
        "multi_feature_variance": "compute_multi_feature_variance",
        "validation_partners": "find_validation_partners",
    },
    "colmap_multimatch.geometry": {
        "epipolar_error": "measure_epipolar_error",
        "epipolar_gate": "build_epipolar_gate",
        "feature_points": "gather_feature_points",
        "in_sorted": "is_in_sorted",
        "nearest_per_image": "find_nearest_per_image",
        "pair_epipolar_distance": "measure_pair_epipolar_distance",
        "pair_row": "find_pair_row",
        "putative_matches": "find_putative_matches",
    },
    "colmap_multimatch.guided": {
        "band_error": "measure_band_error",
        "band_index": "index_band",
        "guided_batch": "match_guided_batch",
        "guided_matches": "match_guided",
        "guided_pairs": "match_guided_pairs",
        "nearest_in_band": "find_nearest_in_band",
        "strongest_geometry_pairs": "select_strongest_geometry_pairs",
    },
    "colmap_multimatch.mapping": {
        "cameras_without_focal_prior": "find_cameras_without_focal_prior",
        "default_global_options": "make_default_global_options",
        "folder_of": "find_folder",
        "kept_models": "select_kept_models",
        "view_graph_components": "find_view_graph_components",
    },
    "colmap_multimatch.merging": {
        "edges_between_tracks": "find_edges_between_tracks",
        "ratio_test_edges": "filter_ratio_test_edges",
    },
    "colmap_multimatch.neighbors": {
        "cell_groups": "group_cells",
        "index_dtype": "choose_index_dtype",
        "inverted_lists": "build_inverted_lists",
        "ivf_graph": "build_ivf_graph",
        "knn_graph": "build_knn_graph",
        "pair_distances": "compute_pair_distances",
        "thread_limit": "limit_threads",
        "unit_distance2": "compute_unit_distance2",
    },
    "colmap_multimatch.options": {
        "preset_conflicts": "check_preset_conflicts",
    },
    "colmap_multimatch.quickmatch": {
        "density": "estimate_density",
        "density_rank": "rank_by_density",
        "gated_tree": "build_gated_tree",
    },
    "colmap_multimatch.reconstruct": {
        "matcher_record": "record_matcher",
    },
    "colmap_multimatch.synthetic": {
        "match_precision_recall": "measure_match_precision_recall",
        "pair_recall": "measure_pair_recall",
    },
    "colmap_multimatch.tracks": {
        "disjoint_labels": "make_disjoint_labels",
        "length_histogram": "histogram_track_lengths",
        "match_components": "label_match_components",
        "merged_labels": "merge_labels",
        "strongest_pairs": "select_strongest_pairs",
        "top_pairs_per_image": "select_top_pairs_per_image",
        "track_feature_pairs": "list_track_feature_pairs",
        "track_lengths": "count_track_lengths",
        "twin_groups": "group_twins",
        "written_tracks": "recover_written_tracks",
    },
    "colmap_multimatch.union_find": {
        "clusters_of_labels": "group_by_labels",
        "consistent_clusters": "find_consistent_clusters",
        "gate_arrays": "unpack_gate_arrays",
        "track_labels": "label_tracks",
        "view_graph_reach": "compute_view_graph_reach",
    },
    "colmap_multimatch.workspace": {
        "features_stale": "explain_stale_features",
        "image_records": "record_images",
        "matches_stale": "explain_stale_matches",
    },
}

#: Package -> the modules whose functions it re-exports.
REEXPORTS: dict[str, tuple[str, ...]] = {
    "colmap_multimatch.database": ("colmap_multimatch.database.reading",
                                   "colmap_multimatch.database.staging"),
    "colmap_multimatch.game": ("colmap_multimatch.game.dynamics",
                               "colmap_multimatch.game.selection",
                               "colmap_multimatch.game.validation",
                               "colmap_multimatch.tracks"),
}


def renamed_in(module: str, namespace: dict) -> dict[str, str]:
    """{old name: new name} that resolve in ``module`` (whose globals are ``namespace``)."""
    renamed = dict(RENAMED.get(module, {}))
    for source in REEXPORTS.get(module, ()):
        renamed.update({old: new for old, new in RENAMED.get(source, {}).items()
                        if new in namespace})
    return renamed


def deprecated_aliases(namespace: dict):
    """A module ``__getattr__`` (PEP 562) that resolves each old name of the module's
    renames to the function of the new name, with a DeprecationWarning."""
    module = namespace["__name__"]

    def __getattr__(name: str):
        new = renamed_in(module, namespace).get(name)
        if new is None:
            raise AttributeError(f"module {module!r} has no attribute {name!r}")
        warnings.warn(f"{module}.{name} is renamed {new}; the old name will be removed",
                      DeprecationWarning, stacklevel=2)
        return namespace[new]

    return __getattr__
