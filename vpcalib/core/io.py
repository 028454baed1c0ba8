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


def validate(obj: Any, schema: str, *, path: str | os.PathLike = "<data>") -> None:
    """Validate ``obj`` against a schema; raise InputError naming the JSON path."""
    errors = sorted(_validator(schema).iter_errors(obj), key=lambda e: list(e.absolute_path))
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


def publish(tmp: str | os.PathLike, path: str | os.PathLike) -> None:
    """Move a finished temporary file onto ``path`` (atomic rename).

    mkstemp makes files 0600; this gives the file the mode a plain ``open()``
    would, so outputs are readable like any other file.
    """
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, path)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file in the same folder + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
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


def write_json(path: str | os.PathLike, obj: Any, schema: str | None) -> Path:
    """Validate ``obj`` against ``schema`` (unless None) and write it atomically."""
    _finite(obj)
    if schema is not None:
        validate(obj, schema, path=path)
    atomic_write_bytes(path, (json.dumps(obj, indent=1) + "\n").encode())
    return Path(path)


def read_json(path: str | os.PathLike, schema: str | None) -> Any:
    """Read a JSON file and validate it against ``schema`` (unless None)."""
    p = Path(path)
    if not p.exists():
        raise InputError("file not found", path=str(p), fix="check the path")
    try:
        obj = json.loads(p.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"not valid JSON ({e})", path=str(p),
                         fix="the file must be a JSON document") from None
    if schema is not None:
        validate(obj, schema, path=p)
    return obj
