"""The secured site of ``deploy/security`` on loopback: a throw-away PKI made with ``openssl``,
random passwords, and the committed JSON5 files loaded with their placeholder paths pointed at it.

A CA, the router's certificate (CN and subjectAltName ``localhost``) and one client certificate
per role (CN = the role's name) go into ``etc/tls``; a CA the router does not trust, with an
``engineering`` certificate of its own, into ``rogue``. Each file is loaded with zenoh's own
parser, and only the endpoints (a free port per site) and the password are overridden.
"""

from __future__ import annotations

import contextlib
import json
import secrets
import shutil
import subprocess
from pathlib import Path

import zenoh

from loopwatch.testing.net import free_port

ROLES = ("daemon", "plant-publisher", "engineering", "hmi")
PLACEHOLDER = "/etc/loopwatch/"

#: the secured site's one loop, with the publisher's liveliness token (quality.liveliness)
SECURE_LOOP = "area1/fic101"
SECURE_SAMPLES = f"plant/{SECURE_LOOP}/samples"
SECURE_TOKEN = f"plant/{SECURE_LOOP}/alive"
SECURE_TRAIN, SECURE_WINDOW = 1000, 100
SECURE_REGISTRY = f"""loops:
  - id: {SECURE_LOOP}
    samples: {SECURE_SAMPLES}
    model: {{a: [-0.8930], b: [0.1067], nk: 1}}
    undermodelling: {{lags: 20}}
    training: {{samples: {SECURE_TRAIN}}}
    test: {{window: {SECURE_WINDOW}, level: 0.001}}
    quality: {{liveliness: {SECURE_TOKEN}}}
"""

SERVER_EXT = (
    "basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth\n"
    "subjectAltName=DNS:localhost,IP:127.0.0.1\n"
)
CLIENT_EXT = (
    "basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=clientAuth\n"
)


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=30)


def _make_ca(d: Path, name: str) -> None:
    _openssl(
        "req",
        "-x509",
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:prime256v1",
        "-nodes",
        "-days",
        "2",
        "-subj",
        f"/CN={name}",
        "-keyout",
        "ca-key.pem",
        "-out",
        "ca.pem",
        "-addext",
        "basicConstraints=critical,CA:TRUE",
        "-addext",
        "keyUsage=critical,keyCertSign,cRLSign",
        cwd=d,
    )


def _make_leaf(d: Path, file: str, cn: str, extensions: str) -> None:
    _openssl(
        "req",
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:prime256v1",
        "-nodes",
        "-subj",
        f"/CN={cn}",
        "-keyout",
        f"{file}-key.pem",
        "-out",
        f"{file}.csr",
        cwd=d,
    )
    (d / f"{file}.ext").write_text(extensions)
    _openssl(
        "x509",
        "-req",
        "-in",
        f"{file}.csr",
        "-CA",
        "ca.pem",
        "-CAkey",
        "ca-key.pem",
        "-CAcreateserial",
        "-days",
        "2",
        "-out",
        f"{file}.pem",
        "-extfile",
        f"{file}.ext",
        cwd=d,
    )


def make_pki(root: Path) -> dict:
    """``etc``: what /etc/loopwatch holds on a real host; ``rogue``: a CA the router does not
    trust; ``passwords``: each role's, also written to ``etc/usrpwd.txt``."""
    if shutil.which("openssl") is None:
        raise RuntimeError(
            "the secured site needs the openssl command (apt-get install -y openssl)"
        )
    etc, rogue = root / "etc", root / "rogue"
    (etc / "tls").mkdir(parents=True)
    rogue.mkdir()
    tls = etc / "tls"
    _make_ca(tls, "loopwatch test CA")
    _make_leaf(tls, "router", "localhost", SERVER_EXT)
    for role in ROLES:
        _make_leaf(tls, role, role, CLIENT_EXT)
    _make_ca(rogue, "someone else's CA")
    _make_leaf(rogue, "engineering", "engineering", CLIENT_EXT)  # the right name, the wrong issuer
    passwords = {role: secrets.token_urlsafe(16) for role in ROLES}
    (etc / "usrpwd.txt").write_text("".join(f"{role}:{pw}\n" for role, pw in passwords.items()))
    return {"etc": etc, "rogue": rogue, "passwords": passwords}


class Site:
    """The configs of one secured site (``deploy``: the folder of the committed files) on a
    free port, and the client sessions opened for it (closed by :meth:`close`)."""

    def __init__(self, pki: dict, workdir: Path, deploy: Path):
        self.etc: Path = pki["etc"]
        self.rogue: Path = pki["rogue"]
        self.passwords: dict[str, str] = pki["passwords"]
        self.workdir = workdir
        self.deploy = deploy
        self.port = free_port()
        self.sessions: list[zenoh.Session] = []

    def config(
        self,
        name: str,
        *,
        password: str | None = None,
        user: str | None = None,
        tls: dict | None = None,
        timeout_ms: int | None = None,
    ) -> zenoh.Config:
        """A committed file with its placeholder paths pointed at ``etc``, loaded by zenoh."""
        text = (self.deploy / f"{name}.json5").read_text()
        assert PLACEHOLDER in text
        path = self.workdir / f"{name}.json5"
        path.write_text(text.replace(PLACEHOLDER, f"{self.etc}/"))
        conf = zenoh.Config.from_file(str(path))
        endpoint = json.dumps([f"tls/localhost:{self.port}"])
        if name == "router":
            conf.insert_json5("listen/endpoints", endpoint)  # loopback only, not [::]
            return conf
        conf.insert_json5("connect/endpoints", endpoint)
        conf.insert_json5(
            "transport/auth/usrpwd/password", json.dumps(password or self.passwords[name])
        )
        if user is not None:
            conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        for key, value in (tls or {}).items():
            conf.insert_json5(f"transport/link/tls/{key}", json.dumps(value))
        if timeout_ms is not None:
            conf.insert_json5("connect/timeout_ms", json.dumps(timeout_ms))
        return conf

    def file(self, role: str) -> Path:
        """The committed file as it would be installed: real paths, port and password."""
        text = (self.deploy / f"{role}.json5").read_text().replace(PLACEHOLDER, f"{self.etc}/")
        text = text.replace(':7447"', f':{self.port}"')
        placeholder = f'"CHANGE-ME-{role}-password"'
        assert placeholder in text
        path = self.workdir / f"installed-{role}.json5"
        path.write_text(text.replace(placeholder, json.dumps(self.passwords[role])))
        return path

    def open(self, role: str, **kw) -> zenoh.Session:
        s = zenoh.open(self.config(role, **kw))
        self.sessions.append(s)
        return s

    def refused(self, role: str, **kw) -> str:
        """Opening must fail; returns zenoh's reason."""
        try:
            self.open(role, timeout_ms=300, **kw)
        except zenoh.ZError as exc:
            return str(exc)
        raise AssertionError(f"a {role} session opened with {kw}")

    def close(self) -> None:
        for s in reversed(self.sessions):
            with contextlib.suppress(Exception):
                s.close()
        self.sessions.clear()
