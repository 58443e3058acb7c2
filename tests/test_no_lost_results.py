"""No lost results: an earlier run's directory is never silently replaced,
and a run's outputs are written completely or not at all."""

import json
import os

import numpy as np
import pytest

from ptsf_drake import run
from ptsf_drake.baxter import outputs
from ptsf_drake.baxter.scenario import Scenario
from ptsf_drake.errors import PtsfError


@pytest.fixture
def short(tmp_path):
    """A 0.2-s scenario file: the outputs are real, the run is cheap."""
    path = tmp_path / "short.yaml"
    path.write_text("sim_duration_s: 0.2\n")
    return ["--scenario", str(path), "--quiet"]


def _exit_2(capsys, argv) -> str:
    with pytest.raises(SystemExit) as e:
        run.main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    return err


def _complete(out, sim_duration_s=0.2):
    """Both files are there and whole: the JSON parses, the arrays load."""
    assert sorted(p.name for p in out.iterdir()) == [
        "log.npz",
        "replay.html",
        "summary.json",
    ]
    summary = json.loads((out / "summary.json").read_text())
    with np.load(out / "log.npz") as data:
        assert data["t"].size == round(sim_duration_s / 1e-3) + 1
        assert data["q"].shape == (data["t"].size, 7)
    return summary


def test_a_non_empty_directory_is_refused_without_overwrite(tmp_path, short, capsys):
    out = tmp_path / "earlier"
    out.mkdir()
    (out / "summary.json").write_text("earlier results\n")
    err = _exit_2(capsys, [*short, "--output-dir", str(out)])
    assert "already holds files; pass --overwrite" in err
    assert [p.name for p in out.iterdir()] == ["summary.json"]
    assert (out / "summary.json").read_text() == "earlier results\n"


def test_overwrite_replaces_the_whole_directory(tmp_path, short, capsys):
    out = tmp_path / "earlier"
    out.mkdir()
    (out / "stale.txt").write_text("from an older run\n")
    assert run.main([*short, "--output-dir", str(out), "--overwrite"]) == 0
    summary = _complete(out)  # the stale file is gone, the new run is whole
    assert summary["scenario"]["sim_duration_s"] == 0.2
    assert f"wrote {out}/summary.json" in capsys.readouterr().out


def test_an_empty_directory_is_used(tmp_path, short):
    out = tmp_path / "empty"
    out.mkdir()
    assert run.main([*short, "--output-dir", str(out)]) == 0
    _complete(out)


def test_an_output_path_that_is_a_file_is_refused(tmp_path, short, capsys):
    out = tmp_path / "file"
    out.write_text("x")
    assert "exists and is not a directory" in _exit_2(
        capsys, [*short, "--output-dir", str(out)]
    )
    assert out.read_text() == "x"


def test_default_directories_never_collide(tmp_path):
    first = outputs.default_output_dir(Scenario(), root=tmp_path)
    first.mkdir(parents=True)
    second = outputs.default_output_dir(Scenario(), root=tmp_path)
    assert second != first and not second.exists()
    assert second.name.startswith(first.name)


def _no_temporaries(parent):
    assert not [p for p in parent.iterdir() if p.name.startswith(".")]


def test_a_failing_writer_leaves_no_partial_output(tmp_path):
    def fail(path):
        raise OSError("disk full")

    files = {"summary.json": lambda p: p.write_text("{}"), "log.npz": fail}
    new = tmp_path / "new"
    with pytest.raises(OSError, match="disk full"):
        outputs.write_outputs(new, files, overwrite=False)
    assert not new.exists()
    old = tmp_path / "old"
    old.mkdir()
    (old / "summary.json").write_text("earlier")
    with pytest.raises(OSError, match="disk full"):
        outputs.write_outputs(old, files, overwrite=True)
    assert (old / "summary.json").read_text() == "earlier"  # still the old run
    _no_temporaries(tmp_path)


def test_a_directory_that_appears_during_the_run_is_not_replaced(tmp_path):
    out = tmp_path / "raced"
    out.mkdir()
    (out / "theirs.txt").write_text("another run's output")
    with pytest.raises(PtsfError, match="appeared while running; not replaced"):
        outputs.write_outputs(out, {"a.txt": lambda p: p.write_text("mine")}, False)
    assert [p.name for p in out.iterdir()] == ["theirs.txt"]
    _no_temporaries(tmp_path)


def test_cli_write_failure_exits_2_and_leaves_nothing(
    tmp_path, short, capsys, monkeypatch
):
    def full_disk(path, **arrays):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez_compressed", full_disk)
    out = tmp_path / "run"
    err = _exit_2(capsys, [*short, "--output-dir", str(out)])
    assert "cannot write the output" in err and "No space left" in err
    assert not out.exists()
    _no_temporaries(tmp_path)


def test_a_failed_simulation_writes_nothing(tmp_path, short, monkeypatch):
    def crash(scenario, *, quiet=False):
        raise RuntimeError("the simulation failed")

    monkeypatch.setattr(run, "run_one", crash)
    out = tmp_path / "run"
    with pytest.raises(RuntimeError, match="the simulation failed"):
        run.main([*short, "--output-dir", str(out)])
    assert not out.exists()
    assert os.listdir(tmp_path) == ["short.yaml"]
