"""`cell pendant-user ...`: the teach pendant's operator logins (password file of
``config/pendant.yaml`` ``login.users_file``, hashed with scrypt; ``cell/pendant/users.py``)."""

from __future__ import annotations

import sys
from cell.config import CELL_YAML
from cell.configs import load_all


def _settings(args):
    from cell.pendant.config import load_pendant_config

    return load_pendant_config(args.config or load_all(CELL_YAML).cell.files.pendant)


def _file(args) -> str:
    return args.file or _settings(args).login.users_file


def _read_password(args) -> str:
    if args.password_stdin:
        pw = sys.stdin.readline().rstrip("\r\n")
    else:
        import getpass

        pw = getpass.getpass(f"password for {args.name}: ")
        if getpass.getpass("again: ") != pw:
            from cell.pendant.errors import UserFileError

            raise UserFileError("the two passwords differ")
    return pw


def _add(args) -> int:
    from cell.pendant.users import add_user

    login = _settings(args).login
    path = _file(args)
    replaced = add_user(path, args.name, _read_password(args), login)
    print(f"pendant user '{args.name}' {'replaced' if replaced else 'added'} in {path}")
    return 0


def _remove(args) -> int:
    from cell.pendant.users import remove_user

    path = _file(args)
    if not remove_user(path, args.name):
        print(f"no pendant user '{args.name}' in {path}", file=sys.stderr)
        return 1
    print(f"pendant user '{args.name}' removed from {path}")
    return 0


def _list(args) -> int:
    from cell.pendant.users import read_users

    for name in sorted(read_users(_file(args))):
        print(name)
    return 0


def add_parser(sub) -> None:
    """Register ``cell pendant-user {add,remove,list}``."""
    p = sub.add_parser("pendant-user", help="manage the teach pendant's operator logins")
    s = p.add_subparsers(dest="action", required=True)
    for name, fn, what in (("add", _add, "create or replace an operator (asks for the password)"),
                           ("remove", _remove, "remove an operator"), ("list", _list, "list the operators")):
        q = s.add_parser(name, help=what)
        if name != "list":
            q.add_argument("name")
        if name == "add":
            q.add_argument("--password-stdin", action="store_true",
                           help="read the password from the first line of stdin (scripts)")
        q.add_argument("--config", help="pendant settings (default: files.pendant of config/cell.yaml)")
        q.add_argument("--file", help="password file (default: login.users_file of the settings)")
        q.set_defaults(func=fn)
