"""The hyperparameters of a Langevin step: validation (errors name the key) and the thermostat's
coefficients of each scheme."""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from functools import cached_property
from typing import Any

__all__ = ["KEYS", "SCHEMES", "Hyper", "fingerprint", "parse", "real_number"]

SCHEMES = ("baoa", "paper")
KEYS = ("dt", "temperature", "friction", "mass", "bounds", "scheme")
"""The keys of a param group that define its step."""


@dataclass(frozen=True)
class Hyper:
    """Validated hyperparameters of one step (k_B = 1; friction is a rate per unit time)."""

    dt: float
    temperature: float
    friction: float
    mass: float
    bounds: tuple[float, float] | None
    scheme: str

    @cached_property
    def damping(self) -> float:
        """The thermostat's factor on v: exp(-friction dt) for baoa, 1 - friction dt/m for paper."""
        if self.scheme == "baoa":
            return math.exp(-self.friction * self.dt)
        return 1.0 - self.friction * self.dt / self.mass

    @cached_property
    def noise_std(self) -> float:
        """The standard deviation of the thermostat's noise term added to v.

        baoa: sqrt((1 - a^2) kT/m), the exact Ornstein-Uhlenbeck step (expm1 keeps 1 - a^2
        accurate at friction dt ~ 1e-5); paper: dt/m sqrt(friction (2 - friction) kT).
        """
        kt, gamma, dt, m = self.temperature, self.friction, self.dt, self.mass
        if self.scheme == "baoa":
            return math.sqrt(-math.expm1(-2.0 * gamma * dt) * kt / m)
        return dt / m * math.sqrt(gamma * (2.0 - gamma) * kt)

    @cached_property
    def kick(self) -> float:
        """The factor on grad (dE/dx) in the velocity update: -dt/m."""
        return -self.dt / self.mass

    @cached_property
    def drift(self) -> float:
        """The length of each drift: dt/2 (baoa drifts twice) or dt (paper)."""
        return self.dt / 2 if self.scheme == "baoa" else self.dt


def real_number(value: Any, key: str) -> float:
    """``value`` as a float; a ValueError naming ``key`` unless it is a finite real number."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ValueError(f"{key} must be a finite real number, got {value!r}")
    return float(value)


def parse(group: dict[str, Any]) -> Hyper:
    """Validate the step's keys of a param group (or of keyword arguments); errors name the key."""
    dt = real_number(group["dt"], "dt")
    if dt <= 0:
        raise ValueError(f"dt must be > 0, got {dt!r}")
    temperature = real_number(group["temperature"], "temperature")
    if temperature < 0:
        raise ValueError(f"temperature must be >= 0, got {temperature!r}")
    friction = real_number(group["friction"], "friction")
    if friction < 0:
        raise ValueError(f"friction must be >= 0, got {friction!r}")
    mass = real_number(group["mass"], "mass")
    if mass <= 0:
        raise ValueError(f"mass must be > 0, got {mass!r}")
    scheme = group["scheme"]
    if scheme not in SCHEMES:
        raise ValueError(f"scheme must be one of {SCHEMES}, got {scheme!r}")
    if scheme == "paper":
        if friction >= 2:
            raise ValueError(f"friction must be < 2 for scheme 'paper' (noise ~ sqrt(2 - friction)), got {friction!r}")
        if friction * dt / mass >= 2:
            raise ValueError(f"friction*dt/mass must be < 2 for scheme 'paper', got {friction * dt / mass!r}")
    bounds = group["bounds"]
    if bounds is not None:
        try:
            low, high = (float(b) for b in bounds)
        except (TypeError, ValueError):
            raise ValueError(f"bounds must be None or a pair (low, high), got {bounds!r}") from None
        if not (math.isfinite(low) and math.isfinite(high) and low < high):
            raise ValueError(f"bounds must be finite with low < high, got {bounds!r}")
        bounds = (low, high)
    return Hyper(dt, temperature, friction, mass, bounds, scheme)


def fingerprint(group: dict[str, Any]) -> tuple | None:
    """A hashable key of a group's step values (types included, so 1 and 1.0 differ), or None."""
    try:
        key = tuple((type(v), tuple(v) if isinstance(v, list) else v) for v in (group[k] for k in KEYS))
        hash(key)
    except TypeError:
        return None
    return key
