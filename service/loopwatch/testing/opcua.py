"""A real OPC UA server (asyncua) in a thread of the test process, whose nodes follow simulated
loops (``loopwatch.sim.plants``) stepped in real time, ``dt`` seconds a sample.

Each loop ``<tag>`` has the variables ``ns=2;s=<tag>.PV``, ``.OP``, ``.SP`` (doubles), ``.MODE``
(a string, ``AUTO``) and, for the bridge's write-back, ``.LW_STATE`` (string), ``.LW_SEVERITY``
(double) and ``.LW_ALARMS`` (string). A step writes PV, OP and SP with one source timestamp.
"""

from __future__ import annotations

import asyncio
import datetime
import threading
from pathlib import Path

from asyncua import Server, ua
from asyncua.crypto import cert_gen
from asyncua.crypto.permission_rules import User, UserRole
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import ExtendedKeyUsageOID

from loopwatch.sim import plants

NS_URI = "urn:loopwatch:test-dcs"


def make_certificate(directory: Path, name: str, *, server: bool) -> tuple[Path, Path]:
    """A self-signed application certificate (DER) and its key (PEM), as an OPC UA application has."""
    key = cert_gen.generate_private_key()
    uri = f"urn:loopwatch:{name}"
    usage = [ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH]
    cert = cert_gen.generate_self_signed_app_certificate(
        key,
        name,
        {},
        [x509.UniformResourceIdentifier(uri), x509.DNSName("localhost")],
        usage,
        days=2,
    )
    cert_path, key_path = directory / f"{name}.der", directory / f"{name}.pem"
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.DER))
    key_path.write_bytes(cert_gen.dump_private_key_as_pem(key))
    return cert_path, key_path


class Passwords:
    """asyncua's user manager: one user name and password."""

    def __init__(self, name: str, password: str):
        self.name, self.password = name, password

    def get_user(self, iserver, username=None, password=None, certificate=None):
        if username == self.name and password == self.password:
            return User(role=UserRole.User)
        return None


class SimulatedDcs:
    """``start()``, ``stop()`` (a server restart is both), fault and status injection."""

    def __init__(
        self,
        port: int,
        loops: dict[str, plants.ClosedLoop],
        *,
        dt: float,
        security: tuple[Path, Path] | None = None,
        user: tuple[str, str] | None = None,
    ):
        self.port, self.loops, self.dt = port, loops, dt
        self.security, self.user = security, user
        self.endpoint = f"opc.tcp://127.0.0.1:{port}/loopwatch/"
        self.status = {tag: ua.StatusCodes.Good for tag in loops}
        self.written: dict[str, dict[str, object]] = {tag: {} for tag in loops}
        self.steps = 0
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    @staticmethod
    def node(tag: str, name: str) -> str:
        return f"ns=2;s={tag}.{name}"

    def start(self, timeout: float = 20.0) -> None:
        self._ready.clear()
        self._error = None
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout):
            raise AssertionError("the OPC UA server did not start")
        if self._error is not None:
            raise self._error

    def stop(self, timeout: float = 20.0) -> None:
        if self._thread is None:
            return
        if self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout)
        assert not self._thread.is_alive(), "the OPC UA server did not stop"
        self._thread = None

    def inject(self, tag: str, fault: plants.Fault | str) -> None:
        """A fault from the next step on (the plants run in the server's thread)."""
        f = plants.Fault.parse(fault) if isinstance(fault, str) else fault
        self._loop.call_soon_threadsafe(lambda: self.loops[tag].schedule(f))

    def set_status(self, tag: str, code: int) -> None:
        self.status[tag] = code

    async def _main(self) -> None:
        try:
            server = await self._server()
        except BaseException as exc:
            self._error = exc
            self._ready.set()
            return
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        try:
            async with server:
                self._ready.set()
                await self._run(server)
        finally:
            self._ready.set()

    async def _server(self) -> Server:
        server = Server(user_manager=Passwords(*self.user) if self.user else None)
        await server.init()
        server.set_endpoint(self.endpoint)
        server.set_server_name("loopwatch test DCS")
        if self.security is not None:
            await server.load_certificate(str(self.security[0]))
            await server.load_private_key(str(self.security[1]))
            server.set_security_policy([ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt])
        else:
            server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
        if self.user is not None:
            server.set_security_IDs(["Username"])
        idx = await server.register_namespace(NS_URI)
        assert idx == 2
        objects = server.nodes.objects
        self._nodes = {}
        for tag in self.loops:
            folder = await objects.add_object(ua.NodeId(tag, idx), tag)
            for name, value in (
                ("PV", 0.0),
                ("OP", 0.0),
                ("SP", 0.0),
                ("MODE", "AUTO"),
                ("LW_STATE", ""),
                ("LW_SEVERITY", 0.0),
                ("LW_ALARMS", ""),
            ):
                var = await folder.add_variable(
                    ua.NodeId(f"{tag}.{name}", idx), f"{tag}.{name}", value
                )
                if name.startswith("LW_"):
                    await var.set_writable()
                self._nodes[(tag, name)] = var
        return server

    async def _run(self, server: Server) -> None:
        clock = self._loop
        next_at = clock.time()
        while not self._stop.is_set():
            delay = next_at - clock.time()
            if delay > 0:
                try:
                    await asyncio.wait_for(self._stop.wait(), delay)
                    break
                except asyncio.TimeoutError:
                    pass
            next_at += self.dt
            now = datetime.datetime.now(datetime.timezone.utc)
            for tag, plant in self.loops.items():
                _, u, y, r = plant.step()
                code = ua.StatusCode(self.status[tag])
                for name, value in (("PV", y), ("OP", u), ("SP", r)):
                    dv = ua.DataValue(
                        ua.Variant(value, ua.VariantType.Double),
                        StatusCode=code,
                        SourceTimestamp=now,
                        ServerTimestamp=now,
                    )
                    await server.write_attribute_value(self._nodes[(tag, name)].nodeid, dv)
                for name in ("LW_STATE", "LW_SEVERITY", "LW_ALARMS"):
                    self.written[tag][name] = await self._nodes[(tag, name)].read_value()
            self.steps += 1
