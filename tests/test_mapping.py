"""The two mappers and the vocab-tree baseline on the bundled sample scene: the global mapper
(after COLMAP's view-graph calibration, on a snapshot) registers the scene and leaves the
user's database as it was; reconstruct takes it; the vocabulary tree that
scripts/build_vocab_tree.py writes is one pycolmap.match_vocabtree matches with."""

from __future__ import annotations

import logging
import subprocess
import sys

import pycolmap
import pytest

from _helpers import (
    REPO,
    SAMPLE_SCENE,
    as_learned_descriptors,
    copy_database,
    options,
    read_table_dump,
    staged_leftovers,
)
from colmap_multimatch import match_database
from colmap_multimatch.cli import main
from colmap_multimatch.mapping import find_cameras_without_focal_prior, global_mapping
from colmap_multimatch.reconstruct import reconstruct
from colmap_multimatch.vocab_tree import build_vocab_tree


@pytest.fixture(scope="module")
def matched_box(box_features_db, tmp_path_factory):
    """The sample scene matched by our matcher (once per module)."""
    path = copy_database(box_features_db, tmp_path_factory.mktemp("matched") / "database.db")
    match_database(path, options(num_threads=2))
    return path


def _models(folder):
    return [pycolmap.Reconstruction(str(p)) for p in sorted(folder.iterdir()) if p.is_dir()]


def test_global_mapper_registers_the_scene_and_only_reads_the_database(matched_box, tmp_path,
                                                                       capsys):
    database = copy_database(matched_box, tmp_path / "database.db")
    before = read_table_dump(database)
    output = tmp_path / "sparse"
    code = main(["mapper", "--database_path", str(database), "--image_path",
                 str(SAMPLE_SCENE / "images"), "--output_path", str(output), "--mapper",
                 "global", "--no_progress"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    models = _models(output)
    assert [p.name for p in sorted(output.iterdir())] == [str(i) for i in range(len(models))]
    best = max(m.num_reg_images() for m in models)
    assert best >= 9
    assert f"{best}/10 images registered" in captured.out
    # The calibration wrote to a snapshot: the user's rows are as they were, nothing is left
    # beside the database.
    assert read_table_dump(database) == before
    assert staged_leftovers(tmp_path) == []


def test_global_mapping_calibrates_on_request_or_for_cameras_without_a_focal_prior(
        matched_box, tmp_path, caplog):
    database = copy_database(matched_box, tmp_path / "database.db")
    assert find_cameras_without_focal_prior(database) == [1]  # PNG renders: no EXIF focal length
    with caplog.at_level(logging.INFO, logger="colmap_multimatch.mapping"):
        _, summaries, _ = global_mapping(database, SAMPLE_SCENE / "images", tmp_path / "d",
                                         progress=False)
    assert "view-graph calibration" not in caplog.text  # off by default
    assert summaries and summaries[0].num_registered_images >= 9
    for calibrate in (True, None):  # always; where a camera has no prior
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="colmap_multimatch.mapping"):
            _, summaries, _ = global_mapping(database, SAMPLE_SCENE / "images",
                                             tmp_path / f"c{calibrate}", calibrate=calibrate,
                                             progress=False)
        assert "view-graph calibration" in caplog.text
        assert summaries and summaries[0].num_registered_images >= 9

    with pycolmap.Database.open(str(database)) as db:
        camera = db.read_camera(1)
        camera.has_prior_focal_length = True
        db.update_camera(camera)
    assert find_cameras_without_focal_prior(database) == []
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="colmap_multimatch.mapping"):
        global_mapping(database, SAMPLE_SCENE / "images", tmp_path / "b", calibrate=None,
                       progress=False)
    assert "view-graph calibration" not in caplog.text


def test_reconstruct_with_the_global_mapper(box_scene, tmp_path):
    workspace = tmp_path / "workspace"
    report = reconstruct(box_scene / "images", workspace, options=options(),
                         ground_truth=box_scene / "gt_colmap", mapper="global")
    assert report.options["mapper"] == "global"
    assert report.models and report.models[0]["num_registered_images"] >= 9
    assert max(m.num_reg_images() for m in _models(workspace / "sparse")) == \
        report.models[0]["num_registered_images"]
    assert report.auc[5] > 50.0
    assert sorted(p.name for p in workspace.iterdir()) == ["database.db", "report.json",
                                                           "sparse", "state.json"]


def test_an_unknown_mapper_is_a_usage_error(matched_box, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["mapper", "--database_path", str(matched_box), "--image_path",
              str(SAMPLE_SCENE / "images"), "--output_path", str(tmp_path / "s"), "--mapper",
              "hierarchical"])
    assert exit_info.value.code == 2
    assert "invalid choice: 'hierarchical'" in capsys.readouterr().err


def test_the_built_tree_is_one_match_vocabtree_retrieves_pairs_with(box_features_db, tmp_path):
    tree = tmp_path / "trees" / "tree.bin"
    result = subprocess.run([sys.executable, str(REPO / "scripts" / "build_vocab_tree.py"),
                             str(box_features_db), "--output", str(tree),
                             "--num_visual_words", "64"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "64 visual words from" in result.stdout and "of 10 images" in result.stdout
    assert sorted(p.name for p in tree.parent.iterdir()) == ["tree.bin"]  # no partial file
    index = pycolmap.VisualIndex.read(str(tree))
    assert index.num_visual_words() == 64 and index.desc_dim() == 128

    database = copy_database(box_features_db, tmp_path / "database.db")
    pairing = pycolmap.VocabTreePairingOptions()
    pairing.vocab_tree_path = str(tree)
    pairing.num_images = 3
    pycolmap.match_vocabtree(str(database), pairing_options=pairing)
    with pycolmap.Database.open(str(database)) as db:
        matched = db.num_matched_image_pairs()
        verified = sum(1 for g in db.read_two_view_geometries()[1] if g.config >= 2)
    # 3 retrieved images per image: at most 10 * 3 pairs, fewer than the 45 of all pairs
    assert 0 < matched <= 30
    assert verified > 0


def test_a_tree_needs_enough_sift_descriptors(box_features_db, tmp_path):
    with pytest.raises(ValueError, match="cannot train 10000000 visual words"):
        build_vocab_tree([box_features_db], tmp_path / "tree.bin", num_visual_words=10_000_000)
    learned = copy_database(box_features_db, tmp_path / "learned.db")
    as_learned_descriptors(learned)
    with pytest.raises(ValueError, match="built from 128-D SIFT rows"):
        build_vocab_tree([learned], tmp_path / "tree.bin", num_visual_words=16)
    assert not (tmp_path / "tree.bin").exists()
    result = subprocess.run([sys.executable, str(REPO / "scripts" / "build_vocab_tree.py"),
                             str(tmp_path / "missing.db"), "--output", str(tmp_path / "t.bin")],
                            capture_output=True, text=True)
    assert result.returncode == 1
    assert result.stderr.strip().count("\n") == 0 and "does not exist" in result.stderr


def _mapping_from_flags(*flags) -> dict:
    """cli.mapping_from_args of a mapper command line with ``flags``."""
    from colmap_multimatch.cli import build_parser, mapping_from_args

    return mapping_from_args(build_parser().parse_args(
        ["mapper", "--database_path", "db", "--image_path", "i", "--output_path", "o", *flags]))


def test_global_mapper_flags_reach_pycolmaps_options():
    mapping = _mapping_from_flags("--mapper", "global", "--view_graph_calibration", "0",
                                  "--GlobalMapper.ba_num_iterations", "1",
                                  "--GlobalMapper.min_num_matches", "30",
                                  "--GlobalMapper.skip_retriangulation")
    assert mapping["calibrate"] is False
    options = mapping["options"]
    assert options.mapper.ba_num_iterations == 1 and options.mapper.skip_retriangulation
    assert options.min_num_matches == 30
    assert options.random_seed == 0  # seeded by default, as the matcher is
    default = _mapping_from_flags("--mapper", "global")
    assert default["calibrate"] is False and default["options"].mapper.ba_num_iterations == 3
    assert default["options"].mapper.track_required_tracks_per_view == 50


def test_incremental_mapper_flags_and_the_distortion_bound():
    """--Mapper.NAME sets the incremental mapper's options over this package's defaults
    (seeded, mapping.MAX_EXTRA_PARAM); the global mapper's retriangulation takes the same
    bound (--GlobalMapper.retriangulation.NAME)."""
    from colmap_multimatch.mapping import MAX_EXTRA_PARAM

    incremental = _mapping_from_flags()["options"]
    assert isinstance(incremental, pycolmap.IncrementalPipelineOptions)
    assert (incremental.random_seed, incremental.max_extra_param) == (0, MAX_EXTRA_PARAM)
    incremental = _mapping_from_flags("--Mapper.max_extra_param", "1",
                                      "--Mapper.min_model_size", "3",
                                      "--Mapper.multiple_models", "0")["options"]
    assert (incremental.max_extra_param, incremental.min_model_size,
            incremental.multiple_models) == (1.0, 3, False)
    chosen = _mapping_from_flags("--mapper", "global")
    assert isinstance(chosen["options"], pycolmap.GlobalPipelineOptions)
    assert chosen["options"].mapper.retriangulation.max_extra_param == MAX_EXTRA_PARAM
    assert chosen["calibrate"] is False
    chosen = _mapping_from_flags("--mapper", "global",
                                 "--GlobalMapper.retriangulation.max_extra_param", "2")
    assert chosen["options"].mapper.retriangulation.max_extra_param == 2.0
