"""MAVFTP (FILE_TRANSFER_PROTOCOL) answered the way a vehicle without files answers it.

A ground station first asks for `@PARAM/param.pck` over MAVFTP (MAVProxy, QGroundControl); until
a reply comes it waits (MAVProxy: 12 s) before it falls back to PARAM_REQUEST_LIST. The SITL
rover has no file system, so it answers at once: a NAK with FileNotFound for anything naming a
file or directory, InvalidSession for reads and writes of a session it never opened, an ACK for
ending sessions, UnknownCommand otherwise. Pure: request payload in, reply payload out.
"""

from __future__ import annotations

import struct

PAYLOAD_LEN = 251
HEADER = struct.Struct("<HBBBBBBI")
"""seq, session, opcode, size, req_opcode, burst_complete, padding, offset."""

# opcodes (MAVLink FTP)
TERMINATE_SESSION = 1
RESET_SESSIONS = 2
LIST_DIRECTORY = 3
OPEN_FILE_RO = 4
READ_FILE = 5
CREATE_FILE = 6
WRITE_FILE = 7
REMOVE_FILE = 8
CREATE_DIRECTORY = 9
REMOVE_DIRECTORY = 10
OPEN_FILE_WO = 11
TRUNCATE_FILE = 12
RENAME = 13
CALC_FILE_CRC32 = 14
BURST_READ_FILE = 15
LIST_DIRECTORY_WITH_TIME = 16
ACK = 128
NAK = 129

# NAK error codes
ERR_INVALID_SESSION = 4
ERR_UNKNOWN_COMMAND = 7
ERR_FILE_NOT_FOUND = 10

_NAMES_A_PATH = frozenset(
    {
        LIST_DIRECTORY,
        OPEN_FILE_RO,
        CREATE_FILE,
        REMOVE_FILE,
        CREATE_DIRECTORY,
        REMOVE_DIRECTORY,
        OPEN_FILE_WO,
        TRUNCATE_FILE,
        RENAME,
        CALC_FILE_CRC32,
        LIST_DIRECTORY_WITH_TIME,
    }
)
_USES_A_SESSION = frozenset({READ_FILE, WRITE_FILE, BURST_READ_FILE})


def reply(request: bytes | list[int]) -> list[int] | None:
    """The reply payload (PAYLOAD_LEN bytes) to a request payload; None for one too short to
    have a header (or a reply, ACK or NAK, which needs no answer)."""
    data = bytes(request)
    if len(data) < HEADER.size:
        return None
    seq, session, opcode, _size, _req, _burst, _pad, _offset = HEADER.unpack_from(data)
    if opcode in (ACK, NAK):
        return None
    if opcode in (TERMINATE_SESSION, RESET_SESSIONS):
        result, body = ACK, b""
    elif opcode in _NAMES_A_PATH:
        result, body = NAK, bytes([ERR_FILE_NOT_FOUND])
    elif opcode in _USES_A_SESSION:
        result, body = NAK, bytes([ERR_INVALID_SESSION])
    else:
        result, body = NAK, bytes([ERR_UNKNOWN_COMMAND])
    header = HEADER.pack((seq + 1) & 0xFFFF, session, result, len(body), opcode, 0, 0, 0)
    payload = header + body
    return list(payload + bytes(PAYLOAD_LEN - len(payload)))
