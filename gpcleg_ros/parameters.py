"""ROS parameter helpers: declare with defaults and descriptors, validate once, refuse bad edits.

A node lists its parameters as :class:`Spec` objects (name, default, unit, description and a
*check* that converts a raw value and raises :class:`Rule` when the value breaks the rule).
:func:`declare` declares them all and validates the start-up values; a bad one raises
:class:`ParameterError`, whose text names the parameter, the value and the rule, e.g.::

    parameter 'rate_hz' = -5.0 is invalid: must be > 0

The validated values go into a frozen dataclass (:func:`to_dataclass`), which is what the node
uses from then on. At run time :class:`RuntimeUpdater` installs an
``add_on_set_parameters_callback`` that checks each new value with the same rules, lets the
node build what the new values imply (for instance a new controller) and only then accepts;
anything that fails is refused with the reason and the old value stays in force.

Parameters are statically typed (``ros2 param describe`` shows the type, the unit, the rule
and, for a simple bound, the range). A value that loses nothing by conversion is taken as the
declared type (an integer for a double, an empty list of any type for an array: :func:`coerce`);
any other type is refused with a message naming the type received (:func:`type_rule`).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import yaml
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.node import Node
from rclpy.parameter import Parameter

T = TypeVar("T")
Check = Callable[[Any], Any]


class Rule(ValueError):
    """Raised by a check: the text is the rule the value broke (e.g. 'must be > 0')."""


class ParameterError(ValueError):
    """A parameter value was refused; the text names the parameter, the value and the rule."""

    def __init__(self, name: str, value: Any, rule: str) -> None:
        self.name = name
        self.value = value
        self.rule = rule
        super().__init__(f"parameter '{name}' = {_show(value)} is invalid: {rule}")


def _show(value: Any) -> str:
    if hasattr(value, "tolist"):
        value = value.tolist()
    if _is_array(value):
        return repr(list(value))
    return repr(value)


# --------------------------------------------------------------------------------------------
# Checks: each converts a raw parameter value and raises Rule with the rule it broke.
# --------------------------------------------------------------------------------------------
def _typed(check: Check, rule: str, ros_type: Parameter.Type,
           ros_range: FloatingPointRange | IntegerRange | None = None) -> Check:
    """Attach to a check its rule text, its ROS parameter type and the descriptor range that
    expresses its bounds (inclusive: a strict bound is the next double, exact for doubles)."""
    check.rule = rule  # type: ignore[attr-defined]
    check.ros_type = ros_type  # type: ignore[attr-defined]
    check.ros_range = ros_range  # type: ignore[attr-defined]
    return check


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def floating(*, gt: float | None = None, ge: float | None = None, lt: float | None = None,
             le: float | None = None, allow_inf: bool = False) -> Check:
    """A float (ints accepted); finite unless ``allow_inf``; optional bounds."""
    parts = []
    if gt is not None:
        parts.append(f"> {gt:g}")
    if ge is not None:
        parts.append(f">= {ge:g}")
    if lt is not None:
        parts.append(f"< {lt:g}")
    if le is not None:
        parts.append(f"<= {le:g}")
    finite = "a number" if allow_inf else "a finite number"
    rule = f"must be {finite}" + (" " + " and ".join(parts) if parts else "")

    def check(v: Any) -> float:
        if not _is_number(v):
            raise Rule(rule)
        x = float(v)
        if math.isnan(x) or (not allow_inf and math.isinf(x)):
            raise Rule(rule)
        if (gt is not None and not x > gt) or (ge is not None and not x >= ge) or \
                (lt is not None and not x < lt) or (le is not None and not x <= le):
            raise Rule(rule)
        return x

    lo = ge if ge is not None else (math.nextafter(gt, math.inf) if gt is not None
                                    else -math.inf)
    hi = le if le is not None else (math.nextafter(lt, -math.inf) if lt is not None
                                    else math.inf)
    return _typed(check, rule, Parameter.Type.DOUBLE,
                  FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)
                  if (lo, hi) != (-math.inf, math.inf) else None)


def integer(*, ge: int | None = None, le: int | None = None) -> Check:
    """An int (a float with an integral value is accepted); optional bounds."""
    parts = []
    if ge is not None:
        parts.append(f">= {ge}")
    if le is not None:
        parts.append(f"<= {le}")
    rule = "must be an integer" + (" " + " and ".join(parts) if parts else "")

    def check(v: Any) -> int:
        if isinstance(v, bool) or not _is_number(v):
            raise Rule(rule)
        if isinstance(v, float):
            if not (math.isfinite(v) and v.is_integer()):
                raise Rule(rule)
            v = int(v)
        if (ge is not None and v < ge) or (le is not None and v > le):
            raise Rule(rule)
        return int(v)

    rng = None
    if ge is not None or le is not None:
        rng = IntegerRange(from_value=int(ge if ge is not None else -2**63),
                           to_value=int(le if le is not None else 2**63 - 1), step=1)
    return _typed(check, rule, Parameter.Type.INTEGER, rng)


def boolean() -> Check:
    """A bool (true/false)."""
    rule = "must be a boolean (true or false)"

    def check(v: Any) -> bool:
        if not isinstance(v, bool):
            raise Rule(rule)
        return v

    return _typed(check, rule, Parameter.Type.BOOL)


def choice(options: Sequence[str]) -> Check:
    """A string from ``options``."""
    opts = tuple(options)
    rule = f"must be one of {list(opts)!r}"

    def check(v: Any) -> str:
        if not isinstance(v, str) or v not in opts:
            raise Rule(rule)
        return v

    return _typed(check, rule, Parameter.Type.STRING)


def string(*, nonempty: bool = False) -> Check:
    """A string (optionally non-empty)."""
    rule = "must be a non-empty string" if nonempty else "must be a string"

    def check(v: Any) -> str:
        if not isinstance(v, str) or (nonempty and not v):
            raise Rule(rule)
        return v

    return _typed(check, rule, Parameter.Type.STRING)


def float_list(*, length: int | Sequence[int] | None = None, element: Check | None = None
               ) -> Check:
    """A list of floats (ints accepted); ``length`` an int or allowed lengths; each element
    checked by ``element`` (default: finite). Returns a tuple."""
    elem = element or floating()
    lengths = None if length is None else ((length,) if isinstance(length, int) else tuple(length))
    if lengths is None:
        len_rule = "a list of numbers"
    elif len(lengths) == 1:
        len_rule = f"a list of {lengths[0]} numbers"
    else:
        len_rule = "a list of " + " or ".join(str(n) for n in lengths) + " numbers"
    elem_rule = getattr(elem, "rule", "must be valid").removeprefix("must be ")
    rule = f"must be {len_rule}, each {elem_rule}"

    def check(v: Any) -> tuple[float, ...]:
        if v is None:
            v = []  # a YAML "[]" arrives as an unset (None) parameter value
        if isinstance(v, (str, bytes)) or not hasattr(v, "__len__"):
            raise Rule(rule)
        items = list(v)
        if lengths is not None and len(items) not in lengths:
            raise Rule(f"{rule} (got {len(items)})")
        out = []
        for i, x in enumerate(items):
            try:
                out.append(elem(x))
            except Rule as exc:
                raise Rule(f"{rule}; element {i} = {x!r}: {exc}") from None
        return tuple(out)

    return _typed(check, rule, Parameter.Type.DOUBLE_ARRAY)


def string_list(*, options: Sequence[str] | None = None, nonempty: bool = True,
                unique: bool = True) -> Check:
    """A list of strings, optionally each from ``options``, non-empty, without duplicates."""
    opts = None if options is None else tuple(options)
    rule = "must be a " + ("non-empty " if nonempty else "") + "list of " + \
        ("unique " if unique else "") + "strings" + \
        (f" from {list(opts)!r}" if opts is not None else "")

    def check(v: Any) -> tuple[str, ...]:
        if isinstance(v, (str, bytes)) or not hasattr(v, "__len__"):
            raise Rule(rule)
        items = list(v)
        if nonempty and not items:
            raise Rule(rule)
        if not all(isinstance(x, str) for x in items):
            raise Rule(rule)
        if opts is not None and any(x not in opts for x in items):
            raise Rule(rule)
        if unique and len(set(items)) != len(items):
            raise Rule(rule)
        return tuple(items)

    return _typed(check, rule, Parameter.Type.STRING_ARRAY)


# --------------------------------------------------------------------------------------------
# Specs and declaration
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Spec:
    """One parameter: name, default, unit, description, check; ``read_only`` for start-up only."""

    name: str
    default: Any
    description: str
    check: Check
    unit: str = ""
    read_only: bool = False
    field: str | None = None  # dataclass field name when it differs from the parameter name

    @property
    def rule(self) -> str:
        return getattr(self.check, "rule", "")

    @property
    def ros_type(self) -> Parameter.Type:
        """The parameter's ROS type: the check's, else inferred from a non-empty default."""
        t = getattr(self.check, "ros_type", None)
        if t is None:
            t = Parameter.Type.from_parameter_value(_default_for_declare(self.default))
            if t in (Parameter.Type.NOT_SET, Parameter.Type.BYTE_ARRAY):
                raise TypeError(f"spec {self.name!r}: give its check a ros_type (the default "
                                f"{self.default!r} does not tell the type)")
        return t

    def descriptor(self) -> ParameterDescriptor:
        """Statically typed, with the unit in the description, the rule as the additional
        constraints and, for a simple bound, the range (what ``ros2 param describe`` shows)."""
        unit = f" [{self.unit}]" if self.unit else ""
        d = ParameterDescriptor(
            name=self.name,
            type=self.ros_type.value,
            description=f"{self.description}{unit}",
            additional_constraints=self.rule,
            read_only=self.read_only,
            dynamic_typing=False,
        )
        rng = getattr(self.check, "ros_range", None)
        if isinstance(rng, FloatingPointRange):
            d.floating_point_range = [rng]
        elif isinstance(rng, IntegerRange):
            d.integer_range = [rng]
        return d

    def validate(self, value: Any) -> Any:
        """Converted value, or ParameterError naming this parameter."""
        try:
            return self.check(value)
        except Rule as exc:
            raise ParameterError(self.name, value, str(exc)) from None


def _default_for_declare(default: Any) -> Any:
    # rclpy infers the type from the value; tuples are not accepted as arrays everywhere.
    if isinstance(default, tuple):
        return list(default)
    return default


#: How ros2cli names the types (``ros2 param describe``).
TYPE_NAMES = {
    Parameter.Type.NOT_SET: "not set", Parameter.Type.BOOL: "boolean",
    Parameter.Type.INTEGER: "integer", Parameter.Type.DOUBLE: "double",
    Parameter.Type.STRING: "string", Parameter.Type.BYTE_ARRAY: "byte array",
    Parameter.Type.BOOL_ARRAY: "boolean array", Parameter.Type.INTEGER_ARRAY: "integer array",
    Parameter.Type.DOUBLE_ARRAY: "double array", Parameter.Type.STRING_ARRAY: "string array",
}
_ARRAYS = frozenset({Parameter.Type.BYTE_ARRAY, Parameter.Type.BOOL_ARRAY,
                     Parameter.Type.INTEGER_ARRAY, Parameter.Type.DOUBLE_ARRAY,
                     Parameter.Type.STRING_ARRAY})
_NUMBER_TEXT = re.compile(r"\s*[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?\s*")


def _as_double(x: Any) -> float | None:
    """``x`` as a double when it is one, an integer or text that spells a number."""
    if isinstance(x, bool):
        return None
    if isinstance(x, (int, float)):
        return float(x)
    if isinstance(x, str) and _NUMBER_TEXT.fullmatch(x):
        return float(x)
    return None


def coerce(value: Any, ros_type: Parameter.Type) -> Any:
    """``value`` as the declared ``ros_type`` takes it, where that loses nothing:

    - an integer for a double (YAML ``100``, ``ros2 param set ... 0``), integers in a double
      array;
    - text that spells a number for a double (or in a double array). YAML 1.1 reads
      ``1e-4`` (an exponent without a decimal point) as text, and ros2cli and rclpy type
      every value with it: ``ros2 param set x 1e-4``, and also ``ros2 param load`` of a
      ``ros2 param dump``, because rclpy's ``parameter_dict_from_yaml_file`` re-reads
      ``str(value)``, which is ``1e-05`` for 1.0e-05. Refusing them would make a dump of any
      double below 1e-4 impossible to load (see :func:`text_number_note`);
    - an empty list of any type (YAML ``[]`` has none: rcl gives no value, ros2cli a boolean
      array) or no value at all, for an array.

    Anything else is returned unchanged (and refused by :func:`type_rule`)."""
    if ros_type == Parameter.Type.DOUBLE and not isinstance(value, float):
        x = _as_double(value)
        return value if x is None else x
    if ros_type in _ARRAYS:
        if value is None or _is_array(value) and len(value) == 0:
            return []
        if ros_type == Parameter.Type.DOUBLE_ARRAY and _is_array(value):
            xs = [_as_double(x) for x in value]
            if all(x is not None for x in xs):
                return xs
    return value


def text_number_note(name: str, raw: Any, value: Any) -> str:
    """A note when ``raw`` held text taken as a number by :func:`coerce` (else "")."""
    texts = [raw] if isinstance(raw, str) else \
        [x for x in raw if isinstance(x, str)] if _is_array(raw) else []
    if not texts or raw is value:
        return ""
    return (f"parameter '{name}': the text {', '.join(repr(t) for t in texts)} was taken as "
            f"the number {value!r} (YAML 1.1, which ros2cli uses, reads an exponent without "
            f"a decimal point as text: on the command line write "
            f"{', '.join(_number_spelling(t) for t in texts)}; ros2 param load makes such "
            f"text of a file's small doubles itself)")


def type_of(value: Any) -> Parameter.Type | None:
    """The ROS type rclpy gives ``value`` (None when it has none, e.g. a mixed list)."""
    try:
        return Parameter.Type.from_parameter_value(value)
    except TypeError:
        return None


def type_rule(value: Any, ros_type: Parameter.Type) -> str | None:
    """The rule text when ``value`` (already coerced) is not of ``ros_type``, else None. It
    names the type received and, for text that reads as a number, how to write the number
    so that YAML 1.1 (ros2cli's parser) reads it as one: ``1e-4`` is text there."""
    got = type_of(value)
    if got == ros_type or ros_type in _ARRAYS and _is_array(value) and len(value) == 0:
        return None
    rule = f"must be {_article(TYPE_NAMES[ros_type])}; got " + \
        (_article(TYPE_NAMES[got]) if got is not None else "a list of mixed types")
    texts = [value] if isinstance(value, str) else \
        [v for v in value if isinstance(v, str)] if _is_array(value) else []
    numeric = ros_type in (Parameter.Type.DOUBLE, Parameter.Type.INTEGER,
                           Parameter.Type.DOUBLE_ARRAY, Parameter.Type.INTEGER_ARRAY)
    if numeric and texts and all(_NUMBER_TEXT.fullmatch(t) for t in texts):
        fixed = [_number_spelling(t) for t in texts]
        rule += (f" ({', '.join(repr(t) for t in texts)} is text to YAML 1.1, which "
                 f"ros2cli uses: an exponent needs a decimal point; write "
                 f"{', '.join(fixed)})")
    return rule


def _article(noun: str) -> str:
    return ("an " if noun[0] in "aeiou" else "a ") + noun


def _number_spelling(text: str) -> str:
    """``1e-4`` -> ``1.0e-4``: the same number spelled so that YAML 1.1 reads a float."""
    t = text.strip()
    mantissa, _, exponent = t.lower().partition("e")
    if "." not in mantissa:
        mantissa += ".0"
    elif mantissa.endswith("."):
        mantissa += "0"
    elif mantissa.startswith(("-.", "+.", ".")):
        mantissa = mantissa.replace(".", "0.", 1)
    return mantissa + ("e" + exponent if exponent else "")


def node_specs(node: Node) -> dict[str, Spec]:
    """The specs declared on ``node`` through :func:`declare` (by name). The first call
    also installs the pre-set callback that coerces run-time values (:func:`coerce`)."""
    reg = getattr(node, "_gpcleg_specs", None)
    if reg is None:
        reg = {}
        node._gpcleg_specs = reg  # type: ignore[attr-defined]

        def pre_set(params: list[Parameter]) -> list[Parameter]:
            out = []
            for p in params:
                spec = reg.get(p.name)
                if spec is not None and p.type_ != Parameter.Type.NOT_SET:
                    v = coerce(p.value, spec.ros_type)
                    if v is not p.value and type_of(v) == spec.ros_type:
                        p = Parameter(p.name, spec.ros_type, v)
                out.append(p)
            return out

        node.add_pre_set_parameters_callback(pre_set)
    return reg


def start_value(spec: Spec, raw: Any) -> Any:
    """The value to declare ``spec`` with, from its override ``raw`` (or default): coerced to
    its type and checked by its rule; ParameterError naming the type or the rule."""
    raw = _default_for_declare(raw)
    value = coerce(raw, spec.ros_type)
    rule = type_rule(value, spec.ros_type)
    if rule is not None:
        raise ParameterError(spec.name, raw, rule)
    spec.validate(value)
    return value


def declare(node: Node, specs: Iterable[Spec]) -> dict[str, Any]:
    """Declare every spec on ``node`` (statically typed, see :meth:`Spec.descriptor`) and
    return the validated start-up values.

    A start-up value (parameters file, ``-p``, ``parameter_overrides``) is coerced to the
    declared type and checked by its rule before rclpy sees it, so that a wrong one raises
    ParameterError naming the parameter, the value and the type or rule it broke.
    """
    specs = list(specs)
    reg = node_specs(node)
    overrides = getattr(node, "_parameter_overrides", {}) or {}
    for s in specs:
        if node.has_parameter(s.name):
            continue
        raw = overrides[s.name].value if s.name in overrides else s.default
        value = start_value(s, raw)
        note = text_number_note(s.name, raw, value)
        if note:
            node.get_logger().info(note)
        reg[s.name] = s
        if isinstance(value, list) and not value:
            # rclpy infers a type from the value, and an empty list has none: declare the
            # type, then set the empty value with it (an empty list keeps its type).
            # A read-only one gets its descriptor after that set (rclpy refuses the set).
            writable = s.descriptor()
            writable.read_only = False
            node.declare_parameter(s.name, s.ros_type, writable, ignore_override=True)
            Node.set_parameters(node, [Parameter(s.name, s.ros_type, [])])  # not a user set
            if s.read_only:
                node.set_descriptor(s.name, s.descriptor())
        else:
            node.declare_parameter(s.name, value, s.descriptor(), ignore_override=True)
    return validate_all(specs, {s.name: node.get_parameter(s.name).value for s in specs})


def validate_all(specs: Iterable[Spec], raw: Mapping[str, Any]) -> dict[str, Any]:
    """Validate ``raw`` values (by parameter name) against ``specs``; ParameterError on the first
    bad one. Missing names take the spec's default."""
    out: dict[str, Any] = {}
    for s in specs:
        out[s.name] = s.validate(raw.get(s.name, s.default))
    return out


def to_dataclass(cls: type[T], specs: Iterable[Spec], values: Mapping[str, Any],
                 **extra: Any) -> T:
    """Build the frozen config dataclass ``cls`` from validated values (and ``extra``)."""
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    kwargs: dict[str, Any] = {}
    for s in specs:
        key = s.field or s.name
        if key in names:
            kwargs[key] = values[s.name]
    kwargs.update(extra)
    return cls(**kwargs)


def specs_by_name(specs: Iterable[Spec]) -> dict[str, Spec]:
    return {s.name: s for s in specs}


# --------------------------------------------------------------------------------------------
# Run-time changes
# --------------------------------------------------------------------------------------------
Apply = Callable[[dict[str, Any], frozenset[str]], None]


class RuntimeUpdater:
    """Validates run-time ``set_parameters`` and refuses bad values, keeping the old ones.

    ``apply(values, changed)`` receives every parameter's validated value after the change and
    the names that changed. It must build whatever the new values imply *before* switching to
    it (for example construct the new controller, then swap it in), and raise ``ValueError``
    (any subclass) to refuse; its text becomes the refusal reason. Parameters not in
    ``specs`` (``use_sim_time`` and others rclpy owns) pass through: what may not change at
    run time among them is refused by the node's typed set (nodes/base.py ``FROZEN``), which
    also runs the type, read-only and rule checks first; the checks here are the same rules
    for a set that reaches rclpy another way. A set to the value already in
    force (after conversion: 100 and 100.0 are the same) changes nothing: not passed to
    ``apply`` as changed, and when nothing else changed ``apply`` is not called at all.
    """

    def __init__(self, node: Node, specs: Iterable[Spec], values: Mapping[str, Any],
                 apply: Apply) -> None:
        self._node = node
        self._specs = specs_by_name(specs)
        self._values = dict(values)
        self._apply = apply
        self.refusals = 0
        self.last_refusal = ""
        node.add_on_set_parameters_callback(self._on_set)
        # The node's typed set (nodes/base.py) reports its own refusals through this one.
        node._gpcleg_updater = self  # type: ignore[attr-defined]

    @property
    def values(self) -> dict[str, Any]:
        """The validated values currently in force."""
        return dict(self._values)

    def refuse(self, reason: str) -> SetParametersResult:
        """Count, log (WARN) and return a refusal; quiet while the node tries several keys
        as one change (nodes/base.py), whose refusal is then reported key by key."""
        if getattr(self._node, "_parameter_trial", False):
            return SetParametersResult(successful=False, reason=reason)
        self.refusals += 1
        self.last_refusal = reason
        self._node.get_logger().warning(f"set_parameters refused: {reason}")
        return SetParametersResult(successful=False, reason=reason)

    def _on_set(self, params: list[Parameter]) -> SetParametersResult:
        new = dict(self._values)
        changed: set[str] = set()
        for p in params:
            spec = self._specs.get(p.name)
            if spec is None:
                continue
            if spec.read_only:
                return self.refuse(f"parameter '{p.name}' is read-only (set it at start-up)")
            try:
                new[p.name] = spec.validate(p.value)
            except ParameterError as exc:
                return self.refuse(str(exc))
            if p.name in self._values and new[p.name] == self._values[p.name]:
                continue  # the value already in force (after conversion): nothing changes
            changed.add(p.name)
        if not changed:
            return SetParametersResult(successful=True)
        try:
            self._apply(new, frozenset(changed))
        except ValueError as exc:
            return self.refuse(str(exc))
        except Exception as exc:  # noqa: BLE001 - a set must never end the node (MemoryError...)
            return self.refuse(f"{', '.join(sorted(changed))}: the change failed with "
                                f"{type(exc).__name__}: {exc}; nothing changed")
        self._values = new
        return SetParametersResult(successful=True)


def _is_array(v: Any) -> bool:
    return isinstance(v, (list, tuple)) or type(v).__name__ == "array"


def same_value(a: Any, b: Any) -> bool:
    """Whether two parameter values are the same value (arrays by their items)."""
    if _is_array(a) or _is_array(b):
        return _is_array(a) and _is_array(b) and list(a) == list(b)
    if isinstance(a, bool) or isinstance(b, bool):
        return type(a) is type(b) and a == b
    return a == b


def describe(specs: Iterable[Spec]) -> list[tuple[str, str, str, str]]:
    """(name, unit, default, description) rows, e.g. for README tables."""
    rows = []
    for s in specs:
        rows.append((s.name, s.unit, _show(s.default), s.description))
    return rows


# --------------------------------------------------------------------------------------------
# Parameter files: unknown keys, missing sections
# --------------------------------------------------------------------------------------------
#: Parameters rclpy declares on every node itself (and the prefix of its QoS overrides).
RCLPY_PARAMETERS = frozenset({"use_sim_time", "start_type_description_service"})
RCLPY_PREFIXES = ("qos_overrides.",)


class ParameterFileError(ParameterError):
    """A parameters file was refused (unknown key, unreadable YAML); the text says which key,
    which file and section, and the nearest known names. A ParameterError, so every
    executable exits with code 2 through the usual path."""

    def __init__(self, message: str, *, name: str = "", path: str = "",
                 suggestions: Sequence[str] = ()) -> None:
        ValueError.__init__(self, message)
        self.name = name
        self.value = None
        self.rule = message
        self.path = path
        self.suggestions = tuple(suggestions)


@dataclass(frozen=True)
class ParamsSection:
    """One ``<node>: ros__parameters:`` section of a parameters file."""

    path: str                 # the file, as given on the command line
    name: str                 # the section name as written ("gpc_hip", "/**", "/ns/gpc_hip")
    params: tuple[str, ...]   # its parameter names, nested maps flattened with "."
    values: tuple[Any, ...] = ()  # their values as YAML reads them, in the same order

    @property
    def wildcard(self) -> bool:
        return "*" in self.name

    def applies_to(self, fqn: str) -> bool:
        """Whether rcl gives this section to the node ``fqn`` (rclpy's own rule: a leading
        "/" is added, then "/*" -> one name token, "/**" -> any number, full match)."""
        name = self.name if self.name.startswith("/") else "/" + self.name
        return re.fullmatch(name.replace("/*", r"(/\w+)"), fqn) is not None


def _flatten(prefix: str, body: Any, out: list[tuple[str, Any]]) -> None:
    if isinstance(body, dict) and body:
        for k, v in body.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, out)
    elif prefix:
        out.append((prefix, body))


def read_params_file(path: str | os.PathLike[str]) -> list[ParamsSection]:
    """The sections of a ROS 2 parameters file (nested namespaces joined with "/"), or
    ParameterFileError naming the file when it cannot be read or parsed."""
    p = str(path)
    try:
        with open(p, encoding="utf-8") as f:
            doc = yaml.safe_load(f)
    except OSError as exc:
        raise ParameterFileError(f"parameters file '{p}' cannot be read: {exc.strerror or exc}",
                                 path=p) from None
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        text = " ".join(str(exc).split())
        raise ParameterFileError(f"parameters file '{p}' is not valid YAML: {text}",
                                 path=p) from None
    if doc is None:
        return []
    if not isinstance(doc, dict):
        raise ParameterFileError(f"parameters file '{p}': expected a mapping of node sections "
                                 f"('<node>: ros__parameters: ...'), got a "
                                 f"{type(doc).__name__}", path=p)
    sections: list[ParamsSection] = []

    def walk(names: list[str], body: Any) -> None:
        if not isinstance(body, dict):
            return
        for key, value in body.items():
            if key == "ros__parameters":
                out: list[tuple[str, Any]] = []
                _flatten("", value, out)
                sections.append(ParamsSection(p, "/".join(names), tuple(k for k, _ in out),
                                              tuple(v for _, v in out)))
            else:
                walk(names + [str(key).strip("/")] if str(key) != "/" else names, value)

    for key, value in doc.items():
        key = str(key)
        walk([key.rstrip("/")] if key.startswith("/") else [key], value)
    return sections


def params_files_in_args(args: Sequence[str] | None) -> list[str]:
    """``--params-file PATH`` values of an argument list, in order (ROS arguments only: after
    ``--ros-args``, up to ``--``)."""
    out: list[str] = []
    ros = False
    items = list(args or [])
    i = 0
    while i < len(items):
        a = items[i]
        if a == "--ros-args":
            ros = True
        elif a == "--":
            ros = False
        elif ros and a == "--params-file" and i + 1 < len(items):
            out.append(items[i + 1])
            i += 1
        i += 1
    return out


def _rcl_ctypes() -> Any:
    """gpcleg_ros.rcl_ctypes, once rclpy has loaded librcl (it binds rclpy's copy)."""
    import rclpy.impl.implementation_singleton  # noqa: F401  (loads rcl first)

    from gpcleg_ros import rcl_ctypes
    return rcl_ctypes


def _loosely_equal(a: Any, b: Any) -> bool:
    """Whether rcl's and YAML's reading of one value agree (numbers by value: YAML 1.1 reads
    ``1e-4`` as text, rcl as a double)."""
    def norm(v: Any) -> Any:
        if _is_array(v):
            return [norm(x) for x in v]
        if isinstance(v, bool) or v is None:
            return v
        try:
            return float(v)
        except (TypeError, ValueError):
            return v
    return norm(a) == norm(b)


def shadowed_overrides(node: Node, sections: Sequence[ParamsSection]) -> list[str]:
    """Warnings for plain ``-p name:=value`` overrides that are not in force on ``node``.

    rcl merges every ``--params-file`` and ``-p`` into one entry per node name, the entries
    in the order their names first appear, and rclpy applies a node every entry that matches
    it in that order. A plain ``-p`` joins the ``/**`` entry; when a parameters file has a
    ``/**`` section before the node's own (the shipped configs set the motors there), the
    node's section comes later and wins over the ``-p``. ``-p <node>:name:=value`` joins the
    node's entry after the file and wins. ``sections``: those of the node's files (to tell a
    ``-p`` from a file's own ``/**`` value)."""
    try:
        merged = _rcl_ctypes().context_param_overrides(node.context)
    except (OSError, AttributeError, RuntimeError, TypeError):
        return []  # nothing to compare with: no warning rather than a wrong one
    fqn = node.get_fully_qualified_name()
    overrides = getattr(node, "_parameter_overrides", {}) or {}
    file_wild: dict[str, Any] = {}
    file_exact: dict[str, ParamsSection] = {}
    for sec in sections:
        if sec.applies_to(fqn):
            for k, v in zip(sec.params, sec.values):
                if sec.wildcard:
                    file_wild[k] = v
                else:
                    file_exact[k] = sec
    out = []
    for entry, params in merged:
        if "*" not in entry or not ParamsSection("", entry, ()).applies_to(fqn):
            continue
        for key, value in params:
            if key in file_wild and _loosely_equal(file_wild[key], value):
                continue  # the file's own wildcard value, not a -p
            final = overrides.get(key)
            # both read by rcl: compared as values (the loose compare is for YAML's reading)
            if final is None or same_value(final.value, value) or key not in file_exact:
                continue
            sec = file_exact[key]
            out.append(f"-p {key}:={value!r} is not in force: section '{sec.name}' of "
                       f"{sec.path} sets {key} = {final.value!r}, and a plain -p joins the "
                       f"'/**' section, which rcl applies before a node's own section; write "
                       f"-p {node.get_name()}:{key}:={value!r} (or give a later "
                       "--params-file) to override the file")
    return out


def _nearest(name: str, names: Iterable[str]) -> list[str]:
    return difflib.get_close_matches(name, sorted(set(names)), n=3, cutoff=0.6)


def _is_rclpy_name(name: str) -> bool:
    return name in RCLPY_PARAMETERS or name.startswith(RCLPY_PREFIXES)


def check_parameter_files(node: Node, own: Iterable[str], known: Iterable[str], *,
                          cli_args: Sequence[str] | None = None,
                          use_global_arguments: bool = True,
                          files: Sequence[str] | None = None) -> list[str]:
    """Refuse parameter-file keys that nothing uses; report a node without a section.

    ``own``: the names the node declares; ``known``: every parameter name of every node of
    the package (rclpy's own are added to both). The files are those of the context
    (``rclpy.init(args=...)``, see ``rcl_ctypes.context_params_files``) when
    ``use_global_arguments``,
    then the node's ``cli_args`` (the constructor's), unless ``files`` is given.

    - a key in a section that names this node exactly (``gpc_hip``, ``/gpc_hip``,
      ``/ns/gpc_hip``) must be one of ``own``;
    - a key in a wildcard section that reaches it (``/**``, ``/*``, ``/**/gpc_hip``) must be
      one of ``known`` (such a section reaches every node, and each declares only what it
      uses: the plant both motors, a controller its joint's, so only a key no node knows is
      an error);
    - any other override (``-p name:=value``, constructor ``parameter_overrides``) must be
      one of ``known`` too.

    Raises ParameterFileError listing every offending key with its file, section and nearest
    names. Returns the warnings (also logged): a node given parameters files none of which
    has a section of its own.
    """
    own_set = set(own) | set(RCLPY_PARAMETERS)
    known_set = set(known) | own_set
    fqn = node.get_fully_qualified_name()
    problems: list[tuple[str, str, list[str]]] = []  # (name, text, suggestions)
    seen_keys: set[str] = set()
    if files is None:
        files = []
        if use_global_arguments:
            try:
                files += _rcl_ctypes().context_params_files(node.context)
            except (OSError, AttributeError, RuntimeError, ValueError) as exc:
                node.get_logger().warning(
                    f"cannot read the --params-file list of the context ({exc}): parameter "
                    "files given to rclpy.init are checked only against every node's names")
        files += params_files_in_args(cli_args)
    all_sections: list[ParamsSection] = []
    for path in files:
        all_sections += read_params_file(path)
    own_found = False
    for sec in all_sections:
        if not sec.applies_to(fqn):
            continue
        exact = not sec.wildcard
        own_found = own_found or exact
        for key in sec.params:
            seen_keys.add(key)
            if _is_rclpy_name(key) or key in (own_set if exact else known_set):
                continue
            where = f"section '{sec.name}' of {sec.path}"
            if exact:
                sugg = _nearest(key, own_set)
                why = f"node {fqn} has no such parameter"
                if key in known_set:
                    why += " (another gpcleg_ros node has: wrong section?)"
            else:
                sugg = _nearest(key, known_set)
                why = f"no gpcleg_ros node has such a parameter (a '{sec.name}' section " \
                      "reaches every node)"
            problems.append((key, f"parameter '{key}' in {where} is unknown: {why}", sugg))
    overrides = getattr(node, "_parameter_overrides", {}) or {}
    for key in overrides:
        if key in seen_keys or _is_rclpy_name(key) or key in known_set:
            continue
        problems.append((key, f"parameter '{key}' (given as an override: -p {key}:=..., or "
                              f"parameter_overrides) is unknown: no gpcleg_ros node has such a "
                              f"parameter", _nearest(key, known_set)))
    if problems:
        lines = []
        for _key, text, sugg in problems:
            hint = ("; nearest known names: " + ", ".join(f"'{s}'" for s in sugg)) if sugg \
                else "; no known name is close (see the README's Parameters tables)"
            lines.append(text + hint)
        raise ParameterFileError("\n  ".join(lines), name=problems[0][0],
                                 path=next((f for f in files), ""),
                                 suggestions=problems[0][2])
    warnings: list[str] = []
    for text in shadowed_overrides(node, all_sections) if files else []:
        warnings.append(text)
        node.get_logger().warning(text)
    if files and not own_found:
        names = [s.name for s in all_sections]
        wild = [s.name for s in all_sections if s.wildcard and s.applies_to(fqn)]
        node_name = node.get_name()
        near = _nearest(node_name, [n.lstrip("/") for n in names if "*" not in n])
        text = (f"no section for '{node_name}' in {', '.join(files)} (sections: "
                f"{', '.join(dict.fromkeys(names)) or 'none'}"
                + (f"; nearest: {', '.join(repr(n) for n in near)}" if near else "")
                + "): running on defaults"
                + (f" and the {', '.join(repr(w) for w in dict.fromkeys(wild))} section"
                   if wild else ""))
        warnings.append(text)
        node.get_logger().warning(text)
    return warnings
