"""Packet framing and checksum against the worked examples of aria-protocol.md §1."""

from __future__ import annotations

import pytest
from fleetctl_adapters.aria import (
    Command,
    checksum,
    command,
    decode_command,
    decode_vel2,
    frame,
    vel2,
    vel2_word,
    verify,
)

from tools.amigobot_emulator import decode_argument, wire_checksum, wire_frame

H = bytes.fromhex

# (what, frame the document gives)
DOC_FRAMES = [
    ("SYNC0", command(Command.SYNC0), H("FA FB 03 00 00 00")),
    ("SYNC1", command(Command.SYNC1), H("FA FB 03 01 00 01")),
    ("SYNC2", command(Command.SYNC2), H("FA FB 03 02 00 02")),
    ("E_STOP", command(Command.E_STOP), H("FA FB 03 37 00 37")),
    ("VEL 200", command(Command.VEL, 200), H("FA FB 06 0B 3B C8 00 D3 3B")),
    ("VEL -200", command(Command.VEL, -200), H("FA FB 06 0B 1B C8 00 D3 1B")),
    ("OPEN 1", command(Command.OPEN, 1), H("FA FB 06 01 3B 01 00 02 3B")),
    ("VEL2 -5/+10", command(Command.VEL2, vel2_word(-5, 10)), H("FA FB 06 20 1B F6 04 16 1F")),
    ("CLOSE 1", command(Command.CLOSE, 1), H("FA FB 06 02 3B 01 00 03 3B")),
    ("ENABLE 1", command(Command.ENABLE, 1), H("FA FB 06 04 3B 01 00 05 3B")),
    ("ENABLE 0", command(Command.ENABLE, 0), H("FA FB 06 04 3B 00 00 04 3B")),
    ("RVEL -10", command(Command.RVEL, -10), H("FA FB 06 15 1B 0A 00 1F 1B")),
    ("SETV 1000", command(Command.SETV, 1000), H("FA FB 06 06 3B E8 03 EE 3E")),
    ("SETRV 300", command(Command.SETRV, 300), H("FA FB 06 0A 3B 2C 01 36 3C")),
    ("SONAR 0", command(Command.SONAR, 0), H("FA FB 06 1C 3B 00 00 1C 3B")),
    ("CONFIG 1", command(Command.CONFIG, 1), H("FA FB 06 12 3B 01 00 13 3B")),
    ("SETO", command(Command.SETO), H("FA FB 03 07 00 07")),
    ("STOP", command(Command.STOP), H("FA FB 03 1D 00 1D")),
    ("string hi", command(0xEE, "hi"), H("FA FB 07 EE 2B 02 68 69 F0 FA")),
]
SYNC2_REPLY = H("FA FB 19 02 4D 69 6E 69 45 6D 75 00 50 69 6F 6E 65 65 72 00 61 6D 69 67 6F 00 55 44")
DOC_SIP = H(
    "FA FB 21 33 AF 07 00 00 00 04 45 01 45 01 79 00 00 00 04 03 00 00 01 03 DC 05 00 00 00 00 00 79 00 00 C6 93"
)


@pytest.mark.parametrize(("name", "built", "expected"), DOC_FRAMES, ids=[f[0] for f in DOC_FRAMES])
def test_worked_examples_byte_for_byte(name, built, expected):
    assert built == expected
    assert verify(expected)


def test_checksum_values_of_the_document():
    assert checksum(H("0B 3B C8 00")) == 0xD33B  # pairs summed
    assert checksum(H("20 1B F6 04")) == 0x161F  # overflow discarded, no end-around carry
    assert checksum(H("EE 2B 02 68 69")) == 0xF0FA  # odd tail XORed into the low byte
    assert checksum(SYNC2_REPLY[3:-2]) == 0x5544


def test_odd_length_sync2_reply_frames_as_documented():
    assert frame(b"\x02MiniEmu\x00Pioneer\x00amigo\x00") == SYNC2_REPLY
    assert verify(SYNC2_REPLY) and verify(DOC_SIP)


@pytest.mark.parametrize("good", [f[2] for f in DOC_FRAMES] + [SYNC2_REPLY, DOC_SIP])
def test_any_single_bit_flip_fails_verification(good):
    for i in range(3, len(good)):
        for bit in range(8):
            bad = bytearray(good)
            bad[i] ^= 1 << bit
            assert not verify(bytes(bad)), (i, bit)


def test_vel2_from_wheel_speeds_and_its_clamp():
    assert vel2(-100.0, 200.0) == H("FA FB 06 20 1B F6 04 16 1F")  # -5 and +10 counts of 20 mm/s
    # ARIA sends +128 counts as -128; ours stops at +127 (0x7F).
    assert vel2_word(128, 128) == (127 << 8) + 127
    assert vel2_word(-200, 0) == -127 * 256
    assert decode_vel2(decode_command(H("20 1B F6 04"))[1]) == (-5, 10)


def test_integer_arguments_clamp_to_the_16_bit_magnitude():
    assert command(Command.VEL, 40000) == command(Command.VEL, 32767)
    assert command(Command.VEL, -40000)[3:7] == H("0B 1B FF 7F")  # never -32768 (not negatable)
    assert command(Command.VEL, 199.6) == command(Command.VEL, 200)


def test_string_arguments_must_fit_a_200_byte_frame():
    assert len(command(Command.SAY, "x" * 195)) == 3 + 200  # count byte 200: the cap
    with pytest.raises(ValueError):
        command(Command.SAY, "x" * 196)


def test_decode_reads_the_document_frames():
    assert decode_command(H("0B 1B C8 00")) == (11, -200)
    assert decode_command(H("01 3B 01 00")) == (1, 1)
    assert decode_command(H("00")) == (0, None)
    assert decode_command(H("EE 2B 02 68 69 00")) == (0xEE, "hi")  # ARIA's extra NUL tolerated


@pytest.mark.parametrize(("name", "built", "expected"), DOC_FRAMES, ids=[f[0] for f in DOC_FRAMES])
def test_emulator_codec_agrees_with_the_document(name, built, expected):
    # The emulator has its own codec; both must meet the document independently.
    payload = expected[3:-2]
    assert wire_frame(payload) == expected
    assert wire_checksum(payload) == checksum(payload)
    assert decode_argument(payload)[0] == expected[3]
