"""Simulated people: the distributions participants are drawn from, one draw per person.

A study has people in it: one walks fast and another slowly, one reacts quickly, one holds the
object stiffly, one bows the path, one breaks a diagonal into x then y. ``Population.person``
draws one person's ``LeaderParams`` from the distributions below (a log-normal pace factor that
scales the planned durations, a person's own mean reaction time, grip stiffness and push limit,
path wobble and diagonal-splitting habit); within a person, every task still varies
(``duration_sd``, the reaction time's SD, the force noise). The robot-side causes the paper
names (the wheels' start-stop reorientation, the bellows' directional bias, x/y stiffness) are
in the plant (``PlantParams.k_y_scale``, ``bellows_bias``) and in the wheel strategy.

The values come from ``population.yaml`` beside this file, written by the fit
(``python -m comanip.calibrate``, docs/simulation.md) with its provenance and residuals.
Pure apart from ``load_population`` reading that file.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from gateway.config import ConfigError, LeaderParams, PlantParams

__all__ = ["DEFAULT_POPULATION", "FREE_PARAMETERS", "Population", "load_population", "save_population"]

DEFAULT_POPULATION = Path(__file__).with_name("population.yaml")

# What the fit may change (Population fields and the plant's direction effects), in the fit's order.
FREE_PARAMETERS: tuple[str, ...] = (
    "duration_base_s", "duration_per_m_s", "force_max_n", "k_y_scale", "bellows_bias", "pace_sd", "duration_sd",
    "wobble",
)


@dataclass(frozen=True)
class Population:
    """Distributions of the simulated participants (population values; one person is one draw)."""

    duration_base_s: float = 3.0  # median planned duration of a move: base + per_m * path length
    duration_per_m_s: float = 1.5
    pace_sd: float = 0.2  # between people: SD of log(pace factor), which scales both terms
    duration_sd: float = 0.12  # within a person: the planned duration's relative SD from task to task
    reaction_mean_s: float = 0.35  # population mean of a person's mean reaction time
    reaction_between_sd_s: float = 0.06  # its SD between people
    reaction_within_sd_s: float = 0.08  # a person's SD from task to task
    k_hand_sd: float = 0.25  # SD of log(grip stiffness factor) on LeaderParams.k_hand and c_hand
    force_max_n: float = 40.0  # population mean of the push limit
    force_max_sd_n: float = 6.0
    wobble: float = 0.0  # population mean of a person's path wobble (LeaderParams.wobble)
    wobble_between_sd: float = 0.5  # relative SD of a person's wobble around the mean
    split_diagonal: float = 0.0  # population mean of a person's probability of x-then-y on a diagonal
    split_concentration: float = 4.0  # Beta(mean * c, (1 - mean) * c): small c, people differ more
    k_y_scale: float = 1.0  # robot side, into PlantParams
    bellows_bias: float = 0.0
    provenance: dict[str, Any] = dataclasses.field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        for name in ("duration_base_s", "force_max_n", "k_y_scale", "split_concentration"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"population.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("duration_per_m_s", "pace_sd", "duration_sd", "reaction_mean_s", "reaction_between_sd_s",
                     "reaction_within_sd_s", "k_hand_sd", "force_max_sd_n", "wobble", "wobble_between_sd"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"population.{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0.0 <= self.split_diagonal <= 1.0:
            raise ConfigError(f"population.split_diagonal is a probability, got {self.split_diagonal!r}")
        if not self.bellows_bias > -1.0:
            raise ConfigError(f"population.bellows_bias must be > -1, got {self.bellows_bias!r}")

    def person(self, rng: np.random.Generator, base: LeaderParams | None = None) -> LeaderParams:
        """One participant drawn from the population (the other LeaderParams fields from `base`)."""
        b = base or LeaderParams()
        pace = math.exp(rng.normal(0.0, self.pace_sd))
        grip = math.exp(rng.normal(0.0, self.k_hand_sd))
        reaction = max(0.15, rng.normal(self.reaction_mean_s, self.reaction_between_sd_s))
        force = max(15.0, rng.normal(self.force_max_n, self.force_max_sd_n))
        wobble = self.wobble * max(0.0, 1.0 + rng.normal(0.0, self.wobble_between_sd))
        split = 0.0
        if self.split_diagonal > 0.0:
            c = self.split_concentration
            split = self.split_diagonal if self.split_diagonal >= 1.0 else float(
                rng.beta(self.split_diagonal * c, (1.0 - self.split_diagonal) * c))
        return dataclasses.replace(
            b, duration_base_s=self.duration_base_s * pace, duration_per_m_s=self.duration_per_m_s * pace,
            duration_sd=self.duration_sd, reaction_s=(reaction, self.reaction_within_sd_s),
            k_hand=b.k_hand * grip, c_hand=b.c_hand * math.sqrt(grip), force_max=force, wobble=wobble,
            split_diagonal=split)

    def plant(self, base: PlantParams | None = None) -> PlantParams:
        """The plant with this population's robot-side direction effects."""
        return dataclasses.replace(base or PlantParams(), k_y_scale=self.k_y_scale, bellows_bias=self.bellows_bias)

    def with_values(self, **values: float) -> Population:
        return dataclasses.replace(self, **values)


def load_population(path: Path = DEFAULT_POPULATION) -> Population:
    """The population in a YAML file (`values:` the fields, `provenance:` how they were found)."""
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"{path}: cannot read the population: {exc}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("values"), dict):
        raise ConfigError(f"{path}: expected a mapping with a `values:` mapping")
    known = {f.name for f in dataclasses.fields(Population)} - {"provenance"}
    unknown = sorted(set(doc["values"]) - known)
    if unknown:
        raise ConfigError(f"{path}: values: unknown field(s) {unknown}, expected some of {sorted(known)}")
    try:
        values = {k: float(v) for k, v in doc["values"].items()}
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{path}: values: every value must be a number ({exc})") from None
    return Population(**values, provenance=dict(doc.get("provenance") or {}))


def save_population(pop: Population, path: Path, header: str) -> None:
    """Write `pop` as `load_population` reads it, with `header` as a comment on top."""
    values = {f.name: getattr(pop, f.name) for f in dataclasses.fields(Population) if f.name != "provenance"}
    text = "".join(f"# {line}\n" if line else "#\n" for line in header.splitlines())
    text += yaml.safe_dump({"values": {k: round(float(v), 6) for k, v in values.items()},
                            "provenance": pop.provenance}, sort_keys=False, allow_unicode=True)
    path.write_text(text, encoding="utf-8")
