"""Foxglove's `foxglove.CompressedImage` message, built here from its schema (Foxglove's
published `foxglove/CompressedImage.proto`: timestamp = 1, data = 2, format = 3, frame_id = 4)
rather than taken from the `foxglove-schemas-protobuf` package, so that camera frames need no
extra dependency. Its own descriptor pool keeps it apart from that package's, should a program
import both."""

from __future__ import annotations

import functools
import io
from typing import Any

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2

COMPRESSED_IMAGE = "foxglove.CompressedImage"


def _compressed_image_file() -> descriptor_pb2.FileDescriptorProto:
    field = descriptor_pb2.FieldDescriptorProto
    file = descriptor_pb2.FileDescriptorProto(
        name="foxglove/CompressedImage.proto",
        package="foxglove",
        syntax="proto3",
        dependency=["google/protobuf/timestamp.proto"],
    )
    message = file.message_type.add(name="CompressedImage")
    message.field.add(name="timestamp", number=1, type=field.TYPE_MESSAGE, type_name=".google.protobuf.Timestamp")
    for name, number, kind in [
        ("frame_id", 4, field.TYPE_STRING),
        ("data", 2, field.TYPE_BYTES),
        ("format", 3, field.TYPE_STRING),
    ]:
        message.field.add(name=name, number=number, type=kind)
    for f in message.field:
        f.label = field.LABEL_OPTIONAL
    return file


@functools.cache
def schema() -> tuple[bytes, Any]:
    """The FileDescriptorSet an MCAP schema record carries (Timestamp's file first, as it is
    imported) and the message class."""
    timestamp = descriptor_pb2.FileDescriptorProto()
    timestamp_pb2.DESCRIPTOR.CopyToProto(timestamp)
    files = [timestamp, _compressed_image_file()]
    pool = descriptor_pool.DescriptorPool()
    for file in files:
        pool.Add(file)
    message = message_factory.GetMessageClass(pool.FindMessageTypeByName(COMPRESSED_IMAGE))
    return descriptor_pb2.FileDescriptorSet(file=files).SerializeToString(), message


def png(frame: Any) -> bytes:
    """An RGB (or RGBA, or grey) uint8 frame as PNG: lossless, so a frame reads back exactly."""
    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(frame, dtype=np.uint8)).save(out, format="PNG", compress_level=1)
    return out.getvalue()


def compressed_image(frame: Any, time_ns: int, frame_id: str = "camera") -> bytes:
    """A serialised `foxglove.CompressedImage` of `frame` (PNG) stamped `time_ns`."""
    _, message_class = schema()
    message = message_class(frame_id=frame_id, data=png(frame), format="png")
    message.timestamp.seconds, message.timestamp.nanos = divmod(time_ns, 1_000_000_000)
    return message.SerializeToString()
