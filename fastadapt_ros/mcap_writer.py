"""An MCAP file in the ``ros2`` profile, as rosbag2 and Foxglove read it (no ROS import here).

Messages are stored as they travelled (CDR), each channel with a ``ros2msg`` schema carrying
the full message definition and the publishers' ``offered_qos_profiles``, each message with its
publisher's sequence number (a jump is a lost message); closing the file writes the summary
(statistics, indexes). Chunks are small so that a killed recorder loses at most the last
fraction of a second: what was written is still readable by a streaming reader.
"""
from __future__ import annotations

from pathlib import Path

from mcap.well_known import MessageEncoding, Profile, SchemaEncoding
from mcap.writer import CompressionType, Writer

from fastadapt_ros.msg_definitions import full_definition

CHUNK_BYTES = 256 * 1024


class RosMcapWriter:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "xb")  # never overwrite an earlier recording
        self._writer = Writer(self._file, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        self._writer.start(profile=Profile.ROS2, library="fastadapt_ros")
        self._schemas: dict[str, int] = {}
        self.message_counts: dict[str, int] = {}
        self._channels: dict[str, int] = {}

    def add_channel(self, topic: str, type_name: str, metadata: dict[str, str]) -> None:
        """Declare ``topic`` (absolute name) of ``type_name`` (``pkg/msg/Type``)."""
        if type_name not in self._schemas:
            definition = full_definition(type_name).encode()
            self._schemas[type_name] = self._writer.register_schema(type_name, SchemaEncoding.ROS2, definition)
        self._channels[topic] = self._writer.register_channel(
            topic, MessageEncoding.CDR, self._schemas[type_name], metadata)
        self.message_counts[topic] = 0

    def write(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int,
              sequence: int | None = None) -> None:
        """Add a message. ``sequence`` is the publisher's number for it, so that a reader sees where
        messages were lost; without one (0 or None), the channel's messages are numbered from 1."""
        count = self.message_counts[topic] + 1
        self._writer.add_message(self._channels[topic], log_time_ns, data, publish_time_ns, sequence or count)
        self.message_counts[topic] = count

    def close(self) -> None:
        if self._file.closed:
            return
        self._writer.finish()
        self._file.close()
