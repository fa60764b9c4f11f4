"""Episode shards as MCAP: Foxglove-viewable frames plus state, action and episode channels.

Generic over the environment: an `EpisodeSchema` (declared by the env family, e.g.
hwm/maze/env.py) names the float vectors recorded per frame and per step and the integers per
episode; this module only moves them. Channels (log time = 1 s + global step × `step_ns`, so
Foxglove Studio plays episodes back to back at real time):
  /camera   foxglove.RawImage (protobuf), encoding rgb8, one per frame (T + 1 per episode)
  /state    JSON {"episode", "step", <frame fields>}, one per frame
  /action   JSON {"episode", "step", <step fields>}, one per step (T per episode)
  /episode  JSON {"episode", "steps", <episode fields>, <the writer's per-episode info>}: an
            episode boundary, logged at the episode's first frame
Metadata record "hwm.episodes": the schema's format, counts, image size, and any caller fields
(params, job key, layouts) as JSON strings.

Completeness: the writer writes `<name>.partial`, finishes (summary + footer), fsyncs and
renames. The reader requires a valid footer and summary and the exact message counts the
metadata promises; anything else raises CorruptArtifactError, never short data.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from storage.errors import CorruptArtifactError

METADATA_NAME = "hwm.episodes"
T0_NS = 1_000_000_000


@dataclass(frozen=True)
class EpisodeSchema:
    """What one environment family records per episode (`obs` frames are always there)."""

    format: str  # e.g. "hwm-maze-episodes/1": a shard of another format is refused
    frame: dict[str, int]  # float vectors per frame (T + 1 per episode): name -> length
    step: dict[str, int]  # float vectors per step (T per episode): name -> length
    episode: tuple[str, ...] = ()  # integers per episode (e.g. the layout index)
    step_ns: int = 40_000_000  # simulated time of one env step, for playback
    frame_id: str = "camera"

    def json_schemas(self) -> dict[str, dict]:
        vec = {"type": "array", "items": {"type": "number"}}
        ids = {"episode": {"type": "integer"}, "step": {"type": "integer"}}
        return {"State": {"type": "object", "properties": {**ids, **{k: vec for k in self.frame}}},
                "Action": {"type": "object", "properties": {**ids, **{k: vec for k in self.step}}},
                "Episode": {"type": "object", "properties": {"episode": {"type": "integer"}, "steps": {"type": "integer"},
                                                             **{k: {"type": "integer"} for k in self.episode}}}}

    def expected_counts(self, n_episodes: int, steps: int) -> dict[str, int]:
        return {"/camera": n_episodes * (steps + 1), "/state": n_episodes * (steps + 1),
                "/action": n_episodes * steps, "/episode": n_episodes}


class EpisodeWriter:
    """Stream episodes into an MCAP shard; the file appears under `path` only after close()."""

    def __init__(self, path: str | Path, schema: EpisodeSchema, n_episodes: int, steps: int, image_hw: tuple[int, int],
                 meta: dict[str, Any] | None = None, chunk_size: int = 4 << 20):
        from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
        from mcap_protobuf.schema import register_schema

        self._RawImage = RawImage
        self.path, self.schema = Path(path), schema
        self.partial = self.path.with_name(self.path.name + ".partial")
        self.n_episodes, self.steps, (self.height, self.width) = n_episodes, steps, image_hw
        self._written = 0
        self._f = open(self.partial, "wb")
        self._w = Writer(self._f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="hwm")
        image_schema = register_schema(self._w, RawImage)
        family = schema.format.split("/")[0]
        json_ids = {name: self._w.register_schema(name=f"{family}.{name}", encoding="jsonschema",
                                                  data=json.dumps(js).encode())
                    for name, js in schema.json_schemas().items()}
        self._camera = self._w.register_channel("/camera", "protobuf", image_schema)
        self._state = self._w.register_channel("/state", "json", json_ids["State"])
        self._action = self._w.register_channel("/action", "json", json_ids["Action"])
        self._episode = self._w.register_channel("/episode", "json", json_ids["Episode"])
        record = {"format": schema.format, "n_episodes": str(n_episodes), "steps": str(steps),
                  "height": str(self.height), "width": str(self.width)}
        for k, v in (meta or {}).items():
            record[k] = v if isinstance(v, str) else json.dumps(v, sort_keys=True)
        self._w.add_metadata(METADATA_NAME, record)

    def add_episode(self, episode: dict[str, Any], info: dict[str, Any] | None = None) -> None:
        """episode: obs (T+1, H, W, 3) uint8, each frame field (T+1, n), each step field (T, n),
        each episode field an int; info: more JSON for the /episode record (e.g. the layout)."""
        e, T, sc = self._written, self.steps, self.schema
        if e >= self.n_episodes:
            raise ValueError(f"shard declared {self.n_episodes} episodes; got more")
        obs = episode["obs"]
        assert obs.shape == (T + 1, self.height, self.width, 3) and obs.dtype == np.uint8, obs.shape
        for fields, n in ((sc.frame, T + 1), (sc.step, T)):
            for k, d in fields.items():
                assert np.shape(episode[k]) == (n, d), (k, np.shape(episode[k]))
        t0 = T0_NS + e * (T + 1) * sc.step_ns
        self._w.add_message(self._episode, log_time=t0, publish_time=t0, sequence=e, data=json.dumps(
            {"episode": e, "steps": T, **{k: int(episode[k]) for k in sc.episode}, **(info or {})}).encode())
        # float() of a float32 is exact and JSON floats round-trip float64 exactly
        vectors = lambda names, t: {k: [float(v) for v in episode[k][t]] for k in names}  # noqa: E731
        for t in range(T + 1):
            ts = t0 + t * sc.step_ns
            img = self._RawImage(frame_id=sc.frame_id, width=self.width, height=self.height,
                                 encoding="rgb8", step=3 * self.width, data=obs[t].tobytes())
            img.timestamp.FromNanoseconds(ts)
            self._w.add_message(self._camera, log_time=ts, publish_time=ts, sequence=t, data=img.SerializeToString())
            self._w.add_message(self._state, log_time=ts, publish_time=ts, sequence=t, data=json.dumps(
                {"episode": e, "step": t, **vectors(sc.frame, t)}).encode())
            if t < T:
                self._w.add_message(self._action, log_time=ts, publish_time=ts, sequence=t, data=json.dumps(
                    {"episode": e, "step": t, **vectors(sc.step, t)}).encode())
        self._written += 1

    def close(self) -> Path:
        if self._written != self.n_episodes:
            self._f.close()
            raise ValueError(f"shard declared {self.n_episodes} episodes, only {self._written} written")
        self._w.finish()
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()
        os.replace(self.partial, self.path)
        return self.path


def write_episodes(path: str | Path, schema: EpisodeSchema, data: dict[str, np.ndarray],
                   meta: dict[str, Any] | None = None) -> Path:
    """Write arrays in the episodes.npz layout (obs, the schema's fields) as one shard."""
    E, T1, H, W = data["obs"].shape[:4]
    w = EpisodeWriter(path, schema, E, T1 - 1, (H, W), meta)
    for e in range(E):
        w.add_episode({k: data[k][e] for k in ("obs", *schema.frame, *schema.step, *schema.episode)})
    return w.close()


def verify_shard(path: str | Path, schema: EpisodeSchema) -> dict[str, str]:
    """Cheap completeness check (footer, summary, message counts; no message data read).

    Returns the shard's metadata record; raises CorruptArtifactError for an incomplete shard.
    """
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary, meta = _checked_summary(reader, path, schema)
        _check_counts(summary, meta, path, schema)
        return meta


def _checked_summary(reader, path, schema: EpisodeSchema) -> tuple[Any, dict[str, str]]:
    try:
        summary = reader.get_summary()
        if summary is None:
            raise ValueError("no summary")
        metas = list(reader.iter_metadata())
    except Exception as e:  # the mcap reader raises several types for a missing/garbled footer
        raise CorruptArtifactError(f"{path}: incomplete MCAP shard (no valid footer/summary: {type(e).__name__}); "
                                   "regenerate it") from None
    if summary is None or summary.statistics is None:
        raise CorruptArtifactError(f"{path}: incomplete MCAP shard (no summary section); regenerate it")
    meta = next((m.metadata for m in metas if m.name == METADATA_NAME), None)
    if meta is None or meta.get("format") != schema.format:
        found = meta.get("format") if meta else f"no {METADATA_NAME!r} metadata"
        raise CorruptArtifactError(f"{path}: not an {schema.format} shard ({found})")
    return summary, meta


def _check_counts(summary, meta: dict[str, str], path, schema: EpisodeSchema) -> dict[str, int]:
    expected = schema.expected_counts(int(meta["n_episodes"]), int(meta["steps"]))
    counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
    if any(counts.get(k, 0) != n for k, n in expected.items()):
        raise CorruptArtifactError(f"{path}: message counts {counts} do not match {expected}; regenerate it")
    return expected


def read_episodes(path: str | Path, schema: EpisodeSchema) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Read a shard back into the episodes.npz arrays (obs, the schema's fields) + its metadata.

    Raises CorruptArtifactError if the footer/summary is missing or message counts disagree with
    the metadata (a truncated or half-written shard), so short data is never returned.
    """
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)  # a flipped bit is an error, not bad pixels
        summary, meta = _checked_summary(reader, path, schema)
        expected = _check_counts(summary, meta, path, schema)
        E, T, H, W = (int(meta[k]) for k in ("n_episodes", "steps", "height", "width"))
        out = {"obs": np.empty((E, T + 1, H, W, 3), dtype=np.uint8),
               **{k: np.empty((E, T + 1, d), dtype=np.float32) for k, d in schema.frame.items()},
               **{k: np.empty((E, T, d), dtype=np.float32) for k, d in schema.step.items()},
               **{k: np.empty((E,), dtype=np.int32) for k in schema.episode}}
        fields = {"/state": schema.frame, "/action": schema.step}
        seen = {k: 0 for k in expected}
        try:
            for _, channel, message in reader.iter_messages(log_time_order=False):
                topic = channel.topic
                seen[topic] += 1
                if topic == "/camera":
                    img = RawImage.FromString(message.data)
                    e, t = divmod((message.log_time - T0_NS) // schema.step_ns, T + 1)
                    out["obs"][e, t] = np.frombuffer(img.data, dtype=np.uint8).reshape(H, W, 3)
                    continue
                rec = json.loads(message.data)
                e = rec["episode"]
                if topic == "/episode":
                    for k in schema.episode:
                        out[k][e] = rec[k]
                else:
                    for k in fields[topic]:
                        out[k][e, rec["step"]] = rec[k]
        except Exception as e:  # a garbled chunk (bad CRC, bad zstd frame, bad record)
            raise CorruptArtifactError(f"{path}: unreadable MCAP data ({type(e).__name__}); regenerate it") from None
        if seen != expected:
            raise CorruptArtifactError(f"{path}: read {seen} messages, summary promised {expected}; regenerate it")
    return out, meta
