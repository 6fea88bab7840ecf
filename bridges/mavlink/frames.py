"""MAVLink's NED frames and the fleet's ENU frame, and where on Earth the fleet frame sits.

MAVLink: x north, y east, yaw clockwise from north, yaw rate positive clockwise seen from above.
Fleet: x east, y north, θ counter-clockwise from east. The conversion is its own inverse up to
the heading's wrap: x_enu = y_ned, y_enu = x_ned, θ = π/2 − yaw, ω = −yaw_rate.

The fleet frame's origin is the datum [lat_deg, lon_deg]. Geodetic points are placed by an
equirectangular (flat-earth) projection about the datum: metres north = Δlat·R, metres east =
Δlon·R·cos(lat_datum), R = 6 378 137 m (WGS-84 equatorial radius). Over a fleet's few hundred
metres the error is far below the 1e-7° (≈1 cm) resolution of MAVLink's integer positions.
Pure arithmetic: no MAVLink, no clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from fleet.core.angles import wrap_pi

EARTH_RADIUS_M = 6_378_137.0
DEGE7 = 1e-7  # MAVLink's integer latitude/longitude unit, in degrees


def ned_to_enu(north_m: float, east_m: float) -> tuple[float, float]:
    """A NED (north, east) vector as ENU (x east, y north)."""
    return east_m, north_m


def enu_to_ned(x_m: float, y_m: float) -> tuple[float, float]:
    """An ENU (x east, y north) vector as NED (north, east)."""
    return y_m, x_m


def yaw_to_theta(yaw_rad: float) -> float:
    """A NED yaw (clockwise from north) as an ENU heading (counter-clockwise from east)."""
    return wrap_pi(math.pi / 2.0 - yaw_rad)


def theta_to_yaw(theta_rad: float) -> float:
    """An ENU heading as a NED yaw, in [−π, π)."""
    return wrap_pi(math.pi / 2.0 - theta_rad)


def yaw_rate_to_omega(yaw_rate_radps: float) -> float:
    """MAVLink's yaw rate (positive clockwise) as the fleet's ω (positive counter-clockwise)."""
    return -yaw_rate_radps


def omega_to_yaw_rate(omega_radps: float) -> float:
    """The fleet's ω (positive counter-clockwise, i.e. left) as MAVLink's yaw rate."""
    return -omega_radps


def forward_speed(x_velocity_mps: float, y_velocity_mps: float, theta_rad: float) -> float:
    """The ENU velocity projected on the heading: the unicycle's v (negative when reversing)."""
    return x_velocity_mps * math.cos(theta_rad) + y_velocity_mps * math.sin(theta_rad)


@dataclass(frozen=True)
class Datum:
    """The fleet frame's origin on Earth."""

    lat_deg: float
    lon_deg: float

    def __post_init__(self) -> None:
        if not (-90.0 < self.lat_deg < 90.0) or not (-180.0 <= self.lon_deg <= 180.0):
            raise ValueError(f"datum [{self.lat_deg}, {self.lon_deg}] is not a latitude/longitude off the poles")

    def to_enu(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """Metres (east, north) of a geodetic point from the datum."""
        dlon_rad = wrap_pi(math.radians(lon_deg - self.lon_deg))  # across the antimeridian too
        east_m = dlon_rad * EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))
        north_m = math.radians(lat_deg - self.lat_deg) * EARTH_RADIUS_M
        return east_m, north_m

    def to_geodetic(self, x_m: float, y_m: float) -> tuple[float, float]:
        """The (lat_deg, lon_deg) of a fleet-frame point: the inverse of `to_enu`."""
        lat_deg = self.lat_deg + math.degrees(y_m / EARTH_RADIUS_M)
        lon_deg = self.lon_deg + math.degrees(x_m / (EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))))
        return lat_deg, (lon_deg + 180.0) % 360.0 - 180.0

    def local_to_fleet(
        self, origin_lat_deg: float, origin_lon_deg: float, north_m: float, east_m: float
    ) -> tuple[float, float]:
        """A vehicle's LOCAL_POSITION_NED (north, east from its own origin) in the fleet frame:
        the origin's offset from the datum plus the local vector turned to ENU."""
        ox_m, oy_m = self.to_enu(origin_lat_deg, origin_lon_deg)
        x_m, y_m = ned_to_enu(north_m, east_m)
        return ox_m + x_m, oy_m + y_m
