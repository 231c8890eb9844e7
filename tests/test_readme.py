"""The README's registry table says what LoopSpec does: every field, with its default."""

from __future__ import annotations

import re
from pathlib import Path

from loopwatch.spec import LoopSpec
from loopwatch.spec.loop import SECTIONS

README = Path(__file__).resolve().parents[1] / "README.md"


def table() -> dict[str, str]:
    """``key -> default cell`` of the README's registry table (a row may name several keys,
    with one default each, comma separated, or one default for all)."""
    text = README.read_text()
    head = text.index("| key | default | meaning |")
    rows = {}
    for line in text[head:].splitlines()[2:]:
        if not line.startswith("|"):
            break
        keys_cell, default_cell = (c.strip() for c in line.split("|")[1:3])
        keys = re.findall(r"`([a-z_0-9.]+)`", keys_cell)
        defaults = [d.strip() for d in default_cell.split(",")] if len(keys) > 1 else [default_cell]
        if len(defaults) != len(keys):
            defaults = [default_cell] * len(keys)
        rows.update(zip(keys, defaults))
    return rows


def code_defaults() -> dict[str, object]:
    out = {k: f.default for k, f in LoopSpec.model_fields.items() if k not in SECTIONS}
    for name in SECTIONS:
        section = LoopSpec.model_fields[name].annotation
        out.update({f"{name}.{k}": f.default for k, f in section.model_fields.items()})
    return out


def as_value(cell: str) -> object:
    cell = cell.strip("`")
    if cell in ("true", "false"):
        return cell == "true"
    try:
        return float(cell)
    except ValueError:
        return cell


def test_every_field_of_the_spec_is_in_the_readme_table_and_nothing_else():
    assert set(table()) == set(code_defaults())


def test_the_readme_defaults_are_the_specs():
    rows = table()
    for key, default in code_defaults().items():
        cell = rows[key]
        if default is None:
            # no value of its own: the README says what stands in (required, estimated, ...)
            assert not isinstance(as_value(cell), (float, bool)), (
                f"{key}: README {cell!r}, code None"
            )
        elif isinstance(default, bool):
            assert as_value(cell) is default, f"{key}: README {cell!r}, code {default!r}"
        elif isinstance(default, (int, float)):
            assert as_value(cell) == float(default), f"{key}: README {cell!r}, code {default!r}"
        else:
            assert as_value(cell) == default, f"{key}: README {cell!r}, code {default!r}"
