"""Command-line numbers checked with the shared helper (formation_env.cli_args), and the project's
former-name warnings shown by the command-line tools."""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import re
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
from test_scenario_io import MINIMAL  # a two-robot scenario file without a [leader] table

from baselines.cli import main as train_main
from benchmarks.cli import main as bench_main
from formation_env._deprecation import RenamedWarning, show_renamed_warnings, warn_renamed
from formation_env.cli_args import int_arg, int_list_arg, real_arg

ROOT = Path(__file__).resolve().parents[1]
OLD_KEY = r"\[leader\] offset is deprecated; use \[leader\] lookahead"


# ------------------------------------------------------------------------------ the converters
def test_int_arg() -> None:
    assert int_arg(0)("0") == 0 and int_arg(1)(" 12 ") == 12 and type(int_arg(1)("3")) is int
    for text, shown in (("0", "0"), ("-2", "-2"), ("2.5", "'2.5'"), ("ten", "'ten'"), ("", "''"), ("nan", "'nan'")):
        with pytest.raises(argparse.ArgumentTypeError, match=rf"^must be an integer >= 1, got {re.escape(shown)}$"):
            int_arg(1)(text)
    with pytest.raises(argparse.ArgumentTypeError, match=r"^PPOConfig\.n_envs must be an integer >= 1, got 0$"):
        int_arg(1, owner="PPOConfig", name="n_envs")("0")


def test_real_arg() -> None:
    assert real_arg(positive=True)("0.25") == 0.25 and real_arg(non_negative=True)("0") == 0.0
    assert real_arg()("-1e3") == -1000.0
    for text, shown in (("0", "0.0"), ("-1", "-1.0"), ("nan", "nan"), ("inf", "inf"), ("abc", "'abc'")):
        with pytest.raises(argparse.ArgumentTypeError,
                           match=rf"^must be a positive finite number, got {re.escape(shown)}$"):
            real_arg(positive=True)(text)
    with pytest.raises(argparse.ArgumentTypeError, match=r"^must be a non-negative finite number, got -0\.5$"):
        real_arg(non_negative=True)("-0.5")


def test_int_list_arg_names_the_bad_entry() -> None:
    assert int_list_arg(1)("3,100, 1000") == (3, 100, 1000) and int_list_arg(1)("3,,5,") == (3, 5)
    cases = [("3,0,5", r"entry 2 must be an integer >= 1, got 0 \(in '3,0,5'\)"),
             ("1,,x", r"entry 3 must be an integer >= 1, got 'x' \(in '1,,x'\)"),
             ("-1,2", r"entry 1 must be an integer >= 1, got -1 \(in '-1,2'\)"),
             ("three", r"entry 1 must be an integer >= 1, got 'three'"),
             ("", r"must be a comma-separated list of integers >= 1, got ''"),
             (" , ", r"must be a comma-separated list of integers >= 1, got ' , '")]
    for text, message in cases:
        with pytest.raises(argparse.ArgumentTypeError, match=f"^{message}$"):
            int_list_arg(1)(text)


# ------------------------------------------------------------------------------ formation-bench
@pytest.mark.parametrize("argv, message", [
    (["throughput", "--robots", "3,0,5"], r"argument --robots: entry 2 must be an integer >= 1, got 0 \(in '3,0,5'\)"),
    (["throughput", "--seconds", "0"], r"argument --seconds: must be a positive finite number, got 0\.0"),
    (["throughput", "--seed", "-1"], r"argument --seed: must be an integer >= 0, got -1"),
    (["throughput", "--threads", "0"], r"argument --threads: must be an integer >= 1, got 0"),
    (["compare", "--max-cycles", "1.5"], r"argument --max-cycles: must be an integer >= 1, got '1\.5'"),
    (["run", "--seed", "x"], r"argument --seed: must be an integer >= 0, got 'x'"),
    (["scale", "--robots", "10,x"], r"argument --robots: entry 2 must be an integer >= 1, got 'x' \(in '10,x'\)"),
    (["scale", "--nmpc-robots", "0"], r"argument --nmpc-robots: entry 1 must be an integer >= 1, got 0"),
    (["scale", "--steps", "0"], r"argument --steps: must be an integer >= 1, got 0"),
    (["scale", "--seed", "-2"], r"argument --seed: must be an integer >= 0, got -2"),
    (["sweep", "--spec", "s.toml", "--workers", "0"], r"argument --workers: must be an integer >= 1, got 0"),
    (["sweep", "--spec", "s.toml", "--retries", "-1"], r"argument --retries: must be an integer >= 0, got -1"),
    (["sweep", "bench", "--workers", "1,0"],
     r"argument --workers: entry 2 must be an integer >= 1, got 0 \(in '1,0'\)"),
    (["sweep", "bench", "--repeats", "0"], r"argument --repeats: must be an integer >= 1, got 0"),
])
def test_bench_options_are_refused_naming_option_and_value(argv: list[str], message: str) -> None:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), pytest.raises(SystemExit) as exc:
        bench_main(argv)
    assert exc.value.code == 2
    last = err.getvalue().strip().splitlines()[-1]
    assert re.search(f"^formation-bench [a-z ]+: error: {message}$", last), last


# ------------------------------------------------------------------------------ formation-train
@pytest.mark.parametrize("argv, message", [
    (["dlpc", "--episodes", "0"], r"argument --episodes: must be an integer >= 1, got 0"),
    (["dlpc", "--episodes", "two"], r"argument --episodes: must be an integer >= 1, got 'two'"),
    (["dlpc", "--seed", "-1"], r"argument --seed: must be an integer >= 0, got -1"),
    (["ppo", "--timesteps", "0"], r"argument --timesteps: PPOConfig\.timesteps must be an integer >= 1, got 0"),
    (["ppo", "--seed", "-3"], r"argument --seed: PPOConfig\.seed must be an integer >= 0, got -3"),
    (["ppo", "--envs", "0"], r"argument --envs: PPOConfig\.n_envs must be an integer >= 1, got 0"),
    (["ppo", "--eval-every", "1e3"], r"argument --eval-every: PPOConfig\.eval_every must be an integer >= 1, "
                                     r"got '1e3'"),
    (["ppo", "--eval-episodes", "0"], r"argument --eval-episodes: PPOConfig\.eval_episodes must be an integer >= 1, "
                                      r"got 0"),
])
def test_train_options_are_one_error_line_naming_option_and_value(argv: list[str], message: str, capsys,
                                                                  tmp_path: Path) -> None:
    assert train_main([*argv, "--scenario", "case3", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    trainer = argv[0]
    assert re.fullmatch(f"formation-train: error: {message}; see formation-train {trainer} --help\n", err), err
    assert not (tmp_path / "o").exists()


def test_train_ppo_options_match_ppo_config() -> None:
    """The command line refuses exactly what PPOConfig refuses (the same bounds, the same words)."""
    from baselines.ppo import PPOConfig

    for option, field, good in (("--timesteps", "timesteps", 1), ("--seed", "seed", 0), ("--envs", "n_envs", 1),
                                ("--eval-every", "eval_every", 1), ("--eval-episodes", "eval_episodes", 1)):
        PPOConfig(scenario="case3", **{field: good})
        with pytest.raises(ValueError) as lib:
            PPOConfig(scenario="case3", **{field: good - 1})
        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            assert train_main(["ppo", "--scenario", "case3", option, str(good - 1)]) == 2
        assert f"argument {option}: {lib.value}; " in err.getvalue()


# ------------------------------------------------------------------------------ former-name warnings
def test_show_renamed_warnings_shows_the_project_warnings_only(monkeypatch) -> None:
    monkeypatch.setattr(sys, "warnoptions", [])
    with warnings.catch_warnings(record=True) as record:
        warnings.resetwarnings()
        warnings.simplefilter("ignore")  # as Python's defaults treat DeprecationWarning outside __main__
        warn_renamed("old_name", "new_name")
        assert record == []
        show_renamed_warnings()
        show_renamed_warnings()  # a second call adds no second filter
        warn_renamed("old_name", "new_name")
        warnings.warn("library_name is deprecated; use other_name", DeprecationWarning, stacklevel=1)
        warnings.warn("a pending change", PendingDeprecationWarning, stacklevel=1)
        assert sum(f[2] is RenamedWarning for f in warnings.filters) == 1
    assert [(w.category, str(w.message)) for w in record] == [(RenamedWarning, "old_name is deprecated; use new_name")]
    assert issubclass(RenamedWarning, DeprecationWarning)


def test_show_renamed_warnings_leaves_interpreter_options_alone(monkeypatch) -> None:
    monkeypatch.setattr(sys, "warnoptions", ["ignore::DeprecationWarning"])
    with warnings.catch_warnings():
        before = list(warnings.filters)
        show_renamed_warnings()
        assert warnings.filters == before


@pytest.fixture
def old_scenario(tmp_path: Path) -> Path:
    """A scenario file that uses the former ``[leader] offset`` key."""
    path = tmp_path / "old.toml"
    path.write_text(MINIMAL + "[leader]\nspeed = 0.3\noffset = 0.2\n")
    return path


@pytest.fixture
def old_spec(old_scenario: Path, tmp_path: Path) -> Path:
    """A sweep spec that loads the scenario file, then fails (no controllers): the file is read, nothing runs."""
    spec = tmp_path / "spec.toml"
    spec.write_text(f'name = "old-key"\nfiles = ["{old_scenario.name}"]\n')
    return spec


@pytest.fixture
def bad_checkpoint(tmp_path: Path) -> Path:
    """Not a DLPC checkpoint: ``formation-train dlpc --resume`` fails on it after loading the scenario."""
    bad = tmp_path / "bad.dlpc"
    bad.write_bytes(b"not a checkpoint")
    return bad


def test_clis_in_process_print_the_former_key_warning(old_scenario: Path, old_spec: Path, bad_checkpoint: Path,
                                                      tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.setattr(sys, "warnoptions", [])

    def to_stderr(message, category, filename, lineno, file=None, line=None) -> None:  # Python's own printing
        sys.stderr.write(warnings.formatwarning(message, category, filename, lineno, line))

    for main, argv in ((bench_main, ["sweep", "--spec", str(old_spec), "--out", str(tmp_path / "out")]),
                       (train_main, ["dlpc", "--scenario", str(old_scenario), "--resume", str(bad_checkpoint),
                                     "--quiet", "--out", str(tmp_path / "o.dlpc")])):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # as Python's defaults treat DeprecationWarning outside __main__
            warnings.showwarning = to_stderr
            assert main(argv) == 2
        err = capsys.readouterr().err
        assert re.search(rf"RenamedWarning: {re.escape(str(old_scenario))}: {OLD_KEY}\n", err), err
        assert ": error: " in err.strip().splitlines()[-1]


def _cli(module: str, *args: str, python_options: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONWARNINGS"}
    return subprocess.run([sys.executable, *python_options, "-m", module, *args], capture_output=True, text=True,
                          cwd=ROOT, env=env, timeout=300, check=False)


@pytest.mark.slow
def test_bench_prints_the_former_key_warning(old_scenario: Path, old_spec: Path, tmp_path: Path) -> None:
    spec = old_spec
    proc = _cli("benchmarks.cli", "sweep", "--spec", str(spec), "--out", str(tmp_path / "out"))
    assert proc.returncode == 2
    assert re.search(rf"RenamedWarning: {re.escape(str(old_scenario))}: {OLD_KEY}", proc.stderr), proc.stderr
    assert "formation-bench: error: " in proc.stderr and "controllers" in proc.stderr
    quiet = _cli("benchmarks.cli", "sweep", "--spec", str(spec), "--out", str(tmp_path / "out"),
                 python_options=("-W", "ignore::DeprecationWarning"))
    assert quiet.returncode == 2 and "deprecated" not in quiet.stderr  # the interpreter's -W decides


@pytest.mark.slow
def test_train_prints_the_former_key_warning(old_scenario: Path, bad_checkpoint: Path, tmp_path: Path) -> None:
    proc = _cli("baselines.cli", "dlpc", "--scenario", str(old_scenario), "--resume", str(bad_checkpoint), "--quiet",
                "--out", str(tmp_path / "o.dlpc"))
    assert proc.returncode == 2
    assert re.search(rf"RenamedWarning: {re.escape(str(old_scenario))}: {OLD_KEY}", proc.stderr), proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("formation-train: error: ")
