"""MAVLink 2 message signing on pymavlink's implementation: keys, timestamps, counters.

pymavlink signs outgoing frames and checks incoming signatures (HMAC, per-stream timestamps);
this module adds what a field link needs around it:

- ``load_key(path)``: the secret key from a file, in one of four explicit forms (docs/field.md,
  "MAVLink 2 signing"): 64 hexadecimal digits; ``passphrase:TEXT``; any other text, a passphrase
  hashed with SHA-256 as MAVProxy's ``signing setup`` does; or exactly 32 bytes of binary. 32
  bytes of printable text are refused as ambiguous (a raw key or a passphrase?). A key file that
  group or others may read is reported, as ssh does;
- timestamps that never go back across runs: the last one used is stored next to the key
  (``KEY.timestamp``; the mock's ``KEY.mock-timestamp``) and the next run starts after it, even if
  the clock went back. A stored value a signature cannot carry (48 bits) is refused; a corrupt,
  unreadable or unwritable file is reported;
- counters of what was accepted and rejected, telling a replay (a timestamp not newer than the
  stream's last) from a bad signature (a wrong key or a forged frame), and the hint that explains
  them when nothing gets through (``Signing.rejection_hint``);
- an allow-list of messages accepted unsigned (PX4: HEARTBEAT, RADIO_STATUS, ADSB_VEHICLE,
  COLLISION; docs/en/mavlink/message_signing.md).

Warnings go to the ``mavio.signing`` logger (printed on stderr by Python's last-resort handler
when the program configures no logging) and are kept in ``Signing.warnings``.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import os
import stat
import struct
import time
from collections.abc import Collection
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

KEY_BYTES = 32
PASSPHRASE_PREFIX = "passphrase:"  #: a key file that says explicitly it holds a passphrase
EPOCH_2015_S = 1420070400  #: MAVLink signing's epoch: 2015-01-01 00:00 UTC
#: A signature carries 48 bits of timestamp (10 us units: until 2104); pymavlink packs the low
#: 48 bits of a larger value, which every receiver then takes for a replay.
TIMESTAMP_LIMIT = 1 << 48
#: Messages PX4 accepts unsigned while signing is active.
PX4_UNSIGNED_ALLOWED = frozenset({mavlink2.MAVLINK_MSG_ID_HEARTBEAT,
                                  mavlink2.MAVLINK_MSG_ID_RADIO_STATUS,
                                  mavlink2.MAVLINK_MSG_ID_ADSB_VEHICLE,
                                  mavlink2.MAVLINK_MSG_ID_COLLISION})
#: What a client accepts unsigned from a signing autopilot: its radio's own status only (PX4
#: signs its heartbeats, and an unsigned one could fake the armed state or the mode).
CLIENT_UNSIGNED_ALLOWED = frozenset({mavlink2.MAVLINK_MSG_ID_RADIO_STATUS})
SAVE_EVERY_S = 5.0  #: how often the last timestamp is stored while sending
#: Added to a stored timestamp at start: covers the frames of up to SAVE_EVERY_S after the last
#: save of a run that was killed (pymavlink adds 1 per frame; 10 us units).
STORED_MARGIN = int(SAVE_EVERY_S * 1e5) * 2
#: A new stream's first timestamp may be this far behind ours (pymavlink's and the C library's
#: one minute, 10 us units); older, it is a replay.
NEW_STREAM_WINDOW = 6_000_000

log = logging.getLogger(__name__)


class SigningError(ValueError):
    """A key or timestamp file that cannot be used; the message names it."""


def _warn(text: str, into: list[str] | None = None) -> None:
    log.warning("warning: %s", text)
    if into is not None:
        into.append(text)


def load_key(path: Path) -> bytes:
    """The 32-byte secret key in ``path`` (the forms are in the module doc)."""
    path = Path(path)
    try:
        data = path.read_bytes()
        mode = path.stat().st_mode
    except OSError as exc:
        raise SigningError(f"signing key {path}: cannot read ({exc.strerror})") from None
    if stat.S_ISREG(mode) and mode & 0o077:
        _warn(f"signing key {path}: permissions {stat.S_IMODE(mode):04o} let group or others "
              f"read or change it; chmod 600 {path}")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        text = None
    if len(data) == KEY_BYTES and (text is None or not _printable(text)):
        return data  # 32 bytes of binary: a raw key
    if text is None:
        raise SigningError(f"signing key {path}: {len(data)} bytes of binary; a raw key is "
                           f"exactly {KEY_BYTES} bytes")
    if text.startswith(PASSPHRASE_PREFIX):
        phrase = text[len(PASSPHRASE_PREFIX):].strip()
        if not phrase:
            raise SigningError(f"signing key {path}: '{PASSPHRASE_PREFIX}' with no passphrase")
        return _hash(phrase)
    if len(data) == KEY_BYTES:
        raise SigningError(
            f"signing key {path}: 32 bytes of text, a raw key or a passphrase? Write a raw key "
            f"as 64 hex digits, a passphrase as '{PASSPHRASE_PREFIX}TEXT'")
    text = text.strip()
    if not text:
        raise SigningError(f"signing key {path}: empty")
    if len(text) == 2 * KEY_BYTES:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass  # 64 characters that are not hex: a passphrase
    return _hash(text)


def _printable(text: str) -> bool:
    return all(ch.isprintable() or ch in "\t\n\r" for ch in text)


def _hash(passphrase: str) -> bytes:
    """MAVProxy's ``signing setup PASSPHRASE``: SHA-256 of the passphrase."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def now_timestamp() -> int:
    """The signing clock now: 10 us units since 2015-01-01 UTC."""
    return int((time.time() - EPOCH_2015_S) * 1e5)


@dataclass(slots=True)
class SigningCounters:
    """What signing did to the incoming frames."""

    signed_accepted: int = 0
    unsigned_accepted: int = 0  #: on the allow-list
    unsigned_rejected: int = 0
    bad_signature: int = 0
    replay: int = 0  #: timestamp not newer than the stream's last, or a stale new stream

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class Signing:
    """Signing on one pymavlink MAVLink object (an Endpoint's ``mav``)."""

    def __init__(self, mav: Any, key: bytes, *, link_id: int = 0,
                 unsigned_allowed: Collection[int] = PX4_UNSIGNED_ALLOWED,
                 timestamp_file: Path | None = None, initial_timestamp: int = 0) -> None:
        if len(key) != KEY_BYTES:
            raise SigningError(f"a signing key is {KEY_BYTES} bytes, got {len(key)}")
        if not 0 <= link_id <= 255:
            raise SigningError(f"signing link id must be 0-255, got {link_id}")
        if not 0 <= initial_timestamp < TIMESTAMP_LIMIT:
            raise SigningError(f"initial signing timestamp {initial_timestamp} is outside the "
                               f"48 bits a signature carries (0 to 2^48 - 1)")
        self.mav = mav
        self.counters = SigningCounters()
        self.timestamp_file = None if timestamp_file is None else Path(timestamp_file)
        self.warnings: list[str] = []  #: what was reported about the timestamp file
        self._unsigned_allowed = frozenset(unsigned_allowed)
        self._failed_signed = False  #: the frame being decoded was signed and failed
        self._save_failed = False
        start = max(now_timestamp(), self._stored_timestamp() + STORED_MARGIN,
                    initial_timestamp, 0)  # after the stored one (the margin), never < 0
        s = mav.signing
        s.secret_key = bytes(key)
        s.link_id = link_id
        s.sign_outgoing = True
        s.timestamp = start
        self._next_save = time.monotonic() + SAVE_EVERY_S
        s.allow_unsigned_callback = self._allow_unsigned
        #: pymavlink's own check (not a previous Signing's, when signing is enabled again)
        self._check = functools.partial(type(mav).check_signature, mav)
        mav.check_signature = self._check_signature  # classify failures (replay or bad)

    def _stored_timestamp(self) -> int:
        """The stored timestamp (0: none); SigningError if no signature can carry its
        successor."""
        path = self.timestamp_file
        if path is None:
            return 0
        try:
            text = path.read_text("ascii").strip()
        except FileNotFoundError:
            return 0  # the first run with this key
        except (OSError, UnicodeDecodeError) as exc:
            reason = exc.strerror if isinstance(exc, OSError) else "not text"
            _warn(f"signing timestamp file {path}: cannot read ({reason}); timestamps start "
                  "from the clock", self.warnings)
            return 0
        try:
            value = int(text)
        except ValueError:
            value = -1
        if value < 0:
            _warn(f"signing timestamp file {path} is corrupt ({text[:40]!r} is not a "
                  "timestamp); timestamps start from the clock", self.warnings)
            return 0
        if value + STORED_MARGIN >= TIMESTAMP_LIMIT:
            raise SigningError(
                f"signing timestamp file {path}: {value} is at or past the end of the 48-bit "
                f"signing clock ({TIMESTAMP_LIMIT}): every frame would be taken for a replay. "
                "If this computer's clock is right, delete the file")
        return value

    def save(self) -> None:
        """Store the last timestamp used, so the next run starts after it (written whole: a
        run killed while saving leaves the previous value)."""
        path = self.timestamp_file
        if path is None:
            return
        tmp = path.with_name(path.name + ".tmp")
        try:
            tmp.write_text(f"{self.mav.signing.timestamp}\n", "ascii")
            os.replace(tmp, path)
        except OSError as exc:
            if not self._save_failed:  # once: it is saved every SAVE_EVERY_S
                self._save_failed = True
                _warn(f"signing timestamp file {path}: cannot write ({exc.strerror}); the "
                      "next run relies on the clock alone to keep timestamps increasing",
                      self.warnings)

    def before_send(self) -> None:
        """Keep the outgoing timestamp at or after the clock (pymavlink adds 1 per frame)."""
        s = self.mav.signing
        s.timestamp = max(s.timestamp, now_timestamp())
        if s.timestamp >= TIMESTAMP_LIMIT:  # pymavlink would send a replay, or struct.error
            raise SigningError(f"signing timestamp {s.timestamp} is past the 48 bits a "
                               "signature carries: nothing can be sent signed")
        if self.timestamp_file is not None and time.monotonic() >= self._next_save:
            self._next_save = time.monotonic() + SAVE_EVERY_S
            self.save()  # a killed run still leaves a recent timestamp

    def rejection_hint(self) -> str:
        """Why nothing may have got through, for "no autopilot HEARTBEAT ...": " (...)" naming
        the rejections counted, or "" if there were none."""
        c = self.counters
        parts = []
        if c.unsigned_rejected or c.bad_signature:
            parts.append(f"{c.unsigned_rejected} unsigned and {c.bad_signature} badly signed "
                         "messages were rejected: does the autopilot sign, with this key?")
        if c.replay and not c.signed_accepted:  # every signed frame was stale
            f = self.timestamp_file
            ours = ("this computer's clock" if f is None
                    else f"the later of this computer's clock and {f}")
            parts.append(f"{c.replay} messages were rejected as replays: the autopilot's "
                         f"signing timestamps are more than a minute older than this link's "
                         f"({ours}); is the autopilot's clock behind"
                         + ("?" if f is None else f", or {f.name} ahead?"))
        return f" ({'; '.join(parts)})" if parts else ""

    def _check_signature(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        self._failed_signed = True  # until the frame proves good
        s = self.mav.signing
        link_id = msgbuf[-13]
        low, high = struct.unpack("<IH", msgbuf[-12:-6])
        stamp = low + (high << 32)
        stream = (link_id, src_system, src_component)
        last = s.stream_timestamps.get(stream)
        if (last is not None and stamp <= last) or (last is None and stamp + NEW_STREAM_WINDOW
                                                    < s.timestamp):
            self.counters.replay += 1
            return False
        ok = bool(self._check(msgbuf, src_system, src_component))
        if ok:
            self.counters.signed_accepted += 1
            self._failed_signed = False
        else:  # pymavlink moved the stream's timestamp before checking the HMAC: undo it
            self.counters.bad_signature += 1
            if last is None:
                s.stream_timestamps.pop(stream, None)
            else:
                s.stream_timestamps[stream] = last
        return ok

    def _allow_unsigned(self, mav: Any, msg_id: int) -> bool:
        failed, self._failed_signed = self._failed_signed, False
        if failed:
            return False  # a badly signed or replayed frame is never let through
        if msg_id in self._unsigned_allowed:
            self.counters.unsigned_accepted += 1
            return True
        self.counters.unsigned_rejected += 1
        return False
