"""The services the SITL autopilot has no content for, answered as PX4 answers them when empty.

A ground station asks every vehicle it meets for its files (MAVFTP) and its logs; a
vehicle that stays silent costs the station a timeout per request. ``ServiceHandlers``
answers at once, as PX4 with an empty file system and no logs does:

- FILE_TRANSFER_PROTOCOL (MAVFTP): every request gets a NAK (PX4's ``MavlinkFTP``
  reply: the request's payload with ``seq_number + 1``, ``req_opcode`` the request's
  opcode, opcode NAK, the error code in ``data[0]``). Reading, listing and checksums
  find nothing (``FailErrno`` with ENOENT, or ``EOF`` for a directory listing), writes
  are refused (``FileProtected``), file operations without an open session get
  ``InvalidSession``, unknown opcodes ``UnknownCommand`` and a size beyond the payload
  ``InvalidDataSize``. ResetSessions is ACKed (there is nothing to reset).
- LOG_REQUEST_LIST: one LOG_ENTRY with ``num_logs = 0`` (id 0, last_log_num 0, size 0),
  PX4's answer without logs. LOG_REQUEST_DATA, LOG_ERASE and LOG_REQUEST_END are
  accepted silently, as PX4 does when it has listed no log.

Frames and units: none (no physical quantities).
"""

from __future__ import annotations

from typing import Any

from protocol.mavlink import mavlink
from sitl_sim.autopilot.base import AutopilotBase

__all__ = ["FTP_ERR", "FTP_OP", "ServiceHandlers"]

M = mavlink

FTP_OP = {
    "None": 0, "TerminateSession": 1, "ResetSessions": 2, "ListDirectory": 3, "OpenFileRO": 4,
    "ReadFile": 5, "CreateFile": 6, "WriteFile": 7, "RemoveFile": 8, "CreateDirectory": 9,
    "RemoveDirectory": 10, "OpenFileWO": 11, "TruncateFile": 12, "Rename": 13, "CalcFileCRC32": 14,
    "BurstReadFile": 15, "Ack": 128, "Nak": 129,
}
"""MAVFTP opcodes (MAVLink FTP specification)."""

FTP_ERR = {
    "None": 0, "Fail": 1, "FailErrno": 2, "InvalidDataSize": 3, "InvalidSession": 4,
    "NoSessionsAvailable": 5, "EOF": 6, "UnknownCommand": 7, "FileExists": 8, "FileProtected": 9,
    "FileNotFound": 10,
}
"""MAVFTP NAK error codes (MAVLink FTP specification)."""

_ENOENT = 2
_FTP_MAX_DATA = 239
_FTP_HEADER = 12
_NOT_FOUND = {FTP_OP["OpenFileRO"], FTP_OP["CalcFileCRC32"]}
_WRITES = {FTP_OP[k] for k in ("CreateFile", "OpenFileWO", "RemoveFile", "CreateDirectory",
                               "RemoveDirectory", "TruncateFile", "Rename")}
_IN_SESSION = {FTP_OP[k] for k in ("TerminateSession", "ReadFile", "WriteFile", "BurstReadFile")}


class ServiceHandlers(AutopilotBase):
    """MAVFTP and the log protocol of a vehicle with no files and no logs (module docstring)."""

    def _on_ftp(self, msg: Any, now: float) -> list[Any]:
        payload = list(msg.payload)
        if len(payload) < _FTP_HEADER:
            self.counters.ignored += 1
            return []
        seq = (payload[0] | payload[1] << 8) + 1
        op, size = payload[3], payload[4]
        if size > _FTP_MAX_DATA:
            err: tuple[int, ...] = (FTP_ERR["InvalidDataSize"],)
        elif op == FTP_OP["ResetSessions"]:
            err = ()
        elif op == FTP_OP["ListDirectory"]:
            err = (FTP_ERR["EOF"],)
        elif op in _NOT_FOUND:
            err = (FTP_ERR["FailErrno"], _ENOENT)
        elif op in _WRITES:
            err = (FTP_ERR["FileProtected"],)
        elif op in _IN_SESSION:
            err = (FTP_ERR["InvalidSession"],)
        else:
            err = (FTP_ERR["UnknownCommand"],)
        out = payload[:_FTP_HEADER] + [0] * (251 - _FTP_HEADER)
        out[0], out[1] = seq & 0xFF, (seq >> 8) & 0xFF
        out[3] = FTP_OP["Nak"] if err else FTP_OP["Ack"]
        out[4] = len(err)
        out[5] = op
        out[6] = 0
        out[_FTP_HEADER:_FTP_HEADER + len(err)] = err
        return [M.MAVLink_file_transfer_protocol_message(0, msg.get_srcSystem(), 0, out)]

    def _on_log_request_list(self, msg: Any, now: float) -> list[Any]:
        return [M.MAVLink_log_entry_message(0, 0, 0, 0, 0)]

    def _on_log_quiet(self, msg: Any, now: float) -> list[Any]:
        return []
