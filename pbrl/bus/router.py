"""``pbrl router``: a zenoh router every other process of a run can connect to.

    pbrl router --listen tcp/127.0.0.1:7447
    pbrl router --acl runs/r1/certs --listen tls/0.0.0.0:7447    # per-role certificates + ACL

With ``--acl CERTDIR`` the router listens with its own certificate (CERTDIR/router/<id>.pem),
admits only clients holding a certificate from CERTDIR's CA, and lets each do what pbrl.security.acl's
table grants its role, by the certificate's common name ``ROLE/ID``; everything else is denied.
The identities are those issued in CERTDIR when the router starts: issue every certificate first.
"""

from __future__ import annotations

import argparse

from pbrl.bus.session import open_session
from pbrl.config import DEFAULT_ROUTER, ConfigError, add_bus_arguments, bus_config_from_args
from pbrl.process import StopSignal


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pbrl router", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_bus_arguments(p)
    p.add_argument("--acl", metavar="CERTDIR",
                   help="a pbrl certs folder: TLS with client certificates and the access control "
                        "of pbrl.security.acl for every identity issued there")
    p.add_argument("--id", default="router", help="the router's certificate id (default router)")
    p.add_argument("--run", default="*", help="with --acl: the run whose keys it grants (default any)")
    args = p.parse_args(argv)
    cfg = bus_config_from_args(args, mode="router", defaults={"listen": [DEFAULT_ROUTER], "connect": []})
    extra = {}
    if args.acl:
        from pbrl.security.acl import access_control_from

        if cfg.certs and cfg.certs != args.acl:
            raise ConfigError(f"--acl {args.acl} and certs {cfg.certs} name different folders")
        cfg.certs = args.acl
        acl = access_control_from(args.acl, args.run)
        if not acl["subjects"]:
            raise ConfigError(f"--acl {args.acl}: no certificate issued there: issue each role's "
                              f"with `pbrl certs issue {args.acl} --role ROLE --id ID`")
        extra["access_control"] = acl
    session = open_session(cfg, "router", args.id, extra)
    stop = StopSignal()
    detail = f" (access control: {len(extra['access_control']['subjects'])} identities)" if extra else ""
    print(f"pbrl router listening on {', '.join(cfg.listen) or '(nothing)'}{detail}", flush=True)
    while not stop.wait(0.2):
        pass
    session.close()
    return 0
