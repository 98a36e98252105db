"""The xspine-data CLI: exit codes and summaries (typer's CliRunner)."""

from pathlib import Path

import pytest
from helpers import TINY_MANIFEST, TINY_PIPELINE
from typer.testing import CliRunner

from xspine_data.cli import app
from xspine_model.cli import app as model_app

TINY = ["--manifest", str(TINY_MANIFEST), "--pipeline", str(TINY_PIPELINE)]
runner = CliRunner()


def test_build_status_verify_gc(tmp_path):
    store = str(tmp_path / "store")
    r = runner.invoke(app, ["build", *TINY, "--store", store, "--workers", "1"])
    assert r.exit_code == 0, r.output
    assert "import: 2 built, 0 reused, 0 failed" in r.output
    assert "ssm: 3 built" in r.output and "plan: 4 built" in r.output and "trajectories 8 rows" in r.output
    assert "episodes: 8 built" in r.output and "episodes 8 rows, splits 2 rows" in r.output
    r = runner.invoke(app, ["build", *TINY, "--store", store, "--dry-run"])
    assert r.exit_code == 0 and "2 cached, 0 to build" in r.output
    assert "plan: 4 units: 4 cached, 0 to build" in r.output
    r = runner.invoke(app, ["status", "--store", store])
    assert r.exit_code == 0 and "import: 2 planned, 2 built, 0 missing, 0 failed" in r.output
    r = runner.invoke(app, ["verify", "--store", store])
    assert r.exit_code == 0 and "verified 17 objects: 0 problem(s)" in r.output
    r = runner.invoke(app, ["gc", "--store", store])
    assert r.exit_code == 0 and "gc: 0 objects, 0 temporaries" in r.output
    r = runner.invoke(model_app, ["info", "--store", store])
    assert r.exit_code == 0 and "2 subjects, 4 vertebrae" in r.output
    png = tmp_path / "plan.png"
    r = runner.invoke(app, ["show", "tiny-01/L1", "--out", str(png), "--store", store])
    assert r.exit_code == 0 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    r = runner.invoke(app, ["show", "tiny-01/T4", "--out", str(png), "--store", store])
    assert r.exit_code == 1 and "not in the trajectories table" in r.output
    for name in ("ep.png", "ep.gif"):
        r = runner.invoke(
            app, ["show", "tiny-01/L1/left/0", "--out", str(tmp_path / name), "--store", store, "--every", "4"]
        )
        assert r.exit_code == 0, r.output
    assert (tmp_path / "ep.png").read_bytes()[:4] == b"\x89PNG" and (tmp_path / "ep.gif").read_bytes()[:6] == b"GIF89a"
    r = runner.invoke(app, ["show", "tiny-01/L1/left/7", "--out", str(tmp_path / "x.png"), "--store", store])
    assert r.exit_code == 1 and "episode id" in r.output
    # damage one chunk: verify names the object and exits 1
    chunk = next(
        p for p in sorted(Path(store, "objects").rglob("*")) if p.is_file() and "c" in p.parts and "ct" in p.parts
    )
    data = bytearray(chunk.read_bytes())
    data[-1] ^= 0xFF
    chunk.write_bytes(bytes(data))
    r = runner.invoke(app, ["verify", "--store", store])
    assert r.exit_code == 1 and "object import/" in r.output


def test_build_with_a_bad_row_exits_1_and_names_it(tmp_path):
    m = tmp_path / "m.csv"
    m.write_text('subject,ct,seg\nok,"phantom:seed=1,levels=L1,inplane=1.5",\nbad,nothere.nii.gz,nothere-seg.nii.gz\n')
    r = runner.invoke(
        app,
        [
            "build",
            "--manifest",
            str(m),
            "--pipeline",
            TINY[3],
            "--store",
            str(tmp_path / "s"),
            "-j",
            "1",
            "--until",
            "import",
        ],
    )
    assert r.exit_code == 1
    assert "FAILED import/bad" in r.output and "nothere.nii.gz" in r.output and "does not exist" in r.output
    assert "import: 1 built, 0 reused, 1 failed" in r.output
    dry = ["build", "--manifest", str(m), "--pipeline", TINY[3], "--store", str(tmp_path / "d"), "--dry-run"]
    r = runner.invoke(app, dry)  # a dry run says what would fail, and its exit status says it too
    assert r.exit_code == 1 and "FAILED import/bad" in r.output and "1 unit(s) would fail" in r.output
    assert not (tmp_path / "d").exists()
    m.write_text('subject,ct,seg\nok,"phantom:seed=1,levels=L1,inplane=1.5",\n')
    assert runner.invoke(app, dry).exit_code == 0


def test_config_errors_exit_1(tmp_path):
    p = tmp_path / "p.toml"
    p.write_text("[import]\nbogus = 1\n")
    r = runner.invoke(app, ["build", "--manifest", TINY[1], "--pipeline", str(p), "--store", str(tmp_path / "s")])
    assert r.exit_code == 1 and "unknown key 'bogus'" in r.output
    r = runner.invoke(app, ["status", "--store", str(tmp_path / "nothing")])
    assert r.exit_code == 1 and "no store" in r.output


def test_phantom_command_writes_a_buildable_manifest(tmp_path):
    out = tmp_path / "ph"
    r = runner.invoke(
        app, ["phantom", str(out), "--subjects", "2", "--seed", "3", "--levels", "L1", "--format", "folder"]
    )
    assert r.exit_code == 0, r.output
    assert (out / "phantom-000" / "segmentations" / "vertebrae_L1.nii.gz").exists()
    assert (out / "phantom-001" / "truth.json").exists()
    r = runner.invoke(
        app,
        [
            "build",
            "--manifest",
            str(out / "manifest.csv"),
            "--pipeline",
            TINY[3],
            "--store",
            str(tmp_path / "s"),
            "-j",
            "1",
            "--until",
            "import",
        ],
    )
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["phantom", str(out), "--format", "nifti"])
    assert r.exit_code == 1 and "--format" in r.output


def test_a_bad_scheduler_is_one_line_and_exit_1(tmp_path):
    r = runner.invoke(
        app, ["build", *TINY, "--store", str(tmp_path / "s"), "--scheduler", "local:two", "--until", "import"]
    )
    assert r.exit_code == 1 and "Expected a scheduler local:N" in r.output and "Traceback" not in r.output
    assert r.output.strip().endswith("[--scheduler]")  # the library names the option, the CLI its flag
    assert not (tmp_path / "s").exists()  # refused before the lock (which would create the store folder)


def test_a_typo_names_the_closest_stage_and_the_flag(tmp_path):
    r = runner.invoke(app, ["build", *TINY, "--store", str(tmp_path / "s"), "--until", "splitz"])
    assert r.exit_code == 1 and "Did you mean 'splits'?" in r.output and "[--until]" in r.output
    assert len(r.output.strip().splitlines()) == 1


def test_typod_config_keys_suggest_the_closest_valid_one(tmp_path):
    from xspine_data.config import parse_pipeline
    from xspine_data.errors import ConfigError
    from xspine_model.config import RunConfig

    with pytest.raises(ConfigError, match="Did you mean 'spacing_mm'"):
        parse_pipeline("[import]\nspacing_m = 1.0\n", "p.toml")
    with pytest.raises(ConfigError, match="Did you mean 'episodes'"):
        parse_pipeline("[episode]\nsteps = 10\n", "p.toml")
    with pytest.raises(ConfigError, match="Did you mean 'epochs'"):
        RunConfig.from_dict({"model": {"preset": "study"}, "train": {"epoch": 3}}, "r.toml")


def test_a_misspelt_manifest_column_suggests_the_right_one(tmp_path):
    from xspine_data.errors import ManifestError
    from xspine_data.manifest import read_manifest

    p = tmp_path / "m.csv"
    p.write_text("subject,ct,sge\na,phantom:seed=1,\n")
    with pytest.raises(ManifestError, match="Did you mean 'seg'"):
        read_manifest(p)


def test_an_unknown_episode_id_is_unquoted_and_suggests_one(tiny_store, tmp_path):
    r = runner.invoke(app, ["show", "tiny-01/L1/left/9", "--store", str(tiny_store), "--out", str(tmp_path / "e.png")])
    assert r.exit_code == 1 and "Got 'tiny-01/L1/left/9' instead. Did you mean 'tiny-01/L1/left/0'?" in r.output
    assert not r.output.startswith("error: '")


def test_status_lists_stages_in_order_and_the_splits_rows(tiny_store):
    r = runner.invoke(app, ["status", "--store", str(tiny_store)])
    assert r.exit_code == 0, r.output
    firsts = [line.split(":")[0] for line in r.output.splitlines() if not line.startswith((" ", "last", "objects"))]
    assert firsts[:5] == ["import", "ssm", "plan", "episodes", "splits"], r.output
    assert "splits: 2 rows in splits (train" in r.output and "0 planned" not in r.output.split("splits:")[1]


def test_a_build_without_a_terminal_prints_a_line_per_unit(tmp_path):
    r = runner.invoke(app, ["build", *TINY, "--store", str(tmp_path / "s"), "--workers", "1", "--until", "import"])
    assert r.exit_code == 0, r.output
    assert "  import 1/2 built tiny-01" in r.output and "  import 2/2 built tiny-02" in r.output


@pytest.mark.parametrize("cli", [app, model_app], ids=["xspine-data", "xspine-model"])
def test_every_option_has_help_and_help_prints_it_literally(cli):
    """Every option of every command says what it does, and --help prints each text as written:
    brackets too ("xspine[dask]", "[model] kind"), which rich markup would swallow."""
    import click
    import typer

    group = typer.main.get_command(cli)
    assert group.commands
    for name, cmd in group.commands.items():
        for p in cmd.params:
            if isinstance(p, click.Option):
                assert p.help and p.help.strip(), f"{name} {p.opts[0]} has no help"
        out = " ".join(runner.invoke(cli, [name, "--help"], terminal_width=200).output.split())
        for p in cmd.params:
            text = " ".join((getattr(p, "help", None) or "").split())
            for term in (w for w in text.split() if "[" in w):
                assert term in out, f"{name} --help lost {term!r}"
