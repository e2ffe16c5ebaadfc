"""The population study's grid file: axes, patients, cases (gpcleg_ros.study runs them).

A grid names the axes (gait subject-sides, patients, stride times, configs, controllers);
``load_grid`` validates it, naming the bad key and value (``StudyError``), and expands it into
cases, each with its whole parameters file (the config plus the case's ``leg.*`` for leg_plant
and ``subject``/``side``/``stride_time_s`` for gait_reference) and the part of it the
identification reads.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from gpcleg_ros import experiment
from gpcleg_ros.core.gait import SIDES, GaitReference
from gpcleg_ros.core.leg import LegParams, LegParamsError

#: The leg parameters a patient sets (``leg.<name>`` of leg_plant), Table 1a order.
LEG_FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(LegParams))

#: Named patients, as scale factors on the config's leg (Table 1a in the shipped configs).
PATIENT_PRESETS: dict[str, dict[str, float]] = {
    "nominal": {},
    "light": {"m1_kg": 0.8, "m2_kg": 0.8, "I1_kgm2": 0.8, "I2_kgm2": 0.8},
    "heavy": {"m1_kg": 1.3, "m2_kg": 1.3, "I1_kgm2": 1.3, "I2_kgm2": 1.3},
    "long_shank": {"lc2_m": 1.2, "I2_kgm2": 1.44},
    "high_friction": {"b1_Nms": 2.0, "b2_Nms": 2.0, "fc1_Nm": 2.0, "fc2_Nm": 2.0},
}
#: Why each preset has its values (the report lists them).
PRESET_REASONS: dict[str, str] = {
    "nominal": "the config's leg as it is (Table 1a in the shipped configs)",
    "light": "segment masses and their own inertias x 0.8: at a fixed height they scale with "
             "body mass (anthropometric tables give segment masses as fractions of it, e.g. "
             "Winter 2009, Table 4.1), so about a 56 kg patient against a 70 kg one",
    "heavy": "segment masses and inertias x 1.3: about a 91 kg patient (and the 'heavy' leg "
             "of test_experiment's identification check)",
    "long_shank": "a 20 % longer shank: its centre of mass 20 % further from the knee "
                  "(lc2 x 1.2) and, at the same mass, its inertia about that centre x 1.2^2 "
                  "= 1.44 (I ~ m L^2): a tall patient's limb",
    "high_friction": "viscous and Coulomb friction of both joints x 2: friction is the least "
                     "certain part of the leg (the paper identified b1, b2 51 % and 174 % "
                     "above Table 1a) and grows with worn bearings, seals and cold lubricant",
}
CONTROLLERS = ("gpc", "pid")
GRID_KEYS = ("description", "gait", "patients", "stride_time_s", "configs", "controllers",
             "strides", "bags")
#: Stride times outside human walking are refused: the fastest walking strides are about
#: 0.8 s, the slowest about 2 s (running is not in the shipped gait data); a much shorter
#: stride also makes reference accelerations the controllers refuse as implausible.
STRIDE_RANGE_S = (0.5, 3.0)
#: Sections of a config the identification reads (leg_plant and identifier nodes, and the
#: wildcard section that reaches them); the rest cannot change the model.
IDENTIFICATION_SECTIONS = ("/**", "leg_plant", "/leg_plant", "identifier", "/identifier")

class StudyError(ValueError):
    """A bad grid file or argument; the message names the key and the value."""


# ---------------------------------------------------------------------------------------------
# The grid
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Gait:
    """A gait reference: a shipped subject and side, or the mean gait (subject "")."""

    subject: str
    side: str

    @property
    def label(self) -> str:
        return f"{self.subject} {self.side}" if self.subject else "mean"


@dataclass(frozen=True)
class Patient:
    """A patient: scale factors on the config's leg, then explicit values (``leg.*``)."""

    name: str
    scale: tuple[tuple[str, float], ...] = ()
    leg: tuple[tuple[str, float], ...] = ()

    def resolve(self, base: LegParams) -> LegParams:
        """The patient's leg on a config whose leg is ``base``; LegParamsError if invalid."""
        values = {n: float(getattr(base, n)) for n in LEG_FIELDS}
        for n, f in self.scale:
            values[n] *= f
        values.update(dict(self.leg))
        return LegParams(**values)

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "scale": dict(self.scale), "leg": dict(self.leg)}


@dataclass(frozen=True)
class ConfigSpec:
    """A config as named in the grid (``label``) and the file it is."""

    label: str
    path: Path


@dataclass(frozen=True)
class Case:
    """One combination of the grid; ``params_text`` is its whole parameters file."""

    gait: Gait
    patient: Patient
    stride_time_s: float
    config: ConfigSpec
    leg: LegParams
    rate_hz: float
    params_text: str
    identification_text: str

    @property
    def id(self) -> str:
        # Commas, not bars: the id goes into Markdown tables.
        return (f"{self.gait.label}, {self.patient.name}, {self.stride_time_s:g} s, "
                f"{self.config.label}")


@dataclass(frozen=True)
class Grid:
    """A validated study file."""

    path: Path
    description: str
    gaits: tuple[Gait, ...]
    patients: tuple[Patient, ...]
    stride_times_s: tuple[float, ...]
    configs: tuple[ConfigSpec, ...]
    controllers: tuple[str, ...]
    strides: float
    bags: bool
    cases: tuple[Case, ...]

    def to_json(self) -> dict[str, Any]:
        return {"study_file": str(self.path), "description": self.description,
                "gait": [g.label for g in self.gaits],
                "patients": [p.to_json() for p in self.patients],
                "stride_time_s": list(self.stride_times_s),
                "configs": [{"label": c.label, "path": str(c.path)} for c in self.configs],
                "controllers": list(self.controllers), "strides": self.strides,
                "bags": self.bags, "n_cases": len(self.cases)}


def _nearest(word: str, options: Sequence[str]) -> str:
    near = difflib.get_close_matches(word, list(options), n=3, cutoff=0.6)
    return f" (nearest: {', '.join(repr(n) for n in near)})" if near else ""


def _as_list(key: str, value: Any) -> list[Any]:
    if isinstance(value, list):
        if not value:
            raise StudyError(f"{key}: must not be empty")
        return value
    if isinstance(value, dict):
        raise StudyError(f"{key}: must be a value or a list, got a mapping")
    return [value]


def _number(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        return None
    return float(v)


def parse_gaits(value: Any) -> tuple[Gait, ...]:
    """The ``gait`` axis: 'all' (84 subject-sides), 'mean' or "", 'WBDSnn', 'WBDSnn R'."""
    subjects = GaitReference.subjects()
    out: list[Gait] = []
    for i, item in enumerate(_as_list("gait", value)):
        where = f"gait[{i}] = {item!r}"
        if item is None:
            item = ""
        if not isinstance(item, str):
            raise StudyError(f"{where}: must be a string ('all', 'mean', 'WBDS01' or 'WBDS01 R')")
        words = item.split()
        if not words or words == ["mean"]:
            out.append(Gait("", "R"))
            continue
        if words == ["all"]:
            out += [Gait(s, side) for s in subjects for side in SIDES]
            continue
        if len(words) > 2:
            raise StudyError(f"{where}: expected 'SUBJECT' or 'SUBJECT SIDE', e.g. 'WBDS01 R'")
        if words[0] not in subjects:
            raise StudyError(f"{where}: unknown subject {words[0]!r}; the shipped subjects are "
                             f"{subjects[0]}..{subjects[-1]} ({len(subjects)}), or 'all', "
                             f"'mean'{_nearest(words[0], subjects + ['all', 'mean'])}")
        if len(words) == 2 and words[1] not in SIDES:
            raise StudyError(f"{where}: unknown side {words[1]!r}; must be one of "
                             f"{', '.join(SIDES)}")
        out += [Gait(words[0], s) for s in (words[1:] or SIDES)]
    return tuple(dict.fromkeys(out))  # each gait once, in the order first named


def _leg_mapping(where: str, value: Any, *, scale: bool) -> tuple[tuple[str, float], ...]:
    if not isinstance(value, dict):
        raise StudyError(f"{where}: must be a mapping of leg parameters to "
                         f"{'factors' if scale else 'values'}")
    out = []
    for name, v in value.items():
        if name not in LEG_FIELDS:
            raise StudyError(f"{where}.{name}: unknown leg parameter; the leg parameters are "
                             f"{', '.join(LEG_FIELDS)}{_nearest(str(name), LEG_FIELDS)}")
        x = _number(v)
        if x is None or (scale and x <= 0.0):
            rule = "a finite number > 0" if scale else "a finite number"
            raise StudyError(f"{where}.{name} = {v!r}: must be {rule}")
        out.append((name, x))
    return tuple(out)


def parse_patients(value: Any) -> tuple[Patient, ...]:
    """The ``patients`` axis: preset names or mappings {name, preset, scale, leg}."""
    out: list[Patient] = []
    presets = list(PATIENT_PRESETS)
    for i, item in enumerate(_as_list("patients", value)):
        where = f"patients[{i}]"
        if isinstance(item, str):
            if item not in PATIENT_PRESETS:
                raise StudyError(f"{where} = {item!r}: unknown preset; the presets are "
                                 f"{', '.join(presets)}{_nearest(item, presets)}")
            out.append(Patient(item, tuple(PATIENT_PRESETS[item].items())))
            continue
        if not isinstance(item, dict):
            raise StudyError(f"{where} = {item!r}: must be a preset name or a mapping with "
                             "'name' and any of 'preset', 'scale', 'leg'")
        unknown = [k for k in item if k not in ("name", "preset", "scale", "leg")]
        if unknown:
            raise StudyError(f"{where}.{unknown[0]}: unknown key; a patient has 'name', "
                             f"'preset', 'scale', 'leg'{_nearest(str(unknown[0]), ['name', 'preset', 'scale', 'leg'])}")
        name = item.get("name")
        if not isinstance(name, str) or not name.strip():
            raise StudyError(f"{where}: a patient given as a mapping needs a 'name' (a string)")
        preset = item.get("preset", "nominal")
        if preset not in PATIENT_PRESETS:
            raise StudyError(f"{where}.preset = {preset!r}: unknown preset; the presets are "
                             f"{', '.join(presets)}{_nearest(str(preset), presets)}")
        factors = dict(PATIENT_PRESETS[preset])
        for n, f in _leg_mapping(f"{where}.scale", item.get("scale", {}), scale=True):
            factors[n] = factors.get(n, 1.0) * f
        leg = _leg_mapping(f"{where}.leg", item.get("leg", {}), scale=False)
        out.append(Patient(name.strip(), tuple(factors.items()), leg))
    names = [p.name for p in out]
    for i, n in enumerate(names):
        if n in names[:i]:
            raise StudyError(f"patients[{i}]: name {n!r} is used twice")
    return tuple(out)


def parse_stride_times(value: Any) -> tuple[float, ...]:
    lo, hi = STRIDE_RANGE_S
    out = []
    for i, v in enumerate(_as_list("stride_time_s", value)):
        x = _number(v)
        if x is None or not lo <= x <= hi:
            raise StudyError(f"stride_time_s[{i}] = {v!r}: must be a number of seconds in "
                             f"[{lo:g}, {hi:g}] (human walking strides)")
        out.append(x)
    return tuple(dict.fromkeys(out))


def parse_configs(value: Any, base_dir: Path) -> tuple[ConfigSpec, ...]:
    """``configs``: shipped names or parameters files (relative to the study file, then to
    the current directory)."""
    out = []
    for i, v in enumerate(_as_list("configs", value)):
        where = f"configs[{i}] = {v!r}"
        if not isinstance(v, str) or not v:
            raise StudyError(f"{where}: must be one of {', '.join(experiment.CONFIGS)} or the "
                             "path of a parameters YAML file")
        path = None
        if v in experiment.CONFIGS:
            path = experiment.resolve_config(v)
        else:
            for cand in (base_dir / v, Path(v)):
                if cand.suffix in (".yaml", ".yml") and cand.is_file():
                    path = cand.resolve()
                    break
        if path is None:
            raise StudyError(f"{where}: neither one of {', '.join(experiment.CONFIGS)} nor a "
                             f"YAML file (looked for {base_dir / v} and {Path(v).resolve()})"
                             f"{_nearest(v, experiment.CONFIGS)}")
        try:
            doc = yaml.safe_load(path.read_text(encoding="utf-8"))
        except (OSError, yaml.YAMLError) as exc:
            raise StudyError(f"{where}: cannot read {path} as YAML: {exc}") from None
        if not isinstance(doc, dict):
            raise StudyError(f"{where}: {path} is not a parameters file (a mapping of node "
                             "sections)")
        out.append(ConfigSpec(v, path))
    return tuple(dict.fromkeys(out))


def parse_controllers(value: Any) -> tuple[str, ...]:
    out = []
    for i, v in enumerate(_as_list("controllers", value)):
        if v not in CONTROLLERS:
            raise StudyError(f"controllers[{i}] = {v!r}: unknown controller; must be one of "
                             f"{', '.join(CONTROLLERS)}")
        out.append(v)
    return tuple(c for c in CONTROLLERS if c in out)  # gpc first, as experiment runs them


def _section(doc: dict[str, Any], node: str) -> dict[str, Any]:
    """The ros__parameters of ``node``'s section in a parameters document (made if absent)."""
    key = node if node in doc or f"/{node}" not in doc else f"/{node}"
    body = doc.setdefault(key, {})
    if not isinstance(body, dict):
        body = doc[key] = {}
    params = body.get("ros__parameters")
    if not isinstance(params, dict):
        params = body["ros__parameters"] = {}
    return params


def case_documents(config_doc: dict[str, Any], leg: dict[str, float], gait: Gait,
                   stride_time_s: float) -> tuple[dict[str, Any], dict[str, Any]]:
    """The case's parameters document (the config with ``leg.*`` set for leg_plant and the
    gait for gait_reference) and its identification document (the sections the
    identification reads, :data:`IDENTIFICATION_SECTIONS`)."""
    doc = copy.deepcopy(config_doc)
    _section(doc, "leg_plant").update({f"leg.{n}": float(v) for n, v in leg.items()})
    _section(doc, "gait_reference").update(
        {"subject": gait.subject, "side": gait.side, "stride_time_s": float(stride_time_s)})
    ident = {k: v for k, v in doc.items() if k in IDENTIFICATION_SECTIONS}
    return doc, ident


def _yaml_text(doc: dict[str, Any], header: str) -> str:
    # safe_dump writes each float as its repr (round-trips exactly) and keeps floats floats
    # (rcl refuses lists mixing ints and floats).
    return "".join(f"# {line}\n" for line in header.splitlines()) + \
        yaml.dump(doc, Dumper=_DUMPER, sort_keys=False)


# libyaml's emitter when PyYAML has it (the full grid's 252 files: 0.3 s instead of 2 s).
_DUMPER = getattr(yaml, "CSafeDumper", yaml.SafeDumper)


def load_grid(path: str | Path) -> Grid:
    """Read and validate a study file; StudyError names the bad key and value."""
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise StudyError(f"study file {path}: cannot read: {exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        raise StudyError(f"study file {path}: not valid YAML: {exc}") from None
    if not isinstance(doc, dict):
        raise StudyError(f"study file {path}: must be a mapping of the axes "
                         f"({', '.join(GRID_KEYS[1:])}), got {type(doc).__name__}")
    for k in doc:
        if k not in GRID_KEYS:
            raise StudyError(f"study file {path}: unknown key {k!r}; the keys are "
                             f"{', '.join(GRID_KEYS)}{_nearest(str(k), GRID_KEYS)}")
    gaits = parse_gaits(doc.get("gait", "mean"))
    patients = parse_patients(doc.get("patients", "nominal"))
    strides_s = parse_stride_times(doc.get("stride_time_s", 1.09))
    configs = parse_configs(doc.get("configs", "paper_100hz"), path.resolve().parent)
    controllers = parse_controllers(doc.get("controllers", list(CONTROLLERS)))
    n = _number(doc.get("strides", 10.0))
    if n is None or n <= 1.0:
        raise StudyError(f"strides = {doc.get('strides')!r}: must be a number > 1 (the "
                         "metrics start after the first stride)")
    bags = doc.get("bags", False)
    if not isinstance(bags, bool):
        raise StudyError(f"bags = {bags!r}: must be true or false")
    description = doc.get("description", "")
    if not isinstance(description, str):
        raise StudyError(f"description = {description!r}: must be a string")

    cases = []
    for ci, cfg in enumerate(configs):
        config_doc = yaml.safe_load(cfg.path.read_text(encoding="utf-8"))
        try:
            base = experiment.config_leg(cfg.path)
            rate = float(experiment.node_parameters(cfg.path, "leg_plant").get("rate_hz", 100.0))
        except (ValueError, TypeError, AttributeError) as exc:
            raise StudyError(f"configs[{ci}] = {cfg.label!r}: its leg_plant section does not "
                             f"give a valid leg and rate_hz: {exc}") from None
        for pi, patient in enumerate(patients):
            try:
                leg = patient.resolve(base)
            except LegParamsError as exc:
                raise StudyError(f"patients[{pi}] ({patient.name!r}) on config "
                                 f"{cfg.label!r}: {exc}") from None
            # Only the fields the patient changes are written: a nominal case is the config.
            changed = {n: getattr(leg, n) for n in LEG_FIELDS
                       if getattr(leg, n) != getattr(base, n)}
            ident_text = ""
            for stride in strides_s:
                for gait in gaits:
                    case_doc, ident_doc = case_documents(config_doc, changed, gait, stride)
                    head = (f"gpcleg_ros study case: gait {gait.label}, patient {patient.name}, "
                            f"stride {stride:g} s, config {cfg.label}\n"
                            "run alone: experiment --config <this file>")
                    # The same for every gait and stride of this patient and config.
                    ident_text = ident_text or _yaml_text(
                        ident_doc, "gpcleg_ros study: what the identification reads "
                                   "(/**, leg_plant, identifier)")
                    cases.append(Case(gait, patient, stride, cfg, leg, rate,
                                      _yaml_text(case_doc, head), ident_text))
    return Grid(path.resolve(), description, gaits, patients, strides_s, configs, controllers,
                n, bags, tuple(cases))
