"""The runtime and export CLIs: a bad input is one line on stderr naming it, no traceback; --debug raises."""

import os

import pytest

from unitac_jax.export.__main__ import main as export_main
from unitac_jax.runtime import ArtifactError
from unitac_jax.runtime.server import main as server_main


def _one_error_line(capsys):
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("\n") == 1 and err.startswith("error: "), err
    return err


def test_server_cli_reports_a_bad_artefact_in_one_line(tmp_path, capsys):
    assert server_main(["--artifact", str(tmp_path / "missing")]) == 2
    assert "artefact check 'manifest' failed" in _one_error_line(capsys)
    with pytest.raises(ArtifactError):
        server_main(["--artifact", str(tmp_path / "missing"), "--debug"])


def test_server_cli_reports_bad_limits_and_an_empty_token_file_in_one_line(artifact_dir, tmp_path, capsys):
    assert server_main(["--artifact", artifact_dir, "--batch-sizes", "1,x"]) == 2
    assert "--batch-sizes '1,x' is not a comma-separated list" in _one_error_line(capsys)
    (tmp_path / "token").write_text("\n")
    assert server_main(["--artifact", artifact_dir, "--token-file", str(tmp_path / "token")]) == 2
    assert "is empty; write the shared token" in _one_error_line(capsys)
    assert server_main(["--artifact", artifact_dir, "--idle-timeout-s", "0"]) == 2
    assert "idle_timeout_s (0.0) > 0" in _one_error_line(capsys)


def test_export_cli_reports_a_missing_checkpoint_in_one_line(tmp_path, capsys):
    out = str(tmp_path / "art")
    assert export_main(["--checkpoint", str(tmp_path / "nope"), "--out", out]) == 2
    assert "FileNotFoundError: checkpoint directory" in _one_error_line(capsys)
    assert not os.path.exists(out)
    with pytest.raises(FileNotFoundError):
        export_main(["--checkpoint", str(tmp_path / "nope"), "--out", out, "--debug"])
