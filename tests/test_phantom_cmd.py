"""``espin phantom generate|info``: the --json contract, seed ranges, one-line errors."""

from __future__ import annotations

import json

import pytest

from planner.cli import main
from planner.cli.phantom_generate import parse_seeds
from planner.core.errors import ConfigError
from planner.world.phantom import DEFAULT_PHANTOM


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("ESPIN_CACHE_DIR", str(tmp_path / "cache"))


def test_parse_seeds():
    assert parse_seeds("7") == [7]
    assert parse_seeds("1..4") == [1, 2, 3, 4]
    for bad in ("a", "3..1", "-2", "1..", "1...3"):
        with pytest.raises(ConfigError):
            parse_seeds(bad)


def test_generate_range_writes_mesh_and_sidecar_each(tmp_path, capsys):
    rc = main(["phantom", "generate", "--seed", "3..4", "--generations", "1", "--out", str(tmp_path / "c"), "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert [w["seed"] for w in out["written"]] == [3, 4]
    for w in out["written"]:
        side = json.loads(open(w["sidecar"]).read())
        assert side["provenance"]["seed"] == w["seed"]
        assert side["provenance"]["command"].startswith(f"espin phantom generate --seed {w['seed']}")
        assert (tmp_path / "c" / f"bronchus_s{w['seed']:03d}.stl").stat().st_size == w["bytes"]


def test_generate_refuses_a_file_for_several_seeds(tmp_path, capsys):
    rc = main(["phantom", "generate", "--seed", "1..2", "--out", str(tmp_path / "x.stl")])
    assert rc == ConfigError.exit_code
    err = capsys.readouterr().err
    assert "give a folder" in err and err.count("\n") == 1
    assert not (tmp_path / "x.stl").exists()


def test_info_json_contract(tmp_path, capsys):
    rc = main(["phantom", "info", str(DEFAULT_PHANTOM), "--json", "--out", str(tmp_path)])
    assert rc == 0
    info = json.loads(capsys.readouterr().out)
    assert info["units"] == "mm"
    assert len(info["entry"]["origin_mm"]) == 3 and len(info["entry"]["axis"]) == 3
    keys = {"name", "parent", "generation", "length_mm", "min_radius_mm", "mean_radius_mm"}
    assert info["branches"] and all(keys <= set(b) for b in info["branches"])
    assert info["branches"][0]["name"] == "Trachea" and info["branches"][0]["parent"] is None
    names = {b["name"] for b in info["branches"]}
    assert info["targets"] and all({"name", "point_mm"} <= set(t) for t in info["targets"])
    assert {t["name"] for t in info["targets"]} <= names
    assert (tmp_path / "default_tree.png").stat().st_size > 10_000


def test_info_bad_mesh_is_one_line_with_exit_code(tmp_path, capsys):
    p = tmp_path / "broken.stl"
    p.write_bytes(b"")
    rc = main(["phantom", "info", str(p), "--json"])
    assert rc == 3
    cap = capsys.readouterr()
    assert json.loads(cap.out)["error"]["reason"] == "mesh"
    assert cap.err.count("\n") == 1 and "empty" in cap.err
