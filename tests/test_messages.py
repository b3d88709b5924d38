"""Tests of swarmcal.deploy.messages: round trips (exact in F8, float32 in F4), sizes, every rejection and drop,
compression, fuzzing."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmcal.lie import SE2, SE3
from swarmcal.deploy.messages import (COMPRESSED, MAX_BODY_BYTES, RECORD_SIZE, TANGENT_DIM, EdgeRecords, Encoding,
                                      InvalidMessage, MessageKind, VarKind, cholesky, cholesky_solve, decode_batch,
                                      encode_batch)

POS = np.array([1.5, -2.0, 0.25])


def records(vk: VarKind, k: int, seed: int = 0, first_id: int = 0) -> EdgeRecords:
    """K random valid records: rigid points, PSD Lambda (the first one rank-deficient)."""
    rng = np.random.default_rng(seed)
    d = TANGENT_DIM[vk]
    point = {VarKind.SE3: lambda: SE3.random(rng, (k,)), VarKind.SE2: lambda: SE2.random(rng, (k,))}.get(
        vk, lambda: rng.normal(size=(k, d)))()
    a = rng.normal(size=(k, d, d))
    lam = a @ np.swapaxes(a, 1, 2)
    if k:
        lam[0] = 0.0  # zero information is legal
    ids = np.arange(first_id, first_id + k, dtype=np.uint64) * np.uint64(0x9E3779B97F4A7C15)
    return EdgeRecords(vk, ids, point, rng.normal(size=(k, d)), lam)


def encode(blocks, sender="robot_1", receiver="robot-2.b", iteration=7, kind=MessageKind.F2V,
           encoding=Encoding.F8, compressed=False) -> bytes:
    return encode_batch(kind, sender, receiver, iteration, POS, blocks, encoding, compressed)


def assert_same(a: EdgeRecords, b: EdgeRecords) -> None:
    assert a.var_kind == b.var_kind
    for name in ("edge_id", "point", "eta", "lam"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_round_trip_is_exact():
    se3, r3 = records(VarKind.SE3, 40, 1), records(VarKind.R3, 25, 2, first_id=100)
    data = encode([r3, se3], iteration=2**64 - 1, kind=MessageKind.V2F)
    batch = decode_batch(data, expected_receiver="robot-2.b", expected_sender="robot_1",
                         known_edges=set(se3.edge_id.tolist()) | set(r3.edge_id.tolist()))
    assert (batch.kind, batch.sender, batch.receiver, batch.iteration) == (
        MessageKind.V2F, "robot_1", "robot-2.b", 2**64 - 1)
    np.testing.assert_array_equal(batch.position, POS)
    assert_same(batch.records[VarKind.SE3], se3)
    assert_same(batch.records[VarKind.R3], r3)
    assert batch.dropped == 0 and len(batch) == 65


def test_planar_round_trip_is_exact():
    se2, r2 = records(VarKind.SE2, 7, 3), records(VarKind.R2, 5, 4, first_id=200)
    batch = decode_batch(encode([r2, se2]))
    assert_same(batch.records[VarKind.SE2], se2)
    assert_same(batch.records[VarKind.R2], r2)
    assert batch.dropped == 0 and len(batch) == 12
    bent = records(VarKind.SE2, 2, 5)
    bent.point[1, 0, 0] = 1.1   # not a rotation
    assert decode_batch(encode([bent])).drop_reasons == {"not a rigid transform": 1}


def test_pace_batches_round_trip_and_are_checked():
    from swarmcal.deploy.messages import PaceBatch, encode_pace

    raw = encode_pace("r001", "r000", 7, POS, 41)
    b = decode_batch(raw, expected_receiver="r000")
    assert isinstance(b, PaceBatch) and (b.sender, b.receiver, b.iteration, b.steps) == ("r001", "r000", 7, 41)
    assert b.kind == MessageKind.PACE and np.allclose(b.position, POS)
    for bad in (raw[:-1], raw + b"\x00"):
        with pytest.raises(InvalidMessage, match="pace body is 4 bytes"):
            decode_batch(bad)
    with pytest.raises(ValueError, match="uint32"):
        encode_pace("r001", "r000", 7, POS, -1)


def test_one_kind_and_empty_batches():
    r3 = records(VarKind.R3, 3)
    batch = decode_batch(encode([r3, EdgeRecords.empty(VarKind.SE3)]))
    assert len(batch.records[VarKind.SE3]) == 0 and batch.records[VarKind.SE3].point.shape == (0, 4, 4)
    assert_same(batch.records[VarKind.R3], r3)
    assert len(decode_batch(encode([]))) == 0
    empty = encode([])
    at = header_offsets(empty)["sections"]
    explicit = empty[:at] + b"\x02" + struct.pack("<BIBI", 1, 0, 2, 0)  # two sections with K = 0
    assert len(decode_batch(explicit)) == 0


def test_sizes():
    assert RECORD_SIZE[Encoding.F8] == {VarKind.SE3: 8 + 96 + 48 + 168, VarKind.R3: 8 + 24 + 24 + 48,
                                        VarKind.SE2: 8 + 48 + 24 + 48, VarKind.R2: 8 + 16 + 16 + 24,
                                        VarKind.R4: 8 + 32 + 32 + 80}
    assert RECORD_SIZE[Encoding.F4] == {VarKind.SE3: 8 + 48 + 24 + 84, VarKind.R3: 8 + 12 + 12 + 24,
                                        VarKind.SE2: 8 + 24 + 12 + 24, VarKind.R2: 8 + 8 + 8 + 12,
                                        VarKind.R4: 8 + 16 + 16 + 40}
    header = 30 + len("robot_1") + len("robot-2.b")
    assert len(encode([])) == header
    for enc in Encoding:
        data = encode([records(VarKind.SE3, 10), records(VarKind.R3, 4, first_id=50)], encoding=enc)
        assert len(data) == header + 2 * 5 + 10 * RECORD_SIZE[enc][VarKind.SE3] + 4 * RECORD_SIZE[enc][VarKind.R3]


@pytest.mark.parametrize("vk", list(VarKind))
def test_float32_round_trip_keeps_lambda_psd(vk):
    """F4 keeps ~7 digits of every number, and Lambda (sent as a Cholesky factor) PSD, singular ones too."""
    rec = records(vk, 30, 7)
    d = TANGENT_DIM[vk]
    lam = rec.lam.copy()
    lam[1] = np.outer(np.arange(1, d + 1), np.arange(1, d + 1)) * 1e6   # rank one, large
    lam[2] *= 1e-4                                                       # weak
    rec = EdgeRecords(vk, rec.edge_id, rec.point, rec.eta, lam)
    for compressed in (False, True):
        batch = decode_batch(encode([rec], encoding=Encoding.F4, compressed=compressed))
        assert batch.dropped == 0 and batch.encoding == Encoding.F4
        got = batch.records[vk]
        np.testing.assert_array_equal(got.edge_id, rec.edge_id)
        np.testing.assert_allclose(got.point, rec.point, rtol=0, atol=3e-7)
        np.testing.assert_allclose(got.eta, rec.eta, rtol=1e-7, atol=1e-12)
        scale = np.abs(lam).max(axis=(1, 2))[:, None, None]
        assert (np.abs(got.lam - lam) <= 5e-7 * scale).all()
        np.testing.assert_array_equal(got.lam, np.swapaxes(got.lam, 1, 2))
        assert (np.linalg.eigvalsh(got.lam)[:, 0] >= -1e-12 * scale[:, 0, 0]).all()
    np.testing.assert_array_equal(decode_batch(encode([rec], compressed=True)).records[vk].lam, lam)  # F8 + zlib


def test_cholesky_and_solve():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(20, 3, 3))
    lam = a @ np.swapaxes(a, 1, 2)
    lam[0] = 0.0
    lam[1] = np.outer([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])
    lam[2] = np.diag([1.0, 1.0, -1e-12])   # indefinite by round-off
    c = cholesky(lam)
    np.testing.assert_array_equal(np.triu(c, 1), 0.0)
    np.testing.assert_allclose(c @ np.swapaxes(c, 1, 2), lam, atol=1e-8)
    b = rng.normal(size=(20, 3))
    x = cholesky_solve(c[3:], b[3:])
    np.testing.assert_allclose(np.einsum("kij,kj->ki", lam[3:], x), b[3:], rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(cholesky_solve(c[:1], b[:1]), 0.0)   # no information: no step


def test_compressed_bodies_are_bounded_and_whole():
    good = encode([records(VarKind.R3, 5)], compressed=True)
    at = header_offsets(good)["encoding"] + 1
    assert decode_batch(good).records[VarKind.R3].edge_id.size == 5
    for bad, reason in [(good[:-3], "inflate|whole"), (good + b"\x00", "whole"), (good[:at] + b"junk", "inflate"),
                        (good[:at] + zlib.compress(b"\x00" * (MAX_BODY_BYTES + 1)), "beyond")]:
        with pytest.raises(InvalidMessage, match=reason):
            decode_batch(bad)


def test_encode_rejects_bad_arguments():
    r3 = records(VarKind.R3, 2)
    with pytest.raises(ValueError, match="robot id"):
        encode([r3], sender="bad/id")
    with pytest.raises(ValueError, match="robot id"):
        encode([r3], receiver="x" * 65)
    with pytest.raises(ValueError, match="uint64"):
        encode([r3], iteration=-1)
    with pytest.raises(ValueError, match="one EdgeRecords block"):
        encode([r3, records(VarKind.R3, 2, first_id=9)])
    with pytest.raises(ValueError, match="shape"):
        EdgeRecords(VarKind.SE3, [1], np.eye(4)[None], np.zeros((1, 3)), np.zeros((1, 6, 6)))


def header_offsets(data: bytes) -> dict[str, int]:
    """Byte offsets of the header fields of ``data``."""
    n = data[6]
    m = data[7 + n]
    stamp = 8 + n + m
    return {"version": 4, "kind": 5, "stamp": stamp, "encoding": stamp + 20, "sections": stamp + 21,
            "first": stamp + 22}


def patched(data: bytes, offset: int, raw: bytes) -> bytes:
    return data[:offset] + raw + data[offset + len(raw):]


@pytest.fixture
def good() -> bytes:
    return encode([records(VarKind.SE3, 5), records(VarKind.R3, 5, first_id=10)])


@pytest.mark.parametrize("mutate, reason", [
    (lambda d: b"XXXX" + d[4:], "bad magic"),
    (lambda d: patched(d, 4, b"\x01"), "unsupported schema version 1"),   # the schema before SE(2)
    (lambda d: patched(d, 4, b"\x02"), "unsupported schema version 2"),   # float64 only, f8 position
    (lambda d: patched(d, 4, b"\x03"), "unsupported schema version 3"),   # no R^4, range-bearing's edge ids only
    (lambda d: patched(d, 5, b"\x04"), "unknown batch kind 4"),
    (lambda d: patched(d, 5, b"\x03"), "pace body is 4 bytes"),   # a data batch's body under the pace kind
    (lambda d: patched(d, 8, b"/"), "bad sender id"),
    (lambda d: patched(d, 6, b"\x00"), "bad sender id"),
    (lambda d: d[:-1], "truncated"),
    (lambda d: d[:20], "truncated"),
    (lambda d: b"", "truncated"),
    (lambda d: d + b"\x00", "trailing bytes"),
    (lambda d: patched(d, header_offsets(d)["stamp"] + 8, struct.pack("<f", np.nan)), "position"),
    (lambda d: patched(d, header_offsets(d)["encoding"], b"\x02"), "unknown encoding"),
    (lambda d: patched(d, header_offsets(d)["encoding"], bytes([COMPRESSED])), "inflate"),
    (lambda d: patched(d, header_offsets(d)["first"], b"\x07"), "unknown variable kind"),
    (lambda d: patched(d, header_offsets(d)["first"] + 1, struct.pack("<I", 2**32 - 1)), "truncated"),
    (lambda d: patched(d, header_offsets(d)["sections"], b"\x03"), "truncated"),
], ids=["magic", "version", "version-2", "version-3", "kind", "kind-pace", "sender-char", "sender-empty", "truncated-1", "truncated-header",
        "empty", "trailing", "nan-position", "encoding", "not-compressed", "var-kind", "huge-K", "extra-section"])
def test_header_errors_reject_the_batch(good, mutate, reason):
    with pytest.raises(InvalidMessage, match=reason):
        decode_batch(mutate(good))


def test_receiver_and_sender_mismatch(good):
    with pytest.raises(InvalidMessage, match="receiver mismatch"):
        decode_batch(good, expected_receiver="robot_3")
    with pytest.raises(InvalidMessage, match="sender mismatch"):
        decode_batch(good, expected_sender="robot_3")


def test_sections_out_of_order_and_duplicate_edges():
    se3, r3 = encode([records(VarKind.SE3, 1)]), encode([records(VarKind.R3, 1, first_id=4)])
    first = header_offsets(se3)["first"]
    swapped = patched(r3[:first], first - 1, b"\x02") + r3[first:] + se3[first:]
    with pytest.raises(InvalidMessage, match="out of order"):
        decode_batch(swapped)
    with pytest.raises(InvalidMessage, match="duplicate edge"):
        decode_batch(encode([records(VarKind.SE3, 2), records(VarKind.R3, 2)]))


def test_random_bytes_are_rejected():
    rng = np.random.default_rng(0)
    for n in (0, 3, 50, 1000):
        with pytest.raises(InvalidMessage):
            decode_batch(rng.bytes(n))


def test_invalid_records_are_dropped_and_counted():
    se3, r3 = records(VarKind.SE3, 6, 3), records(VarKind.R3, 6, 4, first_id=10)
    point, eta, lam = se3.point.copy(), se3.eta.copy(), se3.lam.copy()
    eta[1, 2] = np.nan
    lam[2, 0, 5] = lam[2, 5, 0] = np.inf
    point[3, :3, :3] *= 1.001  # not orthonormal
    point[4, :3, :3] = -point[4, :3, :3]  # orthonormal, det -1
    lam[5] = -np.eye(6)  # negative definite
    bad_se3 = EdgeRecords(VarKind.SE3, se3.edge_id, point, eta, lam)
    r3_lam = r3.lam.copy()
    r3_lam[1] = np.diag([1.0, 1.0, -1e-3])  # indefinite
    r3_lam[2] = np.diag([1e6, 1.0, -1e-4])  # -1e-10 relative to the largest eigenvalue: kept
    r3_point = r3.point.copy()
    r3_point[3, 0] = np.inf
    bad_r3 = EdgeRecords(VarKind.R3, r3.edge_id, r3_point, r3.eta, r3_lam)
    batch = decode_batch(encode([bad_se3, bad_r3]))
    assert batch.dropped == 5 + 2
    assert batch.drop_reasons == {"non-finite": 3, "not a rigid transform": 2,
                                  "Lambda not positive semi-definite": 2}
    assert_same(batch.records[VarKind.SE3], EdgeRecords(
        VarKind.SE3, se3.edge_id[:1], se3.point[:1], se3.eta[:1], se3.lam[:1]))
    keep = [0, 2, 4, 5]
    assert_same(batch.records[VarKind.R3], EdgeRecords(
        VarKind.R3, r3.edge_id[keep], r3.point[keep], r3.eta[keep], r3_lam[keep]))


def test_psd_tolerance_is_relative():
    lam = np.zeros((3, 3, 3))
    lam[0] = np.diag([1e8, 1.0, -1e-3])  # -1e-11 relative: round-off, kept
    lam[1] = np.diag([1e-8, 1e-8, -1e-15])  # tiny information, -1e-7 relative: dropped
    lam[2] = np.diag([1e300, 1e300, 1e300])  # huge but finite: no overflow, kept
    rec = EdgeRecords(VarKind.R3, [1, 2, 3], np.zeros((3, 3)), np.zeros((3, 3)), lam)
    batch = decode_batch(encode([rec]))
    np.testing.assert_array_equal(batch.records[VarKind.R3].edge_id, [1, 3])


def test_unknown_edges_are_dropped():
    se3 = records(VarKind.SE3, 4)
    data = encode([se3])
    known = se3.edge_id[[0, 2]]
    for k in (known, set(known.tolist()), known.tolist()):
        batch = decode_batch(data, known_edges=k)
        np.testing.assert_array_equal(batch.records[VarKind.SE3].edge_id, known)
        assert batch.drop_reasons == {"unknown edge": 2}


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=600))
def test_fuzz_random_bytes(data):
    try:
        decode_batch(data)
    except InvalidMessage:
        pass


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_fuzz_corrupted_valid_batches(data):
    good = encode([records(VarKind.SE3, 2), records(VarKind.R3, 2, first_id=5)],
                  encoding=data.draw(st.sampled_from(list(Encoding))), compressed=data.draw(st.booleans()))
    flips = data.draw(st.lists(st.tuples(st.integers(0, len(good) - 1), st.integers(0, 255)), max_size=8))
    raw = bytearray(good)
    for i, v in flips:
        raw[i] = v
    cut = data.draw(st.integers(0, len(raw)))
    try:
        batch = decode_batch(bytes(raw[:cut]), known_edges=np.arange(10, dtype=np.uint64))
    except InvalidMessage:
        return
    for rec in batch.records.values():
        assert np.isfinite(rec.lam).all() and np.isfinite(rec.point).all() and np.isfinite(rec.eta).all()
