"""Identities of a secure deployment: its CA, one certificate per service, and the Zenoh TLS settings.

Every process of a secure stack (``[services.tls]`` in the robot description) has its own X.509
certificate whose subject common name (CN) is its service name (``sim``, ``camera``, ``imu``,
``control``, ``winch``, ``teleop``, ``router``, ``monitor``, ...), all signed by the deployment's own CA.
Links are TLS with mutual authentication (zenoh ``transport/link/tls``: both ends present a certificate
and verify the other's against the CA), and the access-control rules of
``configs/zenoh/secure/acl.json5`` grant rights by CN.

Generating (the ``openssl`` command; OpenSSL 3.0 tested)::

    python -m services.certs DIR                        # CA + the default identities
    python -m services.certs DIR --names experiment     # one more identity from the same CA
    python -m services.certs DIR --ip 192.168.10.2 --dns pi.local

writes ``DIR/ca.pem`` (CA certificate), ``DIR/ca.key`` (CA private key: keep it off the robot once every
certificate is made), ``DIR/<name>.pem`` and ``DIR/<name>.key`` (mode 0600). An existing CA in DIR is
reused, existing identities are kept unless ``--force``. Keys are ECDSA P-256; certificates carry
``subjectAltName`` IP:127.0.0.1, DNS:localhost plus the ``--ip``/``--dns`` given, extended key usage
serverAuth and clientAuth (every peer both listens and connects), and are valid ``--days`` days.

Name checking: a peer that connects verifies the listener's certificate against the CA; it also checks
the locator's address against the certificate's SAN only when ``verify_name_on_connect`` is true, which
:func:`tls_overrides` sets unless ``[services.tls].verify_name = false`` (so every address a service
listens on must be in its certificate: ``--ip``). Files are written with umask 077 (keys stay private
from the first byte); certificates are then made world-readable.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from stack.errors import ConfigError

__all__ = ["DEFAULT_NAMES", "CA_CN", "openssl_available", "make_ca", "make_identity", "make_certs",
           "secure_endpoint", "load_acl", "tls_overrides", "secure_plan", "main"]

DEFAULT_NAMES = ("sim", "camera", "imu", "control", "winch", "teleop", "router", "monitor", "launcher",
                 "experiment")
"""Identities made by default: the services, the router, and the outside tools that open a session with
``zenoh_config_for(robot, <name>)`` (monitor, also used by calibrate; launcher; experiment)."""

CA_CN = "cdpr-stack deployment CA"
DAYS = 825
"""Default validity of the service certificates (days)."""


def openssl_available() -> bool:
    """Whether the ``openssl`` command is on PATH."""
    return shutil.which("openssl") is not None


def _openssl(*args: str) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise ConfigError("<certs>", "openssl", "the openssl command on PATH")
    # umask 077 in a shell of its own: the keys are private from their first byte (no preexec_fn: the
    # caller may have threads, e.g. a zenoh session)
    r = subprocess.run(["/bin/sh", "-c", 'umask 077 && exec "$0" "$@"', exe, *args], capture_output=True,
                       text=True)
    if r.returncode != 0:
        raise ConfigError("<certs>", f"openssl {args[0]}", f"success ({r.stderr.strip()[-400:]})")


def _check_name(name: str) -> str:
    if not name or not all(c.isalnum() or c in "-_" for c in name):
        raise ConfigError("<certs>", "name", f"an identity of [A-Za-z0-9_-], got {name!r}")
    return name


def make_ca(directory: str | Path, cn: str = CA_CN, days: int = 3650) -> Path:
    """A self-signed ECDSA P-256 CA in ``directory`` (``ca.pem``, ``ca.key``); kept if it exists.

    Returns
    -------
    Path
        ``directory/ca.pem``.
    """
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    pem, key = d / "ca.pem", d / "ca.key"
    if pem.exists() and key.exists():
        return pem
    if pem.exists():
        raise ConfigError(str(pem), "ca.key", "the CA's private key next to its certificate (to sign new "
                                              "identities; a new CA would invalidate every certificate)")
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", str(key), "-out", str(pem), "-days", str(days), "-subj", f"/CN={cn}",
             "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    os.chmod(pem, 0o644)
    return pem


def make_identity(directory: str | Path, name: str, ips=("127.0.0.1",), dns=("localhost",),
                  days: int = DAYS, ca_dir: str | Path | None = None) -> tuple[Path, Path]:
    """``directory/<name>.pem`` and ``.key``: CN ``name``, signed by the CA in ``ca_dir`` (default: same).

    Returns
    -------
    (Path, Path)
        Certificate and private key.
    """
    d = Path(directory)
    ca = Path(ca_dir) if ca_dir is not None else d
    name = _check_name(name)
    cert, key = d / f"{name}.pem", d / f"{name}.key"
    san = ",".join([f"IP:{ip}" for ip in ips] + [f"DNS:{n}" for n in dns])
    with tempfile.TemporaryDirectory() as tmp:
        csr, ext = Path(tmp) / "req.csr", Path(tmp) / "ext.cnf"
        ext.write_text("basicConstraints=critical,CA:FALSE\n"
                       "keyUsage=critical,digitalSignature\n"
                       "extendedKeyUsage=serverAuth,clientAuth\n"
                       + (f"subjectAltName={san}\n" if san else ""))
        _openssl("req", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
                 "-keyout", str(key), "-out", str(csr), "-subj", f"/CN={name}")
        _openssl("x509", "-req", "-in", str(csr), "-CA", str(ca / "ca.pem"), "-CAkey", str(ca / "ca.key"),
                 "-set_serial", "0x" + secrets.token_hex(16), "-days", str(days), "-sha256",
                 "-extfile", str(ext), "-out", str(cert))
    os.chmod(cert, 0o644)
    return cert, key


def make_certs(directory: str | Path, names=DEFAULT_NAMES, ips=(), dns=(), days: int = DAYS,
               force: bool = False) -> dict[str, tuple[Path, Path]]:
    """The CA (if missing) and one identity per name (kept if present unless ``force``).

    ``ips``/``dns`` are added to 127.0.0.1/localhost in every certificate's subjectAltName.
    """
    d = Path(directory)
    out = {}
    for name in names:
        cert, key = d / f"{_check_name(name)}.pem", d / f"{name}.key"
        if force or not (cert.exists() and key.exists()):
            make_ca(d)
            make_identity(d, name, ips=("127.0.0.1", *ips), dns=("localhost", *dns), days=days)
        out[name] = (cert, key)
    return out


# --------------------------------------------------------------------------------------------------
# Zenoh settings of one identity
# --------------------------------------------------------------------------------------------------


def secure_endpoint(endpoint: str, where: str = "<services.endpoints>") -> str:
    """``tcp/ADDR:PORT`` -> ``tls/ADDR:PORT`` (``tls/`` locators are kept).

    Raises
    ------
    ConfigError
        Any other protocol (udp, quic, unixsock-stream, ...): the secure plan is TLS only.
    """
    proto, sep, rest = str(endpoint).partition("/")
    if not sep or proto not in ("tcp", "tls"):
        raise ConfigError(where, "endpoint", f"a tcp/ or tls/ locator with [services.tls], got {endpoint!r}")
    return f"tls/{rest}"


def load_acl(path: str | Path) -> dict:
    """The ``access_control`` table of a zenoh JSON5 file (parsed by zenoh itself), as a dict."""
    import zenoh

    try:
        cfg = zenoh.Config.from_file(str(path))
        acl = json.loads(str(cfg)).get("access_control")
    except Exception as exc:  # zenoh.ZError, IO errors, a config zenoh prints in another form
        raise ConfigError(str(path), "<file>", f"a readable zenoh JSON5 file ({exc})") from None
    if not acl or not acl.get("enabled"):
        raise ConfigError(str(path), "access_control.enabled", "true (a secure plan without rules is not one)")
    return acl


def tls_overrides(robot, identity: str) -> dict:
    """The zenoh config entries of ``identity`` under the robot's ``[services.tls]`` table.

    Keys (zenoh 1.x ``transport/link/tls``): ``root_ca_certificate`` (``certs_dir/ca.pem``),
    ``listen_certificate``/``listen_private_key`` and ``connect_certificate``/``connect_private_key``
    (``certs_dir/<identity>.pem``/``.key``: the same identity whether the process accepted or opened the
    link), ``enable_mtls`` (the listener demands and verifies the client's certificate),
    ``verify_name_on_connect`` (the connecting end checks the locator's address against the listener's
    subjectAltName); ``transport/link/protocols`` ``["tls"]`` (no plain link is opened or accepted), and
    ``access_control`` from the ``acl`` file. ``{}`` without ``[services.tls]``.

    Raises
    ------
    ConfigError
        A missing certificate, key or CA file (named), or an unreadable ACL file.
    """
    svc = robot.config.get("services") or {}
    tls = svc.get("tls")
    if not tls:
        return {}
    base = Path(robot.source).resolve().parent
    certs = base / tls["certs_dir"]
    acl_path = base / tls.get("acl", "zenoh/secure/acl.json5")
    files = {"ca": certs / "ca.pem", "cert": certs / f"{_check_name(identity)}.pem",
             "key": certs / f"{identity}.key"}
    for what, f in files.items():
        if not f.is_file():
            raise ConfigError(robot.source, "services.tls.certs_dir",
                              f"a directory with {f.name} (missing {f}; make it with "
                              f"`python -m services.certs {certs} --names {identity}`)")
    return {
        "transport/link/tls/root_ca_certificate": str(files["ca"]),
        "transport/link/tls/listen_certificate": str(files["cert"]),
        "transport/link/tls/listen_private_key": str(files["key"]),
        "transport/link/tls/connect_certificate": str(files["cert"]),
        "transport/link/tls/connect_private_key": str(files["key"]),
        "transport/link/tls/enable_mtls": True,
        "transport/link/tls/verify_name_on_connect": bool(tls.get("verify_name", True)),
        "transport/link/protocols": ["tls"],
        "access_control": load_acl(acl_path),
    }


def secure_plan(robot, identity: str, listen, connect) -> tuple[list[str], list[str], dict]:
    """``(listen, connect, overrides)`` of one session: unchanged and ``{}`` without ``[services.tls]``,
    else every locator ``tls/`` and :func:`tls_overrides` of ``identity``."""
    listen, connect = list(listen), list(connect)
    if not (robot.config.get("services") or {}).get("tls"):
        return listen, connect, {}
    where = f"{robot.source}: services"
    return ([secure_endpoint(e, where) for e in listen], [secure_endpoint(e, where) for e in connect],
            tls_overrides(robot, identity))


# --------------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.certs",
                                description="Make a deployment CA and one certificate per identity (openssl).")
    p.add_argument("directory", help="where ca.pem, ca.key, <name>.pem and <name>.key go")
    p.add_argument("--names", nargs="+", default=list(DEFAULT_NAMES),
                   help=f"identities (certificate CNs); default: {' '.join(DEFAULT_NAMES)}")
    p.add_argument("--ip", action="append", default=[], help="another subjectAltName address (repeatable)")
    p.add_argument("--dns", action="append", default=[], help="another subjectAltName host name (repeatable)")
    p.add_argument("--days", type=int, default=DAYS, help=f"validity of the certificates (default {DAYS})")
    p.add_argument("--force", action="store_true", help="remake existing identities (the CA is kept)")
    args = p.parse_args(argv)
    try:
        made = make_certs(args.directory, args.names, args.ip, args.dns, args.days, args.force)
    except ConfigError as e:
        print(f"services.certs: {e}", file=sys.stderr)
        return 2
    d = Path(args.directory)
    print(f"CA {d / 'ca.pem'}; identities: {', '.join(made)}")
    print(f"keep {d / 'ca.key'} off the robot once every certificate is made")
    return 0


if __name__ == "__main__":
    sys.exit(main())
