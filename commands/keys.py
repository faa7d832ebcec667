"""``gmmbo keys list | add | revoke``: the API keys of a service's owners, on its database.

Runs where the service runs (the ``service`` extra), on the service's database
(``--database-url``, else ``$GMMBO_DATABASE_URL``, else ``./gmmbo.db``), and changes what
every replica sees at once: the service looks each request's key up there.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from gmmbo.commands.cli import missing_extra

if TYPE_CHECKING:
    from gmmbo.service.storage import ApiKeyRecord, SQLStorage

DESCRIPTION = """\
Add, list and revoke API keys on the service's database. An owner is an id its studies are
stored with; keys are attached to owners, so a key is rotated without losing its studies:
add a key to the owner (`add --owner ID`), move the clients to it, then revoke the old one
(`revoke KEY_ID`); a revoked key gets 401 at once, on every replica. Keys of GMMBO_API_KEYS
are listed too (label `GMMBO_API_KEYS #n`), each with the owner its studies already have.
A key is printed once, when it is added: only its SHA-256 is stored."""

EPILOG = """\
examples:
  gmmbo keys list
  gmmbo keys add --label "robot lab"                 # a new owner and its first key
  gmmbo keys add --owner 3f2a...c1 --label rotated   # another key of that owner
  gmmbo keys revoke 9b1e...07                        # the old key: 401 from now on
  gmmbo keys --database-url postgresql://gmmbo@db/gmmbo list --json

exit status: 0, 1 if the database refused (no such key or owner, unreachable), 2 for bad
usage."""

PROG = "gmmbo keys"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options and subcommands of ``gmmbo keys`` to ``parser``."""
    parser.add_argument(
        "--database-url",
        default=None,
        help="the service's database (default: $GMMBO_DATABASE_URL, else sqlite:///./gmmbo.db)",
    )
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    listing = actions.add_parser("list", help="every key, oldest first, revoked ones too")
    listing.add_argument("--owner", default=None, help="only this owner's keys")
    listing.add_argument("--json", action="store_true", help="print JSON")
    listing.set_defaults(_action=_list)
    add = actions.add_parser("add", help="add a key (printed once) to an owner, or a new owner")
    add.add_argument("--owner", default=None, help="an owner that has keys (default: a new owner)")
    add.add_argument("--label", default=None, help="whose key it is, in words")
    add.add_argument("--json", action="store_true", help="print JSON")
    add.set_defaults(_action=_add)
    revoke = actions.add_parser("revoke", help="revoke a key: 401 from now on")
    revoke.add_argument("key_id", metavar="KEY_ID", help="the key's id (from `list`)")
    revoke.add_argument("--json", action="store_true", help="print JSON")
    revoke.set_defaults(_action=_revoke)


class KeyCommandError(Exception):
    """What ``gmmbo keys`` cannot do, in one line."""


def run(args: argparse.Namespace) -> int:
    """Run ``gmmbo keys ACTION``; returns the exit status."""
    try:
        from gmmbo.service.api.keys import import_configured_keys
        from gmmbo.service.errors import GmmboError
        from gmmbo.service.settings import Settings
        from gmmbo.service.storage import SQLStorage
    except ImportError as exc:
        print(f"{PROG}: {missing_extra('service', exc)}", file=sys.stderr)
        return 2
    from pydantic import ValidationError

    action: Callable[[SQLStorage, argparse.Namespace], None] = args._action
    try:
        overrides = {"database_url": args.database_url} if args.database_url else {}
        settings = Settings(**overrides)
        with SQLStorage.from_settings(settings) as storage:
            storage.upgrade_schema()
            import_configured_keys(storage, settings)  # so that they are listed too
            action(storage, args)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
        print(f"{PROG}: {problems}", file=sys.stderr)
        return 2
    except (GmmboError, KeyCommandError) as exc:
        print(f"{PROG} {args.action}: {exc}", file=sys.stderr)
        return 1
    return 0


def _as_json(record: ApiKeyRecord) -> dict[str, Any]:
    return {
        "id": record.id,
        "owner": record.owner,
        "label": record.label,
        "created_at": record.created_at.isoformat(),
        "revoked_at": record.revoked_at.isoformat() if record.revoked_at else None,
    }


def _line(record: ApiKeyRecord) -> str:
    state = f"revoked {record.revoked_at:%Y-%m-%d %H:%M}" if record.revoked_at else "valid"
    label = f"  {record.label}" if record.label else ""
    return f"{record.id}  owner {record.owner}  {state}{label}"


def _list(storage: SQLStorage, args: argparse.Namespace) -> None:
    keys = storage.list_api_keys(args.owner)
    if args.json:
        print(json.dumps([_as_json(k) for k in keys], indent=2))
    elif not keys:
        print("no API keys: the service runs without authentication (`gmmbo keys add`)")
    for key in keys if not args.json else ():
        print(_line(key))


def _add(storage: SQLStorage, args: argparse.Namespace) -> None:
    from gmmbo.service.api.keys import key_digest, new_key, new_owner

    had_keys = bool(storage.list_api_keys())
    if args.owner is not None and not storage.list_api_keys(args.owner):
        raise KeyCommandError(
            f"no owner {args.owner!r} has keys (see `gmmbo keys list`); leave --owner out "
            "for a new owner"
        )
    secret = new_key()
    record = storage.add_api_key(args.owner or new_owner(), key_digest(secret), label=args.label)
    if args.json:
        print(json.dumps({**_as_json(record), "key": secret}, indent=2))
        return
    print(f"added {_line(record)}")
    print(f"key (shown once, only its SHA-256 is stored): {secret}")
    if not had_keys:
        print(
            "the database had no keys: a service running without them now needs keys from "
            "its next start",
            file=sys.stderr,
        )


def _revoke(storage: SQLStorage, args: argparse.Namespace) -> None:
    record = storage.revoke_api_key(args.key_id)
    left = [k for k in storage.list_api_keys(record.owner) if k.revoked_at is None]
    if args.json:
        print(json.dumps(_as_json(record), indent=2))
    else:
        print(f"revoked {_line(record)}")
    if not left:
        print(
            f"owner {record.owner} has no valid key left: its studies stay, reachable by "
            f"none until `gmmbo keys add --owner {record.owner}`",
            file=sys.stderr,
        )
