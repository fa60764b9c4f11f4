"""Episode shards as MCAP: Foxglove-viewable frames plus state, action and episode channels.

Channels (one message per frame / step / episode; log time = 1 s + global step × 40 ms, so
Foxglove Studio plays episodes back to back at real time):
  /camera   foxglove.RawImage (protobuf), encoding rgb8, one per frame (T + 1 per episode)
  /state    JSON {"episode", "step", "qpos": [x, y], "qvel": [vx, vy]}, one per frame
  /action   JSON {"episode", "step", "action": [ax, ay]}, one per step (T per episode)
  /episode  JSON {"episode", "layout", "layout_index", "steps", "rows"}: an episode boundary,
            logged at the episode's first frame
Metadata record "hwm.episodes": format, counts, image size, layout names and rows, and any
caller fields (params, job key) as JSON strings.

Completeness: the writer writes `<name>.partial`, finishes (summary + footer), fsyncs and
renames. The reader requires a valid footer and summary and the exact message counts the
metadata promises; anything else raises CorruptArtifactError, never short data.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from storage.errors import CorruptArtifactError

FORMAT = "hwm-maze-episodes/1"
METADATA_NAME = "hwm.episodes"
T0_NS = 1_000_000_000
STEP_NS = 40_000_000  # one environment step = 4 physics steps of 10 ms

_STATE_SCHEMA = {
    "type": "object",
    "properties": {"episode": {"type": "integer"}, "step": {"type": "integer"},
                   "qpos": {"type": "array", "items": {"type": "number"}},
                   "qvel": {"type": "array", "items": {"type": "number"}}},
}
_ACTION_SCHEMA = {
    "type": "object",
    "properties": {"episode": {"type": "integer"}, "step": {"type": "integer"},
                   "action": {"type": "array", "items": {"type": "number"}}},
}
_EPISODE_SCHEMA = {
    "type": "object",
    "properties": {"episode": {"type": "integer"}, "layout": {"type": "string"},
                   "layout_index": {"type": "integer"}, "steps": {"type": "integer"},
                   "rows": {"type": "array", "items": {"type": "string"}}},
}


class EpisodeWriter:
    """Stream episodes into an MCAP shard; the file appears under `path` only after close()."""

    def __init__(self, path: str | Path, n_episodes: int, steps: int, resolution: int,
                 layouts: dict[str, list[str]], meta: dict[str, Any] | None = None, chunk_size: int = 4 << 20):
        from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
        from mcap_protobuf.schema import register_schema

        self._RawImage = RawImage
        self.path = Path(path)
        self.partial = self.path.with_name(self.path.name + ".partial")
        self.n_episodes, self.steps, self.resolution = n_episodes, steps, resolution
        self.layout_names = list(layouts)
        self.layouts = {k: list(v) for k, v in layouts.items()}
        self._written = 0
        self._f = open(self.partial, "wb")
        self._w = Writer(self._f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="hwm")
        image_schema = register_schema(self._w, RawImage)

        def json_schema(name: str, schema: dict) -> int:
            return self._w.register_schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode())

        self._camera = self._w.register_channel("/camera", "protobuf", image_schema)
        self._state = self._w.register_channel("/state", "json", json_schema("hwm.State", _STATE_SCHEMA))
        self._action = self._w.register_channel("/action", "json", json_schema("hwm.Action", _ACTION_SCHEMA))
        self._episode = self._w.register_channel("/episode", "json", json_schema("hwm.Episode", _EPISODE_SCHEMA))
        record = {"format": FORMAT, "n_episodes": str(n_episodes), "steps": str(steps),
                  "height": str(resolution), "width": str(resolution),
                  "layout_names": json.dumps(self.layout_names), "layouts": json.dumps(self.layouts)}
        for k, v in (meta or {}).items():
            record[k] = v if isinstance(v, str) else json.dumps(v, sort_keys=True)
        self._w.add_metadata(METADATA_NAME, record)

    def add_episode(self, layout_index: int, obs: np.ndarray, qpos: np.ndarray, qvel: np.ndarray,
                    action: np.ndarray) -> None:
        """obs (T+1, H, W, 3) uint8; qpos, qvel (T+1, 2) float32; action (T, 2) float32."""
        e, T = self._written, self.steps
        if e >= self.n_episodes:
            raise ValueError(f"shard declared {self.n_episodes} episodes; got more")
        assert obs.shape == (T + 1, self.resolution, self.resolution, 3) and obs.dtype == np.uint8, obs.shape
        assert qpos.shape == qvel.shape == (T + 1, 2) and action.shape == (T, 2)
        name = self.layout_names[layout_index]
        t0 = T0_NS + e * (T + 1) * STEP_NS
        self._w.add_message(self._episode, log_time=t0, publish_time=t0, sequence=e, data=json.dumps(
            {"episode": e, "layout": name, "layout_index": int(layout_index), "steps": T,
             "rows": self.layouts[name]}).encode())
        for t in range(T + 1):
            ts = t0 + t * STEP_NS
            img = self._RawImage(frame_id="maze", width=self.resolution, height=self.resolution,
                                 encoding="rgb8", step=3 * self.resolution, data=obs[t].tobytes())
            img.timestamp.FromNanoseconds(ts)
            self._w.add_message(self._camera, log_time=ts, publish_time=ts, sequence=t, data=img.SerializeToString())
            # float() of a float32 is exact and JSON floats round-trip float64 exactly
            self._w.add_message(self._state, log_time=ts, publish_time=ts, sequence=t, data=json.dumps(
                {"episode": e, "step": t, "qpos": [float(v) for v in qpos[t]],
                 "qvel": [float(v) for v in qvel[t]]}).encode())
            if t < T:
                self._w.add_message(self._action, log_time=ts, publish_time=ts, sequence=t, data=json.dumps(
                    {"episode": e, "step": t, "action": [float(v) for v in action[t]]}).encode())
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


def write_episodes(path: str | Path, data: dict[str, np.ndarray], layouts: dict[str, list[str]],
                   meta: dict[str, Any] | None = None) -> Path:
    """Write arrays in the episodes.npz layout (obs, qpos, qvel, action, layout) as one shard."""
    E, T1 = data["obs"].shape[:2]
    w = EpisodeWriter(path, E, T1 - 1, data["obs"].shape[2], layouts, meta)
    for e in range(E):
        w.add_episode(int(data["layout"][e]), data["obs"][e], data["qpos"][e], data["qvel"][e], data["action"][e])
    return w.close()


def verify_shard(path: str | Path) -> dict[str, str]:
    """Cheap completeness check (footer, summary, message counts; no message data read).

    Returns the shard's metadata record; raises CorruptArtifactError for an incomplete shard.
    """
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary, meta = _checked_summary(reader, path)
        _check_counts(summary, meta, path)
        return meta


def _checked_summary(reader, path) -> tuple[Any, dict[str, str]]:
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
    if meta is None or meta.get("format") != FORMAT:
        raise CorruptArtifactError(f"{path}: not an {FORMAT} shard (metadata {METADATA_NAME!r} missing)")
    return summary, meta


def _check_counts(summary, meta: dict[str, str], path) -> None:
    E, T = int(meta["n_episodes"]), int(meta["steps"])
    counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
    expected = {"/camera": E * (T + 1), "/state": E * (T + 1), "/action": E * T, "/episode": E}
    if any(counts.get(k, 0) != n for k, n in expected.items()):
        raise CorruptArtifactError(f"{path}: message counts {counts} do not match {expected}; regenerate it")


def read_episodes(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Read a shard back into the episodes.npz arrays (+ its metadata record).

    Raises CorruptArtifactError if the footer/summary is missing or message counts disagree with
    the metadata (a truncated or half-written shard), so short data is never returned.
    """
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)  # a flipped bit is an error, not bad pixels
        summary, meta = _checked_summary(reader, path)
        _check_counts(summary, meta, path)
        E, T, H, W = (int(meta[k]) for k in ("n_episodes", "steps", "height", "width"))
        expected = {"/camera": E * (T + 1), "/state": E * (T + 1), "/action": E * T, "/episode": E}
        names = json.loads(meta["layout_names"])
        out = {
            "obs": np.empty((E, T + 1, H, W, 3), dtype=np.uint8),
            "qpos": np.empty((E, T + 1, 2), dtype=np.float32),
            "qvel": np.empty((E, T + 1, 2), dtype=np.float32),
            "action": np.empty((E, T, 2), dtype=np.float32),
            "layout": np.empty((E,), dtype=np.int32),
            "layout_names": np.array(names, dtype=np.str_),
        }
        seen = {k: 0 for k in expected}
        try:
            for _, channel, message in reader.iter_messages(log_time_order=False):
                topic = channel.topic
                seen[topic] += 1
                if topic == "/camera":
                    img = RawImage.FromString(message.data)
                    e, t = divmod((message.log_time - T0_NS) // STEP_NS, T + 1)
                    out["obs"][e, t] = np.frombuffer(img.data, dtype=np.uint8).reshape(H, W, 3)
                    continue
                rec = json.loads(message.data)
                e = rec["episode"]
                if topic == "/state":
                    out["qpos"][e, rec["step"]] = rec["qpos"]
                    out["qvel"][e, rec["step"]] = rec["qvel"]
                elif topic == "/action":
                    out["action"][e, rec["step"]] = rec["action"]
                elif topic == "/episode":
                    out["layout"][e] = rec["layout_index"]
        except Exception as e:  # a garbled chunk (bad CRC, bad zstd frame, bad record)
            raise CorruptArtifactError(f"{path}: unreadable MCAP data ({type(e).__name__}); regenerate it") from None
        if seen != expected:
            raise CorruptArtifactError(f"{path}: read {seen} messages, summary promised {expected}; regenerate it")
    return out, meta
