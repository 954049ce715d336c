"""Output folders written whole: a run replaces the folder with exactly its own files,
a failed or interrupted run leaves the previous one byte for byte, and a folder holding anything a
run did not write (``--out .``) is refused before any work."""

from __future__ import annotations

import json

import pytest

from planner.cli import main
from planner.core.errors import ConfigError
from planner.core.out_folder import OutputFolder

OWNED = ("plan.json", "summary.json", "insertion.png")


def _snapshot(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_a_run_replaces_the_folder_with_its_own_files_only(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "plan.json").write_text("old")
    (out / "insertion.png").write_text("a figure of the earlier plan")
    with OutputFolder(out, OWNED) as staging:
        assert staging.parent == tmp_path and staging != out
        (staging / "plan.json").write_text("new")
        assert (out / "plan.json").read_text() == "old"  # nothing moves before the run is done
    assert _snapshot(out) == {"plan.json": b"new"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no staging or old folder left


def test_a_failed_or_interrupted_run_leaves_the_old_folder_as_it_was(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "plan.json").write_text("old")
    before = _snapshot(out)
    for exc in (RuntimeError("solver died"), KeyboardInterrupt()):
        with pytest.raises(type(exc)), OutputFolder(out, OWNED) as staging:
            (staging / "plan.json").write_text("half")
            raise exc
        assert _snapshot(out) == before and sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_a_folder_that_is_not_a_runs_is_refused_before_any_work(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    (tmp_path / "plan.json").write_text("{}")
    with pytest.raises(ConfigError, match=r"holds files espin did not write \(notes.txt\)"):
        OutputFolder(tmp_path, OWNED)
    with pytest.raises(ConfigError, match="is a file"):
        OutputFolder(tmp_path / "notes.txt", OWNED)
    assert (tmp_path / "notes.txt").read_text() == "mine"
    with OutputFolder(tmp_path / "new" / "deep", OWNED) as staging:  # parents made as needed
        (staging / "plan.json").write_text("{}")
    assert (tmp_path / "new" / "deep" / "plan.json").is_file()


def test_espin_plan_leaves_no_figure_of_an_earlier_plan(tmp_path, capsys):
    """A phantom plan's insertion.png beside a new --bench plan would be read as this plan's."""
    out = tmp_path / "plan"
    assert main(["plan", "--bench", "--out", str(out), "--json", "--figures"]) == 0
    (out / "insertion.png").write_bytes((out / "sweep_deposition.png").read_bytes())  # as a phantom plan left it
    assert main(["plan", "--bench", "--out", str(out), "--json", "--figures"]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert sorted(p.name for p in out.iterdir()) == ["plan.json", "summary.json", "sweep_deposition.png",
                                                    "sweep_timeseries.png"]
    assert printed["plan_path"] == str(out / "plan.json")
    summary = json.loads((out / "summary.json").read_text())
    assert all(v.startswith(str(out)) and (out / v.split("/")[-1]).is_file() for v in summary["figures"].values())
    (out / "mine.txt").write_text("keep")
    assert main(["plan", "--bench", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "mine.txt" in err[0] and (out / "mine.txt").read_text() == "keep"


def test_espin_plan_draws_figures_unless_told_not_to(tmp_path, capsys):
    """--no-figures: plan.json and summary.json only, said in the summary; --figures with
    --no-figures is refused."""
    out = tmp_path / "plan"
    assert main(["plan", "--bench", "--out", str(out), "--no-figures"]) == 0
    assert "figures: none (--no-figures)" in capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == ["plan.json", "summary.json"]
    assert json.loads((out / "summary.json").read_text())["figures"] == {}
    with pytest.raises(SystemExit) as e:
        main(["plan", "--bench", "--out", str(out), "--figures", "--no-figures"])
    assert e.value.code == 2
