"""run_cli: an expected error is one line on stderr with its exit status; --debug adds the traceback; a bug
keeps its traceback."""

import signal

import pytest

from unitac_jax.cli import run_cli
from unitac_jax.config import ConfigError


def _raising(error):
    def main(argv):
        raise error

    return main


def test_expected_errors_print_one_line_with_their_exit_status(capsys):
    cases = [
        (ConfigError("--stage1.batch_size=0: must be >= 1"), 2),
        (FileNotFoundError("no checkpoint in runs/x"), 1),
        (ValueError("first line\n" + "\n".join(["detail"] * 500)), 1),
        (PermissionError(13, "Permission denied", "runs/ro"), 1),
    ]
    for error, code in cases:
        assert run_cli(_raising(error), []) == code
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("error: ") and "Traceback" not in err, err
        assert "detail" not in err


def test_a_requested_stop_prints_its_message_and_exits_with_the_signal_status(capsys):
    class Stop(RuntimeError):
        signum = signal.SIGTERM
        exit_code = 128 + signal.SIGTERM

    assert run_cli(_raising(Stop("stopped at step 3 of stage1; resume with --resume")), []) == 143
    assert capsys.readouterr().err == "stopped at step 3 of stage1; resume with --resume\n"
    assert run_cli(_raising(KeyboardInterrupt()), []) == 130


def test_debug_is_stripped_and_shows_the_traceback(capsys):
    seen = []

    def main(argv):
        seen.append(list(argv))
        raise ValueError("bad")

    assert run_cli(main, ["--a=1", "--debug"]) == 1
    assert seen == [["--a=1"]]
    assert "Traceback" in capsys.readouterr().err


def test_a_bug_is_not_swallowed():
    with pytest.raises(TypeError):
        run_cli(_raising(TypeError("bug")), [])
    assert run_cli(lambda argv: None, []) == 0
