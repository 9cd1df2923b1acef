"""`gevbev keys init DIR | issue DIR --vehicle ID | show DIR`: the demo CA and vehicle keys."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

__all__ = ["add_keys"]


def _when(t: int) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(t))


def _describe(cert: object) -> str:
    from gevbev_core.trust.certificate import Certificate

    assert isinstance(cert, Certificate)
    return (
        f"{cert.kind.name.lower():<8}{cert.subject:<20}digest {cert.digest().hex()}  valid "
        f"{_when(cert.valid_from)} .. {_when(cert.valid_until)}  {len(cert.encode())} B"
    )


def _cmd_keys(args: argparse.Namespace) -> int:
    from gevbev_core.trust import keystore
    from gevbev_core.trust.errors import TrustError

    try:
        if args.action == "init":
            print(_describe(keystore.init_ca(args.dir, args.name, validity_s=args.days * 86400)))
        elif args.action == "issue":
            if not args.vehicle:
                raise TrustError("keys issue: name the vehicles: --vehicle ID [ID ...]")
            for vid in args.vehicle:
                cert = keystore.issue(args.dir, vid, validity_s=int(args.hours * 3600))
                print(_describe(cert))
        else:
            print(_describe(keystore.load_ca(args.dir)))
            for vid in keystore.vehicle_ids(args.dir):
                print(_describe(keystore.load_identity(args.dir, vid).certificate))
    except TrustError as exc:
        print(f"gevbev keys {args.action}: {exc}", file=sys.stderr)
        return 1
    return 0


def add_keys(p: argparse.ArgumentParser) -> None:
    p.description = (
        "init DIR: a new demo CA (ECDSA P-256) in DIR; issue DIR --vehicle ID: a "
        "vehicle key pair with a short-lived certificate signed by that CA; show DIR: the "
        "certificates in DIR. Nodes read DIR through their keys_dir parameter."
    )
    p.add_argument("action", choices=("init", "issue", "show"))
    p.add_argument("dir", type=Path, help="key store directory")
    p.add_argument("--vehicle", nargs="+", default=None, help="issue: vehicle id(s)")
    p.add_argument("--hours", type=float, default=7 * 24, help="issue: validity (default 1 week)")
    p.add_argument("--days", type=int, default=365, help="init: CA validity")
    p.add_argument("--name", default="gevbev demo CA", help="init: the CA's name")
    p.set_defaults(handler=_cmd_keys)
