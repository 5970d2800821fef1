from __future__ import annotations

import msgpack
import numpy as np
import pytest
from covgs_shared import messages as m
from covgs_shared.wire import WireError, array_from_wire, array_to_wire, decode, decode_as, encode

from .samples import assert_same, samples


@pytest.mark.parametrize("msg", samples(), ids=lambda x: type(x).SCHEMA)
def test_every_message_round_trips_in_process(msg):
    assert_same(decode(encode(msg)), msg)


def test_schema_tag_and_header_on_the_wire():
    raw = msgpack.unpackb(encode(m.EmergencyStop(engaged=False, stamp=1.5, seq=9)))
    assert raw["schema"] == "covgs.EmergencyStop/1"
    assert raw["stamp"] == 1.5 and raw["seq"] == 9


def test_array_layout_and_zero_copy():
    a = np.arange(24, dtype="<f4").reshape(2, 3, 4)
    w = array_to_wire(a)
    assert w["dtype"] == "<f4" and w["shape"] == [2, 3, 4] and len(w["data"]) == 96
    buf = msgpack.packb(w)
    back = array_from_wire(msgpack.unpackb(buf))
    np.testing.assert_array_equal(back, a)
    # decoded arrays view the received buffer instead of copying it
    assert not back.flags.owndata and not back.flags.writeable


def test_non_contiguous_arrays_are_sent_in_c_order():
    a = np.arange(12, dtype=np.int32).reshape(3, 4).T
    np.testing.assert_array_equal(array_from_wire(msgpack.unpackb(msgpack.packb(array_to_wire(a)))), a)


def _tamper(msg, **changes):
    raw = msgpack.unpackb(encode(msg))
    for k, v in changes.items():
        if v is None:
            del raw[k]
        else:
            raw[k] = v
    return msgpack.packb(raw)


def js():
    return m.JointState(names=["a", "b"], positions=np.zeros(2), velocities=np.zeros(2))


@pytest.mark.parametrize(
    "payload, reason, field",
    [
        (b"\xc1\xff\x00garbage", "not_msgpack", None),
        (msgpack.packb([1, 2, 3]), "not_a_map", None),
        (_tamper(js(), schema="covgs.JointState/99"), "unknown_schema", None),
        (_tamper(js(), schema=None), "missing_field", "schema"),
        (_tamper(js(), names=None), "missing_field", "names"),
        (_tamper(js(), positions={"dtype": "<f8", "shape": [2], "data": b"\0" * 9}), "bad_array", "positions"),
        (_tamper(js(), positions={"dtype": "|O", "shape": [2], "data": b"\0" * 16}), "bad_array", "positions"),
        (_tamper(js(), positions={"dtype": "<f8", "shape": [3], "data": b"\0" * 24}), "bad_field", None),
        (_tamper(js(), seq="seven"), "bad_field", "seq"),
        (encode(js())[:-5], "not_msgpack", None),
    ],
    ids=["random", "list", "version", "no-schema", "no-field", "truncated-array", "object-dtype",
         "shape-mismatch", "wrong-type", "truncated-payload"],
)
def test_malformed_payloads_raise_one_typed_error(payload, reason, field):
    with pytest.raises(WireError) as e:
        decode(payload)
    assert e.value.reason == reason
    if field:
        assert e.value.field == field and field in str(e.value)


def test_nested_missing_field_is_named_with_its_path():
    g = samples()[4]
    raw = msgpack.unpackb(encode(g))
    del raw["blocks"][1]["pixels"]
    with pytest.raises(WireError) as e:
        decode(msgpack.packb(raw))
    assert e.value.field == "blocks[1].pixels"


def test_decode_as_checks_the_type():
    with pytest.raises(WireError, match="expected covgs.Image/1"):
        decode_as(m.Image, encode(js()))


def test_construction_validates_fields():
    with pytest.raises(ValueError, match="encoding"):
        m.Image(camera="c", width=2, height=2, encoding="rgba", data=np.zeros((2, 2, 3), np.uint8), K=np.eye(3))
    with pytest.raises(ValueError, match="ttl"):
        m.JointCommand(velocities=np.zeros(3), ttl=0)
    with pytest.raises(ValueError, match="phase"):
        m.ControllerState(phase="RUNNING")


def test_an_image_carries_the_robots_self_mask_as_packed_bits():
    mask = np.zeros((5, 7), bool)
    mask[1:3, 2:6] = True
    img = m.Image(camera="c", width=7, height=5, encoding="mono8", data=np.zeros((5, 7), np.uint8),
                  K=np.eye(3), self_mask=m.Image.pack_mask(mask))
    back = decode_as(m.Image, encode(img))
    assert back.self_mask is not None and back.self_mask.nbytes == 5  # 35 bits
    np.testing.assert_array_equal(back.self_mask_array(), mask)
    plain = decode_as(m.Image, encode(m.Image(camera="c", width=7, height=5, encoding="mono8",
                                              data=np.zeros((5, 7), np.uint8), K=np.eye(3))))
    assert plain.self_mask is None and plain.self_mask_array() is None
    with pytest.raises(ValueError, match="self_mask"):
        m.Image(camera="c", width=7, height=5, encoding="mono8", data=np.zeros((5, 7), np.uint8),
                K=np.eye(3), self_mask=np.zeros(3, np.uint8))
