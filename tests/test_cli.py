"""Command-line parsing details that Hydra alone gets wrong."""

import sys

from pipeline.cli import flags_first


def test_flags_move_before_overrides_keeping_their_values():
    assert flags_first(["stage=a", "-m", "decoder.tap=L8_s34,L15_s34"]) == [
        "-m",
        "stage=a",
        "decoder.tap=L8_s34,L15_s34",
    ]
    assert flags_first(["stage=a", "--cfg", "job", "x=1"]) == ["--cfg", "job", "stage=a", "x=1"]
    assert flags_first(["--info", "defaults", "a=1"]) == ["--info", "defaults", "a=1"]
    assert flags_first(["--info", "a=1"]) == ["--info", "a=1"]
    assert flags_first(["a=-1", "+b=2", "~c"]) == ["a=-1", "+b=2", "~c"]


def test_ctrl_c_exits_130_saying_how_to_resume(tmp_path, monkeypatch, capsys):
    from pipeline import cli

    def interrupted(cfg):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "run_job", interrupted)
    monkeypatch.setattr(sys, "argv", ["python -m pipeline"])
    assert cli.main(["run", "stage=decode", f"paths.root={tmp_path}"]) == 130
    assert "interrupted; rerun the same command to resume" in capsys.readouterr().err


def test_a_job_run_without_its_stages_registered_is_refused_naming_the_import(tmp_path, monkeypatch, capsys):
    """pipeline/ never imports the stages (pipeline/__main__.py does): a caller that drives the CLI
    from Python without importing them gets exit 2 saying so, not "unknown stage" or a silent no-op."""
    from pipeline import dag
    from pipeline.cli import run_job, status_job
    from pipeline.config import load_config

    monkeypatch.setattr(dag, "REGISTRY", {})
    cfg = load_config([f"paths.root={tmp_path / 'run'}"])
    for job in (run_job, status_job):
        assert job(cfg) == 2
        assert "no stage is registered: import the `stages` package" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
