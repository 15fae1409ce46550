"""Rewrites a damaged recording (a killed run's file) into a valid, indexed MCAP file.

Every message of every complete chunk is copied, with its schema, channel, log and publish times
and sequence number, together with the metadata records and attachments; a ``csweep.recovery``
metadata record says what was kept. The output has a summary section (statistics, chunk,
attachment and metadata indexes) and a footer, so any MCAP reader opens it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from mcap.records import Attachment, Channel, Message, Metadata, Schema

from csweep_mj.record.reader import McapScan, RecordingError
from csweep_mj.record.writer import (
    AppendOnlyFile,
    RecorderConfig,
    RecorderError,
    make_mcap_writer,
)

RECOVERY_METADATA_NAME = "csweep.recovery"


@dataclass(frozen=True)
class RecoverySummary:
    """What ``recover`` copied."""

    messages: int
    """Messages copied."""
    message_counts: dict[str, int]
    """Messages copied, by topic."""
    chunks: int
    """Complete chunks read from the input."""
    corrupt_chunks: int
    """Chunks whose data failed to decompress or its CRC (skipped)."""
    orphan_messages: int
    """Messages dropped because their channel was defined in a damaged chunk."""
    metadata_records: int
    """Metadata records copied (the recovery record not counted)."""
    attachments: int
    """Attachments copied."""
    had_footer: bool
    """Whether the input was closed properly after all."""
    bytes_read: int
    """Bytes of the input that held complete records."""
    bytes_dropped: int
    """Bytes at the end of the input that were cut short (the chunk a kill lost)."""
    stop_reason: str
    """Why reading stopped, empty when it reached the footer."""


def recover(
    in_path: str | Path, out_path: str | Path, config: RecorderConfig | None = None
) -> RecoverySummary:
    """Copies every readable record of ``in_path`` into a new indexed file ``out_path``.

    Args:
        in_path: a recording, closed or not (e.g. left by a SIGKILLed run).
        out_path: the file to write (must not be ``in_path``). It is written beside itself
            under a temporary name and renamed into place, so a failure midway leaves an
            existing ``out_path`` as it was.
        config: chunk size and compression of the output; the recorder's defaults when None.

    Returns:
        What was copied and what was lost.

    Raises:
        RecordingError: the input is missing, empty or not MCAP, or is the output itself, or
            the output cannot be written (a full disk, a size limit, another writer holding it).
    """
    in_path, out_path = Path(in_path), Path(out_path)
    scan = McapScan(in_path)
    if out_path.exists() and os.path.samefile(in_path, out_path):
        raise RecordingError(f"recover would overwrite its input {in_path}: name another output")
    config = config if config is not None else RecorderConfig()
    try:
        return _copy(scan, in_path, out_path, config)
    except (OSError, RecorderError) as err:
        reason = err.strerror if isinstance(err, OSError) and err.strerror else str(err)
        raise RecordingError(f"cannot write {out_path}: {reason}") from None


def _copy(scan: McapScan, in_path: Path, out_path: Path, config: RecorderConfig) -> RecoverySummary:
    """``recover``'s copy of every readable record of ``scan`` into ``out_path``, which appears
    whole or not at all (locked like every recording while it is written)."""
    sink = AppendOnlyFile(out_path, fsync_on_flush=True, whole_only=True)
    writer = make_mcap_writer(sink, config)
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    topics: dict[int, str] = {}
    counts: dict[str, int] = {}
    metadata_records = attachments = orphans = 0
    try:
        for record in scan:
            if isinstance(record, Schema):
                schema_ids[record.id] = writer.register_schema(
                    name=record.name, encoding=record.encoding, data=record.data
                )
            elif isinstance(record, Channel):
                channel_ids[record.id] = writer.register_channel(
                    topic=record.topic,
                    message_encoding=record.message_encoding,
                    schema_id=schema_ids.get(record.schema_id, 0),
                    metadata=dict(record.metadata),
                )
                topics[record.id] = record.topic
            elif isinstance(record, Message) and record.channel_id not in channel_ids:
                orphans += 1  # its channel was defined in a damaged chunk
            elif isinstance(record, Message):
                writer.add_message(
                    channel_id=channel_ids[record.channel_id],
                    log_time=record.log_time,
                    data=record.data,
                    publish_time=record.publish_time,
                    sequence=record.sequence,
                )
                topic = topics[record.channel_id]
                counts[topic] = counts.get(topic, 0) + 1
            elif isinstance(record, Metadata):
                writer.add_metadata(record.name, dict(record.metadata))
                metadata_records += 1
            elif isinstance(record, Attachment):
                writer.add_attachment(
                    create_time=record.create_time,
                    log_time=record.log_time,
                    name=record.name,
                    media_type=record.media_type,
                    data=record.data,
                )
                attachments += 1
        summary = RecoverySummary(
            messages=sum(counts.values()),
            message_counts=dict(sorted(counts.items())),
            chunks=scan.chunks,
            corrupt_chunks=scan.corrupt_chunks,
            orphan_messages=orphans,
            metadata_records=metadata_records,
            attachments=attachments,
            had_footer=scan.has_footer,
            bytes_read=scan.valid_bytes,
            bytes_dropped=scan.file_bytes - scan.valid_bytes,
            stop_reason=scan.stop_reason,
        )
        writer.add_metadata(
            RECOVERY_METADATA_NAME,
            {
                "source_file": in_path.name,
                "messages": str(summary.messages),
                "chunks": str(summary.chunks),
                "corrupt_chunks": str(summary.corrupt_chunks),
                "bytes_dropped": str(summary.bytes_dropped),
                "stop_reason": summary.stop_reason,
            },
        )
        writer.finish()
        sink.flush()
        sink.close()
    finally:
        sink.discard()  # after a failure: the partial copy goes, an earlier output stays
    return summary
