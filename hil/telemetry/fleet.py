"""``hil fleet``: one command to every rig on a Zenoh network, each rig's answer reported.

    hil fleet status   [--rigs SEL] [--connect ENDPOINT ...] [--mode client|peer] [--timeout S] [--json]
    hil fleet estop    (--token-file F | --token-dir DIR) [--rigs SEL] [--connect ...] [--timeout S] [--json]
    hil fleet clear    (the same)
    hil fleet learning (--on | --off) (the same)

The rigs are found by their liveliness tokens ``hil/<rig>/alive`` (docs/icd.md), within ``--timeout``.
``--rigs`` narrows them: a comma-separated list of key expressions over rig ids (``gripper-07``,
``gripper-*``, ``*``); a ``*`` inside a name matches any part of it (Zenoh's ``$*``). A rig named
literally that has no liveliness token is reported as not alive.

``status`` asks every rig's ``status`` queryable and lists id, kind, mode, learning, uptime and the
last tick. ``estop``, ``clear`` and ``learning`` send each rig its own signed command
(:mod:`hil.telemetry.command_auth`; the token from ``--token-file``, one for all, or
``--token-dir DIR`` with ``DIR/<rig>.token``, as each rig's ``[telemetry] token_file``), all at
once, and trust only an answer signed with that rig's token. Each rig's line gives its answer, the
tick the command took effect on and the tick the daemon had reached when the query arrived. The
security is the rig's own: a rig whose token differs refuses, and that is reported for that rig.
No token is ever printed.

Exit codes: 0 every selected rig answered and accepted, 1 one refused, did not answer within
``--timeout`` or was not found (each named), or the session could not be opened, 2 bad usage
(an endpoint, a selection, a token file).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_USAGE = 2

#: What ``hil fleet`` connects to without ``--connect``: the host's router (``hil router``'s default).
DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
#: Rig ids are letters, digits, '-' and '_' (hil.config.RigConfig); a selection adds '*' and '$'.
_SELECTOR = re.compile(r"[A-Za-z0-9_*$-]+")
_RIG_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")
COMMANDS = ("status", "estop", "clear", "learning")


class FleetUsageError(ValueError):
    """A bad selection, endpoint or token file; maps to exit code 2."""


@dataclass
class RigAnswer:
    """What one rig answered (or that it did not)."""

    rig: str
    state: str  # "ok", "refused", "no answer", "not alive"
    reason: str = ""
    reply: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"rig": self.rig, "state": self.state, "reason": self.reason, **self.reply}


def selectors(text: str | None) -> tuple[list[str], list[str]]:
    """``--rigs`` as (Zenoh key-expression chunks, the literal rig ids among them).

    ``gripper-*`` becomes ``gripper-$*`` (Zenoh's ``*`` matches a whole chunk only); ``*`` and
    ``**``-free chunks of rig-id characters pass as they are.

    Raises:
        FleetUsageError: an empty part, or one with characters a rig id cannot hold (``/``, ``?``,
            ``#``, spaces: a selection is one level of ``hil/<rig>/...``).
    """
    if text is None:
        return ["*"], []
    chunks, literal = [], []
    for part in text.split(","):
        part = part.strip()
        if not part or not _SELECTOR.fullmatch(part) or "**" in part:
            raise FleetUsageError(
                f"--rigs {text!r}: each comma-separated part is a rig id or a pattern of letters, "
                "digits, '-', '_' and '*' (no '/', '**' or spaces)"
            )
        if _RIG_ID.fullmatch(part):
            literal.append(part)
            chunks.append(part)
        elif part in ("*", "$*"):
            chunks.append("*")
        else:
            chunks.append(re.sub(r"(?<!\$)\*", "$*", part))
    return chunks, literal


def _check_key_exprs(chunks: Sequence[str]) -> None:
    import zenoh

    for chunk in chunks:
        try:
            zenoh.KeyExpr(f"hil/{chunk}/alive")
        except zenoh.ZError as exc:
            raise FleetUsageError(f"--rigs: {chunk!r} is not a key expression: {exc}") from exc


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``hil fleet``'s sub-commands and options to ``parser``."""
    sub = parser.add_subparsers(dest="fleet_command", required=True, metavar="{status,estop,clear,learning}")
    helps = {
        "status": "list every rig: id, kind, mode, learning, uptime, last tick",
        "estop": "e-stop every selected rig (signed, per rig)",
        "clear": "clear every selected rig's e-stop or fault",
        "learning": "turn every selected rig's learning --on or --off",
    }
    for name in COMMANDS:
        p = sub.add_parser(name, help=helps[name], description=helps[name])
        p.add_argument("--rigs", metavar="SEL", help="rig ids or patterns, comma-separated (default: all)")
        p.add_argument("--connect", action="append", metavar="ENDPOINT",
                       help=f"Zenoh endpoint of a router or daemon, repeatable (default {DEFAULT_CONNECT})",
                       )  # fmt: skip
        p.add_argument("--mode", choices=("client", "peer"), default="client",
                       help="Zenoh session mode (default client: --connect names a router)")  # fmt: skip
        p.add_argument("--timeout", type=_positive_float, default=5.0, metavar="S",
                       help="seconds to find the rigs, and again for their answers (default 5)")  # fmt: skip
        p.add_argument("--json", action="store_true", help="print one JSON object instead of lines")
        if name == "status":
            continue
        tokens = p.add_mutually_exclusive_group(required=True)
        tokens.add_argument("--token-file", type=Path, metavar="FILE", help="one 0600 token for every rig")
        tokens.add_argument("--token-dir", type=Path, metavar="DIR", help="DIR/<rig>.token for each rig")
        if name == "learning":
            on = p.add_mutually_exclusive_group(required=True)
            on.add_argument("--on", dest="on", action="store_true", default=None, help="learning on")
            on.add_argument("--off", dest="on", action="store_false", help="learning off (frozen)")


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value}")
    return value


class Tokens:
    """The token of each rig: one file for all, or ``DIR/<rig>.token``; read once per rig.

    Raises (constructor):
        FleetUsageError: ``--token-file`` unreadable or weak, or ``--token-dir`` not a directory.
    """

    def __init__(self, token_file: Path | None, token_dir: Path | None) -> None:
        from hil.common.errors import ConfigError
        from hil.telemetry.publisher import read_token

        self._read = read_token
        self._dir = token_dir
        self._one: str | None = None
        self._cache: dict[str, str | ConfigError] = {}
        if token_file is not None:
            try:
                self._one = read_token(token_file)
            except ConfigError as exc:
                raise FleetUsageError(f"--token-file: {exc}") from exc
        elif token_dir is not None and not token_dir.is_dir():
            raise FleetUsageError(f"--token-dir {token_dir}: not a directory")

    def of(self, rig: str) -> str | None:
        """The rig's token, or None (then :meth:`problem` says why)."""
        if self._one is not None:
            return self._one
        found = self._lookup(rig)
        return found if isinstance(found, str) else None

    def problem(self, rig: str) -> str:
        found = self._lookup(rig)
        return "" if isinstance(found, str) else str(found)

    def _lookup(self, rig: str) -> Any:
        from hil.common.errors import ConfigError

        if rig not in self._cache:
            assert self._dir is not None
            try:
                self._cache[rig] = self._read(self._dir / f"{rig}.token")
            except ConfigError as exc:  # the message names the file, never the token
                self._cache[rig] = exc
        return self._cache[rig]


def discover(session: Any, chunks: Sequence[str], timeout_s: float) -> list[str]:
    """The rig ids whose liveliness token ``hil/<rig>/alive`` matches a selection, sorted.

    A liveliness query is answered from the router's (or peers') token table: it ends as soon as
    every node has answered, ``timeout_s`` at most.
    """
    found: set[str] = set()
    for chunk in chunks:
        for reply in session.liveliness().get(f"hil/{chunk}/alive", timeout=timeout_s):
            if reply.ok is None:
                continue
            parts = str(reply.ok.key_expr).split("/")
            if len(parts) == 3 and parts[0] == "hil" and _RIG_ID.fullmatch(parts[1]):
                found.add(parts[1])
    return sorted(found)


def _decode(reply: Any) -> dict[str, Any] | None:
    if reply.ok is None:
        return None
    try:
        value = json.loads(reply.ok.payload.to_bytes())
    except (ValueError, UnicodeDecodeError):
        return None
    return value if isinstance(value, dict) else None


def query_status(session: Any, rigs: Sequence[str], timeout_s: float) -> list[RigAnswer]:
    """Every rig's ``status`` (all queries in flight at once, ``timeout_s`` in all)."""
    pending = [(rig, session.get(f"hil/{rig}/status", timeout=timeout_s)) for rig in rigs]
    out = []
    for rig, receiver in pending:
        answers = [a for a in (_decode(r) for r in receiver) if a is not None and a.get("rig") == rig]
        if not answers:
            out.append(RigAnswer(rig, "no answer", f"no status within {timeout_s:g} s"))
            continue
        status = answers[0]
        fields = {"kind": "rig_kind", "mode": "mode", "learning": "learning", "uptime_s": "uptime_s"}
        reply = {name: status.get(key) for name, key in fields.items()}
        reply["tick"] = status.get("tick")
        out.append(RigAnswer(rig, "ok", reply=reply))
    return out


def send_command(
    session: Any, rigs: Sequence[str], cmd: str, on: bool | None, tokens: Tokens, timeout_s: float
) -> list[RigAnswer]:
    """Send each rig its signed ``cmd`` (all at once) and collect the answers within ``timeout_s``."""
    from hil.telemetry.command_auth import sign_command, verify_reply

    pending: list[tuple[str, str, dict[str, Any], Any]] = []
    out: dict[str, RigAnswer] = {}
    for rig in rigs:
        token = tokens.of(rig)
        if token is None:
            out[rig] = RigAnswer(rig, "refused", f"not sent: {tokens.problem(rig)}")
            continue
        body = sign_command(token, rig, cmd, on)
        receiver = session.get(f"hil/{rig}/cmd/{cmd}", payload=json.dumps(body), timeout=timeout_s)
        pending.append((rig, token, body, receiver))
    for rig, token, body, receiver in pending:
        answers = [a for a in (_decode(r) for r in receiver) if a is not None]
        trusted = [a for a in answers if verify_reply(token, body["nonce"], a)]
        if trusted:
            reply = {k: v for k, v in trusted[0].items() if k not in ("mac", "nonce")}
            ok = reply.pop("ok", True) is not False
            reason = str(reply.pop("reason", "")) if not ok or "reason" in reply else ""
            out[rig] = RigAnswer(rig, "ok" if ok else "refused", reason, reply)
        elif answers:
            # The rig's refusal of a bad signature is unsigned (it cannot know the sender's token).
            reasons = sorted({str(a.get("reason", "?")) for a in answers})
            out[rig] = RigAnswer(
                rig, "refused", f"{'; '.join(reasons)} (an answer not signed with this rig's token)"
            )
        else:
            out[rig] = RigAnswer(rig, "no answer", f"no answer within {timeout_s:g} s")
    return [out[rig] for rig in rigs]


def _line(answer: RigAnswer, width: int) -> str:
    r = answer.reply
    head = f"{answer.rig:<{width}}  {answer.state:<9}"
    if answer.state != "ok":
        return f"{head}  {answer.reason}"
    if "kind" in r:  # status
        uptime = r.get("uptime_s")
        up = f"{uptime:.0f} s" if isinstance(uptime, int | float) else "-"
        learning = "on" if r.get("learning") is True else "off" if r.get("learning") is False else "-"
        return (
            f"{head}  {r.get('kind') or '-':<8} {r.get('mode') or '-':<8} learning {learning:<3}  "
            f"up {up:>7}  tick {r.get('tick') if r.get('tick') is not None else '-'}"
        )
    tick, received = r.get("tick"), r.get("received_tick")
    after = (
        f" (query arrived after tick {received}: +{tick - received})"
        if isinstance(tick, int) and isinstance(received, int)
        else ""
    )
    extra = {k: v for k, v in r.items() if k not in ("command", "tick", "received_tick")}
    detail = " ".join(f"{k}={json.dumps(v)}" for k, v in extra.items())
    return f"{head}  tick {tick}{after}{'  ' + detail if detail else ''}".rstrip()


def report(cmd: str, answers: Sequence[RigAnswer], as_json: bool, elapsed_s: float) -> int:
    """Print the answers (lines, or one JSON object) and return the exit code."""
    bad = [a for a in answers if a.state != "ok"]
    if as_json:
        doc = {
            "command": cmd,
            "elapsed_s": round(elapsed_s, 3),
            "ok": not bad and bool(answers),
            "rigs": [a.to_dict() for a in answers],
        }
        print(json.dumps(doc, default=str))
    else:
        width = max((len(a.rig) for a in answers), default=3)
        for a in answers:
            print(_line(a, width))
    if not answers:
        print(f"hil fleet: {cmd}: no rig found", file=sys.stderr)
        return EXIT_ERROR
    if bad:
        groups: dict[str, list[str]] = {}
        for a in bad:
            groups.setdefault(a.state, []).append(a.rig)
        named = "; ".join(f"{state}: {', '.join(rigs)}" for state, rigs in groups.items())
        ok = len(answers) - len(bad)
        print(f"hil fleet: {cmd}: {ok} of {len(answers)} rigs ok; {named}", file=sys.stderr)
        return EXIT_ERROR
    return EXIT_OK


def run(args: argparse.Namespace) -> int:
    """``hil fleet ...``; returns the exit code (module docstring)."""
    import zenoh

    from hil.telemetry.zenoh_tools import tool_session_config

    cmd = args.fleet_command
    try:
        chunks, literal = selectors(args.rigs)
        _check_key_exprs(chunks)
        connect = args.connect or [DEFAULT_CONNECT]
        conf = tool_session_config(connect, mode=args.mode)
        tokens = None if cmd == "status" else Tokens(args.token_file, args.token_dir)
    except (FleetUsageError, ValueError) as exc:
        print(f"hil fleet: {exc}", file=sys.stderr)
        return EXIT_USAGE
    started = time.monotonic()
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        print(f"hil fleet: cannot open a {args.mode} session to {', '.join(connect)}: {exc}", file=sys.stderr)
        return EXIT_ERROR
    try:
        alive = discover(session, chunks, args.timeout)
        missing = [RigAnswer(r, "not alive", "no liveliness token") for r in literal if r not in alive]
        if cmd == "status":
            answers = query_status(session, alive, args.timeout)
        else:
            assert tokens is not None
            answers = send_command(session, alive, cmd, getattr(args, "on", None), tokens, args.timeout)
    finally:
        session.close()
    everything = sorted([*answers, *missing], key=lambda a: a.rig)
    return report(cmd, everything, args.json, time.monotonic() - started)
