"""Signed remote commands over Zenoh: nothing sent on the wire can be replayed or reused.

A command query carries no secret. Its JSON body is::

    {"cmd": "estop", "rig": "beam-sim", "t": 1797500000.25, "nonce": "<32 hex>", "on": true,
     "mac": "<64 hex>"}

``mac`` is HMAC-SHA256 under the rig's token over the canonical JSON of the other fields (sorted
keys, no spaces). The daemon accepts it only if the MAC is right, ``rig`` and ``cmd`` are the rig
and the key it was sent to, ``t`` is within :data:`REPLAY_WINDOW_S` of the daemon's clock and the
nonce was not seen in that window. Its reply carries the same nonce and its own MAC over the reply
(with ``"reply": true`` in the signed text, so a request MAC can never pass as a reply's): a client
that checks it (:func:`verify_reply`) detects an impostor that declared the rig's queryable.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import secrets
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

REPLAY_WINDOW_S = 30.0
"""A command older or newer than this (daemon clock against the sender's) is refused, s."""
MAX_NONCES = 100_000
"""Nonces remembered at most (those older than the window are forgotten first)."""
_FIELDS = {"cmd", "rig", "t", "nonce", "on", "mac"}


def _canonical(fields: dict[str, Any]) -> bytes:
    return json.dumps(fields, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def _mac(key: str, fields: dict[str, Any]) -> str:
    return hmac.new(key.encode("utf-8"), _canonical(fields), hashlib.sha256).hexdigest()


def sign_command(
    key: str, rig: str, cmd: str, on: bool | None = None, *, now: float | None = None
) -> dict[str, Any]:
    """The body of a signed command query (see the module docstring)."""
    fields: dict[str, Any] = {
        "cmd": cmd,
        "rig": rig,
        "t": time.time() if now is None else now,
        "nonce": secrets.token_hex(16),
    }
    if on is not None:
        fields["on"] = bool(on)
    return {**fields, "mac": _mac(key, fields)}


def sign_reply(key: str, nonce: str, reply: dict[str, Any]) -> dict[str, Any]:
    """``reply`` with the request's nonce and the daemon's MAC over both."""
    fields = {**reply, "nonce": nonce}
    return {**fields, "mac": _mac(key, {**fields, "reply": True})}


def verify_reply(key: str, nonce: str, reply: dict[str, Any]) -> bool:
    """True if ``reply`` answers the request with ``nonce`` and was made by a holder of ``key``."""
    mac = reply.get("mac")
    if not isinstance(mac, str) or reply.get("nonce") != nonce:
        return False
    fields = {k: v for k, v in reply.items() if k != "mac"}
    try:
        expected = _mac(key, {**fields, "reply": True})
    except (TypeError, ValueError):
        return False
    return hmac.compare_digest(mac.encode("ascii", "replace"), expected.encode("ascii"))


class CommandVerifier:
    """Checks signed command bodies for one rig and remembers nonces for the replay window.

    Args:
        key: the rig's token.
        rig: the rig id the commands must name.
        now: wall clock, s (injected in tests).
    """

    def __init__(self, key: str, rig: str, now: Callable[[], float] = time.time) -> None:
        self._key = key
        self._rig = rig
        self._now = now
        self._seen: OrderedDict[str, float] = OrderedDict()  # nonce -> t, oldest first

    def check(self, cmd: str, body: dict[str, Any]) -> str | None:
        """None if ``body`` is a fresh, correctly signed ``cmd`` for this rig, else the reason."""
        unknown = set(body) - _FIELDS
        if unknown:
            return f"unexpected fields {sorted(unknown)}"
        mac, nonce, t = body.get("mac"), body.get("nonce"), body.get("t")
        if not (
            isinstance(mac, str) and len(mac) == 64 and isinstance(nonce, str) and 16 <= len(nonce) <= 64
        ):
            return 'a signed command needs "nonce" and "mac" (see docs/security.md)'
        if not isinstance(t, int | float) or isinstance(t, bool) or not math.isfinite(t):
            return '"t" must be a number of seconds'
        if "on" in body and not isinstance(body["on"], bool):
            return '"on" must be true or false'
        fields = {k: v for k, v in body.items() if k != "mac"}
        try:
            expected = _mac(self._key, fields)
        except (TypeError, ValueError, UnicodeEncodeError):
            return "bad signature"
        if not hmac.compare_digest(mac.encode("ascii", "replace"), expected.encode("ascii")):
            return "bad signature"
        # Only a signed body gets this far: its fields are the sender's.
        if body.get("rig") != self._rig or body.get("cmd") != cmd:
            return "signed for another rig or command"
        now = self._now()
        if abs(now - float(t)) > REPLAY_WINDOW_S:
            return f"stale: sent {now - float(t):+.1f} s from now (window {REPLAY_WINDOW_S:g} s)"
        self._forget(now)
        if nonce in self._seen:
            return "replayed (nonce already used)"
        self._seen[nonce] = float(t)
        return None

    def sign_reply(self, nonce: str, reply: dict[str, Any]) -> dict[str, Any]:
        return sign_reply(self._key, nonce, reply)

    def _forget(self, now: float) -> None:
        seen = self._seen
        while seen and (len(seen) >= MAX_NONCES or now - next(iter(seen.values())) > 2 * REPLAY_WINDOW_S):
            seen.popitem(last=False)
