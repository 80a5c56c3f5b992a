"""A run's identities: a CA and one certificate per process, whose common name is ``ROLE/ID``.

    pbrl certs init runs/r1/certs                                  # ca.pem, ca-key.pem
    pbrl certs issue runs/r1/certs --role router --id router --host 10.0.0.1
    pbrl certs issue runs/r1/certs --role actor --id actor-0       # actor/actor-0.pem, -key.pem

The router's access control (pbrl.security.acl) tells roles apart by these common names, so every
process holds its own key: a stolen actor key lets its holder do what that actor may do, no more.
Keys are written 0600; the CA key signs new members, so keep it off the hosts.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import os
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from pbrl.config import ConfigError
from pbrl.bus.topics import check_name
from pbrl.roles import ROLES   # the roles a certificate can be issued for

CA_NAME = "pbrl run CA"
VALID_DAYS = 825


@dataclass(frozen=True)
class Identity:
    role: str
    id: str

    @property
    def common_name(self) -> str:
        return f"{self.role}/{self.id}"


def _key_out(key: ec.EllipticCurvePrivateKey, path: Path) -> None:
    data = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)


def _cert_out(cert: x509.Certificate, path: Path) -> None:
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def ca_path(certdir: str | Path) -> Path:
    return Path(certdir) / "ca.pem"


def cert_paths(certdir: str | Path, role: str, process_id: str) -> tuple[Path, Path]:
    """(certificate, private key) of ``role``/``process_id`` under ``certdir``."""
    folder = Path(certdir) / role
    return folder / f"{process_id}.pem", folder / f"{process_id}-key.pem"


def init(certdir: str | Path) -> Path:
    """Make the run's CA in ``certdir`` (kept if it is already there); returns ca.pem's path."""
    certdir = Path(certdir)
    certdir.mkdir(parents=True, exist_ok=True)
    os.chmod(certdir, 0o700)
    if ca_path(certdir).exists():
        return ca_path(certdir)
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, CA_NAME)])
    now = dt.datetime.now(dt.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=VALID_DAYS))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .sign(key, hashes.SHA256()))
    _key_out(key, certdir / "ca-key.pem")
    _cert_out(cert, ca_path(certdir))
    return ca_path(certdir)


def _load_ca(certdir: Path) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    try:
        cert = x509.load_pem_x509_certificate(ca_path(certdir).read_bytes())
        key = serialization.load_pem_private_key((certdir / "ca-key.pem").read_bytes(), None)
    except FileNotFoundError as exc:
        raise ConfigError(f"{certdir} holds no run CA ({exc.filename} is missing): "
                          f"make one with `pbrl certs init {certdir}`") from None
    return cert, key


def issue(certdir: str | Path, role: str, process_id: str, hosts: list[str] | tuple = ()) -> tuple[Path, Path]:
    """Issue ``role``/``process_id``'s certificate from the CA in ``certdir`` (kept if it is
    already there). ``hosts``: the names and addresses others dial it by (the router's)."""
    if role not in ROLES:
        raise ConfigError(f"role {role!r} is not one of {', '.join(ROLES)}")
    check_name("id", process_id)
    certdir = Path(certdir)
    cert_file, key_file = cert_paths(certdir, role, process_id)
    if cert_file.exists() and key_file.exists() and _names_cover(cert_file, hosts):
        return cert_file, key_file
    ca_cert, ca_key = _load_ca(certdir)
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.timezone.utc)
    sans: list[x509.GeneralName] = [x509.DNSName(f"{process_id}.{role}.pbrl")]
    for host in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            sans.append(x509.DNSName(host))
    usage = [ExtendedKeyUsageOID.CLIENT_AUTH]
    if role == "router" or hosts:
        usage.append(ExtendedKeyUsageOID.SERVER_AUTH)
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME,
                                                        Identity(role, process_id).common_name)]))
            .issuer_name(ca_cert.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=VALID_DAYS))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName(sans), critical=False)
            .add_extension(x509.ExtendedKeyUsage(usage), critical=False)
            .sign(ca_key, hashes.SHA256()))
    cert_file.parent.mkdir(parents=True, exist_ok=True)
    _key_out(key, key_file)
    _cert_out(cert, cert_file)
    return cert_file, key_file


def _names_cover(cert_file: Path, hosts) -> bool:
    if not hosts:
        return True
    cert = x509.load_pem_x509_certificate(cert_file.read_bytes())
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    have = {str(n) for n in san.get_values_for_type(x509.IPAddress)} | set(san.get_values_for_type(x509.DNSName))
    return set(map(str, hosts)) <= have


def issued(certdir: str | Path) -> list[Identity]:
    """Every identity with a certificate under ``certdir``, read from the certificates' names."""
    out = []
    for cert_file in sorted(Path(certdir).glob("*/*.pem")):
        if cert_file.name.endswith("-key.pem"):
            continue
        cert = x509.load_pem_x509_certificate(cert_file.read_bytes())
        names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
        role, _, process_id = (names[0].value if names else "").partition("/")
        if role in ROLES and process_id:
            out.append(Identity(role, process_id))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pbrl certs", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    p_init = sub.add_parser("init", help="make a run CA in DIR")
    p_init.add_argument("dir")
    p_issue = sub.add_parser("issue", help="issue ROLE/ID's certificate from DIR's CA")
    p_issue.add_argument("dir")
    p_issue.add_argument("--role", required=True, choices=tuple(ROLES))
    p_issue.add_argument("--id", required=True, help="the process id it runs as (--id of its role)")
    p_issue.add_argument("--host", action="append", default=[],
                         help="a name or address others dial it by (the router's), repeatable")
    p_list = sub.add_parser("list", help="the identities issued in DIR")
    p_list.add_argument("dir")
    args = p.parse_args(argv)
    if args.command == "init":
        print(f"run CA: {init(args.dir)} (keep {Path(args.dir) / 'ca-key.pem'} off the hosts)")
    elif args.command == "issue":
        cert_file, key_file = issue(args.dir, args.role, args.id, args.host)
        print(f"{args.role}/{args.id}: {cert_file}, {key_file}")
    else:
        for ident in issued(args.dir):
            print(ident.common_name)
    return 0
