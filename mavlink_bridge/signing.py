"""MAVLink 2 message signing (mavlink.io/en/guide/message_signing.html), as PX4 offers it.

Outgoing packets carry a signature block: the link id, a 48-bit timestamp (10 us units since
2015-01-01 00:00 UTC, never decreasing: each packet's is above the last one sent or accepted) and
the first 6 bytes of SHA-256(secret key + header + payload + CRC + link id + timestamp).

Incoming packets are checked in the spec's order, signature first: a forged packet with a huge
timestamp must not advance a stream's timestamp (pymavlink's own check updates the stream before
comparing signatures, so that one forged packet would lock a real stream out; we do not use it).
Then the timestamp must exceed the last one accepted on the same (system, component, link id)
stream (a replay otherwise), and a stream not seen before must not be more than one minute behind
our own timestamp (stale). A packet that fails is treated as unsigned, as the C library does.

Unsigned packets are accepted unless signing is required (``signed_only``); then only the few
messages radios and traffic receivers cannot sign (:data:`ALLOWED_UNSIGNED`) get through, and
everything else (commands, setpoints, parameter and mission writes and reads) is dropped and
counted. Telemetry flows out either way, signed. SETUP_SIGNING is accepted only over a link that is
already signed with the current key (and is never accepted from an unsigned one): with it, anyone
on the network could otherwise replace the key.
"""

from __future__ import annotations

import enum
import hashlib
import os
import secrets
import stat
import threading
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Callable

from pymavlink.dialects.v20 import common as ML

if TYPE_CHECKING:
    from mavlink_bridge.link import BridgeServices, Link
    from mavlink_bridge.receiver import MessageHandler

SECRET_KEY_LENGTH = 32
#: PX4's key file: the key, then optionally the last timestamp (uint64, little endian).
KEY_FILE_TIMESTAMP_LENGTH = 8
SIGNATURE_LENGTH = 6
SIGNING_EPOCH_S = datetime(2015, 1, 1, tzinfo=timezone.utc).timestamp()
TIMESTAMP_UNITS_PER_S = 100_000                        # 10 us units
#: A new stream may start at most this far behind our timestamp (the spec's one minute).
NEW_STREAM_MAX_LAG = 60 * TIMESTAMP_UNITS_PER_S
TIMESTAMP_MASK = (1 << 48) - 1
#: Accepted unsigned even when signing is required: HEARTBEAT (so that an unsigned ground station
#: shows up in the counters; it commands nothing), and what PX4 accepts from devices that cannot
#: sign (SiK radios' RADIO_STATUS, ADS-B receivers, collision reports).
ALLOWED_UNSIGNED = frozenset({ML.MAVLINK_MSG_ID_HEARTBEAT, ML.MAVLINK_MSG_ID_RADIO_STATUS,
                              ML.MAVLINK_MSG_ID_ADSB_VEHICLE, ML.MAVLINK_MSG_ID_COLLISION})
#: Others may not read the key file: mode bits for group and others.
KEY_FILE_FORBIDDEN_MODE = stat.S_IRWXG | stat.S_IRWXO


class SigningKeyError(Exception):
    """A key file that cannot be used (missing, wrong size, readable by others)."""


class Authentication(enum.IntEnum):
    """What the signature check found on an incoming packet."""
    SIGNED = 0              # a valid signature, a fresh timestamp
    UNSIGNED = 1            # no signature block
    BAD_SIGNATURE = 2       # a signature block that does not match our key
    REPLAY = 3              # a valid signature, a timestamp not above its stream's last
    STALE = 4               # a valid signature on a new stream more than a minute behind us


#: Counter per outcome (all but SIGNED fall back to the unsigned policy).
AUTH_COUNTERS = {
    Authentication.SIGNED: "rx_signed",
    Authentication.UNSIGNED: "rx_unsigned",
    Authentication.BAD_SIGNATURE: "rx_bad_signature",
    Authentication.REPLAY: "rx_signature_replay",
    Authentication.STALE: "rx_signature_stale",
}


def signing_timestamp(now_s: float | None = None) -> int:
    """The spec's timestamp for a Unix time [s] (default: now): 10 us units since 2015-01-01 UTC."""
    now_s = time.time() if now_s is None else now_s
    return int((now_s - SIGNING_EPOCH_S) * TIMESTAMP_UNITS_PER_S) & TIMESTAMP_MASK


def key_from_passphrase(passphrase: str) -> bytes:
    """The key MAVProxy's ``signing setup PASSPHRASE`` and Mission Planner derive: SHA-256 of it."""
    return hashlib.sha256(passphrase.encode()).digest()


def generate_key_file(path: str | Path, passphrase: str | None = None, overwrite: bool = False) -> bytes:
    """Write a new 32-byte secret (random, or from a passphrase) to a file only its owner can read."""
    key = secrets.token_bytes(SECRET_KEY_LENGTH) if passphrase is None else key_from_passphrase(passphrase)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    try:
        fd = os.open(path, flags, 0o600)
    except FileExistsError:
        raise SigningKeyError(f"{path} exists (use --force to replace it)") from None
    except OSError as exc:
        raise SigningKeyError(f"cannot create {path}: {exc.strerror}") from None
    with os.fdopen(fd, "wb") as fh:
        os.fchmod(fd, 0o600)                  # O_CREAT's mode does not apply to an existing file
        fh.write(key)
    return key


def load_key_file(path: str | Path) -> tuple[bytes, int]:
    """The key and the stored timestamp (0 if none) of a key file; SigningKeyError if unusable."""
    try:
        st = os.stat(path)
        data = Path(path).read_bytes()
    except OSError as exc:
        raise SigningKeyError(f"cannot read signing key {path}: {exc.strerror}") from None
    if st.st_mode & KEY_FILE_FORBIDDEN_MODE:
        raise SigningKeyError(f"signing key {path} is accessible by group or others "
                              f"(mode {stat.S_IMODE(st.st_mode):04o}); chmod 600 it")
    if len(data) not in (SECRET_KEY_LENGTH, SECRET_KEY_LENGTH + KEY_FILE_TIMESTAMP_LENGTH):
        raise SigningKeyError(f"signing key {path} has {len(data)} bytes, expected {SECRET_KEY_LENGTH} "
                              f"(or {SECRET_KEY_LENGTH + KEY_FILE_TIMESTAMP_LENGTH} with a timestamp)")
    stamp = int.from_bytes(data[SECRET_KEY_LENGTH:], "little") if len(data) > SECRET_KEY_LENGTH else 0
    return data[:SECRET_KEY_LENGTH], stamp


def write_key_file(path: str | Path, key: bytes, timestamp: int) -> None:
    """Replace a key file atomically (key, then the timestamp, as PX4 stores it), mode 0600."""
    tmp = Path(f"{path}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(key + timestamp.to_bytes(KEY_FILE_TIMESTAMP_LENGTH, "little"))
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


class Signing:
    """A vehicle's signing state: the key, our timestamp, the timestamps of the streams we accept.

    Args:
        key: the 32-byte secret.
        signed_only: require signatures (all but :data:`ALLOWED_UNSIGNED`).
        key_path: where a key set by SETUP_SIGNING is stored (None: kept in memory only).
        initial_timestamp: the last timestamp known (from the key file), so that ours never goes
            back even if the wall clock does.
        clock: Unix time [s].
    """

    def __init__(self, key: bytes, signed_only: bool = False, key_path: str | Path | None = None,
                 initial_timestamp: int = 0, clock: Callable[[], float] = time.time) -> None:
        if len(key) != SECRET_KEY_LENGTH:
            raise ValueError(f"signing key must have {SECRET_KEY_LENGTH} bytes, got {len(key)}")
        self.key = bytes(key)
        self.signed_only = signed_only
        self.key_path = key_path
        self.timestamp = initial_timestamp
        self.streams: dict[tuple[int, int, int], int] = {}
        self._clock = clock
        self._lock = threading.Lock()

    # A bridge in a process of its own (mavlink_bridge/process.py) receives its signing state
    # pickled: everything but the lock, which is made anew there.
    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "_lock"}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()

    # -- outgoing ------------------------------------------------------------------------------
    def configure(self, mav: ML.MAVLink, link_id: int) -> None:
        """Make a packer sign what it packs, with this link's id."""
        mav.signing.secret_key = self.key
        mav.signing.link_id = link_id
        mav.signing.sign_outgoing = True

    def stamp(self, mav: ML.MAVLink) -> None:
        """Before packing: the next timestamp (above every one used or accepted, and the clock's)."""
        with self._lock:
            self.timestamp = max(self.timestamp + 1, signing_timestamp(self._clock()))
            mav.signing.timestamp = self.timestamp
            mav.signing.secret_key = self.key

    # -- incoming ------------------------------------------------------------------------------
    def authenticate(self, msg: ML.MAVLink_message) -> Authentication:
        """Check a parsed packet's signature block (signature first, then the timestamp)."""
        if not msg.get_header().incompat_flags & ML.MAVLINK_IFLAG_SIGNED:
            return Authentication.UNSIGNED
        buf = bytes(msg.get_msgbuf())
        if len(buf) < ML.MAVLINK_SIGNATURE_BLOCK_LEN + ML.HEADER_LEN_V2 + 2:
            return Authentication.BAD_SIGNATURE
        digest = hashlib.sha256(self.key + buf[:-SIGNATURE_LENGTH]).digest()[:SIGNATURE_LENGTH]
        if not secrets.compare_digest(digest, buf[-SIGNATURE_LENGTH:]):
            return Authentication.BAD_SIGNATURE
        block = buf[-ML.MAVLINK_SIGNATURE_BLOCK_LEN:]
        link_id, timestamp = block[0], int.from_bytes(block[1:7], "little")
        stream = (msg.get_srcSystem(), msg.get_srcComponent(), link_id)
        with self._lock:
            last = self.streams.get(stream)
            if last is not None and timestamp <= last:
                return Authentication.REPLAY
            if last is None and timestamp + NEW_STREAM_MAX_LAG < self.timestamp:
                return Authentication.STALE
            self.streams[stream] = timestamp
            self.timestamp = max(self.timestamp, timestamp)
        return Authentication.SIGNED

    def admits(self, auth: Authentication, msg_id: int) -> bool:
        """Does the policy let a packet through?"""
        return auth == Authentication.SIGNED or not self.signed_only or msg_id in ALLOWED_UNSIGNED

    def set_key(self, key: bytes, initial_timestamp: int) -> None:
        """A new key (SETUP_SIGNING): old streams end (their timestamps were under the old key)."""
        with self._lock:
            self.key = bytes(key)
            self.timestamp = max(self.timestamp, initial_timestamp)
            self.streams.clear()
            stamp = self.timestamp
        if self.key_path is not None:
            write_key_file(self.key_path, self.key, stamp)


class SetupSigning:
    """SETUP_SIGNING: a new key, accepted only when the message itself was signed with the current
    key and is addressed to us. Clearing the key (all zeros) is refused: a vehicle that requires
    signing would lose its only authenticated link; restart without ``--signing-key`` instead."""

    def __init__(self, module: BridgeServices) -> None:
        self.module = module

    def message_handlers(self) -> dict[int, MessageHandler]:
        return {ML.MAVLINK_MSG_ID_SETUP_SIGNING: self.on_setup_signing}

    def on_setup_signing(self, link: Link, msg) -> None:
        signing, counters = self.module.signing, self.module.counters
        key = bytes(msg.secret_key)
        if signing is None or not msg.get_signed():
            # No answer: the sender is not authenticated (and may be spoofing someone's address).
            counters["setup_signing_rejected"] += 1
            return
        if msg.target_system != self.module.sysid:
            counters["setup_signing_rejected"] += 1
            return
        if not any(key) or len(key) != SECRET_KEY_LENGTH:
            counters["setup_signing_rejected"] += 1
            self.module.statustext("SETUP_SIGNING: clearing the key is not supported", ML.MAV_SEVERITY_WARNING, link)
            return
        signing.set_key(key, msg.initial_timestamp)
        counters["setup_signing_accepted"] += 1
        self.module.statustext("signing key updated", ML.MAV_SEVERITY_NOTICE, link)
