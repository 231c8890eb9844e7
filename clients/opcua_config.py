"""The configuration of ``loopwatch-opcua`` (``bridge.yaml``), validated with pydantic.

Errors name the file and the field, as the registry's do:

>>> import textwrap
>>> parse_config(yaml.safe_load(textwrap.dedent('''
...     endpoint: opc.tcp://dcs1:4840
...     loops:
...       - id: area1/fic101
...         samples: plant/area1/fic101/samples
...         period: 0
...         nodes: {y: "ns=2;s=FIC101.PV", u: "ns=2;s=FIC101.OP"}
... ''')), "bridge.yaml")
Traceback (most recent call last):
...
clients.opcua_config.ConfigError: bridge.yaml: loops.0.period: Input should be greater than 0
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from loopwatch.spec import is_loop_id
from loopwatch.spec.registry import SAFE_LOADER, format_validation

# the security policies that asyncua's client implements with a certificate
POLICIES = ("Basic256Sha256", "Aes128Sha256RsaOaep", "Aes256Sha256RsaPss")
_NODE_ID = re.compile(r"(ns=\d+;)?[isgb]=.+|(nsu=[^;]+;)[isgb]=.+")
_ENV_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


class ConfigError(ValueError):
    """A bridge configuration that cannot be used; the message names the file and the field."""


class _Strict(BaseModel):
    # a misspelt field is an error, not a silently ignored setting
    model_config = ConfigDict(extra="forbid", frozen=True)


def _chunks(value: str, what: str) -> str:
    """A loop id or a bridge name: what becomes part of a key expression."""
    if not is_loop_id(value):
        raise ValueError(f"{what} {value!r} must be '/'-separated chunks of [A-Za-z0-9_-]")
    return value


def _node_id(value: str) -> str:
    if not _NODE_ID.fullmatch(value):
        raise ValueError(
            f"{value!r} is not an OPC UA node id such as 'ns=2;s=FIC101.PV' or 'i=2258'"
        )
    return value


class Security(_Strict):
    """Message security: the bridge's own certificate and key (DER or PEM)."""

    policy: Literal["Basic256Sha256", "Aes128Sha256RsaOaep", "Aes256Sha256RsaPss"]
    mode: Literal["Sign", "SignAndEncrypt"]
    certificate: Path
    private_key: Path
    server_certificate: Path | None = Field(
        None, description="pin the server's certificate; default: the one its endpoint presents"
    )


class User(_Strict):
    """User name and password; the password is read from an environment variable, never the file."""

    name: str = Field(min_length=1)
    password_env: str

    @field_validator("password_env")
    @classmethod
    def _env_name(cls, value: str) -> str:
        if not _ENV_NAME.fullmatch(value):
            raise ValueError(f"{value!r} is not an environment variable name")
        return value

    def password(self) -> str:
        value = os.environ.get(self.password_env)
        if value is None:
            raise ConfigError(
                f"user.password_env: the environment variable {self.password_env} is not set"
            )
        return value


class Nodes(_Strict):
    y: str
    u: str
    r: str | None = None
    mode: str | None = None

    _check = field_validator("y", "u", "r", "mode")(
        classmethod(lambda cls, v: v if v is None else _node_id(v))
    )

    def roles(self) -> dict[str, str]:
        """role -> node id, for the roles that are configured."""
        return {
            role: node
            for role in ("y", "u", "r", "mode")
            if (node := getattr(self, role)) is not None
        }


class Loop(_Strict):
    id: str
    samples: str = Field(description="the key expression the loop's samples are published on")
    period: float = Field(gt=0.0, description="seconds between samples")
    nodes: Nodes
    auto: list[int | str] | None = Field(None, description="mode values that mean automatic")

    _loop_id = field_validator("id")(classmethod(lambda cls, v: _chunks(v, "loop id")))

    @field_validator("samples")
    @classmethod
    def _key(cls, value: str) -> str:
        if (
            not value
            or value.startswith("/")
            or value.endswith("/")
            or "//" in value
            or " " in value
            or "*" in value
            or "$" in value
        ):
            raise ValueError(f"{value!r} is not a key expression to publish on")
        return value

    @field_validator("period")
    @classmethod
    def _finite(cls, value: float) -> float:
        if not math.isfinite(value):
            raise ValueError("must be a finite number of seconds")
        return value

    @model_validator(mode="after")
    def _auto_with_mode(self) -> Loop:
        if self.nodes.mode is not None and not self.auto:
            raise ValueError(
                "auto: required when nodes.mode is given (the mode values that mean automatic)"
            )
        if self.nodes.mode is None and self.auto:
            raise ValueError("auto: given, but nodes.mode is not")
        return self


class WritebackNodes(_Strict):
    """Where one loop's verdict goes on the server; any of the three may be left out."""

    state: str | None = None
    severity: str | None = None
    alarms: str | None = None

    _check = field_validator("state", "severity", "alarms")(
        classmethod(lambda cls, v: v if v is None else _node_id(v))
    )

    @model_validator(mode="after")
    def _some(self) -> WritebackNodes:
        if self.state is None and self.severity is None and self.alarms is None:
            raise ValueError("give at least one of state, severity, alarms")
        return self


class Writeback(_Strict):
    period: float = Field(5.0, gt=0.0, description="seconds between status queries")
    loops: dict[str, WritebackNodes] = Field(min_length=1)


class Reconnect(_Strict):
    initial: float = Field(0.5, gt=0.0, description="seconds before the first retry")
    max: float = Field(30.0, gt=0.0, description="the longest wait between retries")


class BridgeConfig(_Strict):
    name: str = Field("opcua", description="the bridge's id in its status key")
    endpoint: str
    security: Security | None = None
    user: User | None = None
    loops: list[Loop] = Field(min_length=1)
    writeback: Writeback | None = None
    reconnect: Reconnect = Reconnect()
    status_period: float = Field(5.0, gt=0.0, description="seconds between status puts")

    @field_validator("endpoint")
    @classmethod
    def _opc_tcp(cls, value: str) -> str:
        if not value.startswith("opc.tcp://") or len(value) <= len("opc.tcp://"):
            raise ValueError(f"{value!r} is not an opc.tcp:// endpoint URL")
        return value

    _name = field_validator("name")(classmethod(lambda cls, v: _chunks(v, "bridge name")))

    @model_validator(mode="after")
    def _consistent(self) -> BridgeConfig:
        ids = [loop.id for loop in self.loops]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"loops: duplicate loop id {dup[0]!r}")
        if self.writeback is not None:
            unknown = sorted(set(self.writeback.loops) - set(ids))
            if unknown:
                raise ValueError(f"writeback.loops: {unknown[0]!r} is not one of the loops")
        return self


def parse_config(obj, where: str, base: Path | None = None) -> BridgeConfig:
    """Validate a configuration mapping; relative certificate paths are taken from ``base``."""
    if not isinstance(obj, dict):
        raise ConfigError(f"{where}: the file must be a mapping (endpoint, loops, ...)")
    try:
        config = BridgeConfig.model_validate(obj)
    except ValidationError as exc:
        raise ConfigError(f"{where}: {format_validation(exc)}") from None
    if config.security is not None and base is not None:
        sec = config.security
        paths = {
            name: (p if p is None or p.is_absolute() else base / p)
            for name, p in (
                ("certificate", sec.certificate),
                ("private_key", sec.private_key),
                ("server_certificate", sec.server_certificate),
            )
        }
        for name, path in paths.items():
            if path is not None and not path.is_file():
                raise ConfigError(f"{where}: security.{name}: no such file {str(path)!r}")
        config = config.model_copy(update={"security": sec.model_copy(update=paths)})
    return config


def load_config(path: Path | str) -> BridgeConfig:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot be read ({exc.strerror})") from None
    try:
        obj = yaml.load(text, Loader=SAFE_LOADER)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc})") from None
    return parse_config(obj, str(path), base=path.parent)
