"""`records/torch_file.py`: files written without torch.save that torch.load reads back."""

from __future__ import annotations

import io
import math
import zipfile

import pytest
import torch

from hybridq.records import torch_file
from hybridq.records.torch_file import ALIGNMENT, torch_file_bytes, write_torch_file


def _payload() -> dict:
    base = torch.arange(40, dtype=torch.float32).reshape(5, 8)
    return {
        "format": 3,
        "text": "Grüße, ünïcode and a long string " * 20,
        "numbers": [0, -1, 2**62, 1.5, math.inf, -0.0, True, False, None, (1, "two", 3.0)],
        "tensors": {
            **{
                str(dtype): torch.arange(7).to(dtype)
                for dtype in (
                    torch.uint8,
                    torch.int8,
                    torch.int16,
                    torch.int32,
                    torch.int64,
                    torch.float16,
                    torch.bfloat16,
                    torch.float32,
                    torch.float64,
                    torch.bool,
                )
            },  # fmt: skip
            "scalar": torch.tensor(2.5, dtype=torch.float64),
            "empty": torch.zeros(0, 3, dtype=torch.int64),
            "transposed": base.t(),  # not contiguous
            "slice": base.reshape(-1)[13:29],  # a view at an offset in a bigger storage
            "nan": torch.tensor([math.nan, -math.inf, 1e-45]),
        },
        "nested": [{"a": torch.ones(2, 2, dtype=torch.int32)}, []],
        "empty": {},
    }


def _same(a, b) -> bool:
    if isinstance(a, torch.Tensor):
        return (
            isinstance(b, torch.Tensor)
            and a.dtype == b.dtype
            and a.shape == b.shape
            and torch.equal(a.reshape(-1).view(torch.uint8), b.reshape(-1).view(torch.uint8))
        )  # bytes, so NaN compares
    if isinstance(a, dict):
        return isinstance(b, dict) and list(a) == list(b) and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return type(a) is type(b) and len(a) == len(b) and all(map(_same, a, b))
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return type(a) is type(b) and a == b and str(a) == str(b)  # -0.0 vs 0.0


@pytest.mark.parametrize("how", ["plain", "weights_only", "mmap"])
def test_torch_load_reads_the_file_back(tmp_path, how):
    obj = _payload()
    path = tmp_path / "x.pt"
    path.write_bytes(torch_file_bytes(obj))
    kwargs = {"plain": {"weights_only": False}, "weights_only": {"weights_only": True}}.get(
        how, {"weights_only": True, "mmap": True}
    )
    loaded = torch.load(path, **kwargs)
    assert _same(obj, loaded)
    assert not _same(obj, {**loaded, "format": 4})  # the comparison can fail
    assert loaded["tensors"]["transposed"].is_contiguous()


def test_same_records_and_pickle_as_torch_save():
    """For tensors with storages of their own, `data.pkl` is byte for byte torch.save's, and the
    records are torch.save's (but its random serialization id)."""
    obj = _payload()
    obj["tensors"].pop("slice")  # torch.save stores the whole storage of a view
    obj["tensors"]["transposed"] = obj["tensors"]["transposed"].contiguous()
    ref_buf = io.BytesIO()
    torch.save(obj, ref_buf)
    ref = zipfile.ZipFile(ref_buf)
    mine = zipfile.ZipFile(io.BytesIO(torch_file_bytes(obj)))
    assert mine.testzip() is None
    assert mine.namelist() == [n for n in ref.namelist() if n != "archive/.data/serialization_id"]
    for name in mine.namelist():
        assert mine.read(name) == ref.read(name), name
    assert len([n for n in mine.namelist() if n.startswith("archive/data/")]) == 15


def test_records_are_stored_and_aligned():
    data = torch_file_bytes(_payload())
    archive = zipfile.ZipFile(io.BytesIO(data))
    for info in archive.infolist():
        assert info.compress_type == zipfile.ZIP_STORED
        name_len, extra_len = (int.from_bytes(data[info.header_offset + k :][:2], "little")
                               for k in (26, 28))  # fmt: skip
        start = info.header_offset + 30 + name_len + extra_len
        assert start % ALIGNMENT == 0, info.filename
        assert data[start : start + info.file_size] == archive.read(info.filename)


def test_streamed_file_is_the_same_bytes(tmp_path):
    obj = _payload()
    path = tmp_path / "x.pt"
    with path.open("wb") as f:
        write_torch_file(f, obj)
    assert path.read_bytes() == torch_file_bytes(obj)


class _FullDisk(io.BytesIO):
    def write(self, data) -> int:
        if self.tell() > 100:
            raise OSError(28, "No space left on device")
        return super().write(data)


def test_a_write_error_is_raised_as_it_is():
    with pytest.raises(OSError, match="No space left"):
        write_torch_file(_FullDisk(), _payload())


class _Thing:
    pass


@pytest.mark.parametrize(
    "value, kind",
    [
        (_Thing(), "_Thing"),
        ({1, 2}, "set"),
        (b"bytes", "bytes"),
        (torch.zeros(2).numpy(), "ndarray"),
        (torch.zeros(2, requires_grad=True), "tensor"),
        (torch.zeros(2, dtype=torch.complex64), "tensor"),
    ],
)
def test_what_weights_only_cannot_load_is_refused(value, kind):
    with pytest.raises(TypeError, match=kind):
        torch_file_bytes({"ok": 1, "bad": [value]})


def test_past_the_zip32_limit_torch_save_writes_it(monkeypatch):
    monkeypatch.setattr(torch_file, "ZIP32_LIMIT", 1000)
    obj = _payload()
    data = torch_file_bytes(obj)
    assert "archive/.data/serialization_id" in zipfile.ZipFile(io.BytesIO(data)).namelist()
    assert _same(obj, torch.load(io.BytesIO(data), weights_only=True))
    small = {"a": 1}
    assert (
        "archive/.data/serialization_id"
        not in zipfile.ZipFile(io.BytesIO(torch_file_bytes(small))).namelist()
    )


def test_checkpoint_bytes_of_live_tensors_with_kept_views_are_those_of_copies():
    """`Checkpointer.save` hands `checkpoint_bytes` the loop's live tensors and a `ByteViews`
    kept from one checkpoint to the next: after the tensors change in place, are replaced, or
    change shape, and past the views' limit, each file is byte for byte the one made from
    copies with fresh views."""
    from hybridq.records.run_files import ByteViews, Packed, checkpoint_bytes

    g = torch.Generator().manual_seed(0)
    cell, heading = torch.arange(16), torch.zeros(16, 3, dtype=torch.int64)
    returns, table = torch.zeros(16), torch.zeros(50, 4)
    views = ByteViews()
    for k in range(ByteViews.LIMIT + 5):
        cell.add_(k)  # in place: the kept view sees it
        heading[k % 16] = k
        returns.uniform_(generator=g)
        table[k % 50, k % 4] = k + 0.5
        if k % 7 == 3:  # a new tensor object (a restore), sometimes of another shape
            heading = torch.full((16, 3 + k % 2), k, dtype=torch.int64)
        live = {
            "q_table": Packed(table),
            "config": '{"seed": 0}',
            "episodes_done": k,
            "world_state": {"cell": cell, "heading": heading},
            "world_rng": g.get_state(),
            "episode_return": returns,
            "big": torch.zeros(300_000),  # past the bundle's size: its own record
        }
        copies = {
            key: Packed(v.value.clone())
            if isinstance(v, Packed)
            else {s: t.clone() for s, t in v.items()}
            if isinstance(v, dict)
            else v.clone()
            if isinstance(v, torch.Tensor)
            else v
            for key, v in live.items()
        }
        assert checkpoint_bytes(live, views) == checkpoint_bytes(copies), k
