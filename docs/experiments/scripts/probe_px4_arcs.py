"""Probe: orbit arcs on a running PX4 SITL, for choosing ArcConfig's limits.

Start PX4 first (``run_px4_sih.sh``, see docs/px4.md), then::

    .venv/bin/python docs/experiments/scripts/probe_px4_arcs.py --gate 1.0 --speed 8 --accel 5

It takes off, flies to view 22 of the orbit around a subject 80 m north of home, flies 12
moves (left and right, 0.3 s apart, as training rounds would space them) through
flight.orbit_moves, prints each move's time to the gate and the median, then lands.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import time

import pymap3d

from flight.arc import ArcConfig
from flight.geofence import GeoOrbit
from flight.orbit_moves import orbit_moves
from flight.vehicle_link import VehicleLink
from orbit.geometry import OrbitConfig

MOVES = (1, 1, 1, 1, -1, -1, 1, 1, 1, -1, 1, 1)


async def probe(config: ArcConfig) -> None:
    link = VehicleLink("udpin://0.0.0.0:14540")
    async with link, asyncio.TaskGroup() as tg:
        watcher = tg.create_task(link.watch())
        home = await link.wait_healthy()
        geo = GeoOrbit(*pymap3d.enu2geodetic(0.0, 80.0, 0.0, *home), OrbitConfig())
        await link.arm_and_takeoff()
        view = 22
        await link.goto_and_wait(geo.waypoint(view))
        times = []
        async with orbit_moves(link, geo, view, config) as mover:
            for step in MOVES:
                view = (view + step) % 30
                t0 = time.monotonic()
                await mover.move_to(view)
                times.append(time.monotonic() - t0)
                print(f"move to view {view}: {times[-1]:.2f} s", flush=True)
                await asyncio.sleep(0.3)
        print(f"median {statistics.median(times):.2f} s, max {max(times):.2f} s")
        await link.return_and_land()
        watcher.cancel()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--gate", type=float, default=ArcConfig.gate_m)
    p.add_argument("--speed", type=float, default=ArcConfig.speed_m_s)
    p.add_argument("--accel", type=float, default=ArcConfig.accel_m_s2)
    args = p.parse_args()
    asyncio.run(probe(ArcConfig(speed_m_s=args.speed, accel_m_s2=args.accel, gate_m=args.gate)))


if __name__ == "__main__":
    main()
