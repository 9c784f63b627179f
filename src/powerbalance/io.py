"""Files the library writes: each one atomically (a temporary file in the same folder, then a rename)."""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import json
import warnings

import numpy as np

__all__ = ["json_safe", "write_atomic", "read_checkpoint", "write_checkpoint", "CheckpointWarning"]


def write_atomic(path, write) -> None:
    """Call ``write(binary_file)`` on a temporary file next to ``path``, then rename it to ``path``.

    An interrupted run never leaves a truncated file: ``path`` holds either
    its old content or the whole new one.

    Parameters
    ----------
    path : str or Path
    write : callable ``(file) -> None`` or bytes
    """
    path = Path(path)
    data = write
    if isinstance(data, (bytes, bytearray)):
        def write(fh):
            fh.write(data)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual permissions
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def json_safe(obj):
    """Arrays -> lists, numpy scalars -> Python numbers, NaN/inf -> None, recursively."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    return obj


class CheckpointWarning(UserWarning):
    """A checkpoint file was unreadable (truncated, corrupt, foreign) and is recomputed."""


def write_checkpoint(path, key: str, payload) -> None:
    """Store ``payload`` under ``key`` (the configuration it belongs to) as JSON, atomically.

    The file records its own length, so that a truncation by anything other
    than :func:`write_atomic` (a copy, a full disk, an editor) is detected.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    body = json.dumps(json_safe(dict(config=key, part=payload)), allow_nan=False)
    text = json.dumps({"format": "powerbalance-checkpoint-1", "length": len(body)}) + "\n" + body
    write_atomic(path, text.encode())


def read_checkpoint(path, key: str | None):
    """The payload stored by :func:`write_checkpoint` for ``key`` (None: any), or None (missing, other key, corrupt).

    A corrupt or partial file (bad JSON, wrong length, missing fields, from
    another program) is reported with a :class:`CheckpointWarning` naming the
    file and why, renamed to ``<name>.corrupt`` (kept for inspection, never
    read again) and None is returned, so that the part is recomputed.
    """
    path = Path(path)
    if not path.exists():
        return None
    try:
        raw = path.read_text()
        head, sep, body = raw.partition("\n")
        try:
            meta = json.loads(head)
        except ValueError:
            meta = None
        if isinstance(meta, dict) and meta.get("format") == "powerbalance-checkpoint-1" and sep:
            if meta.get("length") != len(body):
                raise ValueError(f"truncated: {len(body)} of {meta.get('length')} characters")
            saved = json.loads(body)
        else:
            # files written before the header existed: one JSON object {"config", "part" | "rows"};
            # complete ones are read, a truncated one fails to parse
            saved = json.loads(raw)
            if isinstance(saved, dict) and "part" not in saved and "rows" in saved:
                saved = dict(saved, part=saved["rows"])
        if not isinstance(saved, dict) or "config" not in saved or "part" not in saved:
            raise ValueError("missing the 'config' or 'part' field")
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        bad = path.with_name(path.name + ".corrupt")
        try:
            os.replace(path, bad)
        except OSError:
            bad = path
        warnings.warn(f"checkpoint {path}: unreadable ({exc}); moved to {bad.name} and recomputed",
                      CheckpointWarning, stacklevel=2)
        return None
    return saved["part"] if key is None or saved["config"] == key else None
