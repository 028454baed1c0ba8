"""vpcalib installs as a package: the wheel carries its schemas and built-in data,
and a command run from the unpacked wheel, outside the checkout, works."""
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    out = tmp_path_factory.mktemp("wheel")
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                        "--quiet", "-w", str(out), str(ROOT)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    (whl,) = out.glob("vpcalib-*.whl")
    return whl


def test_top_level_schemas_are_the_packaged_ones():
    top = sorted(p.name for p in (ROOT / "data_schema").glob("*.schema.json"))
    pkg = sorted(p.name for p in (ROOT / "vpcalib" / "data" / "schema").glob("*.schema.json"))
    assert top == pkg
    for name in top:
        a = (ROOT / "data_schema" / name).read_bytes()
        b = (ROOT / "vpcalib" / "data" / "schema" / name).read_bytes()
        assert a == b, f"data_schema/{name} differs from vpcalib/data/schema/{name}: copy one over the other"


def test_wheel_holds_schemas_data_and_every_package(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for p in (ROOT / "vpcalib" / "data" / "schema").glob("*.schema.json"):
        assert f"vpcalib/data/schema/{p.name}" in names
    assert "vpcalib/data/chords_builtin.json" in names
    for f in ("index.html", "viewer.js", "vendor/three/three.module.js", "vendor/three/three.core.js",
              "vendor/three/LICENSE"):
        assert f"vpcalib/live/static/{f}" in names
    for init in (ROOT / "vpcalib").rglob("__init__.py"):
        assert init.relative_to(ROOT).as_posix() in names
    assert not any(n.startswith(("tests/", "data_schema/", "scripts/")) for n in names)


def test_command_runs_from_the_unpacked_wheel_outside_the_checkout(wheel, tmp_path):
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    work = tmp_path / "elsewhere"
    work.mkdir()
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import vpcalib; "
            "assert vpcalib.__file__.startswith(sys.argv[1]), vpcalib.__file__; "
            "from vpcalib.cli.main import main; "
            "sys.exit(main(['table', '--chords', 'builtin', '--select', 'C,G', '--params', 'paper', "
            "'--out', 't.json', '--quiet']))")
    env = dict(os.environ, PYTHONPATH="")
    r = subprocess.run([sys.executable, "-c", code, str(site)], cwd=work, capture_output=True,
                       text=True, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    table = json.loads((work / "t.json").read_text())
    assert [p["id"] for p in table["positions"]] == ["C", "G"]
    assert all(p["status"] == "ok" for p in table["positions"])
