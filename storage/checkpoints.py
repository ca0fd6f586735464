"""A checkpoint that carries its own digest, so that a lone checkpoint file is verified too.

A checkpoint (torch.save's zip archive) is sealed by putting `gtl-sha256:<hex>` into the zip
archive's comment, the last field of its end-of-central-directory record: the hex is the sha256 of
the file with an empty comment, which is what torch.save wrote. torch.load ignores the comment.
`verify_checkpoint` checks the seal before anyone loads the file: a flipped byte anywhere (the
archive, its directory, the comment, the length fields) is refused. A file without a seal (written
before checkpoints were sealed) is reported as unsealed; inside a run the manifest still vouches
for it.
"""
from __future__ import annotations

import hashlib
import os
import struct
from pathlib import Path

from .atomic import atomic_write_bytes
from .errors import CheckpointError

SEAL_PREFIX = b"gtl-sha256:"
_EOCD = b"PK\x05\x06"
_EOCD_SIZE = 22
_ZIP_MAGIC = b"PK\x03\x04"
_MAX_COMMENT = 0xFFFF
_FOREIGN = {b"PAR1": "a Parquet file (a shard?)", b"\x89MCA": "an MCAP file", b"\x80\x02": "a raw pickle",
            b"\x80\x03": "a raw pickle", b"\x80\x04": "a raw pickle", b"\x80\x05": "a raw pickle"}


def _kind_of(head: bytes) -> str:
    for magic, what in _FOREIGN.items():
        if head.startswith(magic):
            return what
    return "not a zip archive"


def _split(path: Path, data: bytes) -> tuple[bytes, bytes]:
    """(the file with an empty zip comment, the comment) or CheckpointError when it is no zip."""
    if not data.startswith(_ZIP_MAGIC):
        raise CheckpointError(path, f"not a checkpoint written by `gtl train` ({_kind_of(data[:8])})")
    lo = max(0, len(data) - _EOCD_SIZE - _MAX_COMMENT)
    i = data.rfind(_EOCD, lo)
    while i >= 0:
        (n,) = struct.unpack("<H", data[i + 20:i + 22]) if i + 22 <= len(data) else (-1,)
        if i + _EOCD_SIZE + n == len(data):
            return data[:i + 20] + b"\x00\x00", data[i + 22:]
        i = data.rfind(_EOCD, lo, i)
    raise CheckpointError(path, "corrupt checkpoint: its zip directory is damaged or the file is truncated")


def seal_checkpoint(path: str | os.PathLike) -> str:
    """Put the digest into the checkpoint's zip comment (atomically); returns the hex digest.
    A checkpoint already sealed with a matching digest is left as it is."""
    path = Path(path)
    data = path.read_bytes()
    body, comment = _split(path, data)
    digest = hashlib.sha256(body).hexdigest()
    seal = SEAL_PREFIX + digest.encode()
    if comment == seal:
        return digest
    if comment and not comment.startswith(SEAL_PREFIX):
        raise CheckpointError(path, "its zip comment is not a gtl seal: not a checkpoint written by `gtl train`")
    if comment:  # a seal that does not match: the file changed since it was sealed
        raise CheckpointError(path, "corrupt checkpoint: it differs from the digest it carries")
    atomic_write_bytes(path, body[:-2] + struct.pack("<H", len(seal)) + seal)
    return digest


def verify_checkpoint(path: str | os.PathLike, repair_hint: str = "") -> bool:
    """Check the digest a checkpoint carries: True when sealed and intact, False when it has no seal
    (written before seals; the manifest vouches for it in a run); CheckpointError otherwise: not a zip
    (the message says what the file is), a damaged zip, or a digest that differs."""
    path = Path(path)
    with open(path, "rb") as f:
        data = f.read()
    body, comment = _split(path, data)
    if not comment:
        return False
    hint = f" ({repair_hint})" if repair_hint else ""
    if not comment.startswith(SEAL_PREFIX) or len(comment) != len(SEAL_PREFIX) + 64:
        raise CheckpointError(path, f"corrupt checkpoint: the digest it carries is damaged{hint}")
    if hashlib.sha256(body).hexdigest().encode() != comment[len(SEAL_PREFIX):]:
        raise CheckpointError(path, f"corrupt checkpoint: its content differs from the digest it carries (a flipped "
                                    f"or truncated byte){hint}")
    return True
