"""The labeling page's security: its TLS, its token and the token's 0600 file, and the checks
every request passes.

HTTPS: off loopback the page is served over TLS only (the token and the labels cross the network).
Its certificate is ``tls_cert``/``tls_key`` (--tls-cert/--tls-key) when given, else the labeler's
own certificate in the bus's certs folder (``--certs DIR``: DIR/labeler/<id>.pem), which must name
the bound host (``pbrl certs issue DIR --role labeler --id ID --host ADDRESS``; for a wildcard bind,
some address besides its pbrl name). Without a usable certificate it refuses to start, unless
``insecure_http`` (--insecure-http) allows plain HTTP, with a warning. On loopback the page is plain
HTTP (a browser on the same host) unless ``tls_cert`` is given.

The token: binding to a non-loopback address without a token generates one. The token (given or
generated) is never printed: it is written to ``token_file`` (default ``./<labeler id>.token``),
created 0600 (an existing file is replaced by a new 0600 one), and the log names that file. Every
API request carries it in ``X-Pbrl-Token``; the page shell loads without it, so that it can ask
for one. A page bound to loopback answers only requests whose Host is loopback (DNS rebinding).
"""

from __future__ import annotations

import hmac
import ipaddress
import logging
import os
import secrets
import ssl
from dataclasses import dataclass
from email.message import Message
from http import HTTPStatus
from pathlib import Path

from pbrl.config import ConfigError

from labeler.config import LabelerConfig, is_loopback

log = logging.getLogger(__name__)

_WILDCARDS = ("0.0.0.0", "::", "")


@dataclass
class PageTLS:
    """The page's server-side TLS: the context and the host names its certificate carries."""

    context: ssl.SSLContext
    cert: Path
    names: list[str]   # the certificate's subjectAltName entries (IP addresses and DNS names)


def _cert_names(cert_file: Path) -> tuple[list[str], bool]:
    """(the SAN's IP addresses and DNS names, whether it may serve TLS: serverAuth or no EKU)."""
    from cryptography import x509
    from cryptography.x509.oid import ExtendedKeyUsageOID

    cert = x509.load_pem_x509_certificate(cert_file.read_bytes())
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        names = [*map(str, san.get_values_for_type(x509.IPAddress)), *san.get_values_for_type(x509.DNSName)]
    except x509.ExtensionNotFound:
        names = []
    try:
        usage = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        server = ExtendedKeyUsageOID.SERVER_AUTH in usage
    except x509.ExtensionNotFound:
        server = True
    return names, server


def _names_host(names: list[str], host: str) -> bool:
    try:
        want = ipaddress.ip_address(host)
    except ValueError:
        return host.lower().rstrip(".") in {n.lower().rstrip(".") for n in names}
    for name in names:
        try:
            if ipaddress.ip_address(name) == want:
                return True
        except ValueError:
            continue
    return False


def _dialable(names: list[str]) -> list[str]:
    """The names a browser can open the page by: not pbrl's own ``<id>.<role>.pbrl``."""
    return [n for n in names if not n.lower().endswith(".pbrl")]


def _load_tls(cert: Path, key: Path, what: str) -> ssl.SSLContext:
    for path in (cert, key):
        if not path.is_file():
            raise ConfigError(f"{what}: {path} is missing")
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    context.minimum_version = ssl.TLSVersion.TLSv1_2
    try:
        context.load_cert_chain(cert, key)
    except (ssl.SSLError, OSError, ValueError) as exc:
        raise ConfigError(f"{what}: cannot load certificate {cert} with key {key}: {exc}") from None
    return context


def page_tls(cfg: LabelerConfig, certs: str, labeler_id: str) -> PageTLS | None:
    """The page's TLS, or None for plain HTTP; ConfigError where off loopback has no usable
    certificate and ``insecure_http`` is not set. ``certs``: the bus's certs folder ("" if none)."""
    host = cfg.host
    wildcard = host in _WILDCARDS
    if cfg.tls_cert:
        cert, key = Path(cfg.tls_cert), Path(cfg.tls_key)
        context = _load_tls(cert, key, "--tls-cert/--tls-key")
        try:
            names, _ = _cert_names(cert)
        except ValueError:   # a chain or a form cryptography does not read: the SAN is not checked
            names = []
        if not wildcard and not _names_host(names, host):
            log.warning("the page's certificate %s does not name %s (it names %s): browsers opening "
                        "https://%s/ will warn", cert, host, ", ".join(names) or "nothing", host)
        return PageTLS(context, cert, names)
    if is_loopback(host):
        return None
    address = "ADDRESS" if wildcard else host
    plain_http = ("--insecure-http serves it over plain HTTP instead, where anyone on the network "
                  "can read the token and the labels")
    if certs:
        from pbrl.security.certs import cert_paths

        cert, key = cert_paths(certs, "labeler", labeler_id)
        issue = f"pbrl certs issue {certs} --role labeler --id {labeler_id} --host {address}"
        if not (cert.exists() and key.exists()):
            problem = f"the labeler's certificate {cert} is missing"
        else:
            try:
                names, server = _cert_names(cert)
            except ValueError as exc:
                raise ConfigError(f"certs {certs}: cannot read {cert}: {exc}") from None
            if wildcard:
                covered = bool(_dialable(names))
                problem = (f"the labeler's certificate {cert} names no address the page can be "
                           f"opened at (it names {', '.join(names) or 'nothing'})")
            else:
                covered = _names_host(names, host)
                problem = (f"the labeler's certificate {cert} does not name {host} "
                           f"(it names {', '.join(names) or 'nothing'})")
            if covered and server:
                return PageTLS(_load_tls(cert, key, f"certs {certs}"), cert, names)
            if covered:
                problem = f"the labeler's certificate {cert} is not for serving TLS (no serverAuth)"
        advice = (f"issue one that names the address annotators open the page at with `{issue}` "
                  f"(and restart the labeler), or give one with --tls-cert FILE --tls-key FILE")
        if not cfg.insecure_http:
            raise ConfigError(f"the labeling page on {host} (off loopback) is served over HTTPS, but "
                              f"{problem}: {advice}; {plain_http}")
        log.warning("INSECURE: the labeling page on %s is served over PLAIN HTTP (--insecure-http): "
                    "anyone on the network can read the token and the labels; %s: %s",
                    host, problem, advice)
        return None
    if not cfg.insecure_http:
        raise ConfigError(
            f"the labeling page on {host} (off loopback) is served over HTTPS, and no certificate "
            f"is given: pass --tls-cert FILE --tls-key FILE, or the run's certificates with --certs "
            f"DIR, where the labeler's certificate names the host (`pbrl certs issue DIR --role "
            f"labeler --id {labeler_id} --host {address}`); {plain_http}")
    log.warning("INSECURE: the labeling page on %s is served over PLAIN HTTP (--insecure-http): anyone "
                "on the network can read the token and the labels; give it a certificate with "
                "--tls-cert FILE --tls-key FILE or --certs DIR", host)
    return None


def shown_host(host: str, tls: PageTLS | None) -> str:
    """The host of the printed URL: for a wildcard bind over TLS, a name its certificate carries
    (loopback first, as for plain HTTP)."""
    if tls is None or host not in _WILDCARDS:
        return host
    names = _dialable(tls.names)
    for loop in ("127.0.0.1", "localhost", "::1"):
        if _names_host(names, loop):
            return loop
    return names[0] if names else host


def page_token(cfg: LabelerConfig) -> str:
    """The token API requests must carry: the one given, else a new one off loopback; "" for none."""
    if cfg.token or is_loopback(cfg.host):
        return cfg.token
    return secrets.token_urlsafe(18)


def write_token_file(path: str | Path, token: str) -> Path:
    """Write ``token`` to ``path`` readable by its owner only: a new file created 0600 that
    replaces any old one (whose mode is not trusted); returns the absolute path."""
    path = Path(path).absolute()
    if path.is_dir():
        raise ConfigError(f"token_file {path} is a folder: name a file")
    try:
        mode = path.stat().st_mode & 0o777
    except FileNotFoundError:
        mode = None
    except OSError as exc:
        raise ConfigError(f"token_file {path}: {exc.strerror}") from None
    if mode is not None and mode & 0o077:
        log.warning("token file %s was readable by others (mode %03o): replaced by a 0600 one", path, mode)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
    except OSError as exc:
        raise ConfigError(f"cannot write the token file {path}: {exc.strerror}; "
                          "set another one with --token-file FILE") from None
    try:
        with os.fdopen(fd, "w") as f:
            f.write(token + "\n")
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def request_refusal(headers: Message, loopback: bool, token: str,
                    api: bool) -> tuple[HTTPStatus, str] | None:
    """Why a request is refused, or None: on a page bound to loopback, a Host that is not loopback
    (DNS rebinding); on an API request (``api``) of a page with a token, a missing or wrong one."""
    if loopback:
        host = (headers.get("Host") or "").rsplit(":", 1)[0].strip("[]")
        if not is_loopback(host):
            return HTTPStatus.FORBIDDEN, f"Host {host!r} refused: open the page via 127.0.0.1"
    if api and token:
        given = headers.get("X-Pbrl-Token", "")
        if not given:
            return HTTPStatus.UNAUTHORIZED, "token required: enter the labeler's token"
        if not hmac.compare_digest(given.encode(), token.encode()):
            return HTTPStatus.FORBIDDEN, "wrong token"
    return None
