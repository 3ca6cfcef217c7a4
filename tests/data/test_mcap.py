"""MCAP episode files: exact round trip, topic/time selection, readable by a standard reader, damage rejected."""

import base64
import dataclasses
import json

import jax
import numpy as np
import pytest
from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import Writer

from tests.data.mcap_fixtures import SPEC, STEPS, make_meta
from unitac_jax.data import episode as ep_lib
from unitac_jax.data import mcap, tcot
from unitac_jax.data.mcap import DatasetError
from unitac_jax.data.mcap.writer import message_index_record
from unitac_jax.schema import ObsSpec


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    rng = np.random.default_rng(0)
    episode = ep_lib.random_episode(rng, STEPS, SPEC, start_ns=1_000_000_007)
    path = tmp_path_factory.mktemp("mcap") / "episode.mcap"
    mcap.write_episode(path, episode, make_meta())
    return path, episode


def assert_same(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        assert x.dtype == y.dtype and x.shape == y.shape
        assert x.tobytes() == y.tobytes()


def test_round_trip_is_bit_exact(written):
    path, episode = written
    back, meta = mcap.read_episode(path)
    assert_same(back, episode)
    assert meta == make_meta()
    assert meta.scene_mjcf.startswith("<mujoco")
    times, texts = mcap.read_tcot(path)
    np.testing.assert_array_equal(times, episode.time_ns)
    parsed = [tcot.parse_tcot(t) for t in texts]
    assert [p["stage"] for p in parsed] == episode.labels.stage.tolist()
    assert [p["slip_risk"] for p in parsed] == episode.labels.slip_risk.tolist()


def test_special_float_values_round_trip(tmp_path):
    # every JSON float field: negative zero (which "%.9g" writes as "-0", an integer to JSON readers), the
    # smallest subnormal, the largest float32, and digits that need all 9 significant places
    episode = ep_lib.random_episode(np.random.default_rng(5), 3, SPEC)
    special = np.array([-0.0, 1e-45, -3.4028235e38, 0.1, -1.0000001, 16777217.0, 3.4028235e38, -1e-45], np.float32)

    unit = np.array([-0.0, 1e-45, 0.1, 0.99999994], np.float32)  # labels' scores live in [0, 1]

    def fill(shape, values=special):
        return np.resize(values, int(np.prod(shape))).reshape(shape).astype(np.float32)

    labels = dataclasses.replace(
        episode.labels,
        intensity=fill(episode.labels.intensity.shape, unit),
        slip_score=fill(episode.labels.slip_score.shape, unit[::-1]),
    )
    fields = {k: fill(getattr(episode, k).shape) for k in ("action", "proprio", "pad_wrench", "perturbation")}
    episode = ep_lib.Episode(**{**episode.__dict__, **fields, "labels": labels})
    mcap.write_episode(tmp_path / "e.mcap", episode, make_meta())
    back, _ = mcap.read_episode(tmp_path / "e.mcap")
    for name in ("action", "proprio", "pad_wrench", "perturbation", "labels.intensity", "labels.slip_score"):
        assert ep_lib.get_field(back, name).tobytes() == ep_lib.get_field(episode, name).tobytes(), name


def test_message_index_records_match_the_mcap_library():
    from mcap.data_stream import RecordBuilder
    from mcap.records import MessageIndex

    times, offsets = [0, 33_333_333, 2**40 + 5], [0, 812, 2**33]
    builder = RecordBuilder()
    MessageIndex(channel_id=7, records=list(zip(times, offsets))).write(builder)
    assert message_index_record(7, times, offsets) == builder.end()


def test_float16_tactile_halves_the_file_and_reads_back_as_its_rounding(written, tmp_path):
    path, episode = written
    half = mcap.write_episode(tmp_path / "half.mcap", episode, make_meta(), tactile_encoding="float16le")
    back, _ = mcap.read_episode(half)
    assert back.tactile.dtype == np.float32
    assert back.tactile.tobytes() == episode.tactile.astype(np.float16).astype(np.float32).tobytes()
    assert_same(ep_lib.Episode(**{**back.__dict__, "tactile": episode.tactile}), episode)  # every other field exact
    with open(half, "rb") as f:  # a standard reader sees the element type in each message
        encodings = {
            json.loads(m.data)["encoding"]
            for _, c, m in NonSeekingReader(f).iter_messages()
            if c.topic.startswith("/tactile/")
        }
    assert encodings == {"float16le"}
    data_chars = lambda p: sum(
        len(json.loads(m.data)["data"])
        for _, c, m in make_reader(open(p, "rb")).iter_messages(topics=list(mcap.TACTILE_TOPICS))
    )
    assert data_chars(half) * 2 == data_chars(path)


def test_float16_overflow_and_unknown_encoding_refused(tmp_path):
    episode = ep_lib.random_episode(np.random.default_rng(6), 4, SPEC)
    big = episode.tactile.copy()
    big[2, 1, 0, 0, 0] = 1e5
    episode = ep_lib.Episode(**{**episode.__dict__, "tactile": big})
    with pytest.raises(ep_lib.EpisodeError, match=r"/tactile/right: step 2 .*float16.*tactile_encoding='float32le'"):
        mcap.write_episode(tmp_path / "e.mcap", episode, make_meta(), tactile_encoding="float16le")
    assert not list(tmp_path.iterdir())  # nothing half-written
    with pytest.raises(ValueError, match="tactile_encoding 'uint8' unknown"):
        mcap.write_episode(tmp_path / "e.mcap", episode, make_meta(), tactile_encoding="uint8")


def test_topic_subset_and_time_window(written):
    path, episode = written
    part, _ = mcap.read_episode(path, topics=["/joint_states", "/labels", "/tactile/left", "/tactile/right"])
    assert part.images is None and part.action is None and part.perturbation is None
    assert part.proprio.tobytes() == episode.proprio.tobytes()
    assert part.tactile.tobytes() == episode.tactile.tobytes()
    assert_same(part.labels, episode.labels)

    t = episode.time_ns
    window, _ = mcap.read_episode(path, start_ns=int(t[5]), end_ns=int(t[17]))
    assert_same(window, ep_lib.take_steps(episode, slice(5, 17)))
    # a window between step times selects the steps inside it
    window, _ = mcap.read_episode(path, topics=["/action"], start_ns=int(t[30]) + 1, end_ns=int(t[-1]) + 1)
    np.testing.assert_array_equal(window.time_ns, t[31:])
    assert window.action.tobytes() == episode.action[31:].tobytes()
    with pytest.raises(DatasetError, match="no messages in the time window"):
        mcap.read_episode(path, start_ns=0, end_ns=int(t[0]))


def test_standard_reader_decodes_every_message(written):
    path, episode = written
    counts = {}
    with open(path, "rb") as f:
        for schema, channel, message in NonSeekingReader(f, validate_crcs=True).iter_messages():
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            json.loads(schema.data)
            body = json.loads(message.data)
            assert (
                body["timestamp"]["sec"] * 10**9 + body["timestamp"]["nsec"] == message.log_time == message.publish_time
            )
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == "/camera/first_person/image":
                assert schema.name == "foxglove.RawImage" and body["encoding"] == "rgb8"
                img = np.frombuffer(base64.b64decode(body["data"]), np.uint8).reshape(body["height"], body["width"], 3)
                np.testing.assert_array_equal(img, episode.images[message.sequence, 1])
    assert counts == {t: STEPS for t in mcap.TOPICS}
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert [a.name for a in reader.iter_attachments()] == ["scene.xml"]
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["unitac.episode"]["num_steps"] == str(STEPS)


def test_truncated_file_rejected(written, tmp_path):
    path, _ = written
    data = path.read_bytes()
    for cut in (len(data) // 2, len(data) - 3, 200):
        bad = tmp_path / f"cut{cut}.mcap"
        bad.write_bytes(data[:cut])
        with pytest.raises(DatasetError, match="truncated") as err:
            mcap.read_episode(bad)
        assert str(bad) in str(err.value) and "topic '/" in str(err.value)


def test_every_corrupted_byte_is_detected(written, tmp_path):
    path, episode = written
    data = path.read_bytes()
    rng = np.random.default_rng(1)
    offsets = sorted(set(rng.integers(0, len(data), 40).tolist()) | {len(data) // 2, len(data) - 20, len(data) - 1, 9})
    for off in offsets:
        bad = tmp_path / "flip.mcap"
        damaged = bytearray(data)
        damaged[off] ^= 0x5A
        bad.write_bytes(bytes(damaged))
        with pytest.raises(DatasetError) as err:
            mcap.read_episode(bad)
        assert str(bad) in str(err.value), off
        with pytest.raises(DatasetError) as err:  # the whole-file check without decoding sees it too
            mcap.verify(bad)
        assert str(bad) in str(err.value), off
    assert mcap.verify(path) == len(mcap.describe(path)["topics"])  # one chunk per topic at this size


def test_corrupted_chunk_names_its_topics(written, tmp_path):
    path, _ = written
    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    data[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0xFF
    bad = tmp_path / "chunk.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="corrupt") as err:
        mcap.read_episode(bad, topics=["/camera/wrist/image"])
    assert str(bad) in str(err.value) and "/camera/wrist/image" in str(err.value)


def rewrite(src, dst, drop_topic=None, metadata_update=None, tweak=None):
    """Copy an MCAP file message by message, optionally dropping a topic or changing metadata/messages."""
    with open(src, "rb") as f:
        reader = make_reader(f)
        metas = list(reader.iter_metadata())
        messages = list(reader.iter_messages())
    with open(dst, "wb") as out:
        w = Writer(out)
        w.start()
        for m in metas:
            w.add_metadata(m.name, {**m.metadata, **(metadata_update or {})})
        ids = {}
        for schema, channel, message in messages:
            if channel.topic == drop_topic:
                continue
            if channel.topic not in ids:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.topic] = w.register_channel(channel.topic, channel.message_encoding, sid, channel.metadata)
            data = tweak(channel.topic, message.data) if tweak else message.data
            w.add_message(ids[channel.topic], message.log_time, data, message.publish_time, message.sequence)
        w.finish()


def test_missing_topic_rejected(written, tmp_path):
    path, _ = written
    bad = tmp_path / "missing.mcap"
    rewrite(path, bad, drop_topic="/pad_wrench")
    with pytest.raises(DatasetError, match="topic missing") as err:
        mcap.read_episode(bad)
    assert str(bad) in str(err.value) and "'/pad_wrench'" in str(err.value)
    ep, _ = mcap.read_episode(bad, topics=["/action"])  # what is there stays readable
    assert ep.action.shape == (STEPS, 8)


def test_shape_mismatch_rejected(written, tmp_path):
    path, _ = written
    with pytest.raises(DatasetError, match="expected ObsSpec") as err:
        mcap.read_episode(path, spec=ObsSpec(image_hw=(32, 32), tactile_hw=(6, 8)))
    assert str(path) in str(err.value)

    bad = tmp_path / "shape.mcap"
    claims = json.dumps({"image_hw": [12, 16], "tactile_hw": [8, 8]})
    rewrite(path, bad, metadata_update={"obs_spec": claims})
    with pytest.raises(DatasetError, match=r"field is 6x8 .* expected 8x8") as err:
        mcap.read_episode(bad)
    assert str(bad) in str(err.value) and "topic '/tactile/left'" in str(err.value)

    def short_joints(topic, data):
        if topic != "/joint_states":
            return data
        body = json.loads(data)
        body["position"] = body["position"][:7]
        return json.dumps(body).encode()

    rewrite(path, bad, tweak=short_joints)
    with pytest.raises(DatasetError, match="list of 8 numbers") as err:
        mcap.read_episode(bad)
    assert "topic '/joint_states'" in str(err.value)

    def relabel_tactile(encoding):
        def tweak(topic, data):
            return data.replace(b'"float32le"', f'"{encoding}"'.encode()) if topic.startswith("/tactile/") else data

        return tweak

    rewrite(path, bad, tweak=relabel_tactile("float16le"))  # float32 bytes under a float16 label
    with pytest.raises(DatasetError, match=r"576 data bytes, expected 6\*8\*3\*2 = 288 for float16le"):
        mcap.read_episode(bad)
    rewrite(path, bad, tweak=relabel_tactile("float64le"))
    with pytest.raises(DatasetError, match="float64le HWC, expected 6x8 .* float32le or float16le HWC"):
        mcap.read_episode(bad)


def test_misaligned_topic_rejected(written, tmp_path):
    path, _ = written
    bad = tmp_path / "drop.mcap"
    with open(path, "rb") as f:
        reader = make_reader(f)
        metas, messages = list(reader.iter_metadata()), list(reader.iter_messages())
    with open(bad, "wb") as out:
        w = Writer(out)
        w.start()
        for m in metas:
            w.add_metadata(m.name, m.metadata)
        ids = {}
        for schema, channel, message in messages:
            if channel.topic not in ids:
                ids[channel.topic] = w.register_channel(
                    channel.topic, "json", w.register_schema(schema.name, "jsonschema", schema.data)
                )
            if channel.topic == "/action" and message.sequence == 7:
                continue
            w.add_message(ids[channel.topic], message.log_time, message.data, message.publish_time, message.sequence)
        w.finish()
    with pytest.raises(DatasetError, match="39 messages, expected 40") as err:
        mcap.read_episode(bad)
    assert "topic '/action'" in str(err.value)


def test_invalid_episode_refused_before_writing(tmp_path):
    episode = ep_lib.random_episode(np.random.default_rng(2), 4, SPEC)
    bad = ep_lib.Episode(**{**episode.__dict__, "proprio": episode.proprio.astype(np.float64)})
    with pytest.raises(ep_lib.EpisodeError, match="'proprio' has dtype float64, expected float32"):
        mcap.write_episode(tmp_path / "x.mcap", bad, make_meta())
    labels = ep_lib.Labels(**{**episode.labels.__dict__, "stage": np.full(4, 3, np.int8)})
    with pytest.raises(ep_lib.EpisodeError, match="labels.stage.*value 3"):
        mcap.write_episode(tmp_path / "x.mcap", ep_lib.Episode(**{**episode.__dict__, "labels": labels}), make_meta())
    with pytest.raises(ep_lib.EpisodeError, match="shape"):
        mcap.write_episode(tmp_path / "x.mcap", episode, make_meta(spec=ObsSpec()))
    assert not list(tmp_path.iterdir())


def test_dataset_directory_round_trip(tmp_path):
    rng = np.random.default_rng(4)
    episodes = [ep_lib.random_episode(rng, n, SPEC) for n in (9, 14, 5)]
    batch = ep_lib.stack_episodes(episodes)
    assert batch.episodes.images.shape[:2] == (3, 14)
    ep_lib.validate_batch(batch, SPEC)
    import concurrent.futures

    with concurrent.futures.ThreadPoolExecutor(2) as pool:  # the executor path (writer_pool gives processes)
        paths = mcap.write_episodes(tmp_path, batch, [make_meta(seed=i) for i in range(3)], executor=pool)
    assert [p.name for p in paths] == ["episode_000000.mcap", "episode_000001.mcap", "episode_000002.mcap"]
    more = mcap.write_episodes(tmp_path, [episodes[0]], [make_meta(seed=9)])
    assert more[0].name == "episode_000003.mcap"

    ds = mcap.Dataset(tmp_path)
    assert len(ds) == 4 and ds.total_steps == 9 + 14 + 5 + 9
    assert [e.seed for e in ds.entries] == [0, 1, 2, 9]
    for i, original in enumerate(episodes + [episodes[0]]):
        back, meta = ds[i]
        assert_same(back, original)
        assert meta.seed == ds.entries[i].seed
    (tmp_path / mcap.INDEX_FILE).unlink()
    assert [e.file for e in mcap.Dataset(tmp_path).entries] == [p.name for p in paths + more]
    (tmp_path / "episode_000001.mcap").unlink()
    mcap.Dataset.reindex(tmp_path)
    assert len(mcap.Dataset(tmp_path)) == 3


def test_damaged_message_index_names_its_topic(written, tmp_path):
    path, _ = written
    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    chunk = summary.chunk_indexes[3]
    ((cid, offset),) = chunk.message_index_offsets.items()
    data[offset + 1 + 8 + 2 + 4 + 8 + 3] ^= 0x01  # a low byte of the first entry's offset: still plausible
    bad = tmp_path / "index.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="message-index record") as err:
        mcap.read_episode(bad)
    assert f"topic '{summary.channels[cid].topic}'" in str(err.value)


def test_episode_is_a_jittable_pytree():
    episode = ep_lib.random_episode(np.random.default_rng(6), 5, SPEC)
    device_part = ep_lib.Episode(**{**episode.__dict__, "time_ns": None})  # int64 time stays on the host

    @jax.jit
    def scale(ep):
        return jax.tree.map(lambda a: a * 2 if a.dtype == np.float32 else a, ep)

    out = scale(device_part)
    assert isinstance(out, ep_lib.Episode) and isinstance(out.labels, ep_lib.Labels) and out.time_ns is None
    np.testing.assert_array_equal(np.asarray(out.action), episode.action * 2)
    batch = ep_lib.stack_episodes([device_part, device_part])
    lengths = jax.vmap(lambda e: e.labels.stage.shape[0])(batch.episodes)
    assert np.asarray(lengths).tolist() == [5, 5]
    with pytest.raises(ep_lib.EpisodeError, match="time_ns"):
        ep_lib.validate(device_part, SPEC)
    assert ep_lib.validate(device_part, SPEC, partial=True) == 5


def test_writer_pool_processes_write_with_cpu_only_jax(tmp_path, monkeypatch):
    # The writers only encode numpy; spawned with JAX_PLATFORMS=cpu they cannot take GPU memory (12 writers
    # beside the synthesis program ran one H200 out of memory). The parent's environment is left as it was.
    monkeypatch.delenv("JAX_PLATFORMS", raising=False)
    rng = np.random.default_rng(5)
    episode = ep_lib.random_episode(rng, 6, SPEC)
    import os

    with mcap.writer_pool(1) as pool:
        assert pool.submit(os.getenv, "JAX_PLATFORMS").result() == "cpu"
        paths = mcap.write_episodes(tmp_path, [episode], [make_meta(seed=3)], executor=pool)
    assert "JAX_PLATFORMS" not in os.environ
    back, meta = mcap.Dataset(tmp_path)[0]
    assert_same(back, episode)
    assert meta.seed == 3 and paths[0].name == "episode_000000.mcap"
