"""The ``colmap-multimatch`` command: argparse -> options -> library call.

Flags mirror COLMAP's: ``--database_path``, ``--image_path``, ``--output_path``,
``--workspace_path``, option sections as ``--Section.name value`` (``--QuickMatch.rho_edge``,
``--Neighbors.num_neighbors``, ``--TwoViewGeometry.min_num_inliers``), booleans as a bare
flag or ``1``/``0``. Exit status 0 on success; otherwise 1 (2 for bad usage) with a one-line
reason on stderr.
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import errno
import logging
import os
import sys
import threading
import traceback
from pathlib import Path

from .options import (  # noqa: F401
    MOVED_FLAGS,
    SECTIONS,
    ExtractionOptions,
    MultiMatchOptions,
    check_preset_conflicts,
    options_from_dict,
    parse_bool,
)
from .options import coerce as _coerce

logger = logging.getLogger("colmap_multimatch")

#: Option sections and the 0.1 flags that moved live with the options (options.py).
_SECTIONS, _MOVED = SECTIONS, MOVED_FLAGS
#: COLMAP's names for the top-level options, accepted beside ours.
_ALIASES = {"skip_geometric_verification": ["--FeatureMatching.skip_geometric_verification"],
            "num_threads": ["--FeatureMatching.num_threads", "--SiftMatching.num_threads"]}
#: COLMAP 3's names of FeatureMatching fields (SiftMatching.*), accepted beside COLMAP 4's.
_COLMAP3_MATCHING = ("use_gpu", "gpu_index", "guided_matching", "max_num_matches")
#: TwoViewGeometryOptions fields taken from the command line (ransac ones flattened, as COLMAP).
_TWO_VIEW_FIELDS = ["min_num_inliers", "min_E_F_inlier_ratio", "max_H_inlier_ratio",
                    "detect_watermark", "multiple_models", "force_H_use", "compute_relative_pose"]
_RANSAC_FIELDS = ["max_error", "confidence", "min_num_trials", "max_num_trials"]


def _add_field(parser, flag: str, dest: str, default, help_text: str = "", aliases=()) -> None:
    metavar = flag.rsplit(".", 1)[-1].lstrip("-").upper()
    help_text = help_text.replace("%", "%%")  # argparse formats help with %
    if isinstance(default, bool):
        parser.add_argument(flag, *aliases, dest=dest, type=parse_bool, nargs="?", const=True,
                            default=None, metavar="0|1",
                            help=f"{help_text} (default {int(default)})")
    elif isinstance(default, enum.Enum):
        parser.add_argument(flag, *aliases, dest=dest, choices=[m.value for m in type(default)],
                            default=None, help=f"{help_text} (default {default.value})")
    else:
        parser.add_argument(flag, *aliases, dest=dest, type=type(default), default=None,
                            metavar=metavar, help=f"{help_text} (default {default})")


def _add_matcher_options(parser: argparse.ArgumentParser, exclude=("progress",)) -> None:
    """The flags of MultiMatchOptions' fields; ``exclude`` those that would do nothing here
    (progress has its one flag, --no_progress; reconstruct and compare manage overwrite)."""
    defaults = MultiMatchOptions()
    group = parser.add_argument_group("matcher options")
    for f in dataclasses.fields(defaults):
        value = getattr(defaults, f.name)
        if f.name in exclude:  # accepted for a release, with a deprecation warning
            parser.add_argument(f"--{f.name}", dest=f"deprecated:{f.name}", nargs="?",
                                const="1", default=None, help=argparse.SUPPRESS)
            continue
        if dataclasses.is_dataclass(value):
            continue
        _add_field(group, f"--{f.name}", f"opt:{f.name}", value, f.metadata.get("help", ""),
                   aliases=_ALIASES.get(f.name, ()))
    for section, attribute in _SECTIONS.items():
        sub = getattr(defaults, attribute)
        group = parser.add_argument_group(f"{section} options")
        for f in dataclasses.fields(sub):
            _add_field(group, f"--{section}.{f.name}", f"opt:{attribute}.{f.name}",
                       getattr(sub, f.name), f.metadata.get("help", ""))
            for flag in _MOVED.get(f"{attribute}.{f.name}", []):  # an old name, hidden
                default = getattr(sub, f.name)
                parser.add_argument(flag, dest=f"moved:{attribute}.{f.name}:{flag}",
                                    type=parse_bool if isinstance(default, bool)
                                    else type(default), nargs="?" if isinstance(default, bool)
                                    else None, const=True if isinstance(default, bool)
                                    else None, default=None, help=argparse.SUPPRESS)
    import pycolmap

    two_view = pycolmap.TwoViewGeometryOptions()
    group = parser.add_argument_group("TwoViewGeometry options (COLMAP's geometric verification)")
    for name in _TWO_VIEW_FIELDS:
        _add_field(group, f"--TwoViewGeometry.{name}", f"tvg:{name}", getattr(two_view, name))
    for name in _RANSAC_FIELDS:
        _add_field(group, f"--TwoViewGeometry.{name}", f"tvg:ransac.{name}",
                   getattr(two_view.ransac, name))


def _add_colmap_matching_flags(parser) -> None:
    """``colmap exhaustive_matcher``'s own flags, so that its command line runs unchanged:
    --FeatureMatching.* (num_threads and skip_geometric_verification are ours too),
    --SiftMatching.* and --ExhaustiveMatching.block_size, each typed as pycolmap's option.
    The matcher takes them as pycolmap's options (matcher.from_colmap_options), and warns
    that those which tune a pair-by-pair matcher are ignored."""
    import pycolmap

    group = parser.add_argument_group(
        "COLMAP's exhaustive_matcher flags (accepted so its command lines run unchanged; "
        "those tuning its pair-by-pair matcher are ignored with a warning)")
    matching = pycolmap.FeatureMatchingOptions()
    for name in matching.todict():
        if name in ("num_threads", "skip_geometric_verification", "sift"):
            continue
        aliases = [f"--SiftMatching.{name}"] if name in _COLMAP3_MATCHING else []
        _add_colmap_flag(group, f"--FeatureMatching.{name}", f"colmap:matching.{name}",
                         getattr(matching, name), aliases)
    for name in matching.sift.todict():
        _add_colmap_flag(group, f"--SiftMatching.{name}", f"colmap:matching.sift.{name}",
                         getattr(matching.sift, name))
    _add_colmap_flag(group, "--ExhaustiveMatching.block_size", "colmap:pairing.block_size",
                     pycolmap.ExhaustivePairingOptions().block_size)


def _add_colmap_flag(group, flag: str, dest: str, default, aliases=()) -> None:
    if isinstance(default, (bool, int, float, str)):
        _add_field(group, flag, dest, default, aliases=aliases)
    else:  # a pybind11 enum (FeatureMatching.type)
        group.add_argument(flag, *aliases, dest=dest, default=None,
                           choices=list(type(default).__members__),
                           help=f"(default {default.name})")


def _colmap_options_from_args(args) -> dict:
    """match_database's matching_options / pairing_options from COLMAP's flags (only those
    given; none if no flag was)."""
    import pycolmap

    made = {}
    for dest, value in vars(args).items():
        if value is None or not dest.startswith("colmap:"):
            continue
        kind, path = dest.split(":", 1)[1].split(".", 1)
        key = f"{kind}_options"
        if key not in made:
            made[key] = (pycolmap.FeatureMatchingOptions() if kind == "matching"
                         else pycolmap.ExhaustivePairingOptions())
        _set_path(made[key], path, value)
    return made


def _set_path(target, path: str, value) -> None:
    """Set the field at dotted ``path`` below ``target`` to ``value`` as its type."""
    *parents, name = path.split(".")
    for parent in parents:
        target = getattr(target, parent)
    setattr(target, name, _coerce(getattr(target, name), value))


def options_from_args(args) -> tuple[MultiMatchOptions, object]:
    import pycolmap

    options = MultiMatchOptions()
    two_view = pycolmap.TwoViewGeometryOptions()
    for dest, value in vars(args).items():
        if value is None or ":" not in dest:
            continue
        kind, path = dest.split(":", 1)
        if kind in ("ext", "colmap"):  # extraction_from_args, _colmap_options_from_args
            continue
        if kind == "deprecated":
            logger.warning("--%s does nothing for %s and will be removed in 0.3%s", path,
                           args.command, {"progress": " (progress bars are on unless "
                                          "--no_progress)", "overwrite": " (work is redone "
                                          "when stale; --redo forces it)"}.get(path, ""))
            continue
        if kind == "moved":
            path, flag = path.split(":", 1)
            section = next(k for k, v in _SECTIONS.items() if v == path.split(".")[0])
            new_flag = f"--{section}.{path.split('.', 1)[1]}"
            logger.warning("%s is deprecated: use %s", flag, new_flag)
            if getattr(args, f"opt:{path}", None) is not None:
                continue  # the new flag, given too, wins
            kind = "opt"
        _set_path(options if kind == "opt" else two_view, path, value)
    if args.no_progress:
        options.progress = False
    options.check()
    check_preset_conflicts(options.game, {dest.split(".", 1)[1] for dest,
                                          value in vars(args).items()
                                    if value is not None and dest.startswith("opt:game.")})
    return options, two_view


def _cmd_matcher(args) -> int:
    from .matcher import match_database

    options, two_view = options_from_args(args)
    summary = match_database(args.database_path, options, verification_options=two_view,
                             **_colmap_options_from_args(args))
    print(summary.summary())
    return 0


def _cmd_mapper(args) -> int:
    from .mapping import Mapper, continue_incremental_mapping, map_database

    if args.input_path is not None:
        if Mapper(args.mapper) is not Mapper.INCREMENTAL:
            raise ValueError("--input_path continues models with the incremental mapper: "
                             "pass --mapper incremental (the global mapper maps anew)")
        _, models, seconds = continue_incremental_mapping(
            args.database_path, args.image_path, args.output_path, args.input_path, None,
            mapping_from_args(args).get("options"), progress=not args.no_progress)
    else:
        _, models, seconds = map_database(args.database_path, args.image_path,
                                          args.output_path, args.mapper,
                                          **mapping_from_args(args),
                                          progress=not args.no_progress)
    if not models:
        print("no model could be reconstructed", file=sys.stderr)
        return 1
    for model in models:
        print(model.summary())
    print(f"mapping time: {seconds:.2f} s; models written to {args.output_path}")
    return 0


def _cmd_reconstruct(args) -> int:
    from .reconstruct import reconstruct

    options, two_view = options_from_args(args)
    report = reconstruct(args.image_path, args.workspace_path, options=options,
                         extraction=extraction_from_args(args), verification_options=two_view,
                         ground_truth=args.ground_truth, redo=args.redo, mapper=args.mapper,
                         mapping=mapping_from_args(args))
    print(report.summary())
    return 0


def _cmd_compare(args) -> int:
    from .compare import compare  # first: it loads open3d before pycolmap

    options, two_view = options_from_args(args)
    report = compare(args.image_path, args.workspace_path,
                     methods=[m.strip() for m in args.methods.split(",") if m.strip()],
                     ground_truth=args.ground_truth, options=options,
                     verification_options=two_view, extraction=extraction_from_args(args),
                     redo=args.redo, mapper=args.mapper, mapping=mapping_from_args(args))
    print(report.summary())
    print(f"report: {Path(args.workspace_path) / 'report.md'}")
    return 0


def _add_extraction_flags(parser) -> None:
    parser.add_argument("--image_path", required=True, type=Path)
    parser.add_argument("--workspace_path", required=True, type=Path)
    parser.add_argument("--ground_truth", type=Path, default=None,
                        help="COLMAP model with the same image names: adds relative-pose AUC")
    group = parser.add_argument_group("extraction options (COLMAP's names)")
    for f in dataclasses.fields(ExtractionOptions):
        _add_field(group, f"--{f.metadata['flag']}", f"ext:{f.name}", f.default,
                   f.metadata.get("help", ""))
    parser.add_argument("--redo", action="store_true",
                        help="extract and match again even if the workspace has it")
    parser.add_argument("--no_progress", action="store_true", help="no progress bars")
    _add_mapper_flag(parser)


def _add_mapper_flag(parser) -> None:
    """COLMAP's --mapper, which of pycolmap's mappers builds the model, and each mapper's
    options (--Mapper.NAME, pycolmap.IncrementalPipelineOptions' fields, as COLMAP's mapper
    command; --GlobalMapper.NAME, pycolmap.GlobalPipelineOptions' fields)."""
    from .mapping import (
        GLOBAL_MAPPER_SKIPPED,
        GLOBAL_PIPELINE_FIELDS,
        INCREMENTAL_SKIPPED,
        make_default_global_options,
        make_default_incremental_options,
    )

    parser.add_argument("--mapper", default="incremental", choices=["incremental", "global"],
                        help="incremental: pycolmap.incremental_mapping (COLMAP's default); "
                             "global: pycolmap.global_mapping (GLOMAP) (default incremental)")
    group = parser.add_argument_group("Mapper options (--mapper incremental)")
    for name, value in make_default_incremental_options().todict().items():
        if name not in INCREMENTAL_SKIPPED and isinstance(value, (bool, int, float, str)):
            _add_field(group, f"--Mapper.{name}", f"inc:{name}", value)
    group = parser.add_argument_group("GlobalMapper options (--mapper global)")
    group.add_argument("--view_graph_calibration", default="0", choices=["auto", "1", "0"],
                       help="run COLMAP's view-graph calibration (focal lengths from the "
                            "fundamental matrices) before global mapping, on a snapshot of the "
                            "database: 1 always, 0 never (bundle adjustment refines the focal "
                            "lengths), auto when a camera has no focal-length prior "
                            "(default 0)")
    defaults = make_default_global_options()
    for name in GLOBAL_PIPELINE_FIELDS:
        _add_field(group, f"--GlobalMapper.{name}", f"glob:{name}", getattr(defaults, name))
    for name, value in defaults.mapper.todict().items():
        if name in GLOBAL_MAPPER_SKIPPED or isinstance(value, dict):
            continue
        _add_field(group, f"--GlobalMapper.{name}", f"glob:mapper.{name}", value)
    for name, value in defaults.mapper.retriangulation.todict().items():
        if name != "random_seed":
            _add_field(group, f"--GlobalMapper.retriangulation.{name}",
                       f"glob:mapper.retriangulation.{name}", value)


def mapping_from_args(args) -> dict:
    """map_database's ``options`` (and ``calibrate`` for the global mapper) from the chosen
    mapper's flags (--Mapper.NAME or --GlobalMapper.NAME) over this package's defaults."""
    from .mapping import make_default_global_options, make_default_incremental_options

    incremental = args.mapper != "global"
    options = make_default_incremental_options() if incremental else make_default_global_options()
    prefix = "inc:" if incremental else "glob:"
    for dest, value in vars(args).items():
        if value is not None and dest.startswith(prefix):
            _set_path(options, dest[len(prefix):], value)
    if incremental:
        return {"options": options}
    calibrate = {"auto": None, "1": True, "0": False}[args.view_graph_calibration]
    return {"options": options, "calibrate": calibrate}


def extraction_from_args(args) -> ExtractionOptions:
    extraction = ExtractionOptions()
    for dest, value in vars(args).items():
        if value is not None and dest.startswith("ext:"):
            name = dest[4:]
            setattr(extraction, name, _coerce(getattr(extraction, name), value))
    extraction.check()
    return extraction


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="colmap-multimatch",
        description="Multi-image feature matching for COLMAP databases (QuickMatch): "
                    "a drop-in for `colmap exhaustive_matcher`.")
    parser.add_argument("--log_level", default="warning",
                        choices=["debug", "info", "warning", "error"])
    parser.add_argument("--verbose", action="store_true",
                        help="on an error, the Python traceback as well as the one-line reason")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    matcher = commands.add_parser(
        "matcher", help="match all images of a database and write matches + two-view geometries",
        description="Match all images of a COLMAP database at once; the drop-in for "
                    "`colmap exhaustive_matcher --database_path DB`.")
    matcher.add_argument("--database_path", required=True, type=Path)
    matcher.add_argument("--no_progress", action="store_true", help="no progress bars")
    _add_matcher_options(matcher)
    _add_colmap_matching_flags(matcher)
    matcher.set_defaults(run=_cmd_matcher)

    mapper = commands.add_parser("mapper",
                                 help="pycolmap's incremental or global mapping of a matched "
                                      "database")
    mapper.add_argument("--database_path", required=True, type=Path)
    mapper.add_argument("--image_path", required=True, type=Path)
    mapper.add_argument("--output_path", required=True, type=Path)
    mapper.add_argument("--input_path", type=Path, default=None,
                        help="a folder of models (sparse/) to continue, as COLMAP's mapper "
                             "--input_path: the images they do not hold are registered into "
                             "the model of their view-graph component (incremental mapper)")
    mapper.add_argument("--no_progress", action="store_true", help="no progress bars")
    _add_mapper_flag(mapper)
    mapper.set_defaults(run=_cmd_mapper)

    rec = commands.add_parser(
        "reconstruct", help="image folder -> features -> our matcher -> mapping -> report",
        description="Feature extraction (pycolmap SIFT), our matcher, COLMAP verification and "
                    "incremental mapping; the workspace holds database.db, sparse/N/ and "
                    "report.json. Work already done in the workspace is reused.")
    _add_extraction_flags(rec)
    _add_matcher_options(rec, exclude=("progress", "overwrite", "add_images"))
    rec.set_defaults(run=_cmd_reconstruct)

    cmp_parser = commands.add_parser(
        "compare", help="the same features through several matchers, mapped and compared",
        description="Extract features once; for each method, its own copy of the database: "
                    "match, verify, map; report side by side (report.md, report.json, PNG plots, "
                    "PLY point clouds), with ground-truth metrics when --ground_truth is given.")
    _add_extraction_flags(cmp_parser)
    cmp_parser.add_argument("--methods", default="exhaustive,quickmatch,game",
                            help="comma-separated: exhaustive, quickmatch, game")
    _add_matcher_options(cmp_parser, exclude=("progress", "overwrite", "add_images"))
    cmp_parser.set_defaults(run=_cmd_compare)
    return parser


def _one_line(error: BaseException) -> str:
    """The cause and the fix in one line, for errors that carry no message of ours."""
    if isinstance(error, MemoryError):
        return ("out of memory: use fewer features (--SiftExtraction.max_num_features), the "
                "approximate search (--Neighbors.backend ivf) or a machine with more memory")
    if isinstance(error, OSError) and error.errno == errno.ENOSPC:
        return error.strerror if error.strerror and "space" in error.strerror else (
            f"no space left on the device{f' writing {error.filename!r}' if error.filename else ''}"
            ": free some space and run again")
    if isinstance(error, OSError) and error.strerror:
        where = f" {error.filename!r}" if error.filename else ""
        return f"{error.strerror}:{where}"
    return " ".join(str(error).split()) or type(error).__name__


#: The subcommands of :func:`build_parser` (a test keeps the two the same).
COMMANDS = ("matcher", "mapper", "reconstruct", "compare")


def main(argv=None) -> int:
    """Run one command; the exit status: 0, 1 with a one-line reason (traceback with
    --verbose), 2 for bad usage, 128 + the signal (130 for Ctrl-C) when interrupted."""
    from . import _signals

    if threading.current_thread() is threading.main_thread():
        _signals.install()
    argv = sys.argv[1:] if argv is None else list(argv)
    verbose = "--verbose" in argv  # accepted anywhere on the line
    argv = [a for a in argv if a != "--verbose"]
    # Named in messages before the parser has run (not an option's value: "--log_level info").
    command = next((a for a in argv if a in COMMANDS), "colmap-multimatch")
    try:
        if "compare" in argv:
            # Before the parser loads pycolmap (for its defaults): compare loads open3d first.
            from . import compare  # noqa: F401
        parser = build_parser()  # loads pycolmap, whose glog installs its own SIGTERM handler
        if threading.current_thread() is threading.main_thread():
            _signals.install()  # ours again: clean up, then exit 143, not a stack dump
        args = parser.parse_args(argv)
        command = args.command
        logging.basicConfig(level=args.log_level.upper(),
                            format="%(levelname)s %(name)s: %(message)s")
        import pycolmap

        pycolmap.logging.minloglevel = 2  # COLMAP's INFO chatter off; warnings and errors stay
        return args.run(args)
    except KeyboardInterrupt:
        return _interrupted(command)
    except SystemExit:
        raise
    except Exception as error:  # every failure: exit 1 and one line
        if _signals.received() is not None:
            # The interrupt surfaced as another error: a signal during `import pycolmap`
            # fails its C++ module's initialisation, which pycolmap reports as RuntimeError
            # ("Cannot import the C++ backend"; measured in fault_injection.py at start-up).
            return _interrupted(command)
        if verbose:
            traceback.print_exc()
        print(f"colmap-multimatch {command}: error: {_one_line(error)}", file=sys.stderr)
        return 1


def _interrupted(command: str) -> int:
    from . import _signals

    print(f"colmap-multimatch {command}: interrupted; no database or model was left "
          "half-written (each is as before or complete)", file=sys.stderr)
    return _signals.exit_status()


def run() -> None:
    """The program's entry point: :func:`main`, then an immediate exit once its output is
    flushed. After an interrupt (its clean-up done) a COLMAP pipeline or numba's thread pool
    may still be running, and the interpreter's teardown under them crashes (measured:
    SIGSEGV, SIGABRT). After a normal run the teardown only frees what the process is about
    to give back, object by object: 0.3 s after an import, 0.6 s after matching (numba's
    registries, llvmlite, scipy, faiss, pycolmap), a quarter of a small scene's whole
    process. Every database and model is closed by then (context managers; the tests check
    that no SQLite journal is left), and the ``atexit`` handlers (logging, Dask) run."""
    from . import _signals

    try:
        status = main()
        if threading.current_thread() is threading.main_thread():
            _signals.settle()  # a signal from here on: the run is complete, its status stands
    except KeyboardInterrupt:  # one in the instant between main's return and settle()
        status = _signals.exit_status()
    if status < 128:
        import atexit

        atexit._run_exitfuncs()
    sys.stdout.flush()
    sys.stderr.flush()
    if status >= 128 and "colmap_multimatch.database" in sys.modules:
        sys.modules["colmap_multimatch.database"].sweep_owned()
    os._exit(status)


if __name__ == "__main__":
    run()
