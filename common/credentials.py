"""A run's credentials: one Zenoh user and password per role instance, in files only their owner
can read, the router's user dictionary and access control (common/access.py), and optionally a
run CA with TLS certificates for mutual TLS.

A role's credentials file is JSON, mode 0600::

    {"user": "agent.3@RUN", "password": "...",
     "tls": {"root_ca": "ca.pem", "cert": "agent.3.pem", "key": "agent.3.key"}}   # optional

(relative paths are relative to the file's folder). A process gets only the file's *path* on its
command line (``--credentials``); the password is never in an argument or the environment.
:func:`load_credentials` refuses a file that its group or others may read.

The router's side is a JSON map of Zenoh config paths to values (:func:`router_security`): the
user dictionary file (``user:password`` lines, 0600), ``access_control``, and for TLS the
listen certificate and the CA its clients' certificates must come from.

    python -m platoon.common.credentials --run RUN --agents 25 --out DIR [--tls --host router]

writes every file of a run into DIR (created 0700): ``<role>.json`` per role (``agent.3.json``),
``users.txt``, ``router-security.json`` for the embedded router and ``zenohd.json5``, a complete
configuration for the ``eclipse/zenoh`` router of compose.yaml (docs/DISTRIBUTED.md, "Security").
With ``--tls`` it first makes a run CA (``ca.pem``; its key ``ca.key``) and a certificate per role
and for the router (common name ``--host``) with the ``openssl`` command.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import stat
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from platoon.common import access, keys
from platoon.common.sizes import MAX_PAYLOAD

PASSWORD_BYTES = 24  # secrets.token_urlsafe: 32 characters
CERT_DAYS = 30  # validity of a run's certificates


class CredentialsError(ValueError):
    """A credentials file that is missing, malformed or readable by others."""


@dataclass(frozen=True, slots=True)
class Tls:
    """Paths of a TLS identity: the CA that signs the peer's certificate, ours and its key."""

    root_ca: str
    cert: str
    key: str


@dataclass(frozen=True, slots=True)
class Credentials:
    """A Zenoh user, its password, and optionally a TLS identity (mutual TLS)."""

    user: str
    password: str
    tls: Tls | None = None

    def __repr__(self) -> str:  # never print a password
        return f"Credentials(user={self.user!r}, tls={self.tls is not None})"


def role_file(role: str) -> str:
    """The file name of a role's credentials: ``agent/3`` -> ``agent.3.json``."""
    return keys.check_role(role).replace("/", ".") + ".json"


def write_private(path: Path, text: str) -> Path:
    """Write text to a new file created with mode 0600 (never world-readable, not even
    briefly); replaces an existing file."""
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
    return path


def private_dir(path: Path) -> Path:
    """Create (or tighten) a folder only its owner can enter: mode 0700."""
    path.mkdir(parents=True, exist_ok=True)
    path.chmod(0o700)
    return path


def check_private(path: Path) -> None:
    """CredentialsError if path is not a regular file or its group or others may read it."""
    try:
        st = path.stat()
    except OSError as exc:
        raise CredentialsError(f"cannot read credentials file {path}: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise CredentialsError(f"credentials file {path} is not a regular file")
    if st.st_mode & 0o077:
        raise CredentialsError(
            f"credentials file {path} has mode {stat.S_IMODE(st.st_mode):o}: "
            "others may read it (chmod 600)"
        )


def _read_private_json(p: Path, what: str) -> Any:
    """The JSON of a file only its owner may read (:func:`check_private`); CredentialsError."""
    check_private(p)
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise CredentialsError(f"{what} {p}: not JSON ({exc})") from None


def load_credentials(path: str | os.PathLike[str]) -> Credentials:
    """The credentials of a file written by :func:`save_credentials` (or by hand); TLS paths
    relative to the file's folder are made absolute. CredentialsError with the reason."""
    p = Path(path)
    data = _read_private_json(p, "credentials file")
    if not isinstance(data, dict) or not {"user", "password"} <= set(data):
        raise CredentialsError(f'credentials file {p}: needs "user" and "password"')
    user, password, tls = data["user"], data["password"], data.get("tls")
    if not (isinstance(user, str) and user and isinstance(password, str) and password):
        raise CredentialsError(f"credentials file {p}: user and password must be non-empty text")
    if ":" in user:
        raise CredentialsError(f"credentials file {p}: a user name has no ':'")
    extra = set(data) - {"user", "password", "tls"}
    if extra:
        raise CredentialsError(f"credentials file {p}: unknown field(s) {sorted(extra)}")
    ident = None
    if tls is not None:
        if not isinstance(tls, dict) or set(tls) != {"root_ca", "cert", "key"}:
            raise CredentialsError(f"credentials file {p}: tls needs root_ca, cert and key")
        paths = {k: str((p.parent / str(v)).resolve()) for k, v in tls.items()}
        for k, v in paths.items():
            if not Path(v).is_file():
                raise CredentialsError(f"credentials file {p}: tls {k} {v} does not exist")
        ident = Tls(**paths)
    return Credentials(user=user, password=password, tls=ident)


def save_credentials(path: Path, cred: Credentials, tls_names: Tls | None = None) -> Path:
    """Write a credentials file (0600); ``tls_names``: the TLS paths as written (relative)."""
    data: dict[str, Any] = {"user": cred.user, "password": cred.password}
    tls = tls_names or cred.tls
    if tls is not None:
        data["tls"] = {"root_ca": tls.root_ca, "cert": tls.cert, "key": tls.key}
    return write_private(path, json.dumps(data, indent=1) + "\n")


def client_config(cred: Credentials) -> dict[str, Any]:
    """Zenoh config paths -> values for a client with these credentials (ZenohBus extra)."""
    conf: dict[str, Any] = {
        "transport/auth/usrpwd/user": cred.user,
        "transport/auth/usrpwd/password": cred.password,
    }
    return conf if cred.tls is None else conf | _tls_config(cred.tls, "connect")


def router_security(
    dictionary_file: str, acl: dict[str, Any], tls: Tls | None = None
) -> dict[str, Any]:
    """Zenoh config paths -> values of a router that authenticates every client against the
    dictionary, applies acl and, with tls, accepts only clients with a certificate of the CA."""
    conf: dict[str, Any] = {
        "transport/auth/usrpwd/dictionary_file": dictionary_file,
        "access_control": acl,
    }
    return conf if tls is None else conf | _tls_config(tls, "listen")


def _tls_config(tls: Tls, side: str) -> dict[str, Any]:
    """Zenoh config paths -> values of mutual TLS with this identity; ``side``: ``connect``
    (a client's certificate) or ``listen`` (a router's)."""
    return {
        "transport/link/tls/root_ca_certificate": tls.root_ca,
        f"transport/link/tls/{side}_certificate": tls.cert,
        f"transport/link/tls/{side}_private_key": tls.key,
        "transport/link/tls/enable_mtls": True,
    }


def load_router_security(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The config map of a router security file (0600, a JSON object); CredentialsError."""
    p = Path(path)
    data = _read_private_json(p, "router security file")
    if not isinstance(data, dict) or "access_control" not in data:
        raise CredentialsError(f"router security file {p}: needs an access_control section")
    return data


@dataclass(frozen=True, slots=True)
class RunCredentials:
    """The files of one run's credentials (:func:`make_run_credentials`)."""

    folder: Path
    roles: dict[str, Path]  # role -> its credentials file
    router: Path  # the embedded router's security file
    users: Path  # the user dictionary

    def of(self, role: str) -> Path:
        return self.roles[role]


def make_run_credentials(
    folder: Path,
    run: str,
    n_agents: int,
    *,
    tls_host: str | None = None,
    dictionary_path: str | None = None,
    tls_folder: str | None = None,
) -> RunCredentials:
    """Fresh users and passwords for every role instance of a run (common.access.run_roles),
    written into folder (0700, files 0600), with the router's dictionary and security file.
    ``tls_host``: also make a run CA and certificates (the router's common name tls_host).
    ``dictionary_path`` / ``tls_folder``: where the router will find the dictionary and the
    certificates if not in folder (a container's mount point)."""
    private_dir(folder)
    roles = access.run_roles(n_agents)
    creds = {
        r: Credentials(access.role_user(run, r), secrets.token_urlsafe(PASSWORD_BYTES))
        for r in roles
    }
    users = write_private(
        folder / "users.txt", "".join(f"{c.user}:{c.password}\n" for c in creds.values())
    )
    router_tls = None
    if tls_host is not None:
        make_ca(folder)
        make_cert(folder, "router", tls_host)
        base = tls_folder or str(folder.resolve())
        router_tls = Tls(f"{base}/ca.pem", f"{base}/router.pem", f"{base}/router.key")
    paths = {}
    for r, c in creds.items():
        names = None
        if tls_host is not None:
            stem = role_file(r).removesuffix(".json")
            make_cert(folder, stem, access.role_user(run, r))
            names = Tls("ca.pem", f"{stem}.pem", f"{stem}.key")
        paths[r] = save_credentials(folder / role_file(r), c, names)
    acl = access.access_control(access.grants(run, n_agents))
    security = router_security(dictionary_path or str(users.resolve()), acl, router_tls)
    router = write_private(folder / "router-security.json", json.dumps(security, indent=1))
    return RunCredentials(folder=folder, roles=paths, router=router, users=users)


def _openssl(*args: str, cwd: Path) -> None:
    if shutil.which("openssl") is None:
        raise CredentialsError("making TLS certificates needs the openssl command")
    done = subprocess.run(
        ["openssl", *args], cwd=cwd, capture_output=True, text=True, check=False, timeout=60
    )
    if done.returncode != 0:
        raise CredentialsError(f"openssl {args[0]} failed: {done.stderr.strip()[-300:]}")


def make_ca(folder: Path, name: str = "ca", subject: str = "platoon run CA") -> None:
    """A self-signed CA: ``<name>.pem`` and its key ``<name>.key`` (0600) in folder."""
    _openssl(
        "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
        "-keyout", f"{name}.key", "-out", f"{name}.pem", "-days", str(CERT_DAYS),
        "-subj", f"/CN={subject}", "-addext", "basicConstraints=critical,CA:TRUE",
        "-addext", "keyUsage=critical,keyCertSign,cRLSign",
        cwd=folder,
    )  # fmt: skip
    (folder / f"{name}.key").chmod(0o600)


def make_cert(folder: Path, stem: str, common_name: str, ca: str = "ca") -> None:
    """A certificate ``<stem>.pem`` (key ``<stem>.key``, 0600) signed by the CA in folder; the
    common name is also its subject alternative name (a DNS name, or an IP address)."""
    _openssl(
        "req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
        "-keyout", f"{stem}.key", "-out", f"{stem}.csr", "-subj", f"/CN={common_name}",
        cwd=folder,
    )  # fmt: skip
    (folder / f"{stem}.key").chmod(0o600)
    san = f"IP:{common_name}" if _is_ip(common_name) else f"DNS:{_dns(common_name)}"
    ext = folder / f"{stem}.ext"
    ext.write_text(f"subjectAltName={san}\nextendedKeyUsage=serverAuth,clientAuth\n")
    _openssl(
        "x509", "-req", "-in", f"{stem}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key",
        "-CAcreateserial", "-out", f"{stem}.pem", "-days", str(CERT_DAYS), "-extfile", ext.name,
        cwd=folder,
    )  # fmt: skip
    (folder / f"{stem}.csr").unlink()
    ext.unlink()


def _is_ip(text: str) -> bool:
    import ipaddress  # noqa: PLC0415

    try:
        ipaddress.ip_address(text)
    except ValueError:
        return False
    return True


def _dns(name: str) -> str:
    """A DNS-safe form of a user name (``agent.3@run`` -> ``agent.3.run``)."""
    return "".join(c if c.isalnum() or c in ".-" else "." for c in name)


def zenohd_config(security: dict[str, Any], listen: str, lease_ms: int = 1000) -> dict[str, Any]:
    """A complete zenohd configuration: router mode, listen, no multicast scouting, the lease,
    the receive limit, no shared memory, and the security map's entries (config paths) nested
    in place."""
    conf: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {
                "tx": {"lease": lease_ms},
                # the embedded router's receive limit and no shared memory (common/zenoh_bus.py,
                # RX_MAX_MESSAGE: twice the wire's payload limit)
                "rx": {"max_message_size": 2 * MAX_PAYLOAD},
            },
            "shared_memory": {"enabled": False},
        },
    }
    for path, value in security.items():
        node = conf
        *parents, leaf = path.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return conf


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m platoon.common.credentials",
        description="Make a run's credentials: a user and password per role instance (0600 "
        "files), the router's user dictionary, access control and zenohd configuration; with "
        "--tls also a run CA and certificates (mutual TLS).",
    )
    parser.add_argument("--run", required=True, help="run id (the key prefix platoon/<run>)")
    parser.add_argument("--agents", required=True, type=int, help="number of agents")
    parser.add_argument("--out", required=True, type=Path, help="folder to write (made 0700)")
    parser.add_argument("--tls", action="store_true", help="make a run CA and certificates")
    parser.add_argument(
        "--host", default="router", help="the router's host name or IP in its certificate"
    )
    parser.add_argument(
        "--router-dir",
        default="/etc/zenoh/secrets",
        help="where zenohd.json5 expects these files inside the router's container "
        "(default /etc/zenoh/secrets)",
    )
    parser.add_argument(
        "--listen", default=None, help="zenohd's listen endpoint (default tcp or tls/0.0.0.0:7447)"
    )
    args = parser.parse_args(argv)
    try:
        keys.check_run(args.run)
        rc = make_run_credentials(
            args.out,
            args.run,
            args.agents,
            tls_host=args.host if args.tls else None,
            dictionary_path=f"{args.router_dir}/users.txt",
            tls_folder=args.router_dir,
        )
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    security = load_router_security(rc.router)
    listen = args.listen or ("tls" if args.tls else "tcp") + "/0.0.0.0:7447"
    zenohd = zenohd_config(security, listen)
    write_private(args.out / "zenohd.json5", json.dumps(zenohd, indent=1) + "\n")
    # the embedded router of this host reads the files where they are
    local = router_security(
        str(rc.users.resolve()),
        security["access_control"],
        Tls(*(str((args.out / f).resolve()) for f in ("ca.pem", "router.pem", "router.key")))
        if args.tls
        else None,
    )
    write_private(rc.router, json.dumps(local, indent=1))
    print(f"wrote the credentials of run {args.run} ({args.agents} agents) to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
