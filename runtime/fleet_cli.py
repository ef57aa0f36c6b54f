"""``swarm-fleet``: credentials and access control of a deployed fleet.

    swarm-fleet init FLEET.toml --out DIR [--auth mtls|password] [--install-dir /etc/pheronet] [--force]
    swarm-fleet rotate FLEET.toml --out DIR ID [--install-dir /etc/pheronet]
                                                            # re-issue one identity
    swarm-fleet acl FLEET.toml [--auth mtls|password]       # print the ACL (JSON) only

Errors are one line on stderr with exit code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from protocol.config import ConfigError
from runtime.fleet import load_fleet
from runtime.fleet_init import credentials_auth, init_fleet


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="swarm-fleet", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    init = sub.add_parser("init", help="generate the CA, per-process credentials, Zenoh configs and ACL")
    init.add_argument("fleet", type=Path, help="fleet file (TOML or JSON)")
    init.add_argument("--out", type=Path, required=True, help="output directory (created; 0700)")
    init.add_argument("--auth", choices=["mtls", "password"], default="mtls")
    init.add_argument("--install-dir", type=Path,
                      help="where each process's files will sit on its machine, e.g. /etc/pheronet "
                           "(default: the generated DIR/<id>)")
    init.add_argument("--force", action="store_true",
                      help="replace existing credentials, starting over with a new CA")
    rotate = sub.add_parser("rotate", help="re-issue one identity (new key and certificate, or "
                                           "password) and refuse its old one at every node")
    rotate.add_argument("fleet", type=Path, help="the fleet file init was run with")
    rotate.add_argument("--out", type=Path, required=True, help="the credentials directory of init")
    rotate.add_argument("id", help="the robot, node, runner or operator to re-issue")
    rotate.add_argument("--install-dir", type=Path, help="as for init")
    acl = sub.add_parser("acl", help="print the access-control list of a fleet file")
    acl.add_argument("fleet", type=Path)
    acl.add_argument("--auth", choices=["mtls", "password"], default="mtls")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        fleet = load_fleet(args.fleet)
        if args.command == "acl":
            fleet.check_auth(args.auth)
            doc = fleet.acl(args.auth)
            print(json.dumps(doc, indent=2))
            return 0
        if args.install_dir is not None and not args.install_dir.is_absolute():
            raise ConfigError(f"--install-dir {args.install_dir}: give an absolute path")
        if args.command == "rotate":
            report = init_fleet(fleet, args.out, auth=credentials_auth(args.out),
                                install_dir=args.install_dir, rotate=args.id)
            print(report.rotation_steps())
            return 0
        report = init_fleet(fleet, args.out, auth=args.auth, force=args.force,
                            install_dir=args.install_dir)
    except ConfigError as exc:
        print(f"swarm-fleet: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"swarm-fleet: {exc.filename or ''}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    print(report.summary())
    print(f"copy {report.out}/<id>/* to /etc/pheronet/ on each machine; keep {report.out}/ca/ offline")
    return 0


if __name__ == "__main__":
    sys.exit(main())
