"""MAVLink FTP (FILE_TRANSFER_PROTOCOL) without a file system: every request gets its answer at once,
so that a client falls back instead of waiting for its timeouts.

MAVProxy (and QGroundControl, for metadata) first try to download the parameters as a file over FTP
(``@PARAM/param.pck``) and use PARAM_REQUEST_LIST only when that fails; without an answer MAVProxy
waited for its FTP retries to time out. Here, as PX4 answers what it does not have: a request that
names a file is NAKed with FILENOTFOUND, one that needs an open session with INVALIDSESSION, session
resets are ACKed, and an opcode we do not know is NAKed with UNKNOWNCOMMAND.
"""

from __future__ import annotations

import struct
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as ML

if TYPE_CHECKING:
    from mavlink_bridge.link import BridgeServices
    from mavlink_bridge.receiver import MessageHandler

#: The FTP header inside FILE_TRANSFER_PROTOCOL.payload: seq_number, session, opcode, size,
#: req_opcode, burst_complete, padding, offset (MAVLink's FTP specification).
FTP_HEADER = struct.Struct("<HBBBBBBI")
FTP_PAYLOAD_LEN = 251
SEQ_MODULO = 1 << 16

_NAMES_A_FILE = (ML.MAV_FTP_OPCODE_OPENFILERO, ML.MAV_FTP_OPCODE_OPENFILEWO, ML.MAV_FTP_OPCODE_CREATEFILE,
                 ML.MAV_FTP_OPCODE_LISTDIRECTORY, ML.MAV_FTP_OPCODE_CALCFILECRC, ML.MAV_FTP_OPCODE_REMOVEFILE,
                 ML.MAV_FTP_OPCODE_REMOVEDIRECTORY, ML.MAV_FTP_OPCODE_CREATEDIRECTORY, ML.MAV_FTP_OPCODE_RENAME,
                 ML.MAV_FTP_OPCODE_TRUNCATEFILE)
_NEEDS_A_SESSION = (ML.MAV_FTP_OPCODE_READFILE, ML.MAV_FTP_OPCODE_BURSTREADFILE, ML.MAV_FTP_OPCODE_WRITEFILE)
_ENDS_SESSIONS = (ML.MAV_FTP_OPCODE_TERMINATESESSION, ML.MAV_FTP_OPCODE_RESETSESSION)

#: Request opcode -> the error of its NAK (None: ACKed).
FTP_ANSWERS: dict[int, int | None] = {
    **{op: ML.MAV_FTP_ERR_FILENOTFOUND for op in _NAMES_A_FILE},
    **{op: ML.MAV_FTP_ERR_INVALIDSESSION for op in _NEEDS_A_SESSION},
    **{op: None for op in _ENDS_SESSIONS},
}


def ftp_reply(request: bytes) -> bytes:
    """The payload answering the FTP ``request`` payload."""
    seq, session, opcode, _size, _req, _burst, _pad, _offset = FTP_HEADER.unpack_from(bytes(request))
    error = FTP_ANSWERS.get(opcode, ML.MAV_FTP_ERR_UNKNOWNCOMMAND)
    data = b"" if error is None else bytes([error])
    reply_opcode = ML.MAV_FTP_OPCODE_ACK if error is None else ML.MAV_FTP_OPCODE_NAK
    header = FTP_HEADER.pack((seq + 1) % SEQ_MODULO, session, reply_opcode, len(data), opcode, 0, 0, 0)
    return (header + data).ljust(FTP_PAYLOAD_LEN, b"\0")


class Ftp:
    """A bridge's FTP server with no files."""

    def __init__(self, module: BridgeServices) -> None:
        self.module = module

    def message_handlers(self) -> dict[int, MessageHandler]:
        return {ML.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL: self.on_file_transfer_protocol}

    def on_file_transfer_protocol(self, link, msg) -> None:
        self.module.counters["ftp_requests"] += 1
        payload = ftp_reply(bytes(msg.payload))
        self.module.answer(link, ML.MAVLink_file_transfer_protocol_message(
            msg.target_network, msg.get_srcSystem(), msg.get_srcComponent(), list(payload)))
