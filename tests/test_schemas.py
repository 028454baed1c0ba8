"""Every data_schema/*.schema.json is a valid, versioned schema; stage outputs validate against them.

The demo's own files are validated in tests/test_demo.py (they need the
whole pipeline); here each stage's writer is called on a tiny input.
"""
import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from vpcalib.core.errors import InputError
from vpcalib.core.io import SCHEMA_DIR, read_json, validate, write_json

SCHEMAS = sorted(SCHEMA_DIR.glob("*.schema.json"))
#: The files that cross a boundary (issue 8): each must have a schema.
REQUIRED = ("chord_library", "player", "synth_truth", "camera", "annotations", "measurements",
            "calibration", "posterior_summary", "pose_table", "frames", "demo_summary")


def test_every_boundary_file_has_a_schema():
    names = {p.name[: -len(".schema.json")] for p in SCHEMAS}
    assert set(REQUIRED) <= names, sorted(set(REQUIRED) - names)


@pytest.mark.parametrize("path", SCHEMAS, ids=lambda p: p.name)
def test_schema_is_valid_and_versioned(path):
    doc = json.loads(path.read_text())
    cls = jsonschema.validators.validator_for(doc)
    cls.check_schema(doc)
    name = path.name[: -len(".schema.json")]
    assert doc["$id"] == f"https://vpcalib.example/data_schema/{name}.schema.json"
    assert "version 1" in doc["title"]
    assert doc.get("$schema", "").startswith("https://json-schema.org/")
    # Every vpcalib file names its format and version (the chord library is
    # the open chord-database layout and carries neither).
    if name != "chord_library":
        props = doc.get("properties", {})
        branches = doc.get("oneOf", []) + doc.get("anyOf", [])
        assert "version" in props or any("version" in b.get("properties", {}) for b in branches), name


def test_schema_refs_resolve():
    # validate() builds the registry of all schemas; a broken $ref raises here.
    for p in SCHEMAS:
        name = p.name[: -len(".schema.json")]
        with pytest.raises(InputError):
            validate(12345, name)   # not an object: every schema rejects it


# --------------------------------------------------------------------------- stage examples

@pytest.fixture(scope="module")
def table_doc(builtin_library, hand, neck):
    from vpcalib.core.chords import select
    from vpcalib.core.params import paper
    from vpcalib.core.table import build_table

    return build_table(select(builtin_library, ["C", "G"]), paper(), hand, neck)


def test_examples_validate(tmp_path, table_doc):
    from vpcalib.calibration.config import make_config
    from vpcalib.core.chords import BUILTIN_PATH
    from vpcalib.core.player import default_player
    from vpcalib.motion.animate import animate_progression, frames_to_json, load_progression, paper_motion
    from vpcalib.photos.synth import default_camera

    examples = {
        "chord_library": json.loads(Path(BUILTIN_PATH).read_text()),
        "player": default_player().to_json(),
        "camera": default_camera().to_json(),
        "pose_table": table_doc,
        "calibration_config": make_config(),
    }
    prog = load_progression("C:0.5 G:0.5")
    frames, _, _ = animate_progression(table_doc, prog, 8.0)
    examples["frames"] = frames_to_json(frames, prog, 8.0, paper_motion(), "table.json")
    for name, doc in examples.items():
        p = write_json(tmp_path / f"{name}.json", doc, name)     # validates, atomic
        assert read_json(p, name) == json.loads(p.read_text())
    assert not list(tmp_path.glob(".*.tmp"))


def test_bad_file_names_file_and_json_path(tmp_path, table_doc):
    doc = json.loads(json.dumps(table_doc))
    doc["positions"][1]["a"] = "not a matrix"
    p = tmp_path / "bad_table.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(InputError) as e:
        read_json(p, "pose_table")
    line = e.value.one_line()
    assert "bad_table.json" in line and "$.positions[1].a" in line


def test_writer_refuses_invalid_and_leaves_no_file(tmp_path, table_doc):
    doc = json.loads(json.dumps(table_doc))
    del doc["positions"]
    with pytest.raises(InputError):
        write_json(tmp_path / "t.json", doc, "pose_table")
    assert not list(tmp_path.iterdir())
    with pytest.raises(ValueError):
        bad = json.loads(json.dumps(table_doc))
        bad["positions"][0]["energy"] = float(np.nan)
        write_json(tmp_path / "t.json", bad, "pose_table")
    assert not list(tmp_path.iterdir())
