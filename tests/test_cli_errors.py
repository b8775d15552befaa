"""Bad paths and files on the command line: one line `error: ...` naming the path, exit 1, no traceback,
and nothing computed first; the one TOML reader; `--help` and `--version`.

"Before anything expensive" is checked by construction, not by a clock: every
entry point that loads parameters, builds a controller, simulates or reads a
log is replaced by a function that records the call, and the tests assert
that none was called and that no output was created.
"""

from __future__ import annotations

import argparse
import tomllib
from importlib import metadata
from pathlib import Path

import pytest

from hopopt import fileio
from hopopt.cli import build_parser, package_version
from hopopt.cli import main as cli_main

REPO = Path(__file__).resolve().parents[1]

# The work each command would start after its output check: none may run when the check fails.
EXPENSIVE = (
    "hopopt.cli.load", "hopopt.cli_stability.load", "hopopt.cli_export.load",
    "hopopt.experiment.run", "hopopt.experiment.compare", "hopopt.experiment.simulate_request",
    "hopopt.sim.loop.simulate", "hopopt.codegen.codegen_main", "hopopt.analysis.leg_report.leg_report",
    "hopopt.sweep.spec.load_spec", "hopopt.sweep.engine.run_sweep", "hopopt.viz.scene.load_run",
)  # fmt: skip


@pytest.fixture
def started(monkeypatch):
    """The list of expensive entry points that were called (each replaced by a recorder that fails the command)."""
    calls: list[str] = []
    for target in EXPENSIVE:

        def recorder(*args, _target=target, **kwargs):
            calls.append(_target)
            raise RuntimeError(f"{_target} ran before the output check")

        monkeypatch.setattr(target, recorder)
    return calls


def _one_error_line(capsys) -> str:
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert "Traceback" not in err, err
    assert err.count("\n") == 0, err
    assert err.startswith("error: "), err
    return err


# --------------------------------------------------------------------------- #
# The bad output paths, made under tmp_path
# --------------------------------------------------------------------------- #


def _read_only_folder(tmp_path: Path, monkeypatch) -> Path:
    """A folder nothing can be written in: chmod 0555, and `_writable` says no for it (root ignores the mode bits)."""
    ro = tmp_path / "read_only"
    ro.mkdir()
    ro.chmod(0o555)
    real = fileio._writable
    monkeypatch.setattr(fileio, "_writable", lambda folder: Path(folder).resolve() != ro.resolve() and real(folder))
    return ro


def _bad_folder(case: str, tmp_path: Path, monkeypatch) -> tuple[Path, str]:
    """(a bad --out folder, the words of its error)."""
    if case == "a file":
        afile = tmp_path / "afile"
        afile.write_text("keep me")
        return afile, "exists and is not a folder"
    if case == "missing parent":
        return tmp_path / "no_such_folder" / "out", "parent folder"
    if case == "parent is a file":
        afile = tmp_path / "afile"
        afile.write_text("keep me")
        return afile / "out", "is not a folder"
    if case == "unwritable parent":
        return _read_only_folder(tmp_path, monkeypatch) / "out", "not writable"
    raise AssertionError(case)


def _bad_file(case: str, tmp_path: Path, monkeypatch) -> tuple[Path, str]:
    """(a bad output file path, the words of its error)."""
    if case == "a folder":
        folder = tmp_path / "a_folder.json"
        folder.mkdir()
        return folder, "is a folder"
    if case == "missing parent":
        return tmp_path / "no_such_folder" / "out.json", "parent folder"
    if case == "parent is a file":
        afile = tmp_path / "afile"
        afile.write_text("keep me")
        return afile / "out.json", "is not a folder"
    if case == "unwritable parent":
        return _read_only_folder(tmp_path, monkeypatch) / "out.json", "not writable"
    raise AssertionError(case)


FOLDER_CASES = ("a file", "missing parent", "parent is a file", "unwritable parent")
FILE_CASES = ("a folder", "missing parent", "parent is a file", "unwritable parent")

# argv with OUT where the bad folder goes.
FOLDER_COMMANDS = {
    "run": ["run", "indoor", "--duration", "1", "--no-progress", "--out", "OUT"],
    "compare": ["compare", "indoor", "--seeds", "0", "--duration", "1", "--no-progress", "--out", "OUT"],
    "leg report": ["leg", "report", "--out", "OUT"],
    "codegen": ["codegen", "--no-build", "--out", "OUT"],
    "stability margins": ["stability", "margins", "--out", "OUT"],
    "stability orbit": ["stability", "orbit", "--no-progress", "--workers", "1", "--out", "OUT"],
    "stability map": ["stability", "map", "--x", "hfa.K_R_flight=10:100:2", "--no-progress", "--out", "OUT"],
    "sweep": ["sweep", "push_map", "--workers", "0", "--no-progress", "--out", "OUT"],
}
# argv with FILE where the bad file goes (GOOD: a valid, not yet existing output folder).
FILE_COMMANDS = {
    "stability margins --json": ["stability", "margins", "--out", "GOOD", "--json", "FILE"],
    "stability orbit --json": ["stability", "orbit", "--no-progress", "--out", "GOOD", "--json", "FILE"],
    "stability map --json": ["stability", "map", "--x", "hfa.K_R_flight=10:100:2", "--out", "GOOD", "--json", "FILE"],
    "sweep --json": ["sweep", "push_map", "--workers", "0", "--out", "GOOD", "--json", "FILE"],
    "export mjcf --out": ["export", "mjcf", "--out", "FILE"],
    "export urdf --out": ["export", "urdf", "--out", "FILE"],
    "animate --out": ["animate", "RUN", "--format", "html", "--out", "FILE"],
}


def _snapshot(root: Path) -> set[Path]:
    return {p for p in root.rglob("*")}


@pytest.mark.parametrize("case", FOLDER_CASES)
@pytest.mark.parametrize("command", sorted(FOLDER_COMMANDS))
def test_a_bad_out_folder_is_one_line_naming_it_before_any_work(command, case, tmp_path, monkeypatch, capsys, started):
    out, words = _bad_folder(case, tmp_path, monkeypatch)
    before = _snapshot(tmp_path)
    argv = [str(out) if a == "OUT" else a for a in FOLDER_COMMANDS[command]]
    assert cli_main(argv) == 1
    line = _one_error_line(capsys)
    assert f"--out {out}" in line and words in line, line
    assert started == []  # no parameters loaded, no controller, no simulation, no log read
    assert _snapshot(tmp_path) == before  # nothing created
    if case in ("a file", "parent is a file"):
        assert (tmp_path / "afile").read_text() == "keep me"


@pytest.mark.parametrize("case", FILE_CASES)
@pytest.mark.parametrize("command", sorted(FILE_COMMANDS))
def test_a_bad_output_file_is_one_line_naming_it_before_any_work(command, case, tmp_path, monkeypatch, capsys, started):
    path, words = _bad_file(case, tmp_path, monkeypatch)
    good = tmp_path / "good_out"
    run_dir = tmp_path / "a_run"
    run_dir.mkdir()
    before = _snapshot(tmp_path)
    swap = {"FILE": str(path), "GOOD": str(good), "RUN": str(run_dir)}
    argv = [swap.get(a, a) for a in FILE_COMMANDS[command]]
    flag = argv[argv.index(str(path)) - 1]
    assert cli_main(argv) == 1
    line = _one_error_line(capsys)
    assert f"{flag} {path}" in line and words in line, line
    assert started == []
    assert _snapshot(tmp_path) == before


def _stub_run(monkeypatch) -> list[Path]:
    """`experiment.run` replaced by a stub that records its output folder and stops the command (exit 1)."""
    outs: list[Path] = []

    def stub(request, params, out_dir, **kwargs):
        outs.append(Path(out_dir))
        raise ValueError("stub: the output check passed")

    monkeypatch.setattr("hopopt.experiment.run", stub)
    monkeypatch.setattr("hopopt.cli.load", lambda path=None: None)
    return outs


def test_the_default_run_folder_may_need_its_parents_made(tmp_path, monkeypatch, capsys):
    """runs/SCENARIO_CONTROLLER_PLANT is made with its parents; a user-given --out needs an existing parent."""
    monkeypatch.chdir(tmp_path)
    outs = _stub_run(monkeypatch)
    assert cli_main(["run", "indoor", "--no-progress"]) == 1  # runs/ does not exist: fine for the default
    assert "stub: the output check passed" in _one_error_line(capsys)
    assert outs == [Path("runs/indoor_hfa_srb")]
    assert cli_main(["run", "indoor", "--no-progress", "--out", str(tmp_path / "new")]) == 1  # parent exists
    assert "stub" in _one_error_line(capsys)
    (tmp_path / "runs").write_text("not a folder")
    assert cli_main(["run", "indoor", "--no-progress"]) == 1
    line = _one_error_line(capsys)
    assert "runs/indoor_hfa_srb" in line and "runs is not a folder" in line, line
    assert len(outs) == 2


# --------------------------------------------------------------------------- #
# fileio's checks on their own
# --------------------------------------------------------------------------- #


def test_check_output_dir_cases(tmp_path):
    assert fileio.check_output_dir(tmp_path) == tmp_path  # an existing writable folder
    assert fileio.check_output_dir(tmp_path / "new") == tmp_path / "new"
    with pytest.raises(ValueError, match="parent folder .* does not exist"):
        fileio.check_output_dir(tmp_path / "a" / "b")
    assert fileio.check_output_dir(tmp_path / "a" / "b", create_parents=True) == tmp_path / "a" / "b"
    assert not (tmp_path / "a").exists()  # checks create nothing
    (tmp_path / "f").write_text("x")
    with pytest.raises(ValueError, match="exists and is not a folder"):
        fileio.check_output_dir(tmp_path / "f")
    with pytest.raises(ValueError, match="f is not a folder"):
        fileio.check_output_dir(tmp_path / "f" / "a" / "b", create_parents=True)
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="broken symbolic link"):
        fileio.check_output_dir(tmp_path / "dangling")
    with pytest.raises(ValueError) as info:  # flag=None: the message starts with the path itself
        fileio.check_output_dir(tmp_path / "f", flag=None)
    assert str(info.value).startswith(f"{tmp_path / 'f'}: exists")


def test_check_output_file_cases(tmp_path):
    assert fileio.check_output_file(tmp_path / "a.json") == tmp_path / "a.json"
    (tmp_path / "a.json").write_text("{}")
    assert fileio.check_output_file(tmp_path / "a.json") == tmp_path / "a.json"  # overwriting a file is fine
    with pytest.raises(ValueError, match="is a folder; give a file path"):
        fileio.check_output_file(tmp_path)
    with pytest.raises(ValueError, match="parent folder"):
        fileio.check_output_file(tmp_path / "no" / "a.json")
    with pytest.raises(ValueError, match="a.json is not a folder"):
        fileio.check_output_file(tmp_path / "a.json" / "b.json", flag="--json")
    if Path("/dev/null").exists():
        with pytest.raises(ValueError, match="not a regular file"):
            fileio.check_output_file("/dev/null")


# --------------------------------------------------------------------------- #
# The one TOML reader
# --------------------------------------------------------------------------- #


@pytest.fixture
def bad_tomls(tmp_path) -> dict[str, tuple[Path, str]]:
    """name -> (path, words of its error)."""
    folder = tmp_path / "folder.toml"
    folder.mkdir()
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    nul = tmp_path / "nul.toml"
    nul.write_bytes(b"a = 1\x00\n")
    syntax = tmp_path / "syntax.toml"
    syntax.write_text('name = "x"\n\nvalue = \n')
    return {
        "missing": (tmp_path / "missing.toml", "not found"),
        "folder": (folder, "is a directory"),
        "binary": (binary, "not a text TOML file (not UTF-8)"),
        "nul": (nul, "not a text TOML file"),
        "syntax": (syntax, "line 3"),
    }


def test_read_toml_names_the_file_and_raises_the_callers_error(bad_tomls):
    class MyError(ValueError):
        pass

    for name, (path, words) in bad_tomls.items():
        expected = FileNotFoundError if name == "missing" else MyError
        with pytest.raises(expected) as info:
            fileio.read_toml(path, "widget file", MyError)
        message = str(info.value)
        assert str(path) in message and "widget file" in message and words in message, message
    good = bad_tomls["syntax"][0].with_name("good.toml")
    good.write_text('a = 1\n[b]\nc = "d"\n')
    assert fileio.read_toml(good) == {"a": 1, "b": {"c": "d"}}


def test_every_loader_reads_through_read_toml(bad_tomls):
    """Parameters, scenarios, MPC settings, timing tables and sweep specs: their own error class, the file named."""
    from hopopt.mpc.settings import SettingsError, load_settings
    from hopopt.params import ParameterError, load
    from hopopt.sim.scenario import ScenarioError, load_scenario
    from hopopt.sweep.spec import SpecError, load_spec
    from hopopt.timing import TimingError, timing_table

    loaders = {load: ParameterError, load_scenario: ScenarioError, load_settings: SettingsError,
               timing_table: TimingError, load_spec: SpecError}  # fmt: skip
    for loader, error in loaders.items():
        for name in ("folder", "binary", "nul", "syntax"):
            path, words = bad_tomls[name]
            with pytest.raises(error) as info:
                loader(str(path))
            assert isinstance(info.value, ValueError)
            assert str(path) in str(info.value) and words in str(info.value), (loader.__name__, str(info.value))
    for loader in (load, load_settings, timing_table):
        with pytest.raises(FileNotFoundError, match="missing.toml"):
            loader(bad_tomls["missing"][0])


@pytest.mark.parametrize("name", ["missing", "folder", "binary", "nul", "syntax"])
def test_params_show_check_and_run_name_the_bad_file(name, bad_tomls, tmp_path, capsys):
    path, words = bad_tomls[name]
    for argv in (["params", "show", str(path)], ["params", "check", str(path)]):
        assert cli_main(argv) == 1
        line = _one_error_line(capsys)
        assert str(path) in line and line.count(str(path)) == 1, line
        if name != "missing":
            assert words in line, line
    out = tmp_path / "run_out"
    assert cli_main(["run", str(path), "--no-progress", "--out", str(out)]) == 1
    line = _one_error_line(capsys)
    assert str(path) in line, line
    assert not out.exists()


def test_validation_errors_name_the_file(tmp_path, capsys):
    """A well-formed TOML file with a bad value: the message names the file and the key."""
    params = tmp_path / "params.toml"
    params.write_text('[robot]\nmass = -1\n')
    for action in ("show", "check"):
        assert cli_main(["params", action, str(params)]) == 1
        line = _one_error_line(capsys)
        assert str(params) in line and "robot.mass" in line, line
    scenario = tmp_path / "scenario.toml"
    scenario.write_text('name = "x"\nbogus = 1\n')
    assert cli_main(["run", str(scenario), "--no-progress", "--out", str(tmp_path / "out")]) == 1
    line = _one_error_line(capsys)
    assert f"scenario file {scenario}" in line and "bogus" in line, line
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------- #
# --help and --version
# --------------------------------------------------------------------------- #


def _walk(parser: argparse.ArgumentParser, name: str = "hopopt"):
    """(command name, action) for every action of every (sub-)parser; sub-commands as their choice actions."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for choice in action._choices_actions:
                yield f"{name} {choice.dest}", choice
            for sub_name, sub_parser in action.choices.items():
                yield from _walk(sub_parser, f"{name} {sub_name}")
        else:
            yield name, action


def test_every_argument_of_every_command_has_help():
    missing = [f"{name}: {action.option_strings or action.dest}" for name, action in _walk(build_parser())
               if not action.help or action.help == argparse.SUPPRESS or not str(action.help).strip()]  # fmt: skip
    assert missing == []
    commands = {name for name, _ in _walk(build_parser())}
    assert {"hopopt run", "hopopt compare", "hopopt stability orbit", "hopopt params check", "hopopt sweep"} <= commands


def test_top_level_help_says_what_hopopt_is_and_lists_every_command(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "80")  # argparse wraps to the terminal's width
    with pytest.raises(SystemExit) as info:
        cli_main(["--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    assert "hopping robot" in text and "--version" in text and "examples:" in text
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    section = text.split("\ncommands:\n", 1)[1].split("\n\n", 1)[0]
    lines = section.splitlines()
    for command in sub.choices:
        rows = [line for line in lines if line.split()[:1] == [command]]
        assert len(rows) == 1 and len(rows[0].split()) > 1, (command, rows)  # name and help on one line


@pytest.mark.parametrize("command", ["run", "compare"])
def test_run_and_compare_help_explain_the_controllers(command, capsys):
    with pytest.raises(SystemExit):
        cli_main([command, "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "real-time iteration" in text and "ONE Gauss-Newton SQP step per solve" in text
    assert "nmpc-full the same NMPC problem solved to convergence at every solve" in text
    for name in ("hfa", "hfa-onboard", "mpc", "package.module:factory"):
        assert name in text


def test_version_flag_prints_the_package_version(capsys):
    with pytest.raises(SystemExit) as info:
        cli_main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out.strip() == f"hopopt {package_version()}"
    assert package_version() == metadata.version("hopopt")


def test_version_falls_back_to_the_module_and_matches_pyproject(monkeypatch):
    import hopopt

    def not_installed(name):
        raise metadata.PackageNotFoundError(name)

    monkeypatch.setattr(metadata, "version", not_installed)
    assert package_version() == hopopt.__version__
    pyproject = REPO / "pyproject.toml"
    if pyproject.is_file():  # the fallback must not drift from the packaged version
        assert tomllib.loads(pyproject.read_text())["project"]["version"] == hopopt.__version__
