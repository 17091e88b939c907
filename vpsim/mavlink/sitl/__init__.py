"""`vpsim sitl`: a MAVLink 2 vehicle backed by the PyBullet flight of :mod:`vpsim.fly.session`.

Ground-control software (QGroundControl, MAVProxy, a pymavlink script) connects to it, uploads
a mission, arms, starts it and gets images: the vehicle flies the mission item by item in the
simulation, renders a calibrated image at every capture command and, once it has landed,
writes a flight folder in the format of ``vpsim fly`` (captures.json, images/, masks/,
telemetry.csv, route.json, route.png, plus mission.plan: the mission as flown), so that
``vpsim reconstruct`` and ``vpsim evaluate`` take it as they take any flight.

The vehicle lives in this package's modules, one per job: ``vehicle`` (the parts put
together, the target, the serving loop), ``link`` (the UDP link, signing, parsing),
``protocol`` (the mission store and protocol), ``steps`` (the mission as flown),
``commands`` (commands, parameters), ``streams`` (telemetry), ``autopilot``
(the flight state machine), ``flight`` (the simulated body), ``failsafe`` (data
link loss), ``recorder`` (the flight folder) and ``vpsim.mavlink.constants`` (identity, modes,
limits).
"""

from __future__ import annotations

from pathlib import Path

from vpsim.mavlink.sitl.vehicle import SitlOptions, SitlVehicle


def run_sitl(target: str | Path, out_dir: str | Path, options: SitlOptions | None = None,
             timeout_s: float | None = None, linger_s: float = 3.0) -> Path:
    """Run the simulated vehicle for TARGET (a plan.json or a folder holding one) with
    ``options`` (:class:`SitlOptions`: the link, home, pacing, signing, settings, failsafe)
    until a mission has been flown; return the flight's captures.json path.

    ``timeout_s``: give up after this many wall seconds (a flight in progress returns to
    launch and is written; with no flight, TimeoutError); ``linger_s``: keep serving this
    long after the flight folder is written. Bad input (a port in use, a bad plan) raises
    InputError."""
    with SitlVehicle(target, out_dir, options) as vehicle:
        path = vehicle.serve(timeout_s, linger_s)
    if path is None:
        raise TimeoutError(f"no mission was flown within {timeout_s:g} s" if timeout_s
                           else "stopped before a mission was flown")
    return path
