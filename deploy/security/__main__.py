"""``python -m deploy.security``: fill the security templates and write user dictionaries.

    python -m deploy.security render router-mtls-acl.json5 --out router.json5 LISTEN=... BOX=...
    python -m deploy.security users --out users.txt pi laptop instructor phone-cam0 ...
    python -m deploy.security render peer-usrpwd-pi.json5 --out pi.json5 --dictionary users.txt \\
        CONNECT=tcp/192.168.1.10:7447 USER=pi
    python -m deploy.security placeholders router-mtls-acl.json5

See deploy/security/README.md for the whole set-up.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from deploy.security import TEMPLATES, new_password, placeholders, render, write_dictionary
from portcas.errors import ConfigError, read_text


def _values(items: list[str]) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.isupper():
            raise ConfigError(
                f"{item!r}: expected NAME=VALUE with an upper-case NAME, e.g. BOX=box1"
            )
        out[name] = value
    return out


def read_dictionary(path: Path) -> dict[str, str]:
    """``user:password`` lines -> {user: password}."""
    lines = read_text(path, "the --dictionary").splitlines()
    return dict(line.split(":", 1) for line in lines if ":" in line)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m deploy.security", description=__doc__.split("\n")[0]
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("render", help="fill one template's ${NAME} placeholders")
    r.add_argument("template", choices=TEMPLATES)
    r.add_argument("--out", type=Path, required=True, metavar="FILE", help="config file to write")
    r.add_argument(
        "--dictionary",
        type=Path,
        metavar="FILE",
        help="take PASSWORD from this user dictionary (the entry of USER)",
    )
    r.add_argument("values", nargs="*", metavar="NAME=VALUE")
    u = sub.add_parser("users", help="write a user/password dictionary with random passwords")
    u.add_argument("--out", type=Path, required=True, metavar="FILE", help="dictionary (mode 0600)")
    u.add_argument("names", nargs="+", metavar="USER")
    ph = sub.add_parser("placeholders", help="list the placeholders a template needs")
    ph.add_argument("template", choices=TEMPLATES)
    # NAME=VALUE pairs may come after the options too (argparse leaves those over)
    args, extra = p.parse_known_args(argv)
    if extra and args.cmd != "render":
        p.error(f"unrecognized arguments: {' '.join(extra)}")
    try:
        if args.cmd == "render":
            values = _values([*args.values, *extra])
            if args.dictionary is not None:
                users = read_dictionary(args.dictionary)
                user = values.get("USER", "")
                if user not in users:
                    raise ConfigError(
                        f"user {user!r} is not in {args.dictionary}; add it with users"
                    )
                values["PASSWORD"] = users[user]
            render(args.template, args.out, **values)
            print(f"wrote {args.out}", file=sys.stderr)
        elif args.cmd == "users":
            existing = read_dictionary(args.out) if args.out.exists() else {}
            users = {**existing, **{n: existing.get(n) or new_password() for n in args.names}}
            write_dictionary(args.out, users)
            print(f"wrote {args.out} ({len(users)} users)", file=sys.stderr)
        else:
            print("\n".join(sorted(placeholders(args.template))))
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
