"""Framing against the Modbus specification: CRC check values and the spec's example PDUs."""

from __future__ import annotations

import numpy as np
import pytest
from pymodbus.framer import FramerRTU
from pymodbus.pdu import DecodePDU
from pymodbus.pdu.bit_message import ReadCoilsRequest, WriteSingleCoilRequest
from pymodbus.pdu.register_message import (
    ReadHoldingRegistersRequest,
    ReadHoldingRegistersResponse,
    WriteMultipleRegistersRequest,
)

from devices.config import BusParams
from devices.errors import DeviceTimeoutError
from devices.modbus import DeviceLog, RtuClient
from devices.sim.rtu_server import split_frame


def crc16_reference(data: bytes) -> bytes:
    """CRC as specified in 'MODBUS over Serial Line' v1.02 §6.2.2, bit by bit, low byte first."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return bytes([crc & 0xFF, crc >> 8])


def wire_crc(data: bytes) -> bytes:
    return FramerRTU.compute_CRC(data).to_bytes(2, "big")


@pytest.mark.parametrize(
    ("data", "crc"),
    [
        ("01 03 00 00 00 0A", "C5 CD"),  # the check value quoted in issue 4
        ("02 07", "41 12"),  # MODBUS over Serial Line v1.02, appendix B example (CRC 0x1241)
        ("31 32 33 34 35 36 37 38 39", "37 4B"),  # CRC-16/MODBUS catalogue check value 0x4B37
    ],
)
def test_crc_check_values(data: str, crc: str) -> None:
    raw = bytes.fromhex(data)
    assert wire_crc(raw) == bytes.fromhex(crc)
    assert crc16_reference(raw) == bytes.fromhex(crc)


def test_crc_matches_reference_on_random_frames() -> None:
    rng = np.random.default_rng(4)
    for n in rng.integers(1, 256, size=200):
        data = rng.integers(0, 256, size=int(n), dtype=np.uint8).tobytes()
        assert wire_crc(data) == crc16_reference(data)


FRAMER = FramerRTU(DecodePDU(is_server=False))


@pytest.mark.parametrize(
    ("request_pdu", "pdu_hex"),
    [
        # MODBUS Application Protocol v1.1b3 examples (§6.3, §6.5, §6.12, §6.1)
        (ReadHoldingRegistersRequest(address=0x006B, count=3, dev_id=0x11), "03 00 6B 00 03"),
        (WriteSingleCoilRequest(address=0x00AC, bits=[True], dev_id=0x11), "05 00 AC FF 00"),
        (
            WriteMultipleRegistersRequest(address=0x0001, registers=[0x000A, 0x0102], dev_id=0x11),
            "10 00 01 00 02 04 00 0A 01 02",
        ),
        (ReadCoilsRequest(address=0x0013, count=19, dev_id=0x11), "01 00 13 00 13"),
    ],
)
def test_request_frames_follow_the_spec(request_pdu: object, pdu_hex: str) -> None:
    frame = FRAMER.buildFrame(request_pdu)  # type: ignore[arg-type]
    body = bytes([0x11]) + bytes.fromhex(pdu_hex)
    assert frame == body + crc16_reference(body)


def test_response_decoding_and_frame_split() -> None:
    # §6.3 example response: registers 108..110 hold 0x022B, 0x0000, 0x0064.
    body = bytes.fromhex("11 03 06 02 2B 00 00 00 64")
    frame = body + crc16_reference(body)
    used, unit, pdu = FRAMER.decode(frame)[0], FRAMER.decode(frame)[1], FRAMER.decode(frame)[3]
    assert (used, unit) == (len(frame), 0x11)
    response = FRAMER.decoder.decode(pdu)
    assert isinstance(response, ReadHoldingRegistersResponse)
    assert list(response.registers) == [0x022B, 0x0000, 0x0064]
    # Two frames back to back: the split keeps the second one.
    consumed, unit, _ = split_frame(FRAMER, frame + frame)
    assert consumed == len(frame) and unit == 0x11


def test_bad_crc_is_garbage() -> None:
    body = bytes.fromhex("11 03 06 02 2B 00 00 00 64")
    frame = bytearray(body + crc16_reference(body))
    frame[4] ^= 0x10
    used, _, _, pdu = FRAMER.decode(bytes(frame))
    assert used and not pdu


def test_loop_url_gives_a_clean_timeout() -> None:
    # loop:// echoes the request; a master must not mistake its own request for an answer.
    log = DeviceLog()
    client = RtuClient("loop", BusParams(port="loop://", timeout_s=0.02, retries=1), log)
    with pytest.raises(DeviceTimeoutError, match=r"dev \(unit 5\) register 0x0010: no response"):
        client.read_registers("dev", 5, 0x10, 2)
    client.close()
    outcomes = [r.outcome for r in log.records()]
    assert len(outcomes) == 2 and all(o in ("timeout", "crc_error", "mismatch") for o in outcomes)
