"""Dynamixel Protocol 2.0 packets, byte for byte: framing, byte stuffing and CRC-16 (poly 0x8005).

Packet: ``FF FF FD 00 | ID | LEN_L LEN_H | INST | PARAMS... | CRC_L CRC_H``. LEN counts INST, the
(stuffed) parameters and the two CRC bytes. Inside INST..PARAMS any ``FF FF FD`` is followed by an
extra ``FD`` (byte stuffing) so a header never appears inside a packet. A status packet has INST
0x55 and an error byte before its parameters. The CRC (non-reflected, initial value 0) runs over
the whole stuffed packet before the CRC field.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from functools import cache

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
MAX_ID = 0xFC


class Instruction(IntEnum):
    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    FACTORY_RESET = 0x06
    REBOOT = 0x08
    CLEAR = 0x10
    STATUS = 0x55
    SYNC_READ = 0x82
    SYNC_WRITE = 0x83
    FAST_SYNC_READ = 0x8A
    BULK_READ = 0x92
    BULK_WRITE = 0x93
    FAST_BULK_READ = 0x9A


class StatusError(IntEnum):
    """The low 7 bits of a status packet's error byte."""

    NONE = 0
    RESULT_FAIL = 1
    INSTRUCTION = 2
    CRC = 3
    DATA_RANGE = 4
    DATA_LENGTH = 5
    DATA_LIMIT = 6
    ACCESS = 7


ALERT = 0x80  # error-byte bit: the servo has a hardware error (see Hardware Error Status)


@cache
def _crc_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


def crc16(data: bytes | bytearray) -> int:
    table = _crc_table()
    crc = 0
    for b in data:
        crc = ((crc << 8) ^ table[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """Insert FD after every FF FF FD inside INST..PARAMS."""
    out = bytearray()
    for b in body:
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    out = bytearray()
    i = 0
    while i < len(body):
        out.append(body[i])
        if body[i] == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF:
            i += 1  # skip the stuffed FD
        i += 1
    return bytes(out)


def encode_packet(servo_id: int, instruction: int, params: bytes = b"") -> bytes:
    body = stuff(bytes([instruction]) + bytes(params))
    length = len(body) + 2
    head = HEADER + bytes([servo_id, length & 0xFF, length >> 8])
    crc = crc16(head + body)
    return head + body + bytes([crc & 0xFF, crc >> 8])


def encode_status(servo_id: int, error: int, params: bytes = b"", corrupt_crc: bool = False) -> bytes:
    packet = bytearray(encode_packet(servo_id, Instruction.STATUS, bytes([error]) + bytes(params)))
    if corrupt_crc:
        packet[-1] ^= 0x5A
    return bytes(packet)


@dataclass(frozen=True, slots=True)
class Packet:
    servo_id: int
    instruction: int
    params: bytes
    crc_ok: bool = True


class PacketParser:
    """Incremental parser: ``feed(bytes)`` returns the complete packets seen so far.

    Bytes before a header are skipped (line noise). A packet whose CRC does not match is returned
    with ``crc_ok=False`` so the receiver can answer with a CRC error, as a servo does.
    """

    MAX_LENGTH = 1024

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[Packet]:
        self._buf.extend(data)
        packets: list[Packet] = []
        while True:
            start = self._buf.find(HEADER[:3])
            if start < 0:
                del self._buf[: max(0, len(self._buf) - 2)]  # keep a possible partial header
                return packets
            del self._buf[:start]
            if len(self._buf) < 7:
                return packets
            if self._buf[3] != 0x00:  # FF FF FD FD is stuffing, not a header
                del self._buf[:1]
                continue
            length = self._buf[5] | (self._buf[6] << 8)
            if length < 3 or length > self.MAX_LENGTH:
                del self._buf[:1]
                continue
            total = 7 + length
            if len(self._buf) < total:
                return packets
            raw = bytes(self._buf[:total])
            del self._buf[:total]
            crc = raw[-2] | (raw[-1] << 8)
            body = unstuff(raw[7:-2])
            packets.append(Packet(raw[4], body[0], body[1:], crc16(raw[:-2]) == crc))
