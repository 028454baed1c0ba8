"""Reading and writing the JSON files that cross a boundary.

Every such file has a versioned JSON Schema in ``vpcalib/data/schema/``
(package data; ``data_schema/`` at the repository top level is its copy).
Writers validate before writing and write atomically (temporary file in the
same folder, then ``os.replace``), so a crash never leaves half a file; readers validate on read and raise :class:`~vpcalib.core.errors.InputError`
naming the file and the JSON path of the first problem.
"""
from __future__ import annotations

import json
import math
import os
import tempfile
import threading
from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path
from typing import Any

from vpcalib.core.errors import InputError

#: The schemas ship inside the package; ``data_schema/`` at the repository top
#: level is the documented copy (tests/test_schemas.py asserts they are equal).
SCHEMA_DIR = Path(__file__).resolve().parent.parent / "data" / "schema"


def schema_path(name: str) -> Path:
    """Path of the schema ``data_schema/<name>.schema.json``."""
    return SCHEMA_DIR / f"{name}.schema.json"


@lru_cache(maxsize=None)
def load_schema(name: str) -> dict:
    """The JSON Schema called ``name`` (e.g. ``"pose_table"``), parsed."""
    p = schema_path(name)
    if not p.exists():
        raise FileNotFoundError(f"no schema {name!r}: expected {p}")
    return json.loads(p.read_text())


@lru_cache(maxsize=None)
def _registry():
    # Every schema in data_schema/, by its $id, so that schemas can $ref each
    # other ("params.schema.json#/$defs/params") without any network access.
    from referencing import Registry, Resource

    resources = []
    for p in sorted(SCHEMA_DIR.glob("*.schema.json")):
        doc = json.loads(p.read_text())
        resources.append((doc["$id"], Resource.from_contents(doc)))
    return Registry().with_resources(resources)


@lru_cache(maxsize=None)
def _validator(name: str):
    import jsonschema  # imported here: only validation needs it

    schema = load_schema(name)
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    return cls(schema, registry=_registry())


def _json_path(error) -> str:
    out = "$"
    for part in error.absolute_path:
        out += f"[{part}]" if isinstance(part, int) else f".{part}"
    return out


#: The command that writes each kind of file (for "this is a X, not a Y" errors).
WRITTEN_BY = {"calibration": "vpcalib calibrate", "measurements": "vpcalib measure", "pose_table": "vpcalib table",
              "posterior_summary": "vpcalib summarize", "frames": "vpcalib animate --frames-out",
              "camera": "vpcalib camera", "locate": "vpcalib locate", "neck_points": "vpcalib camera --neck/--points",
              "voicing_plan": "vpcalib voicing", "synth_truth": "vpcalib synth", "study_summary": "vpcalib study",
              "live_stats": "vpcalib live --stats", "demo_summary": "vpcalib demo"}


def validate(obj: Any, schema: str, *, path: str | os.PathLike = "<data>") -> None:
    """Validate ``obj`` against a schema; raise InputError naming the JSON path (or, for another
    kind of vpcalib file, saying which kind it is and which command writes the one wanted)."""
    errors = sorted(_validator(schema).iter_errors(obj), key=lambda e: list(e.absolute_path))
    fmt = obj.get("format") if isinstance(obj, dict) else None
    if errors and isinstance(fmt, str) and fmt.startswith("vpcalib.") and fmt != f"vpcalib.{schema}":
        # the first schema violation ("'photos' is a required property") would not say this
        wanted = schema.replace("_", " ")
        by = WRITTEN_BY.get(schema)
        raise InputError(f"is a {fmt} file, not a {wanted} file", path=str(path), field="$.format",
                         fix=f"give the {wanted} file" + (f" that `{by}` writes" if by else ""))
    if errors:
        e = errors[0]
        msg = e.message if len(e.message) < 200 else e.message[:200] + "..."
        raise InputError(f"does not match schema {schema!r}: {msg}", path=str(path),
                         field=_json_path(e),
                         fix=f"see data_schema/{schema}.schema.json")


def _finite(obj: Any, where: str = "$") -> None:
    # NaN is not JSON; catching it here names the field instead of writing junk.
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ValueError(f"non-finite number at {where}; refusing to write it")
    if isinstance(obj, dict):
        for k, v in obj.items():
            _finite(v, f"{where}.{k}")
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _finite(v, f"{where}[{i}]")


# read once, at import: os.umask can only be read by setting it, and setting it
# for a moment while other threads (JAX's compile-cache writes) create files races
_UMASK = os.umask(0o022)
os.umask(_UMASK)


#: Set by the CLI's Ctrl-C handler (:func:`note_interrupt`). Python drops an exception raised
#: inside some callbacks ("Exception ignored in: <function _xla_gc_callback>"): a Ctrl-C that
#: lands there would let the run go on and write its outputs. With the flag set, no output is
#: published (:func:`check_interrupt`), and the run ends as interrupted.
_INTERRUPT = threading.Event()


def note_interrupt(on: bool = True) -> None:
    """Record that the user interrupted the run (``on=False``: forget it, for a new run)."""
    _INTERRUPT.set() if on else _INTERRUPT.clear()


def check_interrupt() -> None:
    """Raise KeyboardInterrupt if the run was interrupted, even where the first one was lost."""
    if _INTERRUPT.is_set():
        raise KeyboardInterrupt


def publish(tmp: str | os.PathLike, path: str | os.PathLike) -> None:
    """Move a finished temporary file onto ``path`` (atomic rename).

    mkstemp makes files 0600; this gives the file the mode a plain ``open()``
    would, so outputs are readable like any other file. Not after a Ctrl-C
    (:func:`check_interrupt`).
    """
    check_interrupt()
    os.chmod(tmp, 0o666 & ~_UMASK)
    os.replace(tmp, path)


#: A temporary file without a process id in its name (older vpcalib) is stale after this long, s.
STALE_TEMP_S = 3600.0


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` exists (on this machine)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True


@contextmanager
def output_lock(path: str | os.PathLike, what: str = "this file"):
    """Hold an exclusive lock on ``.NAME.lock`` beside ``path`` while a long run writes it in
    place (a chain file): a second vpcalib process on the same output is refused instead of both
    saying "wrote" and one run being lost. ``fcntl.flock``: released by the system when the
    holder exits or is killed, so no lock outlives its run, on this machine or another that
    shares the folder. The lock file names the holder (pid@host); a run that ends removes it
    (a killed one leaves it, unlocked, for the next run to take). Without ``fcntl`` (Windows)
    nothing is locked."""
    import socket

    try:
        import fcntl
    except ImportError:                       # no advisory locks here: run unlocked
        yield
        return
    path = Path(os.path.abspath(path))                  # `--out .` or `..` has no name of its own
    path.parent.mkdir(parents=True, exist_ok=True)      # the output may name a folder to come
    lock = path.with_name(f".{path.name}.lock")
    for _ in range(3):
        fd = os.open(lock, os.O_CREAT | os.O_RDWR, 0o666 & ~_UMASK)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            try:
                owner = os.read(fd, 200).decode(errors="replace").strip()
            finally:
                os.close(fd)
            raise InputError(f"another vpcalib process ({owner or 'unknown'}) is writing {what}", path=str(path),
                             fix="wait for it to finish, or give another --out") from None
        try:
            same = os.fstat(fd).st_ino == os.stat(lock).st_ino
        except OSError:
            same = False
        if same:
            break
        os.close(fd)                          # the file was replaced meanwhile: lock the new one
    else:
        raise InputError(f"could not lock {what}", path=str(lock), fix="check the folder, then run again")
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}@{socket.gethostname()}".encode())
        yield
    finally:
        # removed while still locked (a process that opened it meanwhile finds, once it holds
        # the lock, that the name is gone, and tries again); only if it is still this file
        try:
            if os.stat(lock).st_ino == os.fstat(fd).st_ino:
                os.unlink(lock)
        except OSError:
            pass
        os.close(fd)                          # releases the lock


def remove_stale_temporaries(path: str | os.PathLike) -> list:
    """Remove the temporary files ``.NAME.PID-*.tmp`` a killed writer of ``path`` left (process gone).

    Temporaries of a live process (a concurrent writer) are kept.
    """
    import time

    path = Path(path)
    gone = []
    if not path.parent.is_dir():
        return gone
    head = f".{path.name}."
    for p in path.parent.glob(f".{path.name}.*.tmp"):
        tag = p.name[len(head):].split("-")[0]
        if tag.isdigit():
            stale = int(tag) != os.getpid() and not pid_alive(int(tag))
        else:
            try:
                stale = time.time() - p.stat().st_mtime > STALE_TEMP_S
            except OSError:
                continue
        if stale and p.is_file():
            try:
                p.unlink()
                gone.append(p)
            except OSError:
                pass
    return gone


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file in the same folder + rename).

    The temporary file is ``.NAME.PID-XXXX.tmp``; those of killed writers are
    removed first (:func:`remove_stale_temporaries`).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}-", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        publish(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def staging_dir(out: str | os.PathLike, tag: str = "tmp") -> Path:
    """A new empty temporary folder beside ``out`` (``.NAME.stage-PID-XXXX.TAG``) to build an output
    folder in; published by :func:`publish_tree` or a rename, removed by the caller on failure."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_staging(out)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.stage-{os.getpid()}-", suffix=f".{tag}", dir=out.parent))
    # mkdtemp makes it 0700, and the published folder keeps that: the mode a plain mkdir gives
    os.chmod(stage, 0o777 & ~_UMASK)
    return stage


def remove_stale_staging(out: str | os.PathLike) -> list:
    """Remove the staging folders of ``out`` whose process is gone (a killed run's leftovers)."""
    import shutil

    out = Path(out)
    head = f".{out.name}.stage-"
    gone = []
    if not out.parent.is_dir():
        return gone
    for p in out.parent.glob(head + "*"):
        tag = p.name[len(head):].split("-")[0]
        if tag.isdigit() and int(tag) != os.getpid() and not pid_alive(int(tag)) and p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
            gone.append(p)
    return gone


def publish_tree(tmp: str | os.PathLike, out: str | os.PathLike, last: tuple = ()) -> None:
    """Move every file of the finished folder ``tmp`` into ``out`` (each by an atomic rename;
    ``last``, e.g. the index file that names the others, after the rest), then remove ``tmp``.

    A missing ``out`` is the rename of ``tmp`` as a whole. Files of ``out``
    that ``tmp`` does not hold are kept.
    """
    check_interrupt()
    import shutil

    tmp, out = Path(tmp), Path(out)
    if not out.exists():
        os.rename(tmp, out)
        return
    files = sorted(p for p in tmp.rglob("*") if p.is_file())
    files = [p for p in files if p.name not in last] + [p for p in files if p.name in last]
    for p in files:
        dst = out / p.relative_to(tmp)
        dst.parent.mkdir(parents=True, exist_ok=True)
        os.replace(p, dst)
    shutil.rmtree(tmp, ignore_errors=True)


def write_json(path: str | os.PathLike, obj: Any, schema: str | None) -> Path:
    """Validate ``obj`` against ``schema`` (unless None) and write it atomically."""
    _finite(obj)
    if schema is not None:
        validate(obj, schema, path=path)
    atomic_write_bytes(path, (json.dumps(obj, indent=1) + "\n").encode())
    return Path(path)


class _NonFinite:
    """Stands, while parsing, for a NaN / Infinity / overflowing number (found after by its path)."""

    __slots__ = ("text",)

    def __init__(self, text: str):
        self.text = text


def _find_non_finite(obj: Any, where: str = "$"):
    if isinstance(obj, _NonFinite):
        return where, obj.text
    if isinstance(obj, dict):
        items = ((f"{where}.{k}", v) for k, v in obj.items())
    elif isinstance(obj, list):
        items = ((f"{where}[{i}]", v) for i, v in enumerate(obj))
    else:
        return None
    for w, v in items:
        hit = _find_non_finite(v, w)
        if hit:
            return hit
    return None


def parse_json_text(text: str, path: str) -> Any:
    """Parse JSON text strictly: NaN, Infinity and overflowing numbers (1e999)
    are refused with an InputError naming their JSON path (Python's json
    would read them; JSON has no such numbers)."""
    seen = []

    def constant(name):
        seen.append(name)
        return _NonFinite(name)

    def number(t):
        v = float(t)
        if math.isfinite(v):
            return v
        seen.append(t)
        return _NonFinite(t)

    try:
        obj = json.loads(text, parse_constant=constant, parse_float=number)
    except (json.JSONDecodeError, RecursionError) as e:
        raise InputError(f"not valid JSON ({e})", path=path,
                         fix="the file must be a JSON document") from None
    if seen:
        where, tok = _find_non_finite(obj) or ("$", seen[0])
        raise InputError(f"non-finite number {tok}", path=path, field=where,
                         fix="JSON numbers must be finite; write a finite value")
    return obj


#: Column separators a CSV may use: spreadsheets where the decimal mark is a comma
#: write ';', some tools a tab.
CSV_DELIMITERS = ",;\t"


def read_csv_rows(path: str | os.PathLike, what: str = "CSV file") -> tuple[list[str], list[tuple[int, dict]]]:
    """The header (stripped, lower case) and rows of a CSV file: (line number, dict of stripped strings).

    The separator is the one of :data:`CSV_DELIMITERS` that the first line holds most of; a
    byte-order mark is dropped; blank rows are skipped (a row's line number is that of its
    first line, a quoted cell across lines counted). Missing cells are ``""``.
    """
    import csv
    import io

    text = read_text(path, what)
    first = next((ln for ln in text.splitlines() if ln.strip()), "")
    reader = csv.reader(io.StringIO(text, newline=""), delimiter=max(CSV_DELIMITERS, key=first.count))
    table, prev = [], 0
    for row in reader:
        start, prev = prev + 1, reader.line_num
        if any(c.strip() for c in row):
            table.append((start, row))
    if not table:
        return [], []
    header = [h.strip().lower() for h in table[0][1]]
    rows = [(k, {h: (row[i].strip() if i < len(row) else "") for i, h in enumerate(header)})
            for k, row in table[1:]]
    return header, rows


def read_text(path: str | os.PathLike, what: str = "file") -> str:
    """The text of a UTF-8 file; InputError (not a traceback) for a folder, a binary or unreadable file."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{what} not found", path=str(p), fix="check the path")
    if p.is_dir():
        raise InputError("is a folder, not a file", path=str(p), fix=f"give the {what} itself")
    try:
        # utf-8-sig: the byte-order mark Excel and Notepad put first is not text
        return p.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as e:
        raise InputError(f"not a text file (not UTF-8 at byte {e.start})", path=str(p),
                         fix=f"give the {what} as UTF-8 text") from None
    except OSError as e:
        raise InputError(e.strerror or str(e), path=str(p), fix="check the file and its permissions") from None


def read_json(path: str | os.PathLike, schema: str | None) -> Any:
    """Read a JSON file and validate it against ``schema`` (unless None).

    Strict: a folder, a binary file, invalid JSON and non-finite numbers
    (NaN, Infinity, 1e999) are refused with an InputError naming the file.
    """
    p = Path(path)
    obj = parse_json_text(read_text(p, "JSON file"), str(p))
    if schema is not None:
        validate(obj, schema, path=p)
    return obj
