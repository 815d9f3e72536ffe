"""``hil command RIG CMD``: send one signed remote command over Zenoh and check who answered.

The command is signed with the rig's token (:mod:`hil.telemetry.command_auth`); the answer is trusted only if
it carries the daemon's MAC over the request's nonce. Exit codes: 0 applied, 1 refused by the
daemon (its reason printed), 2 a usage or token problem, 3 no answer, 4 an answer that is not the
daemon's (an impostor on the router, or a token mismatch).
"""

from __future__ import annotations

import argparse
import json
import sys

COMMANDS = ("estop", "clear", "learning", "crush")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("rig", help="rig id, as in hil/<rig>/...")
    parser.add_argument("cmd", choices=COMMANDS)
    on = parser.add_mutually_exclusive_group()
    on.add_argument("--on", dest="on", action="store_true", default=None, help="learning/crush: on")
    on.add_argument("--off", dest="on", action="store_false", help="learning/crush: off")
    parser.add_argument("--token-file", required=True, help="the rig's 0600 token file")
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                        help="Zenoh endpoint of the router or the daemon (repeatable)")  # fmt: skip
    parser.add_argument("--mode", default="client", choices=("client", "peer"))
    parser.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the answer")


def run(args: argparse.Namespace) -> int:
    import zenoh

    from hil.common.errors import ConfigError
    from hil.telemetry.command_auth import sign_command, verify_reply
    from hil.telemetry.publisher import read_token
    from hil.telemetry.zenoh_tools import tool_session_config

    try:
        token = read_token(args.token_file)
        conf = tool_session_config(args.connect, mode=args.mode)
    except (ConfigError, ValueError) as exc:
        print(f"hil command: {exc}", file=sys.stderr)
        return 2
    body = sign_command(token, args.rig, args.cmd, args.on)
    session = zenoh.open(conf)
    try:
        replies = list(
            session.get(f"hil/{args.rig}/cmd/{args.cmd}", payload=json.dumps(body), timeout=args.timeout)
        )
    finally:
        session.close()
    answers = []
    for reply in replies:
        if reply.ok is None:
            continue
        try:
            answers.append(json.loads(reply.ok.payload.to_bytes()))
        except (ValueError, UnicodeDecodeError):
            answers.append({})
    trusted = [a for a in answers if isinstance(a, dict) and verify_reply(token, body["nonce"], a)]
    if not answers:
        print(f"hil command: no answer from hil/{args.rig} within {args.timeout:g} s", file=sys.stderr)
        return 3
    if not trusted:
        print(
            f"hil command: {len(answers)} answer(s), none signed by the rig's token: an impostor on the "
            "router, or another token",
            file=sys.stderr,
        )
        return 4
    answer = {k: v for k, v in trusted[0].items() if k not in ("mac", "nonce")}
    print(json.dumps(answer))
    if len(answers) > len(trusted):
        print(
            f"hil command: warning: {len(answers) - len(trusted)} unsigned answer(s) ignored", file=sys.stderr
        )
    return 0 if answer.get("ok", True) is not False else 1
