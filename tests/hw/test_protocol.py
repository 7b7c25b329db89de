"""Protocol 2.0 framing, byte stuffing and CRC, checked against dynamixel-sdk's own implementation."""

from __future__ import annotations

import random

import pytest

from panoptes_hw.emulator.protocol import (
    HEADER,
    Instruction,
    PacketParser,
    crc16,
    encode_packet,
    encode_status,
    stuff,
    unstuff,
)

sdk = pytest.importorskip("dynamixel_sdk")


def test_crc_matches_the_sdk():
    ph = sdk.PacketHandler(2.0)
    rng = random.Random(0)
    for n in (1, 7, 64, 300):
        data = bytes(rng.randrange(256) for _ in range(n))
        assert crc16(data) == ph.updateCRC(0, list(data), len(data))


def test_ping_packet_is_the_documented_bytes():
    # e-Manual example: ping to ID 1 is FF FF FD 00 01 03 00 01 19 4E
    assert encode_packet(1, Instruction.PING) == bytes.fromhex("fffffd0001030001194e")


def test_byte_stuffing_round_trip_and_parse():
    params = bytes([0xFF, 0xFF, 0xFD, 0x01, 0xFF, 0xFF, 0xFD])
    assert stuff(params) == bytes([0xFF, 0xFF, 0xFD, 0xFD, 0x01, 0xFF, 0xFF, 0xFD, 0xFD])
    assert unstuff(stuff(params)) == params
    pkt = encode_packet(3, Instruction.WRITE, params)
    (parsed,) = PacketParser().feed(pkt)
    assert parsed.crc_ok and parsed.servo_id == 3 and parsed.params == params


def test_parser_skips_noise_reassembles_splits_and_flags_bad_crc():
    good = encode_status(5, 0, b"\x01\x02")
    bad = bytearray(encode_status(6, 0, b"\x03"))
    bad[-1] ^= 0xFF
    stream = b"\x00\x13\xff" + good + bytes(bad)
    parser = PacketParser()
    out = []
    for i in range(0, len(stream), 3):  # arrives in fragments
        out += parser.feed(stream[i : i + 3])
    assert [(p.servo_id, p.crc_ok) for p in out] == [(5, True), (6, False)]
    assert out[0].params == b"\x00\x01\x02"  # error byte, then data


def test_status_packet_header():
    assert encode_status(1, 0).startswith(HEADER)
