"""Tests for hybridq.learning.encoding: mixed-radix state encoding (SPEC 5)."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from hybridq.learning.encoding import (
    FEATURES,
    StateEncoder,
    feature_radices,
    pack_sensors,
    unpack_sensors,
)


def test_feature_radices_values():
    assert feature_radices(35, 35, 4) == {
        "position": 1225,
        "heading": 4,
        "sensors": 64,
        "prev_sensors": 64,
        "goal_direction": 8,
        "progress": 4,
        "path_heading": 4,
        "lane_ahead": 3,
        "lane_here": 3,
        "mover_ahead": 3,
        "guide_move": 4,
    }
    assert tuple(feature_radices(5, 16, 3)) == FEATURES
    with pytest.raises(ValueError, match="progress_bins"):
        feature_radices(5, 5, 0)


def test_pack_unpack_sensors():
    readings = torch.tensor([[0, 0, 0], [3, 1, 2], [3, 3, 3], [0, 0, 1], [1, 0, 0]])
    codes = pack_sensors(readings)
    assert codes.tolist() == [0, 54, 63, 1, 16]  # forward*16 + left*4 + right
    assert codes.dtype == torch.int64
    assert torch.equal(unpack_sensors(codes), readings)
    assert unpack_sensors(54) == (3, 1, 2)
    with pytest.raises(ValueError):
        unpack_sensors(64)
    with pytest.raises(ValueError):
        pack_sensors(torch.zeros(4, 2, dtype=torch.long))


def test_exact_hand_computed_example():
    # 5x5 map, features (position, heading, sensors): first feature most significant.
    enc = StateEncoder(["position", "heading", "sensors"], feature_radices(5, 5))
    assert enc.radices == (25, 4, 64)
    assert enc.multipliers == (256, 64, 1)
    assert enc.num_states == 6400
    values = {
        "position": torch.tensor([7, 0, 24]),
        "heading": torch.tensor([2, 0, 3]),
        "sensors": pack_sensors(torch.tensor([[3, 1, 2], [0, 0, 0], [3, 3, 3]])),
        "goal_direction": torch.tensor([5, 5, 5]),  # not a feature of this encoder: ignored
    }
    idx = enc.encode(values)
    # 7*256 + 2*64 + 54 = 1974; 0; 24*256 + 3*64 + 63 = 6399
    assert idx.tolist() == [1974, 0, 6399]
    assert idx.dtype == torch.int64
    assert enc.decode(1974) == {"position": 7, "heading": 2, "sensors": (3, 1, 2)}
    assert enc.decode(1974, readings=False) == {"position": 7, "heading": 2, "sensors": 54}
    dec = enc.decode(idx)
    assert dec["position"].tolist() == [7, 0, 24]
    assert dec["sensors"].tolist() == [[3, 1, 2], [0, 0, 0], [3, 3, 3]]


def test_encoding_is_a_bijection_on_a_small_encoder():
    radices = {"heading": 4, "progress": 3, "goal_direction": 8}
    enc = StateEncoder(["progress", "heading", "goal_direction"], radices)
    combos = torch.tensor(list(itertools.product(range(3), range(4), range(8))))
    idx = enc.encode(
        {"progress": combos[:, 0], "heading": combos[:, 1], "goal_direction": combos[:, 2]}
    )
    assert sorted(idx.tolist()) == list(range(enc.num_states))
    assert idx.tolist() == list(range(enc.num_states))  # row-major, first feature most significant


feature_lists = st.lists(st.sampled_from(FEATURES), min_size=1, max_size=7, unique=True)


@settings(max_examples=200, deadline=None)
@given(
    feats=feature_lists,
    h=st.integers(1, 60),
    w=st.integers(1, 60),
    bins=st.integers(1, 10),
    batch=st.integers(1, 16),
    seed=st.integers(0, 2**31 - 1),
)
def test_encode_decode_round_trip(feats, h, w, bins, batch, seed):
    enc = StateEncoder(feats, feature_radices(h, w, bins))
    assert enc.num_states == math.prod(enc.radices)
    g = torch.Generator().manual_seed(seed)
    values = {
        f: torch.randint(0, r, (batch,), generator=g)
        for f, r in zip(feats, enc.radices, strict=True)
    }
    idx = enc.encode(values)
    assert idx.shape == (batch,)
    assert int(idx.min()) >= 0 and int(idx.max()) < enc.num_states
    # Same convention as numpy's row-major ravel.
    expected = np.ravel_multi_index([values[f].numpy() for f in feats], enc.radices)
    assert idx.tolist() == expected.tolist()
    dec = enc.decode(idx, readings=False)
    for f in feats:
        assert torch.equal(dec[f], values[f])
    assert torch.equal(enc.encode(dec), idx)
    for b in range(batch):
        one = enc.decode(int(idx[b]))
        for f in feats:
            v = int(values[f][b])
            assert one[f] == (unpack_sensors(v) if f in ("sensors", "prev_sensors") else v)


def test_encode_accepts_narrow_ints_and_does_not_mutate_inputs():
    enc = StateEncoder(["heading"], feature_radices(3, 3))
    h = torch.tensor([1, 2, 3], dtype=torch.int32)
    out = enc.encode({"heading": h})
    assert out.dtype == torch.int64 and out.tolist() == [1, 2, 3]
    h64 = torch.tensor([1, 2, 3])
    out64 = enc.encode({"heading": h64})
    out64 += 100
    assert h64.tolist() == [1, 2, 3]  # the output never aliases an input


def test_encode_validation_and_missing_feature():
    enc = StateEncoder(["heading", "progress"], feature_radices(3, 3, 4))
    with pytest.raises(ValueError, match="progress"):
        enc.encode({"heading": torch.tensor([0]), "progress": torch.tensor([4])}, validate=True)
    with pytest.raises(KeyError, match="progress"):
        enc.encode({"heading": torch.tensor([0])})
    with pytest.raises(ValueError):
        enc.decode(enc.num_states)


def test_large_feature_lists_give_exact_python_ints():
    first8 = FEATURES[:8]  # position ... lane_ahead: the product still fits int64
    enc = StateEncoder(first8, feature_radices(2048, 2048, 1000))
    expected = 2048 * 2048 * 4 * 64 * 64 * 8 * 1000 * 4 * 3
    assert enc.num_states == expected and type(enc.num_states) is int
    top = {f: torch.tensor([r - 1]) for f, r in zip(enc.features, enc.radices, strict=True)}
    assert enc.encode(top).item() == expected - 1  # still fits int64

    huge = StateEncoder(first8, {f: 10**6 for f in first8})
    assert huge.num_states == 10**48 and type(huge.num_states) is int
    assert huge.multipliers[0] == 10**42
    i = 123456 * 10**42 + 42 * 10**6 + 7
    d = huge.decode(i, readings=False)
    assert d["position"] == 123456 and d["path_heading"] == 42 and d["lane_ahead"] == 7
    with pytest.raises(OverflowError):
        huge.encode({f: torch.tensor([0]) for f in first8})


def test_unknown_and_duplicate_features_are_rejected():
    r = feature_radices(4, 4)
    with pytest.raises(ValueError, match=r"'speed'.*position.*path_heading"):
        StateEncoder(["heading", "speed"], r)
    with pytest.raises(ValueError, match=r"duplicate.*'heading'.*allowed"):
        StateEncoder(["heading", "sensors", "heading"], r)
    with pytest.raises(ValueError, match="radix"):
        StateEncoder(["heading"], {"heading": 0})
    with pytest.raises(ValueError, match="no radix"):
        StateEncoder(["heading"], {})
    with pytest.raises(ValueError):
        StateEncoder([], r)
    with pytest.raises(TypeError):
        StateEncoder("heading", r)


def test_describe_round_trip_and_equality():
    enc = StateEncoder(
        ["heading", "sensors", "prev_sensors", "goal_direction", "progress"],
        feature_radices(35, 35, 4),
    )
    d = enc.describe()
    assert d == {
        "features": ["heading", "sensors", "prev_sensors", "goal_direction", "progress"],
        "radices": [4, 64, 64, 8, 4],
        "num_states": 4 * 64 * 64 * 8 * 4,
    }
    assert json.loads(json.dumps(d)) == d  # plain types: it goes into checkpoints
    again = StateEncoder(d["features"], dict(zip(d["features"], d["radices"], strict=True)))
    assert again == enc and hash(again) == hash(enc)
    swapped = StateEncoder(["sensors", "heading"], feature_radices(35, 35))
    assert swapped != StateEncoder(["heading", "sensors"], feature_radices(35, 35))
    assert StateEncoder(["position"], feature_radices(5, 5)) != StateEncoder(
        ["position"], feature_radices(5, 6)
    )
