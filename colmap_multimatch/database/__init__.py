"""Everything that touches a COLMAP database: reading features, writing matches.

The user's database is theirs. A run takes its :class:`RunLock` (one run per database; it
removes what dead runs left), snapshots the database with SQLite's backup API inside one
read transaction (honouring other programs' locks, reading through the write-ahead log,
writing nothing), and does everything else, pycolmap's reading and COLMAP's geometric
verification included, on that private staged copy. At the end one ``BEGIN IMMEDIATE``
transaction on the original replaces its matches and two-view geometries by the copy's
(:meth:`StagedDatabase.commit`): SQLite's own atomic commit, so an exception, a signal or a
kill at any moment leaves the original either as it was or completely matched, and the file
is never swapped under other programs' connections.
"""

from __future__ import annotations

from .._deprecation import deprecated_aliases
from . import checks, connection, lock, reading, staging  # noqa: F401, E402
from .checks import (  # noqa: F401
    REQUIRED_TABLES,
    check_free_space,
    check_schema,
    check_verification_options,
    check_writable,
)
from .connection import (  # noqa: F401
    DEFAULT_BUSY_TIMEOUT,
    DatabaseBusyError,
    DatabaseChangedError,
    DatabaseNotEmptyError,
    check_database_path,
    connect,
    open_database,
    query_without_writing,
    raise_busy,
    reading_connection,
    sqlite_uri,
)
from .lock import (  # noqa: F401
    OWNED,
    RunLock,
    remove_own_files,
    remove_path,
    sweep_owned,
)
from .reading import (  # noqa: F401
    count_existing_matches,
    read_feature_set,
    read_image_ids_and_names,
    read_image_names,
    read_raw_matches,
    read_verified_image_pairs,
    read_verified_matches,
    read_written_tracks,
    to_descriptor_rows,
)
from .staging import (  # noqa: F401
    WRITTEN_TABLES,
    StagedDatabase,
    WriteResult,
    backup_database,
    checkpoint,
    clear_written_rows,
    count_verified_pairs,
    digest_written_rows,
    fingerprint_images,
    make_staged_copy,
    remove_database_files,
    verify,
    write_matches,
    write_pair,
)

__getattr__ = deprecated_aliases(globals())
