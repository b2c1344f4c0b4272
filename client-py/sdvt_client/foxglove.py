"""Camera frames as Foxglove's `foxglove.CompressedImage`, the message class of Foxglove's own
`foxglove-schemas-protobuf` package; the MCAP schema record is the FileDescriptorSet that
mcap-protobuf-support builds for it, as for the sdvt channels."""

from __future__ import annotations

import io
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap_protobuf.schema import build_file_descriptor_set

COMPRESSED_IMAGE = CompressedImage.DESCRIPTOR.full_name


def schema() -> bytes:
    """The FileDescriptorSet an MCAP schema record of `foxglove.CompressedImage` carries."""
    return build_file_descriptor_set(CompressedImage).SerializeToString()


def png(frame: Any) -> bytes:
    """An RGB (or RGBA, or grey) uint8 frame as PNG: lossless, so a frame reads back exactly."""
    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(frame, dtype=np.uint8)).save(out, format="PNG", compress_level=1)
    return out.getvalue()


def compressed_image(frame: Any, time_ns: int, frame_id: str = "camera") -> bytes:
    """A serialised `foxglove.CompressedImage` of `frame` (PNG) stamped `time_ns`."""
    message = CompressedImage(frame_id=frame_id, data=png(frame), format="png")
    message.timestamp.seconds, message.timestamp.nanos = divmod(time_ns, 1_000_000_000)
    return message.SerializeToString()
