"""A workspace folder that ``reconstruct`` and ``compare`` own while they run.

- One run per workspace: a :class:`~colmap_multimatch.database.RunLock` on
  ``<workspace>/.multimatch.lock``; files of dead runs (``.multimatch-<pid>.*``) are removed
  by the next run.
- What made the work in it is recorded in ``state.json``: for the features, the extraction
  options and every image's size, modification time and SHA-256; for the matches, the
  matcher and verification options. Work is reused only when all of it still holds;
  otherwise it is redone, and the reason is logged and reported.
- Models are mapped into a staging folder and swapped in only on success
  (:func:`swap_in`); a failed or interrupted mapping leaves the previous ``sparse/``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path

from . import _signals
from ._deprecation import deprecated_aliases
from .database import RunLock

logger = logging.getLogger(__name__)

STATE = "state.json"


def open_workspace(workspace: Path) -> RunLock:
    """The workspace's lock (enter it to own the workspace); the folder is made if missing.

    Raises NotADirectoryError naming the path if it is a file.
    """
    workspace = Path(workspace)
    if workspace.exists() and not workspace.is_dir():
        raise NotADirectoryError(f"workspace {str(workspace)!r} is a file, not a folder: "
                                 "name a folder (it is made if missing)")
    workspace.mkdir(parents=True, exist_ok=True)
    lock = RunLock(workspace, prefix=".multimatch")
    return lock


def _previous(target: Path) -> Path:
    return target.with_name(f".{target.name}.previous")


def recover(target: Path) -> None:
    """Finish or undo a swap that a kill interrupted (called under the workspace lock)."""
    previous = _previous(target)
    if previous.exists():
        if target.exists():  # the swap was done: the old model is garbage
            _signals.rmtree(previous, ignore_errors=True)
        else:  # killed between the two renames: the old model comes back
            os.replace(previous, target)


def swap_in(staging: Path, target: Path) -> None:
    """Replace folder ``target`` by ``staging`` (two renames; :func:`recover` mends a kill
    between them), then remove the old one."""
    previous = _previous(target)
    recover(target)
    if target.exists():
        os.replace(target, previous)
    os.replace(staging, target)
    _signals.rmtree(previous, ignore_errors=True)


def write_json_atomically(path: Path, data, staging: Path) -> None:
    staging.write_text(json.dumps(data, indent=2, default=str))
    os.replace(staging, path)


def read_state(workspace: Path) -> dict:
    path = Path(workspace) / STATE
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return {}
    except (OSError, ValueError) as error:
        logger.warning("%s is unreadable (%s): redoing the work it described", path, error)
        return {}


def write_state(workspace: Path, state: dict, lock: RunLock) -> None:
    write_json_atomically(Path(workspace) / STATE, state, lock.staged("state.json"))


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def record_images(image_path: Path, names: list[str], previous: dict | None = None) -> dict:
    """{name: [size, mtime_ns, sha256]} of the images; a hash is taken again only where the
    size or modification time differ from ``previous`` (a replaced file changes them)."""
    previous = previous or {}
    records = {}
    for name in names:
        stat = (Path(image_path) / name).stat()
        old = previous.get(name)
        if old and old[0] == stat.st_size and old[1] == stat.st_mtime_ns:
            records[name] = old
        else:
            records[name] = [stat.st_size, stat.st_mtime_ns, _sha256(Path(image_path) / name)]
    return records


def explain_stale_features(state: dict, records: dict, extraction: dict) -> str | None:
    """Why the workspace's features cannot be reused (None if they can)."""
    recorded = state.get("features")
    if not recorded:
        return "the workspace has no record of the images its features came from"
    if recorded.get("options") != extraction:
        return "the extraction options changed"
    old = recorded.get("images", {})
    if set(old) != set(records):
        added, removed = sorted(set(records) - set(old)), sorted(set(old) - set(records))
        return (f"the image set changed ({len(added)} added, {len(removed)} removed, e.g. "
                f"{(added or removed)[0]!r})")
    changed = sorted(n for n in records if old[n][2] != records[n][2])
    if changed:
        return f"{len(changed)} image(s) changed content, e.g. {changed[0]!r}"
    return None


def find_added_images(state: dict, records: dict, extraction: dict) -> list[str]:
    """The images the folder gained since its features were extracted, where that is all
    that changed (same extraction options, no image removed or changed): their features
    can be added to the database and their matches to its matches. Empty otherwise."""
    recorded = state.get("features")
    if not recorded or recorded.get("options") != extraction:
        return []
    old = recorded.get("images", {})
    if not set(old) < set(records) or any(old[n][2] != records[n][2] for n in old):
        return []
    return sorted(set(records) - set(old))


def explain_stale_matches(state: dict, matcher: dict) -> str | None:
    """Why the workspace's matches cannot be reused (None if they can)."""
    recorded = state.get("matches")
    if not recorded:
        return "the workspace has no matches made from its current features"
    if recorded.get("options") != matcher:
        old, new = _flat(recorded.get("options", {})), _flat(matcher)
        changed = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
        return f"the matcher options changed ({', '.join(changed[:6])})"
    return None


def _flat(options: dict, prefix: str = "") -> dict:
    """{"matcher.geometry.max_error": 1.5, ...} of nested option dicts."""
    out = {}
    for key, value in options.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


__getattr__ = deprecated_aliases(globals())
