"""MCAP episode shards: round trip, Foxglove-viewable channels, incomplete files rejected."""
from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader

from storage.errors import CorruptArtifactError
from hwm.maze.env import EPISODE_FIELDS, EPISODE_FORMAT
from storage.mcap_codec import EpisodeSchema, EpisodeWriter, read_episodes, verify_shard, write_episodes

MAZE = EpisodeSchema(EPISODE_FORMAT, **EPISODE_FIELDS)

LAYOUTS = {"T00": ["#" * 10] + ["#" + "O" * 8 + "#"] * 8 + ["#" * 10],
           "T01": ["#" * 10] + ["#OOO#OOOO#"] * 8 + ["#" * 10]}
E, T, S = 3, 5, 16


@pytest.fixture
def episodes():
    rng = np.random.default_rng(0)
    return {
        "obs": rng.integers(0, 256, size=(E, T + 1, S, S, 3), dtype=np.uint8),
        "qpos": rng.normal(size=(E, T + 1, 2)).astype(np.float32),
        "qvel": rng.normal(size=(E, T + 1, 2)).astype(np.float32),
        "action": rng.uniform(-1, 1, size=(E, T, 2)).astype(np.float32),
        "layout": np.array([0, 1, 1], dtype=np.int32),
    }


def test_round_trip_identical_arrays(tmp_path, episodes):
    path = write_episodes(tmp_path / "episodes.mcap", MAZE, episodes, meta={"job_key": "ab" * 32, "params": {"shard": 3},
                                                                       "layouts": LAYOUTS})
    assert not (tmp_path / "episodes.mcap.partial").exists()
    assert verify_shard(path, MAZE)["n_episodes"] == str(E)
    data, meta = read_episodes(path, MAZE)
    for k, v in episodes.items():
        assert data[k].dtype == v.dtype and np.array_equal(data[k], v), k
    assert meta["job_key"] == "ab" * 32 and json.loads(meta["params"]) == {"shard": 3}
    assert json.loads(meta["layouts"]) == LAYOUTS


def test_channels_and_counts_as_a_generic_mcap_reader_sees_them(tmp_path, episodes):
    from mcap_protobuf.decoder import DecoderFactory

    path = write_episodes(tmp_path / "episodes.mcap", MAZE, episodes)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
        assert counts == {"/camera": E * (T + 1), "/state": E * (T + 1), "/action": E * T, "/episode": E}
        camera = next(c for c in summary.channels.values() if c.topic == "/camera")
        assert summary.schemas[camera.schema_id].name == "foxglove.RawImage"
        _, _, _, img = next(reader.iter_decoded_messages(topics=["/camera"]))
        assert (img.width, img.height, img.encoding, img.step) == (S, S, "rgb8", 3 * S)
        assert np.array_equal(np.frombuffer(img.data, np.uint8).reshape(S, S, 3), episodes["obs"][0, 0])
        boundaries = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/episode"])]
        assert [b["layout"] for b in boundaries] == [0, 1, 1]


@pytest.mark.parametrize("keep", [0.5, 0.9, -20])
def test_truncated_shard_is_detected_not_read_short(tmp_path, episodes, keep):
    path = write_episodes(tmp_path / "episodes.mcap", MAZE, episodes)
    raw = path.read_bytes()
    n = int(len(raw) * keep) if keep > 0 else len(raw) + keep
    path.write_bytes(raw[:n])
    with pytest.raises(CorruptArtifactError, match="incomplete|regenerate"):
        read_episodes(path, MAZE)
    with pytest.raises(CorruptArtifactError):
        verify_shard(path, MAZE)


def test_writer_killed_before_close_leaves_no_shard(tmp_path, episodes):
    w = EpisodeWriter(tmp_path / "episodes.mcap", MAZE, E, T, (S, S))
    w.add_episode({k: v[0] for k, v in episodes.items()})
    w._f.flush()  # what a killed process leaves behind
    assert not (tmp_path / "episodes.mcap").exists()
    with pytest.raises(CorruptArtifactError):
        read_episodes(tmp_path / "episodes.mcap.partial", MAZE)
    with pytest.raises(ValueError, match="only 1 written"):
        w.close()  # closing early refuses to produce a short shard
    assert not (tmp_path / "episodes.mcap").exists()


def test_flipped_byte_in_a_chunk_is_detected(tmp_path, episodes):
    path = write_episodes(tmp_path / "episodes.mcap", MAZE, episodes)
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 3] ^= 0xFF  # inside the first (compressed, CRC-checked) chunk
    path.write_bytes(bytes(raw))
    with pytest.raises(CorruptArtifactError):
        read_episodes(path, MAZE)


def test_the_codec_stores_any_family_the_schema_declares_and_refuses_another_format(tmp_path):
    """Nothing maze-specific in storage/: a Push-T-like schema round-trips its own fields, and a
    reader expecting the maze's format refuses the shard with one line."""
    schema = EpisodeSchema("test-pusht-episodes/1", frame={"agent": 2, "block": 3}, step={"action": 2}, step_ns=100_000_000)
    rng = np.random.default_rng(1)
    data = {"obs": rng.integers(0, 256, size=(2, 4, 8, 12, 3), dtype=np.uint8),
            "agent": rng.normal(size=(2, 4, 2)).astype(np.float32), "block": rng.normal(size=(2, 4, 3)).astype(np.float32),
            "action": rng.normal(size=(2, 3, 2)).astype(np.float32)}
    path = write_episodes(tmp_path / "episodes.mcap", schema, data)
    back, meta = read_episodes(path, schema)
    assert sorted(back) == sorted(data) and meta["format"] == "test-pusht-episodes/1"
    for k, v in data.items():
        assert np.array_equal(back[k], v), k
    with pytest.raises(CorruptArtifactError, match="not an hwm-maze-episodes/1 shard"):
        read_episodes(path, MAZE)
