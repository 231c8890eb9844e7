"""The registry: which loops a daemon monitors, from a YAML file and from Zenoh.

The file is ``loops: [<entry>, ...]``, each entry a :class:`~loopwatch.spec.LoopSpec` with ``id``
and ``samples`` required. Errors name the file, the entry and the field:

>>> import textwrap
>>> load_text(textwrap.dedent('''
...     loops:
...       - id: area1/fic101
...         samples: plant/area1/fic101
...         model: {a: [-0.9], b: [0.1]}
...         test: {window: 0}
... '''), "plant.yaml")
Traceback (most recent call last):
...
loopwatch.spec.registry.RegistryError: plant.yaml: loops[0] (area1/fic101): test.window: Input should be greater than or equal to 1
"""

from __future__ import annotations

import json
from pathlib import Path

import yaml
from pydantic import ValidationError

from loopwatch.spec import LoopSpec

# libyaml's loader where PyYAML was built with it: a plant registry of 10,000 entries loads in
# seconds instead of minutes. Both are safe loaders (plain data only).
SAFE_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


class RegistryError(ValueError):
    """A registry file or entry that cannot be used; the message says where and why."""


def format_validation(exc: ValidationError) -> str:
    """``field.path: message`` for each error of a pydantic validation, joined with ``"; "``."""
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"])
        msg = err["msg"].removeprefix("Value error, ")  # pydantic's prefix says nothing here
        parts.append(f"{loc}: {msg}" if loc else msg)
    return "; ".join(parts)


def parse_entry(obj, where: str, *, loop_id: str | None = None) -> LoopSpec:
    """Validate one entry (a mapping) for the daemon: ``id`` and ``samples`` are required.

    ``loop_id``, when given (it comes from the registration key), fills a missing ``id`` and must
    match a present one.
    """
    if not isinstance(obj, dict):
        raise RegistryError(f"{where}: an entry must be a mapping, got {type(obj).__name__}")
    if loop_id is not None:
        if obj.get("id", loop_id) != loop_id:
            raise RegistryError(
                f"{where}: id: {obj['id']!r} does not match the key's loop id {loop_id!r}"
            )
        obj = {**obj, "id": loop_id}
    try:
        spec = LoopSpec.model_validate(obj)
    except ValidationError as exc:
        raise RegistryError(f"{where}: {format_validation(exc)}") from None
    for field in ("id", "samples"):
        if getattr(spec, field) is None:
            raise RegistryError(f"{where}: {field}: required in a registry entry")
    return spec


def parse_text(text: str, where: str, *, loop_id: str | None = None) -> LoopSpec:
    """One entry from JSON or YAML text (a Zenoh registration's payload)."""
    try:
        obj = json.loads(text)
    except ValueError:
        try:
            obj = yaml.load(text, Loader=SAFE_LOADER)
        except yaml.YAMLError as exc:
            raise RegistryError(f"{where}: neither JSON nor YAML ({exc})") from None
    return parse_entry(obj, where, loop_id=loop_id)


def load_text(text: str, where: str) -> dict[str, LoopSpec]:
    """All entries of a registry document, by id, in file order."""
    try:
        doc = yaml.load(text, Loader=SAFE_LOADER)
    except yaml.YAMLError as exc:
        raise RegistryError(f"{where}: not valid YAML ({exc})") from None
    if doc is None:
        doc = {"loops": []}
    if not isinstance(doc, dict) or set(doc) - {"loops"}:
        raise RegistryError(f"{where}: the file must be a mapping with the single key 'loops'")
    loops = doc.get("loops") or []
    if not isinstance(loops, list):
        raise RegistryError(f"{where}: loops: must be a list of entries")
    out: dict[str, LoopSpec] = {}
    for i, obj in enumerate(loops):
        label = f"loops[{i}]" + (f" ({obj['id']})" if isinstance(obj, dict) and "id" in obj else "")
        spec = parse_entry(obj, f"{where}: {label}")
        loop_id = spec.id
        assert loop_id is not None  # parse_entry requires it
        if loop_id in out:
            raise RegistryError(f"{where}: {label}: id: duplicate loop id {loop_id!r}")
        out[loop_id] = spec
    return out


def load_file(path: Path | str) -> dict[str, LoopSpec]:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise RegistryError(f"{path}: cannot be read ({exc.strerror})") from None
    return load_text(text, str(path))


def dump_entry(spec: LoopSpec) -> dict:
    """The entry as plain data, without defaults left implicit (what a query returns)."""
    return spec.model_dump(mode="json", exclude_none=True)
