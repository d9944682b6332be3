"""The colmap-multimatch command line: colmap_multimatch.cli.main(argv) -> exit status."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pycolmap
import pytest

from _helpers import (
    SAMPLE_SCENE,
    as_sets,
    assert_written_matches_valid,
    read_raw_pairs,
    read_two_view_configs,
    sha256,
    staged_leftovers,
    verified_pairs,
)
from colmap_multimatch import (
    DaskOptions,
    ExtractionOptions,
    GameOptions,
    GeometryOptions,
    GuidedMatchingOptions,
    Method,
    MultiMatchOptions,
    NeighborBackend,
    NeighborOptions,
    QuickMatchOptions,
    RematchingOptions,
    TrackMergingOptions,
    TrackVerificationOptions,
)
from colmap_multimatch.cli import build_parser, main, options_from_dict
from colmap_multimatch.options import SECTIONS, SelectionPayoff


def executable() -> list[str]:
    script = Path(sys.executable).parent / "colmap-multimatch"
    return [str(script)] if script.exists() else [sys.executable, "-m", "colmap_multimatch.cli"]


def one_line(text: str) -> str:
    lines = text.strip().splitlines()
    assert len(lines) == 1, text
    return lines[0]


# --------------------------------------------------------------------------- real processes


def test_help_in_a_subprocess():
    result = subprocess.run(executable() + ["--help"], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    for command in ("matcher", "mapper", "reconstruct"):
        assert command in result.stdout


def test_error_exit_status_in_a_subprocess(tmp_path):
    missing = tmp_path / "absent.db"
    result = subprocess.run(executable() + ["matcher", "--database_path", str(missing),
                                            "--no_progress"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 1
    assert str(missing) in one_line(result.stderr)
    assert not missing.exists()


def test_a_finished_run_exits_at_once_with_its_output_flushed_and_nothing_left(box_db):
    """run() skips the interpreter's teardown (os._exit): the summary still reaches a pipe,
    the matches are committed, and no SQLite journal, WAL index or staged file is left."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}  # a pipe buffers
    result = subprocess.run(executable() + ["matcher", "--database_path", str(box_db),
                                            "--no_progress"],
                            capture_output=True, text=True, timeout=600, env=env)
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines()[-1].startswith("time: read "), result.stdout
    assert sorted(p.name for p in box_db.parent.iterdir()) == [box_db.name]
    database = pycolmap.Database.open(str(box_db))
    try:
        verified = verified_pairs(database)
    finally:
        database.close()
    assert verified > 0
    assert f"verified pairs: {verified}," in result.stdout
    assert_written_matches_valid(box_db)


# --------------------------------------------------------------------------- help and usage


@pytest.mark.parametrize("command", ["matcher", "mapper", "reconstruct"])
def test_command_help_exits_zero(command, capsys):
    with pytest.raises(SystemExit) as info:
        main([command, "--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert "--database_path" in out or "--image_path" in out
    if command == "matcher":
        for flag in ("--QuickMatch.rho_edge", "--QuickMatch.rho_den", "--Neighbors.backend",
                     "--overwrite", "--skip_geometric_verification",
                     "--TwoViewGeometry.min_num_inliers"):
            assert flag in out
        # Every option field has its flag.
        defaults = MultiMatchOptions()
        sections = {"Neighbors": NeighborOptions, "QuickMatch": QuickMatchOptions,
                    "Game": GameOptions, "Geometry": GeometryOptions, "Dask": DaskOptions,
                    "GuidedMatching": GuidedMatchingOptions, "TrackMerging": TrackMergingOptions,
                    "Rematching": RematchingOptions,
                    "TrackVerification": TrackVerificationOptions}
        assert {name: type(getattr(defaults, attribute)) for name, attribute
                in SECTIONS.items()} == sections
        for section, cls in sections.items():
            for f in dataclasses.fields(cls):
                assert f"--{section}.{f.name}" in out
        for f in dataclasses.fields(MultiMatchOptions):
            if f.name not in (*SECTIONS.values(), "progress"):
                assert f"--{f.name}" in out
        # One progress flag: --no_progress (the field's own --progress would be a second).
        assert "--no_progress" in out and "--progress " not in out
    if command in ("reconstruct", "compare"):
        assert "--overwrite" not in out  # it would do nothing there


def test_bad_usage_exits_two(capsys):
    with pytest.raises(SystemExit) as info:
        main(["matcher"])  # --database_path is required
    assert info.value.code == 2
    with pytest.raises(SystemExit) as info:
        main(["matcher", "--database_path", "x.db", "--Neighbors.backend", "nope"])
    assert info.value.code == 2
    assert "backend" in capsys.readouterr().err


# --------------------------------------------------------------------------- matcher + mapper


def test_matcher_then_mapper_on_the_sample_scene(box_db, tmp_path, capsys):
    code = main(["matcher", "--database_path", str(box_db), "--no_progress",
                 "--num_threads", "2"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert_written_matches_valid(box_db)
    database = pycolmap.Database.open(str(box_db))
    try:
        verified = verified_pairs(database)
        inliers = database.num_inlier_matches()
        pairs = database.num_matched_image_pairs()
        matches = database.num_matches()
        features = database.num_descriptors()
    finally:
        database.close()
    out = captured.out
    assert "images: 10 (0 without features)" in out
    assert f"features: {features}" in out
    assert f"pairs written: {pairs}, matches written: {matches}" in out
    assert f"verified pairs: {verified}, inlier matches: {inliers}" in out
    assert verified > 0

    output = tmp_path / "sparse"
    code = main(["mapper", "--database_path", str(box_db), "--image_path",
                 str(SAMPLE_SCENE / "images"), "--output_path", str(output), "--no_progress"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    models = [pycolmap.Reconstruction(str(p)) for p in output.iterdir() if p.is_dir()]
    best = max(m.num_reg_images() for m in models)
    assert best == 10
    assert f"{best}/10 images registered" in captured.out

    # A database brought into a workspace: nothing records the images it came from, so
    # reconstruct extracts again and says why; a second run then reuses everything.
    workspace = tmp_path / "workspace"
    workspace.mkdir()
    shutil.copy(box_db, workspace / "database.db")
    argv = ["reconstruct", "--image_path", str(SAMPLE_SCENE / "images"),
            "--workspace_path", str(workspace), "--ground_truth",
            str(SAMPLE_SCENE / "gt_colmap"), "--no_progress"]
    code = main(argv)
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "features made again: the workspace has no record" in captured.out
    code = main(argv)
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "reused from the workspace: features, matches" in captured.out
    assert "relative-pose AUC" in captured.out
    report = json.loads((workspace / "report.json").read_text())
    assert report["reused"] == ["features", "matches"]
    assert report["models"][0]["num_registered_images"] == 10
    assert set(report["auc"]) == {"1", "3", "5", "10"}


def test_matcher_refuses_a_matched_database_unless_overwrite(synthetic, capsys):
    path = synthetic.database_path
    argv = ["matcher", "--database_path", str(path), "--no_progress",
            "--skip_geometric_verification"]
    assert main(argv) == 0
    first = read_raw_pairs(path)
    assert first
    capsys.readouterr()

    assert main(argv) == 1
    err = one_line(capsys.readouterr().err)
    assert "--overwrite" in err and str(path) in err
    assert as_sets(read_raw_pairs(path)) == as_sets(first)  # untouched

    # With --overwrite and different options the rows are replaced by the new ones.
    assert main(argv + ["--overwrite", "--min_track_length", "5"]) == 0
    out = capsys.readouterr().out
    second = assert_written_matches_valid(path)
    total = sum(len(m) for m in second.values())
    assert total < sum(len(m) for m in first.values())
    assert f"matches written: {total}" in out
    assert staged_leftovers(path.parent) == []


def test_skip_geometric_verification_flag_and_colmap_alias(tmp_path, capsys):
    from _helpers import make_synthetic_database

    for i, flag in enumerate([["--skip_geometric_verification"],
                              ["--FeatureMatching.skip_geometric_verification", "1"]]):
        scene = make_synthetic_database(tmp_path / f"s{i}.db")
        assert main(["matcher", "--database_path", str(scene.database_path),
                     "--no_progress"] + flag) == 0
        assert "without verification" in capsys.readouterr().out
        configs = read_two_view_configs(scene.database_path)
        assert configs and set(configs.values()) == {
            int(pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED)}


def test_an_exhaustive_matcher_command_line_runs_unchanged(tmp_path, capsys, caplog):
    """COLMAP's exhaustive_matcher flags are accepted: the threads are taken, the flags that
    tune a pair-by-pair matcher are named in a warning as ignored, and the matches are those
    of a run without them."""
    from _helpers import make_synthetic_database

    plain = make_synthetic_database(tmp_path / "plain.db").database_path
    flagged = tmp_path / "flagged.db"
    shutil.copy(plain, flagged)
    assert main(["matcher", "--database_path", str(plain), "--no_progress"]) == 0
    colmap_flags = ["--FeatureMatching.use_gpu", "1", "--FeatureMatching.gpu_index", "0",
                    "--SiftMatching.max_ratio", "0.7", "--SiftMatching.cross_check", "0",
                    "--FeatureMatching.type", "SIFT_LIGHTGLUE", "--ExhaustiveMatching.block_size",
                    "20", "--SiftMatching.guided_matching", "1", "--FeatureMatching.num_threads",
                    "1", "--FeatureMatching.max_num_matches", "32768"]
    with caplog.at_level("WARNING", logger="colmap_multimatch"):
        assert main(["matcher", "--database_path", str(flagged), "--no_progress",
                     *colmap_flags]) == 0
    warning = " ".join(r.getMessage() for r in caplog.records if "ignored" in r.getMessage())
    for flag in ("--FeatureMatching.use_gpu", "--FeatureMatching.gpu_index",
                 "--SiftMatching.max_ratio", "--SiftMatching.cross_check",
                 "--FeatureMatching.type", "--ExhaustiveMatching.block_size",
                 "--FeatureMatching.guided_matching"):
        assert flag in warning, (flag, warning)
    # Given at their defaults, or ours too: not ignored.
    assert "max_num_matches" not in warning and "num_threads" not in warning
    assert as_sets(read_raw_pairs(flagged)) == as_sets(read_raw_pairs(plain))
    args = build_parser().parse_args(["matcher", "--database_path", "db",
                                      "--SiftMatching.num_threads", "3"])
    assert vars(args)["opt:num_threads"] == 3  # COLMAP 3's name of our num_threads


def test_a_bad_colmap_flag_value_is_bad_usage(capsys):
    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args(["matcher", "--database_path", "db",
                                   "--FeatureMatching.type", "NOPE"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "--FeatureMatching.type" in err and "invalid choice" in err, err


def test_missing_database(tmp_path, capsys):
    missing = tmp_path / "sub" / "missing.db"
    assert main(["matcher", "--database_path", str(missing), "--no_progress"]) == 1
    err = one_line(capsys.readouterr().err)
    assert str(missing) in err
    assert not missing.exists() and not missing.parent.exists()


@pytest.mark.parametrize("flag, value, name", [
    ("--QuickMatch.rho_den", "2", "rho_den"),
    ("--QuickMatch.rho_edge", "-1", "rho_edge"),
    ("--Neighbors.num_neighbors", "0", "num_neighbors"),
    ("--min_track_length", "1", "min_track_length"),
])
def test_bad_option_value(synthetic, capsys, flag, value, name):
    code = main(["matcher", "--database_path", str(synthetic.database_path), "--no_progress",
                 flag, value])
    assert code == 1
    err = one_line(capsys.readouterr().err)
    assert name in err
    assert read_raw_pairs(synthetic.database_path) == {}


def test_interrupt_exits_130_and_writes_nothing(synthetic, monkeypatch, capsys):
    import colmap_multimatch.database as cdb

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(cdb.staging, "write_pair", interrupted)
    code = main(["matcher", "--database_path", str(synthetic.database_path), "--no_progress"])
    assert code == 130
    assert "interrupted" in one_line(capsys.readouterr().err)
    assert read_raw_pairs(synthetic.database_path) == {}
    assert staged_leftovers(synthetic.database_path.parent) == []


def test_an_interrupt_that_surfaces_as_another_error_exits_as_interrupted(synthetic,
                                                                        monkeypatch, capsys):
    """A signal can come out as another exception (during `import pycolmap` it fails the C++
    module's initialisation: RuntimeError "Cannot import the C++ backend"); once a signal
    was received, the run reports the interrupt and its status, not an error."""
    import signal

    import colmap_multimatch.database as cdb
    from colmap_multimatch import _signals

    monkeypatch.setattr(_signals, "received_signals", [])

    def signalled_then_failed(*args, **kwargs):
        _signals.received_signals.append(signal.SIGTERM)  # what the handler records
        raise RuntimeError("Cannot import the C++ backend pycolmap._core.")

    monkeypatch.setattr(cdb.staging, "write_pair", signalled_then_failed)
    code = main(["matcher", "--database_path", str(synthetic.database_path), "--no_progress"])
    assert code == 128 + signal.SIGTERM
    assert "interrupted" in one_line(capsys.readouterr().err)
    assert read_raw_pairs(synthetic.database_path) == {}
    assert staged_leftovers(synthetic.database_path.parent) == []


def test_an_error_before_parsing_names_the_command_not_an_options_value(monkeypatch, capsys):
    import colmap_multimatch.cli as cli

    def parser_fails():  # e.g. pycolmap failing to load while the parser reads its defaults
        raise RuntimeError("no parser")

    subcommands = next(a for a in build_parser()._actions
                       if isinstance(a, argparse._SubParsersAction))
    assert tuple(subcommands.choices) == cli.COMMANDS
    monkeypatch.setattr(cli, "build_parser", parser_fails)
    code = main(["--log_level", "info", "matcher", "--database_path", "db", "--no_progress"])
    assert code == 1
    assert one_line(capsys.readouterr().err) == "colmap-multimatch matcher: error: no parser"


def test_matcher_with_progress_bars(synthetic, capsys):
    """The default (progress bars on) runs too; bars go to stderr, the summary to stdout."""
    code = main(["matcher", "--database_path", str(synthetic.database_path)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "verified pairs:" in captured.out
    assert read_raw_pairs(synthetic.database_path)


def test_mapper_without_matches_fails_cleanly(synthetic, tmp_path, capsys):
    code = main(["mapper", "--database_path", str(synthetic.database_path), "--image_path",
                 str(tmp_path), "--output_path", str(tmp_path / "out"), "--no_progress"])
    assert code == 1
    assert "two-view geometries" in one_line(capsys.readouterr().err)


# --------------------------------------------------------------------------- options_from_dict


def test_options_from_dict():
    options = options_from_dict("quickmatch", {"QuickMatch.rho_edge": "0.5",
                                               "Neighbors.backend": "exact",
                                               "Neighbors.num_neighbors": "12",
                                               "Game.payoff": "distance",
                                               "overwrite": "true", "min_track_length": 3})
    assert options.method == Method.QUICKMATCH
    assert options.quickmatch.rho_edge == 0.5
    assert options.neighbors.backend == NeighborBackend.EXACT
    assert options.neighbors.num_neighbors == 12
    assert options.game.payoff == SelectionPayoff.DISTANCE
    assert options.overwrite is True and options.min_track_length == 3
    with pytest.raises(ValueError, match="rho_den"):
        options_from_dict("quickmatch", {"QuickMatch.rho_den": 1.5})


@pytest.mark.parametrize("key", ["QuickMatch.nope", "no_such_option", "NoSuchSection.rho_edge"])
def test_options_from_dict_unknown_option(key):
    with pytest.raises(ValueError, match="unknown matcher option"):
        options_from_dict("quickmatch", {key: 1})


@pytest.mark.parametrize("script, command", [("reconstruct.py", "reconstruct"),
                                             ("compare.py", "compare")])
def test_script_wrappers_are_the_cli(script, command):
    path = Path(__file__).resolve().parents[1] / "scripts" / script
    result = subprocess.run([sys.executable, str(path), "--help"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert f"colmap-multimatch {command}" in result.stdout
    result = subprocess.run([sys.executable, str(path), "--image_path", "/nonexistent/images",
                             "--workspace_path", "/tmp/never-made"], capture_output=True, text=True)
    assert result.returncode == 1
    assert "/nonexistent/images" in result.stderr


def test_track_accuracy_script_scores_the_written_tracks(tmp_path):
    import json

    from _helpers import make_synthetic_database
    from colmap_multimatch import match_features
    from colmap_multimatch.database import read_feature_set
    from colmap_multimatch.evaluate import measure_track_accuracy

    scene = make_synthetic_database(tmp_path / "scene.db", num_frames=5, num_points3D=80, seed=2)
    truth = tmp_path / "gt"
    truth.mkdir()
    scene.reconstruction.write_text(str(truth))
    path = Path(__file__).resolve().parents[1] / "scripts" / "track_accuracy.py"
    result = subprocess.run([sys.executable, str(path), "--database", str(scene.database_path),
                             "--ground_truth", str(truth), "--method", "game",
                             "--option", "Game.sigma_a=0.6"],
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    features = read_feature_set(scene.database_path)
    options = options_from_dict("game", {"Game.sigma_a": "0.6"})
    options.progress = False
    labels = match_features(features, options)
    expected = measure_track_accuracy(labels, features.image_index, features.keypoints[:, :2],
                                      features.image_names, scene.reconstruction)
    assert report["tracks"] == expected.num_tracks > 0
    assert report["correct_matches"] == expected.num_correct_matches
    assert report["correct_track_ratio"] == round(expected.correct_track_ratio, 4) >= 0.9


def test_importing_the_package_loads_no_heavy_module():
    """Start-up: ``import colmap_multimatch`` loads neither open3d, matplotlib, pycolmap nor
    numba; the matcher loads pycolmap and numba but still neither open3d nor matplotlib."""
    import subprocess
    import sys

    probe = ("import sys\n"
             "import colmap_multimatch\n"
             "heavy = ('open3d', 'matplotlib', 'pycolmap', 'numba')\n"
             "print(*[name in sys.modules for name in heavy])\n"
             "from colmap_multimatch import match_database\n"
             "print(*[name in sys.modules for name in heavy])\n")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         check=True).stdout.split("\n")
    assert out[0] == "False False False False"
    assert out[1] == "False False True True"


def test_flags_that_moved_to_the_geometry_section_still_work():
    from colmap_multimatch.cli import build_parser, options_from_args

    args = build_parser().parse_args(["matcher", "--database_path", "db.db",
                                      "--Game.epipolar_gate", "0",
                                      "--Game.geometry_min_num_inliers", "30"])
    options, _ = options_from_args(args)
    assert not options.geometry.epipolar_gate and options.geometry.min_num_inliers == 30
    options = options_from_dict("game", {"Game.geometry_max_ratio": "0.8"})
    assert options.geometry.max_ratio == 0.8


def test_stage_flags_that_left_the_geometry_section_still_work_with_a_warning(caplog):
    """--Geometry.guided_*, merge_* and rematch_* moved to their stages' sections: the old
    flags and option keys still set the same option, say which flag replaces them, and a
    new flag given beside its old name wins."""
    from colmap_multimatch.cli import build_parser, options_from_args

    old = ["--Geometry.guided_max_num_pairs", "3", "--Geometry.merge_tracks", "0",
           "--Geometry.rematch_outside_share", "1"]
    with caplog.at_level("WARNING", logger="colmap_multimatch"):
        options, _ = options_from_args(build_parser().parse_args(
            ["matcher", "--database_path", "db.db", *old]))
    assert options.guided.max_num_pairs == 3
    assert options.merging.enabled is False and options.rematching.outside_share == 1
    assert "--Geometry.merge_tracks is deprecated: use --TrackMerging.enabled" in caplog.text
    both, _ = options_from_args(build_parser().parse_args(
        ["matcher", "--database_path", "db.db", "--Geometry.guided_max_num_pairs", "3",
         "--GuidedMatching.max_num_pairs", "5"]))
    assert both.guided.max_num_pairs == 5
    caplog.clear()
    with caplog.at_level("WARNING", logger="colmap_multimatch"):
        keyed = options_from_dict("quickmatch", {"Geometry.guided_max_ratio": "0.7"})
    assert keyed.guided.max_ratio == 0.7
    assert "use GuidedMatching.max_ratio" in caplog.text


def test_preset_paper_with_a_flag_it_fixes_is_a_conflict(synthetic, capsys):
    before = sha256(synthetic.database_path)
    code = main(["matcher", "--database_path", str(synthetic.database_path), "--method", "game",
                 "--Game.preset", "paper", "--Game.sigma_a", "0.5", "--no_progress"])
    err = capsys.readouterr().err
    assert code == 1 and "--Game.sigma_a" in err and "preset paper" in err
    assert sha256(synthetic.database_path) == before
    # A field the preset leaves alone is fine with it.
    options = options_from_dict("game", {"Game.preset": "paper", "Game.batch_size": "128"})
    assert options.effective().game.batch_size == 128
    assert options.effective().game.num_queries == 2000
    with pytest.raises(ValueError, match="preset paper"):
        options_from_dict("game", {"Game.preset": "paper", "Game.num_queries": "10"})


def test_flags_that_do_nothing_warn_for_a_release(caplog):
    parser = build_parser()
    args = parser.parse_args(["reconstruct", "--image_path", "i", "--workspace_path", "w",
                              "--overwrite"])
    from colmap_multimatch.cli import options_from_args

    with caplog.at_level("WARNING"):
        options_from_args(args)
    assert "--overwrite does nothing for reconstruct" in caplog.text


def test_extraction_flags_are_generated_from_the_options():
    parser = build_parser()
    args = parser.parse_args(["reconstruct", "--image_path", "i", "--workspace_path", "w",
                              "--ImageReader.single_camera_per_folder", "1",
                              "--SiftExtraction.max_num_features", "500",
                              "--FeatureExtraction.max_image_size", "-1"])
    from colmap_multimatch.cli import extraction_from_args, options_from_args

    extraction = extraction_from_args(args)
    assert extraction.single_camera_per_folder and extraction.max_num_features == 500
    assert extraction.max_image_size == -1
    import pycolmap

    assert extraction.camera_mode == pycolmap.CameraMode.PER_FOLDER
    options_from_args(args)  # the extraction flags are not matcher options
    with pytest.raises(ValueError, match="camera_model"):
        ExtractionOptions(camera_model="NO_SUCH_MODEL").check()


def test_the_old_extraction_keywords_still_work_with_a_warning(tmp_path):
    from colmap_multimatch.options import ExtractionOptions as E

    with pytest.warns(DeprecationWarning, match="extraction=ExtractionOptions"):
        options = E.from_legacy(None, {"max_num_features": 100}, "reconstruct")
    assert options.max_num_features == 100
    with pytest.raises(TypeError, match="no_such"):
        E.from_legacy(None, {"no_such": 1}, "reconstruct")
