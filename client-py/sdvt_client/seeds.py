"""The session seed scheme shared with the Rust core (`core/src/noise.rs: session_seed`): the
same checkpoint, task, variant and meta-episode index give the same random stream in the
trainer's evaluation, the server and this client."""

from __future__ import annotations

import hashlib
import struct

_DOMAIN = b"sdvt-session-v1\0"


def session_seed(benchmark_seed: int, task: str, variant: int, meta_episode: int = 0) -> int:
    """The first 8 bytes (little-endian) of sha256("sdvt-session-v1\\0" || benchmark_seed u64 LE ||
    task || 0 || variant u32 LE || meta_episode u64 LE)."""
    digest = hashlib.sha256(
        _DOMAIN
        + struct.pack("<Q", benchmark_seed)
        + task.encode()
        + b"\0"
        + struct.pack("<I", variant)
        + struct.pack("<Q", meta_episode)
    ).digest()
    return struct.unpack("<Q", digest[:8])[0]
