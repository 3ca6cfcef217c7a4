"""`python -m unitac_jax.data.inspect`: a summary of healthy files, rc 1 and one line naming the file for
damaged ones, rc 2 and one line for a target that is no dataset."""

import re

import numpy as np
import pytest
from mcap.reader import make_reader

from tests.data.mcap_fixtures import SPEC, STEPS, make_meta
from unitac_jax.data import episode as ep_lib
from unitac_jax.data import inspect as inspect_cli
from unitac_jax.data import mcap


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    episode = ep_lib.random_episode(np.random.default_rng(0), STEPS, SPEC, start_ns=1_000_000_007)
    path = tmp_path_factory.mktemp("inspect") / "episode.mcap"
    mcap.write_episode(path, episode, make_meta())
    return path, episode


def chunk_of(path, topic):
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    ids = {cid for cid, ch in summary.channels.items() if ch.topic == topic}
    return next(ci for ci in summary.chunk_indexes if set(ci.message_index_offsets) & ids), summary.chunk_indexes


def one_line(text):
    lines = text.strip().splitlines()
    assert len(lines) == 1, text
    return lines[0]


def test_healthy_file_gives_the_summary_and_a_png(written, tmp_path, capsys):
    path, episode = written
    png = tmp_path / "episode.png"
    assert inspect_cli.main([str(path), "--png", str(png)]) == 0
    captured = capsys.readouterr()
    out = captured.out
    assert f"episodes: 1   steps: {STEPS}" in out
    assert re.search(rf"/tactile/left\s+unitac.TactileField\s+{STEPS} messages", out)
    n_contact = int((episode.labels.stage == 2).sum())
    assert f"contact {n_contact} " in out and "tasks: {'insert_usb': 1}" in out
    assert captured.err == ""
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000


def test_flipped_bytes_in_a_tactile_chunk_fail_naming_file_and_topic(written, tmp_path, capsys):
    # The summary reads only the index, the labels and the perturbations: the tactile chunk is checked or not at all.
    path, _ = written
    chunk, _ = chunk_of(path, "/tactile/left")
    data = bytearray(path.read_bytes())
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    for i in range(middle, middle + 16):
        data[i] ^= 0xFF
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    assert inspect_cli.main([str(bad)]) == 1
    captured = capsys.readouterr()
    line = one_line(captured.err)
    assert str(bad) in line and "/tactile/left" in line and f"chunk at byte {chunk.chunk_start_offset}" in line
    assert "episodes:" not in captured.out


def test_corrupt_file_in_a_directory_is_named(written, tmp_path, capsys):
    path, episode = written
    paths = mcap.write_episodes(tmp_path, [episode, episode], [make_meta(seed=1), make_meta(seed=2)])
    chunk, _ = chunk_of(paths[1], "/tactile/right")
    data = bytearray(paths[1].read_bytes())
    data[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0x01
    paths[1].write_bytes(bytes(data))
    assert inspect_cli.main([str(tmp_path)]) == 1
    line = one_line(capsys.readouterr().err)
    assert str(paths[1]) in line and "/tactile/right" in line


def test_truncated_file_reports_its_true_number_of_intact_chunks(written, tmp_path, capsys):
    path, _ = written
    data = path.read_bytes()
    _, chunks = chunk_of(path, "/tactile/left")
    ends = sorted(ci.chunk_start_offset + ci.chunk_length for ci in chunks)
    for cut in (ends[len(ends) // 2] + 5, len(data) // 2, 200):
        intact = sum(end <= cut for end in ends)  # chunk records wholly before the cut
        bad = tmp_path / f"cut{cut}.mcap"
        bad.write_bytes(data[:cut])
        assert inspect_cli.main([str(bad)]) == 1
        line = one_line(capsys.readouterr().err)
        assert str(bad) in line and "truncated" in line
        assert f"; {intact} intact chunks," in line, (cut, intact, line)
    assert 0 < sum(end <= len(data) // 2 for end in ends) < len(ends)  # the cuts include a partial file


def test_targets_that_are_no_dataset_give_one_line_errors(tmp_path, capsys):
    assert inspect_cli.main([str(tmp_path / "nothing.mcap")]) == 2
    assert "does not exist" in one_line(capsys.readouterr().err)
    empty = tmp_path / "empty"
    empty.mkdir()
    assert inspect_cli.main([str(empty)]) == 2
    assert "no episode files" in one_line(capsys.readouterr().err)
    text = tmp_path / "notes.txt"
    text.write_text("not an episode\n")
    assert inspect_cli.main([str(text)]) == 1
    line = one_line(capsys.readouterr().err)
    assert str(text) in line and "not an MCAP file" in line
    with pytest.raises(SystemExit) as exit_info:
        inspect_cli.main([str(text), "--episode", "one"])
    assert exit_info.value.code == 2
    assert "--episode" in one_line(capsys.readouterr().err)


def test_debug_shows_the_exception(tmp_path):
    text = tmp_path / "notes.txt"
    text.write_text("not an episode\n")
    with pytest.raises(mcap.DatasetError, match="not an MCAP file"):
        inspect_cli.main([str(text), "--debug"])
