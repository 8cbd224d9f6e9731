"""Property-based tests (hypothesis, derandomised: the same examples on every run) for every
message decoder and every config loader: whatever the input, the answer is a valid object or
the module's own error (``MessageError``, ``ConfigError``) — never another exception, never a
silently wrong value."""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.conftest import VALID_MESSAGES as VALID
from vservo.deploy.catalogue import load_scenario, load_stack
from vservo.shared.config import ConfigError, Scenario, StackConfig, scenario_from_toml, to_toml
from vservo.shared.messages import (
    Image,
    Matches,
    Message,
    MessageError,
)
from vservo.shared.runtime import parse_overrides

PROPS = settings(
    derandomize=True,
    max_examples=300,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)

TYPES = list(VALID)


def every_kind(leaves: list[Any], size: int, max_leaves: int) -> Any:
    """Values of each kind in ``leaves``, or lists and maps of them, each kind equally often
    (a plain one_of/recursive draws the rare kinds rarely)."""
    nested = st.recursive(
        st.one_of(leaves),
        lambda inner: (
            st.lists(inner, max_size=size)
            | st.dictionaries(st.text(max_size=2 * size), inner, max_size=size)
        ),
        max_leaves=max_leaves,
    )
    return st.sampled_from([*leaves, nested]).flatmap(lambda strategy: strategy)


# Anything msgpack can carry: the values a forger could put in a field.
packable = every_kind(
    [
        st.none(),
        st.booleans(),
        st.integers(min_value=-(2**63), max_value=2**64 - 1),
        st.floats(allow_nan=True, allow_infinity=True),
        st.text(max_size=20),
        st.binary(max_size=64),
    ],
    size=4,
    max_leaves=12,
)


def _body(msg: Message) -> dict[str, Any]:
    return msgpack.unpackb(msg.encode(), raw=False)


def _decodes_or_refuses(cls: type[Message], payload: bytes) -> Message | None:
    try:
        msg = cls.decode(payload)
    except MessageError:
        return None
    assert isinstance(msg, cls)
    # What was accepted is a valid message: it survives a round trip unchanged.
    again = cls.decode(msg.encode())
    assert _body(again) == _body(msg)
    return msg


@PROPS
@given(cls=st.sampled_from(TYPES), payload=st.binary(max_size=512))
def test_any_bytes_decode_to_a_message_or_a_message_error(
    cls: type[Message], payload: bytes
) -> None:
    _decodes_or_refuses(cls, payload)


@PROPS
@given(cls=st.sampled_from(TYPES), cut=st.integers(min_value=0))
def test_a_truncated_message_is_refused(cls: type[Message], cut: int) -> None:
    full = VALID[cls].encode()
    assert _decodes_or_refuses(cls, full[: cut % len(full)]) is None


@PROPS
@given(cls=st.sampled_from(TYPES), data=st.data())
def test_a_message_with_one_field_forged_is_refused_or_still_valid(
    cls: type[Message], data: st.DataObject
) -> None:
    body = _body(VALID[cls])
    name = data.draw(st.sampled_from(sorted(body)))
    how = data.draw(st.sampled_from(["replace", "remove", "array-part"]))
    if how == "remove":
        del body[name]
        assert _decodes_or_refuses(cls, msgpack.packb(body)) is None
        return
    if how == "array-part" and isinstance(body[name], dict) and "data" in body[name]:
        part = data.draw(st.sampled_from(["dtype", "shape", "data"]))
        body[name] = {**body[name], part: data.draw(packable)}
    else:
        body[name] = data.draw(packable)
    msg = _decodes_or_refuses(cls, msgpack.packb(body))
    if msg is not None:  # what got through carries no non-finite number
        for v in _body(msg).values():
            if isinstance(v, float):
                assert math.isfinite(v)


@PROPS
@given(
    n=st.integers(min_value=0, max_value=50),
    values=st.lists(st.floats(allow_nan=False, allow_infinity=False, width=32), min_size=2),
    data=st.data(),
)
def test_matches_arrays_keep_their_values_or_are_refused(
    n: int, values: list[float], data: st.DataObject
) -> None:
    xy = np.resize(np.asarray(values, np.float32), (n, 2))
    rows = data.draw(st.sampled_from([n, n, n, n + 1, max(0, n - 1)]))
    inlier_bytes = data.draw(
        st.binary(min_size=rows, max_size=rows)
        | st.lists(st.sampled_from([0, 1]), min_size=rows, max_size=rows).map(bytes)
    )
    body = _body(VALID[Matches])
    body["desired_xy"] = {"dtype": "float32", "shape": [n, 2], "data": xy.tobytes()}
    body["current_xy"] = body["desired_xy"]
    body["score"] = {"dtype": "float32", "shape": [n], "data": xy[:, 0].copy().tobytes()}
    body["inlier"] = {"dtype": "bool", "shape": [rows], "data": inlier_bytes}
    msg = _decodes_or_refuses(Matches, msgpack.packb(body))
    if msg is None:
        # Refused only for a reason: a row count that disagrees or a byte that is no bool.
        assert rows != n or any(b > 1 for b in inlier_bytes)
        return
    assert isinstance(msg, Matches)
    np.testing.assert_array_equal(msg.desired_xy, xy)
    assert msg.inlier.tolist() == [b == 1 for b in inlier_bytes]


@PROPS
@given(
    size=st.lists(st.integers(min_value=0, max_value=2**40), min_size=0, max_size=4),
    data_len=st.integers(min_value=0, max_value=256),
)
def test_absurd_image_sizes_are_refused_without_allocating(size: list[int], data_len: int) -> None:
    body = _body(VALID[Image])
    body["pixels"] = {"dtype": "uint8", "shape": size, "data": b"\0" * data_len}
    msg = _decodes_or_refuses(Image, msgpack.packb(body))
    if msg is not None:
        assert isinstance(msg, Image)
        h, w, c = msg.pixels.shape
        assert 8 <= h <= 8192 and 8 <= w <= 8192 and c == 3 and h * w * c == data_len


# ------------------------------------------------------------------ config loaders
def _toml(value: Any) -> str:
    """A TOML literal of ``value``, whatever it is (for writing forged scenario files)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return (
            "nan"
            if math.isnan(value)
            else ("inf" if value > 0 else "-inf")
            if math.isinf(value)
            else repr(value)
        )
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {_toml(v)}" for k, v in value.items()) + "}"
    raise TypeError(value)


tomlable = every_kind(
    [
        st.booleans(),
        st.integers(min_value=-(2**63), max_value=2**63 - 1),
        # Beyond 64 bits TOML forbids them, yet Python's parser hands them over (and
        # float() of 10**400 overflows).
        st.integers(min_value=10**300, max_value=10**400),
        st.floats(),
        st.text(max_size=20),
    ],
    size=3,
    max_leaves=8,
)
BASE = load_scenario("paper-exp1")
BASE_SECTIONS = {
    line.strip("[]"): None for line in to_toml(BASE).splitlines() if line.startswith("[")
}


def _loads_or_refuses(text: str) -> Scenario | None:
    try:
        sc = scenario_from_toml(text, "forged.toml")
    except ConfigError as exc:
        assert str(exc).startswith("forged.toml"), exc
        return None
    assert isinstance(sc, Scenario)
    assert scenario_from_toml(to_toml(sc)) == sc  # what loads, writes back the same
    return sc


@PROPS
@given(text=st.text(max_size=300))
def test_any_text_is_a_scenario_or_a_config_error(text: str) -> None:
    _loads_or_refuses(text)


@PROPS
@given(
    section=st.sampled_from(sorted(BASE_SECTIONS)),
    data=st.data(),
    value=tomlable,
)
def test_a_scenario_with_one_field_forged_is_refused_or_valid(
    section: str, data: st.DataObject, value: Any
) -> None:
    lines = to_toml(BASE).splitlines()
    start = lines.index(f"[{section}]")
    fields = []
    for i in range(start + 1, len(lines)):
        if not lines[i] or lines[i].startswith("["):
            break
        fields.append(i)
    choice = data.draw(st.sampled_from([*fields, None]))
    if choice is None:  # a field nobody knows
        lines.insert(
            start + 1,
            f"{data.draw(st.from_regex(r'[a-z_]{1,10}', fullmatch=True))} = {_toml(value)}",
        )
    else:
        name = lines[choice].split(" = ", 1)[0]
        lines[choice] = f"{name} = {_toml(value)}"
    sc = _loads_or_refuses("\n".join(lines) + "\n")
    if sc is not None:
        for sect in BASE_SECTIONS:
            for v in vars(getattr(sc, sect)).values():
                if isinstance(v, float):
                    assert math.isfinite(v)


def _scalar_fields() -> list[tuple[str, str]]:
    """Every (section, field) of a scenario whose value is a scalar (bool, int, float, str)."""
    out = []
    for section in dataclasses.fields(Scenario):
        value = getattr(BASE, section.name)
        if dataclasses.is_dataclass(value):
            for f in dataclasses.fields(value):
                if isinstance(getattr(value, f.name), bool | int | float | str):
                    out.append((section.name, f.name))
    return out


SCALAR_FIELDS = _scalar_fields()
TOML_VALUES = st.one_of(
    st.booleans(),
    st.integers(min_value=-(10**6), max_value=10**6),
    st.floats(allow_nan=False, allow_infinity=False, width=64),
    st.text(alphabet=st.characters(codec="ascii", exclude_characters='"\\'), max_size=12),
)


@PROPS
@given(target=st.sampled_from(SCALAR_FIELDS), value=TOML_VALUES)
def test_overrides_apply_or_raise_a_config_error(target: tuple[str, str], value: Any) -> None:
    """An override either lands, exactly as given, on its field and nowhere else, or is
    refused with a ConfigError that names the field (it found fields blamed for their
    neighbours' values: start.x_m for z_m, camera.fx for fy, target.width_m for height_m)."""
    section, name = target
    try:
        sc = BASE.with_overrides(**parse_overrides([f"{section}.{name}={_toml(value)}"]))
    except ConfigError as exc:
        # The field itself, or (a constraint between two fields) the other one, naming it.
        text = str(exc)
        blamed = re.search(rf"{section}\.(\w+): (.*)$", text, re.S)
        assert blamed is not None, text
        assert blamed.group(1) == name or name in blamed.group(2), text
        return
    got = getattr(getattr(sc, section), name)
    assert got == value and type(got) is type(getattr(getattr(BASE, section), name))
    for other in dataclasses.fields(Scenario):
        if other.name != section:
            assert getattr(sc, other.name) == getattr(BASE, other.name)
    for f in dataclasses.fields(getattr(sc, section)):
        if f.name != name:
            assert getattr(getattr(sc, section), f.name) == getattr(getattr(BASE, section), f.name)


@PROPS
@given(text=st.text(max_size=300))
def test_any_stack_file_is_a_stack_or_a_config_error(text: str, tmp_path: Path) -> None:
    path = tmp_path / "stack.toml"
    path.write_text(text, encoding="utf-8")
    try:
        stack = load_stack(path)
    except ConfigError as exc:
        assert str(path) in str(exc)
        return
    assert isinstance(stack, StackConfig)


@pytest.mark.parametrize("raw", [b"\xff\xfe\x00", b"[stages\n"])
def test_unreadable_stack_files_name_themselves(raw: bytes, tmp_path: Path) -> None:
    path = tmp_path / "stack.toml"
    path.write_bytes(raw)
    with pytest.raises(ConfigError, match="stack.toml"):
        load_stack(path)
