"""TensorBoard event files, written on the calling thread.

The format TensorBoard reads (tfrecord framing around serialized `Event` protobufs): per
record, the length as little-endian uint64, the masked CRC-32C of those 8 bytes, the data and
the masked CRC-32C of the data. The file is named as `SummaryWriter` names it and starts with
the same `file_version` event.

`torch.utils.tensorboard.SummaryWriter` hands every event to a writer thread and computes the
CRCs in pure Python (~100 ns a byte); a flush then waits for that thread, and in a training
run each checkpoint's flush cost the loop 1.3-3 ms on this 2-core machine. The records here
are small (a logging point's scalars: ~300 bytes), so they are written where they are made,
with the CRC compiled.
"""

from __future__ import annotations

import functools
import itertools
import math
import os
import socket
import struct
import time
from pathlib import Path

import numpy as np
from tensorboard.compat.proto.event_pb2 import Event, SessionLog, SourceMetadata
from tensorboard.compat.proto.summary_pb2 import Summary, SummaryMetadata

from hybridq.world.kernels import jit

_CASTAGNOLI = 0x82F63B78  # CRC-32C, reflected polynomial


def _crc_table() -> np.ndarray:
    table = np.zeros(256, dtype=np.uint32)
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ _CASTAGNOLI if c & 1 else c >> 1
        table[i] = c
    return table


_TABLE = _crc_table()


@jit
def _crc32c(data: np.ndarray, start: int, end: int, table: np.ndarray) -> np.uint32:
    """CRC-32C of `data[start:end]`."""
    crc = np.uint32(0xFFFFFFFF)
    for i in range(start, end):
        crc = table[(crc ^ data[i]) & 0xFF] ^ (crc >> np.uint32(8))
    return crc ^ np.uint32(0xFFFFFFFF)


@jit
def _masked_crc(data: np.ndarray, start: int, end: int, table: np.ndarray) -> np.uint32:
    """The CRC tfrecord stores for `data[start:end]`: CRC-32C rotated right by 15 bits plus a
    constant."""
    x = np.uint64(_crc32c(data, start, end, table))
    return np.uint32(
        (((x >> np.uint64(15)) | (x << np.uint64(17))) + np.uint64(0xA282EAD8))
        & np.uint64(0xFFFFFFFF)
    )


def crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli) of `data`."""
    return int(_crc32c(np.frombuffer(data, dtype=np.uint8), 0, len(data), _TABLE))


def masked_crc32c(data: bytes) -> int:
    """The CRC tfrecord stores (`_masked_crc`) of `data`."""
    return int(_masked_crc(np.frombuffer(data, dtype=np.uint8), 0, len(data), _TABLE))


@jit
def _frame_kernel(data: np.ndarray, lengths: np.ndarray, table: np.ndarray, out: np.ndarray):
    """The records `data` holds one after another (`lengths`), each framed into `out`: its
    length (uint64), that field's masked CRC, the record, its masked CRC (little-endian)."""
    a = p = 0
    for k in range(lengths.size):
        n = lengths[k]
        for b in range(8):
            out[p + b] = (n >> (8 * b)) & 0xFF
        crc = _masked_crc(out, p, p + 8, table)
        for b in range(4):
            out[p + 8 + b] = (crc >> np.uint32(8 * b)) & np.uint32(0xFF)
        p += 12
        out[p : p + n] = data[a : a + n]
        crc = _masked_crc(data, a, a + n, table)
        for b in range(4):
            out[p + n + b] = (crc >> np.uint32(8 * b)) & np.uint32(0xFF)
        p += n + 4
        a += n


def frame_records(records: list[bytes]) -> bytes:
    """`frame_record` of each record, joined, in one compiled call (a call per CRC cost ~4 us
    each in a run, two a record)."""
    data = b"".join(records)
    lengths = np.fromiter(map(len, records), dtype=np.int64, count=len(records))
    out = np.empty(len(data) + 16 * len(records), dtype=np.uint8)
    _frame_kernel(np.frombuffer(data, dtype=np.uint8), lengths, _TABLE, out)
    return out.tobytes()


def frame_record(data: bytes) -> bytes:
    """One tfrecord: length, its masked CRC, the data, its masked CRC."""
    return frame_records([data])


def scalar_summary(values: dict[str, float]) -> Summary:
    """One `Summary` of scalars, each as `add_scalar` writes it: a float32 `simple_value`."""
    return Summary(value=[Summary.Value(tag=k, simple_value=float(v)) for k, v in values.items()])


def _varint(n: int) -> bytes:
    """Protobuf's base-128 varint of `n` (a negative int64 as its 64-bit two's complement)."""
    n &= (1 << 64) - 1
    out = bytearray()
    while n > 0x7F:
        out.append(n & 0x7F | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _scalar_value_prefix(tag: str) -> bytes:
    """`Summary.value` entry for `tag` up to its float: field 1 (length-delimited) holding a
    `Summary.Value` of 5 bytes more than its tag field (field 2: fixed32 key and 4 bytes)."""
    name = tag.encode()
    field = (b"\x0a" + _varint(len(name)) + name) if name else b""  # "" is not written
    return b"\x0a" + _varint(len(field) + 5) + field + b"\x15"


@functools.lru_cache(maxsize=64)
def _summary_layout(tags: tuple[str, ...]) -> tuple[struct.Struct, tuple[bytes, ...], list]:
    """A `Summary` of scalars under `tags` as one struct: each entry's prefix, then its float;
    and the struct's arguments with the prefixes in place (the floats go between them)."""
    prefixes = tuple(_scalar_value_prefix(t) for t in tags)
    layout = struct.Struct("<" + "".join(f"{len(p)}sf" for p in prefixes))
    return layout, prefixes, [x for p in prefixes for x in (p, 0.0)]


def scalar_event(values: dict[str, float], step: int, wall_time: float) -> bytes:
    """`Event(wall_time=, step=, summary=scalar_summary(values)).SerializeToString()`, made
    directly: the protobuf objects took ~90 us a logging point in a run, ~10 ms of a short
    one. Fields in number order, as protobuf writes them; zero `wall_time` and `step` left
    out (proto3), the summary and each float (both in a oneof) always written."""
    layout, prefixes, template = _summary_layout(tuple(values))
    floats = list(map(float, values.values()))
    args = template.copy()
    args[1::2] = floats  # (an argument list filled in one step: a generator took half the time)
    try:
        summary = layout.pack(*args)
    except OverflowError:  # beyond float32: protobuf stores inf, as numpy's cast does
        with np.errstate(over="ignore"):
            as_float32 = np.array(floats).astype(np.float32)
        summary = b"".join(p + v.tobytes() for p, v in zip(prefixes, as_float32, strict=True))
    parts = []
    if wall_time != 0 or math.copysign(1.0, wall_time) < 0:
        parts.append(b"\x09" + struct.pack("<d", wall_time))
    if step:
        parts.append(b"\x10" + _varint(int(step)))
    parts.append(b"\x2a" + _varint(len(summary)) + summary)
    return b"".join(parts)


_file_numbers = itertools.count()  # two files of one process in one second get two names


class EventFile:
    """A new TensorBoard event file in `log_dir`, written synchronously: `add_summary` writes
    into the file's buffer, `flush` puts it on disk. `purge_step`: a resumed run's first step,
    the points a killed run logged from it on being hidden (as `SummaryWriter(purge_step=)`)."""

    def __init__(self, log_dir: str | Path, purge_step: int | None = None) -> None:
        log_dir = Path(log_dir)
        log_dir.mkdir(parents=True, exist_ok=True)
        stamp, host, pid = int(time.time()), socket.gethostname(), os.getpid()
        name = f"events.out.tfevents.{stamp:010d}.{host}.{pid}.{next(_file_numbers)}"
        self.path = log_dir / name
        self._file = self.path.open("wb")
        source = SourceMetadata(writer="hybridq.records.event_file")
        self.add_event(
            Event(wall_time=time.time(), file_version="brain.Event:2", source_metadata=source)
        )
        if purge_step is not None:
            wall = time.time()
            self.add_event(Event(wall_time=wall, step=purge_step, file_version="brain.Event:2"))
            start = SessionLog(status=SessionLog.START)
            self.add_event(Event(wall_time=wall, step=purge_step, session_log=start))
        self.flush()

    def add_event(self, event) -> None:
        self._file.write(frame_record(event.SerializeToString()))

    def add_summary(self, summary, step: int | None, wall_time: float) -> None:
        """One `Event` holding `summary` at `step` (None: no step, as for hparams)."""
        event = Event(wall_time=wall_time, summary=summary)
        if step is not None:
            event.step = int(step)
        self.add_event(event)

    def add_scalars(self, values: dict[str, float], step: int, wall_time: float) -> None:
        """One `Event` of `scalar_summary(values)` at `step` (`scalar_event`)."""
        self._file.write(frame_record(scalar_event(values, step, wall_time)))

    def add_scalar_points(self, points: list[tuple[int, dict[str, float], float]]) -> None:
        """`add_scalars` of each `(step, values, wall_time)`, framed together."""
        if points:
            events = [scalar_event(values, step, wall) for step, values, wall in points]
            self._file.write(frame_records(events))

    def flush(self) -> None:
        if not self._file.closed:
            self._file.flush()

    def close(self) -> None:
        self._file.close()


# the hparams plugin's names (tensorboard.plugins.hparams.metadata; importing that module
# takes ~0.7 s, the protos alone ~0.05 s)
_HPARAMS_PLUGIN, _HPARAMS_VERSION = "hparams", 0
_EXPERIMENT_TAG = "_hparams_/experiment"
_SESSION_START_TAG = "_hparams_/session_start_info"
_SESSION_END_TAG = "_hparams_/session_end_info"


def hparams_summaries(hparams: dict[str, int | float | str | bool], metrics: list[str]) -> list:
    """The three summaries of TensorBoard's HPARAMS tab, as
    `torch.utils.tensorboard.summary.hparams` makes them (numbers and bools as numbers,
    strings as strings; None skipped): the experiment (hyperparameter and metric names), the
    session start (the values) and its end (success). Without importing
    `torch.utils.tensorboard` (~0.2 s of a short run's start-up)."""
    from tensorboard.plugins.hparams.api_pb2 import (
        DataType,
        Experiment,
        HParamInfo,
        MetricInfo,
        MetricName,
        Status,
    )
    from tensorboard.plugins.hparams.plugin_data_pb2 import (
        HParamsPluginData,
        SessionEndInfo,
        SessionStartInfo,
    )

    start = SessionStartInfo()
    infos = []
    for k, v in hparams.items():
        if v is None:
            continue
        if isinstance(v, int | float):  # bool too, as torch does
            start.hparams[k].number_value = v
            infos.append(HParamInfo(name=k, type=DataType.Value("DATA_TYPE_FLOAT64")))
        elif isinstance(v, str):
            start.hparams[k].string_value = v
            infos.append(HParamInfo(name=k, type=DataType.Value("DATA_TYPE_STRING")))
        else:
            raise ValueError(f"hparam {k}: {type(v).__name__}, not int, float, str or bool")
    experiment = Experiment(
        hparam_infos=infos, metric_infos=[MetricInfo(name=MetricName(tag=k)) for k in metrics]
    )
    end = SessionEndInfo(status=Status.Value("STATUS_SUCCESS"))

    def summary(tag: str, **data) -> Summary:
        content = HParamsPluginData(version=_HPARAMS_VERSION, **data).SerializeToString()
        plugin = SummaryMetadata.PluginData(plugin_name=_HPARAMS_PLUGIN, content=content)
        return Summary(value=[Summary.Value(tag=tag, metadata=SummaryMetadata(plugin_data=plugin))])

    return [
        summary(_EXPERIMENT_TAG, experiment=experiment),
        summary(_SESSION_START_TAG, session_start_info=start),
        summary(_SESSION_END_TAG, session_end_info=end),
    ]
