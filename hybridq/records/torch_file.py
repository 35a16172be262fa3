"""Files `torch.load` reads, written without `torch.save`: a checkpoint costs a third as much.

`torch.save` costs ~0.3 ms even for a small dict with one tensor (its C++ zip writer, a
serialization id, a Python callback per object); a run writing a checkpoint every few
milliseconds of training paid it each time. This module writes the same format: a zip archive
(stored, not compressed) of `archive/data.pkl` (the object, pickled with protocol 2, tensors as
`torch._utils._rebuild_tensor_v2` of a persistent storage id, exactly as `torch.save` pickles
them), one `archive/data/<key>` record per tensor (its bytes, aligned to 64 bytes in the file
for `mmap=True`), `byteorder`, `version` and the format records `torch.save` adds. Only what
`torch.load(weights_only=True)` accepts goes in: dicts, lists, tuples, str, int, float, bool,
None and CPU tensors; anything else is a `TypeError`. `tests/test_torch_file.py` loads the
files back with `torch.load` (plain, `weights_only`, `mmap`) and with `zipfile`.
"""

from __future__ import annotations

import collections
import io
import pickle
import struct
import sys
import zlib
from typing import Any, BinaryIO

import numpy as np
import torch

ALIGNMENT = 64  # what torch.save records in `.storage_alignment` (and mmap loading needs)
# Past the plain zip format's 32-bit sizes and offsets `torch.save` writes the file (zip64).
ZIP32_LIMIT = 0xFFFF_FFFF

_STORAGE_TYPES = {
    torch.uint8: torch.ByteStorage,
    torch.int8: torch.CharStorage,
    torch.int16: torch.ShortStorage,
    torch.int32: torch.IntStorage,
    torch.int64: torch.LongStorage,
    torch.float16: torch.HalfStorage,
    torch.bfloat16: torch.BFloat16Storage,
    torch.float32: torch.FloatStorage,
    torch.float64: torch.DoubleStorage,
    torch.bool: torch.BoolStorage,
}
_PLAIN = (str, int, float, bool, type(None))
_UTF8_NAMES = 0x0800  # zip flag: names are UTF-8
_DOS_DATE = 0x21  # 1980-01-01, the zip format's first day (torch.save writes no time either)


# The function a plain CPU tensor pickles as (torch._utils._rebuild_tensor_v2), as torch's own
# `Tensor.__reduce_ex__` names it
_REBUILD_TENSOR = torch.zeros(1).__reduce_ex__(2)[0]


class _Storage:
    """Stands for a tensor's storage in the pickle: `persistent_id` turns it into the tuple
    `torch.load` looks up (`('storage', storage type, key, 'cpu', numel)`)."""

    __slots__ = ("pid",)

    def __init__(self, pid: tuple) -> None:
        self.pid = pid


class _Tensor:
    """Pickles as the tensor it stands for: `_rebuild_tensor_v2(storage, 0, shape, stride)`."""

    __slots__ = ("args",)

    def __init__(self, args: tuple) -> None:
        self.args = args

    def __reduce_ex__(self, protocol: int) -> tuple:
        return (_REBUILD_TENSOR, self.args)


class _Pickler(pickle.Pickler):
    def persistent_id(self, obj: Any) -> tuple | None:
        return obj.pid if type(obj) is _Storage else None


def _stand_ins(obj: Any, blobs: list[np.ndarray]) -> Any:
    """`obj` with each tensor replaced by a `_Tensor` and its bytes appended to `blobs`."""
    kind = type(obj)
    if kind in _PLAIN:
        return obj
    if kind is dict:
        return {k: _stand_ins(v, blobs) for k, v in obj.items()}
    if kind is list or kind is tuple:
        return kind(_stand_ins(v, blobs) for v in obj)
    if isinstance(obj, torch.Tensor):
        if obj.device.type != "cpu" or obj.requires_grad or obj.dtype not in _STORAGE_TYPES:
            raise TypeError(f"cannot store a {obj.dtype} tensor on {obj.device} here")
        t = obj if obj.is_contiguous() else obj.contiguous()
        # the elements' bytes (a view of the tensor's own elements, not its whole storage)
        blobs.append(t.reshape(-1).view(torch.uint8).numpy() if t.numel() else _EMPTY)
        pid = ("storage", _STORAGE_TYPES[t.dtype], str(len(blobs) - 1), "cpu", t.numel())
        # (a new empty hooks dict each, as torch pickles them: the same data.pkl bytes)
        hooks: collections.OrderedDict = collections.OrderedDict()
        return _Tensor((_Storage(pid), 0, tuple(t.shape), t.stride(), False, hooks))
    raise TypeError(f"cannot store a {kind.__name__} here (torch.load(weights_only=True))")


_EMPTY = np.empty(0, np.uint8)


def _records(obj: Any) -> list[tuple[bytes, Any]]:
    """The archive's records, in torch.save's order: (name, bytes or uint8 array)."""
    blobs: list[np.ndarray] = []
    stand_in = _stand_ins(obj, blobs)
    buf = io.BytesIO()
    _Pickler(buf, protocol=2).dump(stand_in)
    return [
        (b"archive/data.pkl", buf.getvalue()),
        (b"archive/.format_version", b"1"),
        (b"archive/.storage_alignment", str(ALIGNMENT).encode()),
        (b"archive/byteorder", sys.byteorder.encode()),
        *((b"archive/data/%d" % k, blob) for k, blob in enumerate(blobs)),
        (b"archive/version", b"3\n"),
    ]


def _pieces(records: list[tuple[bytes, Any]]) -> list[Any] | None:
    """The file as a list of buffers (headers and the records' data); None past
    `ZIP32_LIMIT`."""
    pieces: list[Any] = []
    central: list[bytes] = []
    offset = 0
    for name, data in records:
        size = len(data) if type(data) is bytes else data.nbytes
        crc = zlib.crc32(data)
        pad = (-(offset + 30 + len(name) + 4)) % ALIGNMENT  # data on an ALIGNMENT boundary
        extra = b"FB" + struct.pack("<H", pad) + b"Z" * pad  # torch.save's padding field
        # the fields the local header and the central directory's entry share
        common = struct.pack(
            "<HHHHHIIIH", 20, _UTF8_NAMES, 0, 0, _DOS_DATE, crc, size, size, len(name)
        )
        head = struct.pack("<I", 0x04034B50) + common + struct.pack("<H", len(extra)) + name
        head += extra
        central.append(
            struct.pack("<IH", 0x02014B50, 20) + common
            + struct.pack("<HHHHII", 0, 0, 0, 0, 0, offset) + name
        )  # fmt: skip
        pieces += (head, data)
        offset += len(head) + size
        if offset > ZIP32_LIMIT:
            return None
    directory = b"".join(central)
    n = len(records)
    end = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, n, n, len(directory), offset, 0)
    pieces += (directory, end)
    return pieces


def torch_file_bytes(obj: Any) -> bytes:
    """The bytes of a file `torch.load` reads back as `obj` (tensors as copies)."""
    pieces = _pieces(_records(obj))
    if pieces is None:
        buf = io.BytesIO()
        torch.save(obj, buf)
        return buf.getvalue()
    return b"".join(pieces)


def write_torch_file(file: BinaryIO, obj: Any) -> None:
    """Write `obj` to `file` as `torch_file_bytes` would, the tensors' bytes straight from
    their memory (no copy of a big table). `file.write` errors are raised as they are."""
    pieces = _pieces(_records(obj))
    if pieces is None:
        torch.save(obj, file)
        return
    for piece in pieces:
        file.write(piece)
